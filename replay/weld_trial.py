"""Weld metrics of one welding trial: reconstruct the plate from the recorded streams, score it.

The ink on the plate is rebuilt from ``/vr/ink`` (or, when that stream is missing, from the
weld-gun pose and trigger in ``/vr/weld_gun``) on the trial's workpiece from ``scenes_spec``,
written as PNG images (rendered plate, target mask T, weld mask W) under ``out_dir/weld/`` and
scored with the definitions of ``scenes_spec/weld_scoring.md``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from replay.io.trials import TrialData

INK_TOPIC = "/vr/ink"
GUN_TOPIC = "/vr/weld_gun"
STATE_TOPIC = "/vr/scene_state"


def _write_png(path: Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if image.dtype == bool:
        image = image.astype(np.uint8) * 255
    elif image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), image):
        raise OSError(f"{path}: could not write the PNG")


def weld_metrics(trial: TrialData, out_dir: Path | None, why: dict[str, str]
                 ) -> dict[str, Any] | None:
    """Reconstruct and score the trial's weld; None (with the reason in ``why``) if impossible."""
    from replay.weld import WeldScoreError, reconstruct_weld

    workpiece = trial.workpiece
    if not workpiece:
        why["weld"] = "the trial's markers name no workpiece"
        return None
    ink = trial.stream(INK_TOPIC).records
    gun = trial.stream(GUN_TOPIC).records
    states = trial.stream(STATE_TOPIC).records
    if not ink and not gun:
        why["weld"] = f"neither {INK_TOPIC} nor {GUN_TOPIC} has messages in the trial"
        return None
    try:
        rec = reconstruct_weld(workpiece, ink, gun_messages=gun or None,
                               scene_states=states or None)
        score = rec.score()
    except (WeldScoreError, KeyError, ValueError) as exc:
        why["weld"] = f"{workpiece}: {exc}"
        return None
    out: dict[str, Any] = dict(score.as_dict())
    out["segments"] = len(rec.segments)
    out["skipped"] = int(sum(rec.skipped.values()))
    out["source"] = str(rec.source)
    if out_dir is not None:
        stem = f"weld/trial_{trial.index:02d}_a{trial.attempt}_toi{trial.toi}"
        _write_png(out_dir / f"{stem}.png", rec.image)
        _write_png(out_dir / f"{stem}_target.png", rec.target)
        _write_png(out_dir / f"{stem}_weld.png", rec.weld)
        out.update(image=f"{stem}.png", target_mask=f"{stem}_target.png",
                   weld_mask=f"{stem}_weld.png")
    return out
