"""Table 6 fits: TOI-mean curves, recovery of known controller parameters, writers."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from biomech.fit import fit_paper
from biomech.ipcurve import IPCurve, band_centres
from biomech.ipmodel import ModelSpec, model_ip_curve
from biomech.lqr import paper_R
from biomech.presets import TABLE6_STANCE, body_model, default_exo_law
from replay.study_fit import (
    StudyFitError,
    _parse_grid,
    _shared_search,
    canonical_sigma_mask,
    default_grid,
    fit_table6,
    mean_curve,
    render_table6_text,
    write_table6_csv,
)

F = band_centres()


def _model(preset: str, alpha: float, beta, sigma, exo_on: bool, com_height=None) -> np.ndarray:
    body = body_model(preset)
    exo = default_exo_law(body, on=exo_on)
    spec = ModelSpec(body, R=paper_R(alpha, beta), noise=sigma, exo=exo, com_height=com_height)
    return model_ip_curve(spec, F).ip_ratio


def test_mean_curve_is_nan_aware():
    f = np.array([1.0, 2.0, 3.0])
    curves = [(f, [1.0, None, 3.0]), {"frequency_hz": f, "ip_ratio": [3.0, 2.0, float("nan")]},
              IPCurve(f, np.array([2.0, 4.0, np.nan]))]
    f_out, mean, n = mean_curve(curves)
    assert n == 3
    np.testing.assert_allclose(f_out, f)
    np.testing.assert_allclose(mean, [2.0, 3.0, 3.0])
    _, all_nan, _ = mean_curve([(f, [1.0, 2.0, None])])
    assert np.isnan(all_nan[2])


def test_mean_curve_errors():
    with pytest.raises(StudyFitError, match="no IP curves"):
        mean_curve([])
    with pytest.raises(StudyFitError, match="band centres differ"):
        mean_curve([([1.0, 2.0], [1.0, 1.0]), ([1.0, 2.5], [1.0, 1.0])])
    with pytest.raises(StudyFitError, match="frequency_hz"):
        mean_curve([{"ip_ratio": [1.0, 2.0]}])


def test_default_grid_contains_table6():
    g = default_grid()
    for p in TABLE6_STANCE.values():
        assert p.alpha in g["alpha"]
        assert set(p.beta) <= set(g["beta"]) and set(p.sigma) <= set(g["sigma"])
    assert g["alpha"] == [10.0**k for k in range(1, 11)]


def test_recovers_paper_table6_on_the_default_grid():
    """Model curves of the paper's Table 6 (exo on for 3, 4, 7, 8) fit back to Table 6."""
    curves = {toi: [(F, _model("stance-tip", p.alpha, p.beta, p.sigma, toi in (3, 4, 7, 8)))]
              for toi, p in TABLE6_STANCE.items()}
    rows = fit_table6(curves, gait="stance")
    assert [r.toi for r in rows] == list(range(1, 9))
    for r in rows:
        p = TABLE6_STANCE[r.toi]
        assert (r.alpha, r.beta, r.sigma) == (p.alpha, p.beta, p.sigma), r.toi
        assert r.rmse < 1e-9 and r.n_curves == 1 and r.n_bands == F.size
        assert r.exo == (r.toi in (3, 4, 7, 8))
        np.testing.assert_allclose(r.model, curves[r.toi][0][1], atol=1e-9)
    assert rows[6].case == "LE+Exo Weld"


def test_recovers_kneeling_parameters_with_exo_and_failed_bands():
    grid = {"alpha": [1e4, 1e6, 1e8], "beta": [0.1, 0.3, 33.3], "sigma": [0.3, 0.7, 1.0]}
    truth = {1: (1e6, (0.3, 33.3), (1.0, 0.7)), 3: (1e4, (0.1, 0.3), (0.3, 1.0))}
    curves = {}
    rng = np.random.default_rng(0)
    for toi, (a, b, s) in truth.items():
        y = _model("kneel-dip", a, b, s, exo_on=toi == 3)
        subjects = []
        for _ in range(3):  # three subjects; each loses a few bands, the mean is exact
            r = y.copy()
            r[rng.choice(F.size, 3, replace=False)] = np.nan
            subjects.append({"frequency_hz": F, "ip_ratio": [None if np.isnan(v) else v
                                                            for v in r]})
        curves[toi] = subjects
    rows = fit_table6(curves, gait="kneeling", grid=grid)
    for r in rows:
        a, b, s = truth[r.toi]
        assert (r.alpha, r.beta, r.sigma) == (a, b, s)
        assert r.n_curves == 3 and r.rmse < 1e-9 and len(r.beta) == 2


