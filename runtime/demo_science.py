"""``make demo`` (science-core stage): analyse the shared reference data and the paper's models.

1. The 12 dos Santos reference trials, both limbs: IP curves with the published settings,
   compared with the published values, and the paper-settings descriptors (CF, HFA).
2. The published group-mean fit reproduced (ankle-hip DIP, 24,192-point grid).
3. The paper's Table 6 controllers on the stance TIP: model IP descriptors per TOI, and a
   30 x 50 s Monte-Carlo run per TOI scored with the band-pass method.

Later issues replace this with a full simulated subject session, recorded and scored.
"""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import numpy as np

from biomech.fit import fit_shiozawa
from biomech.ipmodel import ModelSpec, model_ip_curve
from biomech.lqr import paper_R
from biomech.presets import TABLE6_STANCE, body_model, default_exo_law
from biomech.simulate import simulate_linear
from replay.analysis.ip import PAPER_SETTINGS, REFERENCE_SETTINGS, Trial, ip_curve_bandpass

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
DATA = SHARED / "reference" / "data" / "dossantos2017"


def fmt(value: float | None, spec: str = ".3f") -> str:
    return "n/a" if value is None else format(value, spec)


def reference_trials() -> None:
    rows = list(csv.reader((DATA / "zip_published.csv").open()))
    header, table = rows[0], np.array([[float(v) if v else np.nan for v in r] for r in rows[1:]])
    heights: dict[str, list[float]] = {}
    for line in (DATA / "heights.txt").read_text().splitlines():
        if line.strip():
            name, value = line.rsplit(None, 1)
            heights.setdefault(name, []).append(float(value))
    print("1. dos Santos 2017 reference trials (band-pass IP)")
    print(f"   {'trial':<26}{'max rel. dev. vs published':>28}{'CF (Hz)':>10}{'HFA slope':>12}")
    worst = 0.0
    for s in range(4):
        for t in range(3):
            data = np.loadtxt(DATA / "raw" / f"Control {s} trial {t}.txt", skiprows=1)
            z_com = 0.56 * heights[f"Control {s}"][t]
            for col, limb in ((1, "dominant"), (4, "non-dominant")):
                trial = Trial(cop=data[:, col + 2], fx=data[:, col], fz=data[:, col + 1], fs=100.0)
                ref = ip_curve_bandpass(trial, z_com, REFERENCE_SETTINGS).ip_ratio
                pub = table[:, header.index(f"{limb} subject{s} trial{t}")]
                ok = np.isfinite(pub)
                dev = float(np.max(np.abs(ref[ok] / pub[ok] - 1)))
                worst = max(worst, dev)
                paper = ip_curve_bandpass(trial, z_com, PAPER_SETTINGS)
                cf, hfa = paper.crossover(), paper.hfa()
                print(f"   S{s} T{t} {limb:<20}{dev:>28.1e}{fmt(cf.frequency_hz):>10}"
                      f"{fmt(hfa.slope, '.4f'):>12}")
    print(f"   worst relative deviation from the published zIP: {worst:.1e} (required 1e-3)\n")


def published_fit() -> None:
    ref = json.loads((DATA / "bestfit_summary.json").read_text())
    body = body_model("ankle-hip-dip", mass_kg=68.7, height_m=1.61)
    t0 = time.perf_counter()
    fit = fit_shiozawa(body, ref["frequency_hz"], ref["target_ip_ratio"], grid=ref["grid"])
    elapsed = time.perf_counter() - t0
    print("2. Published group-mean fit (ankle-hip DIP, Shiozawa parametrisation)")
    print(f"   ours:      beta={fit.best['beta']}, sigma_r={fit.best['sigma_r']}, "
          f"omega={fit.best['omega']}, RMSE={fit.rmse:.7f}  ({fit.rmse_grid.size} points in "
          f"{elapsed:.2f} s)")
    b = ref["best"]
    print(f"   published: beta={b['beta']}, sigma_r={b['sigma_r']}, omega={b['omega']}, "
          f"RMSE={ref['rmse_min']:.7f}\n")


def table6_models() -> None:
    body = body_model("stance-tip")
    print("3. Paper Table 6 controllers on the stance TIP (exoskeleton on for TOI 3, 4, 7, 8)")
    print(f"   {'TOI':<5}{'model CF':>10}{'model HFA':>11}{'sim CF':>9}{'sim HFA':>10}"
          f"{'COP SD (mm)':>13}")
    for toi, p in TABLE6_STANCE.items():
        exo = default_exo_law(body, on=toi in (3, 4, 7, 8))
        spec = ModelSpec(body, R=paper_R(p.alpha, p.beta), noise=p.sigma, exo=exo)
        model = model_ip_curve(spec)
        sim = simulate_linear(spec, duration_s=50.0, trials=30, seed=toi)
        trials = [Trial(cop=sim.cop[i], fx=-sim.fx[i], fz=sim.fz[i], fs=sim.fs)
                  for i in range(sim.cop.shape[0])]
        data = ip_curve_bandpass(trials, body.com_height, PAPER_SETTINGS)
        print(f"   {toi:<5}{fmt(model.crossover().frequency_hz):>10}"
              f"{fmt(model.hfa().slope, '.4f'):>11}{fmt(data.crossover().frequency_hz):>9}"
              f"{fmt(data.hfa().slope, '.4f'):>10}{1e3 * sim.cop.std():>13.2f}")


def main() -> int:
    if DATA.is_dir():
        reference_trials()
        published_fit()
    else:
        print(f"(reference data not found at {DATA}: skipping parts 1 and 2)\n")
    table6_models()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
