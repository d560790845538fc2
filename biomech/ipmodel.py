"""Closed-form IP height frequency curve of a linear closed-loop pendulum model.

The closed loop ``x' = A_cl x + B w``, ``y = C_cl x + D w`` maps the joint-torque noise ``w``
(covariance ``W``) to the outputs ``y = [-Fx; tau_base]``, with ``A_cl = A_p - B K``,
``C_cl = C_p - D K`` (``A_p``, ``C_p`` include a linear exoskeleton law when present). At each
frequency ``f`` (``s = j 2 pi f``)::

    H(f)  = C_cl (s I - A_cl)^-1 B + D          (2 x m transfer matrix)
    S(f)  = H W H^H                            (2 x 2 output cross-spectral matrix)
    Co(f) = Re S(f)

Because ``theta_F = -Fx/Fz`` and ``COP = tau_base/Fz`` with ``Fz ~ m g``, the IP height is the
slope of COP on theta_F: ``zIP = Co_12 / Co_11`` for the OLS slope (the counterpart of the data
method's ``cov(theta, COP)/var(theta)``), or ``v_2 / v_1`` of the principal eigenvector of ``Co``
for the TLS/PCA slope. The curve is ``zIP / zCOM``. Only ratios of the noise matter.

With ``band_width`` and ``fs`` the co-spectrum is averaged over each band with the squared
zero-phase filter power ``|h(f)|^4`` of the data method's Butterworth band-pass (the
'cpsd2bpf' correction), which removes the band-centre bias where the curve is steep.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy import signal

from .exo import ExoLaw
from .ipcurve import IPCurve, band_centres
from .lqr import ControllerError, lqr, noise_covariance
from .presets import BodyModel

Slope = Literal["ols", "tls"]


@dataclass(frozen=True)
class ModelSpec:
    """Everything the closed form needs.

    Attributes
    ----------
    body : BodyModel
        Chain and its normalising COM height.
    R : ndarray
        LQR input weight (n x n, SPD).
    noise : ndarray
        Joint-noise sigmas (n,) or covariance (n x n).
    Q : ndarray or None
        LQR state weight; identity when None.
    exo : ExoLaw or None
        Linearised exoskeleton law added to the plant.
    lqr_includes_exo : bool
        When True the controller is designed for the plant with the exoskeleton (the subject
        adapts to the device); when False it is designed for the bare body.
    com_height : float or None
        Overrides ``body.com_height`` (e.g. the 'virtual' kneeling normalisation).
    """

    body: BodyModel
    R: np.ndarray
    noise: np.ndarray
    Q: np.ndarray | None = None
    exo: ExoLaw | None = None
    lqr_includes_exo: bool = True
    com_height: float | None = None

    @property
    def normalising_height(self) -> float:
        return float(self.com_height if self.com_height is not None else self.body.com_height)


@dataclass(frozen=True)
class ClosedLoop:
    """Closed-loop state space from joint noise to ``[-Fx, tau_base]``."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    K: np.ndarray


def plant_matrices(body: BodyModel, exo: ExoLaw | None) -> tuple[np.ndarray, ...]:
    """Open-loop ``A_p, B, C_p, D`` including the linear exoskeleton law ``tau_e = E x``."""
    lin = body.chain.linearize()
    if exo is None or not exo.active:
        return lin.A, lin.B, lin.C, lin.D
    E = exo.linear_gain(body.n)
    return lin.A + lin.B @ E, lin.B, lin.C + lin.D @ E, lin.D


def closed_loop(spec: ModelSpec) -> ClosedLoop:
    """Solve the LQR and assemble the closed loop of ``spec``."""
    A_p, B, C_p, D = plant_matrices(spec.body, spec.exo)
    bare = spec.exo is None or not spec.lqr_includes_exo
    design_A = spec.body.chain.linearize().A if bare else A_p
    ctrl = lqr(design_A, B, spec.Q, spec.R)
    A_cl = A_p - B @ ctrl.K
    if np.linalg.eigvals(A_cl).real.max() >= 0:
        raise ControllerError("closed loop with the exoskeleton is not stable")
    return ClosedLoop(A=A_cl, B=B, C=C_p - D @ ctrl.K, D=D, K=ctrl.K)