def test_virtual_normalisation_override():
    body = body_model("kneel-dip")
    y = _model("kneel-dip", 1e6, (0.3, 0.1), (1.0, 1.0), False, com_height=0.98)
    grid = {"alpha": [1e5, 1e6, 1e7], "beta": [0.1, 0.3], "sigma": [0.7, 1.0]}
    row = fit_table6({1: [(F, y)]}, gait="kneeling", grid=grid, com_height_m=0.98)[0]
    assert (row.alpha, row.beta, row.sigma) == (1e6, (0.3, 0.1), (1.0, 1.0))
    plain = fit_table6({1: [(F, y)]}, gait="kneeling", grid=grid)[0]
    assert plain.rmse > 0.01 and body.com_height != pytest.approx(0.98)


def test_shared_engine_equals_fit_paper():
    body = body_model("stance-tip")
    exo = default_exo_law(body, on=True)
    grid = {"alpha": [1e2, 1e6], "beta": [0.1, 0.3, 33.3], "sigma": [0.3, 1.0]}
    y = _model("stance-tip", 1e6, (0.3, 0.1, 0.3), (1.0, 0.3, 1.0), True)
    y[5] = np.nan
    ref = fit_paper(body, F, y, grid=grid, exo=exo)
    ours = _shared_search(body, F, [y], _parse_grid(grid, 3), exo)[0]
    assert ours.shape == ref.rmse_grid.shape
    np.testing.assert_allclose(ours, ref.rmse_grid, rtol=1e-8, atol=1e-12)
    rows = fit_table6({3: [(F, y)]}, grid=grid, engine="fit_paper")
    assert (rows[0].alpha, rows[0].beta, rows[0].sigma) == (1e6, (0.3, 0.1, 0.3), (1.0, 0.3, 1.0))


def test_canonical_sigma_mask_keeps_one_member_per_scale_family():
    mask = canonical_sigma_mask([np.array([0.3, 0.7, 1.0])] * 2)
    # (0.3, 0.3), (0.7, 0.7) are dropped in favour of (1, 1); all others are unique
    assert mask.sum() == 7 and mask[2, 2] and not mask[0, 0] and not mask[1, 1]


def test_input_errors():
    with pytest.raises(StudyFitError, match="no TOIs"):
        fit_table6({})
    with pytest.raises(StudyFitError, match="TOI 2: no IP curves"):
        fit_table6({2: []})
    with pytest.raises(StudyFitError, match="gait"):
        fit_table6({1: [(F, np.ones_like(F))]}, gait="walking")  # type: ignore[arg-type]
    with pytest.raises(StudyFitError, match="fewer than two finite"):
        fit_table6({1: [(F, np.full(F.size, np.nan))]})
    with pytest.raises(StudyFitError, match="grid"):
        fit_table6({1: [(F, np.ones_like(F))]}, grid={"alpha": [1e6], "beta": [0.1]})


def test_csv_and_text(tmp_path):
    grid = {"alpha": [1e6, 1e10], "beta": [0.1, 0.2, 0.3], "sigma": [1.0]}
    y = _model("stance-tip", 1e6, (0.2, 0.1, 0.3), (1.0, 1.0, 1.0), False)
    rows = fit_table6({1: [(F, y), (F, y)]}, grid=grid)
    path = write_table6_csv(rows, tmp_path / "table6.csv")
    with open(path, newline="") as fh:
        recs = list(csv.DictReader(fh))
    assert list(recs[0])[:11] == ["toi", "case", "gait", "exo", "alpha", "beta_1", "beta_2",
                                  "beta_3", "sigma_1", "sigma_2", "sigma_3"]
    assert float(recs[0]["alpha"]) == 1e6 and recs[0]["n_curves"] == "2"
    assert "10^6" in render_table6_text(rows)
    assert set(rows[0].to_dict(curves=True)) >= {"frequency_hz", "target", "model", "rmse"}
    with pytest.raises(StudyFitError):
        write_table6_csv([], tmp_path / "none.csv")
