"""Tests of the force-plate stream processing: decimation, clock mapping, state machine."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from devices.forceplate.decimate import FirDecimator
from devices.forceplate.state import PlateState, PlateStateMachine
from devices.forceplate.timing import DeviceClockMap
from scenes_spec.forceplate_wire import Status

# --- decimation ----------------------------------------------------------------------


def run(dec: FirDecimator, x: np.ndarray, counters=None) -> list:
    out = []
    counters = range(len(x)) if counters is None else counters
    for c, v in zip(counters, x, strict=True):
        out += dec.push(int(c), int(c) * 1_000_000, (float(v),) * dec.channels)
    return out


def test_decimator_dc_gain_alignment_and_delay() -> None:
    dec = FirDecimator(1000.0, 100.0)
    assert dec.q == 10 and dec.numtaps == 161 and dec.delay_samples == 80
    out = run(dec, np.full(2000, 3.0))
    assert all(c % 10 == 0 for c, _, _ in out)
    assert out[0][0] == 80  # first output at the centre of the first full window
    assert out[0][1] == 80 * 1_000_000  # timestamp of the centre sample: delay compensated
    np.testing.assert_allclose([y for _, _, y in out], 3.0, rtol=1e-9)
    assert len(out) == (2000 - 161) // 10 + 1


def test_decimator_passes_sway_and_rejects_aliases() -> None:
    t = np.arange(5000) / 1000.0
    low = np.sin(2 * np.pi * 2.0 * t)  # 2 Hz sway: passes
    high = np.sin(2 * np.pi * 130.0 * t)  # would alias to 30 Hz: removed
    dec = FirDecimator(1000.0, 100.0, channels=1)
    out = run(dec, low + high)
    y = np.array([v[0] for _, _, v in out])
    c = np.array([c for c, _, _ in out])
    np.testing.assert_allclose(y, np.sin(2 * np.pi * 2.0 * c / 1000.0), atol=0.01)
    _, h = signal.freqz(dec.taps, worN=[50.0, 130.0], fs=1000.0)
    assert np.all(np.abs(h) < 10 ** (-40 / 20))


def test_decimator_fills_short_gaps_and_resets_on_long_ones() -> None:
    dec = FirDecimator(1000.0, 100.0, channels=1)
    counters = [c for c in range(600) if not 300 <= c < 305]  # 5 missing frames
    out = run(dec, np.ones(len(counters)), counters)
    assert dec.filled_frames == 5 and dec.resets == 0
    assert [c for c, _, _ in out] == list(range(80, 600 - 80, 10))
    run(dec, np.ones(10), range(5000, 5010))  # a jump longer than the filter: restart
    assert dec.resets == 1


def test_decimator_rejects_non_integer_ratio_and_passthrough() -> None:
    with pytest.raises(ValueError, match="integer multiple"):
        FirDecimator(250.0, 100.0)
    dec = FirDecimator(100.0, 100.0, channels=1)
    assert [y[0] for _, _, y in run(dec, np.arange(5.0))] == [0.0, 1.0, 2.0, 3.0, 4.0]


@pytest.mark.parametrize(("rate_in", "rate_out"), [(1000.0, 100.0), (1000.0, 1000.0),
                                                   (500.0, 100.0)])
@pytest.mark.parametrize("case", ["plain", "short_gap", "long_gap_and_repeat"])
def test_decimator_block_push_matches_sample_by_sample(rate_in: float, rate_out: float,
                                                       case: str) -> None:
    rng = np.random.default_rng(int(rate_in) + len(case))
    counters = [(2**32 - 700 + i) % 2**32 for i in range(3000)]  # wraps at 2**32
    if case == "short_gap":
        del counters[1200:1204]
    elif case == "long_gap_and_repeat":
        del counters[800:1500]
        counters.insert(2000, counters[1999])
    times = [10**15 + i * 10**6 + int(rng.integers(0, 1000)) for i in range(len(counters))]
    values = rng.normal(0.0, 100.0, (len(counters), 6))
    one, block = FirDecimator(rate_in, rate_out), FirDecimator(rate_in, rate_out)
    expected = []
    for i, (c, t) in enumerate(zip(counters, times, strict=True)):
        expected += [(i, *o) for o in one.push(c, t, tuple(values[i].tolist()))]
    got = []
    pos = 0
    while pos < len(counters):
        m = int(rng.integers(0, 300))
        got += [(pos + j, c, t, y) for j, c, t, y in block.push_block(
            counters[pos : pos + m], times[pos : pos + m], values[pos : pos + m])]
        pos += m
    assert [g[:3] for g in got] == [e[:3] for e in expected]
    for g, e in zip(got, expected, strict=True):
        np.testing.assert_array_equal(g[3], e[3])  # bit for bit
    assert (block.resets, block.filled_frames) == (one.resets, one.filled_frames)


# --- clock mapping -------------------------------------------------------------------


def test_clock_map_tracks_offset_and_drift() -> None:
    rng = np.random.default_rng(0)
    cmap = DeviceClockMap()
    offset = 1_700_000_000_000_000_000
    drift = 200e-6  # device clock 200 ppm fast
    errors = []
    for k in range(10_000):  # 10 s at 1 kHz
        true_host = offset + k * 1_000_000
        device = int(k * 1_000_000 * (1 + drift))
        delay = int(rng.exponential(300_000)) + 50_000  # 50 us floor + exponential
        mapped = cmap.update(device, true_host + delay)
        assert mapped <= true_host + delay
        if k > 3000:
            errors.append(mapped - true_host)
    errors = np.asarray(errors)
    assert np.abs(errors).max() < 200_000  # within 0.2 ms of the true sample time
    assert cmap.drift_ppm == pytest.approx(200.0, abs=20.0)


def test_clock_map_resets_on_a_device_clock_jump() -> None:
    cmap = DeviceClockMap()
    for k in range(100):
        cmap.update(10**12 + k * 10**6, 5 * 10**12 + k * 10**6)
    mapped = cmap.update(0, 5 * 10**12 + 100 * 10**6)  # device restarted at 0
    assert cmap.resets == 1
    assert mapped == 5 * 10**12 + 100 * 10**6


# --- state machine -------------------------------------------------------------------


def test_state_machine_follows_the_sdk_sequence() -> None:
    sm = PlateStateMachine()
    sm.on_event(PlateState.CONNECTING, 0, "tcp://x")
    seq = [Status.LOOKING_FOR_DEVICES, Status.INITIALIZING_DEVICES, Status.DEVICES_READY,
           Status.STREAM_SUCCESSFUL, Status.AUTOZERO_WORKING, Status.AUTOZERO_ZEROFOUND]
    states = []
    for t, code in enumerate(seq, 1):
        sm.on_status(code, t)
        states.append(sm.state)
    assert states[:4] == [PlateState.LOOKING_FOR_DEVICES, PlateState.INITIALIZING,
                          PlateState.READY, PlateState.STREAMING]
    assert states[4:] == [PlateState.STREAMING] * 2
    assert sm.autozero == "zero_found"
    assert sm.seen_statuses() == [int(c) for c in seq]
    assert sm.history[0].new is PlateState.CONNECTING


def test_state_machine_no_data_fault_latch_and_recovery() -> None:
    sm = PlateStateMachine()
    sm.on_status(Status.STREAM_SUCCESSFUL, 0)
    sm.on_status(Status.NO_DATA_RECEIVED, 1)
    assert sm.state is PlateState.NO_DATA
    sm.on_data(2)
    assert sm.state is PlateState.STREAMING
    sm.on_status(Status.DEVICE_HAS_FAULTED, 3)
    assert sm.state is PlateState.FAULTED
    sm.on_data(4)
    sm.on_status(Status.NO_DATA_RECEIVED, 5)
    sm.on_event(PlateState.NO_DATA, 6, "host watchdog")
    assert sm.state is PlateState.FAULTED  # latched
    sm.on_status(Status.DEVICES_READY, 7)
    assert sm.state is PlateState.READY
    sm.on_status(-9999, 8)  # unknown codes are recorded but change nothing
    assert sm.state is PlateState.READY and sm.seen_statuses()[-1] == -9999
    sm.on_event(PlateState.DISCONNECTED, 9, "eof")
    assert sm.state is PlateState.DISCONNECTED and sm.autozero is None
    assert not sm.wait_for(PlateState.STREAMING, 0.01)
