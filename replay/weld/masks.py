"""Masks from screenshots and mask files (OpenCV): palette matching, PNG reading.

Palette matching
    A pixel has palette colour ``c`` when every channel lies within ``tolerance`` of it:
    ``|R - c_R| <= tol, |G - c_G| <= tol, |B - c_B| <= tol`` (``cv2.inRange`` on the box
    ``[c - tol, c + tol]``, clipped to 0..255). ``tolerance = 0`` is the contract's exact rule
    (``weld_scoring.md``: the screenshot has only palette colours); a few units absorb colour
    drift of re-encoded images. The tolerance must stay below half the smallest channel
    distance between palette colours or the boxes overlap (checked).
Optional clean-up
    ``open_px = k > 0`` applies a morphological opening (erode then dilate) with a
    ``(2k + 1) x (2k + 1)`` elliptical kernel to the weld mask, removing specks thinner than
    ``2k + 1`` pixels (stray pixels of a lossy image). Off by default: it changes the areas.
Images
    Arrays are RGB (``cv2.imread`` gives BGR; :func:`read_png_rgb` converts).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from scenes_spec.workpieces import (
    WORKPIECES,
    Palette,
    Workpiece,
    rasterize_plate,
    rasterize_target,
)

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


class WeldImageError(ValueError):
    """An image or mask file that cannot be used; the message names the file."""


@dataclass(frozen=True)
class ImageMasks:
    """Masks of a screenshot (bool, image shape).

    ``target``: ``T`` (exact from the workpiece raster when one is given, else the
    target-coloured pixels); ``weld``: ``W`` (ink-coloured, on the plate); ``plate``: the
    plate pixels; ``workpiece``: the workpiece used (None for a bare palette);
    ``mismatch_px``: pixels whose colour contradicts the workpiece's raster (target colour off
    ``T``, plate colour on ``T``, outside colour on the plate or plate colours off it, no
    palette colour at all); 0 for a faithful screenshot.
    """

    target: np.ndarray
    weld: np.ndarray
    plate: np.ndarray
    workpiece: Workpiece | None
    mismatch_px: int


def colour_mask(rgb: np.ndarray, colour: tuple[int, int, int], tolerance: int = 0) -> np.ndarray:
    """Pixels within ``tolerance`` of ``colour`` in every channel (``cv2.inRange``)."""
    img = _rgb_uint8(rgb)
    c = np.asarray(colour, dtype=np.int32)
    lo = np.clip(c - tolerance, 0, 255).astype(np.uint8)
    hi = np.clip(c + tolerance, 0, 255).astype(np.uint8)
    return cv2.inRange(img, lo, hi) > 0


def _rgb_uint8(rgb: np.ndarray) -> np.ndarray:
    img = np.asarray(rgb)
    if img.ndim != 3 or img.shape[2] < 3:
        raise WeldImageError(f"expected an RGB image (rows, cols, 3), got shape {img.shape}")
    if img.dtype != np.uint8:
        raise WeldImageError(f"expected 8-bit colour, got {img.dtype}")
    return np.ascontiguousarray(img[..., :3])


def _check_tolerance(palette: Palette, tolerance: int) -> None:
    if not 0 <= tolerance <= 255:
        raise WeldImageError(f"colour tolerance must lie in 0..255, got {tolerance}")
    colours = [np.asarray(c, dtype=int) for c in
               (palette.plate, palette.target, palette.ink, palette.outside)]
    gap = min(int(np.max(np.abs(a - b))) for i, a in enumerate(colours) for b in colours[i + 1:])
    if 2 * tolerance >= gap:
        raise WeldImageError(f"colour tolerance {tolerance} makes palette colours overlap "
                             f"(closest pair differs by {gap} in one channel)")


def _open(mask: np.ndarray, open_px: int) -> np.ndarray:
    if open_px <= 0:
        return mask
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * open_px + 1, 2 * open_px + 1))
    return cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, kernel) > 0


def masks_from_image(rgb: np.ndarray, reference: Workpiece | Palette, *, tolerance: int = 0,
                     open_px: int = 0) -> ImageMasks:
    """Target and weld masks of a screenshot.

    Parameters
    ----------
    rgb : numpy.ndarray, shape (rows, cols, 3), uint8
        The screenshot (RGB order).
    reference : Workpiece or Palette
        With a workpiece: the image must have its raster shape; ``T`` is the exact target
        raster (ink hides the target colour, so ``T`` cannot be read from a welded image) and
        ``W`` = ink-coloured pixels on the plate. With only a palette: ``T`` = target-coloured
        pixels, exact only where no ink covers the target (e.g. an unwelded plate); ``W`` =
        ink-coloured pixels.
    tolerance : int
        Per-channel colour tolerance (0 = exact palette colours).
    open_px : int
        Morphological opening radius for ``W`` [px] (0 = off).

    Raises
    ------
    WeldImageError
        Not an 8-bit RGB image, wrong shape for the workpiece, overlapping tolerance.
    """
    img = _rgb_uint8(rgb)
    wp = reference if isinstance(reference, Workpiece) else None
    palette = reference.palette if isinstance(reference, Workpiece) else reference
    _check_tolerance(palette, tolerance)
    ink = colour_mask(img, palette.ink, tolerance)
    target_colour = colour_mask(img, palette.target, tolerance)
    plate_colour = colour_mask(img, palette.plate, tolerance)
    if wp is None:
        plate = plate_colour | target_colour | ink
        weld = _open(ink, open_px) & plate
        return ImageMasks(target_colour, weld, plate, None, 0)
    if img.shape[:2] != wp.shape_px:
        raise WeldImageError(f"image is {img.shape[1]}x{img.shape[0]} px but workpiece "
                             f"{wp.id!r} is {wp.shape_px[1]}x{wp.shape_px[0]} px")
    T = rasterize_target(wp)
    plate = rasterize_plate(wp)
    outside = colour_mask(img, palette.outside, tolerance)
    on_plate = ink | target_colour | plate_colour
    mismatch = ((target_colour & ~T) | (plate_colour & T) | (on_plate & ~plate)
                | (outside & plate) | ~(on_plate | outside))
    weld = _open(ink, open_px) & plate
    return ImageMasks(T, weld, plate, wp, int(np.count_nonzero(mismatch)))


def identify_workpiece(rgb: np.ndarray, *, tolerance: int = 0) -> Workpiece:
    """The catalogue workpiece a screenshot shows: same raster shape and no mismatching pixel.

    Raises ``WeldImageError`` when no workpiece (or more than one) fits, naming the known IDs.
    """
    img = _rgb_uint8(rgb)
    fits = []
    for wp in WORKPIECES.values():
        if img.shape[:2] != wp.shape_px:
            continue
        if masks_from_image(img, wp, tolerance=tolerance).mismatch_px == 0:
            fits.append(wp)
    known = ", ".join(sorted(WORKPIECES))
    if not fits:
        raise WeldImageError(f"the image ({img.shape[1]}x{img.shape[0]} px) matches no "
                             f"catalogue workpiece (known: {known}); give the workpiece")
    if len(fits) > 1:
        raise WeldImageError("the image matches several workpieces ("
                             + ", ".join(w.id for w in fits) + "); give the workpiece")
    return fits[0]


# ---------------------------------------------------------------------------- files
def _read(path: Path | str, flags: int, what: str) -> np.ndarray:
    p = Path(path)
    if not p.exists():
        raise WeldImageError(f"{what} {p}: no such file")
    if not p.is_file():
        raise WeldImageError(f"{what} {p}: not a file")
    try:
        with p.open("rb") as fh:
            head = fh.read(len(PNG_SIGNATURE))
    except OSError as exc:
        raise WeldImageError(f"{what} {p}: cannot read ({exc.strerror or exc})") from None
    if head != PNG_SIGNATURE:
        raise WeldImageError(f"{what} {p}: not a PNG file")
    img = cv2.imread(str(p), flags)
    if img is None:
        raise WeldImageError(f"{what} {p}: unreadable or corrupt PNG")
    return img


def read_png_rgb(path: Path | str, what: str = "image") -> np.ndarray:
    """An 8-bit RGB array (rows, cols, 3) from a PNG file (alpha dropped, grey expanded)."""
    bgr = _read(path, cv2.IMREAD_COLOR, what)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_mask_png(path: Path | str, what: str = "mask") -> np.ndarray:
    """A boolean mask from a PNG: a pixel is in the mask when any colour channel is nonzero.

    Grey, RGB and 16-bit PNGs are accepted; an alpha channel is ignored.
    """
    img = _read(path, cv2.IMREAD_UNCHANGED, what)
    if img.ndim == 3:
        img = img[..., :3] if img.shape[2] >= 3 else img[..., :1]
        return np.any(img != 0, axis=2)
    return img != 0


def masks_from_files(target_png: Path | str, weld_png: Path | str
                     ) -> tuple[np.ndarray, np.ndarray]:
    """``(T, W)`` from two mask PNGs (nonzero = in the mask); they must have the same size.

    Raises ``WeldImageError`` naming the file: missing, not a PNG, unreadable, size mismatch.
    """
    T = read_mask_png(target_png, "target mask")
    W = read_mask_png(weld_png, "weld mask")
    if T.shape != W.shape:
        raise WeldImageError(f"weld mask {weld_png} is {W.shape[1]}x{W.shape[0]} px but target "
                             f"mask {target_png} is {T.shape[1]}x{T.shape[0]} px")
    return T, W
