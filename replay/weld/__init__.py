"""Weld performance (paper: accuracy, precision, completion) from VR recordings or images.

- :mod:`replay.weld.reconstruct`: the trial's weld from the recorded ink (or weld-gun) messages;
- :mod:`replay.weld.masks`: target and weld masks from screenshots and mask PNGs (OpenCV);
- :mod:`replay.weld.score`: the areas and metrics of ``scenes_spec/weld_scoring.md``.

Typical per-trial use::

    rec = reconstruct_weld(workpiece_id, ink, gun, states)
    score = rec.score()            # == score_masks(rec.target, rec.weld, rec.workpiece)
    score.as_dict()                # accuracy, precision, completion_pct, areas {wp,w,t,o,u}
"""

from replay.weld.masks import (
    ImageMasks,
    WeldImageError,
    colour_mask,
    identify_workpiece,
    masks_from_files,
    masks_from_image,
    read_mask_png,
    read_png_rgb,
)
from replay.weld.reconstruct import MAX_GAP_FRAMES, WeldReconstruction, reconstruct_weld
from replay.weld.score import (
    Seam,
    Stations,
    WeldScore,
    WeldScoreError,
    score_masks,
    seam_cross_sections,
    skeleton_stations,
    zhang_suen_thinning,
)

__all__ = [
    "MAX_GAP_FRAMES", "ImageMasks", "Seam", "Stations", "WeldImageError", "WeldReconstruction",
    "WeldScore", "WeldScoreError", "colour_mask", "identify_workpiece", "masks_from_files",
    "masks_from_image", "read_mask_png", "read_png_rgb", "reconstruct_weld", "score_masks",
    "seam_cross_sections", "skeleton_stations", "zhang_suen_thinning",
]
