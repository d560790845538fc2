"""Exoskeleton torque laws: formulas, clamps, linearisation."""

from __future__ import annotations

import numpy as np
import pytest

from biomech.exo import PEAK_TORQUE_NM, ExoLaw, KneelingBody, pd_gravity_torque, stiffness_torque
from biomech.presets import body_model, default_exo_law


def test_stiffness_law_and_clamp():
    assert stiffness_torque(0.1, 50.0) == pytest.approx(-5.0)
    assert stiffness_torque(2.0, 50.0) == pytest.approx(-PEAK_TORQUE_NM)
    assert stiffness_torque(-2.0, 50.0, limit=20.0) == pytest.approx(20.0)
    assert stiffness_torque(np.nan, 50.0) == 0.0


def test_pd_gravity_law_matches_the_paper_formula():
    body = KneelingBody(thigh_mass=20, thigh_length=0.568, thigh_com=0.284, hat_mass=42,
                        hat_com=0.311)
    th2, th3, v = 0.05, -0.02, 0.3
    expected = -40 * th2 - 2 * v - 0.5 * 9.8 * (
        21 * (0.568 * np.sin(th2) - 0.311 * np.sin(th3)) + 20 * 0.284 * np.sin(th2))
    got = pd_gravity_torque(th2, v, th3, k_p=40, k_d=2, gamma=0.5, body=body)
    assert got == pytest.approx(expected)
    assert pd_gravity_torque(1.0, 0.0, 0.0, k_p=400, k_d=0, gamma=1, body=body) == -PEAK_TORQUE_NM


@pytest.mark.parametrize("name", ["stance-tip", "kneel-dip"])
def test_linear_gain_is_the_small_angle_law(name):
    model = body_model(name)
    law = default_exo_law(model)
    n = model.n
    E = law.linear_gain(n)
    rng = np.random.default_rng(0)
    x = rng.normal(scale=1e-4, size=2 * n)
    np.testing.assert_allclose(law.joint_torques(x[:n], x[n:]), E @ x, rtol=1e-6, atol=1e-12)


def test_invalid_settings_are_refused():
    with pytest.raises(ValueError, match="gamma"):
        ExoLaw(mode="stiffness", gamma=2.0)
    with pytest.raises(ValueError, match="unknown exoskeleton mode"):
        ExoLaw(mode="turbo")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="kneeling body"):
        ExoLaw(mode="pd_gravity")
    assert not ExoLaw(mode="transparent").active
