"""Weld scoring from masks: areas, accuracy, precision, completion (``weld_scoring.md``).

Given the target mask ``T`` and the weld mask ``W`` (boolean rasters of the same shape)::

    A_wp = |T|,  A_w = |W|,  A_t = |W and T|,  A_o = |W minus T|          [px]
    accuracy   = A_t / A_wp
    precision  = A_o / A_w            (None when A_w = 0: nothing was welded)
    completion = (A_wp - A_u) / A_wp x 100 %

``A_u`` is the target area of the cross-sections (perpendicular to the seam's path) that hold
no pixel of ``W and T``. Every cross-section ``k`` stands for a share ``A_wp l_k / sum(l)`` of
the target, ``l_k`` being the seam length it represents, so::

    A_u = A_wp * sum(l_k for unwelded k) / sum(l_k)

Cross-sections holding no target pixel have no area and are left out (``K`` counts the rest).

Where the cross-sections come from (argument ``seam`` of :func:`score_masks`):

- a :class:`~scenes_spec.workpieces.Workpiece`: the reference sampling of
  :func:`scenes_spec.workpieces.cross_sections` (``K`` equally spaced stations, ``l_k = L/K``,
  a sampled normal line per station), identical to :func:`scenes_spec.workpieces.score_weld`;
- a :class:`Seam` (a polyline in pixel coordinates and a width): the same rule, in pixels;
- ``None``: the seam path is derived from ``T`` itself (:func:`skeleton_stations`): the
  skeleton of ``T`` (Zhang-Suen thinning), its longest path per connected component, smoothed;
  each skeleton pixel is a station and its cross-section is the set of target pixels nearest
  to it (the perpendicular slice through that station).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from scenes_spec.workpieces import CrossSections, Workpiece, cross_sections


class WeldScoreError(ValueError):
    """Masks that cannot be scored (empty target, shape mismatch, not 2-D)."""


@dataclass(frozen=True)
class Seam:
    """A seam path in pixel coordinates.

    Parameters
    ----------
    points_px : array_like, shape (m, 2)
        Polyline vertices ``(x, y)`` [px]: ``x`` = column coordinate (pixel ``c`` spans
        ``[c, c + 1)``), ``y`` = row coordinate (row 0 at the top). Order = welding direction.
    width_px : float
        Width of the target band [px] (the span of each sampled cross-section).
    """

    points_px: tuple[tuple[float, float], ...]
    width_px: float

    def __post_init__(self) -> None:
        pts = np.asarray(self.points_px, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ValueError("seam needs at least two (x, y) vertices")
        if np.any(np.hypot(*np.diff(pts, axis=0).T) <= 0):
            raise ValueError("seam has repeated consecutive vertices")
        if not self.width_px > 0:
            raise ValueError("seam width must be positive")

    @classmethod
    def from_workpiece(cls, wp: Workpiece) -> Seam:
        """The workpiece's seam in pixels: ``x = u ppm``, ``y = (H - v) ppm``."""
        pts = tuple((u * wp.px_per_m, (wp.height_m - v) * wp.px_per_m) for u, v in wp.seam_m)
        return cls(pts, wp.seam_width_m * wp.px_per_m)


@dataclass(frozen=True)
class Stations:
    """Cross-sections of a target as a labelling.

    ``label[r, c]`` = station index of target pixel ``(r, c)`` (``-1`` off the target);
    ``length_px[k]`` = seam length represented by station ``k`` [px]; ``path_px`` = the
    station points ``(x, y)`` [px] (for figures).
    """

    label: np.ndarray
    length_px: np.ndarray
    path_px: np.ndarray


