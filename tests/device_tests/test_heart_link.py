"""Heart-rate driver <-> twin end to end (pty and socket://), PPG model, host beat detection."""

from __future__ import annotations

import contextlib
import itertools
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

from devices.bench_pairs import bench_pair
from devices.core import FaultPlan, MissingDependencyError, Sample
from devices.core import ScaledClock as CoreScaledClock
from devices.heart import factory
from devices.heart.beats import detect_beats
from devices.heart.driver import HeartRateDriver
from devices.heart.ppg import ADC_MAX, PpgConfig, PpgGenerator, pulse_shape
from devices.heart.pulsesensor import encode_beat, encode_signal
from devices.heart.twin import HeartRateTwin, PlaygroundDetector
from devices.serial_util import PortUnavailableError

FAST = {"backoff_initial_s": 0.05, "backoff_max_s": 0.2}


class ScaledClock:
    """A clock running ``speed`` times faster than real time (from a monotonic base)."""

    def __init__(self, speed: float) -> None:
        self.speed = speed
        self._mono0 = time.monotonic_ns()
        self._wall0 = time.time_ns()

    def now_ns(self) -> int:
        return self._wall0 + int((time.monotonic_ns() - self._mono0) * self.speed)

    def sleep_until(self, t_ns: int) -> None:
        delay = (t_ns - self.now_ns()) / 1e9 / self.speed
        if delay > 0:
            time.sleep(delay)