def frequency_response(cl: ClosedLoop, frequency_hz: np.ndarray) -> np.ndarray:
    """``H(j 2 pi f)`` for every frequency, shape (nf, 2, m); batched linear solves."""
    f = np.asarray(frequency_hz, dtype=float)
    n = cl.A.shape[0]
    s = 2j * np.pi * f
    resolvent = s[:, None, None] * np.eye(n) - cl.A
    x = np.linalg.solve(resolvent, np.broadcast_to(cl.B, (f.size, *cl.B.shape)))
    return cl.C @ x + cl.D


def cospectrum(H: np.ndarray, W: np.ndarray) -> np.ndarray:
    """Real part of ``H W H^H``, shape (nf, 2, 2)."""
    return np.einsum("fik,kl,fjl->fij", H, W, H.conj()).real


def ratio_from_cospectrum(co: np.ndarray, com_height: float, slope: Slope = "ols") -> np.ndarray:
    """IP ratio ``zIP/zCOM`` from co-spectral matrices (..., 2, 2)."""
    if slope == "ols":
        return co[..., 0, 1] / co[..., 0, 0] / com_height
    if slope == "tls":
        _, vecs = np.linalg.eigh(co)
        principal = vecs[..., :, -1]
        return principal[..., 1] / principal[..., 0] / com_height
    raise ValueError(f"slope must be 'ols' or 'tls', got {slope!r}")


def band_power_weights(
    centres: np.ndarray, band_width: float, fs: float, points: int = 81
) -> tuple[np.ndarray, np.ndarray]:
    """Frequency grids and ``|h|^4`` weights of each band's 2nd-order Butterworth band-pass.

    Returns ``(freqs, weights)`` of shape (n_bands, points); each band's grid spans
    ``[lo - width, hi + width]`` (clipped above 0), outside which ``|h|^4`` is negligible.
    """
    freqs = np.empty((centres.size, points))
    weights = np.empty_like(freqs)
    for i, fc in enumerate(centres):
        lo, hi = fc - band_width / 2, fc + band_width / 2
        sos = signal.butter(2, [lo, hi], btype="band", fs=fs, output="sos")
        grid = np.linspace(max(lo - band_width, 1e-3), hi + band_width, points)
        _, h = signal.sosfreqz(sos, worN=grid, fs=fs)
        freqs[i] = grid
        weights[i] = np.abs(h) ** 4
    return freqs, weights


def model_ip_curve(
    spec: ModelSpec,
    frequency_hz: Sequence[float] | np.ndarray | None = None,
    *,
    slope: Slope = "ols",
    band_width: float | None = None,
    fs: float | None = None,
) -> IPCurve:
    """Closed-form IP curve of a model.

    Parameters
    ----------
    spec : ModelSpec
        Model, controller and noise.
    frequency_hz : array, optional
        Evaluation frequencies (band centres); the paper's 38 centres 0.5-7.9 Hz by default.
    slope : {"ols", "tls"}
        Slope definition, matching the data method.
    band_width, fs : float, optional
        When both are given, band-average with ``|h|^4`` weights (see module docstring).
    """
    f = band_centres() if frequency_hz is None else np.asarray(frequency_hz, dtype=float)
    if np.any(f <= 0) or not np.all(np.isfinite(f)):
        raise ValueError("model frequencies must be positive and finite")
    W = noise_covariance(spec.noise)
    if W.shape != (spec.body.n, spec.body.n):
        raise ControllerError(
            f"noise must have {spec.body.n} joint entries, got shape {np.shape(spec.noise)}"
        )
    cl = closed_loop(spec)
    if band_width is not None and fs is not None:
        grids, weights = band_power_weights(f, band_width, fs)
        H = frequency_response(cl, grids.ravel())
        co = cospectrum(H, W).reshape(*grids.shape, 2, 2)
        co = np.einsum("bp,bpij->bij", weights, co) / weights.sum(axis=1)[:, None, None]
    else:
        co = cospectrum(frequency_response(cl, f), W)
    ratio = ratio_from_cospectrum(co, spec.normalising_height, slope)
    return IPCurve(frequency_hz=f, ip_ratio=ratio, com_height_m=spec.normalising_height)