@dataclass(frozen=True)
class WeldScore:
    """Areas [px] and the paper's metrics.

    ``A_u_px`` is fractional (equal shares per unit of seam length). ``method`` is
    ``workpiece``, ``seam`` or ``skeleton`` (where the cross-sections came from).
    ``px_per_m`` (when known) converts areas to m^2 (:meth:`areas_m2`).
    """

    A_wp_px: int
    A_w_px: int
    A_t_px: int
    A_o_px: int
    A_u_px: float
    accuracy: float
    precision: float | None
    completion_pct: float
    cross_sections: int
    unwelded_cross_sections: int
    method: str
    px_per_m: float | None = None

    def areas_m2(self) -> dict[str, float] | None:
        """Areas in m^2 (``count / ppm^2``), or None when the resolution is unknown."""
        if self.px_per_m is None:
            return None
        px = 1.0 / self.px_per_m**2
        return {"wp": self.A_wp_px * px, "w": self.A_w_px * px, "t": self.A_t_px * px,
                "o": self.A_o_px * px, "u": self.A_u_px * px}

    def as_dict(self) -> dict[str, Any]:
        """The CLI/JSON form: ``accuracy, precision, completion_pct, areas {wp, w, t, o, u}``."""
        return {"accuracy": self.accuracy, "precision": self.precision,
                "completion_pct": self.completion_pct,
                "areas": {"wp": self.A_wp_px, "w": self.A_w_px, "t": self.A_t_px,
                          "o": self.A_o_px, "u": self.A_u_px}}


