"""Tests for the PulseSensor line codec and the host beat detector (devices.heart)."""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from devices.heart import pulsesensor as ps
from devices.heart.beats import detect_beats, synthetic_ppg
from devices.heart.pulsesensor import (
    PulseBpm,
    PulseIbi,
    PulseLineParser,
    PulsePlotterRow,
    PulseSignal,
)

# The exact bytes quoted in device-protocols.md (section 5, loop:// check).
GOLDEN_VISUALIZER = b"S512\r\nB72\r\nQ833\r\n"
GOLDEN_MESSAGES = [PulseSignal(512), PulseBpm(72), PulseIbi(0.833)]


def parse(data: bytes, **kwargs: object) -> tuple[list, PulseLineParser]:
    parser = PulseLineParser(**kwargs)  # type: ignore[arg-type]
    messages = parser.feed(data)
    messages += parser.flush()
    return messages, parser


# --- golden lines --------------------------------------------------------------------


def test_golden_visualizer_lines_decode() -> None:
    messages, parser = parse(GOLDEN_VISUALIZER)
    assert messages == GOLDEN_MESSAGES
    assert (parser.good_lines, parser.bad_lines, parser.skipped_bytes) == (3, 0, 0)


def test_golden_visualizer_lines_encode() -> None:
    assert ps.encode_signal(512) + ps.encode_beat(72, 0.833) == GOLDEN_VISUALIZER
    assert b"".join(ps.encode_message(m) for m in GOLDEN_MESSAGES) == GOLDEN_VISUALIZER
    assert ps.encode_bpm(72) == b"B72\r\n"
    assert ps.encode_ibi(0.8334) == b"Q833\r\n"  # whole milliseconds


def test_plotter_line() -> None:
    line = b"72,833,512\r\n"
    messages, _ = parse(line)
    assert messages == [PulsePlotterRow(bpm=72, ibi_s=0.833, signal=512)]
    assert ps.encode_plotter(72, 0.833, 512) == line
    assert ps.encode_message(messages[0]) == line
    assert parse(b"0,600,-3\n")[0] == [PulsePlotterRow(0, 0.6, -3)]  # after the timeout


# --- line handling -------------------------------------------------------------------


@pytest.mark.parametrize("ending", [b"\r\n", b"\n", b"\r", b"\n\r"])
def test_line_ending_variants(ending: bytes) -> None:
    data = ending.join([b"S512", b"B72", b"", b"Q833", b""])
    assert parse(data)[0] == GOLDEN_MESSAGES


def test_partial_lines_across_feeds() -> None:
    parser = PulseLineParser()
    assert parser.feed(b"S5") == []
    assert parser.pending_bytes == 2
    assert parser.feed(b"12\r") == [PulseSignal(512)]
    assert parser.feed(b"\nB7") == []
    assert parser.feed(b"2\r\nQ83") == [PulseBpm(72)]
    assert parser.feed(b"3\r\n") == [PulseIbi(0.833)]
    assert parser.bad_lines == 0


message_strategy = st.one_of(
    st.builds(PulseSignal, st.integers(-1024, 4095)),
    st.builds(PulseBpm, st.integers(0, 300)),
    st.builds(PulseIbi, st.integers(0, 3000).map(lambda ms: ms / 1000.0)),
    st.builds(
        PulsePlotterRow,
        st.integers(0, 300),
        st.integers(0, 3000).map(lambda ms: ms / 1000.0),
        st.integers(-1024, 4095),
    ),
)


@given(message=message_strategy)
def test_message_round_trip(message: ps.PulseMessage) -> None:
    assert parse(ps.encode_message(message))[0] == [message]


@given(
    messages=st.lists(message_strategy, max_size=30),
    cuts=st.lists(st.integers(0, 400), max_size=10),
    ending=st.sampled_from([b"\r\n", b"\n", b"\r"]),
)
def test_split_anywhere(messages: list, cuts: list[int], ending: bytes) -> None:
    stream = b"".join(ps.encode_message(m, line_ending=ending) for m in messages)
    bounds = [0, *sorted(min(cut, len(stream)) for cut in cuts), len(stream)]
    parser = PulseLineParser()
    received = []
    for start, stop in itertools.pairwise(bounds):
        received += parser.feed(stream[start:stop])
    assert received == messages
    assert parser.bad_lines == 0


@given(
    multi=st.lists(
        st.one_of(
            st.builds(PulseSignal, st.integers(0, 1023), st.integers(0, 11)),
            st.builds(PulseBpm, st.integers(0, 250), st.integers(0, 11)),
            st.builds(PulseIbi, st.integers(0, 3000).map(lambda ms: ms / 1000), st.integers(0, 11)),
        ),
        max_size=20,
    )
)
def test_multi_sensor_round_trip(multi: list) -> None:
    stream = b"".join(ps.encode_message(m, multi_sensor=True) for m in multi)
    assert parse(stream, multi_sensor=True)[0] == multi


def test_multi_sensor_letters() -> None:
    messages, _ = parse(b"a100\r\nC72\r\nN800\r\nl5\r\n", multi_sensor=True)
    assert messages == [PulseSignal(100, 0), PulseBpm(72, 2), PulseIbi(0.8, 1), PulseSignal(5, 11)]
    with pytest.raises(ValueError):
        ps.encode_message(PulseSignal(1, sensor=1))  # needs multi_sensor=True
    with pytest.raises(ValueError):
        ps.encode_message(PulseBpm(1, sensor=12), multi_sensor=True)


