"""Weld scoring (replay.weld.score): hand-computed areas, metrics and the skeleton route."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from replay.weld import Seam, WeldScoreError, score_masks, skeleton_stations
from scenes_spec.workpieces import WORKPIECES, rasterize_ink, rasterize_target, score_weld


def _path_segments(wp, f0: float, f1: float, radius: float, n: int = 400) -> np.ndarray:
    seam = wp.seam
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(seam, axis=0).T))])
    s = np.linspace(f0 * cum[-1], f1 * cum[-1], n)
    pts = np.column_stack([np.interp(s, cum, seam[:, 0]), np.interp(s, cum, seam[:, 1])])
    return np.column_stack([pts[:-1], pts[1:], np.full(len(pts) - 1, radius)])


# ---------------------------------------------------------------------------- rectangles
def _rect() -> tuple[np.ndarray, Seam]:
    """Target rows 10..19 x cols 20..119 (10 x 100 px); seam along its middle, 10 px wide."""
    T = np.zeros((30, 140), dtype=bool)
    T[10:20, 20:120] = True
    return T, Seam(((20.0, 15.0), (120.0, 15.0)), 10.0)


def test_rectangle_every_area_by_hand() -> None:
    T, seam = _rect()
    W = np.zeros_like(T)
    W[12:25, 20:50] = True  # 13 rows x 30 cols; rows 12..19 on target (8 x 30)
    s = score_masks(T, W, seam)
    # A_wp = 10 x 100; A_w = 13 x 30; A_t = 8 x 30; A_o = 5 x 30
    assert (s.A_wp_px, s.A_w_px, s.A_t_px, s.A_o_px) == (1000, 390, 240, 150)
    # K = round(100) = 100 stations, one per column; columns 50..119 hold no W and T pixel
    assert (s.cross_sections, s.unwelded_cross_sections) == (100, 70)
    assert s.A_u_px == 1000 * 70 / 100
    assert s.accuracy == 240 / 1000
    assert s.precision == 150 / 390
    assert s.completion_pct == pytest.approx((1000 - 700) / 1000 * 100, abs=1e-12)


def test_rectangle_special_cases() -> None:
    T, seam = _rect()
    empty = score_masks(T, np.zeros_like(T), seam)
    assert (empty.accuracy, empty.precision, empty.completion_pct) == (0.0, None, 0.0)
    assert (empty.A_w_px, empty.A_u_px) == (0, 1000.0)
    full = score_masks(T, T, seam)
    assert (full.accuracy, full.precision, full.completion_pct, full.A_u_px) == (1, 0, 100, 0)
    off = score_masks(T, ~T, seam)  # everything but the target
    assert (off.accuracy, off.precision, off.completion_pct) == (0.0, 1.0, 0.0)
    assert off.A_o_px == 30 * 140 - 1000
    half = T.copy()
    half[:, 70:] = False  # the first half of the seam length
    h = score_masks(T, half, seam)
    assert h.completion_pct == 50.0 and h.accuracy == 0.5 and h.precision == 0.0


def test_rectangle_skeleton_route_matches_by_symmetry() -> None:
    T, _ = _rect()
    for W in (np.zeros_like(T), T):
        s = score_masks(T, W)
        assert s.method == "skeleton"
        assert s.completion_pct == (100.0 if W.any() else 0.0)
    half = T.copy()
    half[:, 70:] = False
    s = score_masks(T, half)
    assert s.completion_pct == pytest.approx(50.0, abs=1.5)
    assert (s.A_wp_px, s.A_t_px, s.A_o_px) == (1000, 500, 0)


# ---------------------------------------------------------------------------- L and arc
def test_l_shape_by_hand() -> None:
    """An L of two 4 px wide arms; seam (2, 2) -> (2, 42) -> (42, 42) in (x, y) pixels."""
    T = np.zeros((50, 50), dtype=bool)
    T[0:44, 0:4] = True    # vertical arm, cols 0..3, rows 0..43
    T[40:44, 0:44] = True  # horizontal arm, rows 40..43, cols 0..43
    assert T.sum() == 44 * 4 + 40 * 4
    seam = Seam(((2.0, 2.0), (2.0, 42.0), (42.0, 42.0)), 4.0)
    W = np.zeros_like(T)
    W[0:20, 0:4] = True    # rows 0..19 of the vertical arm
    W[46:50, 0:50] = True  # a stripe below the L: all outside
    s = score_masks(T, W, seam)
    assert (s.A_wp_px, s.A_w_px, s.A_t_px, s.A_o_px) == (336, 80 + 200, 80, 200)
    # K = 80 stations at s = k + 1/2 (rows 2..41 then cols 2..41); samples of the first
    # 18 stations (rows 2..19) hit the weld; the other 62 do not.
    assert (s.cross_sections, s.unwelded_cross_sections) == (80, 62)
    assert s.A_u_px == 336 * 62 / 80
    assert s.accuracy == 80 / 336 and s.precision == 200 / 280
    assert s.completion_pct == pytest.approx(18 / 80 * 100, abs=1e-12)


def test_arc_by_hand() -> None:
    """A quarter annulus (radii 20..26 px about pixel corner (5, 5)); seam at radius 23."""
    rr, cc = np.mgrid[0:40, 0:40]
    d = np.hypot(cc + 0.5 - 5, rr + 0.5 - 5)
    T = (d >= 20) & (d <= 26) & (cc >= 5) & (rr >= 5)
    angles = np.radians(np.linspace(0, 90, 19))
    seam = Seam(tuple((5 + 23 * math.cos(a), 5 + 23 * math.sin(a)) for a in angles), 6.0)
    W = T & (rr + 0.5 - 5 < (cc + 0.5 - 5))  # the half of the band below the diagonal
    s = score_masks(T, W, seam)
    assert s.A_t_px == int((T & W).sum()) and s.A_o_px == 0
    K = s.cross_sections
    assert round(seam_length(seam)) == K
    # stations on the first half of the arc (angle < 45 deg) are welded, the others not
    assert s.unwelded_cross_sections in (K // 2, K - K // 2)
    assert s.A_u_px == T.sum() * s.unwelded_cross_sections / K
    assert s.completion_pct == pytest.approx(50.0, abs=100 / K)


def seam_length(seam: Seam) -> float:
    return float(np.hypot(*np.diff(np.asarray(seam.points_px), axis=0).T).sum())


# ---------------------------------------------------------------------------- catalogue
@pytest.mark.parametrize("wp_id", sorted(WORKPIECES))
def test_workpiece_route_is_the_reference(wp_id: str) -> None:
    wp = WORKPIECES[wp_id]
    T = rasterize_target(wp)
    W = rasterize_ink(wp, _path_segments(wp, 0.15, 0.8, 0.003))
    mine, ref = score_masks(T, W, wp), score_weld(wp, W)
    # the reference works in m^2: equal up to float rounding of the pixel area
    assert mine.completion_pct == pytest.approx(ref.completion_pct, rel=1e-12)
    assert mine.accuracy == pytest.approx(ref.accuracy, rel=1e-12)
    assert mine.precision == pytest.approx(ref.precision, rel=1e-12)
    assert mine.unwelded_cross_sections == ref.unwelded_cross_sections
    assert mine.A_u_px / wp.px_per_m**2 == pytest.approx(ref.A_u_m2, rel=1e-12)
    assert mine.areas_m2()["wp"] == pytest.approx(ref.A_wp_m2)


SKELETON_TOLERANCE_PCT = 0.5
"""Stated agreement of the mask-only (skeleton) route with the reference on the catalogue."""


@pytest.mark.parametrize("wp_id", sorted(WORKPIECES))
def test_skeleton_route_agrees_with_reference(wp_id: str) -> None:
    wp = WORKPIECES[wp_id]
    T = rasterize_target(wp)
    stations = skeleton_stations(T)
    assert stations.length_px.sum() == pytest.approx(wp.seam_length_m * wp.px_per_m, rel=0.01)
    for f0, f1, radius in ((0, 0.5, wp.seam_width_m / 2), (0.2, 0.7, 0.003),
                           (0.1, 0.9, 0.001), (0.0, 1.0, 0.002), (0.3, 0.35, 0.004)):
        W = rasterize_ink(wp, _path_segments(wp, f0, f1, radius))
        ref, mine = score_weld(wp, W), score_masks(T, W, stations)
        tol = 1e-9 if wp_id == "butt_straight" else SKELETON_TOLERANCE_PCT  # exact: straight
        assert mine.completion_pct == pytest.approx(ref.completion_pct, abs=tol)
        assert mine.accuracy == pytest.approx(ref.accuracy, rel=1e-12)
        assert mine.precision == pytest.approx(ref.precision, rel=1e-12, abs=1e-15)


def test_straight_skeleton_stations_are_the_reference_columns() -> None:
    wp = WORKPIECES["butt_straight"]
    st_ = skeleton_stations(rasterize_target(wp))
    assert len(st_.length_px) == 480 and np.all(st_.length_px == 1.0)
    np.testing.assert_array_equal(np.sort(st_.path_px[:, 0]), np.arange(60, 540) + 0.5)


# ---------------------------------------------------------------------------- errors
def test_errors() -> None:
    T, _ = _rect()
    with pytest.raises(WeldScoreError, match="empty target"):
        score_masks(np.zeros_like(T), T)
    with pytest.raises(WeldScoreError, match="differ in size"):
        score_masks(T, T[:, :-1])
    with pytest.raises(WeldScoreError, match="2-D"):
        score_masks(T[None], T[None])
    with pytest.raises(WeldScoreError, match="workpiece 'butt_straight'"):
        score_masks(T, T, WORKPIECES["butt_straight"])
    with pytest.raises(ValueError, match="two"):
        Seam(((0.0, 0.0),), 1.0)


def test_disconnected_target_and_weld_on_one_part() -> None:
    T = np.zeros((20, 60), dtype=bool)
    T[2:6, 2:22] = True
    T[12:16, 30:50] = True
    W = T & (np.arange(60) < 25)[None, :]
    s = score_masks(T, W)
    assert s.A_t_px == 80 and s.completion_pct == pytest.approx(50.0, abs=2.0)


# ---------------------------------------------------------------------------- properties
@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.6, 1.0), st.floats(0.0, 1.0))
def test_area_identities(seed: int, p_target: float, p_weld: float) -> None:
    rng = np.random.default_rng(seed)
    T, seam = _rect()
    W = rng.random(T.shape) < p_weld
    T = T & (rng.random(T.shape) < p_target)
    if not T.any():
        T[15, 60] = True
    for route in (seam, None):
        s = score_masks(T, W, route)
        assert s.A_t_px + s.A_o_px == s.A_w_px
        assert s.A_t_px <= s.A_wp_px
        assert 0.0 <= s.accuracy <= 1.0
        assert s.precision is None if s.A_w_px == 0 else 0.0 <= s.precision <= 1.0
        assert 0.0 <= s.A_u_px <= s.A_wp_px and 0.0 <= s.completion_pct <= 100.0
        if s.A_t_px == 0:
            assert s.completion_pct == 0.0
        if s.A_t_px == s.A_wp_px:
            assert s.completion_pct == 100.0
