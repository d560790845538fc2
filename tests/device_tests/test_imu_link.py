"""IMU driver <-> twin end to end over real pyserial (pty and socket://), both generations."""

from __future__ import annotations

import contextlib
import itertools
import math
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

from devices.bench_pairs import bench_pair
from devices.core import DeviceError, FaultPlan, MissingDependencyError, Sample, ScaledClock
from devices.imu import factory
from devices.imu.driver import (
    ImuDriver,
    NoAckError,
    quat_to_matrix,
    tilt_quaternion,
    world_acceleration,
)
from devices.imu.lpbus import STANDARD_GRAVITY_MPS2 as G
from devices.imu.lpbus import Command, CommandV1
from devices.imu.twin import ImuTwin, LatestFrameSource, SubjectChestSource
from devices.serial_util import PortUnavailableError
from devices.subject import SimulatedSubject

FAST = {"settle_s": 0.0, "ack_timeout_s": 0.15, "backoff_initial_s": 0.05,
        "backoff_max_s": 0.2}


def wait_for(predicate: Callable[[], bool], timeout: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


@contextlib.contextmanager
def link(transport: str = "pty", *, driver: dict[str, Any] | None = None,
         **twin_options: Any) -> Iterator[tuple[ImuTwin, ImuDriver, list[Sample]]]:
    """A started twin and a streaming driver connected to it; samples land in the list."""
    twin = ImuTwin(transport=transport, **twin_options)
    twin.start()
    samples: list[Sample] = []
    drv = ImuDriver("imu", twin.address, **{**FAST, **(driver or {})})
    try:
        drv.connect()
        drv.configure()
        drv.start(samples.append)
        yield twin, drv, samples
    finally:
        drv.close()
        twin.stop()


def collect(samples: list[Sample], seconds: float, warmup: float = 0.1) -> list[Sample]:
    time.sleep(warmup)
    start = len(samples)
    time.sleep(seconds)
    return samples[start:]


def measured_rate(window: list[Sample]) -> float:
    span = window[-1].log_time_ns - window[0].log_time_ns
    return (len(window) - 1) * 1e9 / span


# --- orientation maths ------------------------------------------------------------------


def test_tilt_quaternion_follows_the_lab_sign_conventions() -> None:
    rows = quat_to_matrix(tilt_quaternion(0.1, 0.0))  # leaning backwards
    sensor_up = (rows[0][2], rows[1][2], rows[2][2])
    assert sensor_up[0] == pytest.approx(-math.sin(0.1)) and sensor_up[1] == pytest.approx(0)
    rows = quat_to_matrix(tilt_quaternion(0.0, 0.1))  # leaning to the right (-y)
    assert rows[1][2] == pytest.approx(-math.sin(0.1)) and rows[0][2] == pytest.approx(0)


@pytest.mark.parametrize(("pitch", "roll"), [(0.0, 0.0), (0.2, 0.0), (-0.1, 0.15), (0.3, -0.2)])
def test_world_acceleration_removes_gravity_and_tilt(pitch: float, roll: float) -> None:
    quat = tilt_quaternion(pitch, roll)
    rows = np.array(quat_to_matrix(quat))
    lab_acc = np.array([0.4, -0.25, 0.1])
    specific = rows.T @ (lab_acc + np.array([0.0, 0.0, G]))  # what the sensor measures
    assert np.linalg.norm(rows.T @ [0.0, 0.0, G]) == pytest.approx(G)
    ap, ml, vert = world_acceleration(specific, quat)
    # AP is the horizontal projection of the sensor x axis: the lab x axis for a pure pitch
    # or roll, turned by a second-order heading (~ pitch * roll) when both are present
    heading = math.atan2(rows[1, 0], rows[0, 0])
    assert abs(heading) <= abs(pitch * roll) * 1.1
    c, s = math.cos(heading), math.sin(heading)
    expected = (c * lab_acc[0] + s * lab_acc[1], -s * lab_acc[0] + c * lab_acc[1], lab_acc[2])
    assert (ap, ml, vert) == pytest.approx(expected, abs=1e-9)
    assert world_acceleration(rows.T @ [0.0, 0.0, G], quat) == pytest.approx((0, 0, 0),
                                                                               abs=1e-9)


def test_world_acceleration_is_heading_free() -> None:
    yaw = (math.cos(0.6), 0.0, 0.0, math.sin(0.6))  # sensor turned 69 degrees about z
    ap, ml, _ = world_acceleration((1.0, 0.0, G), yaw)
    assert (ap, ml) == pytest.approx((1.0, 0.0))  # forwards is the sensor's own x axis
    assert math.isnan(world_acceleration((0, 0, G), tilt_quaternion(math.pi / 2, 0))[0])


# --- end to end -------------------------------------------------------------------------


@pytest.mark.parametrize(("transport", "generation", "rate"),
                         [("pty", "v1", 100), ("pty", "v0", 200), ("tcp", "v1", 100),
                          ("tcp", "v0", 100)])
def test_stream_end_to_end(transport: str, generation: str, rate: int) -> None:
    with link(transport, generation=generation, driver={"rate_hz": rate}) as (twin, drv, got):
        window = collect(got, 1.2)
        info = drv.info
    assert info["generation"] == generation
    assert info["model"] == twin.model and info["serial_number"] == "TWIN-0001"
    assert twin.settings.rate_hz == rate and twin.settings.mask == info["transmit_mask"]
    assert measured_rate(window) == pytest.approx(rate, rel=0.05)
    assert drv.stats.rate_hz() == pytest.approx(rate, rel=0.05)
    # host time and device counter on every sample; the counter steps by 1 / (rate tick)
    step = {"v1": round(1 / (rate * 0.002)), "v0": round(1 / (rate * 0.0025))}[generation]
    counters = np.array([s.counter for s in window])
    assert np.all(np.diff(counters) == step)
    assert [s.counter for s in window] == [s.data["timestamp_ticks"] for s in window]
    log_times = np.array([s.log_time_ns for s in window])
    assert np.all(np.diff(log_times) >= 0) and abs(log_times[-1] - time.time_ns()) < 5e9
    publish = np.diff([s.publish_time_ns for s in window]) / 1e9
    # device clock mapped to host: evenly spaced; the offset estimate may step now and then
    # when a block arrives with less delay than any before (a loaded machine), so allow a few
    assert np.median(publish) == pytest.approx(1 / rate, abs=2e-4)
    assert np.mean(np.abs(publish - 1 / rate) <= 2e-3) >= 0.95
    assert drv.stats.bad_frames == 0 and drv.stats.gaps == 0
    # SI units: m/s^2 (not g), gravity on the vertical axis at rest; rad/s
    acc = np.array([[s.data[f"acc_{a}_mps2"] for a in "xyz"] for s in window])
    assert np.linalg.norm(acc, axis=1).mean() == pytest.approx(G, abs=0.05)
    assert acc[:, 2].mean() == pytest.approx(G, abs=0.1)
    gyr = np.array([[s.data[f"gyr_{a}_rads"] for a in "xyz"] for s in window])
    assert np.abs(gyr).max() < 0.1
    quat = np.array([[s.data[f"quat_{c}"] for c in "wxyz"] for s in window])
    assert np.linalg.norm(quat, axis=1) == pytest.approx(1.0, abs=1e-5)
    horizontal = np.array([[s.data["acc_ap_mps2"], s.data["acc_ml_mps2"]] for s in window])
    assert np.abs(horizontal.mean(axis=0)).max() < 0.05  # quiet stance, gravity removed


def test_world_frame_keys_recover_the_chest_acceleration() -> None:
    chest = LatestFrameSource()
    chest.push({"chest_acc_x": 0.5, "chest_acc_y": -0.3, "chest_acc_z": 0.0,
                "trunk_pitch": 0.08, "trunk_roll": -0.05})
    with link(source=chest, acc_noise_mps2=0.0, gyr_noise_rads=0.0) as (_, _, got):
        assert wait_for(lambda: len(got) >= 20)
    ap = np.array([s.data["acc_ap_mps2"] for s in got])
    ml = np.array([s.data["acc_ml_mps2"] for s in got])
    vert = np.array([s.data["acc_vert_mps2"] for s in got])
    # within the second-order heading of a combined pitch and roll (0.08 * 0.05 rad)
    assert ap == pytest.approx(0.5, abs=3e-3)
    assert ml == pytest.approx(-0.3, abs=3e-3)
    assert vert == pytest.approx(0.0, abs=1e-3)
    assert got[-1].data["acc_x_mps2"] != pytest.approx(0.5, abs=0.01)  # tilted sensor frame


def test_twin_reads_a_shared_subject_without_advancing_it() -> None:
    callers: list[str] = []

    class Spy(SimulatedSubject):
        def advance(self, steps: int):  # type: ignore[override]
            callers.append(threading.current_thread().name)
            return super().advance(steps)

    subject = Spy()  # owned by another twin (here: the test thread)
    chest = LatestFrameSource()
    assert factory.twin_from_config("imu", {"transport": "pty"}, subject=chest).source is chest
    with link(source=chest) as (_, _, got):
        for _ in range(20):  # the owner advances the subject and publishes its frames
            chest.push(subject.advance(10))
            time.sleep(0.01)
        assert wait_for(lambda: len(got) >= 15)
    assert chest.pushes == 20
    assert set(callers) == {threading.current_thread().name}  # never the twin's thread
    ap = np.array([s.data["acc_ap_mps2"] for s in got[-10:]])
    assert np.all(np.isfinite(ap)) and np.abs(ap).max() < 1.0


def test_private_subject_source_sways() -> None:
    source = SubjectChestSource()
    with link(source=source, acc_noise_mps2=0.0) as (_, _, got):
        window = collect(got, 0.8)
    ap = np.array([s.data["acc_ap_mps2"] for s in window])
    ml = np.array([s.data["acc_ml_mps2"] for s in window])
    assert 0.005 < ap.std() < 1.0 and 0.005 < ml.std() < 1.0
    assert source.subject.t_ns > 0.5e9  # advanced to the twin's clock


# --- faults and failures ----------------------------------------------------------------


def test_corrupt_bytes_are_counted_and_the_stream_continues() -> None:
    faults = FaultPlan(corrupt_prob=0.1, dropout_prob=0.05, jitter_s=0.002, seed=5)
    with link("pty", faults=faults) as (twin, drv, got):
        window = collect(got, 1.2)
        stats = drv.stats.summary()
    assert twin.injector.corrupted >= 5 and stats["bad_frames"] >= 0.6 * twin.injector.corrupted
    assert stats["skipped_bytes"] > 0
    assert stats["gaps"] >= 1 and stats["missed"] >= twin.injector.dropped * 0.5
    assert len(window) >= 0.8 * 120
    assert all(np.isfinite(s.data["acc_z_mps2"]) for s in window)


def test_stuck_values_repeat_with_fresh_counters() -> None:
    with link("pty", faults=FaultPlan(stuck_after_s=0.3)) as (_, _, got):
        time.sleep(0.5)
        window = collect(got, 0.3, warmup=0.0)
    assert len({s.data["acc_x_mps2"] for s in window}) == 1
    assert np.all(np.diff([s.counter for s in window]) == 5)


@pytest.mark.parametrize("transport", ["pty", "tcp"])
def test_reconnects_after_unplug(transport: str) -> None:
    faults = FaultPlan(disconnect_after_s=0.4, reconnect_after_s=0.3)
    with link(transport, faults=faults) as (twin, drv, got):
        assert wait_for(lambda: drv.stats.reconnects >= 1, timeout=4.0)
        after = len(got)
        assert wait_for(lambda: len(got) >= after + 30, timeout=2.0)
        assert drv.link_state == "streaming"
    assert twin.injector.disconnects == 1
    # start-up re-run against the power-cycled sensor: command mode, set-up, stream mode
    assert twin.commands_received.count(Command.GOTO_COMMAND_MODE) >= 2
    assert twin.commands_received.count(CommandV1.SET_STREAM_FREQ) >= 2
    assert twin.commands_received.count(Command.GOTO_STREAM_MODE) >= 2
    gap = max(b.log_time_ns - a.log_time_ns for a, b in itertools.pairwise(got))
    assert 0.25e9 < gap < 2.5e9
    counters = [s.counter for s in got]
    assert any(b < a for a, b in itertools.pairwise(counters))  # the device rebooted


def test_no_ack_is_reported_distinctly_from_no_port() -> None:
    twin = ImuTwin(silent=True)
    twin.start()
    try:
        drv = ImuDriver("imu", twin.address, baudrate=115200, ack_retries=2, **{
            **FAST, "ack_timeout_s": 0.1})
        with pytest.raises(NoAckError) as info:
            drv.connect()
    finally:
        twin.stop()
    message = str(info.value)
    assert "ACK" in message and drv.url in message and "imu" in message
    assert not isinstance(info.value, PortUnavailableError)
    assert drv.port is None  # the port was closed again


@pytest.mark.parametrize("url", ["/dev/ttyEXOLAB-missing", "socket://127.0.0.1:9"])
def test_no_port_names_the_url(url: str) -> None:
    with pytest.raises(PortUnavailableError) as info:
        ImuDriver("imu", url, **FAST).connect()
    assert url in str(info.value) and "ACK" not in str(info.value)


def test_auto_baud_probe_finds_the_sensor_baud() -> None:
    driver = {"baudrate": None, "ack_timeout_s": 0.1, "ack_retries": 1}
    with link("pty", baudrate=115200, driver=driver) as (_, drv, got):
        assert drv.baudrate_in_use == 115200
        assert wait_for(lambda: len(got) >= 10)
    assert drv.stats.bad_frames == 0  # garbage seen while probing is not stream damage


def test_unsupported_rate_is_refused_before_streaming() -> None:
    twin = ImuTwin(generation="v1")
    twin.start()
    try:
        drv = ImuDriver("imu", twin.address, rate_hz=200, **FAST)
        with pytest.raises(DeviceError, match=r"200 Hz.*\(5, 10, 50, 100, 500\)"), drv:
            pass
    finally:
        twin.stop()


# --- factory ----------------------------------------------------------------------------


def test_factory_builds_and_defers_missing_dependency(monkeypatch: pytest.MonkeyPatch) -> None:
    twin = factory.twin_from_config("imu", {"transport": "tcp", "generation": "v0", "rate": 50,
                                            "faults": {"dropout_prob": 0.1}})
    assert twin.generation.value == "v0" and twin.faults.dropout_prob == 0.1
    drv = factory.driver_from_config("imu", {"port": "socket://127.0.0.1:1", "rate": 50,
                                             "baudrate": "auto", "generation": "auto"})
    assert drv.rate_hz == 50 and drv.requested_baudrate is None
    assert drv.configured_generation is None
    subject_twin = factory.twin_from_config("imu", {}, subject=SimulatedSubject())
    assert isinstance(subject_twin.source, SubjectChestSource)
    with pytest.raises(ValueError, match="unknown option"):
        factory.driver_from_config("imu", {"url": "x", "rat": 5})
    with pytest.raises(ValueError, match="url"):
        factory.driver_from_config("imu", {})
    monkeypatch.setitem(sys.modules, "serial", None)
    lazy = factory.driver_from_config("imu", {"url": "/dev/ttyUSB0"})  # builds fine
    with pytest.raises(MissingDependencyError, match="pyserial"):
        lazy.connect()


# --- output in blocks, clock skips, benchmark --------------------------------------------


def test_frames_of_a_write_block_keep_their_own_time_and_kinematics() -> None:
    with link(acc_noise_mps2=0.0, gyr_noise_rads=0.0, write_block_s=0.05) as (_, drv, got):
        window = collect(got, 0.4)
    assert drv.stats.gaps == 0 and drv.stats.bad_frames == 0
    # five frames per write: they arrive together (one read) ...
    assert len({s.log_time_ns for s in window}) <= len(window) / 3
    # ... each with its own device time (evenly mapped) and its own sway sample
    publish = np.diff([s.publish_time_ns for s in window]) / 1e9
    assert np.median(publish) == pytest.approx(0.01, abs=1e-6)
    quat_x = [s.data["quat_x"] for s in window]
    assert all(a != b for a, b in itertools.pairwise(quat_x))


def test_clock_skip_leaves_no_counter_gap() -> None:
    clock = ScaledClock(4.0)
    twin = ImuTwin(clock=clock)
    twin.start()
    got: list[Sample] = []
    drv = ImuDriver("imu", twin.address, clock=clock, **FAST)
    try:
        drv.connect()
        drv.configure()
        drv.start(got.append)
        assert wait_for(lambda: len(got) >= 40)
        clock.skip(30_000_000_000)
        skipped_at = clock.now_ns()
        assert wait_for(lambda: len([s for s in got if s.log_time_ns > skipped_at + 1e9]) > 20)
    finally:
        drv.close()
        twin.stop()
    assert drv.stats.gaps == 0 and drv.stats.missed == 0
    after = [s for s in got if s.log_time_ns > skipped_at + 0.5e9]
    assert after and all(abs(s.publish_time_ns - s.log_time_ns) < 0.2e9 for s in after)


def test_bench_pair_smoke() -> None:
    result = bench_pair("imu", 8.0, 4.0, warmup_s=0.4)
    assert result["drops"] == 0 and result["faults"] == []
    assert result["samples"] == pytest.approx(result["expected"], abs=8)
