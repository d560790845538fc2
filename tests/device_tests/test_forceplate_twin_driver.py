"""End-to-end tests: ForcePlateTwin -> TCP (or pyserial socket://) -> ForcePlateDriver."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from devices.core import FaultPlan, MissingDependencyError, Sample, ScaledClock
from devices.forceplate.bench import bench_twin_driver, typical_stream
from devices.forceplate.calibration import Calibration, TareError
from devices.forceplate.codec import FrameParser, lab_to_plate
from devices.forceplate.driver import ForcePlateDriver
from devices.forceplate.factory import driver_from_config, twin_from_config
from devices.forceplate.sdk_bertec import BertecSdkDriver
from devices.forceplate.state import PlateState
from devices.forceplate.twin import DEFAULT_CHANNEL_OFFSETS, ForcePlateTwin, _Client
from devices.subject import SimulatedSubject, SubjectConfig
from scenes_spec.forceplate_wire import (
    DataMessage,
    Status,
    StatusMessage,
    encode_data,
    encode_status,
)

H = 0.015


class Collector:
    """Thread-safe sink that keeps every sample, by stream."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.samples: list[Sample] = []

    def __call__(self, sample: Sample) -> None:
        with self.lock:
            self.samples.append(sample)

    def stream(self, name: str) -> list[Sample]:
        with self.lock:
            return [s for s in self.samples if s.stream == name]


