"""Study-statistics benchmarks: the study tables with their ANOVAs, and the Table 6 fits.

``run()`` returns ``(name, measured, target text)`` rows for ``make bench``. Each figure is the
median wall time of a few repetitions after one warm-up call, on synthetic data:

- 16 subjects x 2 gaits x 8 TOIs of per-trial rows (plus a redone and an interrupted trial),
  building all eight tables (descriptives, one-way and RM ANOVA over three TOI scopes);
- the 8-TOI stance Table 6 fit on the default grid (10 alphas x 4^3 betas x 3^3 sigmas per
  TOI), 16 noisy subject curves per TOI around the paper's Table 6 models;
- the same for kneeling (double link, 10 x 4^2 x 3^2 per TOI).
"""

from __future__ import annotations

import numpy as np

from benchmarks.run import median_time
from biomech.ipcurve import band_centres
from biomech.ipmodel import ModelSpec, model_ip_curve
from biomech.lqr import paper_R
from biomech.presets import TABLE6_STANCE, body_model, default_exo_law
from replay.study_fit import EXO_TOIS, fit_table6
from replay.study_tables import TOI_CASES, build_study_tables

N_SUBJECTS = 16


def synthetic_rows(n_subjects: int = N_SUBJECTS, seed: int = 0) -> list[dict]:
    """Per-trial rows of a synthetic study (both gaits, all TOIs, one redo, one interruption)."""
    rng = np.random.default_rng(seed)
    rows = []
    for gait in ("stance", "kneeling"):
        for s in range(1, n_subjects + 1):
            for toi in range(1, 9):
                weld = toi >= 5
                rows.append({
                    "subject": f"S{s}", "gait": gait, "session": f"S{s}-{gait}",
                    "protocol": "B" if weld else "A", "toi": toi, "case": TOI_CASES[toi],
                    "status": "completed",
                    "cop_sway_area_cm2": float(rng.lognormal(3.3, 0.5)),
                    "acc_area_cm2_s4": float(rng.lognormal(3.0, 0.6)),
                    "cf_hz": float(3.0 + rng.normal(0, 0.4)),
                    "hfa_slope": float(-0.05 + rng.normal(0, 0.02)),
                    "hr_mean_bpm": float(78 + rng.normal(0, 8)) if weld else None,
                    "weld_accuracy": float(rng.uniform(0.3, 0.9)) if weld else None,
                    "weld_precision": float(rng.uniform(0.3, 0.9)) if weld else None,
                    "weld_completion_pct": float(rng.uniform(40, 100)) if weld else None,
                    "exo_torque_rms_nm": float(rng.uniform(1, 5)) if toi in EXO_TOIS else None,
                })
    rows.append({**rows[0], "status": "interrupted"})
    rows.append({**rows[1], "cf_hz": 3.1})  # a redone trial, averaged
    return rows


def synthetic_curves(gait: str, n_subjects: int = N_SUBJECTS, seed: int = 1) -> dict:
    """Noisy subject IP curves per TOI around a model (Table 6 for stance)."""
    rng = np.random.default_rng(seed)
    preset = "stance-tip" if gait == "stance" else "kneel-dip"
    body = body_model(preset)
    f = band_centres()
    out = {}
    for toi in range(1, 9):
        if gait == "stance":
            p = TABLE6_STANCE[toi]
            alpha, beta, sigma = p.alpha, p.beta, p.sigma
        else:
            alpha, beta, sigma = 1e6, (0.3, 0.2), (1.0, 0.7 if toi in EXO_TOIS else 1.0)
        spec = ModelSpec(body, R=paper_R(alpha, beta), noise=sigma,
                         exo=default_exo_law(body, on=toi in EXO_TOIS))
        y = model_ip_curve(spec, f).ip_ratio
        out[toi] = [(f, y + rng.normal(0, 0.05, size=f.size)) for _ in range(n_subjects)]
    return out


def run() -> list[tuple[str, float, str]]:
    """Benchmark rows: (name, measured, target text)."""
    rows = synthetic_rows()
    t_tables = median_time(lambda: build_study_tables(rows), 5)
    stance = synthetic_curves("stance")
    kneel = synthetic_curves("kneeling")
    t_stance = median_time(lambda: fit_table6(stance, gait="stance"), 3)
    t_kneel = median_time(lambda: fit_table6(kneel, gait="kneeling"), 3)
    return [
        (f"study tables: {N_SUBJECTS} subjects x 2 gaits x 8 TOIs, 8 tables + ANOVAs [ms]",
         t_tables * 1e3, "<= 250 ms"),
        ("Table 6 fit, stance TIP, 8 TOIs, default grid (17,280 points/TOI) [s]",
         t_stance, "<= 5 s (well under 10 s)"),
        ("Table 6 fit, kneeling DIP, 8 TOIs, default grid (1,440 points/TOI) [s]",
         t_kneel, "<= 2 s"),
    ]


if __name__ == "__main__":
    for name, value, target in run():
        print(f"{name:<80} {value:>10.4g}   (target {target})")
