"""Tests of the force-plate parser and wrench maths (devices.forceplate.codec)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from devices.forceplate.bench import bench_parser
from devices.forceplate.codec import (
    FrameParser,
    cop,
    free_moment,
    lab_to_plate,
    plate_to_lab,
    plate_to_lab_arrays,
)
from scenes_spec import forceplate_wire as fw
from scenes_spec.forceplate_wire import DataMessage, HelloMessage, Status, StatusMessage

H = 0.015
EXAMPLE = dict(fx=-145.0, fy=223.5, fz=714.8, mx=92.9, my=-17.3)


def data_frames(n: int, start: int = 0) -> list[bytes]:
    return [fw.encode_data(start + i, (start + i) * 1_000_000,
                           (1.0 * i, -2.0, 700.0 + i, 0.5, -0.25, 0.125)) for i in range(n)]


def parse(stream: bytes, chunk: int | None = None) -> tuple[list, FrameParser]:
    parser = FrameParser()
    out: list = []
    step = chunk or max(1, len(stream))
    for i in range(0, len(stream), step):
        out += parser.feed(stream[i : i + step])
    out += parser.flush()
    return out, parser


# --- Bertec worked example -----------------------------------------------------------


def test_bertec_worked_example() -> None:
    x, y = cop(**EXAMPLE, h=H)
    assert round(x, 3) == 0.027
    assert round(y, 3) == 0.125
    assert x == pytest.approx((0.015 * 145.0 + 17.3) / 714.8)
    assert y == pytest.approx((-0.015 * 223.5 + 92.9) / 714.8)


def test_worked_example_in_the_lab_frame() -> None:
    lab = plate_to_lab(EXAMPLE["fx"], EXAMPLE["fy"], EXAMPLE["fz"], EXAMPLE["mx"],
                       EXAMPLE["my"], 1.0, H)
    assert lab.loaded
    assert (lab.grf_x_n, lab.grf_y_n, lab.grf_z_n) == (145.0, 223.5, 714.8)
    assert lab.cop_x_m == pytest.approx(0.02724, abs=1e-5)
    assert lab.cop_y_m == pytest.approx(-0.12528, abs=1e-5)  # plate y is to the right
    x, y = cop(**EXAMPLE, h=H)
    assert lab.free_moment_nm == pytest.approx(1.0 - x * 223.5 + y * -145.0)


def test_cop_below_threshold_is_nan() -> None:
    x, y = cop(1.0, 1.0, 19.9, 0.1, 0.1)
    assert math.isnan(x) and math.isnan(y)
    lab = plate_to_lab(0.2, 0.1, 5.0, 0.01, 0.02, 0.0)
    assert not lab.loaded and math.isnan(lab.cop_x_m) and math.isnan(lab.free_moment_nm)
    xs, _ = cop(np.zeros(3), np.zeros(3), np.array([0.0, 10.0, 500.0]), np.zeros(3),
                 np.array([0.0, 0.0, -5.0]), fz_min_n=40.0)
    assert np.isnan(xs[:2]).all() and xs[2] == pytest.approx(0.01)


def test_standing_subject_sign_conventions() -> None:
    # 68 kg leaning forwards: ground pushes back (grf_x < 0) and COP in front (x > 0)
    w = lab_to_plate(-10.0, 3.0, 666.9, 0.04, 0.01, h=H)
    fx, fy, fz, mx, my, mz = w
    assert fz > 0  # z down: a standing subject gives positive Fz
    assert fx == pytest.approx(10.0)  # the plate is pushed forwards
    assert fx / fz == pytest.approx(10.0 / 666.9)  # q = -grf_x / grf_z = Fx / Fz
    x, y = cop(fx, fy, fz, mx, my, H)
    assert x == pytest.approx(0.04) and y == pytest.approx(-0.01)
    assert mz == pytest.approx(0.04 * 3.0 - (-0.01) * 10.0)  # Mz = x Fy - y Fx (plate)
    assert free_moment(fx, fy, mz, x, y) == pytest.approx(0.0, abs=1e-12)  # none applied


finite = st.floats(-0.3, 0.3)


@given(st.floats(-300, 300), st.floats(-300, 300), st.floats(50, 2000), finite, finite,
       st.floats(0, 0.05), st.floats(-5, 5))
def test_lab_plate_round_trip(gx, gy, gz, cx, cy, h, tz) -> None:
    w = lab_to_plate(gx, gy, gz, cx, cy, h, tz)
    lab = plate_to_lab(*w.tolist(), h)
    assert lab.loaded
    assert (lab.grf_x_n, lab.grf_y_n, lab.grf_z_n) == pytest.approx((gx, gy, gz))
    assert lab.cop_x_m == pytest.approx(cx, abs=1e-9)
    assert lab.cop_y_m == pytest.approx(cy, abs=1e-9)
    assert lab.free_moment_nm == pytest.approx(tz, abs=1e-9)


def test_array_conversion_matches_scalar() -> None:
    rng = np.random.default_rng(1)
    w = lab_to_plate(rng.normal(0, 20, 50), rng.normal(0, 10, 50), rng.uniform(0, 900, 50),
                     rng.normal(0, 0.05, 50), rng.normal(0, 0.03, 50), 0.01)
    arrays = plate_to_lab_arrays(w, 0.01)
    for i, row in enumerate(w.tolist()):
        lab = plate_to_lab(*row, 0.01)
        assert arrays["loaded"][i] == lab.loaded
        for key in ("grf_x_n", "grf_y_n", "grf_z_n", "cop_x_m", "cop_y_m", "free_moment_nm"):
            np.testing.assert_allclose(arrays[key][i], getattr(lab, key), equal_nan=True)
    fx, fy, _, _, _, mz = w.T
    assert np.allclose(free_moment(fx, fy, mz, 0.0, 0.0), mz)


# --- parser --------------------------------------------------------------------------


def test_parser_golden_stream_and_accounting() -> None:
    frames = data_frames(5)
    hello = fw.encode_hello(1000, H, "SN", "FP")
    status = fw.encode_status(Status.DEVICES_READY, 3, 7, "ok")
    stream = hello + status + b"".join(frames)
    messages, parser = parse(stream)
    assert isinstance(messages[0], HelloMessage)
    assert messages[1] == StatusMessage(3, 7, -50, "ok")
    assert [m.counter for m in messages[2:]] == list(range(5))
    assert parser.good_frames == 7 and parser.data_frames == 5
    assert parser.bad_frames == 0 and parser.skipped_bytes == 0


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(1, 97), min_size=1, max_size=30))
def test_parser_any_split(cuts) -> None:
    stream = b"".join(data_frames(20))
    parser = FrameParser()
    out: list = []
    pos = 0
    for cut in cuts:
        out += parser.feed(stream[pos : pos + cut])
        pos += cut
    out += parser.feed(stream[pos:])
    assert [m.counter for m in out] == list(range(20))
    assert parser.skipped_bytes == 0 and parser.pending_bytes == 0


@settings(max_examples=60, deadline=None)
@given(st.binary(max_size=200), st.binary(max_size=200))
def test_parser_resyncs_after_garbage(prefix, middle) -> None:
    frames = data_frames(6)
    stream = prefix + b"".join(frames[:3]) + middle + b"".join(frames[3:])
    messages, parser = parse(stream, chunk=13)
    assert [m.counter for m in messages] == list(range(6))
    assert parser.skipped_bytes == len(stream) - sum(len(f) for f in frames)


def test_parser_truncated_frame_then_good_frames() -> None:
    frames = data_frames(4)
    stream = frames[0] + frames[1][:30] + frames[2] + frames[3]
    messages, parser = parse(stream)
    assert [m.counter for m in messages] == [0, 2, 3]
    assert parser.skipped_bytes == 30
    # a frame cut at the end of the stream is counted as truncated on flush
    messages, parser = parse(frames[0] + frames[1][:20])
    assert [m.counter for m in messages] == [0]
    assert parser.truncated_frames == 1 and parser.skipped_bytes == 20


def test_parser_counts_crc_corruption() -> None:
    frames = data_frames(10)
    rng = np.random.default_rng(0)
    corrupted = []
    for i, frame in enumerate(frames):
        if i in (2, 5, 7):
            pos = int(rng.integers(19, len(frame)))  # inside payload or CRC
            frame = frame[:pos] + bytes((frame[pos] ^ 0x5A,)) + frame[pos + 1 :]
        corrupted.append(frame)
    messages, parser = parse(b"".join(corrupted), chunk=64)
    assert [m.counter for m in messages] == [0, 1, 3, 4, 6, 8, 9]
    assert parser.bad_crc == 3 and parser.bad_frames == 3
    assert parser.skipped_bytes == 3 * fw.DATA_FRAME_SIZE


def test_parser_counts_corrupt_header_and_skips_false_sync() -> None:
    frames = data_frames(3)
    bad_len = frames[1][:4] + b"\x1b" + frames[1][5:]  # DATA with a wrong length field
    stray = b"\xa5\x5a\x07garbage"  # sync followed by a wrong version byte
    messages, parser = parse(frames[0] + bad_len + stray + frames[2])
    assert [m.counter for m in messages] == [0, 2]
    assert parser.bad_header == 1 and parser.false_syncs == 1
    assert parser.bad_frames == 1


def test_parser_never_raises_on_random_bytes() -> None:
    rng = np.random.default_rng(5)
    for _ in range(50):
        blob = rng.integers(0, 256, 500, dtype=np.uint8).tobytes()
        blob = blob.replace(b"\x00\x00", b"\xa5\x5a\x01")  # plenty of plausible syncs
        messages, parser = parse(blob, chunk=37)
        assert parser.good_frames == len(messages)


def test_parser_keeps_a_split_sync_byte() -> None:
    frame = data_frames(1)[0]
    parser = FrameParser()
    assert parser.feed(b"junk" + frame[:1]) == []
    assert parser.pending_bytes == 1
    assert [m.counter for m in parser.feed(frame[1:])] == [0]
    assert parser.skipped_bytes == 4


def test_parser_bad_payload_with_valid_crc() -> None:
    # a STATUS whose text length exceeds the payload: CRC fine, payload malformed
    payload = b"\xd9\xfd\xff\xff\x09abc"
    frame = fw.encode_frame(fw.MessageType.STATUS, 0, 0, payload)
    messages, parser = parse(frame + data_frames(1)[0])
    assert [type(m) for m in messages] == [DataMessage]
    assert parser.bad_payload == 1


def test_parser_throughput() -> None:
    assert bench_parser(n_frames=20_000, repeats=3) >= 100_000
