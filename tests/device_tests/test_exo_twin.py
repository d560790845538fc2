"""Driver <-> controller twin end to end, on real python-can ``virtual`` buses.

Every test gets its own channel name (uuid), so buses never see each other's frames.
"""

from __future__ import annotations

import math
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import can
import numpy as np
import pytest

from biomech.exo import stiffness_torque
from devices.core import DeviceError, FaultPlan, MissingDependencyError, Sample
from devices.exo.bench import bench_twin_loop
from devices.exo.codec import (
    ControllerState,
    ControllerStatus,
    FaultCode,
    HostCommand,
    HostHeartbeat,
    Leg,
    Mode,
    encode,
)
from devices.exo.driver import ExoDriver
from devices.exo.factory import driver_from_config, twin_from_config
from devices.exo.safety import CommandRefused, ExoLimits
from devices.exo.twin import ControllerConfig, ExoControllerTwin

TORQUE_LSB = 0.08
ANGLE_LSB = 0.0005


def wait_for(predicate: Callable[[], object], timeout: float = 1.0,
             interval: float = 0.002) -> object:
    """Poll ``predicate`` until truthy; fail after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"condition not met within {timeout} s")
        time.sleep(interval)


@dataclass
class Rig:
    twin: ExoControllerTwin
    driver: ExoDriver
    samples: list[Sample] = field(default_factory=list)

    def stream(self, name: str, since_ns: int = 0) -> list[Sample]:
        return [s for s in list(self.samples) if s.stream == name and s.log_time_ns >= since_ns]

    def torque(self, leg: Leg = Leg.LEFT) -> float:
        return self.twin.leg_state(leg).torque_measured_nm

    def active(self, k_r: float = 50.0) -> None:
        self.driver.enable()
        self.driver.set_gains(k_r=k_r)
        self.driver.set_mode(Mode.STIFFNESS)


def _channel() -> str:
    return f"exo-test-{uuid.uuid4().hex}"


def make_rig(*, limits: ExoLimits | None = None, faults: FaultPlan | None = None,
             gait: str | None = None, ack_timeout_s: float = 0.25, subject: object = None,
             config: ControllerConfig | None = None) -> Rig:
    channel = _channel()
    twin = ExoControllerTwin("exo", channel=channel, faults=faults, config=config,
                             subject=subject)  # type: ignore[arg-type]
    twin.start()
    driver = ExoDriver("exo", interface="virtual", channel=twin.address, limits=limits,
                       gait=gait, ack_timeout_s=ack_timeout_s)  # type: ignore[arg-type]
    rig = Rig(twin, driver)
    driver.connect()
    driver.configure()
    driver.start(rig.samples.append)
    return rig


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = make_rig()
    yield r
    r.driver.close()
    r.twin.stop()


@pytest.fixture
def rig_factory() -> Iterator[Callable[..., Rig]]:
    rigs: list[Rig] = []

    def factory(**kwargs: object) -> Rig:
        r = make_rig(**kwargs)  # type: ignore[arg-type]
        rigs.append(r)
        return r

    yield factory
    for r in rigs:
        r.driver.close()
        r.twin.stop()


# --------------------------------------------------------------------------- basics
def test_enable_mode_gains_end_to_end(rig: Rig) -> None:
    state = rig.driver.enable()
    assert state.state == ControllerState.ENABLED and state.mode == Mode.OFF
    assert state.acknowledged and state.ack_latency_s < 0.1
    state = rig.driver.set_gains(k_r=50.0, k_p=40.0, k_d=2.0, gamma=0.5)
    assert state.gains.k_r == pytest.approx(50.0) and state.gains.gamma == pytest.approx(0.5)
    assert rig.twin.gains.k_r == pytest.approx(50.0)
    state = rig.driver.set_mode(Mode.STIFFNESS)
    assert state.state == ControllerState.ENABLED and state.mode == Mode.STIFFNESS
    assert rig.twin.mode == Mode.STIFFNESS
    state = rig.driver.set_mode("transparent")
    assert state.mode == Mode.TRANSPARENT
    state = rig.driver.disable()
    assert state.state == ControllerState.DISABLED and state.mode == Mode.OFF


def test_telemetry_arrives_at_the_configured_rate(rig: Rig) -> None:
    t0 = rig.driver.clock.now_ns()
    time.sleep(0.5)
    for stream in ("telemetry_left", "telemetry_right"):
        samples = rig.stream(stream, t0)
        rate = (len(samples) - 1) / ((samples[-1].log_time_ns - samples[0].log_time_ns) / 1e9)
        assert rate == pytest.approx(200.0, rel=0.1), stream
        assert rig.driver.stream_stats[stream].gaps == 0
        assert samples[-1].data["leg"] == stream.split("_")[1]
        assert abs(samples[-1].publish_time_ns - samples[-1].log_time_ns) < 50e6
    status = rig.stream("status", t0)
    assert 7 <= len(status) <= 14  # 20 Hz
    assert rig.driver.codec_stats["bad"] == 0


def test_torque_follows_stiffness_law_with_clamp(rig: Rig) -> None:
    rig.active(k_r=50.0)
    for angle in (0.2, -0.3, 0.69, 1.0, -1.5):
        rig.twin.set_joint(angle_rad=angle, hold=True)
        expected = float(stiffness_torque(angle, 50.0))
        assert abs(expected) <= 35.0
        t = rig.driver.clock.now_ns()
        wait_for(lambda t=t, e=expected: [
            s for s in rig.stream("telemetry_left", t)
            if abs(s.data["torque_measured_nm"] - e) <= TORQUE_LSB])
        for stream in ("telemetry_left", "telemetry_right"):
            last = rig.stream(stream)[-1].data
            assert last["knee_angle_rad"] == pytest.approx(angle, abs=ANGLE_LSB)
            assert last["torque_commanded_nm"] == pytest.approx(expected, abs=TORQUE_LSB)
    wait_for(lambda: abs(rig.torque(Leg.RIGHT) - 35.0) < 1e-3)  # clamped at the peak
    state = rig.driver.set_torque_limit(20.0)  # lowered while at 35 N m: no over-torque trip
    assert state.torque_limit_nm == pytest.approx(20.0) and state.mode == Mode.STIFFNESS
    wait_for(lambda: abs(rig.torque() - 20.0) < 1e-3)
    time.sleep(0.02)
    assert rig.twin.fault == FaultCode.NONE


def test_commanded_torque_tracks_a_moving_knee(rig: Rig) -> None:
    rig.active(k_r=80.0)
    rig.twin.set_joint(angle_rad=0.3, velocity_rad_s=0.0, hold=False)
    t = rig.driver.clock.now_ns()
    time.sleep(0.3)
    samples = rig.stream("telemetry_left", t)
    angles = [s.data["knee_angle_rad"] for s in samples]
    assert max(angles) - min(angles) > 0.1  # the knee swings back under the law
    for s in samples:
        expected = float(stiffness_torque(s.data["knee_angle_rad"], 80.0))
        assert s.data["torque_commanded_nm"] == pytest.approx(expected,
                                                              abs=TORQUE_LSB + 80 * ANGLE_LSB)


# --------------------------------------------------------------------------- watchdog
def test_heartbeat_loss_zeroes_torque_within_100_ms(rig: Rig,
                                                    record_property: Callable) -> None:
    rig.active(k_r=50.0)
    rig.twin.set_joint(angle_rad=0.4, hold=True)
    wait_for(lambda: abs(rig.torque(Leg.LEFT) + 20.0) < 0.01
             and abs(rig.torque(Leg.RIGHT) + 20.0) < 0.01)
    rig.driver.pause_heartbeat()
    time.sleep(0.03)  # let any heartbeat in flight go out, then take the last one's time
    last_heartbeat = rig.driver.last_heartbeat_ns
    assert last_heartbeat is not None

    def zero_on_both_legs() -> int | None:
        times = []
        for stream in ("telemetry_left", "telemetry_right"):
            zero = [s.log_time_ns for s in rig.stream(stream, last_heartbeat)
                    if s.data["torque_measured_nm"] == 0.0]
            if not zero:
                return None
            times.append(zero[0])
        return max(times)

    seen = wait_for(zero_on_both_legs, timeout=0.5)
    host_latency_s = (int(seen) - last_heartbeat) / 1e9  # type: ignore[arg-type]
    twin_latency_s = (rig.twin.zero_torque_ns - last_heartbeat) / 1e9  # type: ignore[operator]
    record_property("watchdog_host_latency_ms", round(host_latency_s * 1e3, 2))
    record_property("watchdog_twin_latency_ms", round(twin_latency_s * 1e3, 2))
    assert twin_latency_s < 0.1
    assert host_latency_s < 0.1
    assert rig.twin.state == ControllerState.FAULT
    assert rig.twin.fault == FaultCode.HEARTBEAT_LOST
    faults = wait_for(lambda: rig.stream("faults"))
    assert faults[0].data["code"] == "heartbeat_lost"  # type: ignore[index]
    assert faults[0].data["source"] == "controller"  # type: ignore[index]
    status = wait_for(lambda: [s for s in rig.stream("status")
                               if s.data["fault"] == "heartbeat_lost"])
    assert status[-1].data["state"] == "fault"  # type: ignore[index]
    # latched: a heartbeat alone does not bring the torque back
    rig.driver.resume_heartbeat()
    time.sleep(0.05)
    assert rig.twin.state == ControllerState.FAULT and rig.torque() == 0.0
    with pytest.raises(CommandRefused):
        rig.driver.set_mode(Mode.STIFFNESS)
    state = rig.driver.clear_faults()
    assert state.state == ControllerState.DISABLED and state.fault == FaultCode.NONE
    rig.driver.enable()
    rig.driver.set_mode(Mode.STIFFNESS)
    wait_for(lambda: abs(rig.torque() + 20.0) < 0.01)


def test_repeated_heartbeat_counter_does_not_feed_the_watchdog(rig: Rig) -> None:
    rig.active()
    rig.twin.set_joint(angle_rad=0.2, hold=True)
    rig.driver.pause_heartbeat()
    frame = encode(HostHeartbeat(counter=7))
    with can.Bus(interface="virtual", channel=rig.twin.address) as bus:
        start = time.monotonic()
        while time.monotonic() - start < 0.2 and rig.twin.state != ControllerState.FAULT:
            bus.send(can.Message(arbitration_id=frame.arbitration_id, data=frame.data,
                                 is_extended_id=False))
            time.sleep(0.01)
    assert rig.twin.fault == FaultCode.HEARTBEAT_LOST
    assert rig.twin.codec_stats["counter_repeats"] > 0


# --------------------------------------------------------------------------- faults
def test_over_velocity_latches_and_zeroes_torque(rig_factory: Callable[..., Rig]) -> None:
    rig = rig_factory(limits=ExoLimits(max_velocity_rad_s=5.0))
    rig.active()
    rig.twin.set_joint(angle_rad=0.3, hold=True)
    wait_for(lambda: abs(rig.torque() + 15.0) < 0.01)
    assert rig.twin.velocity_limit_rad_s == pytest.approx(5.0)
    rig.twin.set_joint(Leg.LEFT, velocity_rad_s=8.0, hold=False)
    wait_for(lambda: rig.twin.state == ControllerState.FAULT)
    assert rig.twin.fault == FaultCode.OVER_VELOCITY
    assert rig.torque(Leg.LEFT) == 0.0 and rig.torque(Leg.RIGHT) == 0.0
    reports = wait_for(lambda: [s for s in rig.stream("faults")
                                if s.data.get("source") == "controller"])
    first = reports[0].data  # type: ignore[index]
    assert first["code"] == "over_velocity" and first["leg"] == "left"
    assert first["value"] == pytest.approx(8.0, abs=0.1) and first["limit"] == pytest.approx(5.0)
    wait_for(lambda: [s for s in rig.stream("telemetry_left")
                      if "over_velocity" in s.data["faults"]])
    with pytest.raises(CommandRefused, match="fault"):
        rig.driver.set_mode(Mode.STIFFNESS)
    with pytest.raises(CommandRefused):
        rig.driver.enable()
    rig.twin.set_joint(angle_rad=0.0, velocity_rad_s=0.0, hold=True)
    assert rig.driver.clear_faults().state == ControllerState.DISABLED


def test_over_temperature_latches_and_zeroes_torque(rig: Rig) -> None:
    rig.active()
    rig.twin.set_joint(angle_rad=0.3, hold=True)
    wait_for(lambda: abs(rig.torque(Leg.RIGHT) + 15.0) < 0.01)
    rig.twin.set_temperature(95.0, Leg.RIGHT)
    wait_for(lambda: rig.twin.state == ControllerState.FAULT)
    assert rig.twin.fault == FaultCode.OVER_TEMPERATURE
    assert rig.torque(Leg.LEFT) == 0.0 and rig.torque(Leg.RIGHT) == 0.0
    report = wait_for(lambda: rig.stream("faults"))[0].data  # type: ignore[index]
    assert report["code"] == "over_temperature" and report["leg"] == "right"
    assert report["value"] == pytest.approx(95.0, abs=0.1)
    tel = wait_for(lambda: [s for s in rig.stream("telemetry_right")
                            if "over_temperature" in s.data["faults"]])
    assert tel[-1].data["motor_temperature_c"] == pytest.approx(95.0, abs=1.0)  # type: ignore
    with pytest.raises(CommandRefused, match="persists"):
        rig.driver.clear_faults()  # still hot
    rig.twin.set_temperature(30.0)
    assert rig.driver.clear_faults().state == ControllerState.DISABLED


def test_motor_heats_with_torque(rig: Rig) -> None:
    rig.active(k_r=100.0)
    rig.twin.set_joint(angle_rad=0.35, hold=True)
    time.sleep(0.2)
    assert rig.twin.leg_state(Leg.LEFT).motor_temperature_c > rig.twin.config.ambient_c


def test_injected_fault_blocks_active_modes(rig: Rig) -> None:
    rig.active()
    rig.twin.inject_fault(FaultCode.MOTOR_ERROR, Leg.RIGHT)
    wait_for(lambda: rig.driver.last_status is not None
             and rig.driver.last_status.state == ControllerState.FAULT)
    for mode in (Mode.STIFFNESS, Mode.TRANSPARENT, Mode.PD_GRAVITY):
        with pytest.raises(CommandRefused, match="fault"):
            rig.driver.set_mode(mode)
    assert rig.driver.set_mode(Mode.OFF).mode == Mode.OFF  # off is always allowed


def test_corrupted_and_dropped_frames_are_counted(rig_factory: Callable[..., Rig]) -> None:
    rig = rig_factory(faults=FaultPlan(corrupt_prob=0.05, dropout_prob=0.1, seed=3))
    time.sleep(0.5)
    stats = rig.driver.codec_stats
    assert stats["bad_checksum"] > 0
    assert rig.driver.stats.bad_frames == stats["bad"]
    assert stats["counter_gaps"] > 0
    assert rig.driver.stream_stats["telemetry_left"].gaps > 0


# --------------------------------------------------------------------------- refusals
def test_out_of_range_commands_are_refused(rig: Rig) -> None:
    rig.driver.enable()
    frames_before = rig.twin.codec_stats["frames"]
    with pytest.raises(CommandRefused) as info:
        rig.driver.set_gains(k_r=500.0)
    assert info.value.parameter == "k_r" and "200" in str(info.value)
    with pytest.raises(CommandRefused, match="gamma"):
        rig.driver.set_gains(gamma=1.5)
    with pytest.raises(CommandRefused) as info:
        rig.driver.set_torque_limit(40.0)
    assert info.value.parameter == "torque_limit" and "35" in str(info.value)
    with pytest.raises(ValueError, match="max_torque_nm"):
        ExoLimits(max_torque_nm=40.0)
    assert rig.twin.gains.k_r == 0.0 and rig.twin.torque_limit_nm == 35.0
    # nothing but heartbeats reached the controller
    time.sleep(0.03)
    assert rig.twin.codec_stats["frames"] - frames_before <= 3


def test_mode_gating_on_the_host(rig_factory: Callable[..., Rig]) -> None:
    rig = rig_factory(gait="stance")
    with pytest.raises(CommandRefused, match="enable"):
        rig.driver.set_mode(Mode.STIFFNESS)  # not enabled yet
    rig.driver.enable()
    with pytest.raises(CommandRefused, match="gait"):
        rig.driver.set_mode(Mode.PD_GRAVITY)
    rig.driver.set_mode(Mode.STIFFNESS)
    with pytest.raises(CommandRefused, match="mode off"):
        rig.driver.enable()


def test_controller_gates_commands_on_its_own(rig: Rig) -> None:
    """Frames that bypass the host gating are refused by the twin."""
    rig.driver.disable()
    with can.Bus(interface="virtual", channel=rig.twin.address) as bus:
        frame = encode(HostCommand(True, Mode.STIFFNESS, 35.0, 16.2, counter=9))
        bus.send(can.Message(arbitration_id=frame.arbitration_id, data=frame.data,
                             is_extended_id=False))
        deadline = time.monotonic() + 1.0
        status = None
        while time.monotonic() < deadline:
            msg = bus.recv(0.1)
            if msg is not None and msg.arbitration_id == 0x180:
                from devices.exo.codec import decode_frame

                decoded = decode_frame(msg.arbitration_id, msg.data)
                assert isinstance(decoded, ControllerStatus)
                if decoded.command_counter_echo == 9:
                    status = decoded
                    break
    assert status is not None and status.command_rejected
    assert status.state == ControllerState.DISABLED and rig.twin.mode == Mode.OFF


# --------------------------------------------------------------------------- zero torque
def _to_state(rig: Rig, name: str) -> None:
    rig.twin.set_joint(angle_rad=0.3, hold=True)
    if name == "disabled":
        return
    rig.driver.enable()
    if name == "enabled_off":
        return
    rig.driver.set_gains(k_r=50.0)
    if name == "transparent":
        rig.driver.set_mode(Mode.TRANSPARENT)
        return
    rig.driver.set_mode(Mode.STIFFNESS)
    wait_for(lambda: abs(rig.torque() + 15.0) < 0.01)
    if name == "faulted":
        rig.twin.inject_fault(FaultCode.ESTOP)
        wait_for(lambda: rig.twin.state == ControllerState.FAULT)


@pytest.mark.parametrize("name", ["disabled", "enabled_off", "transparent", "stiffness",
                                  "faulted"])
def test_zero_torque_from_every_state(rig: Rig, name: str) -> None:
    _to_state(rig, name)
    for _ in range(2):  # idempotent
        state = rig.driver.zero_torque()
        assert state.acknowledged
        assert state.mode == Mode.OFF and state.state != ControllerState.ENABLED
        assert rig.twin.mode == Mode.OFF
        assert rig.torque(Leg.LEFT) == 0.0 and rig.torque(Leg.RIGHT) == 0.0
    expected = ControllerState.FAULT if name == "faulted" else ControllerState.DISABLED
    assert rig.twin.state == expected


def test_zero_torque_never_raises_without_a_controller() -> None:
    driver = ExoDriver("exo", interface="virtual", channel=_channel(), ack_timeout_s=0.05)
    state = driver.zero_torque()  # never connected
    assert not state.acknowledged
    rig = make_rig(ack_timeout_s=0.05)
    try:
        rig.twin.stop()  # controller gone
        begin = time.monotonic()
        state = rig.driver.zero_torque()
        assert not state.acknowledged and time.monotonic() - begin < 1.0
        with pytest.raises(DeviceError, match="not acknowledged"):
            rig.driver.disable()
    finally:
        rig.driver.close()
        rig.twin.stop()


def test_close_and_stop_zero_the_torque(rig_factory: Callable[..., Rig]) -> None:
    rig = rig_factory()
    _to_state(rig, "stiffness")
    rig.driver.stop()
    assert rig.twin.state == ControllerState.DISABLED and rig.torque() == 0.0
    rig.driver.start(rig.samples.append)
    rig.driver.enable()
    rig.driver.set_mode(Mode.STIFFNESS)
    wait_for(lambda: abs(rig.torque() + 15.0) < 0.01)
    rig.driver.close()
    assert not rig.driver.connected
    assert rig.twin.state == ControllerState.DISABLED and rig.twin.mode == Mode.OFF
    assert rig.torque(Leg.LEFT) == 0.0 and rig.torque(Leg.RIGHT) == 0.0
    rig.driver.close()  # idempotent


# --------------------------------------------------------------------------- supervision
class _Bomb(can.Listener):
    """A listener that raises: python-can's notifier thread dies on it."""

    def __init__(self) -> None:
        self.fired = threading.Event()

    def on_message_received(self, msg: can.Message) -> None:
        self.fired.set()
        raise RuntimeError("listener failure")


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_driver_recovers_when_the_notifier_dies(rig: Rig) -> None:
    _to_state(rig, "stiffness")
    old = rig.driver.notifier
    assert old is not None
    bomb = _Bomb()
    old.add_listener(bomb)
    assert bomb.fired.wait(1.0)
    wait_for(lambda: rig.driver.recoveries >= 1)
    assert old.exception is not None
    assert rig.driver.notifier is not old
    # treated as a fault: the torque was zeroed and the driver reported it
    wait_for(lambda: rig.twin.state == ControllerState.DISABLED)
    assert rig.torque() == 0.0 and rig.twin.mode == Mode.OFF
    host_faults = [s for s in rig.stream("faults") if s.data.get("source") == "host"]
    assert host_faults and host_faults[0].data["code"] == "can_error"
    # and it works again
    t = rig.driver.clock.now_ns()
    wait_for(lambda: len(rig.stream("telemetry_left", t)) > 10)
    rig.driver.enable()
    rig.driver.set_mode(Mode.STIFFNESS)
    wait_for(lambda: abs(rig.torque() + 15.0) < 0.01)
    assert rig.driver.stats.reconnects == 1


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_driver_retries_a_failed_rebuild(rig: Rig, monkeypatch: pytest.MonkeyPatch) -> None:
    import devices.exo.driver as driver_module

    real_open = driver_module._open_bus
    calls = {"n": 0}

    def flaky_open(*args: object, **kwargs: object) -> can.BusABC:
        calls["n"] += 1
        if calls["n"] == 1:
            raise DeviceError("adapter unplugged")
        return real_open(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(driver_module, "_open_bus", flaky_open)
    _to_state(rig, "stiffness")
    rig.driver.notifier.add_listener(_Bomb())  # type: ignore[union-attr]
    wait_for(lambda: rig.driver.recoveries >= 1, timeout=2.0)
    assert calls["n"] == 2
    # the controller lost the heartbeat meanwhile or got zero torque: either way no torque
    assert rig.torque() == 0.0 and rig.twin.mode == Mode.OFF
    wait_for(lambda: rig.driver.last_status is not None
             and rig.driver.last_status.state != ControllerState.ENABLED)


def test_silent_controller_is_a_host_fault(rig_factory: Callable[..., Rig]) -> None:
    rig = rig_factory(faults=FaultPlan(disconnect_after_s=0.3, reconnect_after_s=0.4))
    _to_state(rig, "stiffness")
    wait_for(lambda: rig.driver.controller_silent, timeout=1.0)
    host = wait_for(lambda: [s for s in rig.stream("faults") if s.data.get("source") == "host"])
    assert "no frame from the controller" in host[0].data["reason"]  # type: ignore[index]
    # the controller, cut off as well, lost the heartbeat and zeroed the torque itself
    wait_for(lambda: rig.twin.fault == FaultCode.HEARTBEAT_LOST)
    assert rig.torque() == 0.0
    wait_for(lambda: not rig.driver.controller_silent, timeout=1.0)  # heard again
    wait_for(lambda: rig.driver.last_status is not None
             and rig.driver.last_status.heartbeat_age_s < 0.05)
    assert rig.driver.clear_faults().state == ControllerState.DISABLED


# --------------------------------------------------------------------------- subject
def test_twin_drives_a_simulated_subject(rig_factory: Callable[..., Rig]) -> None:
    from devices.subject import SimulatedSubject, SubjectConfig

    subject = SimulatedSubject(SubjectConfig(gait="stance", exo_on=True, seed=1))
    rig = rig_factory(subject=subject)
    rig.active(k_r=50.0)
    t = rig.driver.clock.now_ns()
    time.sleep(0.3)
    samples = rig.stream("telemetry_left", t)
    assert len(samples) > 40
    angles = [s.data["knee_angle_rad"] for s in samples]
    assert max(angles) != min(angles)  # the subject sways
    for s in samples:
        expected = float(stiffness_torque(s.data["knee_angle_rad"], 50.0))
        assert s.data["torque_commanded_nm"] == pytest.approx(expected,
                                                              abs=TORQUE_LSB + 50 * ANGLE_LSB)
    left, right = rig.torque(Leg.LEFT), rig.torque(Leg.RIGHT)
    assert subject.exo_torque_nm == pytest.approx(left + right, abs=2.0)
    rig.driver.close()
    assert subject.exo_torque_nm == 0.0 or rig.twin.state != ControllerState.ENABLED


def test_pd_gravity_with_a_kneeling_subject(rig_factory: Callable[..., Rig]) -> None:
    from devices.subject import SimulatedSubject, SubjectConfig

    subject = SimulatedSubject(SubjectConfig(gait="kneeling", exo_on=True, seed=2))
    rig = rig_factory(subject=subject, gait="kneeling")
    rig.driver.enable()
    rig.driver.set_gains(k_p=40.0, k_d=2.0, gamma=0.5)
    rig.driver.set_mode(Mode.PD_GRAVITY)
    t = rig.driver.clock.now_ns()
    time.sleep(0.2)
    samples = rig.stream("telemetry_right", t)
    assert samples and all(abs(s.data["torque_commanded_nm"]) <= 35.0 for s in samples)
    assert any(s.data["torque_commanded_nm"] != 0.0 for s in samples)
    assert rig.twin.fault == FaultCode.NONE


# --------------------------------------------------------------------------- factory, bench
def test_factory_builds_working_driver_and_twin() -> None:
    twin = twin_from_config("exo", {"loop_hz": 500, "telemetry_hz": 100,
                                    "faults": {"seed": 1}})
    twin.start()
    driver = driver_from_config("exo", {"interface": "virtual", "channel": twin.address,
                                        "limits": {"max_torque_nm": 20.0}})
    try:
        driver.connect()
        driver.configure()
        state = driver.enable()
        assert state.torque_limit_nm == pytest.approx(20.0)
        samples: list[Sample] = []
        driver.start(samples.append)
        time.sleep(0.3)
        assert driver.stream_stats["telemetry_left"].rate_hz() == pytest.approx(100, rel=0.15)
    finally:
        driver.close()
        twin.stop()


def test_factory_rejects_bad_options() -> None:
    with pytest.raises(ValueError, match="bitrat"):
        driver_from_config("exo", {"bitrat": 500_000})
    with pytest.raises(ValueError, match="max_torque_nm"):
        driver_from_config("exo", {"limits": {"max_torque_nm": 50.0}})
    with pytest.raises(ValueError, match="loop_hz"):
        twin_from_config("exo", {"loop_hz": 100})
    with pytest.raises(ValueError, match="watchdog"):
        twin_from_config("exo", {"watchdog_timeout_s": 0.5})
    with pytest.raises(ValueError, match="unknown"):
        twin_from_config("exo", {"lopp_hz": 500})


def test_missing_backend_fails_at_connect_not_at_build() -> None:
    driver = driver_from_config("exo", {"interface": "exolab_no_such_vendor", "channel": "x"})
    with pytest.raises(MissingDependencyError, match="exolab_no_such_vendor"):
        driver.connect()
    assert not driver.connected


def test_connect_without_controller_fails_cleanly() -> None:
    driver = ExoDriver("exo", interface="virtual", channel=_channel(), connect_timeout_s=0.2)
    with pytest.raises(DeviceError, match="no ControllerStatus acknowledging"):
        driver.connect()
    assert not driver.connected


def test_bench_twin_loop_short_run() -> None:
    result = bench_twin_loop(1.0, with_subject=False, warmup_s=0.2)
    assert result["ticks"] == pytest.approx(500, rel=0.05)
    assert result["p50_ms"] <= result["p99_ms"] <= result["max_ms"]
    assert result["p99_ms"] < 5.0  # the 1 ms target is for quiet machines (see bench.py)
    assert result["telemetry_hz"] == pytest.approx(200, rel=0.1)
    assert result["heartbeat_age_max_s"] < 0.06


# --------------------------------------------------------------------------- hot paths
def test_scalar_law_matches_biomech() -> None:
    from biomech.exo import ExoLaw
    from devices.exo.twin import _kneeling_body, scalar_law

    rng = np.random.default_rng(4)
    states = rng.uniform(-2.5, 2.5, size=(300, 3)) * [1.0, 8.0, 1.0]
    states[:3] = [[math.nan, 0.0, 0.0], [math.inf, 0.0, 0.0], [-math.inf, 1.0, 0.2]]
    body = _kneeling_body(None)
    for limit in (35.0, 12.5, 0.0):
        laws = [ExoLaw(mode="off", limit=limit), ExoLaw(mode="transparent", limit=limit),
                ExoLaw(mode="stiffness", knee_index=0, hip_index=1, k_r=80.0, legs=1,
                       limit=limit),
                ExoLaw(mode="pd_gravity", knee_index=0, hip_index=1, k_p=40.0, k_d=2.0,
                       gamma=0.6, body=body, legs=1, limit=limit)]
        for law in laws:
            fast = scalar_law(law)
            for knee, velocity, hip in states.tolist():
                q, qd = np.array([knee, hip]), np.array([velocity, 0.0])
                with np.errstate(invalid="ignore"):  # sin(inf)
                    expected = float(law.per_leg_torque(q, qd))
                assert fast(knee, velocity, hip) == pytest.approx(expected, abs=1e-12), law.mode


def test_wire_message_deep_copy_is_a_plain_deep_copy() -> None:
    import copy

    from devices.exo.wire import WireMessage

    msg = WireMessage(timestamp=12.5, arbitration_id=0x200, data=bytes(range(8)),
                      is_extended_id=False, channel="vcan0")
    clone = copy.deepcopy(msg)
    assert type(clone) is can.Message and clone.equals(msg)
    assert clone.data == msg.data and clone.data is not msg.data


def _scaled_pair(speed: float) -> tuple[ExoControllerTwin, ExoDriver, list[Sample], object]:
    from devices.core import ScaledClock

    clock = ScaledClock(speed)
    channel = _channel()
    twin = ExoControllerTwin("exo", channel=channel, clock=clock)
    twin.start()
    driver = ExoDriver("exo", interface="virtual", channel=channel, clock=clock)
    samples: list[Sample] = []
    driver.connect()
    driver.configure()
    driver.start(samples.append)
    twin.set_joint(angle_rad=0.3, hold=True)
    driver.enable()
    driver.set_gains(k_r=50.0)
    driver.set_mode(Mode.STIFFNESS)
    return twin, driver, samples, clock


def test_scaled_clock_batches_ticks_without_changing_what_is_sent() -> None:
    """At speed 3 the loop computes several ticks per wake: every telemetry frame still goes
    out, stamped with its own tick's time; the watchdog sees no silence, not even across a
    clock skip."""
    twin, driver, samples, clock = _scaled_pair(3.0)
    try:
        t0 = clock.now_ns()  # type: ignore[attr-defined]
        time.sleep(0.45)
        clock.skip(10_000_000_000)  # type: ignore[attr-defined]
        time.sleep(0.2)
        t1 = clock.now_ns()  # type: ignore[attr-defined]
        assert twin.fault == FaultCode.NONE and twin.state == ControllerState.ENABLED
        assert not driver.controller_silent
        assert abs(twin.leg_state(Leg.LEFT).torque_measured_nm + 15.0) < 0.01
    finally:
        driver.close()
        twin.stop()
    tel = [s for s in samples if s.stream == "telemetry_left" and t0 <= s.log_time_ns <= t1]
    assert driver.stream_stats["telemetry_left"].gaps == 0 and twin.telemetry_skipped == 0
    before_skip = [s for s in tel if s.publish_time_ns < t0 + 1.25e9]
    assert len(before_skip) == pytest.approx(200 * 1.25, rel=0.1)
    # stamped with their ticks' times (2 ms ticks, 5 ms telemetry period: 4 and 6 ms apart)
    spacing = np.diff([s.publish_time_ns for s in before_skip]) / 1e6
    assert np.percentile(np.abs(spacing - 2.0 * np.round(spacing / 2.0)), 95) < 0.3
    assert spacing.mean() == pytest.approx(5.0, abs=0.1)
    bursts = np.count_nonzero(np.diff([s.log_time_ns for s in before_skip]) > 3e6)
    assert bursts < len(before_skip) / 2  # received in batches
    ages = [s.data["heartbeat_age_s"] for s in samples if s.stream == "status"
            and s.log_time_ns >= t0]
    assert ages and max(ages) < 0.06
    host_faults = [s for s in samples if s.stream == "faults"]
    assert host_faults == []


def _hold_the_gil(seconds: float) -> None:
    """Stall the whole process: a C loop that never releases the GIL."""
    n = 200_000
    begin = time.perf_counter()
    sum(range(n))
    per_item = (time.perf_counter() - begin) / n
    sum(range(int(seconds / per_item)))


def test_simulator_stall_is_no_heartbeat_loss_but_a_dead_host_is() -> None:
    """At speed 2.5 (the --speed max factor) a 40 ms stall of the whole process is 100 ms of
    clock time without a heartbeat, beyond the 60 ms limit: not a loss (the twin and the host
    were stalled together). A host that stops sending while the twin runs trips the watchdog
    after 60 ms of clock time. (At speed 8 the limit is 7.5 ms real: ordinary scheduling
    delays on a loaded 2-core machine trip it, which made this test flaky.)"""
    twin, driver, _, _ = _scaled_pair(2.5)
    try:
        time.sleep(0.1)
        _hold_the_gil(0.04)
        time.sleep(0.1)
        assert twin.stalls >= 1 and twin.fault == FaultCode.NONE
        assert twin.state == ControllerState.ENABLED and not driver.controller_silent
        driver.pause_heartbeat()
        wait_for(lambda: twin.fault == FaultCode.HEARTBEAT_LOST, timeout=0.5)
        zero_after_s = (twin.zero_torque_ns - driver.last_heartbeat_ns) / 1e9  # type: ignore[operator]
        assert 0.06 <= zero_after_s < 0.1
        assert twin.leg_state(Leg.LEFT).torque_measured_nm == 0.0
    finally:
        driver.close()
        twin.stop()


def test_bench_pair_smoke() -> None:
    from devices.bench_pairs import bench_pair

    result = bench_pair("exo", 2.0, 1.0, warmup_s=0.2)
    assert result["drops"] == 0 and result["faults"] == []
    assert result["samples"] == pytest.approx(result["expected"], abs=40)  # batch edges
