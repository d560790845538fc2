"""Weld scoring benchmarks: one 60 s welding trial's ink, reconstruct + score, and images.

:func:`run` returns ``(name, measured, target-text)`` rows (seconds, median of a few runs
after one warm-up) for ``make bench``.
"""

from __future__ import annotations

import numpy as np

from benchmarks.run import median_time
from replay.weld import masks_from_image, reconstruct_weld, score_masks
from scenes_spec.workpieces import WORKPIECES

TRIAL_S = 60.0
RATE_HZ = 72.0


def synthetic_trial(workpiece_id: str = "fillet_l", seconds: float = TRIAL_S,
                    rate_hz: float = RATE_HZ, seed: int = 0) -> list[dict]:
    """Ink messages of a trial: one deposit per frame tracing the seam once in ``seconds``.

    The tip follows the seam at ``L / seconds`` [m/s] with a 0.7 mm Gaussian hand error, so
    every frame deposits a short segment (``rate_hz x seconds`` messages).
    """
    wp = WORKPIECES[workpiece_id]
    rng = np.random.default_rng(seed)
    seam = wp.seam
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(seam, axis=0).T))])
    n = int(seconds * rate_hz)
    s = np.linspace(0.0, cum[-1], n)
    pts = np.column_stack([np.interp(s, cum, seam[:, 0]), np.interp(s, cum, seam[:, 1])])
    pts = pts + rng.normal(0.0, 0.0007, pts.shape)
    t0, dt = 1_700_000_000_000_000_000, int(1e9 / rate_hz)
    out = []
    for i in range(n):
        u0, v0 = pts[max(i - 1, 0)]
        u1, v1 = pts[i]
        out.append({"counter": i, "device_time_ns": t0 + i * dt, "workpiece": wp.id,
                    "stroke": 0, "gun_counter": i, "u0_m": float(u0), "v0_m": float(v0),
                    "u1_m": float(u1), "v1_m": float(v1), "radius_m": wp.ink_radius_m})
    return out


def run() -> list[tuple[str, float, str]]:
    """Benchmark rows ``(name, seconds, target)``."""
    ink = synthetic_trial()
    wp = WORKPIECES["fillet_l"]
    rec = reconstruct_weld(wp.id, ink)
    rows = [
        (f"weld: reconstruct + score, 60 s trial ({len(ink)} ink msgs) [s]",
         median_time(lambda: reconstruct_weld(wp.id, ink).score(), 5), "<= 0.5 s"),
        ("weld: score from a screenshot (masks + reference cross-sections) [s]",
         median_time(lambda: score_masks(*_masks(rec.image), wp), 5), "<= 0.1 s"),
        ("weld: score from masks alone (skeleton seam) [s]",
         median_time(lambda: score_masks(rec.target, rec.weld), 5), "<= 0.5 s"),
    ]
    return rows


def _masks(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    m = masks_from_image(image, WORKPIECES["fillet_l"])
    return m.target, m.weld


if __name__ == "__main__":  # pragma: no cover
    for name, value, target in run():
        print(f"{name:<72} {value:8.4f}  (target {target})")
