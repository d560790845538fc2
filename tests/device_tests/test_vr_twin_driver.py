"""VR twin and driver over real Zenoh sessions on loopback (a unique port per test)."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from devices.core import DeviceError, Sample
from devices.subject import SimulatedSubject, SubjectConfig
from devices.vr.driver import CommandRejectedError, VRDriver
from devices.vr.factory import driver_from_config, twin_from_config
from devices.vr.twin import VRSceneTwin
from devices.vr.welder import WelderConfig
from devices.zenoh_util import free_port, query_json
from scenes_spec import vr
from scenes_spec.workpieces import (
    WORKPIECES,
    decode_png,
    polyline_distance,
    rasterize_ink,
    score_weld,
    weld_from_image,
)

FAST_WELDER = dict(speed_m_s=0.25, start_delay_s=0.05, approach_s=0.1)


class Collector:
    """A thread-safe sink."""

    def __init__(self) -> None:
        self.samples: list[Sample] = []
        self._lock = threading.Lock()

    def __call__(self, sample: Sample) -> None:
        with self._lock:
            self.samples.append(sample)

    def of(self, stream: str) -> list[Sample]:
        with self._lock:
            return [s for s in self.samples if s.stream == stream]


def make_twin(port: int, **kwargs) -> VRSceneTwin:
    welder = WelderConfig(**{**FAST_WELDER, **kwargs.pop("welder", {})})
    return VRSceneTwin(port=port, welder=welder, validate_outgoing=True, **kwargs)


@pytest.fixture
def rig() -> Iterator[tuple[VRSceneTwin, VRDriver, Collector]]:
    port = free_port()
    twin = make_twin(port)
    twin.start()
    driver = VRDriver(port=port, presence_timeout_s=3.0)
    sink = Collector()
    driver.connect()
    driver.start(sink)
    yield twin, driver, sink
    driver.close()
    twin.stop()


def weld_until_done(twin: VRSceneTwin, driver: VRDriver, wp_id: str,
                    elevation: str = "LE", limit_s: float = 5.0) -> None:
    driver.set_elevation(elevation)
    driver.set_workpiece(wp_id)
    driver.set_scene("welding")
    end = time.monotonic() + limit_s
    while time.monotonic() < end and twin.welder.phase != "done":
        time.sleep(0.02)
    assert twin.welder.phase == "done"
    time.sleep(0.1)  # let the last messages arrive


def test_command_round_trip_with_latency(rig) -> None:
    _, driver, sink = rig
    assert driver.present
    r = driver.set_elevation("HE")
    assert r.ok and r.applied["elevation"] == "HE" and r.applied["elevation_m"] == 90.0
    assert 0 < r.latency_ns < 0.5e9
    r = driver.set_elevation("LE", elevation_m=1.2)
    assert r.applied["elevation_m"] == 1.2
    r = driver.set_workpiece("arc_curved")
    assert r.applied["workpiece"] == "arc_curved" and r.applied["ink_segments"] == 0
    r = driver.set_scene("welding")
    assert r.applied["scene"] == "welding"
    latencies = [driver.get_state().latency_ns for _ in range(20)]
    assert np.median(latencies) < 50e6
    assert driver.get_state().applied == r.applied | {"ink_segments": driver.last_state[
        "ink_segments"]}
    time.sleep(0.1)
    changes = [s.data for s in sink.of("scene_state") if s.data["reason"] == "change"]
    assert [c["state"]["elevation"] for c in changes][:1] == ["HE"]


def test_invalid_payload_gets_an_error_reply(rig) -> None:
    twin, driver, _ = rig
    r = driver.command("set_elevation", {"elevation": "XX"}, check=False)
    assert not r.ok and "elevation" in r.error and r.applied["elevation"] == "LE"
    r = driver.command("set_scene", {"scene": "welding", "colour": "red"}, check=False)
    assert not r.ok and "colour" in r.error
    with pytest.raises(CommandRejectedError, match="unknown workpiece"):
        driver.set_workpiece("no_such_plate")
    raw = list(driver._session.get(vr.command_key("set_scene"), payload=b"{oops",
                                   timeout=1.0))
    reply = raw[0].ok.payload.to_bytes().decode()
    assert '"ok":false' in reply and "not JSON" in reply
    assert driver.set_scene("welding").ok  # the scene is still alive
    assert twin.outgoing_errors == []


def test_weld_gun_rate_and_every_message_valid(rig) -> None:
    twin, driver, sink = rig
    driver.set_workpiece("butt_straight")
    driver.set_scene("welding")
    time.sleep(0.2)
    n0, t0 = len(sink.of("weld_gun")), time.monotonic()
    time.sleep(1.0)
    gun = sink.of("weld_gun")
    rate = (len(gun) - n0) / (time.monotonic() - t0)
    assert rate >= 60.0
    assert driver.stream_stats["weld_gun"].rate_hz() >= 60.0
    times = np.array([s.log_time_ns for s in gun[n0:]])
    assert np.max(np.diff(times)) < 50e6  # no stalls
    counters = [s.counter for s in gun]
    assert counters == sorted(counters) and driver.stats.gaps == 0
    for sample in sink.samples:
        assert vr.message_errors(vr.STREAM_SCHEMAS[sample.stream], sample.data) == []
    assert {s.stream for s in sink.samples} == {"weld_gun", "ink", "scene_state"}
    assert driver.invalid == dict.fromkeys(vr.STREAMS, 0)
    assert twin.outgoing_errors == []
    assert all(abs(s.publish_time_ns - s.log_time_ns) < 50e6 for s in gun)


def test_ink_lies_near_the_seam_and_image_matches(rig) -> None:
    twin, driver, sink = rig
    weld_until_done(twin, driver, "fillet_l")
    wp = WORKPIECES["fillet_l"]
    ink = [s.data for s in sink.of("ink")]
    assert len(ink) > 20
    ends = np.array([[m["u1_m"], m["v1_m"]] for m in ink])
    d = polyline_distance(ends, wp.seam)
    assert np.mean(d <= wp.seam_width_m / 2 + 3 * twin.welder.config.tremor_m) > 0.9
    assert all(m["workpiece"] == "fillet_l" for m in ink)
    r = driver.get_workpiece_image()
    assert r.image_png.startswith(b"\x89PNG")
    img = decode_png(r.image_png)
    assert img.shape[:2] == wp.shape_px
    assert (r.reply["image"]["height_px"], r.reply["image"]["width_px"]) == wp.shape_px
    W_image = weld_from_image(wp, img)
    W_ink = rasterize_ink(wp, [(m["u0_m"], m["v0_m"], m["u1_m"], m["v1_m"], m["radius_m"])
                               for m in ink])
    np.testing.assert_array_equal(W_image, W_ink)
    assert r.applied["ink_segments"] == len(ink)
    assert score_weld(wp, W_image).completion_pct > 95.0


@pytest.mark.parametrize("probability", [0.0, 1.0])
def test_early_stop_probability(probability: float) -> None:
    port = free_port()
    twin = make_twin(port, welder={"early_stop_prob": probability, "seed": 11})
    twin.start()
    driver = VRDriver(port=port, presence_timeout_s=3.0)
    try:
        driver.connect()
        for _ in range(2):
            weld_until_done(twin, driver, "butt_straight")
            assert twin.welder.stopped_early is (probability == 1.0)
            img = decode_png(driver.get_workpiece_image().image_png)
            score = score_weld(WORKPIECES["butt_straight"],
                               weld_from_image(WORKPIECES["butt_straight"], img))
            if probability:
                assert score.completion_pct < 92.0
            else:
                assert score.completion_pct > 97.0
    finally:
        driver.close()
        twin.stop()


def test_no_scene_peer_is_a_clear_error() -> None:
    port = free_port()
    driver = VRDriver(port=port, timeout_s=0.3)
    driver.connect()
    try:
        assert not driver.present and not driver.check_presence(0.2)
        t0 = time.monotonic()
        with pytest.raises(DeviceError, match="set_elevation: no acknowledgement"):
            driver.set_elevation("HE")
        assert time.monotonic() - t0 < 1.0
    finally:
        driver.close()
    strict = VRDriver(port=port, presence_timeout_s=0.3)
    with pytest.raises(DeviceError, match="no VR scene present"):
        strict.connect()


def test_late_ack_times_out() -> None:
    port = free_port()
    twin = make_twin(port, ack_delay_s=0.5)
    twin.start()
    driver = VRDriver(port=port, timeout_s=0.2, presence_timeout_s=3.0)
    try:
        driver.connect()
        with pytest.raises(DeviceError, match=r"set_scene: no acknowledgement within 0.2 s"):
            driver.set_scene("welding")
        assert driver.command("get_state", timeout_s=2.0).ok
    finally:
        driver.close()
        twin.stop()


def test_twin_restart_changes_presence_and_driver_reconnects() -> None:
    port = free_port()
    changes: list[bool] = []
    driver = VRDriver(port=port, timeout_s=0.5, on_presence=changes.append)
    twin = make_twin(port)
    sink = Collector()
    try:
        driver.connect()  # before the scene exists: a peer may start first
        driver.start(sink)
        twin.start()
        assert driver.wait_present(3.0)
        driver.set_elevation("HE")
        twin.stop()
        assert driver.wait_present(3.0, present=False)
        with pytest.raises(DeviceError):
            driver.get_state()
        twin = make_twin(port)
        twin.start()
        assert driver.wait_present(5.0)
        state = driver.get_state().applied
        assert state["elevation"] == "LE"  # a restarted scene begins fresh
        assert driver.check_presence()
        n_before = len(sink.of("scene_state"))
        end = time.monotonic() + 2.0
        while len(sink.of("scene_state")) == n_before and time.monotonic() < end:
            time.sleep(0.05)
        latest = sink.of("scene_state")[-1].data
        assert latest["counter"] <= 3  # counters restart with the scene
        assert changes == [True, False, True]
    finally:
        driver.close()
        twin.stop()


def test_slow_sink_never_blocks_commands_or_presence(rig) -> None:
    _, driver, _ = rig
    driver.stop()
    driver.start(lambda sample: time.sleep(0.05))  # a sink far slower than the streams
    driver.set_workpiece("butt_straight")
    driver.set_scene("welding")
    time.sleep(0.3)
    t0 = time.monotonic()
    for _ in range(5):
        assert driver.get_state().ok
    assert time.monotonic() - t0 < 1.0
    assert driver.present and driver.dropped == 0


def test_factory_and_subject_sway() -> None:
    port = free_port()
    subject = SimulatedSubject(SubjectConfig(seed=2))
    subject.advance(300)
    t_subject = subject.t_ns
    twin = twin_from_config("vr", {"port": port, "seed": 5, "rate_hz": 80,
                                   "early_stop_prob": 0.0, "welder": {"speed_m_s": 0.2},
                                   "faults": {"dropout_prob": 0.3}},
                            subject=subject)
    assert twin.welder.config.seed == 5 and twin.welder.config.speed_m_s == 0.2
    assert twin.rate_hz == 80 and twin.welder.sway_level is not None
    driver = driver_from_config("vr", {"port": port, "timeout_s": 1.0,
                                       "presence_timeout_s": 3.0})
    with pytest.raises(ValueError, match="unknown option"):
        twin_from_config("vr", {"prot": 1})
    with pytest.raises(ValueError, match="unknown option"):
        driver_from_config("vr", {"port": 1, "timout_s": 2})
    twin.start()
    try:
        driver.connect()
        driver.start(lambda sample: None)
        driver.set_workpiece("butt_straight")
        driver.set_scene("welding")
        time.sleep(0.5)
        assert driver.stats.gaps > 0 and driver.stats.missed > 0  # dropped weld_gun frames
        assert subject.t_ns == t_subject  # the twin reads the subject, never advances it
        assert twin.welder._sway > 0
        assert query_json(driver._session, vr.command_key("get_state"), {}).payload["ok"]
    finally:
        driver.close()
        twin.stop()
