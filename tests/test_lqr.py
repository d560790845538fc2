"""LQR: stable closed loops, clear errors for bad R, Q or an unstabilisable plant."""

from __future__ import annotations

import numpy as np
import pytest

from biomech.lqr import (
    ControllerError,
    lqr,
    noise_covariance,
    paper_R,
    shiozawa_R,
)
from biomech.presets import TABLE6_STANCE, body_model


@pytest.mark.parametrize("toi", sorted(TABLE6_STANCE))
def test_table6_controllers_stabilise_the_tip(toi):
    lin = body_model("stance-tip").chain.linearize()
    p = TABLE6_STANCE[toi]
    ctrl = lqr(lin.A, lin.B, None, paper_R(p.alpha, p.beta))
    assert ctrl.closed_loop_poles.real.max() < 0
    # the Riccati residual vanishes
    P, R = ctrl.P, paper_R(p.alpha, p.beta)
    res = lin.A.T @ P + P @ lin.A - P @ lin.B @ np.linalg.solve(R, lin.B.T @ P) + np.eye(6)
    term_scale = np.abs(lin.A.T @ P).max()  # the residual is a difference of terms this big
    assert np.abs(res).max() < 1e-8 * term_scale


def test_open_loop_is_unstable_so_control_is_needed():
    lin = body_model("kneel-dip").chain.linearize()
    assert np.linalg.eigvals(lin.A).real.max() > 0


def test_non_positive_definite_R_is_refused():
    lin = body_model("ankle-hip-dip").chain.linearize()
    with pytest.raises(ControllerError, match="not positive definite"):
        lqr(lin.A, lin.B, None, shiozawa_R(1e6, 0.1, 5.0))
    with pytest.raises(ControllerError, match="not positive definite"):
        lqr(lin.A, lin.B, None, paper_R(1e6, [1.0, -1.0]))
    with pytest.raises(ControllerError, match="symmetric"):
        lqr(lin.A, lin.B, None, np.array([[1.0, 2.0], [0.0, 1.0]]))
    with pytest.raises(ControllerError, match="2x2"):
        lqr(lin.A, lin.B, None, np.eye(3))


def test_unstabilisable_plant_is_refused():
    A = np.array([[1.0, 0.0], [0.0, -1.0]])
    B = np.array([[0.0], [1.0]])  # the unstable mode at +1 is not reachable
    with pytest.raises(ControllerError, match="not stabilizable"):
        lqr(A, B, None, np.eye(1))


def test_bad_Q_and_noise_covariance():
    lin = body_model("ankle-hip-dip").chain.linearize()
    with pytest.raises(ControllerError, match="positive semi-definite"):
        lqr(lin.A, lin.B, -np.eye(4), np.eye(2))
    np.testing.assert_allclose(noise_covariance([2.0, 3.0]), np.diag([4.0, 9.0]))
    with pytest.raises(ControllerError, match="positive semi-definite"):
        noise_covariance(np.array([[1.0, 2.0], [2.0, 1.0]]))
