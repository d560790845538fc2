"""Simulated welder and scene model of the VR twin (pure: simulated time, no Zenoh)."""

from __future__ import annotations

import numpy as np
import pytest

from devices.subject import SimulatedSubject, SubjectConfig
from devices.vr.scene import SceneModel
from devices.vr.welder import SharedValue, SimulatedWelder, WelderConfig, subject_sway
from scenes_spec import vr
from scenes_spec.workpieces import WORKPIECES, polyline_distance, score_weld

FAST = dict(speed_m_s=0.05, start_delay_s=0.05, approach_s=0.1)
DT = 1 / 72


def run_trial(wp_id: str = "butt_straight", elevation: str = "LE", max_s: float = 20.0,
              sway=None, **cfg) -> tuple[SimulatedWelder, SceneModel, list]:
    """One trial at 72 Hz in simulated time; returns the welder, the scene and the poses."""
    welder = SimulatedWelder(WelderConfig(**{**FAST, **cfg}), sway)
    scene = SceneModel(workpiece=wp_id)
    welder.start_trial(WORKPIECES[wp_id], elevation)
    poses = []
    for _ in range(int(max_s / DT)):
        pose = welder.step(DT)
        poses.append(pose)
        u, v, n = pose.position_m
        if pose.trigger and scene.contact(u, v, n):
            scene.deposit(u, v)
        else:
            scene.lift()
        if welder.phase == "done":
            break
    return welder, scene, poses


@pytest.mark.parametrize("seed", range(8))
def test_early_stop_always_with_probability_one(seed: int) -> None:
    welder, scene, _ = run_trial(early_stop_prob=1.0, seed=seed)
    wp = WORKPIECES["butt_straight"]
    assert welder.stopped_early
    assert 0.3 * wp.seam_length_m - 1e-9 <= welder.s_m <= 0.9 * wp.seam_length_m + 1e-9
    assert score_weld(wp, scene.weld_mask).completion_pct < 95.0


@pytest.mark.parametrize("seed", range(8))
def test_never_stops_early_with_probability_zero(seed: int) -> None:
    welder, scene, _ = run_trial(early_stop_prob=0.0, seed=seed)
    wp = WORKPIECES["butt_straight"]
    assert not welder.stopped_early
    assert welder.s_m == pytest.approx(wp.seam_length_m)
    assert score_weld(wp, scene.weld_mask).completion_pct > 97.0


def test_phases_trigger_and_reproducibility() -> None:
    _, _, poses = run_trial(seed=4)
    phases = [p.phase for p in poses]
    assert phases[0] == "wait" and "approach" in phases and "weld" in phases
    assert phases[-1] == "done"
    assert all(p.trigger == (p.phase == "weld") for p in poses)
    assert all(p.position_m[2] >= 0 for p in poses)
    for p in poses:
        assert abs(np.linalg.norm(p.orientation_wxyz) - 1) < 1e-9
        if p.trigger:  # the nozzle points into the plate
            assert vr.rotate(p.orientation_wxyz, [1, 0, 0])[2] < -0.9
    _, _, poses2 = run_trial(seed=4)
    assert [p.position_m for p in poses] == [p.position_m for p in poses2]
    _, _, poses3 = run_trial(seed=5)
    assert [p.position_m for p in poses] != [p.position_m for p in poses3]


def _error_sd(wp_id: str = "fillet_l", **kwargs) -> float:
    _, _, poses = run_trial(wp_id, speed_m_s=0.02, **kwargs)
    pts = np.array([p.position_m[:2] for p in poses if p.trigger])
    return float(np.sqrt(np.mean(polyline_distance(pts, WORKPIECES[wp_id].seam) ** 2)))


def test_tremor_grows_with_elevation_and_sway() -> None:
    le = _error_sd(elevation="LE", seed=1)
    he = _error_sd(elevation="HE", seed=1)
    swaying = _error_sd(elevation="LE", seed=1, sway=lambda: 0.01)
    assert he > 1.3 * le
    assert swaying > 2 * le
    welder = SimulatedWelder(WelderConfig(), None)
    welder.set_elevation("HE")
    assert welder.sigma_m() == pytest.approx(1.6 * 0.0007)


def test_ink_stays_near_the_seam() -> None:
    for wp_id in WORKPIECES:
        _, scene, _ = run_trial(wp_id, seed=2)
        wp = WORKPIECES[wp_id]
        ends = np.array([s[2:4] for s in scene.segments])
        d = polyline_distance(ends, wp.seam)
        sigma = WelderConfig().tremor_m
        assert np.mean(d <= wp.seam_width_m / 2 + 3 * sigma) > 0.95
        score = score_weld(wp, scene.weld_mask)
        assert score.accuracy > 0.8 and score.completion_pct > 97.0


def test_scene_strokes_and_contact() -> None:
    scene = SceneModel()
    assert scene.contact(0.1, 0.1, 0.0) and scene.contact(0.1, 0.1, vr.CONTACT_DISTANCE_M)
    assert not scene.contact(0.1, 0.1, 0.02) and not scene.contact(-0.01, 0.1, 0.0)
    assert not scene.contact(0.1, 0.1, -0.001)
    a = scene.deposit(0.10, 0.10)
    b = scene.deposit(0.11, 0.10)
    scene.lift()
    c = scene.deposit(0.20, 0.10)
    assert (a["stroke"], b["stroke"], c["stroke"]) == (0, 0, 1)
    assert (a["u0_m"], a["u1_m"]) == (0.10, 0.10)
    assert (b["u0_m"], b["u1_m"]) == (0.10, 0.11)
    assert scene.state.ink_segments == 3
    reply, changed = scene.handle("set_workpiece", {"workpiece": "butt_straight"}, 1)
    assert reply["ok"] and changed and scene.state.ink_segments == 0
    assert not scene.weld_mask.any()


def test_scene_commands() -> None:
    scene = SceneModel()
    reply, changed = scene.handle("set_elevation", {"elevation": "HE"}, 7)
    assert changed and reply["applied"]["elevation_m"] == 90.0
    assert reply["device_time_ns"] == 7
    _, changed = scene.handle("set_elevation", {"elevation": "HE"}, 8)
    assert not changed
    reply, _ = scene.handle("set_elevation", {"elevation": "LE", "elevation_m": 1.5,
                                              "request_id": "abc"}, 9)
    assert reply["applied"]["elevation_m"] == 1.5 and reply["request_id"] == "abc"
    reply, changed = scene.handle("set_scene", {"scene": "moon"}, 10)
    assert not reply["ok"] and not changed and "scene" in reply["error"]
    reply, _ = scene.handle("set_workpiece", {"workpiece": "unknown_piece"}, 11)
    assert not reply["ok"] and "known" in reply["error"]
    reply, _ = scene.handle("get_state", ["not", "an", "object"], 12)
    assert not reply["ok"]
    for command in vr.COMMANDS:
        reply, _ = scene.handle(command, {}, 13)
        assert vr.message_errors(vr.REPLY_SCHEMA, reply) == []


def test_sway_readers_do_not_advance_the_subject() -> None:
    shared = SharedValue(0.004)
    assert shared() == 0.004
    shared.set(0.002)
    assert shared() == 0.002
    subject = SimulatedSubject(SubjectConfig(seed=1))
    level = subject_sway(subject)
    assert level() == 0.0
    subject.advance(500)
    t = subject.t_ns
    value = level()
    assert value > 0 and subject.t_ns == t