@pytest.mark.parametrize(
    "line",
    [b"S", b"S12x", b"S 1_0", b"B-5", b"Q+3", b"X100", b"1,2", b"1,2,3,4", b"-1,2,3", b"\xff\xfe"],
)
def test_malformed_lines_are_counted_not_raised(line: bytes) -> None:
    messages, parser = parse(b"S1\r\n" + line + b"\r\nS2\r\n")
    assert messages == [PulseSignal(1), PulseSignal(2)]
    assert parser.bad_lines == 1
    assert parser.skipped_bytes == len(line)


def test_startup_garbage_then_lines() -> None:
    garbage = b"\x00\xf0\x8f?Using software timer\r\n\xfe"
    messages, parser = parse(garbage + b"\r\n" + GOLDEN_VISUALIZER)
    assert messages == GOLDEN_MESSAGES
    assert parser.bad_lines == 2


def test_over_long_line_is_discarded_once() -> None:
    parser = PulseLineParser(max_line_length=64)
    received = []
    for _ in range(10):  # 200 bytes without a terminator, in pieces
        received += parser.feed(b"\xaa" * 20)
    received += parser.feed(b"\r\nS5\r\n")
    assert received == [PulseSignal(5)]
    assert (parser.bad_lines, parser.skipped_bytes) == (1, 200)
    messages, parser = parse(b"S" + b"1" * 100 + b"\r\nB60\r\n")  # long but terminated
    assert messages == [PulseBpm(60)]
    assert (parser.bad_lines, parser.skipped_bytes) == (1, 101)


@given(data=st.binary(max_size=300), chunk=st.integers(1, 50))
def test_arbitrary_bytes_never_raise(data: bytes, chunk: int) -> None:
    parser = PulseLineParser(max_line_length=32)
    for start in range(0, len(data), chunk):
        parser.feed(data[start : start + chunk])
    parser.flush()
    assert parser.skipped_bytes <= len(data)
    assert parser.pending_bytes == 0


def test_encoders_reject_impossible_values() -> None:
    with pytest.raises(ValueError):
        ps.encode_bpm(-1)
    with pytest.raises(ValueError):
        ps.encode_ibi(-0.5)
    with pytest.raises(TypeError):
        ps.encode_message("S5")  # type: ignore[arg-type]


# --- beat detection ------------------------------------------------------------------

FS = 500.0


def match_rates(beats: np.ndarray, onsets: np.ndarray, window_s: float) -> tuple[float, float]:
    """Sensitivity and positive predictivity, matching a beat in [onset, onset + window)."""
    lag = beats[:, None] - onsets[None, :]
    hit = (lag >= 0.0) & (lag < window_s)
    return float(hit.any(axis=0).mean()), float(hit.any(axis=1).mean())


@pytest.mark.parametrize("bpm", [60, 75, 90, 120, 150])
@pytest.mark.parametrize("noise_std", [0.05, 0.2])
def test_beats_of_synthetic_ppg(bpm: float, noise_std: float) -> None:
    signal, onsets = synthetic_ppg(60.0, FS, bpm, noise_std=noise_std, seed=bpm)
    beats = detect_beats(signal, FS)
    true_bpm = 60.0 / np.diff(onsets).mean()
    assert abs(60.0 / np.diff(beats).mean() - true_bpm) < 1.0
    sensitivity, predictivity = match_rates(beats, onsets, 0.5 * 60.0 / bpm)
    assert sensitivity == 1.0 and predictivity == 1.0
    assert np.all(np.diff(beats) > 0.3)


def test_beats_through_a_rate_step_and_a_finger_off_gap() -> None:
    slow, slow_onsets = synthetic_ppg(40.0, FS, 60, noise_std=0.1, seed=1)
    fast, fast_onsets = synthetic_ppg(40.0, FS, 120, noise_std=0.1, seed=2)
    off = 512.0 + 2.0 * np.random.default_rng(3).standard_normal(round(20 * FS))
    signal = np.concatenate([slow, fast, off, slow])
    onsets = np.concatenate([slow_onsets, fast_onsets + 40.0, slow_onsets + 100.0])
    beats = detect_beats(signal, FS)
    assert match_rates(beats, onsets, 0.25) == (1.0, 1.0)
    assert not np.any((beats > 81.0) & (beats < 99.0))


def test_beats_at_the_serial_report_rate() -> None:
    # S lines arrive at about 50 Hz; run the codec and the detector end to end.
    signal, onsets = synthetic_ppg(60.0, 50.0, 80, noise_std=0.05, seed=4)
    stream = b"".join(ps.encode_signal(int(value)) for value in signal)
    samples = [m.signal for m in PulseLineParser().feed(stream)]
    assert samples == signal.astype(int).tolist()
    beats = detect_beats(np.asarray(samples, dtype=float), 50.0)
    assert abs(60.0 / np.diff(beats).mean() - 60.0 / np.diff(onsets).mean()) < 1.0


def test_beats_edge_cases() -> None:
    assert detect_beats(np.full(5000, 512.0), FS).size == 0
    assert detect_beats(np.zeros(10), FS).size == 0
    with pytest.raises(ValueError):
        detect_beats(np.zeros((2, 1000)), FS)
    with pytest.raises(ValueError):
        detect_beats(np.zeros(1000), 0.0)
    with pytest.raises(ValueError):
        detect_beats(np.r_[np.zeros(1000), np.nan], FS)
    with pytest.raises(ValueError):
        detect_beats(np.zeros(1000), FS, band_hz=(8.0, 0.5))


def test_one_hour_at_500_hz_is_fast() -> None:
    signal, onsets = synthetic_ppg(3600.0, FS, 75, noise_std=0.1, seed=5)
    begin = time.perf_counter()
    beats = detect_beats(signal, FS)
    elapsed = time.perf_counter() - begin
    assert abs(beats.size - onsets.size) <= 1
    assert elapsed < 2.0  # target 1 s; loose so that a busy machine does not fail it
