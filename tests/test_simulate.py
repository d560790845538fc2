"""Simulation: closed form vs band-pass of a long simulation; linear vs nonlinear; clamps."""

from __future__ import annotations

import numpy as np
import pytest

from biomech.exo import ExoLaw
from biomech.ipmodel import ModelSpec, model_ip_curve
from biomech.lqr import paper_R
from biomech.presets import TABLE6_STANCE, body_model, default_exo_law
from biomech.simulate import simulate_linear, simulate_nonlinear
from replay.analysis.ip import PAPER_SETTINGS, Trial, ip_curve_bandpass


def tip_spec(toi=3, exo=True, noise=None):
    body = body_model("stance-tip")
    p = TABLE6_STANCE[toi]
    return ModelSpec(body, R=paper_R(p.alpha, p.beta), noise=noise or p.sigma,
                     exo=default_exo_law(body) if exo else None)


def as_trials(sim):
    # plate convention: the plate feels -Fx, so q = Fx_plate/Fz = -fx/fz
    return [Trial(cop=sim.cop[i], fx=-sim.fx[i], fz=sim.fz[i], fs=sim.fs)
            for i in range(sim.cop.shape[0])]


@pytest.mark.parametrize("name", ["stance-tip", "kneel-dip"])
def test_bandpass_of_paper_simulation_converges_to_closed_form(name):
    """30 trials x 50 s at 100 Hz (the paper's simulation).

    Tolerance: the band-averaged closed form (|h|^4 weights) removes the band-centre bias, so
    what is left is the estimator's sampling error. For 0.2 Hz bands over 1500 s of data each
    band holds about 2 x 0.2 x 1500 = 600 independent samples; the slope's relative standard
    error sqrt((1 - rho^2) / (rho^2 N)) is a few per cent where COP and q are well correlated,
    so we allow 0.06 absolute per band and 0.02 on average over the 38 bands.
    """
    body = body_model(name)
    beta = [0.2, 0.1, 0.3] if name == "stance-tip" else [0.5, 2.0]
    spec = ModelSpec(body, R=paper_R(1e6, beta), noise=[1.0] * body.n,
                     exo=default_exo_law(body))
    sim = simulate_linear(spec, duration_s=50.0, fs=100.0, trials=30, seed=7)
    data = ip_curve_bandpass(as_trials(sim), body.com_height, PAPER_SETTINGS).ip_ratio
    model = model_ip_curve(spec, band_width=0.2, fs=100.0).ip_ratio
    diff = np.abs(data - model)
    assert diff.max() < 0.06
    assert diff.mean() < 0.02


def test_seed_reproducibility():
    a = simulate_linear(tip_spec(), duration_s=2.0, trials=2, seed=11)
    b = simulate_linear(tip_spec(), duration_s=2.0, trials=2, seed=11)
    c = simulate_linear(tip_spec(), duration_s=2.0, trials=2, seed=12)
    np.testing.assert_array_equal(a.cop, b.cop)
    assert not np.array_equal(a.cop, c.cop)


def test_linear_and_nonlinear_agree_at_small_noise():
    spec = tip_spec(noise=[0.01, 0.01, 0.01])
    lin = simulate_linear(spec, duration_s=2.0, trials=2, seed=3)
    nl = simulate_nonlinear(spec, duration_s=2.0, trials=2, seed=3)
    scale = lin.cop.std()
    assert np.abs(lin.cop - nl.cop).max() < 1e-4 * scale
    assert np.abs(lin.fx - nl.fx).max() < 1e-4 * lin.fx.std()
    assert nl.fz.mean() == pytest.approx(68 * 9.8, rel=1e-6)


def test_nonlinear_differs_at_large_noise_but_stays_upright():
    spec = tip_spec(noise=[30.0, 30.0, 30.0])
    lin = simulate_linear(spec, duration_s=2.0, trials=1, seed=4)
    nl = simulate_nonlinear(spec, duration_s=2.0, trials=1, seed=4, method="semi-implicit-euler")
    assert np.abs(lin.cop - nl.cop).max() > 1e-4 * lin.cop.std()
    assert np.abs(nl.q).max() < 0.5


def test_exoskeleton_clamp_holds_in_simulation():
    body = body_model("stance-tip")
    stiff = ExoLaw(mode="stiffness", knee_index=1, hip_index=2, k_r=5000.0, limit=35.0)
    spec = ModelSpec(body, R=paper_R(1e6, [0.2, 0.1, 0.3]), noise=[40.0, 40.0, 40.0], exo=stiff)
    sim = simulate_linear(spec, duration_s=5.0, trials=3, seed=5)
    assert np.abs(sim.exo_torque).max() == pytest.approx(35.0)
    assert np.abs(sim.exo_torque).max() <= 35.0
    assert np.mean(np.abs(sim.exo_torque) >= 35.0 - 1e-9) > 0.01  # it did saturate


def test_outputs_are_consistent():
    sim = simulate_linear(tip_spec(), duration_s=5.0, trials=1, seed=2)
    assert sim.cop.shape == (1, 500) and sim.q.shape == (1, 500, 3)
    np.testing.assert_allclose(sim.com_ax, sim.fx / 68.0)
    # COM velocity integrates to COM position (trapezoid rule between samples)
    dt = 1 / sim.fs
    step = np.diff(sim.com_x[0])
    mean_v = 0.5 * (sim.com_vx[0, 1:] + sim.com_vx[0, :-1]) * dt
    assert np.abs(step - mean_v).max() < 0.05 * np.abs(step).max()
