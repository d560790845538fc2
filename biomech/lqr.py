"""LQR neural controller: cost weights, gain, closed loop, joint-noise covariance.

The human controller of the paper is ``tau = -K x + w`` with ``K = R^-1 B' P`` from the
continuous algebraic Riccati equation ``A'P + PA - P B R^-1 B' P + Q = 0``, which minimises
``J = int x'Qx + u'Ru dt``. Two parametrisations of ``R`` are supported:

- the paper's ``R = alpha * diag(beta)``, one ``beta`` per joint;
- Shiozawa's two-joint ``R = alpha * [[beta, omega], [omega, 1/beta]]``.

Any symmetric positive-definite ``R`` may also be passed directly. ``w`` is white joint-torque
noise with covariance ``diag(sigma^2)`` or any positive semi-definite matrix.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import linalg

R_EIGENVALUE_FLOOR = 1e-4
"""R counts as positive definite only when every eigenvalue exceeds this (reference rule)."""


class ControllerError(ValueError):
    """The controller cannot be built (R not positive definite, system not stabilisable...)."""


def paper_R(alpha: float, beta: Sequence[float]) -> np.ndarray:
    """``R = alpha * diag(beta)`` (the paper's Eq. 5)."""
    beta = np.asarray(beta, dtype=float)
    return float(alpha) * np.diag(beta)


def shiozawa_R(alpha: float, beta: float, omega: float) -> np.ndarray:
    """``R = alpha * [[beta, omega], [omega, 1/beta]]`` (two joints: ankle, hip)."""
    return float(alpha) * np.array([[beta, omega], [omega, 1.0 / beta]])


def noise_covariance(sigma: Sequence[float] | np.ndarray) -> np.ndarray:
    """Joint-noise covariance: ``diag(sigma^2)`` from a vector, or a PSD matrix as given."""
    s = np.asarray(sigma, dtype=float)
    if s.ndim == 1:
        if np.any(~np.isfinite(s)):
            raise ControllerError("noise sigma must be finite")
        return np.diag(s**2)
    if s.ndim != 2 or s.shape[0] != s.shape[1]:
        raise ControllerError("noise covariance must be a vector of sigmas or a square matrix")
    if not np.allclose(s, s.T, atol=1e-12 * max(1.0, np.abs(s).max())):
        raise ControllerError("noise covariance matrix must be symmetric")
    if np.linalg.eigvalsh(s).min() < -1e-12 * max(1.0, np.abs(s).max()):
        raise ControllerError("noise covariance matrix must be positive semi-definite")
    return s


def is_positive_definite(R: np.ndarray, floor: float = R_EIGENVALUE_FLOOR) -> bool:
    """True when ``R`` is symmetric and every eigenvalue exceeds ``floor``."""
    R = np.asarray(R, dtype=float)
    if R.ndim != 2 or R.shape[0] != R.shape[1] or not np.all(np.isfinite(R)):
        return False
    if not np.allclose(R, R.T, rtol=1e-12, atol=0.0):
        return False
    return bool(np.linalg.eigvalsh(R).min() > floor)


def check_R(R: np.ndarray, n_inputs: int, floor: float = R_EIGENVALUE_FLOOR) -> np.ndarray:
    """Validate ``R`` (shape, symmetry, positive definiteness); return it as an array."""
    R = np.asarray(R, dtype=float)
    if R.shape != (n_inputs, n_inputs):
        raise ControllerError(f"R must be {n_inputs}x{n_inputs}, got shape {R.shape}")
    if not np.all(np.isfinite(R)):
        raise ControllerError("R has non-finite entries")
    if not np.allclose(R, R.T, rtol=1e-12, atol=0.0):
        raise ControllerError("R must be symmetric")
    eig = np.linalg.eigvalsh(R)
    if eig.min() <= floor:
        raise ControllerError(
            f"R is not positive definite (smallest eigenvalue {eig.min():.4g} <= {floor:g})"
        )
    return R


def check_stabilizable(A: np.ndarray, B: np.ndarray, tol: float = 1e-9) -> None:
    """Raise :class:`ControllerError` unless every unstable mode of ``A`` is controllable.

    PBH test: ``rank [A - lambda I, B] = n`` for every eigenvalue with ``Re(lambda) >= 0``.
    """
    n = A.shape[0]
    for lam in np.linalg.eigvals(A):
        if lam.real < -tol:
            continue
        pbh = np.hstack([A - lam * np.eye(n), B])
        s = np.linalg.svd(pbh, compute_uv=False)
        if s[-1] <= tol * max(1.0, s[0]):
            raise ControllerError(
                f"(A, B) is not stabilizable: the mode at {lam:.4g} 1/s is uncontrollable"
            )


def solve_riccati(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Stabilising solution ``P`` of ``A'P + PA - P B R^-1 B' P + Q = 0``, scaled for accuracy.

    Scaling: with the paper's ``R = alpha R0`` and ``alpha`` up to 1e10 a direct solve loses
    almost every digit (relative residual ~0.4 at alpha = 1e10 for the stance TIP). Dividing
    the cost by ``s = max|R_ij|`` leaves the optimal gain unchanged: solve with ``Q/s``, ``R/s``
    and return ``P = s P~``.

    Method: the ordered real Schur form of the Hamiltonian
    ``H = [[A, -B R~^-1 B'], [-Q~, -A']]`` with its stable invariant subspace ``[U1; U2]`` first
    gives ``P~ = U2 U1^-1`` (about 3x faster than scipy's generalised-eigenvalue solver). The
    result is accepted when its relative residual is below 1e-7; otherwise scipy's
    ``solve_continuous_are`` (QZ with balancing) is used.
    """
    n = A.shape[0]
    scale = float(np.abs(R).max())
    Qs, Rs = Q / scale, R / scale
    G = B @ np.linalg.solve(Rs, B.T)
    hamiltonian = np.block([[A, -G], [-Qs, -A.T]])
    try:
        _, U, sdim = linalg.schur(hamiltonian, sort="lhp")
        if sdim == n:
            P = np.linalg.solve(U[:n, :n].T, U[n:, :n].T).T
            P = 0.5 * (P + P.T)
            residual = A.T @ P + P @ A - P @ G @ P + Qs
            size = max(np.abs(A.T @ P).max(), np.abs(Qs).max())
            if np.all(np.isfinite(P)) and np.abs(residual).max() <= 1e-7 * size:
                return scale * P
    except (np.linalg.LinAlgError, ValueError):
        pass
    return scale * linalg.solve_continuous_are(A, B, Qs, Rs)


@dataclass(frozen=True)
class LQRController:
    """An LQR gain with its Riccati solution and closed-loop matrix."""

    K: np.ndarray
    P: np.ndarray
    A_cl: np.ndarray

    @property
    def closed_loop_poles(self) -> np.ndarray:
        return np.linalg.eigvals(self.A_cl)


def lqr(A: np.ndarray, B: np.ndarray, Q: np.ndarray | None, R: np.ndarray) -> LQRController:
    """Continuous-time LQR for ``x' = A x + B u``.

    Parameters
    ----------
    A, B : ndarray
        Plant matrices (n x n, n x m).
    Q : ndarray or None
        State weight (n x n, symmetric PSD); identity when None (the paper's choice).
    R : ndarray
        Input weight (m x m, symmetric positive definite).

    Raises
    ------
    ControllerError
        When R is not positive definite, Q is not PSD, (A, B) is not stabilisable or the
        Riccati equation has no stabilising solution.
    """
    n, m = B.shape
    R = check_R(R, m)
    Q = np.eye(n) if Q is None else np.asarray(Q, dtype=float)
    if Q.shape != (n, n):
        raise ControllerError(f"Q must be {n}x{n}, got shape {Q.shape}")
    if not np.allclose(Q, Q.T) or np.linalg.eigvalsh(Q).min() < -1e-12:
        raise ControllerError("Q must be symmetric positive semi-definite")
    check_stabilizable(A, B)
    try:
        P = solve_riccati(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ControllerError(f"the Riccati equation has no stabilising solution: {exc}") from exc
    K = np.linalg.solve(R, B.T @ P)
    A_cl = A - B @ K
    if np.linalg.eigvals(A_cl).real.max() >= 0:
        raise ControllerError("the LQR closed loop is not stable")
    return LQRController(K=K, P=P, A_cl=A_cl)
