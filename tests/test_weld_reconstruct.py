"""Weld reconstruction from recorded VR messages (replay.weld.reconstruct)."""

from __future__ import annotations

import numpy as np
import pytest

from devices.vr.scene import SceneModel
from devices.vr.welder import SimulatedWelder, WelderConfig
from replay.weld import reconstruct_weld
from scenes_spec import vr
from scenes_spec.workpieces import WORKPIECES, render_image, score_weld

RATE_HZ = 72
T0_NS = 1_700_000_000_000_000_000


def _trial(wp_id: str = "fillet_l", seconds: float = 12.0, seed: int = 3,
           speed_m_s: float = 0.03, early_stop_prob: float = 0.0
           ) -> tuple[list[dict], list[dict], list[dict], SceneModel]:
    """One simulated trial through the twin's scene and welder: (ink, gun, states, scene)."""
    wp = WORKPIECES[wp_id]
    scene = SceneModel(workpiece=wp_id, scene="welding")
    welder = SimulatedWelder(WelderConfig(seed=seed, speed_m_s=speed_m_s,
                                          early_stop_prob=early_stop_prob))
    welder.start_trial(wp, "LE")
    ink: list[dict] = []
    gun: list[dict] = []
    states = [vr.SceneStateMessage(0, T0_NS - 1, "change", scene.state).to_dict()]
    t = T0_NS
    for i in range(int(seconds * RATE_HZ)):
        pose = welder.step(1.0 / RATE_HZ)
        u, v, n = pose.position_m
        contact = scene.contact(u, v, n)
        gun.append(vr.WeldGunMessage(i, t, wp_id, pose.position_m, pose.orientation_wxyz,
                                     pose.trigger, contact).to_dict())
        if pose.trigger and contact:
            ink.append({"counter": len(ink), "device_time_ns": t, "gun_counter": i,
                        **scene.deposit(u, v)})
        else:
            scene.lift()
        if i % RATE_HZ == 0:
            states.append(vr.SceneStateMessage(len(states), t, "periodic",
                                               scene.state).to_dict())
        t += 1_000_000_000 // RATE_HZ
    return ink, gun, states, scene


@pytest.fixture(scope="module")
def trial() -> tuple[list[dict], list[dict], list[dict], SceneModel]:
    return _trial()


def test_ink_route_equals_the_scene_plate(trial) -> None:
    ink, gun, states, scene = trial
    rec = reconstruct_weld("fillet_l", ink, gun, states)
    assert rec.source == "ink" and rec.counts["segments_used"] == len(ink) > 100
    np.testing.assert_array_equal(rec.weld, scene.weld_mask)
    np.testing.assert_array_equal(rec.image, render_image(rec.workpiece, scene.weld_mask))
    assert rec.counts["skipped"] == 0 and rec.counts["missing_segments"] == 0
    ref = score_weld(rec.workpiece, scene.weld_mask)
    assert rec.score().completion_pct == pytest.approx(ref.completion_pct)
    pal = rec.workpiece.palette
    colours = {tuple(c) for c in np.unique(rec.image.reshape(-1, 3), axis=0).tolist()}
    assert colours == {pal.plate, pal.target, pal.ink}


def test_gun_fallback_rebuilds_the_ink(trial) -> None:
    ink, gun, states, scene = trial
    rec = reconstruct_weld("fillet_l", None, gun, states)
    assert rec.source == "weld_gun" and rec.counts["segments_used"] == len(ink)
    np.testing.assert_allclose(rec.segments, [[m["u0_m"], m["v0_m"], m["u1_m"], m["v1_m"],
                                               m["radius_m"]] for m in ink])
    np.testing.assert_array_equal(rec.weld, scene.weld_mask)


def test_gun_fallback_bridges_dropped_frames(trial) -> None:
    _, gun, states, scene = trial
    kept = [g for g in gun if g["counter"] % 5 != 2]  # drop every fifth frame
    rec = reconstruct_weld("fillet_l", [], kept, states)
    assert rec.counts["bridged_gun_gaps"] > 10
    # a straight chord replaces two short steps: nearly the same pixels
    diff = np.count_nonzero(rec.weld ^ scene.weld_mask)
    assert diff <= 0.01 * np.count_nonzero(scene.weld_mask)


