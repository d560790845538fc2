"""``exolab score-weld``: weld accuracy, precision and completion of a screenshot or two masks.

- ``exolab score-weld IMAGE.png [--workpiece ID]``: a workpiece screenshot (palette colours of
  ``scenes_spec.workpieces``); without ``--workpiece`` the catalogue workpiece is recognised
  from the image (raster shape and target band).
- ``exolab score-weld --target-mask T.png --weld-mask W.png [--workpiece ID]``: two mask PNGs
  (nonzero pixel = in the mask); the seam path comes from the workpiece when given, else from
  the target mask itself (its skeleton; ``scenes_spec/weld_scoring.md``).

``--json`` prints ``accuracy, precision, completion_pct, areas {wp, w, t, o, u}`` (areas in
pixels; precision null when nothing was welded). Every input problem is one
``exolab: error:`` line naming the file or option, exit status 2.
"""

from __future__ import annotations

from pathlib import Path

import click

from replay.weld import (
    WeldImageError,
    WeldScore,
    WeldScoreError,
    identify_workpiece,
    masks_from_files,
    masks_from_image,
    read_png_rgb,
    score_masks,
)
from scenes_spec.workpieces import WORKPIECES, Workpiece

from . import InputError, aligned_table, echo_json, format_number

PNG_PATH = click.Path(dir_okay=False, path_type=Path)


def _workpiece(workpiece_id: str | None) -> Workpiece | None:
    if workpiece_id is None:
        return None
    if workpiece_id not in WORKPIECES:
        raise InputError(f"--workpiece: unknown workpiece {workpiece_id!r}; known: "
                         f"{', '.join(sorted(WORKPIECES))}")
    return WORKPIECES[workpiece_id]


def _table(score: WeldScore, source: str) -> str:
    areas = score.as_dict()["areas"]
    rows = [
        ["accuracy", format_number(score.accuracy), "A_t / A_wp"],
        ["precision", format_number(score.precision), "A_o / A_w (outside fraction)"],
        ["completion", format_number(score.completion_pct, 2) + " %",
         "(A_wp - A_u) / A_wp"],
        *([f"A_{k} [px]", format_number(float(v), 1 if k == "u" else 0), ""]
          for k, v in areas.items()),
        ["cross-sections", f"{score.cross_sections}",
         f"{score.unwelded_cross_sections} unwelded ({score.method})"],
    ]
    return f"{source}\n" + aligned_table(["metric", "value", "definition"], rows,
                                         label_column=True)


@click.command("score-weld")
@click.argument("image", required=False, type=PNG_PATH)
@click.option("--workpiece", "workpiece_id", metavar="ID",
              help="Catalogue workpiece (default: recognised from IMAGE; with masks: the "
                   "seam path is derived from the target mask).")
@click.option("--target-mask", type=PNG_PATH, help="Target mask PNG (nonzero = target).")
@click.option("--weld-mask", type=PNG_PATH, help="Weld mask PNG (nonzero = welded).")
@click.option("--tolerance", type=click.IntRange(0, 255), default=0, show_default=True,
              help="Per-channel colour tolerance for IMAGE's palette matching.")
@click.option("--json", "as_json", is_flag=True, help="Print machine-readable JSON.")
def score_weld(image: Path | None, workpiece_id: str | None, target_mask: Path | None,
               weld_mask: Path | None, tolerance: int, as_json: bool) -> None:
    """Score a weld: accuracy, precision and completion (weld_scoring.md)."""
    wp = _workpiece(workpiece_id)
    masks_given = target_mask is not None or weld_mask is not None
    if image is not None and masks_given:
        raise InputError("give either IMAGE or --target-mask/--weld-mask, not both")
    if image is None and not masks_given:
        raise InputError("give IMAGE or both --target-mask and --weld-mask")
    try:
        if image is not None:
            rgb = read_png_rgb(image, "image")
            try:
                if wp is None:
                    wp = identify_workpiece(rgb, tolerance=tolerance)
                masks = masks_from_image(rgb, wp, tolerance=tolerance)
            except WeldImageError as exc:
                raise InputError(f"image {image}: {exc}") from None
            score = score_masks(masks.target, masks.weld, wp)
            source = f"{image} (workpiece {wp.id})"
        else:
            if target_mask is None:
                raise InputError("--target-mask is missing (needed with --weld-mask)")
            if weld_mask is None:
                raise InputError("--weld-mask is missing (needed with --target-mask)")
            T, W = masks_from_files(target_mask, weld_mask)
            if wp is not None and T.shape != wp.shape_px:
                raise InputError(f"--target-mask {target_mask}: {T.shape[1]}x{T.shape[0]} px "
                                 f"does not match workpiece {wp.id!r} "
                                 f"({wp.shape_px[1]}x{wp.shape_px[0]} px)")
            score = score_masks(T, W, wp)
            source = f"{target_mask} + {weld_mask}"
    except WeldImageError as exc:
        raise InputError(str(exc)) from None
    except WeldScoreError as exc:
        where = f"--target-mask {target_mask}" if image is None else f"image {image}"
        raise InputError(f"{where}: {exc}") from None
    if as_json:
        echo_json(score.as_dict())
    else:
        click.echo(_table(score, source))


WELD_COMMANDS: tuple[click.Command, ...] = (score_weld,)