def wait_for(predicate: Callable[[], bool], timeout: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


@contextlib.contextmanager
def link(transport: str = "pty", *, clock: Any = None, driver: dict[str, Any] | None = None,
         **twin_options: Any) -> Iterator[tuple[HeartRateTwin, HeartRateDriver, list[Sample]]]:
    twin = HeartRateTwin(transport=transport, clock=clock, **twin_options)
    twin.start()
    samples: list[Sample] = []
    drv = HeartRateDriver("heart", twin.address, clock=clock, **{**FAST, **(driver or {})})
    try:
        drv.connect()
        drv.configure()
        drv.start(samples.append)
        yield twin, drv, samples
    finally:
        drv.close()
        twin.stop()


def stream(samples: list[Sample], name: str) -> list[Sample]:
    return [s for s in list(samples) if s.stream == name]


# --- waveform and on-device detector ----------------------------------------------------


def test_pulse_shape_has_a_systolic_peak_and_a_dicrotic_notch() -> None:
    phase = np.linspace(0.0, 1.0, 1001)
    wave = np.array([pulse_shape(p) for p in phase])
    peaks = [i for i in range(1, 1000) if wave[i - 1] < wave[i] >= wave[i + 1]]
    troughs = [i for i in range(1, 1000) if wave[i - 1] > wave[i] <= wave[i + 1]]
    assert len(peaks) == 2 and len(troughs) == 1  # systolic, diastolic; the notch between
    systolic, diastolic = peaks
    assert wave[systolic] == pytest.approx(1.0, abs=0.02) and wave[diastolic] < wave[systolic]
    assert systolic < troughs[0] < diastolic and wave[troughs[0]] < wave[diastolic]
    assert wave[0] < 0.05 and wave[-1] < 0.05


def test_ppg_generator_counts_rate_changes_and_artefacts() -> None:
    generator = PpgGenerator(PpgConfig(seed=3))
    signal = generator.generate(5000)
    assert signal.dtype.kind == "i" and signal.min() >= 0 and signal.max() <= ADC_MAX
    assert 150 < np.ptp(signal) < 500
    assert 60 / np.diff(detect_beats(signal, 500.0)).mean() == pytest.approx(72, abs=2)
    generator.set_heart_rate(120)
    generator.generate(10 * 500)
    onsets = np.array(generator.beat_onsets_s)
    intervals = np.diff(onsets[onsets > 10.0])
    assert intervals[0] > 0.6  # the rate changes smoothly, not at once
    assert 60 / intervals[-6:].mean() == pytest.approx(120, abs=6)
    assert generator.heart_rate_bpm == pytest.approx(120, abs=1)
    with pytest.raises(ValueError):
        generator.set_heart_rate(400)
    generator.finger_off = True
    assert generator.generate(1000).std() < 3
    quiet = PpgGenerator(PpgConfig(seed=1)).generate(15000)
    moving = PpgGenerator(PpgConfig(seed=1, motion_rate_hz=0.5)).generate(15000)
    assert np.abs(moving - quiet).max() > 50


def test_playground_detector_reports_bpm_and_times_out() -> None:
    detector = PlaygroundDetector()
    beats = [detector.process(int(v)) for v in PpgGenerator().generate(10 * 500)]
    assert sum(beats) >= 9 and detector.bpm == pytest.approx(72, abs=3)
    for _ in range(1300):  # 2.6 s without a beat
        detector.process(450)
    assert (detector.bpm, detector.ibi_ms) == (0, 600)


# --- end to end -------------------------------------------------------------------------


@pytest.mark.parametrize(("transport", "output_format"),
                         [("pty", "visualizer"), ("tcp", "plotter"), ("tcp", "visualizer"),
                          ("pty", "plotter")])
def test_stream_end_to_end(transport: str, output_format: str) -> None:
    with link(transport, output_format=output_format) as (_, drv, got):
        time.sleep(0.1)
        start = len(got)
        time.sleep(1.0)
        window = [s for s in got[start:] if s.stream == "ppg"]
    span_s = (window[-1].log_time_ns - window[0].log_time_ns) / 1e9
    assert (len(window) - 1) / span_s == pytest.approx(500, rel=0.05)
    assert np.all(np.diff([s.counter for s in window]) == 1)
    assert [s.counter for s in window] == [s.data["sample_index"] for s in window]
    publish = np.diff([s.publish_time_ns for s in window]) / 1e9
    # device times (index / rate) mapped to host time: evenly spaced up to offset updates
    assert np.all(publish > 0) and np.median(publish) == pytest.approx(0.002, abs=1e-9)
    assert publish == pytest.approx(0.002, abs=5e-4)
    assert all(s.log_time_ns > 0 for s in window)
    signal = np.array([s.data["signal_counts"] for s in window])
    assert 150 < np.ptp(signal) < 500 and signal.min() >= 0 and signal.max() <= ADC_MAX
    assert drv.stats.bad_frames == 0
    if output_format == "plotter":
        assert "bpm_device" in window[-1].data and "ibi_device_s" in window[-1].data


def test_host_bpm_matches_the_commanded_rate_over_12_s() -> None:
    """12 s of signal, 4 times faster than real time, through a pty."""
    clock = ScaledClock(4.0)
    with link("pty", clock=clock, bpm=72.0) as (twin, _, got):
        t0 = clock.now_ns()
        assert wait_for(lambda: clock.now_ns() - t0 > 12.5e9, timeout=8.0)
        beats = stream(got, "beat")
        device = stream(got, "device_beat")
        ppg_count = len(stream(got, "ppg"))
    assert ppg_count == pytest.approx(12.5 * 500, rel=0.1)
    ibis = np.array([b.data["ibi_s"] for b in beats if b.data["ibi_s"] is not None])
    assert len(beats) >= 10
    assert 60.0 / ibis.mean() == pytest.approx(72.0, abs=2.0)
    assert beats[-1].data["bpm_mean"] == pytest.approx(72.0, abs=3.0)
    times = np.array([b.data["beat_time_ns"] for b in beats])
    assert np.all(np.diff(times) > 0.3e9)  # each beat once: no duplicates across windows
    assert [b.publish_time_ns for b in beats] == list(times)
    # latency: edge guard 0.5 s to guard + analysis interval 1.5 s (+ transport); the first
    # analysis (after 4 s of signal) also reports the backlog
    # (clock time: a scheduling stall of the test process shows up multiplied by the speed, so
    # one outlier in ten is tolerated; the median must sit inside the window)
    steady = np.array([b.data["latency_s"] for b in beats[6:]])
    inside = (steady >= 0.45) & (steady <= 1.7)
    assert len(steady) and inside.mean() >= 0.9 and 0.45 <= np.median(steady) <= 1.7
    # the microcontroller's own detector, read from the B/Q lines
    assert len(device) >= 8 and twin.beats_reported >= len(device)
    assert np.median([d.data["bpm_device"] for d in device]) == pytest.approx(72, abs=3)
    assert all(d.data["ibi_device_s"] > 0.5 for d in device)


def test_host_beats_follow_a_rate_change_fed_directly() -> None:
    """No transport: bytes straight into the driver's parser (30 s of signal, fast)."""
    drv = HeartRateDriver("heart", "loop://")
    got: list[Sample] = []
    drv._sink = got.append
    generator = PpgGenerator(PpgConfig(seed=11))
    detector = PlaygroundDetector()
    t_ns = 0
    for second in range(30):
        if second == 12:
            generator.set_heart_rate(100)
        chunk = bytearray()
        for value in generator.generate(500).tolist():
            chunk += encode_signal(value)
            if detector.process(value):
                chunk += encode_beat(detector.bpm, detector.ibi_ms / 1000)
        t_ns += 1_000_000_000
        drv._on_bytes(bytes(chunk), t_ns)
    beats = stream(got, "beat")
    early = [b.data["bpm"] for b in beats if b.data["bpm"] and b.data["beat_time_ns"] < 11e9]
    late = [b.data["bpm"] for b in beats if b.data["bpm"] and b.data["beat_time_ns"] > 22e9]
    assert np.mean(early) == pytest.approx(72, abs=2)
    assert np.mean(late) == pytest.approx(100, abs=3)
    truth = np.array(generator.beat_onsets_s)
    assert len(beats) == pytest.approx(np.sum((truth > 0.2) & (truth < 29.0)), abs=2)


def test_corrupt_lines_are_counted_and_the_stream_continues() -> None:
    faults = FaultPlan(corrupt_prob=0.02, dropout_prob=0.01, jitter_s=0.003, seed=2)
    with link("pty", faults=faults) as (twin, drv, _):
        time.sleep(1.0)
        stats = drv.stats.summary()
    assert twin.injector.corrupted >= 5
    assert stats["bad_frames"] >= 0.8 * twin.injector.corrupted
    assert stats["skipped_bytes"] > 0
    assert stats["frames"] >= 0.9 * 500


@pytest.mark.parametrize("transport", ["pty", "tcp"])
def test_reconnects_after_unplug(transport: str) -> None:
    faults = FaultPlan(disconnect_after_s=0.3, reconnect_after_s=0.2)
    with link(transport, faults=faults) as (_, drv, got):
        assert wait_for(lambda: drv.stats.reconnects >= 1, timeout=4.0)
        after = len(got)
        assert wait_for(lambda: len(got) >= after + 100, timeout=2.0)
    ppg = stream(got, "ppg")
    gap = max(b.log_time_ns - a.log_time_ns for a, b in itertools.pairwise(ppg))
    assert 0.15e9 < gap < 2.5e9
    assert np.all(np.diff([s.counter for s in ppg]) == 1)  # the index keeps counting


def test_no_port_names_the_url() -> None:
    with pytest.raises(PortUnavailableError, match="ttyACM-missing"):
        HeartRateDriver("heart", "/dev/ttyACM-missing").connect()


def test_factory_builds_and_defers_missing_dependency(monkeypatch: pytest.MonkeyPatch) -> None:
    twin = factory.twin_from_config("heart", {"transport": "tcp", "format": "plotter",
                                              "bpm": 90, "ppg": {"noise_counts": 1.0},
                                              "faults": {"corrupt_prob": 0.1}})
    assert twin.output_format == "plotter" and twin.generator.target_bpm == 90
    assert twin.generator.config.noise_counts == 1.0 and twin.faults.corrupt_prob == 0.1
    drv = factory.driver_from_config("heart", {"port": "socket://127.0.0.1:1", "rate": 50})
    assert drv.fs == 50
    with pytest.raises(ValueError, match="unknown option"):
        factory.twin_from_config("heart", {"formt": "plotter"})
    monkeypatch.setitem(sys.modules, "serial", None)
    lazy = factory.driver_from_config("heart", {"url": "/dev/ttyACM0"})
    with pytest.raises(MissingDependencyError):
        lazy.connect()


def test_clock_skip_keeps_the_index_and_the_time_mapping() -> None:
    """An idle jump of the shared clock: no burst, no lost index, publish times follow."""
    clock = CoreScaledClock(8.0)
    with link("pty", clock=clock) as (twin, _, got):
        assert wait_for(lambda: len(stream(got, "ppg")) > 500, timeout=3.0)
        clock.skip(30_000_000_000)
        skipped_at = clock.now_ns()
        made = twin._n
        assert wait_for(lambda: len([s for s in stream(got, "ppg")
                                     if s.log_time_ns > skipped_at + 1e9]) > 200, timeout=3.0)
        made = twin._n - made
    ppg = stream(got, "ppg")
    assert np.all(np.diff([s.counter for s in ppg]) == 1)
    assert made < 1000  # about 1.4 s of samples, no burst for the 30 s skipped
    after = [s for s in ppg if s.log_time_ns > skipped_at + 0.5e9]
    assert after and all(abs(s.publish_time_ns - s.log_time_ns) < 0.2e9 for s in after)


def test_bench_pair_smoke() -> None:
    result = bench_pair("heart", 8.0, 2.0, warmup_s=0.4)
    assert result["drops"] == 0 and result["faults"] == []
    assert result["samples"] == pytest.approx(result["expected"], abs=20)
    assert result["cpu_s_per_sim_s"] > 0