def wait_until(predicate: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


@pytest.fixture
def rig(request) -> Iterator[tuple[ForcePlateTwin, ForcePlateDriver, Collector]]:
    """A started twin and a streaming driver; ``request.param`` updates the twin options."""
    options = {"rate_hz": 1000.0, "surface_offset_m": H, "status_step_s": 0.005,
               "autozero_s": 0.02, "truth_frames": 5000}
    options.update(getattr(request, "param", {}) or {})
    faults = options.pop("faults", None)
    twin = ForcePlateTwin(faults=faults, **options)
    twin.start()
    sink = Collector()
    driver = ForcePlateDriver("forceplate", twin.address, reconnect_initial_s=0.02,
                              reconnect_max_s=0.2)
    try:
        driver.connect()
        driver.configure()
        driver.start(sink)
        assert driver.wait_for_state(PlateState.STREAMING, 3.0)
        yield twin, driver, sink
    finally:
        driver.close()
        twin.stop()


# --- throughput ----------------------------------------------------------------------


def test_1000hz_for_2s_without_drops() -> None:
    result = bench_twin_driver(rate_hz=1000.0, duration_s=2.0)
    assert result["frames_sent"] >= 1900
    assert result["drops"] == 0
    assert result["gaps"] == 0 and result["missed"] == 0
    assert result["bad_frames"] == 0 and result["skipped_bytes"] == 0
    assert result["measured_rate_hz"] == pytest.approx(1000.0, rel=0.02)
    assert result["decimated_frames"] >= 150  # 100 Hz stream minus the filter start-up
    assert result["log_times_monotonic"]
    assert 0 < result["cpu_s_per_sim_s"] < 1.0


def test_1000hz_on_a_clock_8x_faster_without_drops() -> None:
    result = bench_twin_driver(rate_hz=1000.0, duration_s=8.0, clock=ScaledClock(8.0))
    assert result["speed"] == 8.0
    assert result["frames_sent"] >= 7500
    assert result["drops"] == 0
    assert result["gaps"] == 0 and result["missed"] == 0
    assert result["bad_frames"] == 0 and result["skipped_bytes"] == 0
    assert result["measured_rate_hz"] == pytest.approx(1000.0, rel=0.05)  # clock time
    assert result["log_times_monotonic"]
    assert result["cpu_s_per_sim_s"] > 0  # measured about 0.04 (0.3 core at 8x)


@pytest.mark.parametrize("send_block_s", [0.01, 0.0])
def test_block_sending_keeps_every_frame_and_its_own_timestamp(send_block_s: float) -> None:
    twin = ForcePlateTwin(status_step_s=0.005, autozero=False, send_block_s=send_block_s)
    assert twin.block_frames == (10 if send_block_s else 1)
    twin.start()
    sink = Collector()
    driver = ForcePlateDriver("forceplate", twin.address, decimate_hz=None)
    try:
        driver.connect()
        driver.configure()
        driver.start(sink)
        assert driver.wait_for_state(PlateState.STREAMING, 3.0)
        assert wait_until(lambda: len(sink.stream("wrench")) >= 800, 5.0)
    finally:
        driver.close()
        twin.stop()
    wrench = sink.stream("wrench")
    counters = [s.counter for s in wrench]
    assert counters == list(range(counters[0], counters[0] + len(counters)))
    device = np.array([s.data["device_time_ns"] for s in wrench])
    assert np.all(np.diff(device) == 1_000_000)  # each frame keeps its own device time
    log = np.array([s.log_time_ns for s in wrench])
    publish = np.array([s.publish_time_ns for s in wrench])
    assert np.all(np.diff(log) >= 0) and np.all(publish <= log)
    assert np.median(np.diff(publish[-500:])) == pytest.approx(1_000_000, rel=0.05)
    if send_block_s:  # one write per 10 frames (a few partial blocks at connection)
        assert twin.data_writes <= twin.frames_sent / 10 + 10
        assert np.median(np.diff(log)) == 0  # a block arrives at once
    else:
        assert twin.data_writes > twin.frames_sent / 3


@pytest.mark.parametrize("rate_hz", [1000.0, 250.0])
def test_block_frames_are_the_array_maths_of_the_subject(rate_hz: float) -> None:
    """The per-frame Python maths of a block equals lab_to_plate + offsets + noise on arrays."""
    config = SubjectConfig(seed=3)
    twin = ForcePlateTwin(subject=SimulatedSubject(config), rate_hz=rate_hz, seed=5,
                          surface_offset_m=H, drift_ppm=300.0, device_time_origin_ns=10**12)

    class Sink:
        def sendall(self, data: bytes) -> None:
            pass

    client = _Client(Sink())  # type: ignore[arg-type]
    client.streaming = True
    twin._client = client
    subject, rng = SimulatedSubject(config), np.random.default_rng(5)
    steps_per_frame = int(1000 / rate_hz)
    k = 0
    for n in (1, 10, 7, 33, 10):
        ks, frames = twin._generate(k, k + n)
        frame = subject.advance(n * steps_per_frame)
        idx = np.arange(n) * steps_per_frame
        wrench = lab_to_plate(frame.grf_x[idx], frame.grf_y[idx], frame.grf_z[idx],
                              frame.cop_x[idx], frame.cop_y[idx], h=H)
        wrench += twin.channel_offsets + rng.standard_normal((n, 6)) * twin.noise
        assert ks == list(range(k, k + n))
        assert frames == [encode_data(j, twin.device_time_ns(j), row)
                          for j, row in zip(ks, wrench.tolist(), strict=True)]
        k += n
    with pytest.raises(ValueError, match="send_block_s"):
        ForcePlateTwin(send_block_s=-1.0)


def _stream_with_events() -> bytes:
    """Data frames with a status, a gap, unloaded frames, odd values and a counter wrap."""
    frames = [encode_data(i, i * 1_000_000, (4.0, -1.5, 667.0 - (200 <= i < 260) * 660.0,
                                             -2.0, 25.0, 0.3 + 1e-3 * i)) for i in range(400)]
    frames.insert(120, encode_status(int(Status.AUTOZERO_WORKING), 120, 120_000_000, "az"))
    del frames[300:304]  # a 4-frame gap
    frames.append(encode_data(2**32 - 3, 10**9, (float("nan"), 0.0, 800.0, 1.0, 2.0, 3.0)))
    wrap = [encode_data((2**32 - 2 + i) % 2**32, 10**9 + (i + 1) * 1_000_000,
                        (1.0, 2.0, 700.0, 0.5, -0.5, 0.1)) for i in range(30)]
    return b"".join(frames) + typical_stream(1) + b"".join(wrap) + typical_stream(600)


@pytest.mark.parametrize("chunk", [46, 460, 1000, 1 << 16])
def test_block_processing_gives_the_per_frame_samples(chunk: int) -> None:
    stream = _stream_with_events()
    calibration = {"scale": [1.01, 0.99, 1.0, 1.02, 0.98, 1.0],
                   "offset": [0.5, -0.2, 3.0, 0.01, -0.02, 0.0]}
    drivers = []
    for _ in range(2):
        driver = ForcePlateDriver("forceplate", "tcp://127.0.0.1:1",
                                  calibration=Calibration(**calibration))
        driver.setup_stream(1000.0, 0.015)
        collected = Collector()
        driver._sink = driver.guard_sink(collected)
        drivers.append((driver, collected, FrameParser()))
    (one, got_one, parser_one), (block, got_block, parser_block) = drivers
    for i, start in enumerate(range(0, len(stream), chunk)):
        host = 10**15 + i * 7_000_000
        data = stream[start : start + chunk]
        for msg in parser_one.feed(data):  # the previous dispatch: frame by frame
            if isinstance(msg, DataMessage):
                one.handle_data(msg, host)
            elif isinstance(msg, StatusMessage):
                one.handle_status(msg.code, msg.text, msg.counter, host)
        block._dispatch(parser_block.feed(data), host)
    assert len(got_one.samples) > 1000
    # streams, order, times and values (repr: exact floats, and NaN equals NaN)
    assert [repr(x) for x in got_block.samples] == [repr(x) for x in got_one.samples]
    assert block.stats.summary() == one.stats.summary()
    assert block.stats_decimated.frames == one.stats_decimated.frames > 50
    np.testing.assert_array_equal(block.raw_window(5000), one.raw_window(5000))
    assert repr(block.latest) == repr(one.latest)


def test_measured_rate_and_time_mapping(rig) -> None:
    twin, driver, sink = rig
    time.sleep(1.2)
    assert driver.stats.rate_hz(window_s=1.0) == pytest.approx(1000.0, rel=0.02)
    wrench = sink.stream("wrench")[-500:]
    for s in wrench:
        assert s.publish_time_ns <= s.log_time_ns
        # device time mapped to host time: close to when the twin scheduled the frame
        assert abs(s.publish_time_ns - twin.scheduled_time_ns(s.counter)) < 20_000_000
    counters = [s.counter for s in wrench]
    assert counters == list(range(counters[0], counters[0] + len(counters)))
    decimated = sink.stream("wrench_100hz")
    assert decimated and all(s.counter % 10 == 0 for s in decimated)
    info = sink.stream("info")[-1].data
    assert (info["rate_hz"], info["serial"]) == (1000.0, twin.serial)
    assert info["surface_offset_m"] == pytest.approx(H)
    assert driver.surface_offset_m == pytest.approx(H)


# --- physics and calibration ---------------------------------------------------------


def test_cop_and_grf_match_the_subject_after_tare(rig) -> None:
    twin, driver, sink = rig
    twin.step_off()
    assert wait_until(lambda: driver.latest is not None and not driver.latest["loaded"])
    time.sleep(0.6)
    record = driver.tare(window_s=0.5)
    np.testing.assert_allclose(record.offsets, DEFAULT_CHANNEL_OFFSETS, atol=0.1)
    assert sink.stream("calibration")[-1].data["history"][-1]["samples"] == 500
    twin.step_on()
    time.sleep(0.6)
    truth = twin.truth_by_counter()
    loaded = [s for s in sink.stream("wrench")[-400:] if s.data["loaded"]]
    assert len(loaded) > 300
    cop_err, grf_err = [], []
    for s in loaded:
        gx, gy, gz, cx, cy = truth[s.counter]
        d = s.data
        cop_err.append((d["cop_x_m"] - cx, d["cop_y_m"] - cy))
        grf_err.append((d["grf_x_n"] - gx, d["grf_y_n"] - gy, d["grf_z_n"] - gz))
    cop_err, grf_err = np.abs(cop_err), np.abs(grf_err)
    assert cop_err.max() < 1e-3  # within noise (0.25 N, 0.025 N m channel noise)
    assert cop_err.mean() < 2e-4
    assert grf_err.max() < 2.0 and grf_err.mean() < 0.5
    # the raw plate channels are what the bridge sent: Bertec z down, positive Fz
    assert loaded[-1].data["fz_plate_n"] > 600.0


def test_tare_refuses_when_loaded(rig) -> None:
    _, driver, _ = rig
    time.sleep(0.3)
    with pytest.raises(TareError, match="step off"):
        driver.tare(window_s=0.2)
    assert driver.calibration.history == []


def test_step_off_clears_loaded_within_a_few_frames(rig) -> None:
    twin, driver, sink = rig
    time.sleep(0.2)
    assert driver.latest is not None and driver.latest["loaded"]
    with twin.subject_lock:
        twin.subject.step_off()
        first_unloaded_counter = twin.next_counter
    assert wait_until(lambda: not driver.latest["loaded"], 2.0)
    wrench = sink.stream("wrench")
    first_off = next(s.counter for s in wrench if s.counter >= first_unloaded_counter - 5
                     and not s.data["loaded"])
    assert first_off - first_unloaded_counter <= 3
    assert driver.latest["cop_x_m"] is None and driver.latest["free_moment_nm"] is None
    assert abs(driver.latest["grf_z_n"]) < 15.0  # only offset and noise, before tare


# --- states, faults, reconnection ----------------------------------------------------


def test_status_sequence_is_observed(rig) -> None:
    _, driver, sink = rig
    expected = [Status.LOOKING_FOR_DEVICES, Status.INITIALIZING_DEVICES, Status.DEVICES_READY,
                Status.STREAM_SUCCESSFUL, Status.AUTOZERO_WORKING, Status.AUTOZERO_ZEROFOUND]
    assert wait_until(lambda: len(driver.machine.seen_statuses()) >= 6, 2.0)
    assert driver.machine.seen_statuses()[:6] == [int(c) for c in expected]
    assert driver.machine.autozero == "zero_found"
    names = [s.data["name"] for s in sink.stream("status")]
    assert "AUTOZERO_ZEROFOUND" in names


def test_no_data_and_fault_events(rig) -> None:
    twin, driver, sink = rig
    assert wait_until(lambda: len(sink.stream("wrench")) > 50, 2.0)
    twin.inject_no_data(0.3)
    assert driver.wait_for_state(PlateState.NO_DATA, 2.0)
    assert driver.wait_for_state(PlateState.STREAMING, 2.0)
    twin.inject_fault()
    assert driver.wait_for_state(PlateState.FAULTED, 2.0)
    n = len(sink.stream("wrench"))
    time.sleep(0.2)
    assert len(sink.stream("wrench")) - n < 5  # the faulted plate sends no data
    twin.clear_fault()
    assert driver.wait_for_state(PlateState.STREAMING, 2.0)
    codes = driver.machine.seen_statuses()
    assert Status.NO_DATA_RECEIVED in codes and Status.DEVICE_HAS_FAULTED in codes
    assert wait_until(lambda: driver.stats.gaps >= 2, 2.0)  # frames lost in both pauses


@pytest.mark.parametrize("rig", [{"faults": FaultPlan(disconnect_after_s=0.4,
                                                      reconnect_after_s=0.3)}],
                         indirect=True)
def test_reconnect_after_twin_disconnect(rig) -> None:
    twin, driver, sink = rig
    assert wait_until(lambda: driver.stats.reconnects >= 1, 5.0)
    assert driver.wait_for_state(PlateState.STREAMING, 3.0)
    n = len(sink.stream("wrench"))
    assert wait_until(lambda: len(sink.stream("wrench")) > n + 200, 3.0)
    assert twin.connections >= 2
    assert driver.stats.gaps >= 1 and driver.stats.missed >= 300  # the 0.3 s blackout
    states = [change.new for change in driver.machine.history]
    assert PlateState.DISCONNECTED in states
    twin.disconnect_client()  # on-demand disconnect: reconnects again
    assert wait_until(lambda: driver.stats.reconnects >= 2, 5.0)


@pytest.mark.parametrize("rig", [
    {"faults": FaultPlan(dropout_prob=0.02, corrupt_prob=0.02, jitter_s=0.002, seed=4)},
    {"faults": FaultPlan(dropout_prob=0.02, corrupt_prob=0.02, jitter_s=0.002, seed=4),
     "send_block_s": 0.0},
    {"faults": FaultPlan(dropout_prob=0.02, corrupt_prob=0.02, seed=5)},
], indirect=True)
def test_dropouts_and_corruption_are_counted(rig) -> None:
    twin, driver, _ = rig
    time.sleep(1.0)
    twin.stop()
    assert wait_until(lambda: driver.state is not PlateState.STREAMING, 3.0)
    assert twin.frames_dropped > 0 and twin.frames_corrupted > 0
    assert driver.stats.bad_frames + driver.stats.skipped_bytes > 0
    assert driver.stats.gaps > 0
    assert abs(driver.stats.missed - (twin.frames_dropped + twin.frames_corrupted)) <= 2


@pytest.mark.parametrize("rig", [{"faults": FaultPlan(stuck_after_s=0.2)}], indirect=True)
def test_stuck_values_keep_a_fresh_counter(rig) -> None:
    twin, _, sink = rig
    assert wait_until(lambda: twin.next_counter > 400, 3.0)
    time.sleep(0.1)
    tail = [s for s in sink.stream("wrench") if s.counter > 250][-50:]
    assert len(tail) == 50
    assert len({s.data["fz_plate_n"] for s in tail}) == 1  # frozen values
    assert [s.counter for s in tail] == list(range(tail[0].counter, tail[0].counter + 50))


def test_sink_errors_do_not_stop_the_stream_and_threads_end() -> None:
    twin = ForcePlateTwin(status_step_s=0.005, autozero=False)
    twin.start()
    calls = []

    def bad_sink(sample: Sample) -> None:
        calls.append(sample)
        raise RuntimeError("recorder full")

    driver = ForcePlateDriver("forceplate", twin.address)
    driver.connect()
    driver.configure()
    driver.start(bad_sink)
    try:
        assert wait_until(lambda: driver.stats.frames > 200, 3.0)
        assert driver.sink_errors >= 200 and "recorder full" in driver.last_sink_error
    finally:
        driver.close()
        twin.stop()
    names = [t.name for t in threading.enumerate()]
    assert not [n for n in names if n.startswith("forceplate-")]


def test_serial_url_transport_and_drift() -> None:
    twin = ForcePlateTwin(rate_hz=500.0, drift_ppm=300.0, device_time_origin_ns=10**12,
                          status_step_s=0.005, autozero=False)
    twin.start()
    sink = Collector()
    url = twin.address.replace("tcp://", "socket://")
    driver = ForcePlateDriver("forceplate", url, decimate_hz=None, rate_hz=500.0)
    try:
        driver.connect()
        driver.configure()
        driver.start(sink)
        assert driver.wait_for_state(PlateState.STREAMING, 3.0)
        assert wait_until(lambda: len(sink.stream("wrench")) >= 300, 3.0)
    finally:
        driver.close()
        twin.stop()
    wrench = sink.stream("wrench")
    assert driver.stats.gaps == 0
    assert wrench[-1].data["device_time_ns"] > 10**12
    assert sink.stream("wrench_100hz") == []


# --- configuration and the SDK backend -----------------------------------------------


def test_factory_builds_twin_and_driver() -> None:
    subject = SimulatedSubject(SubjectConfig(seed=3))
    twin = twin_from_config("forceplate", {"rate_hz": 250, "surface_offset_m": 0.01,
                                           "faults": {"dropout_prob": 0.0},
                                           "channel_offsets": [0, 0, 0, 0, 0, 0]},
                            subject=subject)
    assert twin.subject is subject and twin.rate_hz == 250.0
    driver = driver_from_config("forceplate", {"url": "tcp://127.0.0.1:9", "rate_hz": 250,
                                               "decimate_hz": 50, "offsets": [1] * 6})
    assert isinstance(driver, ForcePlateDriver)
    assert driver.calibration.offset.tolist() == [1.0] * 6
    with pytest.raises(ValueError, match="unknown"):
        driver_from_config("forceplate", {"url": "tcp://x:1", "rate": 1000})
    with pytest.raises(ValueError, match="url"):
        driver_from_config("forceplate", {})
    with pytest.raises(ValueError, match="backend"):
        driver_from_config("forceplate", {"backend": "amti"})
    with pytest.raises(ValueError, match="unknown"):
        twin_from_config("forceplate", {"rates": 1})
    built = twin_from_config("forceplate", {"subject": {"seed": 9, "gait": "kneeling"}})
    assert built.subject.config.gait == "kneeling"


def test_driver_connect_errors_are_device_errors() -> None:
    from devices.core import DeviceError

    driver = ForcePlateDriver("forceplate", "tcp://127.0.0.1:1", connect_timeout_s=0.5)
    with pytest.raises(DeviceError, match="cannot open"):
        driver.connect()
    assert driver.state is PlateState.DISCONNECTED


def test_bertec_sdk_missing_library() -> None:
    driver = driver_from_config("forceplate", {"backend": "bertec-sdk"})
    assert isinstance(driver, BertecSdkDriver)
    with pytest.raises(MissingDependencyError, match="Bertec Device SDK"):
        driver.connect()
    missing = BertecSdkDriver("forceplate", library_path="/nonexistent/libBertecDevice.so")
    with pytest.raises(MissingDependencyError, match="no such file"):
        missing.connect()
