"""Tests for the LP-BUS codec (devices.imu.lpbus)."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from devices.bench import TYPICAL_V1_MASK, bench_lpbus_parser, typical_lpbus_stream
from devices.imu import lpbus
from devices.imu.lpbus import (
    STANDARD_GRAVITY_MPS2,
    Command,
    CommandV0,
    CommandV1,
    DataFormat,
    Frame,
    Generation,
    ImuSample,
    LpbusDecodeError,
    LpbusParser,
)

# Golden frames of device-protocols.md section 1.2 (sensor id 1).
GOLDEN_FRAMES = {
    "GOTO_COMMAND_MODE": bytes.fromhex("3a 01 00 06 00 00 00 07 00 0d 0a"),
    "GOTO_STREAM_MODE": bytes.fromhex("3a 01 00 07 00 00 00 08 00 0d 0a"),
    "GET_IMU_DATA": bytes.fromhex("3a 01 00 09 00 00 00 0a 00 0d 0a"),
    "SET_STREAM_FREQ_100HZ_V1": bytes.fromhex("3a 01 00 22 00 04 00 64 00 00 00 8b 00 0d 0a"),
}
GOLDEN_DECODED = {
    "GOTO_COMMAND_MODE": Frame(1, 6),
    "GOTO_STREAM_MODE": Frame(1, 7),
    "GET_IMU_DATA": Frame(1, 9),
    "SET_STREAM_FREQ_100HZ_V1": Frame(1, 0x22, bytes([100, 0, 0, 0])),
}
CU3_FORMAT = DataFormat(Generation.V1, TYPICAL_V1_MASK)


def parse_all(stream: bytes, chunk_size: int | None = None, **kwargs: int) -> tuple:
    """Feed ``stream`` (optionally in chunks), flush, return (frames, parser)."""
    parser = LpbusParser(**kwargs)
    frames: list[Frame] = []
    step = chunk_size or max(len(stream), 1)
    for start in range(0, len(stream), step):
        frames += parser.feed(stream[start : start + step])
    frames += parser.flush()
    return frames, parser


# --- golden bytes --------------------------------------------------------------------


def test_golden_frames_from_builders() -> None:
    assert lpbus.goto_command_mode().to_bytes() == GOLDEN_FRAMES["GOTO_COMMAND_MODE"]
    assert lpbus.goto_stream_mode().to_bytes() == GOLDEN_FRAMES["GOTO_STREAM_MODE"]
    assert lpbus.get_imu_data().to_bytes() == GOLDEN_FRAMES["GET_IMU_DATA"]
    set_freq = lpbus.set_stream_freq(100, Generation.V1)
    assert set_freq.to_bytes() == GOLDEN_FRAMES["SET_STREAM_FREQ_100HZ_V1"]


@pytest.mark.parametrize("name", sorted(GOLDEN_FRAMES))
def test_golden_frames_encode_and_decode(name: str) -> None:
    expected = GOLDEN_DECODED[name]
    assert (
        lpbus.encode_frame(expected.sensor_id, expected.command, expected.payload)
        == (GOLDEN_FRAMES[name])
    )
    frames, parser = parse_all(GOLDEN_FRAMES[name])
    assert frames == [expected]
    assert (parser.good_frames, parser.bad_frames, parser.skipped_bytes) == (1, 0, 0)


def test_lrc_is_the_arithmetic_byte_sum() -> None:
    golden = GOLDEN_FRAMES["SET_STREAM_FREQ_100HZ_V1"]
    assert lpbus.lrc(golden[1:11]) == 0x8B == 0x01 + 0x22 + 0x04 + 0x64
    long = bytes([0xFF]) * 1000  # beyond the 256-byte Adler-32 span: 255000 mod 65536
    assert lpbus.lrc(long) == 255_000 & 0xFFFF


def test_encode_frame_rejects_out_of_range_fields() -> None:
    with pytest.raises(ValueError):
        lpbus.encode_frame(0x10000, 9)
    with pytest.raises(ValueError):
        lpbus.encode_frame(1, -1)
    with pytest.raises(ValueError):
        lpbus.encode_frame(1, 9, bytes(0x10000))


# --- commands and replies ------------------------------------------------------------


def test_commands_follow_the_generation() -> None:
    def command(request: lpbus.Request) -> int:
        return request.frame.command

    assert command(lpbus.set_stream_freq(100, Generation.V0)) == CommandV0.SET_STREAM_FREQ == 11
    assert command(lpbus.set_transmit_data(3, Generation.V1)) == 30
    assert command(lpbus.set_transmit_data(3, Generation.V0)) == 10
    assert command(lpbus.get_transmit_data(Generation.V1)) == 31
    assert command(lpbus.get_transmit_data(Generation.V0)) == CommandV0.GET_CONFIG == 4
    assert command(lpbus.get_sensor_model(Generation.V1)) == 20
    assert command(lpbus.get_sensor_model(Generation.V0)) == 91
    assert command(lpbus.get_firmware_info(Generation.V1)) == 21
    assert command(lpbus.get_firmware_info(Generation.V0)) == 92
    assert command(lpbus.get_serial_number(Generation.V1)) == 22
    assert command(lpbus.get_serial_number(Generation.V0)) == 90
    assert command(lpbus.write_registers(Generation.V1)) == 4
    assert command(lpbus.write_registers(Generation.V0)) == 15
    assert command(lpbus.get_stream_freq()) == CommandV1.GET_STREAM_FREQ == 35
    degrad = lpbus.set_degrad_output(radians=True, sensor_id=0).frame
    assert degrad == Frame(0, 36, b"\x01\x00\x00\x00")


def test_requests_know_their_reply() -> None:
    set_request = lpbus.set_transmit_data(TYPICAL_V1_MASK, Generation.V1)
    assert set_request.reply_command == Command.ACK
    assert set_request.is_answered_by(lpbus.ack())
    assert set_request.is_answered_by(lpbus.nack())
    assert not set_request.is_answered_by(Frame(1, 9, b"data"))
    get_request = lpbus.get_sensor_model(Generation.V1)
    assert get_request.reply_command == 20
    assert get_request.is_answered_by(lpbus.string_reply(20, "LPMS-CU3"))
    assert lpbus.ack().to_bytes() == bytes.fromhex("3a 01 00 00 00 00 00 01 00 0d 0a")
    assert lpbus.ack().is_ack and lpbus.nack().is_nack


def test_reply_payload_round_trips() -> None:
    model = lpbus.string_reply(CommandV1.GET_SENSOR_MODEL, "LPMS-CU3")
    assert len(model.payload) == 24
    assert lpbus.decode_string(model.payload) == "LPMS-CU3"
    assert lpbus.decode_u32(lpbus.u32_reply(35, 100).payload) == 100
    assert lpbus.decode_firmware_version(struct.pack("<3i", 2, 1, 7)) == (2, 1, 7)
    assert lpbus.decode_string(b"\xffAB\0junk") == "\ufffdAB"
    with pytest.raises(LpbusDecodeError):
        lpbus.decode_u32(b"\x01\x02")
    with pytest.raises(ValueError):
        lpbus.string_reply(20, "x" * 25)


def test_detect_generation() -> None:
    assert lpbus.detect_generation(lpbus.string_reply(21, "IG1 v2.0")) is Generation.V1
    assert lpbus.detect_generation(None) is Generation.V0
    assert lpbus.detect_generation(lpbus.nack()) is Generation.V0
    assert lpbus.detect_generation(Frame(1, 21, b"short")) is Generation.V0


def test_parser_skips_streamed_data_while_waiting_for_ack() -> None:
    stream = typical_lpbus_stream(3) + lpbus.ack().to_bytes() + typical_lpbus_stream(2)
    frames, parser = parse_all(stream, chunk_size=7)
    assert [frame.command for frame in frames] == [9, 9, 9, 0, 9, 9]
    assert next(frame for frame in frames if frame.command != 9).is_ack
    assert parser.skipped_bytes == 0


# --- parser robustness ---------------------------------------------------------------

frames_strategy = st.builds(
    Frame,
    sensor_id=st.integers(0, 0xFFFF),
    command=st.integers(0, 0xFFFF),
    payload=st.binary(max_size=300),
)


@given(frame=frames_strategy)
def test_frame_round_trip(frame: Frame) -> None:
    frames, parser = parse_all(frame.to_bytes(), max_payload=lpbus.MAX_PAYLOAD_LIMIT)
    assert frames == [frame]
    assert (parser.good_frames, parser.skipped_bytes, parser.pending_bytes) == (1, 0, 0)


@given(
    frames=st.lists(frames_strategy, min_size=1, max_size=8),
    chunk_size=st.integers(1, 64),
)
def test_split_anywhere(frames: list[Frame], chunk_size: int) -> None:
    stream = b"".join(frame.to_bytes() for frame in frames)
    parser = LpbusParser(max_payload=lpbus.MAX_PAYLOAD_LIMIT)
    received: list[Frame] = []
    for start in range(0, len(stream), chunk_size):
        received += parser.feed(stream[start : start + chunk_size])
    assert received == frames  # complete without flush
    assert parser.pending_bytes == 0


@settings(suppress_health_check=[HealthCheck.too_slow])
@given(
    frames=st.lists(frames_strategy, min_size=1, max_size=6),
    garbage=st.lists(st.binary(max_size=40), min_size=7, max_size=7),
    chunk_size=st.integers(1, 200),
)
def test_resync_after_garbage_prefix_and_interleave(
    frames: list[Frame], garbage: list[bytes], chunk_size: int
) -> None:
    pieces = [garbage[0]]
    for index, frame in enumerate(frames):
        pieces += [frame.to_bytes(), garbage[index + 1]]
    stream = b"".join(pieces)
    received, parser = parse_all(stream, chunk_size, max_payload=lpbus.MAX_PAYLOAD_LIMIT)
    assert received == frames
    assert parser.good_frames == len(frames)
    garbage_bytes = sum(len(piece) for piece in garbage[: len(frames) + 1])
    assert parser.skipped_bytes == garbage_bytes
    assert parser.pending_bytes == 0


@given(
    frames=st.lists(frames_strategy, min_size=2, max_size=6),
    data=st.data(),
)
def test_resync_after_truncated_frame(frames: list[Frame], data: st.DataObject) -> None:
    encoded = [frame.to_bytes() for frame in frames]
    victim = data.draw(st.integers(0, len(frames) - 1), label="victim")
    keep = data.draw(st.integers(1, len(encoded[victim]) - 1), label="kept bytes")
    encoded[victim] = encoded[victim][:keep]
    received, parser = parse_all(b"".join(encoded), max_payload=lpbus.MAX_PAYLOAD_LIMIT)
    assert received == frames[:victim] + frames[victim + 1 :]
    assert parser.good_frames == len(frames) - 1
    assert parser.skipped_bytes == keep
    assert parser.bad_frames + parser.oversize_headers >= 1


def test_corrupted_checksum_and_terminator_count_as_bad() -> None:
    good = GOLDEN_FRAMES["GOTO_COMMAND_MODE"]
    bad_lrc = bytearray(GOLDEN_FRAMES["SET_STREAM_FREQ_100HZ_V1"])
    bad_lrc[11] ^= 0x01
    bad_term = bytearray(GOLDEN_FRAMES["GET_IMU_DATA"])
    bad_term[-1] = 0x00
    stream = good + bytes(bad_lrc) + good + bytes(bad_term) + good
    frames, parser = parse_all(stream)
    assert frames == [Frame(1, 6)] * 3
    assert (parser.bad_checksum, parser.bad_terminator, parser.bad_frames) == (1, 1, 2)
    assert parser.skipped_bytes == len(bad_lrc) + len(bad_term)


def test_oversize_header_rejected_without_waiting() -> None:
    stray = b":\x01\x00\x09\x00\xff\xff"  # announces 65535 bytes
    parser = LpbusParser(max_payload=512)
    assert parser.feed(stray + GOLDEN_FRAMES["GET_IMU_DATA"]) == [Frame(1, 9)]
    assert (parser.oversize_headers, parser.bad_frames, parser.skipped_bytes) == (1, 0, 7)
    too_long = lpbus.encode_frame(1, 9, bytes(100))
    assert LpbusParser(max_payload=99).feed(too_long) == []
    with pytest.raises(ValueError):
        LpbusParser(max_payload=70_000)


def test_flush_reports_a_truncated_tail() -> None:
    parser = LpbusParser()
    tail = GOLDEN_FRAMES["SET_STREAM_FREQ_100HZ_V1"][:9]
    assert parser.feed(GOLDEN_FRAMES["GET_IMU_DATA"] + tail) == [Frame(1, 9)]
    assert parser.pending_bytes == len(tail)
    assert parser.flush() == []
    assert (parser.truncated_frames, parser.skipped_bytes, parser.pending_bytes) == (1, 9, 0)


def test_capture_like_stream_with_truncated_frames() -> None:
    """Like the LPMS-CU3 capture: 92 frames, most shortened by 1-2 bytes, 4 intact."""
    rng = np.random.default_rng(7)
    stream = typical_lpbus_stream(92)
    frames = [stream[i * 131 : (i + 1) * 131] for i in range(92)]
    intact = {3, 40, 41, 90}
    pieces = []
    for index, frame in enumerate(frames):
        if index not in intact:
            cut = int(rng.integers(7, 129))
            frame = frame[:cut] + frame[cut + int(rng.integers(1, 3)) :]
        pieces.append(frame)
    received, parser = parse_all(b"".join(pieces), chunk_size=64)
    assert [lpbus.decode_imu_data(f.payload, CU3_FORMAT).timestamp_ticks for f in received] == [
        5 * index for index in sorted(intact)
    ]
    assert parser.good_frames == 4
    assert parser.skipped_bytes == sum(len(pieces[i]) for i in range(92) if i not in intact)


def test_parser_throughput_guard() -> None:
    # The target is 200 000 frames/s; the guard is loose so a busy machine does not fail it.
    assert bench_lpbus_parser(n_frames=20_000, repeats=2) > 100_000


# --- data packets --------------------------------------------------------------------


def test_decode_v1_packet_units() -> None:
    mask = (1 << 1) | (1 << 7) | (1 << 11) | (1 << 12) | (1 << 14) | (1 << 16)
    payload = struct.pack(
        "<I15f",
        500,
        *(0.0, 0.5, -1.0),  # accCal, g
        *(180.0, -90.0, 0.0),  # gyr1AlignCal, deg/s
        *(1.0, 0.0, 0.0, 0.0),  # quat w x y z
        *(90.0, 0.0, -45.0),  # euler, deg
        101.25,  # pressure, kPa
        34.5,  # temperature, degC
    )
    sample = lpbus.decode_imu_data(payload, DataFormat(Generation.V1, mask))
    assert sample.timestamp_ticks == 500
    assert sample.timestamp_s == pytest.approx(1.0)
    assert sample.acc_cal_mps2 == (0.0, 0.5 * STANDARD_GRAVITY_MPS2, -STANDARD_GRAVITY_MPS2)
    assert sample.acceleration_mps2 == sample.acc_cal_mps2
    assert sample.gyr1_align_cal_rads == pytest.approx((math.pi, -math.pi / 2, 0.0))
    assert sample.angular_rate_rads == sample.gyr1_align_cal_rads
    assert sample.quat_wxyz == (1.0, 0.0, 0.0, 0.0)
    assert sample.euler_rad == pytest.approx((math.pi / 2, 0.0, -math.pi / 4))
    assert sample.pressure_pa == pytest.approx(101_250.0)
    assert sample.temperature_c == 34.5
    assert sample.acc_raw_mps2 is None and sample.mag_cal_t is None


def test_v1_radian_output_is_not_converted() -> None:
    mask = 1 << 10
    payload = struct.pack("<I3f", 1, 0.5, 0.25, -1.0)
    radians = DataFormat(Generation.V1, mask, angles_in_degrees=False)
    sample = lpbus.decode_imu_data(payload, radians)
    assert sample.ang_vel_rads == (0.5, 0.25, -1.0)


def test_decode_v0_packet_in_wire_order() -> None:
    # V0 order is gyr, acc, mag, angVel, quat, euler, ... regardless of the bit numbers.
    mask = (1 << 12) | (1 << 11) | (1 << 18) | (1 << 9)
    payload = struct.pack("<I11f", 400, 0.1, 0.2, 0.3, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 99.5)
    data_format = DataFormat(Generation.V0, mask)
    sample = lpbus.decode_imu_data(payload, data_format)
    assert sample.gyr0_raw_rads == pytest.approx((0.1, 0.2, 0.3))  # rad/s on V0
    assert sample.acc_raw_mps2 == (0.0, 0.0, STANDARD_GRAVITY_MPS2)
    assert sample.quat_wxyz == (1.0, 0.0, 0.0, 0.0)
    assert sample.pressure_pa == pytest.approx(99_500.0)
    assert sample.timestamp_s == pytest.approx(400 * 0.0025)
    assert DataFormat(Generation.V0, mask, stream_freq_hz=800).tick_s == 0.00125
    assert data_format.fields == ("gyr0_raw_rads", "acc_raw_mps2", "quat_wxyz", "pressure_pa")


def test_decode_v0_fixed_point() -> None:
    mask = (1 << 11) | (1 << 17) | (1 << 22)
    payload = struct.pack("<I6h", 7, 0, -1000, 500, 15708, 0, -10000)
    sample = lpbus.decode_imu_data(payload, DataFormat(Generation.V0, mask))
    assert sample.acc_raw_mps2 == pytest.approx((0.0, -STANDARD_GRAVITY_MPS2, 0.5 * 9.80665))
    assert sample.euler_rad == pytest.approx((1.5708, 0.0, -1.0))
    with pytest.raises(ValueError):  # the reference gives no 16-bit temperature scale
        lpbus.decode_imu_data(payload, DataFormat(Generation.V0, mask | 1 << 13))


def test_data_format_errors() -> None:
    with pytest.raises(LpbusDecodeError):
        lpbus.decode_imu_data(b"\x00" * 10, CU3_FORMAT)
    with pytest.raises(ValueError):  # bit 17 has no documented layout on V1
        lpbus.decode_imu_data(b"\x00" * 4, DataFormat(Generation.V1, 1 << 17))
    with pytest.raises(ValueError):  # V1 16-bit scales are undocumented
        _ = DataFormat(Generation.V1, 1 << 22).payload_length
    sample = ImuSample(0, 0.0, acc_raw_mps2=(0.0, 0.0, 9.8))
    with pytest.raises(ValueError):  # accCal enabled but missing
        lpbus.encode_imu_data(sample, DataFormat(Generation.V1, 0b11))
    with pytest.raises(ValueError):  # beyond int16 at 1000 counts per g
        big = ImuSample(0, 0.0, acc_raw_mps2=(400.0, 0.0, 0.0))
        lpbus.encode_imu_data(big, DataFormat(Generation.V0, (1 << 11) | (1 << 22)))


def test_missed_frame_counter() -> None:
    assert CU3_FORMAT.ticks_per_frame == pytest.approx(5.0)
    assert lpbus.count_missed_frames(100, 105, 5.0) == 0
    assert lpbus.count_missed_frames(100, 115, 5.0) == 2
    assert lpbus.count_missed_frames(0xFFFFFFFE, 3, 5.0) == 0  # counter wrap
    assert lpbus.count_missed_frames(100, 100, 5.0) == 0


V1_BITS = list(range(17))
V0_BITS = [9, 10, 11, 12, 13, 14, 16, 17, 18, 19, 21]
float32s = st.floats(width=32, allow_nan=False, allow_infinity=False)


@st.composite
def packets(draw: st.DrawFn) -> tuple[DataFormat, bytes]:
    """A data format and a random wire payload in it."""
    generation = draw(st.sampled_from(Generation))
    if generation is Generation.V1:
        bits = draw(st.sets(st.sampled_from(V1_BITS)))
        fixed = False
    else:
        fixed = draw(st.booleans())
        choices = [bit for bit in V0_BITS if not (fixed and bit in (13, 14))]
        bits = draw(st.sets(st.sampled_from(choices)))
    mask = sum(1 << bit for bit in bits) | (1 << 22 if fixed else 0)
    data_format = DataFormat(
        generation, mask, angles_in_degrees=draw(st.booleans()), stream_freq_hz=100
    )
    count = (data_format.payload_length - 4) // (2 if fixed else 4)
    values = draw(
        st.lists(st.integers(-32768, 32767) if fixed else float32s, min_size=count, max_size=count)
    )
    ticks = draw(st.integers(0, 0xFFFFFFFF))
    payload = struct.pack(("<I%dh" if fixed else "<I%df") % count, ticks, *values)
    return data_format, payload


@given(packet=packets())
def test_packet_bytes_round_trip_exactly(packet: tuple[DataFormat, bytes]) -> None:
    data_format, payload = packet
    sample = lpbus.decode_imu_data(payload, data_format)
    assert lpbus.encode_imu_data(sample, data_format) == payload
    frame = lpbus.encode_imu_frame(sample, data_format, sensor_id=3)
    assert LpbusParser().feed(frame) == [Frame(3, 9, payload)]


@given(packet=packets())
def test_sample_round_trip(packet: tuple[DataFormat, bytes]) -> None:
    data_format, payload = packet
    sample = lpbus.decode_imu_data(payload, data_format)
    again = lpbus.decode_imu_data(lpbus.encode_imu_data(sample, data_format), data_format)
    assert again == sample


@given(
    acc=st.tuples(*[st.floats(-150.0, 150.0)] * 3),
    rate=st.tuples(*[st.floats(-30.0, 30.0)] * 3),
    ticks=st.integers(0, 0xFFFFFFFF),
)
def test_si_sample_survives_encoding(acc: tuple, rate: tuple, ticks: int) -> None:
    data_format = DataFormat(Generation.V1, (1 << 1) | (1 << 10))
    sample = ImuSample(ticks, ticks * 0.002, acc_cal_mps2=acc, ang_vel_rads=rate)
    decoded = lpbus.decode_imu_data(lpbus.encode_imu_data(sample, data_format), data_format)
    assert decoded.timestamp_ticks == ticks
    assert decoded.timestamp_s == sample.timestamp_s
    assert decoded.acc_cal_mps2 == pytest.approx(acc, rel=1e-6, abs=1e-30)
    assert decoded.ang_vel_rads == pytest.approx(rate, rel=1e-6, abs=1e-30)


def test_batch_decode_matches_single_decode() -> None:
    stream = typical_lpbus_stream(50)
    frames, _ = parse_all(stream)
    table = lpbus.decode_imu_data_batch([frame.payload for frame in frames], CU3_FORMAT)
    assert table.shape == (50,)
    for row, frame in zip(table, frames, strict=True):
        sample = lpbus.decode_imu_data(frame.payload, CU3_FORMAT)
        assert row["timestamp_ticks"] == sample.timestamp_ticks
        assert row["timestamp_s"] == pytest.approx(sample.timestamp_s)
        for name in CU3_FORMAT.fields:
            np.testing.assert_allclose(row[name], getattr(sample, name), rtol=1e-12)
    with pytest.raises(LpbusDecodeError):
        lpbus.decode_imu_data_batch([b"\x00" * 3], CU3_FORMAT)
