"""Figure sets of a scored session and of a study, as paths relative to the output folder.

Session figures are :func:`replay.figures.write_session_figures` (IP curves per TOI,
ellipses, PSD, heart rate, torque, weld bars) in ``figures/``. The study figure is the
paper's comparison of the TOI-mean IP curves with the fitted LQR model curves (Table 6),
one panel per TOI and gait.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np

PNG_METADATA = {"Software": None}


def _relative(paths: dict[str, Path], out: Path) -> dict[str, str]:
    return {k: Path(p).resolve().relative_to(out.resolve()).as_posix() for k, p in paths.items()}


def session_figures(metrics: dict[str, Any], out: Path) -> dict[str, str]:
    """Write the session figures into ``out/figures``; ``{name: relative path}``."""
    from replay.figures import write_session_figures

    return _relative(write_session_figures(metrics, out / "figures"), out)


def study_figures(summary: dict[str, Any], out: Path) -> dict[str, str]:
    """The Table 6 fit figure(s) of a study summary; ``{name: relative path}``."""
    paths: dict[str, Path] = {}
    fits = [f for f in summary.get("fits", []) if "frequency_hz" in f and "target" in f]
    for gait in sorted({f["gait"] for f in fits}):
        rows = sorted((f for f in fits if f["gait"] == gait), key=lambda f: f["toi"])
        path = out / "figures" / f"study_{gait}_ip_fits.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        fig, axes = plt.subplots(2, 4, figsize=(12, 5.5), sharex=True, sharey=True)
        by_toi = {r["toi"]: r for r in rows}
        for toi, ax in zip(range(1, 9), axes.ravel(), strict=True):
            r = by_toi.get(toi)
            ax.set_xscale("log")
            ax.axhline(1.0, color="0.6", lw=0.8, ls="--")
            if r is None:
                ax.set_title(f"TOI {toi}: no curves", fontsize=9)
                continue
            f = np.asarray(r["frequency_hz"], float)
            y = np.asarray([np.nan if v is None else v for v in r["target"]], float)
            m = np.asarray([np.nan if v is None else v for v in r["model"]], float)
            ax.plot(f, y, "o", ms=3, color="k", label=f"mean of {r['n_curves']}")
            ax.plot(f, m, "-", color="tab:red", label="LQR fit")
            ax.set_title(f"TOI {toi} {r['case']}: alpha={r['alpha']:.0e}", fontsize=9)
        for ax in axes[-1]:
            ax.set_xlabel("frequency (Hz)")
        for ax in axes[:, 0]:
            ax.set_ylabel("z_IP / z_COM")
        axes[0, 0].legend(fontsize=7)
        fig.suptitle(f"{gait}: TOI-mean IP curves and fitted models (Table 6)")
        fig.tight_layout()
        fig.savefig(path, dpi=90, metadata=PNG_METADATA)
        plt.close(fig)
        paths[f"study_{gait}_ip_fits"] = path
    return _relative(paths, out)
