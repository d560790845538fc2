"""Fit LQR pendulum models to an IP curve by grid search (and optional local refinement).

Objective: ``RMSE = sqrt(mean_f (r_model(f) - r_target(f))^2)`` over the target frequencies
whose target value is finite, ``r = zIP/zCOM`` with the OLS slope by default.

Two parametrisations:

- ``paper``: ``R = alpha diag(beta_1..beta_n)``, noise ``diag(sigma_1^2..sigma_n^2)``.
- ``shiozawa`` (two joints): ``R = alpha [[beta, omega], [omega, 1/beta]]`` with ``alpha``
  fixed, noise ``diag(sigma_r^2, 1)`` (ankle/hip noise ratio ``sigma_r``).

Work that does not depend on a parameter is never redone: the Riccati solution and the
frequency response depend on ``R`` only, so each distinct ``R`` is solved once and its response
``H(f)`` is reused for every noise setting. Since the co-spectrum is linear in the noise
variances, ``Co_11 = sum_k s_k^2 |H_1k|^2`` and ``Co_12 = sum_k s_k^2 Re(H_1k conj H_2k)``
are one matrix product for the whole noise grid. Grid points whose ``R`` is not positive
definite (an eigenvalue <= 1e-4) are NaN.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy import optimize

from .exo import ExoLaw
from .ipcurve import IPCurve
from .ipmodel import (
    ClosedLoop,
    ModelSpec,
    band_power_weights,
    frequency_response,
    model_ip_curve,
    plant_matrices,
)
from .lqr import (
    R_EIGENVALUE_FLOOR,
    ControllerError,
    check_stabilizable,
    paper_R,
    shiozawa_R,
    solve_riccati,
)
from .presets import BodyModel

ParamSpace = Literal["paper", "shiozawa"]

SHIOZAWA_DEFAULT_GRID: dict[str, list[float]] = {
    "beta": [0.01, 0.05, *[round(0.1 * k, 10) for k in range(1, 31)]],
    "sigma_r": [0.01, 0.05, *[round(0.1 * k, 10) for k in range(1, 31)], 5.0, 10.0, 15.0, 20.0],
    "omega": [round(-1.0 + 0.1 * k, 10) for k in range(21)],
}
"""The published search grid (32 beta x 36 sigma_r x 21 omega)."""


@dataclass(frozen=True)
class FitResult:
    """Best grid point, its RMSE and the whole RMSE grid.

    ``axes`` maps each grid axis name to its values, in the order of ``rmse_grid``'s axes.
    """

    best: dict[str, float | list[float]]
    rmse: float
    rmse_grid: np.ndarray
    axes: dict[str, np.ndarray]
    param_space: str
    refined: bool = False
    curve: IPCurve | None = None
    meta: dict = field(default_factory=dict)

    @property
    def grid_shape(self) -> tuple[int, ...]:
        return tuple(self.rmse_grid.shape)


class _ResponseCache:
    """Closed-loop frequency responses keyed by R, for one body, exo, Q and frequency set."""

    def __init__(
        self,
        body: BodyModel,
        frequency_hz: np.ndarray,
        *,
        Q: np.ndarray | None,
        exo: ExoLaw | None,
        band_width: float | None,
        fs: float | None,
    ) -> None:
        self.A, self.B, self.C, self.D = plant_matrices(body, exo)
        n2 = self.A.shape[0]
        self.Q = np.eye(n2) if Q is None else np.asarray(Q, dtype=float)
        check_stabilizable(self.A, self.B)
        self.f = np.asarray(frequency_hz, dtype=float)
        if band_width is not None and fs is not None:
            grids, self.weights = band_power_weights(self.f, band_width, fs)
            self.eval_f = grids.ravel()
        else:
            self.weights = None
            self.eval_f = self.f

    def response_terms(self, R: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """``(P11, P12)``: per-joint ``|H_1k|^2`` and ``Re(H_1k conj H_2k)``, shape (nf, m).

        ``None`` when ``R`` is not positive definite or the Riccati equation fails.
        """
        eig = np.linalg.eigvalsh(R)
        if eig.min() <= R_EIGENVALUE_FLOOR:
            return None
        try:
            P = solve_riccati(self.A, self.B, self.Q, R)
        except (np.linalg.LinAlgError, ValueError):
            return None
        K = np.linalg.solve(R, self.B.T @ P)
        cl = ClosedLoop(
            A=self.A - self.B @ K, B=self.B, C=self.C - self.D @ K, D=self.D, K=K
        )
        H = frequency_response(cl, self.eval_f)
        p11 = np.abs(H[:, 0, :]) ** 2
        p12 = (H[:, 0, :] * H[:, 1, :].conj()).real
        if self.weights is not None:
            shape = (*self.weights.shape, -1)
            wsum = self.weights.sum(axis=1)[:, None]
            p11 = np.einsum("bp,bpk->bk", self.weights, p11.reshape(shape)) / wsum
            p12 = np.einsum("bp,bpk->bk", self.weights, p12.reshape(shape)) / wsum
        return p11, p12


def _rmse(ratio: np.ndarray, target: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """RMSE along the last axis over the masked frequencies."""
    diff = ratio[..., mask] - target[mask]
    return np.sqrt(np.mean(diff**2, axis=-1))


def _check_target(frequency_hz: Sequence[float], target: Sequence[float]) -> tuple[np.ndarray, ...]:
    f = np.asarray(frequency_hz, dtype=float)
    y = np.asarray(target, dtype=float)
    if f.ndim != 1 or f.shape != y.shape:
        raise ValueError("target frequency_hz and ip_ratio must be 1-D and of equal length")
    if np.any(~np.isfinite(f)) or np.any(f <= 0):
        raise ValueError("target frequencies must be positive and finite")
    mask = np.isfinite(y)
    if mask.sum() < 2:
        raise ValueError("the target curve needs at least two finite values")
    return f, y, mask


def _axis(values: Sequence[float] | np.ndarray, name: str) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(values, dtype=float))
    if arr.ndim != 1 or arr.size == 0 or not np.all(np.isfinite(arr)):
        raise ValueError(f"grid axis {name!r} must be a non-empty list of finite numbers")
    return arr


def fit_shiozawa(
    body: BodyModel,
    frequency_hz: Sequence[float],
    target: Sequence[float],
    *,
    alpha: float = 1e6,
    grid: Mapping[str, Sequence[float]] | None = None,
    Q: np.ndarray | None = None,
    exo: ExoLaw | None = None,
    band_width: float | None = None,
    fs: float | None = None,
    refine: bool = False,
) -> FitResult:
    """Grid search over ``(beta, sigma_r, omega)`` (the published parametrisation).

    The RMSE grid has axes ``(beta, sigma_r, omega)`` like the reference ``rmse_grid``.
    """
    if body.n != 2:
        raise ValueError(f"the shiozawa parametrisation needs a two-joint model, not {body.n}")
    f, y, mask = _check_target(frequency_hz, target)
    g = {**SHIOZAWA_DEFAULT_GRID, **(grid or {})}
    if "alpha" in g:
        alphas = np.atleast_1d(np.asarray(g.pop("alpha"), dtype=float))
        if alphas.size != 1:
            raise ValueError("the shiozawa parametrisation fixes alpha: give one value")
        alpha = float(alphas[0])
    betas, sigmas, omegas = (_axis(g[k], k) for k in ("beta", "sigma_r", "omega"))
    if np.any(betas <= 0):
        raise ValueError("grid axis 'beta' must be positive (R has 1/beta)")
    cache = _ResponseCache(body, f, Q=Q, exo=exo, band_width=band_width, fs=fs)
    var = np.stack([sigmas**2, np.ones_like(sigmas)], axis=1)  # (n_sigma, 2)
    L = body.com_height
    rmse = np.full((betas.size, sigmas.size, omegas.size), np.nan)
    for i, beta in enumerate(betas):
        for k, omega in enumerate(omegas):
            terms = cache.response_terms(shiozawa_R(alpha, beta, omega))
            if terms is None:
                continue
            p11, p12 = terms
            ratio = (var @ p12.T) / (var @ p11.T) / L  # (n_sigma, nf)
            rmse[i, :, k] = _rmse(ratio, y, mask)
    if np.all(np.isnan(rmse)):
        raise ControllerError("no grid point gives a positive-definite R")
    i, j, k = np.unravel_index(np.nanargmin(rmse), rmse.shape)
    best = {"alpha": float(alpha), "beta": float(betas[i]), "sigma_r": float(sigmas[j]),
            "omega": float(omegas[k])}
    best_rmse = float(rmse[i, j, k])
    refined = False
    if refine:
        bounds = [(np.log(betas.min()), np.log(betas.max())),
                  (np.log(sigmas.min()), np.log(sigmas.max())),
                  (omegas.min(), omegas.max())]
        best, best_rmse, refined = _refine_shiozawa(body, f, y, mask, best, best_rmse, Q, exo,
                                                    band_width, fs, bounds)
    spec = ModelSpec(body, R=shiozawa_R(alpha, best["beta"], best["omega"]),
                     noise=[best["sigma_r"], 1.0], Q=Q, exo=exo)
    curve = model_ip_curve(spec, f, band_width=band_width, fs=fs)
    return FitResult(
        best=best,
        rmse=best_rmse,
        rmse_grid=rmse,
        axes={"beta": betas, "sigma_r": sigmas, "omega": omegas},
        param_space="shiozawa",
        refined=refined,
        curve=curve,
    )


def _refine_shiozawa(body, f, y, mask, best, best_rmse, Q, exo, band_width, fs, bounds):
    """Bounded Nelder-Mead from the grid optimum in (log beta, log sigma_r, omega).

    The search stays inside the grid's box; points whose R is (nearly) singular are rejected
    with a margin of 10x the positive-definiteness floor so the optimum is an interior one.
    """
    alpha = best["alpha"]

    def cost(p: np.ndarray) -> float:
        beta, sigma_r, omega = np.exp(p[0]), np.exp(p[1]), p[2]
        R = shiozawa_R(alpha, beta, omega)
        if np.linalg.eigvalsh(R / alpha).min() <= 10 * R_EIGENVALUE_FLOOR:
            return 1e6
        try:
            spec = ModelSpec(body, R=R, noise=[sigma_r, 1.0], Q=Q, exo=exo)
            r = model_ip_curve(spec, f, band_width=band_width, fs=fs).ip_ratio
        except ControllerError:
            return 1e6
        return float(_rmse(r, y, mask))

    x0 = np.array([np.log(best["beta"]), np.log(best["sigma_r"]), best["omega"]])
    res = optimize.minimize(cost, x0, method="Nelder-Mead", bounds=bounds,
                            options={"xatol": 1e-4, "fatol": 1e-8, "maxiter": 600})
    if res.fun < best_rmse:
        out = {"alpha": alpha, "beta": float(np.exp(res.x[0])),
               "sigma_r": float(np.exp(res.x[1])), "omega": float(res.x[2])}
        return out, float(res.fun), True
    return best, best_rmse, False


def _joint_axes(values: object, n: int, name: str) -> list[np.ndarray]:
    """A per-joint grid: a flat list (shared by every joint) or a list of n lists."""
    if isinstance(values, (int, float)):
        values = [values]
    seq = list(values)  # type: ignore[arg-type]
    if seq and all(isinstance(v, (list, tuple, np.ndarray)) for v in seq):
        if len(seq) != n:
            raise ValueError(f"grid {name!r} must give {n} per-joint lists, got {len(seq)}")
        return [_axis(v, f"{name}[{i}]") for i, v in enumerate(seq)]
    shared = _axis(seq, name)
    return [shared] * n


def fit_paper(
    body: BodyModel,
    frequency_hz: Sequence[float],
    target: Sequence[float],
    *,
    grid: Mapping[str, object],
    Q: np.ndarray | None = None,
    exo: ExoLaw | None = None,
    band_width: float | None = None,
    fs: float | None = None,
    refine: bool = False,
) -> FitResult:
    """Grid search over ``alpha``, ``beta`` per joint and ``sigma`` per joint.

    ``grid`` holds ``alpha`` (list), ``beta`` and ``sigma`` (a list shared by all joints, or
    one list per joint; fix a sigma by giving that joint ``[1.0]``). The RMSE grid's axes are
    ``alpha, beta_1..beta_n, sigma_1..sigma_n``.
    """
    n = body.n
    f, y, mask = _check_target(frequency_hz, target)
    for key in ("alpha", "beta", "sigma"):
        if key not in grid:
            raise ValueError(f"the paper grid needs {key!r}")
    alphas = _axis(grid["alpha"], "alpha")  # type: ignore[arg-type]
    if np.any(alphas <= 0):
        raise ValueError("grid axis 'alpha' must be positive")
    betas = _joint_axes(grid["beta"], n, "beta")
    sigmas = _joint_axes(grid["sigma"], n, "sigma")
    cache = _ResponseCache(body, f, Q=Q, exo=exo, band_width=band_width, fs=fs)
    sigma_combos = np.array(list(itertools.product(*sigmas)))  # (nS, n)
    var = sigma_combos**2
    L = body.com_height
    beta_shape = tuple(b.size for b in betas)
    sigma_shape = tuple(s.size for s in sigmas)
    rmse = np.full((alphas.size, *beta_shape, int(np.prod(sigma_shape))), np.nan)
    for ia, alpha in enumerate(alphas):
        for ib in itertools.product(*(range(s) for s in beta_shape)):
            beta = [betas[j][ib[j]] for j in range(n)]
            terms = cache.response_terms(paper_R(alpha, beta))
            if terms is None:
                continue
            p11, p12 = terms
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = (var @ p12.T) / (var @ p11.T) / L
            rmse[(ia, *ib)] = _rmse(ratio, y, mask)
    rmse = rmse.reshape(alphas.size, *beta_shape, *sigma_shape)
    if np.all(np.isnan(rmse)):
        raise ControllerError("no grid point gives a usable controller")
    idx = np.unravel_index(np.nanargmin(rmse), rmse.shape)
    best = {
        "alpha": float(alphas[idx[0]]),
        "beta": [float(betas[j][idx[1 + j]]) for j in range(n)],
        "sigma": [float(sigmas[j][idx[1 + n + j]]) for j in range(n)],
    }
    best_rmse = float(rmse[idx])
    refined = False
    if refine:
        best, best_rmse, refined = _refine_paper(body, f, y, mask, best, best_rmse, Q, exo,
                                                 band_width, fs)
    spec = ModelSpec(body, R=paper_R(best["alpha"], best["beta"]), noise=best["sigma"], Q=Q,
                     exo=exo)
    curve = model_ip_curve(spec, f, band_width=band_width, fs=fs)
    axes = {"alpha": alphas}
    axes.update({f"beta{j + 1}": betas[j] for j in range(n)})
    axes.update({f"sigma{j + 1}": sigmas[j] for j in range(n)})
    return FitResult(best=best, rmse=best_rmse, rmse_grid=rmse, axes=axes, param_space="paper",
                     refined=refined, curve=curve)


def _refine_paper(body, f, y, mask, best, best_rmse, Q, exo, band_width, fs):
    """Nelder-Mead in log-parameters from the grid optimum; sigma_n stays fixed (scale-free)."""
    n = body.n
    s_fixed = best["sigma"][-1]

    def unpack(p: np.ndarray) -> tuple[float, list[float], list[float]]:
        e = np.exp(p)
        return float(e[0]), list(e[1:1 + n]), [*list(e[1 + n:]), s_fixed]

    def cost(p: np.ndarray) -> float:
        alpha, beta, sigma = unpack(p)
        try:
            spec = ModelSpec(body, R=paper_R(alpha, beta), noise=sigma, Q=Q, exo=exo)
            r = model_ip_curve(spec, f, band_width=band_width, fs=fs).ip_ratio
        except (ControllerError, np.linalg.LinAlgError):
            return 1e6
        value = float(_rmse(r, y, mask))
        return value if np.isfinite(value) else 1e6

    x0 = np.log([best["alpha"], *best["beta"], *best["sigma"][:-1]])
    res = optimize.minimize(cost, x0, method="Nelder-Mead",
                            options={"xatol": 1e-4, "fatol": 1e-8, "maxiter": 200 * len(x0)})
    if res.fun < best_rmse:
        alpha, beta, sigma = unpack(res.x)
        return {"alpha": alpha, "beta": beta, "sigma": sigma}, float(res.fun), True
    return best, best_rmse, False