def test_gun_fallback_in_lab_frame_uses_the_plate_pose(trial) -> None:
    ink, gun, states, scene = trial
    pose = scene.state.plate_pose_lab
    lab = []
    for g in gun:
        p = vr.rotate(pose.orientation_wxyz, g["position_m"]) + np.asarray(pose.position_m)
        lab.append({**g, "frame": "lab", "position_m": p.tolist()})
    rec = reconstruct_weld("fillet_l", None, lab, states)
    np.testing.assert_allclose(rec.segments[:, :4], [[m["u0_m"], m["v0_m"], m["u1_m"],
                                                      m["v1_m"]] for m in ink], atol=1e-12)


def test_malformed_messages_are_counted_not_fatal(trial) -> None:
    ink, gun, states, _ = trial
    bad = [None, "x", {**ink[0], "u0_m": "nan"}, {k: v for k, v in ink[1].items() if k != "v1_m"},
           {**ink[2], "radius_m": 0.0}, {**ink[3], "device_time_ns": -1}]
    rec = reconstruct_weld("fillet_l", [*bad, *ink[4:]], gun, [*states, {"state": 1}])
    assert rec.skipped == {
        "ink: not a JSON object": 2, "ink.u0_m: not a finite number": 1,
        "ink.v1_m: missing": 1, "ink.radius_m: outside (0, 0.05] m": 1,
        "ink.device_time_ns: not a non-negative integer": 1,
        "scene_state.device_time_ns: missing": 1}
    assert rec.counts["skipped"] == 7 and rec.counts["segments_used"] == len(ink) - 4
    # the scene state counts segments we do not hold
    assert rec.counts["missing_segments"] > 0


def test_set_workpiece_clears_the_plate() -> None:
    """Two plates in one recording: only the ink after the last set_workpiece counts."""
    ink1, _, states1, _ = _trial("butt_straight", seconds=4, seed=1)
    ink2, _, states2, scene2 = _trial("butt_straight", seconds=4, seed=2)
    shift = 10_000_000_000
    ink2 = [{**m, "device_time_ns": m["device_time_ns"] + shift} for m in ink2]
    states2 = [{**s, "device_time_ns": s["device_time_ns"] + shift} for s in states2]
    rec = reconstruct_weld("butt_straight", ink1 + ink2, None, states1 + states2)
    np.testing.assert_array_equal(rec.weld, scene2.weld_mask)
    assert rec.counts["cleared_segments"] == len(ink1) and rec.counts["plate_clears"] >= 1
    # without scene states, the stroke restart or workpiece change still clears it
    rec2 = reconstruct_weld("butt_straight", ink1 + ink2)
    restart = ink2[0]["stroke"] < ink1[-1]["stroke"]  # else undetectable without states
    assert rec2.counts["segments_used"] == (len(ink2) if restart else len(ink1) + len(ink2))
    renumbered = [{**m, "stroke": m["stroke"] + 5} for m in ink1]
    assert reconstruct_weld("butt_straight", renumbered + ink2).counts["segments_used"] == len(ink2)
    other = [{**m, "workpiece": "arc_curved"} for m in ink1]
    rec3 = reconstruct_weld("butt_straight", other + ink2)
    assert rec3.counts["segments_used"] == len(ink2)
    assert rec3.counts["cleared_segments"] == len(ink1)


def test_ink_of_another_workpiece_is_not_used(trial) -> None:
    ink, _, _, _ = trial
    rec = reconstruct_weld("butt_straight", ink)
    assert rec.counts["segments_used"] == 0 and rec.counts["other_workpiece_segments"] == len(ink)
    assert not rec.weld.any()


def test_nothing_recorded_gives_an_empty_weld() -> None:
    rec = reconstruct_weld("arc_curved", None)
    assert rec.source == "none" and not rec.weld.any() and rec.target.any()
    s = rec.score()
    assert (s.accuracy, s.precision, s.completion_pct) == (0.0, None, 0.0)
    with pytest.raises(KeyError, match="known"):
        reconstruct_weld("nope", [])