# ---------------------------------------------------------------------------- sampled lines
def seam_cross_sections(seam: Seam, shape: tuple[int, int]) -> CrossSections:
    """Reference cross-section sampling (``weld_scoring.md``) of a pixel-coordinate seam.

    ``K = max(1, round(L))`` stations at arc lengths ``s_k = (k + 1/2) L / K`` [px];
    ``M = max(2, ceil(w) + 1)`` samples at offsets ``a_j = -w/2 + j w / (M - 1)`` along the
    left normal ``n = (-t_y, t_x)`` (y pointing down); sample ``(x, y)`` lies in pixel
    ``(floor(y), floor(x))``.
    """
    pts = np.asarray(seam.points_px, dtype=float)
    seg = np.diff(pts, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    length = cum[-1]
    K = max(1, round(length))
    s = (np.arange(K) + 0.5) * length / K
    idx = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    tangent = seg[idx] / seg_len[idx, None]
    centre = pts[idx] + tangent * (s - cum[idx])[:, None]
    normal = np.column_stack([-tangent[:, 1], tangent[:, 0]])
    w = seam.width_px
    M = max(2, math.ceil(w) + 1)
    a = -w / 2 + np.arange(M) * w / (M - 1)
    sample = centre[:, None, :] + a[None, :, None] * normal[:, None, :]
    col = np.floor(sample[..., 0]).astype(np.int64)
    row = np.floor(sample[..., 1]).astype(np.int64)
    rows, cols = shape
    valid = (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
    return CrossSections(s, centre, normal, np.clip(row, 0, rows - 1),
                         np.clip(col, 0, cols - 1), valid)


# ---------------------------------------------------------------------------- skeleton
_NEIGHBOURS = ((-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1))
"""P2..P9 of Zhang & Suen (clockwise from north), as (drow, dcol)."""


def zhang_suen_thinning(mask: np.ndarray) -> np.ndarray:
    """One-pixel-wide, 8-connected skeleton of a binary mask (Zhang & Suen 1984).

    Two sub-iterations, repeated until nothing changes, delete a foreground pixel ``P1`` when
    ``2 <= B <= 6`` (B = foreground neighbours), ``A = 1`` (A = 0 -> 1 transitions in the
    cyclic sequence P2..P9) and ``P2 P4 P6 = 0, P4 P6 P8 = 0`` (first sub-iteration) or
    ``P2 P4 P8 = 0, P2 P6 P8 = 0`` (second).
    """
    img = np.pad(np.asarray(mask, dtype=bool), 1).astype(np.uint8)
    rows, cols = img.shape
    while True:
        changed = False
        for step in (0, 1):
            p = [img[1 + dr:rows - 1 + dr, 1 + dc:cols - 1 + dc] for dr, dc in _NEIGHBOURS]
            centre = img[1:-1, 1:-1]
            b = sum(x.astype(np.int16) for x in p)
            a = sum(((p[i] == 0) & (p[(i + 1) % 8] == 1)).astype(np.int16) for i in range(8))
            p2, p4, p6, p8 = p[0], p[2], p[4], p[6]
            if step == 0:
                c1, c2 = p2 * p4 * p6, p4 * p6 * p8
            else:
                c1, c2 = p2 * p4 * p8, p2 * p6 * p8
            delete = (centre == 1) & (b >= 2) & (b <= 6) & (a == 1) & (c1 == 0) & (c2 == 0)
            if delete.any():
                centre[delete] = 0
                changed = True
        if not changed:
            return img[1:-1, 1:-1].astype(bool)


def _longest_path(pixels: np.ndarray) -> np.ndarray:
    """Longest shortest path (tree diameter) through 8-connected pixels ``(row, col)``."""
    n = len(pixels)
    if n <= 2:
        return pixels
    index = {(int(r), int(c)): i for i, (r, c) in enumerate(pixels)}
    src, dst, weight = [], [], []
    for i, (r, c) in enumerate(pixels):
        for dr, dc in _NEIGHBOURS:
            j = index.get((int(r) + dr, int(c) + dc))
            if j is not None:
                src.append(i)
                dst.append(j)
                weight.append(math.hypot(dr, dc))
    graph = coo_matrix((weight, (src, dst)), shape=(n, n)).tocsr()
    d0 = dijkstra(graph, indices=0)
    a = int(np.argmax(np.where(np.isfinite(d0), d0, -1)))
    da, pred = dijkstra(graph, indices=a, return_predecessors=True)
    b = int(np.argmax(np.where(np.isfinite(da), da, -1)))
    path = [b]
    while path[-1] != a:
        path.append(int(pred[path[-1]]))
    return pixels[path[::-1]]


def _smooth(points: np.ndarray, half_window: int) -> np.ndarray:
    """Symmetric moving average; the window shrinks at the ends so it stays centred."""
    n = len(points)
    out = np.empty_like(points)
    csum = np.vstack([np.zeros((1, 2)), np.cumsum(points, axis=0)])
    for i in range(n):
        h = min(half_window, i, n - 1 - i)
        out[i] = (csum[i + h + 1] - csum[i - h]) / (2 * h + 1)
    return out


def _extend_ends(pts: np.ndarray, sub: np.ndarray, radius: float, h: int) -> np.ndarray:
    """Prolong both path ends to the estimated seam ends (thinning shortens round caps).

    From end ``e`` with outward tangent ``t`` (over ``min(h, n - 1)`` points), the boundary
    is ``s_b = max(proj) + 1/2`` over the component's pixel centres within 1/2 px of the ray
    ``e + s t`` (``0 < proj <= 2 r + 2``). A round cap of radius ``r`` (the median distance
    transform along the path) puts the seam end at ``s_b - r``; points ``e + k t``,
    ``k = 1, 2, ... <= s_b - r - 1/2``, are added: 1 px apart, the last one half a pixel inside
    the end, like the reference's stations ``s_k = (k + 1/2) L / K``.
    """
    if len(pts) < 2:
        return pts
    rr, cc = np.nonzero(sub)
    centres = np.column_stack([cc + 0.5, rr + 0.5])
    m = min(h, len(pts) - 1)
    out = [pts]
    for end, inner, where in ((pts[0], pts[m], 0), (pts[-1], pts[-1 - m], 1)):
        t = end - inner
        norm = float(np.hypot(*t))
        if norm == 0.0:
            continue
        t = t / norm
        rel = centres - end
        proj = rel @ t
        perp = np.abs(rel[:, 0] * t[1] - rel[:, 1] * t[0])
        ray = (perp <= 0.5) & (proj > 0) & (proj <= 2.0 * radius + 2.0)
        if not ray.any():
            continue
        s_b = float(proj[ray].max()) + 0.5
        n_new = int(math.floor(s_b - radius - 0.5 + 1e-9))
        if n_new <= 0:
            continue
        extra = end + np.arange(1, n_new + 1)[:, None] * t
        out = [extra[::-1], *out] if where == 0 else [*out, extra]
    return np.vstack(out)


def skeleton_stations(target: np.ndarray) -> Stations:
    """Cross-sections of a target mask without its seam: its skeleton is the seam path.

    Per 8-connected component of ``T`` (a component of at most 4 pixels is one station of
    length 1 px):

    1. skeleton ``S`` = Zhang-Suen thinning of the component;
    2. path = the longest shortest path through ``S`` (Dijkstra on the 8-neighbour graph,
       steps 1 or sqrt 2 [px]); spurs are dropped;
    2b. thinning stops short of round caps, so both ends are prolonged along their tangent to
       the estimated seam end (:func:`_extend_ends`);
    3. station points = the path's pixel centres ``(c + 1/2, r + 1/2)`` smoothed by a centred
       moving average over ``2h + 1`` points, ``h = clip(round(max DT / 2), 1, 25)``, DT being the
       component's Euclidean distance transform (max DT is about the half-width);
    4. cross-section of station ``i`` = the component's pixels whose nearest station point is
       ``i`` (pixel centre to point, Euclidean): the perpendicular slice through ``i`` (caps
       beyond the path ends fall to the end stations);
    5. seam length of station ``i``: ``l_i = (d_{i-1} + d_i) / 2`` with ``d_i`` the distance
       between consecutive station points and ``d_{-1} = d_{n-1} = 1`` px at the ends, so a
       straight axis-aligned path gives every station ``1`` px.
    """
    T = np.asarray(target, dtype=bool)
    label = np.full(T.shape, -1, dtype=np.int64)
    n_comp, comp = cv2.connectedComponents(T.astype(np.uint8), connectivity=8)
    lengths: list[np.ndarray] = []
    paths: list[np.ndarray] = []
    offset = 0
    for k in range(1, n_comp):
        rr, cc = np.nonzero(comp == k)
        if len(rr) <= 4:  # a speck: one station at its centre
            label[rr, cc] = offset
            lengths.append(np.ones(1))
            paths.append(np.array([[cc.mean() + 0.5, rr.mean() + 0.5]]))
            offset += 1
            continue
        r0, r1, c0, c1 = rr.min(), rr.max() + 1, cc.min(), cc.max() + 1
        sub = comp[r0:r1, c0:c1] == k
        skel = zhang_suen_thinning(sub)
        sk_pix = np.argwhere(skel)
        if len(sk_pix) == 0:  # cannot happen for a non-empty component; keep it safe
            sk_pix = np.argwhere(sub)[:1]
        path = _longest_path(sk_pix).astype(float)
        dist = cv2.distanceTransform(np.pad(sub, 1).astype(np.uint8), cv2.DIST_L2,
                                     cv2.DIST_MASK_PRECISE)
        h = int(np.clip(round(float(dist.max()) / 2), 1, 25))
        pts = _smooth(path[:, ::-1] + 0.5, h)  # (x, y) = (col + 1/2, row + 1/2)
        pr = path.astype(np.int64)
        radius = float(np.median(dist[pr[:, 0] + 1, pr[:, 1] + 1]))
        pts = _extend_ends(pts, sub, radius, h)
        d = np.hypot(*np.diff(pts, axis=0).T) if len(pts) > 1 else np.zeros(0)
        ext = np.concatenate([[1.0], d, [1.0]])
        lengths.append((ext[:-1] + ext[1:]) / 2)
        _, nearest = cKDTree(pts).query(np.column_stack([cc - c0 + 0.5, rr - r0 + 0.5]))
        label[rr, cc] = np.asarray(nearest, dtype=np.int64) + offset
        paths.append(pts + np.array([c0, r0], dtype=float))
        offset += len(pts)
    if not paths:
        return Stations(label, np.zeros(0), np.zeros((0, 2)))
    return Stations(label, np.concatenate(lengths), np.vstack(paths))


# ---------------------------------------------------------------------------- scoring
def _as_mask(name: str, mask: Any) -> np.ndarray:
    arr = np.asarray(mask)
    if arr.ndim != 2:
        raise WeldScoreError(f"{name} mask must be 2-D, got shape {arr.shape}")
    return arr.astype(bool, copy=False)


def score_masks(target: np.ndarray, weld: np.ndarray,
                seam: Workpiece | Seam | CrossSections | Stations | None = None, *,
                px_per_m: float | None = None) -> WeldScore:
    """Score a weld mask ``W`` against a target mask ``T`` (see the module docstring).

    Parameters
    ----------
    target, weld : array_like of bool, shape (rows, cols)
        ``T`` and ``W`` (nonzero = in the mask). Clip ``W`` to the plate before calling when
        the plate is not the whole raster.
    seam : Workpiece, Seam, CrossSections, Stations or None
        Where the cross-sections come from; ``None`` derives them from ``T``
        (:func:`skeleton_stations`).
    px_per_m : float, optional
        Raster resolution [px/m] for :meth:`WeldScore.areas_m2` (taken from a workpiece).

    Raises
    ------
    WeldScoreError
        Masks not 2-D or of different shapes, a workpiece of another raster shape, or an
        empty target (``A_wp = 0``: nothing to weld, the metrics are undefined).
    """
    T, W = _as_mask("target", target), _as_mask("weld", weld)
    if T.shape != W.shape:
        raise WeldScoreError(f"target mask {T.shape} and weld mask {W.shape} differ in size")
    A_wp = int(np.count_nonzero(T))
    if A_wp == 0:
        raise WeldScoreError("empty target mask (A_wp = 0): nothing to weld, cannot score")
    WT = W & T
    A_w = int(np.count_nonzero(W))
    A_t = int(np.count_nonzero(WT))
    A_o = A_w - A_t
    if isinstance(seam, Workpiece):
        if T.shape != seam.shape_px:
            raise WeldScoreError(f"masks {T.shape} do not match workpiece {seam.id!r} "
                                 f"raster {seam.shape_px}")
        px_per_m = seam.px_per_m if px_per_m is None else px_per_m
        method, seam = "workpiece", cross_sections(seam)
    elif isinstance(seam, Seam):
        method, seam = "seam", seam_cross_sections(seam, T.shape)
    elif isinstance(seam, CrossSections):
        method = "seam"
    else:
        method = "skeleton"
    if isinstance(seam, CrossSections):
        present = np.any(T[seam.row, seam.col] & seam.valid, axis=1)
        welded = np.any(WT[seam.row, seam.col] & seam.valid, axis=1)[present]
        share = np.ones(len(welded))
    else:
        stations = skeleton_stations(T) if seam is None else seam
        if stations.label.shape != T.shape:
            raise WeldScoreError(f"stations {stations.label.shape} do not match {T.shape}")
        n = len(stations.length_px)
        present = np.bincount(stations.label[T], minlength=n) > 0
        welded = (np.bincount(stations.label[WT], minlength=n) > 0)[present]
        share = stations.length_px[present]
    if len(welded) == 0:
        raise WeldScoreError("no cross-section of the seam meets the target mask")
    K = len(welded)
    unwelded = int(K - np.count_nonzero(welded))
    if unwelded in (0, K):  # exact ends (no rounding of the share sums)
        A_u = float(A_wp) if unwelded == K else 0.0
    else:
        A_u = min(float(A_wp * share[~welded].sum() / share.sum()), float(A_wp))
    return WeldScore(
        A_wp_px=A_wp, A_w_px=A_w, A_t_px=A_t, A_o_px=A_o, A_u_px=A_u,
        accuracy=A_t / A_wp, precision=A_o / A_w if A_w > 0 else None,
        completion_pct=(A_wp - A_u) / A_wp * 100.0, cross_sections=K,
        unwelded_cross_sections=unwelded, method=method, px_per_m=px_per_m)
