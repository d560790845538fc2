"""Serial-chain pendulum: analytic one-link case, DIP closed forms, SPD mass matrix, energy."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from biomech.chain import Link, SerialChain
from biomech.presets import body_model

G = 9.81


def one_link(m=60.0, L=1.8, c=1.0, j=10.0) -> SerialChain:
    return SerialChain((Link("body", m, L, c, j),), gravity=G)


def test_one_link_matrices_match_hand_derivation():
    m, c, j = 60.0, 1.0, 10.0
    lin = one_link().linearize()
    inertia = j + m * c**2  # about the pivot
    np.testing.assert_allclose(lin.A, [[0, 1], [G * m * c / inertia, 0]])
    np.testing.assert_allclose(lin.B, [[0], [1 / inertia]])
    # -Fx = m c q'' = m c (A x + B u)_2 ; base torque = u
    np.testing.assert_allclose(lin.C, [[m * c * G * m * c / inertia, 0], [0, 0]])
    np.testing.assert_allclose(lin.D, [[m * c / inertia], [1.0]])


def test_one_link_nonlinear_terms():
    ch = one_link()
    q, qd = np.array([0.3]), np.array([0.7])
    np.testing.assert_allclose(ch.mass_matrix(q), [[10.0 + 60.0]])
    np.testing.assert_allclose(ch.gravity_torque(q), [-G * 60.0 * np.sin(0.3)])
    np.testing.assert_allclose(ch.coriolis_vector(q, qd), [0.0], atol=1e-12)
    x, z = ch.com_position(q)
    assert x == pytest.approx(-np.sin(0.3)) and z == pytest.approx(np.cos(0.3))


def dip() -> SerialChain:
    return SerialChain(
        (Link("legs", 26.30, 0.867, 0.589, 1.400), Link("HAT", 42.88, 0.8, 0.332, 2.227)),
        gravity=G,
    )


@given(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5), st.floats(-2, 2), st.floats(-2, 2))
@settings(max_examples=50, deadline=None)
def test_dip_matches_closed_form_equations(q1, q2, v1, v2):
    m1, m2, c1, c2, j1, j2, L1 = 26.30, 42.88, 0.589, 0.332, 1.400, 2.227, 0.867
    ch = dip()
    q, qd = np.array([q1, q2]), np.array([v1, v2])
    m11 = j1 + m1 * c1**2 + j2 + m2 * c2**2 + m2 * (L1**2 + 2 * L1 * c2 * np.cos(q2))
    m12 = j2 + m2 * c2**2 + m2 * L1 * c2 * np.cos(q2)
    np.testing.assert_allclose(ch.mass_matrix(q), [[m11, m12], [m12, j2 + m2 * c2**2]])
    k = m2 * L1 * c2 * np.sin(q2)
    np.testing.assert_allclose(ch.coriolis_vector(q, qd), [k * (-2 * v1 * v2 - v2**2), k * v1**2],
                               atol=1e-10)
    np.testing.assert_allclose(ch.coriolis_matrix(q, qd) @ qd, ch.coriolis_vector(q, qd),
                               atol=1e-10)
    grav = -G * np.array([m1 * c1 * np.sin(q1) + m2 * (L1 * np.sin(q1) + c2 * np.sin(q1 + q2)),
                          m2 * c2 * np.sin(q1 + q2)])
    np.testing.assert_allclose(ch.gravity_torque(q), grav)


@pytest.mark.parametrize("name", ["stance-tip", "kneel-dip", "ankle-hip-dip"])
@given(st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3))
@settings(max_examples=25, deadline=None)
def test_mass_matrix_symmetric_positive_definite(name, angles):
    ch = body_model(name).chain
    M = ch.mass_matrix(np.array(angles[: ch.n]))
    np.testing.assert_allclose(M, M.T, atol=1e-12)
    assert np.linalg.eigvalsh(M).min() > 0


@pytest.mark.parametrize("name", ["stance-tip", "kneel-dip", "ankle-hip-dip"])
def test_linearisation_is_the_jacobian_of_the_nonlinear_model(name):
    ch = body_model(name).chain
    n = ch.n
    lin = ch.linearize()
    eps = 1e-6
    jac = np.zeros((2 * n, 2 * n))
    for i in range(2 * n):
        dx = np.zeros(2 * n)
        dx[i] = eps
        plus = ch.forward_dynamics(dx[:n], dx[n:], np.zeros(n))
        minus = ch.forward_dynamics(-dx[:n], -dx[n:], np.zeros(n))
        jac[n:, i] = (plus - minus) / (2 * eps)
    jac[:n, n:] = np.eye(n)
    np.testing.assert_allclose(jac, lin.A, rtol=1e-6, atol=1e-6)


def test_unforced_motion_conserves_energy():
    ch = body_model("stance-tip").chain
    n = ch.n

    def deriv(x: np.ndarray) -> np.ndarray:
        return np.concatenate([x[n:], ch.forward_dynamics(x[:n], x[n:], np.zeros(n))])

    x = np.array([0.02, -0.03, 0.01, 0.0, 0.0, 0.0])
    e0 = ch.energy(x[:n], x[n:])
    h = 1e-4
    for _ in range(3000):  # 0.3 s of free fall from a small lean, RK4
        k1 = deriv(x)
        k2 = deriv(x + h / 2 * k1)
        k3 = deriv(x + h / 2 * k2)
        k4 = deriv(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert np.abs(x[:n]).max() > 0.05  # it really fell
    assert ch.energy(x[:n], x[n:]) == pytest.approx(e0, rel=1e-8)


def test_com_height_and_bad_links():
    tip = body_model("stance-tip")
    expected = (6 * 0.3 + 14 * (0.6 + 0.1) + 48 * (0.6 + 0.42 + 0.45)) / 68
    assert tip.com_height == pytest.approx(expected)
    with pytest.raises(ValueError, match="mass must be positive"):
        Link("x", -1.0, 1.0, 0.5, 1.0)
