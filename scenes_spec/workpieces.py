"""Welding workpieces: geometry, raster, screenshot palette, reference scoring and PNG codec.

Plate frame ``(u, v, n)`` [m]
    Origin at the plate's lower-left corner as seen by the welder facing the plate; ``u``
    along the bottom edge to the right, ``v`` along the left edge upwards, ``n = u x v`` out
    of the plate towards the welder (right-handed). The plate surface is ``n = 0`` and covers
    ``[0, width_m] x [0, height_m]`` (or the polygon ``outline_m`` inside that rectangle).
Seam
    A polyline in ``(u, v)`` [m]; its vertex order is the welding direction. The *target*
    ``T`` is every point within ``seam_width_m / 2`` of the polyline (round caps and joins).
Raster (also the screenshot's pixel grid)
    ``cols = width_m * px_per_m``, ``rows = height_m * px_per_m`` (both integers). Row 0 is
    the plate's top edge (image convention). Pixel ``(row, col)`` covers
    ``u in [col, col + 1) / px_per_m`` and ``v in (H - (row + 1) / px_per_m, H - row / px_per_m]``;
    its centre is ``u = (col + 0.5) / px_per_m``, ``v = H - (row + 0.5) / px_per_m``. A point
    maps to ``col = floor(u px_per_m)``, ``row = floor((H - v) px_per_m)``. A pixel belongs to
    a region when its *centre* does (no anti-aliasing).
Screenshot
    An RGB PNG of exactly ``rows x cols`` pixels, every pixel one of the palette colours,
    painted in this order: ``outside`` (off the plate outline), ``plate``, ``target``,
    ``ink`` (ink on top). The weld ``W`` is the set of ink-coloured pixels on the plate.
Ink
    Each ink segment ``(u0, v0) -> (u1, v1)`` with radius ``r`` paints every pixel whose
    centre lies within ``r`` of the segment (a capsule); a point deposit has ``u0 = u1``.

Scoring (accuracy, precision, completion) is specified in ``scenes_spec/weld_scoring.md``
and implemented here as :func:`score_weld` (the reference the replayer must agree with).
"""

from __future__ import annotations

import itertools
import math
import struct
import zlib
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np

RGB = tuple[int, int, int]


@dataclass(frozen=True)
class Palette:
    """Screenshot colours (8-bit sRGB triplets); all four must differ."""

    plate: RGB = (70, 74, 82)
    target: RGB = (255, 196, 0)
    ink: RGB = (0, 190, 255)
    outside: RGB = (0, 0, 0)

    def as_dict(self) -> dict[str, list[int]]:
        return {k: list(getattr(self, k)) for k in ("plate", "target", "ink", "outside")}


