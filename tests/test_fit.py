"""Model fitting: the published dos Santos fit and recovery of known parameters."""

from __future__ import annotations

import json

import numpy as np
import pytest

from biomech.fit import fit_paper, fit_shiozawa
from biomech.ipmodel import ModelSpec, model_ip_curve
from biomech.lqr import ControllerError, paper_R
from biomech.presets import body_model


def test_reproduces_the_published_fit(dossantos_dir):
    ref = json.loads((dossantos_dir / "bestfit_summary.json").read_text())
    grid = np.loadtxt(dossantos_dir / "rmse_grid.csv", delimiter=",")
    grid = grid.reshape(ref["rmse_grid_shape"])
    body = body_model("ankle-hip-dip", mass_kg=ref["body"]["mass_kg"],
                      height_m=ref["body"]["height_m"])
    result = fit_shiozawa(body, ref["frequency_hz"], ref["target_ip_ratio"], alpha=ref["alpha"],
                          grid=ref["grid"])
    for key, value in ref["best"].items():
        assert result.best[key] == pytest.approx(value), key
    assert result.rmse == pytest.approx(ref["rmse_min"], rel=1e-4)
    assert result.grid_shape == tuple(ref["rmse_grid_shape"])
    np.testing.assert_array_equal(np.isnan(result.rmse_grid), np.isnan(grid))
    ok = ~np.isnan(grid)
    np.testing.assert_allclose(result.rmse_grid[ok], grid[ok], rtol=1e-3)
    assert np.median(np.abs(result.rmse_grid[ok] / grid[ok] - 1)) < 1e-5


def test_refinement_never_worsens(dossantos_dir):
    ref = json.loads((dossantos_dir / "bestfit_summary.json").read_text())
    body = body_model("ankle-hip-dip", mass_kg=68.7, height_m=1.61)
    small = {"beta": [0.3, 0.4, 0.5], "sigma_r": [0.5, 0.6, 0.7], "omega": [-1.0, -0.9, -0.8]}
    coarse = fit_shiozawa(body, ref["frequency_hz"], ref["target_ip_ratio"], grid=small)
    fine = fit_shiozawa(body, ref["frequency_hz"], ref["target_ip_ratio"], grid=small, refine=True)
    assert fine.rmse <= coarse.rmse


def test_paper_fit_recovers_known_tip_parameters():
    body = body_model("stance-tip")
    truth = ModelSpec(body, R=paper_R(1e6, [0.2, 0.1, 0.3]), noise=[0.7, 0.3, 1.0])
    target = model_ip_curve(truth)
    grid = {"alpha": [1e4, 1e6, 1e8], "beta": [[0.1, 0.2, 0.3], [0.1, 0.3], [0.3, 1.0, 3.0]],
            "sigma": [[0.3, 0.7, 1.0], [0.3, 1.0], [1.0]]}
    fit = fit_paper(body, target.frequency_hz, target.ip_ratio, grid=grid)
    assert fit.best == {"alpha": 1e6, "beta": [0.2, 0.1, 0.3], "sigma": [0.7, 0.3, 1.0]}
    assert fit.rmse < 1e-10
    assert fit.grid_shape == (3, 3, 2, 3, 3, 2, 1)


def test_nan_targets_are_ignored_and_bad_grids_refused():
    body = body_model("ankle-hip-dip")
    f = np.arange(1.0, 6.5, 0.5)
    target = np.full(f.size, 0.8)
    target[3] = np.nan
    res = fit_shiozawa(body, f, target, grid={"beta": [0.5], "sigma_r": [1.0], "omega": [0.0]})
    assert np.isfinite(res.rmse)
    with pytest.raises(ControllerError, match="positive-definite"):
        fit_shiozawa(body, f, target, grid={"beta": [0.1], "sigma_r": [1.0], "omega": [5.0]})
    with pytest.raises(ValueError, match="two-joint"):
        fit_shiozawa(body_model("stance-tip"), f, target)
