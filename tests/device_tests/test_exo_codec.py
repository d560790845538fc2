"""Tests of the exoskeleton CAN protocol: the DBC, the codec and capture decoding."""

from __future__ import annotations

import math
from pathlib import Path

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from biomech.exo import PEAK_TORQUE_NM, PEAK_VELOCITY_RAD_S
from devices.exo import codec
from devices.exo.codec import (
    FRAME_IDS,
    ControllerState,
    ControllerStatus,
    DecodeError,
    EncodeRangeError,
    ExoDecodeError,
    ExoDecoder,
    FaultCode,
    FaultReport,
    HostCommand,
    HostGains,
    HostHeartbeat,
    Leg,
    LegFault,
    LegTelemetry,
    Mode,
    RollingCounter,
    crc8,
    decode_frame,
    encode,
    frame_checksum,
    record_of,
)
from devices.exo.logs import candump_line, decode_capture
from devices.exo.safety import GAIN_MAXIMA


def _bitwise_crc8(data: bytes) -> int:
    """CRC-8/SAE-J1850 written independently of the codec's table version."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


# --------------------------------------------------------------------------- DBC
def test_dbc_messages_ids_lengths_and_rates() -> None:
    db = codec.database()
    by_name = {m.name: m for m in db.messages}
    assert {name: m.frame_id for name, m in by_name.items()} == FRAME_IDS
    assert all(not m.is_extended_frame for m in db.messages)
    assert by_name["HostHeartbeat"].cycle_time == 20
    assert by_name["LegTelemetryLeft"].cycle_time == 5
    assert by_name["ControllerStatus"].cycle_time == 50
    for m in db.messages:
        assert m.comment, m.name
        names = [s.name for s in m.signals]
        assert "Counter" in names and "Checksum" in names
        checksum = m.get_signal_by_name("Checksum")
        assert checksum.start == 8 * (m.length - 1) and checksum.length == 8


def test_dbc_value_tables_match_enums() -> None:
    db = codec.database()
    mode = db.get_message_by_name("HostCommand").get_signal_by_name("Mode")
    assert {k: str(v) for k, v in mode.choices.items()} == {m.value: m.name.lower()
                                                             for m in Mode}
    state = db.get_message_by_name("ControllerStatus").get_signal_by_name("State")
    assert {k: str(v) for k, v in state.choices.items()} == {
        s.value: s.name.lower() for s in ControllerState}
    fault = db.get_message_by_name("FaultReport").get_signal_by_name("FaultCode")
    assert {k: str(v) for k, v in fault.choices.items()} == {
        f.value: f.name.lower() for f in FaultCode}


def test_dbc_ranges_match_hardware_and_safety_limits() -> None:
    db = codec.database()
    cmd = db.get_message_by_name("HostCommand")
    assert cmd.get_signal_by_name("TorqueLimit").maximum == PEAK_TORQUE_NM
    assert cmd.get_signal_by_name("VelocityLimit").maximum == PEAK_VELOCITY_RAD_S
    gains = db.get_message_by_name("HostGains")
    for signal, name in (("KR", "k_r"), ("KP", "k_p"), ("KD", "k_d"), ("Gamma", "gamma")):
        assert gains.get_signal_by_name(signal).maximum == GAIN_MAXIMA[name]
        assert gains.get_signal_by_name(signal).minimum == 0


# --------------------------------------------------------------------------- checksum
def test_crc8_catalogue_check_value() -> None:
    assert crc8(b"123456789") == 0x4B
    assert _bitwise_crc8(b"123456789") == 0x4B


@given(st.binary(min_size=0, max_size=16))
def test_crc8_table_matches_bitwise(data: bytes) -> None:
    assert crc8(data) == _bitwise_crc8(data)


def test_golden_host_command() -> None:
    frame = encode(HostCommand(True, Mode.STIFFNESS, 35.0, 16.2, counter=5))
    assert frame.arbitration_id == 0x100
    # enable | mode<<4; torque 3500 LE; velocity 1620 LE; reserved; counter 5; checksum
    assert frame.data[:7] == bytes.fromhex("21ac0d54060005")
    assert frame.data[7] == _bitwise_crc8(bytes((0x00, 0x01)) + frame.data[:7])
    assert frame.data == bytes.fromhex("21ac0d54060005ad")


def test_rolling_counter_wraps_at_16() -> None:
    counter = RollingCounter(14)
    assert [counter.next() for _ in range(4)] == [14, 15, 0, 1]
    assert counter.peek() == 2


# --------------------------------------------------------------------------- round trips
def _close(a: float, b: float, lsb: float) -> bool:
    return abs(a - b) <= lsb / 2 + 1e-9


counters = st.integers(0, 15)


@given(st.booleans(), st.sampled_from(list(Mode)), st.floats(0, 35), st.floats(0, 16.2),
       st.booleans(), counters)
def test_host_command_round_trip(enable: bool, mode: Mode, torque: float, velocity: float,
                                 clear: bool, counter: int) -> None:
    msg = HostCommand(enable, mode, torque, velocity, clear, counter)
    out = decode_frame(*_frame(msg))
    assert isinstance(out, HostCommand)
    assert (out.enable, out.mode, out.clear_faults, out.counter) == (enable, mode, clear,
                                                                      counter)
    assert _close(out.torque_limit_nm, torque, 0.01)
    assert _close(out.velocity_limit_rad_s, velocity, 0.01)


@given(st.floats(0, 200), st.floats(0, 200), st.floats(0, 10), st.floats(0, 1), counters)
def test_host_gains_round_trip(k_r: float, k_p: float, k_d: float, gamma: float,
                               counter: int) -> None:
    out = decode_frame(*_frame(HostGains(k_r, k_p, k_d, gamma, counter)))
    assert isinstance(out, HostGains)
    assert _close(out.k_r, k_r, 0.01) and _close(out.k_p, k_p, 0.01)
    assert _close(out.k_d, k_d, 0.005) and _close(out.gamma, gamma, 0.004)
    assert out.counter == counter


@given(counters)
def test_heartbeat_round_trip(counter: int) -> None:
    assert decode_frame(*_frame(HostHeartbeat(counter))) == HostHeartbeat(counter)


@given(st.sampled_from([Leg.LEFT, Leg.RIGHT]), st.floats(-2.048, 2.0475),
       st.floats(-20.48, 20.44), st.floats(-40.96, 40.88), st.floats(-40.96, 40.88),
       st.floats(0, 126), st.integers(0, 7), counters)
def test_leg_telemetry_round_trip(leg: Leg, angle: float, velocity: float, cmd: float,
                                  meas: float, temp: float, bits: int, counter: int) -> None:
    msg = LegTelemetry(leg, angle, velocity, cmd, meas, temp, LegFault(bits), counter)
    arbitration_id, data = _frame(msg)
    assert arbitration_id == (0x200 if leg == Leg.LEFT else 0x201)
    out = decode_frame(arbitration_id, data)
    assert isinstance(out, LegTelemetry)
    assert out.leg == leg and out.fault_bits == LegFault(bits) and out.counter == counter
    assert _close(out.knee_angle_rad, angle, 0.0005)
    assert _close(out.knee_velocity_rad_s, velocity, 0.04)
    assert _close(out.torque_commanded_nm, cmd, 0.08)
    assert _close(out.torque_measured_nm, meas, 0.08)
    assert _close(out.motor_temperature_c, temp, 2.0)


@given(st.sampled_from(list(ControllerState)), st.sampled_from(list(Mode)),
       st.sampled_from(list(FaultCode)), st.floats(0, 65.535), st.floats(0, 40.95),
       st.booleans(), counters, counters, counters)
def test_controller_status_round_trip(state: ControllerState, mode: Mode, fault: FaultCode,
                                      age: float, limit: float, rejected: bool, c1: int,
                                      c2: int, c3: int) -> None:
    msg = ControllerStatus(state, mode, fault, age, limit, rejected, c1, c2, c3)
    out = decode_frame(*_frame(msg))
    assert isinstance(out, ControllerStatus)
    assert (out.state, out.mode, out.fault, out.command_rejected) == (state, mode, fault,
                                                                      rejected)
    assert (out.command_counter_echo, out.gains_counter_echo, out.counter) == (c1, c2, c3)
    assert _close(out.heartbeat_age_s, age, 0.001)
    assert _close(out.torque_limit_nm, limit, 0.01)


@given(st.sampled_from(list(FaultCode)), st.sampled_from(list(Leg)), st.booleans(),
       st.floats(-327.68, 327.67), st.floats(-327.68, 327.67), counters)
def test_fault_report_round_trip(code: FaultCode, leg: Leg, latched: bool, value: float,
                                 limit: float, counter: int) -> None:
    out = decode_frame(*_frame(FaultReport(code, leg, latched, value, limit, counter)))
    assert isinstance(out, FaultReport)
    assert (out.code, out.leg, out.latched, out.counter) == (code, leg, latched, counter)
    assert _close(out.value, value, 0.01) and _close(out.limit, limit, 0.01)


def _frame(msg: codec.ExoMessage) -> tuple[int, bytes]:
    frame = encode(msg)
    return frame.arbitration_id, frame.data


# --------------------------------------------------------------------------- compiled layout
# The per-frame packing runs on a layout compiled from the DBC; cantools is the reference.
_MESSAGES = st.one_of(
    st.builds(HostCommand, st.booleans(), st.sampled_from(list(Mode)), st.floats(0, 35),
              st.floats(0, 16.2), st.booleans(), counters),
    st.builds(HostGains, st.floats(0, 200), st.floats(0, 200), st.floats(0, 10),
              st.floats(0, 1), counters),
    st.builds(HostHeartbeat, counters),
    st.builds(LegTelemetry, st.sampled_from([Leg.LEFT, Leg.RIGHT]), st.floats(-3, 3),
              st.floats(-30, 30), st.floats(-50, 50), st.floats(-50, 50), st.floats(-10, 200),
              st.integers(0, 7).map(LegFault), counters),
    st.builds(ControllerStatus, st.sampled_from(list(ControllerState)),
              st.sampled_from(list(Mode)), st.sampled_from(list(FaultCode)),
              st.floats(0, 100), st.floats(0, 50), st.booleans(), counters, counters,
              counters),
    st.builds(FaultReport, st.sampled_from(list(FaultCode)), st.sampled_from(list(Leg)),
              st.booleans(), st.floats(-400, 400), st.floats(-400, 400), counters),
)


@settings(max_examples=400)
@given(_MESSAGES)
def test_compiled_encoding_matches_cantools(msg: codec.ExoMessage) -> None:
    assert encode(msg) == codec._encode_reference(msg)


@settings(max_examples=400)
@given(st.sampled_from(sorted(FRAME_IDS.values())), st.binary(min_size=8, max_size=8))
def test_compiled_decoding_matches_cantools(arbitration_id: int, data: bytes) -> None:
    layout = codec._layouts()[arbitration_id]
    data = data[:layout.length]
    expected = codec._decode_reference(arbitration_id, data)
    expected.pop("Checksum")
    got = codec._unpack(layout, data)
    assert got == expected
    assert [type(v) for v in got.values()] == [type(v) for v in expected.values()]
    # the whole decoding, with a valid checksum: the message cantools' values give, or the
    # same bad value
    data = data[:-1] + bytes((frame_checksum(arbitration_id, data),))
    expected = codec._decode_reference(arbitration_id, data)
    signals = codec.database().get_message_by_frame_id(arbitration_id).signals
    bad = [s.name for s in signals
           if not float(s.minimum) - 1e-9 <= float(expected[s.name]) <= float(s.maximum) + 1e-9]
    result = ExoDecoder().decode(arbitration_id, data)
    if bad:
        assert isinstance(result, DecodeError) and result.kind == "bad_value"
        assert f".{bad[0]} = " in result.detail
    else:
        try:
            reference: object = codec._from_signals(arbitration_id, expected)
        except ValueError:
            assert isinstance(result, DecodeError) and result.kind == "bad_value"
        else:
            assert result == reference


# --------------------------------------------------------------------------- range checks
@pytest.mark.parametrize(("msg", "signal"), [
    (HostCommand(True, Mode.STIFFNESS, 99.0, 10.0), "TorqueLimit"),
    (HostCommand(True, Mode.STIFFNESS, 35.01, 10.0), "TorqueLimit"),
    (HostCommand(True, Mode.STIFFNESS, 20.0, 17.0), "VelocityLimit"),
    (HostCommand(True, Mode.STIFFNESS, -1.0, 10.0), "TorqueLimit"),
    (HostCommand(True, Mode.STIFFNESS, math.nan, 10.0), "TorqueLimit"),
    (HostGains(k_r=250.0), "KR"),
    (HostGains(k_p=-0.5), "KP"),
    (HostGains(k_d=10.5), "KD"),
    (HostGains(gamma=1.5), "Gamma"),
])
def test_host_values_out_of_range_are_refused(msg: codec.ExoMessage, signal: str) -> None:
    with pytest.raises(EncodeRangeError) as info:
        encode(msg)
    assert info.value.signal == signal
    assert signal in str(info.value)


def test_controller_values_saturate() -> None:
    out = decode_frame(*_frame(LegTelemetry(Leg.LEFT, 5.0, -30.0, 99.0, -99.0, 300.0)))
    assert isinstance(out, LegTelemetry)
    assert out.knee_angle_rad == pytest.approx(2.0475)
    assert out.knee_velocity_rad_s == pytest.approx(-20.48)
    assert out.torque_commanded_nm == pytest.approx(40.88)
    assert out.torque_measured_nm == pytest.approx(-40.96)
    assert out.motor_temperature_c == 126.0


# --------------------------------------------------------------------------- decode errors
def test_corruption_is_counted_not_raised() -> None:
    decoder = ExoDecoder()
    arbitration_id, good = _frame(LegTelemetry(Leg.LEFT, 0.1, 0.2, 1.0, 1.0, 30.0))
    flipped = bytearray(good)
    flipped[2] ^= 0x10
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    results = [
        decoder.decode(arbitration_id, good),
        decoder.decode(arbitration_id, bytes(flipped)),
        decoder.decode(arbitration_id, bytes(bad_crc)),
        decoder.decode(arbitration_id, good[:-1]),
        decoder.decode(0x300, good),
        decoder.decode(0x100, good, is_extended=True),
        decoder.decode(0x100, b"", is_remote=True),
    ]
    assert isinstance(results[0], LegTelemetry)
    kinds = [r.kind for r in results[1:] if isinstance(r, DecodeError)]
    assert kinds == ["bad_checksum", "bad_checksum", "bad_length", "unknown_id",
                     "extended_id", "remote_frame"]
    stats = decoder.stats
    assert (stats.frames, stats.good, stats.bad_checksum, stats.bad_length) == (7, 1, 2, 1)
    assert (stats.unknown_id, stats.extended_id, stats.remote_frame) == (1, 1, 1)
    assert stats.bad == 3 and stats.foreign == 3
    with pytest.raises(ExoDecodeError):
        decode_frame(arbitration_id, bytes(flipped))


def test_value_outside_range_with_valid_checksum_is_bad_value() -> None:
    dbc = codec.database().get_message_by_name("HostCommand")
    raw = bytearray(dbc.encode({"Enable": 1, "ClearFaults": 0, "Mode": 2, "TorqueLimit": 40.0,
                                "VelocityLimit": 5.0, "Counter": 0, "Checksum": 0},
                               strict=False))
    raw[-1] = frame_checksum(0x100, raw)
    decoder = ExoDecoder()
    result = decoder.decode(0x100, bytes(raw))
    assert isinstance(result, DecodeError) and result.kind == "bad_value"
    assert "TorqueLimit" in result.detail
    assert decoder.stats.bad_value == 1


def test_counter_gaps_and_repeats_are_counted() -> None:
    decoder = ExoDecoder()
    for counter in (14, 15, 0, 3, 3, 4):
        assert isinstance(decoder.decode(*_frame(HostHeartbeat(counter))), HostHeartbeat)
    assert decoder.stats.counter_gaps == 1
    assert decoder.stats.counter_missed == 2
    assert decoder.stats.counter_repeats == 1


@settings(max_examples=300)
@given(st.integers(0, 0x7FF), st.binary(max_size=8), st.booleans())
def test_decoder_never_raises(arbitration_id: int, data: bytes, extended: bool) -> None:
    decoder = ExoDecoder()
    result = decoder.decode(arbitration_id, data, is_extended=extended)
    assert isinstance(result, DecodeError | codec.ExoMessage)
    assert decoder.stats.frames == 1


def test_record_uses_names_and_si_units() -> None:
    out = record_of(LegTelemetry(Leg.RIGHT, 0.1, 0.2, 3.0, 2.9, 40.0,
                                 LegFault.OVER_VELOCITY | LegFault.OVER_TEMPERATURE, 3))
    assert out["leg"] == "right" and out["fault_bits"] == 6
    assert out["faults"] == ["over_velocity", "over_temperature"]
    status = record_of(ControllerStatus(ControllerState.FAULT, Mode.OFF,
                                        FaultCode.HEARTBEAT_LOST, 0.07, 35.0))
    assert status["state"] == "fault" and status["fault"] == "heartbeat_lost"


# --------------------------------------------------------------------------- captures
def _capture_frames() -> list[tuple[int, bytes]]:
    frames = [_frame(HostHeartbeat(i)) for i in range(3)]
    frames += [_frame(LegTelemetry(Leg.LEFT, 0.01 * i, 0.0, -0.5 * i, -0.5 * i, 30.0,
                                   counter=i)) for i in range(4)]
    frames.append(_frame(ControllerStatus(ControllerState.ENABLED, Mode.STIFFNESS,
                                          FaultCode.NONE, 0.01, 35.0)))
    return frames


def test_decode_candump_capture(tmp_path: Path) -> None:
    frames = _capture_frames()
    lines = ["# candump capture written by the test"]
    lines += [candump_line(1000.0 + 0.005 * i, "can0", fid, data)
              for i, (fid, data) in enumerate(frames)]
    bad = bytearray(frames[4][1])
    bad[0] ^= 0x01
    lines.append(candump_line(1001.0, "can0", frames[4][0], bytes(bad)))  # bad checksum
    lines.append(f"(1001.1) can0 200#{frames[4][1][:-1].hex()}")  # wrong length
    lines.append("(1001.2) can0 7FF#0011")  # another node
    lines.append("(1001.3) can0 18FF0001#0102")  # extended ID
    lines.append("(1001.4) can0 123#ABC")  # odd hex: malformed
    lines.append("this is not a candump line")
    lines.append("(1001.5) vcan0 101#R")  # remote frame
    path = tmp_path / "exo.log"
    path.write_text("\n".join(lines) + "\n")

    report = decode_capture(path)
    assert report.frames == len(frames)
    assert report.bad_frames == 2
    assert report.unknown_frames == 3
    assert report.skipped_lines == 3
    assert report.skipped_bytes > 0
    assert report.errors["bad_checksum"] == 1 and report.errors["bad_length"] == 1
    assert report.per_stream == {"heartbeat": 3, "telemetry_left": 4, "status": 1}
    assert report.counter_gaps == 0
    tel = [s for s in report.samples if s["stream"] == "telemetry_left"]
    assert [s["counter"] for s in tel] == [0, 1, 2, 3]
    assert tel[2]["torque_measured_nm"] == pytest.approx(-1.0, abs=0.041)
    assert tel[0]["t_s"] == pytest.approx(1000.015)
    assert report.summary()["frames"] == len(frames)


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_decode_python_can_formats(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"exo{suffix}"
    frames = _capture_frames()
    with can.Logger(str(path)) as writer:
        for i, (fid, data) in enumerate(frames):
            writer(can.Message(timestamp=1000.0 + 0.005 * i, arbitration_id=fid, data=data,
                               is_extended_id=False, channel=0))
        corrupt = bytearray(frames[0][1])
        corrupt[0] ^= 0x02
        writer(can.Message(timestamp=1001.0, arbitration_id=frames[0][0], data=bytes(corrupt),
                           is_extended_id=False, channel=0))
    report = decode_capture(path)
    assert report.frames == len(frames)
    assert report.bad_frames == 1
    assert report.reader_error is None


def test_decode_capture_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        decode_capture(tmp_path / "missing.log")
    odd = tmp_path / "capture.xyz"
    odd.write_text("x")
    with pytest.raises(ValueError, match="unsupported"):
        decode_capture(odd)