@dataclass(frozen=True)
class Workpiece:
    """One welding workpiece (all lengths in metres, in the plate frame).

    Parameters
    ----------
    id : str
        Catalogue identifier used on the wire (``set_workpiece``), ``[a-z0-9_-]+``.
    title : str
        Human-readable name.
    joint : str
        Kind of joint drawn (``butt``, ``fillet``, ``arc``); informational.
    width_m, height_m : float
        Plate size [m].
    seam_m : tuple of (u, v)
        Seam polyline [m], at least two distinct vertices; order = welding direction.
    seam_width_m : float
        Width of the target band around the seam [m].
    px_per_m : float
        Raster resolution [px/m]; ``width_m * px_per_m`` and ``height_m * px_per_m`` must be
        integers.
    ink_radius_m : float
        Radius of the ink bead the scene deposits [m].
    palette : Palette
        Screenshot colours.
    outline_m : tuple of (u, v), optional
        Plate outline polygon [m] when the plate is not the full rectangle.
    """

    id: str
    title: str
    joint: str
    width_m: float
    height_m: float
    seam_m: tuple[tuple[float, float], ...]
    seam_width_m: float
    px_per_m: float = 2000.0
    ink_radius_m: float = 0.004
    palette: Palette = field(default_factory=Palette)
    outline_m: tuple[tuple[float, float], ...] | None = None

    def __post_init__(self) -> None:
        if self.width_m <= 0 or self.height_m <= 0 or self.seam_width_m <= 0:
            raise ValueError(f"{self.id}: sizes must be positive")
        for size in (self.width_m, self.height_m):
            px = size * self.px_per_m
            if abs(px - round(px)) > 1e-6:
                raise ValueError(f"{self.id}: plate size x px_per_m must be an integer, got {px}")
        pts = np.asarray(self.seam_m, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ValueError(f"{self.id}: seam needs at least two (u, v) vertices")
        if np.any(np.hypot(*np.diff(pts, axis=0).T) <= 0):
            raise ValueError(f"{self.id}: seam has repeated consecutive vertices")
        inside = ((pts[:, 0] >= 0) & (pts[:, 0] <= self.width_m)
                  & (pts[:, 1] >= 0) & (pts[:, 1] <= self.height_m))
        if not inside.all():
            raise ValueError(f"{self.id}: seam leaves the plate")
        colours = {self.palette.plate, self.palette.target, self.palette.ink,
                   self.palette.outside}
        if len(colours) != 4:
            raise ValueError(f"{self.id}: palette colours must all differ")

    @property
    def shape_px(self) -> tuple[int, int]:
        """Raster shape ``(rows, cols)`` [px]."""
        return (round(self.height_m * self.px_per_m), round(self.width_m * self.px_per_m))

    @property
    def seam(self) -> np.ndarray:
        """Seam vertices, shape (m, 2) [m]."""
        return np.asarray(self.seam_m, dtype=float)

    @property
    def seam_length_m(self) -> float:
        """Length of the seam polyline [m]."""
        return float(np.hypot(*np.diff(self.seam, axis=0).T).sum())

    @property
    def pixel_area_m2(self) -> float:
        """Area of one pixel [m^2]."""
        return 1.0 / self.px_per_m**2

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready definition (what a scene implementation needs to build the plate)."""
        return {
            "id": self.id, "title": self.title, "joint": self.joint,
            "width_m": self.width_m, "height_m": self.height_m,
            "seam_m": [list(p) for p in self.seam_m], "seam_width_m": self.seam_width_m,
            "px_per_m": self.px_per_m, "shape_px": list(self.shape_px),
            "ink_radius_m": self.ink_radius_m, "palette": self.palette.as_dict(),
            "outline_m": None if self.outline_m is None else [list(p) for p in self.outline_m],
        }


def _arc(centre: tuple[float, float], radius: float, start_deg: float, stop_deg: float,
         step_deg: float) -> tuple[tuple[float, float], ...]:
    n = int(round(abs(stop_deg - start_deg) / step_deg))
    angles = np.radians(np.linspace(start_deg, stop_deg, n + 1))
    return tuple((round(centre[0] + radius * math.cos(a), 6),
                  round(centre[1] + radius * math.sin(a), 6)) for a in angles)


WORKPIECES: dict[str, Workpiece] = {
    wp.id: wp for wp in (
        Workpiece("butt_straight", "Straight butt seam", "butt", 0.30, 0.20,
                  ((0.03, 0.10), (0.27, 0.10)), 0.008),
        Workpiece("fillet_l", "L-shaped fillet seam", "fillet", 0.30, 0.20,
                  ((0.06, 0.17), (0.06, 0.05), (0.26, 0.05)), 0.008),
        Workpiece("arc_curved", "Curved (arc) seam", "arc", 0.30, 0.20,
                  _arc((0.15, 0.03), 0.12, 160.0, 20.0, 5.0), 0.008),
    )
}
"""The catalogue. The arc seam is the polyline through its 5-degree vertices (exactly)."""

DEFAULT_WORKPIECE = "butt_straight"


def get_workpiece(workpiece_id: str) -> Workpiece:
    """Catalogue lookup; raises ``KeyError`` naming the known IDs."""
    try:
        return WORKPIECES[workpiece_id]
    except KeyError:
        raise KeyError(f"unknown workpiece {workpiece_id!r}; known: "
                       f"{', '.join(sorted(WORKPIECES))}") from None


def catalogue() -> dict[str, Any]:
    """Every workpiece as JSON-ready data (``python -m scenes_spec.workpieces`` prints it)."""
    return {"workpieces": [wp.as_dict() for wp in WORKPIECES.values()]}


# ---------------------------------------------------------------------------- raster
def pixel_centres(wp: Workpiece) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates: ``u`` per column (cols,) and ``v`` per row (rows,) [m]."""
    rows, cols = wp.shape_px
    u = (np.arange(cols) + 0.5) / wp.px_per_m
    v = wp.height_m - (np.arange(rows) + 0.5) / wp.px_per_m
    return u, v


def uv_to_pixel(wp: Workpiece, u: np.ndarray | float,
                v: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Pixel ``(row, col)`` containing the point(s) ``(u, v)`` [m] (may lie off the raster)."""
    col = np.floor(np.asarray(u, dtype=float) * wp.px_per_m).astype(np.int64)
    row = np.floor((wp.height_m - np.asarray(v, dtype=float)) * wp.px_per_m).astype(np.int64)
    return row, col


def _segment_distance(pu: np.ndarray, pv: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points ``(pu, pv)`` (broadcast) to the segment ``a -> b`` [m]."""
    d = b - a
    length2 = float(d @ d)
    if length2 == 0.0:
        return np.hypot(pu - a[0], pv - a[1])
    t = np.clip(((pu - a[0]) * d[0] + (pv - a[1]) * d[1]) / length2, 0.0, 1.0)
    return np.hypot(pu - (a[0] + t * d[0]), pv - (a[1] + t * d[1]))


def polyline_distance(points_uv: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    """Distance of each point (n, 2) to a polyline (m, 2) [m]."""
    pts = np.asarray(points_uv, dtype=float).reshape(-1, 2)
    best = np.full(len(pts), np.inf)
    for a, b in itertools.pairwise(polyline):
        best = np.minimum(best, _segment_distance(pts[:, 0], pts[:, 1], a, b))
    return best


def rasterize_target(wp: Workpiece) -> np.ndarray:
    """Target mask ``T``: pixels whose centre lies within ``seam_width_m / 2`` of the seam.

    Returns
    -------
    numpy.ndarray of bool, shape ``wp.shape_px`` (a fresh copy; the raster is cached)
    """
    return _target(wp).copy()


@lru_cache(maxsize=32)
def _target(wp: Workpiece) -> np.ndarray:
    seam = wp.seam
    segments = np.column_stack([seam[:-1], seam[1:], np.full(len(seam) - 1, wp.seam_width_m / 2)])
    mask = rasterize_ink(wp, segments)  # union of capsules = distance to the polyline <= w/2
    mask.flags.writeable = False
    return mask


def rasterize_plate(wp: Workpiece) -> np.ndarray:
    """Plate mask: pixels whose centre lies on the plate (even-odd rule for ``outline_m``)."""
    return _plate(wp).copy()


@lru_cache(maxsize=32)
def _plate(wp: Workpiece) -> np.ndarray:
    rows, cols = wp.shape_px
    if wp.outline_m is None:
        full = np.ones((rows, cols), dtype=bool)
        full.flags.writeable = False
        return full
    u, v = pixel_centres(wp)
    uu, vv = np.meshgrid(u, v)
    poly = np.asarray(wp.outline_m, dtype=float)
    inside = np.zeros((rows, cols), dtype=bool)
    for (u0, v0), (u1, v1) in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        if v0 == v1:
            continue
        crosses = (v0 > vv) != (v1 > vv)
        u_cross = u0 + (vv - v0) * (u1 - u0) / (v1 - v0)
        inside ^= crosses & (uu < u_cross)
    inside.flags.writeable = False
    return inside


def rasterize_ink(wp: Workpiece, segments: np.ndarray | list) -> np.ndarray:
    """Weld mask ``W`` from ink segments, clipped to the plate.

    Parameters
    ----------
    segments : array_like, shape (n, 5)
        Rows ``(u0_m, v0_m, u1_m, v1_m, radius_m)``.

    Returns
    -------
    numpy.ndarray of bool, shape ``wp.shape_px``
    """
    mask = np.zeros(wp.shape_px, dtype=bool)
    paint_ink(wp, mask, segments)
    return mask & _plate(wp)


_BATCH_WINDOW_PX = 48 * 48
"""Segments whose pixel box has at most this many pixels are painted together (vectorised)."""


def paint_ink(wp: Workpiece, mask: np.ndarray, segments: np.ndarray | list) -> None:
    """Set, in place, every pixel of ``mask`` within a segment's capsule (not plate-clipped).

    Pixel ``(row, col)`` is painted by segment ``a -> b`` of radius ``r`` when its centre
    ``p`` satisfies ``|p - (a + t (b - a))| <= r`` with
    ``t = clip((p - a).(b - a) / |b - a|^2, 0, 1)`` (``t = 0`` for a point deposit), tested
    inside the segment's box ``[min(u) - r, max(u) + r] x [min(v) - r, max(v) + r]``.
    Short segments (box up to ``_BATCH_WINDOW_PX`` pixels, e.g. one frame of a stroke) are
    evaluated together in one array operation; the arithmetic is the same either way.
    """
    seg = np.asarray(segments, dtype=float).reshape(-1, 5)
    if len(seg) == 0:
        return
    rows, cols = wp.shape_px
    ppm, H = wp.px_per_m, wp.height_m
    u0, v0, u1, v1, r = seg.T
    c0 = np.maximum(np.ceil((np.minimum(u0, u1) - r) * ppm - 0.5), 0)
    c1 = np.minimum(np.floor((np.maximum(u0, u1) + r) * ppm - 0.5), cols - 1)
    r0 = np.maximum(np.ceil((H - np.maximum(v0, v1) - r) * ppm - 0.5), 0)
    r1 = np.minimum(np.floor((H - np.minimum(v0, v1) + r) * ppm - 0.5), rows - 1)
    ok = (c0 <= c1) & (r0 <= r1)
    n_c = np.where(ok, c1 - c0 + 1, 0).astype(np.int64)
    n_r = np.where(ok, r1 - r0 + 1, 0).astype(np.int64)
    small = ok & (n_c * n_r <= _BATCH_WINDOW_PX) & (len(seg) > 8)  # few: the loop is faster
    u, v = pixel_centres(wp)
    for i in np.flatnonzero(ok & ~small):
        ci0, ci1, ri0, ri1 = int(c0[i]), int(c1[i]), int(r0[i]), int(r1[i])
        uu, vv = np.meshgrid(u[ci0:ci1 + 1], v[ri0:ri1 + 1])
        d = _segment_distance(uu, vv, seg[i, :2], seg[i, 2:4])
        mask[ri0:ri1 + 1, ci0:ci1 + 1] |= d <= r[i]
    all_small = np.flatnonzero(small)
    for start in range(0, len(all_small), 256):  # chunks keep the temporaries in cache
        _paint_window(mask, seg, all_small[start:start + 256], c0, c1, r0, r1, n_c, n_r, u, v)


def _paint_window(mask: np.ndarray, seg: np.ndarray, idx: np.ndarray, c0: np.ndarray,
                  c1: np.ndarray, r0: np.ndarray, r1: np.ndarray, n_c: np.ndarray,
                  n_r: np.ndarray, u: np.ndarray, v: np.ndarray) -> None:
    """Vectorised :func:`paint_ink` of the short segments ``idx`` over a common window."""
    rows, cols = mask.shape
    u0, v0, u1, v1, r = seg.T
    wc, wr = int(n_c[idx].max()), int(n_r[idx].max())
    cc = c0[idx, None, None].astype(np.int64) + np.arange(wc)[None, None, :]
    rr = r0[idx, None, None].astype(np.int64) + np.arange(wr)[None, :, None]
    inside = (cc <= c1[idx, None, None]) & (rr <= r1[idx, None, None])
    cc_safe, rr_safe = np.minimum(cc, cols - 1), np.minimum(rr, rows - 1)
    pu, pv = u[cc_safe], v[rr_safe]
    a0, a1 = u0[idx, None, None], v0[idx, None, None]
    d0, d1 = (u1 - u0)[idx, None, None], (v1 - v0)[idx, None, None]
    length2 = d0 * d0 + d1 * d1
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(length2 == 0.0, 0.0,
                     np.clip(((pu - a0) * d0 + (pv - a1) * d1) / length2, 0.0, 1.0))
    hit = inside & (np.hypot(pu - (a0 + t * d0), pv - (a1 + t * d1)) <= r[idx, None, None])
    mask[np.broadcast_to(rr_safe, hit.shape)[hit], np.broadcast_to(cc_safe, hit.shape)[hit]] = True


def render_image(wp: Workpiece, weld: np.ndarray | None = None) -> np.ndarray:
    """Screenshot raster (rows, cols, 3) uint8: outside, plate, target, then ink on top."""
    pal = wp.palette
    plate = rasterize_plate(wp)
    img = np.empty((*wp.shape_px, 3), dtype=np.uint8)
    img[...] = pal.outside
    img[plate] = pal.plate
    img[rasterize_target(wp)] = pal.target
    if weld is not None:
        img[np.asarray(weld, dtype=bool) & plate] = pal.ink
    return img


def weld_from_image(wp: Workpiece, image: np.ndarray) -> np.ndarray:
    """Weld mask ``W`` from a screenshot: ink-coloured pixels on the plate.

    Raises ``ValueError`` when the image does not have the workpiece's raster shape.
    """
    img = np.asarray(image)
    if img.shape[:2] != wp.shape_px or img.ndim != 3 or img.shape[2] < 3:
        raise ValueError(f"{wp.id}: expected a {wp.shape_px} RGB image, got {img.shape}")
    ink = np.all(img[..., :3] == np.asarray(wp.palette.ink, dtype=img.dtype), axis=-1)
    return ink & rasterize_plate(wp)


# ---------------------------------------------------------------------------- scoring
@dataclass(frozen=True)
class CrossSections:
    """Cross-section sampling of the seam (see ``weld_scoring.md``).

    ``row``/``col`` have shape (K, M): the pixel of sample ``j`` of cross-section ``k``;
    ``valid`` marks samples that fall on the raster.
    """

    stations_m: np.ndarray
    centre_uv: np.ndarray
    normal_uv: np.ndarray
    row: np.ndarray
    col: np.ndarray
    valid: np.ndarray


def cross_sections(wp: Workpiece) -> CrossSections:
    """Sample the target's cross-sections perpendicular to the seam path.

    ``K = max(1, round(L px_per_m))`` stations at arc lengths ``s_k = (k + 1/2) L / K``;
    at each, ``M = max(2, ceil(w px_per_m) + 1)`` points at offsets
    ``a_j = -w/2 + j w / (M - 1)`` along the left normal of the segment holding ``s_k``.
    """
    seam = wp.seam
    seg = np.diff(seam, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    length = cum[-1]
    K = max(1, round(length * wp.px_per_m))
    s = (np.arange(K) + 0.5) * length / K
    idx = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    tangent = seg[idx] / seg_len[idx, None]
    centre = seam[idx] + tangent * (s - cum[idx])[:, None]
    normal = np.column_stack([-tangent[:, 1], tangent[:, 0]])
    w = wp.seam_width_m
    M = max(2, math.ceil(w * wp.px_per_m) + 1)
    a = -w / 2 + np.arange(M) * w / (M - 1)
    pts = centre[:, None, :] + a[None, :, None] * normal[:, None, :]
    row, col = uv_to_pixel(wp, pts[..., 0], pts[..., 1])
    rows, cols = wp.shape_px
    valid = (row >= 0) & (row < rows) & (col >= 0) & (col < cols)
    return CrossSections(s, centre, normal, np.clip(row, 0, rows - 1),
                         np.clip(col, 0, cols - 1), valid)


@dataclass(frozen=True)
class WeldScore:
    """Areas [m^2] and the paper's metrics (``precision`` is None when nothing was welded)."""

    A_wp_m2: float
    A_w_m2: float
    A_t_m2: float
    A_o_m2: float
    A_u_m2: float
    accuracy: float
    precision: float | None
    completion_pct: float
    cross_sections: int
    unwelded_cross_sections: int

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def score_weld(wp: Workpiece, weld: np.ndarray) -> WeldScore:
    """Reference scoring of a weld mask ``W`` against the workpiece's target ``T``."""
    T = rasterize_target(wp)
    W = np.asarray(weld, dtype=bool) & rasterize_plate(wp)
    if W.shape != T.shape:
        raise ValueError(f"{wp.id}: weld mask shape {W.shape} != raster {T.shape}")
    WT = W & T
    cs = cross_sections(wp)
    present = np.any(T[cs.row, cs.col] & cs.valid, axis=1)  # all of them for a seam band
    welded = np.any(WT[cs.row, cs.col] & cs.valid, axis=1)[present]
    K = len(welded)
    unwelded = int(K - welded.sum())
    px = wp.pixel_area_m2
    A_wp, A_w = T.sum() * px, W.sum() * px
    A_t, A_o = WT.sum() * px, (W & ~T).sum() * px
    A_u = A_wp * unwelded / K
    return WeldScore(
        A_wp_m2=float(A_wp), A_w_m2=float(A_w), A_t_m2=float(A_t), A_o_m2=float(A_o),
        A_u_m2=float(A_u), accuracy=float(A_t / A_wp),
        precision=float(A_o / A_w) if A_w > 0 else None,
        completion_pct=float((A_wp - A_u) / A_wp * 100.0),
        cross_sections=K, unwelded_cross_sections=unwelded)


# ---------------------------------------------------------------------------- PNG codec
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _chunk(kind: bytes, data: bytes) -> bytes:
    return (struct.pack(">I", len(data)) + kind + data
            + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))


def encode_png(rgb: np.ndarray, *, level: int = 6) -> bytes:
    """Encode an 8-bit RGB image (rows, cols, 3) as PNG (filter 0, no interlace)."""
    img = np.ascontiguousarray(rgb, dtype=np.uint8)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"expected (rows, cols, 3) uint8, got {img.shape}")
    rows, cols = img.shape[:2]
    raw = np.zeros((rows, cols * 3 + 1), dtype=np.uint8)
    raw[:, 1:] = img.reshape(rows, cols * 3)
    ihdr = struct.pack(">IIBBBBB", cols, rows, 8, 2, 0, 0, 0)
    return (_PNG_SIGNATURE + _chunk(b"IHDR", ihdr)
            + _chunk(b"IDAT", zlib.compress(raw.tobytes(), level)) + _chunk(b"IEND", b""))


def _unfilter(kind: int, line: np.ndarray, prev: np.ndarray, bpp: int) -> np.ndarray:
    if kind == 0:
        return line
    if kind == 2:
        return line + prev  # uint8 wraps modulo 256
    out = bytearray(line.tobytes())
    up = prev.tobytes()
    for i in range(len(out)):
        left = out[i - bpp] if i >= bpp else 0
        if kind == 1:
            pred = left
        elif kind == 3:
            pred = (left + up[i]) >> 1
        elif kind == 4:
            ul = up[i - bpp] if i >= bpp else 0
            p = left + up[i] - ul
            pa, pb, pc = abs(p - left), abs(p - up[i]), abs(p - ul)
            pred = left if pa <= pb and pa <= pc else (up[i] if pb <= pc else ul)
        else:
            raise ValueError(f"PNG: bad filter type {kind}")
        out[i] = (out[i] + pred) & 0xFF
    return np.frombuffer(bytes(out), dtype=np.uint8)


def decode_png(data: bytes) -> np.ndarray:
    """Decode an 8-bit, non-interlaced grey/RGB/RGBA PNG into (rows, cols, channels) uint8."""
    if not data.startswith(_PNG_SIGNATURE):
        raise ValueError("not a PNG (bad signature)")
    pos, idat, header = len(_PNG_SIGNATURE), [], None
    while pos + 8 <= len(data):
        length, kind = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + length]
        pos += 12 + length
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
    if header is None:
        raise ValueError("PNG without IHDR")
    cols, rows, depth, colour, _, _, interlace = header
    channels = {0: 1, 2: 3, 4: 2, 6: 4}.get(colour)
    if depth != 8 or channels is None or interlace:
        raise ValueError(f"unsupported PNG (depth {depth}, colour {colour}, interlace {interlace})")
    raw = np.frombuffer(zlib.decompress(b"".join(idat)), dtype=np.uint8)
    stride = cols * channels
    raw = raw[: rows * (stride + 1)].reshape(rows, stride + 1)
    out = np.empty((rows, stride), dtype=np.uint8)
    prev = np.zeros(stride, dtype=np.uint8)
    for r in range(rows):
        prev = out[r] = _unfilter(int(raw[r, 0]), raw[r, 1:], prev, channels)
    return out.reshape(rows, cols, channels)


if __name__ == "__main__":  # pragma: no cover - prints the catalogue for scene developers
    import json

    print(json.dumps(catalogue(), indent=2))
