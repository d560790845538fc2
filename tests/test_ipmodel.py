"""Closed-form model IP curve against the reference numbers of analysis-methods.md §8."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import optimize

from biomech.chain import Link, SerialChain
from biomech.exo import ExoLaw
from biomech.ipmodel import ModelSpec, model_ip_curve
from biomech.lqr import ControllerError, paper_R
from biomech.presets import BodyModel, body_model, default_exo_law

SHIOZAWA = BodyModel(
    "shiozawa-default",
    SerialChain((Link("legs", 26.30, 0.867, 0.589, 1.400), Link("HAT", 42.88, 0.8, 0.332, 2.227)),
                gravity=9.81),
    com_height=0.967,
    knee_index=None,
    hip_index=1,
)
REF_SPEC = ModelSpec(SHIOZAWA, R=1e6 * np.diag([0.2, 5.0]), noise=[1.6, 1.0])


def test_reference_curve_ols_and_tls():
    f = [1, 2, 3, 4, 5, 6]
    ols = model_ip_curve(REF_SPEC, f, slope="ols").ip_ratio
    tls = model_ip_curve(REF_SPEC, f, slope="tls").ip_ratio
    np.testing.assert_allclose(ols, [1.2146, 0.8429, 0.7004, 0.6279, 0.5873, 0.5627], atol=6e-5)
    np.testing.assert_allclose(tls, [1.2294, 0.8879, 0.7588, 0.6901, 0.6500, 0.6252], atol=6e-5)


def test_reference_crossover_exact_and_interpolated():
    def ratio_minus_one(f, slope):
        return model_ip_curve(REF_SPEC, [f], slope=slope).ip_ratio[0] - 1.0

    exact_tls = optimize.brentq(ratio_minus_one, 1.0, 2.0, args=("tls",))
    exact_ols = optimize.brentq(ratio_minus_one, 1.0, 2.0, args=("ols",))
    assert exact_tls == pytest.approx(1.514, abs=1e-3)
    assert exact_ols == pytest.approx(1.422, abs=1e-3)
    interp_tls = model_ip_curve(REF_SPEC, slope="tls").crossover().frequency_hz
    interp_ols = model_ip_curve(REF_SPEC, slope="ols").crossover().frequency_hz
    assert interp_tls == pytest.approx(1.516, abs=1e-3)
    assert interp_ols == pytest.approx(1.428, abs=1e-3)


def test_curve_falls_monotonically_to_its_asymptote():
    f = np.linspace(0.1, 49.9, 200)
    r = model_ip_curve(REF_SPEC, f).ip_ratio
    assert r[0] == pytest.approx(26.8, rel=0.01)
    assert np.all(np.diff(r) < 0)
    assert r[-1] == pytest.approx(0.499, abs=2e-3)


def test_only_the_noise_ratio_matters():
    a = model_ip_curve(REF_SPEC).ip_ratio
    b = model_ip_curve(ModelSpec(SHIOZAWA, R=REF_SPEC.R, noise=[16.0, 10.0])).ip_ratio
    np.testing.assert_allclose(a, b, rtol=1e-12)


def test_band_averaging_differs_most_where_the_curve_is_steep():
    centre = model_ip_curve(REF_SPEC).ip_ratio
    band = model_ip_curve(REF_SPEC, band_width=0.2, fs=100.0).ip_ratio
    diff = np.abs(band - centre)
    assert diff[0] > 10 * diff[-1]
    assert diff.max() < 0.1


def test_exoskeleton_stiffness_changes_the_curve():
    tip = body_model("stance-tip")
    base = ModelSpec(tip, R=paper_R(1e6, [0.2, 0.1, 0.3]), noise=[0.7, 0.3, 1.0])
    with_exo = ModelSpec(tip, R=base.R, noise=base.noise, exo=default_exo_law(tip))
    a, b = model_ip_curve(base).ip_ratio, model_ip_curve(with_exo).ip_ratio
    assert np.abs(a - b).max() > 1e-3
    stiff_off = ModelSpec(tip, R=base.R, noise=base.noise, exo=ExoLaw(mode="off"))
    np.testing.assert_allclose(model_ip_curve(stiff_off).ip_ratio, a)


def test_bad_noise_shape_is_reported():
    with pytest.raises(ControllerError, match="3 joint entries"):
        model_ip_curve(ModelSpec(body_model("stance-tip"), R=paper_R(1e6, [1, 1, 1]),
                                 noise=[1.0, 1.0]))
