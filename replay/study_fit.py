r"""The paper's Table 6: best-fit LQR parameters per TOI from the subjects' IP curves.

For each TOI the target is the TOI-mean IP curve, the NaN-aware mean over subjects at each
band::

    r_bar(f) = mean_s { r_s(f) : r_s(f) finite }      (NaN where no subject has a value)

(every curve of a TOI must use the same band centres). The model is the closed-form IP of the
LQR-controlled pendulum (:mod:`biomech.ipmodel`): the stance triple link ``stance-tip`` or the
kneeling double link ``kneel-dip``, with ``R = alpha diag(beta)``, ``Q = I`` and joint noise
``diag(sigma^2)``, fitted by grid search on::

    RMSE = sqrt( mean_{f: r_bar(f) finite} (r_model(f) - r_bar(f))^2 )

The "+Exo" TOIs (3, 4, 7, 8 by default) add the exoskeleton law of the preset to the plant
(:func:`biomech.presets.default_exo_law`: knee stiffness in stance, PD + gravity kneeling), and
the subject's LQR is designed with the device (as :func:`biomech.fit.fit_paper` does).

Only noise *ratios* matter (the IP is a ratio of co-spectra), so sigma combinations that are
scalar multiples of one another give the same curve. Of each such family only the member
with the largest entries is searched (with the default grid: the one whose largest sigma is
1, the paper's normalisation); this makes the optimum unique.

Engines. ``"shared"`` (default) computes the Riccati solution and frequency response of each
``R`` once per exoskeleton setting and scores every TOI of that setting against it (the
same arithmetic as :func:`biomech.fit.fit_paper`, which does it once per TOI). ``"fit_paper"``
calls :func:`biomech.fit.fit_paper` per TOI and is used for band-averaged fits
(``band_width`` and ``fs``).
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from biomech.exo import ExoLaw
from biomech.fit import fit_paper
from biomech.ipcurve import IPCurve
from biomech.ipmodel import (
    ModelSpec,
    model_ip_curve,
    plant_matrices,
)
from biomech.lqr import (
    R_EIGENVALUE_FLOOR,
    ControllerError,
    check_stabilizable,
    paper_R,
    solve_riccati,
)
from biomech.presets import BodyModel, body_model, default_exo_law
from replay.study_tables import TOI_CASES

Gait = Literal["stance", "kneeling"]
Engine = Literal["shared", "fit_paper"]
PRESET_OF_GAIT: dict[str, str] = {"stance": "stance-tip", "kneeling": "kneel-dip"}
EXO_TOIS = (3, 4, 7, 8)

DEFAULT_ALPHA = tuple(10.0**k for k in range(1, 11))
"""alpha: the decades 10^1 .. 10^10 (Table 6 uses 10, 10^6 and 10^10)."""
DEFAULT_BETA = (0.1, 0.2, 0.3, 33.3)
"""beta per joint (shared list): the values Table 6 uses."""
DEFAULT_SIGMA = (0.3, 0.7, 1.0)
"""sigma per joint (shared list): the values Table 6 uses."""
NEAR_BEST_RTOL = 0.01
"""Grid points within this fraction of the best RMSE count as near-best (identifiability)."""


class StudyFitError(ValueError):
    """Bad Table 6 input (no curves, mismatched bands, unknown gait)."""


def default_grid() -> dict[str, list[float]]:
    """The default search grid: 10 alphas x 4^n betas x 3^n sigmas (contains Table 6)."""
    return {"alpha": list(DEFAULT_ALPHA), "beta": list(DEFAULT_BETA),
            "sigma": list(DEFAULT_SIGMA)}


# --------------------------------------------------------------------------- inputs
CurveLike = IPCurve | Mapping[str, Sequence[float | None]] | tuple[Sequence[float],
                                                                    Sequence[float | None]]


def _curve_arrays(curve: CurveLike, where: str) -> tuple[np.ndarray, np.ndarray]:
    """``(frequency_hz, ip_ratio)`` of an IPCurve, a mapping or a pair; None -> NaN."""
    if isinstance(curve, IPCurve):
        f, r = curve.frequency_hz, curve.ip_ratio
    elif isinstance(curve, Mapping):
        if "frequency_hz" not in curve or "ip_ratio" not in curve:
            raise StudyFitError(f"{where}: a curve needs 'frequency_hz' and 'ip_ratio'")
        f, r = curve["frequency_hz"], curve["ip_ratio"]
    elif isinstance(curve, (tuple, list)) and len(curve) == 2:
        f, r = curve
    else:
        raise StudyFitError(f"{where}: expected an IPCurve, a mapping or (frequency, ratio)")
    try:
        fa = np.asarray(f, dtype=float)
        ra = np.array([np.nan if v is None else v for v in r], dtype=float)
    except (TypeError, ValueError) as exc:
        raise StudyFitError(f"{where}: non-numeric curve values ({exc})") from None
    if fa.ndim != 1 or fa.shape != ra.shape or fa.size < 2:
        raise StudyFitError(f"{where}: frequency and ratio must be 1-D of equal length >= 2")
    if not np.all(np.isfinite(fa)) or np.any(fa <= 0):
        raise StudyFitError(f"{where}: frequencies must be positive and finite")
    return fa, ra


def mean_curve(curves: Sequence[CurveLike], where: str = "curves"
               ) -> tuple[np.ndarray, np.ndarray, int]:
    """NaN-aware mean curve over subjects: ``(frequency_hz, mean ratio, n_curves)``.

    Needs at least one curve; all curves must share their band centres (to 1e-9 Hz). A band
    where no curve is finite stays NaN (the fit leaves it out).
    """
    if len(curves) == 0:
        raise StudyFitError(f"{where}: no IP curves (need >= 1)")
    arrays = [_curve_arrays(c, f"{where}[{i}]") for i, c in enumerate(curves)]
    f0 = arrays[0][0]
    for i, (f, _) in enumerate(arrays[1:], start=1):
        if f.shape != f0.shape or not np.allclose(f, f0, rtol=0, atol=1e-9):
            raise StudyFitError(f"{where}[{i}]: band centres differ from the first curve's")
    stack = np.vstack([r for _, r in arrays])
    ok = np.isfinite(stack)
    count = ok.sum(axis=0)
    total = np.where(ok, stack, 0.0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    return f0.copy(), mean, len(arrays)


# --------------------------------------------------------------------------- results
@dataclass(frozen=True)
class Table6Row:
    """Best-fit parameters of one TOI (``beta``/``sigma`` per joint, base joint first).

    ``n_near_best`` counts the searched grid points whose RMSE is within
    :data:`NEAR_BEST_RTOL` of the best; ``alpha_near_min/max`` is their alpha range (a wide
    range means alpha is poorly determined by the curve).
    """

    toi: int
    case: str
    gait: str
    exo: bool
    alpha: float
    beta: tuple[float, ...]
    sigma: tuple[float, ...]
    rmse: float
    n_curves: int
    n_bands: int
    n_near_best: int
    alpha_near_min: float
    alpha_near_max: float
    frequency_hz: list[float] = field(default_factory=list, repr=False)
    target: list[float | None] = field(default_factory=list, repr=False)
    model: list[float] = field(default_factory=list, repr=False)

    def to_dict(self, curves: bool = False) -> dict:
        """Flat JSON/CSV row: ``toi, case, alpha, beta_1..n, sigma_1..n, rmse, n_curves, ..``."""
        out: dict = {"toi": self.toi, "case": self.case, "gait": self.gait, "exo": self.exo,
                     "alpha": self.alpha}
        out.update({f"beta_{i + 1}": b for i, b in enumerate(self.beta)})
        out.update({f"sigma_{i + 1}": s for i, s in enumerate(self.sigma)})
        out.update(rmse=self.rmse, n_curves=self.n_curves, n_bands=self.n_bands,
                   n_near_best=self.n_near_best, alpha_near_min=self.alpha_near_min,
                   alpha_near_max=self.alpha_near_max)
        if curves:
            out.update(frequency_hz=self.frequency_hz, target=self.target, model=self.model)
        return out


# --------------------------------------------------------------------------- grid search
@dataclass(frozen=True)
class _Grid:
    alphas: np.ndarray
    betas: list[np.ndarray]
    sigmas: list[np.ndarray]

    @property
    def beta_shape(self) -> tuple[int, ...]:
        return tuple(b.size for b in self.betas)

    @property
    def sigma_shape(self) -> tuple[int, ...]:
        return tuple(s.size for s in self.sigmas)


def _axis(values: object, name: str) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(values, dtype=float))
    if arr.ndim != 1 or arr.size == 0 or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise StudyFitError(f"grid {name!r} must be a non-empty list of positive numbers")
    return arr


def _joint_lists(values: object, n: int, name: str) -> list[np.ndarray]:
    seq = [values] if isinstance(values, (int, float)) else list(values)  # type: ignore[call-overload]
    if seq and all(isinstance(v, (list, tuple, np.ndarray)) for v in seq):
        if len(seq) != n:
            raise StudyFitError(f"grid {name!r} must give {n} per-joint lists, got {len(seq)}")
        return [_axis(v, f"{name}[{i}]") for i, v in enumerate(seq)]
    return [_axis(seq, name)] * n


def _parse_grid(grid: Mapping[str, object], n: int) -> _Grid:
    for key in ("alpha", "beta", "sigma"):
        if key not in grid:
            raise StudyFitError(f"the grid needs {key!r}")
    return _Grid(_axis(grid["alpha"], "alpha"), _joint_lists(grid["beta"], n, "beta"),
                 _joint_lists(grid["sigma"], n, "sigma"))


def canonical_sigma_mask(sigmas: Sequence[np.ndarray]) -> np.ndarray:
    """Boolean mask over the sigma product grid keeping one member per scale family.

    Two combinations ``s`` and ``c s`` give the same IP curve; of each family the member with
    the largest maximum entry is kept. Shape: the sigma grid's shape.
    """
    combos = np.array(list(itertools.product(*sigmas)))
    peak = combos.max(axis=1)
    keys = [tuple(np.round(c / m, 9)) for c, m in zip(combos, peak, strict=True)]
    keep = np.zeros(len(combos), dtype=bool)
    best: dict[tuple, int] = {}
    for i, (key, m) in enumerate(zip(keys, peak, strict=True)):
        if key not in best or m > peak[best[key]]:
            best[key] = i
    keep[list(best.values())] = True
    return keep.reshape(tuple(s.size for s in sigmas))


def _shared_search(body: BodyModel, f: np.ndarray, targets: Sequence[np.ndarray],
                   g: _Grid, exo: ExoLaw | None) -> list[np.ndarray]:
    """RMSE grids ``(alpha, beta_1..n, sigma_1..n)`` for several targets on one plant.

    Same arithmetic as :func:`biomech.fit.fit_paper`: per ``R`` the CARE solution and the
    closed loop, ``H(f)`` batched over all the ``R`` of one alpha; then for all sigma
    combinations at once ``Co_11 = sum_k s_k^2 |H_1k|^2``, ``Co_12 = sum_k s_k^2
    Re(H_1k conj H_2k)`` and the ratio ``Co_12 / Co_11 / z_COM``.
    """
    n = body.n
    A, B, C, D = plant_matrices(body, exo)
    check_stabilizable(A, B)
    Q = np.eye(A.shape[0])
    var = np.array(list(itertools.product(*g.sigmas))) ** 2  # (nS, n)
    L = body.com_height
    masks = [np.isfinite(y) for y in targets]
    out = [np.full((g.alphas.size, *g.beta_shape, var.shape[0]), np.nan) for _ in targets]
    s = 2j * np.pi * f
    eye = np.eye(A.shape[0])
    combos = list(itertools.product(*(range(size) for size in g.beta_shape)))
    for ia, alpha in enumerate(g.alphas):
        done, A_cl, C_cl = [], [], []
        for ib in combos:
            R = paper_R(alpha, [g.betas[j][ib[j]] for j in range(n)])
            if np.linalg.eigvalsh(R).min() <= R_EIGENVALUE_FLOOR:
                continue
            try:
                P = solve_riccati(A, B, Q, R)
            except (np.linalg.LinAlgError, ValueError):
                continue
            K = np.linalg.solve(R, B.T @ P)
            done.append(ib)
            A_cl.append(A - B @ K)
            C_cl.append(C - D @ K)
        if not done:
            continue
        # H(f) = C_cl (s I - A_cl)^-1 B + D for every controller and frequency at once.
        resolvent = s[None, :, None, None] * eye - np.asarray(A_cl)[:, None]
        x = np.linalg.solve(resolvent, np.broadcast_to(B, (*resolvent.shape[:2], *B.shape)))
        H = np.asarray(C_cl)[:, None] @ x + D  # (nR, nf, 2, n)
        p11 = np.abs(H[:, :, 0, :]) ** 2
        p12 = (H[:, :, 0, :] * H[:, :, 1, :].conj()).real
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = (np.einsum("sk,rfk->rsf", var, p12)
                     / np.einsum("sk,rfk->rsf", var, p11) / L)  # (nR, nS, nf)
        where = (ia, *np.array(done).T)
        for t, (y, m) in enumerate(zip(targets, masks, strict=True)):
            out[t][where] = np.sqrt(np.mean((ratio[:, :, m] - y[m]) ** 2, axis=2))
    return [r.reshape(g.alphas.size, *g.beta_shape, *g.sigma_shape) for r in out]


def _best(rmse: np.ndarray, g: _Grid, sigma_mask: np.ndarray
          ) -> tuple[float, list[float], list[float], float, int, float, float]:
    """Argmin over the canonical grid, plus the near-best count and alpha range."""
    n = len(g.betas)
    full_mask = np.broadcast_to(sigma_mask, rmse.shape)
    r = np.where(full_mask, rmse, np.nan)
    if np.all(np.isnan(r)):
        raise ControllerError("no grid point gives a usable controller")
    idx = np.unravel_index(np.nanargmin(r), r.shape)
    best = float(r[idx])
    near = np.isfinite(r) & (r <= best * (1 + NEAR_BEST_RTOL) + 1e-12)
    alpha_idx = np.nonzero(near.reshape(g.alphas.size, -1).any(axis=1))[0]
    return (float(g.alphas[idx[0]]), [float(g.betas[j][idx[1 + j]]) for j in range(n)],
            [float(g.sigmas[j][idx[1 + n + j]]) for j in range(n)], best, int(near.sum()),
            float(g.alphas[alpha_idx].min()), float(g.alphas[alpha_idx].max()))


def fit_table6(
    curves_by_toi: Mapping[int, Sequence[CurveLike]],
    *,
    gait: Gait = "stance",
    grid: Mapping[str, object] | None = None,
    cases: Mapping[int, str] | None = None,
    exo_tois: Sequence[int] = EXO_TOIS,
    exo_law: ExoLaw | None = None,
    mass_kg: float | None = None,
    height_m: float | None = None,
    com_height_m: float | None = None,
    engine: Engine = "shared",
    band_width: float | None = None,
    fs: float | None = None,
) -> list[Table6Row]:
    """Table 6 rows, one per TOI with curves, in TOI order.

    Parameters
    ----------
    curves_by_toi : {toi: [curve, ...]}
        Each curve an :class:`~biomech.ipcurve.IPCurve`, a mapping with ``frequency_hz`` [Hz]
        and ``ip_ratio`` (zIP/zCOM, ``None``/NaN at failed bands) or a ``(f, ratio)`` pair.
    gait : "stance" or "kneeling"
        Selects the ``stance-tip`` or ``kneel-dip`` preset (scaled by ``mass_kg``/``height_m``).
    grid : mapping, optional
        ``alpha``, ``beta``, ``sigma`` lists (beta/sigma shared or one list per joint);
        :func:`default_grid` when omitted.
    exo_tois, exo_law
        TOIs fitted with the exoskeleton in the plant, and the law (the preset's default).
    com_height_m : float, optional
        Normalising COM height [m] of the curves if not the preset's (e.g. the 'virtual'
        kneeling normalisation by the upright COM height).
    engine, band_width, fs
        See the module docstring; band averaging always uses ``fit_paper``.
    """
    if gait not in PRESET_OF_GAIT:
        raise StudyFitError(f"gait must be one of {tuple(PRESET_OF_GAIT)}, got {gait!r}")
    if not curves_by_toi:
        raise StudyFitError("no TOIs with IP curves to fit")
    body = body_model(PRESET_OF_GAIT[gait], mass_kg=mass_kg, height_m=height_m)
    if com_height_m is not None:
        if com_height_m <= 0:
            raise StudyFitError(f"com_height_m must be positive, got {com_height_m}")
        body = dataclasses.replace(body, com_height=float(com_height_m))
    g = _parse_grid(grid if grid is not None else default_grid(), body.n)
    sigma_mask = canonical_sigma_mask(g.sigmas)
    law_on = exo_law if exo_law is not None else default_exo_law(body, on=True)
    targets: dict[int, tuple[np.ndarray, np.ndarray, int]] = {}
    for toi in sorted(curves_by_toi):
        f, y, n_curves = mean_curve(curves_by_toi[toi], where=f"TOI {toi}")
        if np.isfinite(y).sum() < 2:
            raise StudyFitError(f"TOI {toi}: the mean curve has fewer than two finite bands")
        targets[toi] = (f, y, n_curves)
    rmse_of: dict[int, np.ndarray] = {}
    use_fit_paper = engine == "fit_paper" or (band_width is not None and fs is not None)
    if engine not in ("shared", "fit_paper"):
        raise StudyFitError(f"engine must be 'shared' or 'fit_paper', got {engine!r}")
    for on in (False, True):
        group = [t for t in targets if (t in exo_tois) == on]
        if not group:
            continue
        exo = law_on if on else None
        if use_fit_paper:
            for t in group:
                f, y, _ = targets[t]
                res = fit_paper(body, f, y, grid={"alpha": g.alphas, "beta": g.betas,
                                                   "sigma": g.sigmas},
                                exo=exo, band_width=band_width, fs=fs)
                rmse_of[t] = res.rmse_grid
            continue
        by_bands: dict[tuple, list[int]] = {}
        for t in group:
            by_bands.setdefault(tuple(np.round(targets[t][0], 9)), []).append(t)
        for ts in by_bands.values():
            grids = _shared_search(body, targets[ts[0]][0], [targets[t][1] for t in ts], g, exo)
            rmse_of.update(zip(ts, grids, strict=True))
    rows = []
    for toi, (f, y, n_curves) in targets.items():
        on = toi in exo_tois
        exo = law_on if on else None
        alpha, beta, sigma, best, n_near, a_lo, a_hi = _best(rmse_of[toi], g, sigma_mask)
        spec = ModelSpec(body, R=paper_R(alpha, beta), noise=sigma, exo=exo)
        model = model_ip_curve(spec, f, band_width=band_width, fs=fs).ip_ratio
        case = (cases or {}).get(toi, TOI_CASES.get(toi, str(toi)))
        rows.append(Table6Row(
            toi=int(toi), case=case, gait=gait, exo=on, alpha=alpha, beta=tuple(beta),
            sigma=tuple(sigma), rmse=best, n_curves=n_curves, n_bands=int(np.isfinite(y).sum()),
            n_near_best=n_near, alpha_near_min=a_lo, alpha_near_max=a_hi,
            frequency_hz=[float(v) for v in f],
            target=[float(v) if np.isfinite(v) else None for v in y],
            model=[float(v) for v in model]))
    return rows


# --------------------------------------------------------------------------- writers
def write_table6_csv(rows: Sequence[Table6Row], path: str | Path) -> Path:
    """Write Table 6 rows (:meth:`Table6Row.to_dict` keys) as CSV; returns the path."""
    if not rows:
        raise StudyFitError("no Table 6 rows to write")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    dicts = [r.to_dict() for r in rows]
    names = list(dicts[0])
    for d in dicts[1:]:
        names += [k for k in d if k not in names]
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=names)
        w.writeheader()
        for d in dicts:
            w.writerow({k: (f"{v:.10g}" if isinstance(v, float) else v) for k, v in d.items()})
    return path


def _alpha_text(a: float) -> str:
    e = np.log10(a)
    return f"10^{int(round(e))}" if abs(e - round(e)) < 1e-9 else f"{a:.3g}"


def render_table6_text(rows: Sequence[Table6Row]) -> str:
    """Plain-text Table 6 (alpha as a power of ten when it is one)."""
    if not rows:
        return "(no Table 6 rows)"
    n = len(rows[0].beta)
    head = ["TOI", "Case", "alpha", *[f"beta_{i + 1}" for i in range(n)],
            *[f"sigma_{i + 1}" for i in range(n)], "RMSE", "curves", "alpha near best"]
    body = [head]
    for r in rows:
        near = (_alpha_text(r.alpha_near_min) if r.alpha_near_min == r.alpha_near_max
                else f"{_alpha_text(r.alpha_near_min)}..{_alpha_text(r.alpha_near_max)}")
        body.append([str(r.toi), r.case, _alpha_text(r.alpha), *[f"{b:g}" for b in r.beta],
                     *[f"{s:g}" for s in r.sigma], f"{r.rmse:.4f}", str(r.n_curves), near])
    widths = [max(len(row[i]) for row in body) for i in range(len(head))]
    lines = [f"Best-fit LQR parameters ({rows[0].gait})"]
    lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip()
              for row in body]
    return "\n".join(lines)
