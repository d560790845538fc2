r"""Study statistics: descriptive summaries, one-way ANOVA and one-way repeated-measures ANOVA.

Every function takes plain numbers; ``None`` and NaN mean *missing* and are counted, never
silently turned into zeros. Results are frozen dataclasses with a ``to_dict()`` that is JSON
ready (``None`` for anything undefined). When the data cannot support a statistic the result
carries ``None`` for it and a ``reason`` string; only malformed input (wrong shape, a string
where a number belongs) raises :class:`StatsError` (a ``ValueError``).

Descriptive (:func:`describe`)
    ``mean = sum(x)/n``, ``SD = sqrt(sum (x - mean)^2 / (n - 1))`` (sample SD, ddof = 1),
    ``SE = SD / sqrt(n)``. Units are those of the input.

One-way ANOVA (:func:`one_way_anova`), groups of any sizes ``n_j`` (``N = sum n_j``, ``k``
groups, grand mean ``G``, group means ``m_j``)::

    SS_between = sum_j n_j (m_j - G)^2            df_between = k - 1
    SS_within  = sum_j sum_i (x_ij - m_j)^2       df_within  = N - k
    F = (SS_between / df_between) / (SS_within / df_within),   p = P(F_{k-1, N-k} > F)
    eta^2 = SS_between / (SS_between + SS_within)

This is the test the paper used across TOIs; it treats the TOIs as independent groups.

Repeated-measures one-way ANOVA (:func:`rm_anova`) on an ``n x k`` matrix ``Y`` (subjects x
conditions) after listwise deletion of subjects with any missing condition::

    SS_cond = n sum_j (mean_j - G)^2              df1 = k - 1
    SS_subj = k sum_i (mean_i - G)^2
    SS_err  = sum_ij (y_ij - G)^2 - SS_cond - SS_subj,   df2 = (n - 1)(k - 1)
    F = (SS_cond / df1) / (SS_err / df2),   partial eta^2 = SS_cond / (SS_cond + SS_err)

Sphericity. With ``S`` the sample covariance of the conditions (k x k, ddof = 1) and the
centring matrix ``C = I - 11'/k``, the double-centred covariance is ``S~ = C S C``;
Greenhouse-Geisser::

    eps_GG = tr(S~)^2 / ((k - 1) tr(S~ S~)),      1/(k - 1) <= eps_GG <= 1

Huynh-Feldt (one group of ``n`` subjects; Lecoutre's correction coincides for one group)::

    eps_HF = (n (k - 1) eps_GG - 2) / ((k - 1) (n - 1 - (k - 1) eps_GG)),  capped at 1

(also set to 1 when the denominator is <= 0, where the formula's limit is +infinity).
Corrected p-values use ``F`` with ``eps df1`` and ``eps df2`` degrees of freedom. Mauchly's
test uses ``Sigma = M' S M`` for an orthonormal contrast basis ``M`` (k x (k-1), ``M'1 = 0``,
``p = k - 1``)::

    W = det(Sigma) / (tr(Sigma) / p)^p
    chi2 = -(n - 1) (1 - (2 p^2 + p + 2) / (6 p (n - 1))) ln W,   df = p (p + 1)/2 - 1

With ``k = 2`` sphericity holds trivially (``eps = 1``, ``W = 1``, ``p_Mauchly = 1``) and ``F``
equals the square of the paired t statistic. Mauchly's test needs ``n >= k`` (otherwise
``Sigma`` is singular and ``W = 0``); it is then ``None`` with a reason.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy import special

#: Relative size below which a sum of squares counts as zero (floating-point noise).
ZERO_SS_RTOL = 1e-12


class StatsError(ValueError):
    """Malformed input to a statistics function (not merely too little data)."""


def f_sf(f: float, df1: float, df2: float) -> float:
    """Upper tail ``P(F_{df1, df2} > f)`` (real-valued df allowed, for the corrected tests)."""
    return float(special.fdtrc(df1, df2, f))


def chi2_sf(x: float, df: float) -> float:
    """Upper tail ``P(chi2_df > x)``."""
    return float(special.chdtrc(df, x))


def _to_float(value: object, where: str) -> float:
    """A number as float; ``None`` and NaN give NaN; anything else non-numeric is an error."""
    if value is None:
        return math.nan
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise StatsError(f"{where}: expected a number or None, got {value!r}")
    out = float(value)
    if math.isinf(out):
        raise StatsError(f"{where}: infinite value")
    return out


def _clean(values: Iterable[object], where: str = "values") -> tuple[np.ndarray, int]:
    """Finite values as an array and the count of missing (None/NaN) entries."""
    arr = np.array([_to_float(v, f"{where}[{i}]") for i, v in enumerate(values)], dtype=float)
    ok = np.isfinite(arr)
    return arr[ok], int((~ok).sum())


# --------------------------------------------------------------------------- descriptive
@dataclass(frozen=True)
class Descriptive:
    """Mean, sample SD (ddof = 1) and standard error of the finite values.

    ``mean`` needs ``n >= 1``; ``sd`` and ``se`` need ``n >= 2`` (else ``None`` and ``reason``).
    ``n_missing`` counts the ``None``/NaN entries that were left out.
    """

    n: int
    n_missing: int
    mean: float | None
    sd: float | None
    se: float | None
    reason: str | None = None

    def to_dict(self) -> dict:
        return asdict(self)


def describe(values: Iterable[float | None]) -> Descriptive:
    """Descriptive statistics of ``values`` (``None``/NaN are missing; see :class:`Descriptive`)."""
    x, missing = _clean(values)
    n = int(x.size)
    if n == 0:
        return Descriptive(0, missing, None, None, None, "no values")
    mean = float(x.mean())
    if n == 1:
        return Descriptive(1, missing, mean, None, None, "SD needs >= 2 values")
    sd = float(np.sqrt(np.sum((x - mean) ** 2) / (n - 1)))
    return Descriptive(n, missing, mean, sd, sd / math.sqrt(n))


# --------------------------------------------------------------------------- one-way ANOVA
@dataclass(frozen=True)
class OneWayAnova:
    """One-way between-groups ANOVA (module docstring gives the equations).

    ``group_sizes`` are the finite counts per group as given (empty groups are listed with 0
    and left out of ``k``); ``n_missing`` is the total of ``None``/NaN entries.
    """

    f: float | None
    df_between: int | None
    df_within: int | None
    p: float | None
    eta_squared: float | None
    ss_between: float | None
    ss_within: float | None
    k: int
    n_total: int
    group_sizes: list[int] = field(default_factory=list)
    n_missing: int = 0
    reason: str | None = None

    def to_dict(self) -> dict:
        return asdict(self)


def one_way_anova(groups: Sequence[Iterable[float | None]]) -> OneWayAnova:
    """One-way ANOVA across ``groups`` (lists of numbers; ``None``/NaN are dropped).

    Groups left empty after dropping are excluded. Fewer than two non-empty groups, no
    within-group degrees of freedom, or zero within-group variance give ``F = p = None`` and a
    ``reason`` (zero within variance makes ``F`` infinite or undefined).
    """
    cleaned = [_clean(g, f"group {j}") for j, g in enumerate(groups)]
    sizes = [int(x.size) for x, _ in cleaned]
    missing = sum(m for _, m in cleaned)
    data = [x for x, _ in cleaned if x.size > 0]
    k = len(data)
    n_total = int(sum(sizes))

    def empty(reason: str, ssb: float | None = None, ssw: float | None = None) -> OneWayAnova:
        return OneWayAnova(None, None, None, None, None, ssb, ssw, k, n_total, sizes, missing,
                           reason)

    if k < 2:
        return empty(f"one-way ANOVA needs >= 2 groups with data (got {k})")
    df_b, df_w = k - 1, n_total - k
    if df_w < 1:
        return empty(f"one-way ANOVA needs more values than groups (N = {n_total}, k = {k})")
    grand = float(np.concatenate(data).mean())
    ssb = float(sum(x.size * (x.mean() - grand) ** 2 for x in data))
    ssw = float(sum(np.sum((x - x.mean()) ** 2) for x in data))
    scale = float(sum(np.sum((x - grand) ** 2) for x in data))
    if ssw <= ZERO_SS_RTOL * max(scale, np.finfo(float).tiny):
        flat = ssb <= ZERO_SS_RTOL * max(scale, np.finfo(float).tiny)
        why = "all values are equal" if flat else "zero within-group variance (F is infinite)"
        return empty(why, ssb=ssb, ssw=ssw)
    f = (ssb / df_b) / (ssw / df_w)
    p = f_sf(f, df_b, df_w)
    return OneWayAnova(float(f), df_b, df_w, p, ssb / (ssb + ssw), ssb, ssw, k, n_total, sizes,
                       missing)


# --------------------------------------------------------------------------- RM ANOVA
@dataclass(frozen=True)
class RMAnova:
    """One-way repeated-measures ANOVA with sphericity diagnostics (equations: module docs).

    ``p`` is uncorrected; ``p_gg`` / ``p_hf`` use the Greenhouse-Geisser / Huynh-Feldt
    epsilons. ``n_subjects`` counts the complete subjects used; ``excluded`` lists the labels
    of subjects dropped for a missing condition (listwise deletion).
    """

    f: float | None
    df1: int | None
    df2: int | None
    p: float | None
    epsilon_gg: float | None
    p_gg: float | None
    epsilon_hf: float | None
    p_hf: float | None
    mauchly_w: float | None
    mauchly_chi2: float | None
    mauchly_df: int | None
    mauchly_p: float | None
    partial_eta_squared: float | None
    ss_conditions: float | None
    ss_subjects: float | None
    ss_error: float | None
    n_subjects: int
    k: int
    n_excluded: int
    excluded: list[str] = field(default_factory=list)
    reason: str | None = None
    mauchly_reason: str | None = None

    def to_dict(self) -> dict:
        return asdict(self)


def orthonormal_contrasts(k: int) -> np.ndarray:
    """A k x (k-1) matrix with orthonormal columns orthogonal to the ones vector (Helmert)."""
    M = np.zeros((k, k - 1))
    for j in range(1, k):
        M[:j, j - 1] = 1.0
        M[j, j - 1] = -float(j)
        M[:, j - 1] /= math.sqrt(j * (j + 1))
    return M


def greenhouse_geisser_epsilon(S: np.ndarray) -> float:
    """``tr(S~)^2 / ((k-1) tr(S~^2))`` with ``S~ = C S C`` double-centred (S: k x k cov)."""
    k = S.shape[0]
    C = np.eye(k) - np.full((k, k), 1.0 / k)
    St = C @ S @ C
    den = (k - 1) * float(np.sum(St * St))  # tr(St St) for symmetric St
    if den <= 0:
        raise StatsError("the condition covariance is zero: epsilon is undefined")
    return float(np.trace(St) ** 2 / den)


def huynh_feldt_epsilon(eps_gg: float, n: int, k: int) -> float:
    """Huynh-Feldt epsilon for one group of ``n`` subjects, capped at 1 (module docstring)."""
    den = (k - 1) * (n - 1 - (k - 1) * eps_gg)
    if den <= 0:
        return 1.0
    return float(min(1.0, (n * (k - 1) * eps_gg - 2) / den))


def _as_matrix(data: object) -> np.ndarray:
    """An n x k float matrix (None -> NaN); a 2-D ndarray may have zero rows."""
    if isinstance(data, np.ndarray) and data.ndim == 2:
        return data.astype(float)
    rows = list(data)  # type: ignore[call-overload]
    if not rows:
        raise StatsError("RM ANOVA needs a subjects x conditions matrix, got no rows")
    widths = {len(r) for r in rows}
    if len(widths) != 1:
        raise StatsError(f"every subject row needs the same number of conditions, got {widths}")
    return np.array([[_to_float(v, f"row {i} col {j}") for j, v in enumerate(r)]
                     for i, r in enumerate(rows)], dtype=float)


def rm_anova(
    data: Sequence[Sequence[float | None]] | np.ndarray,
    subjects: Sequence[str] | None = None,
) -> RMAnova:
    """One-way repeated-measures ANOVA of a subjects x conditions matrix.

    Parameters
    ----------
    data : n x k numbers
        One row per subject, one column per condition; ``None``/NaN are missing. Subjects with
        any missing condition are excluded (listwise) and counted.
    subjects : labels, optional
        Row labels used in ``excluded`` (default: row indices as strings).

    Fewer than 2 complete subjects or 2 conditions, or a zero error sum of squares, give
    ``F = None`` and a ``reason``; nothing raises for lack of data.
    """
    Y_all = _as_matrix(data)
    n_all, k = Y_all.shape
    labels = [str(s) for s in subjects] if subjects is not None else [str(i) for i in range(n_all)]
    if len(labels) != n_all:
        raise StatsError(f"{len(labels)} subject labels for {n_all} rows")
    complete = np.all(np.isfinite(Y_all), axis=1)
    excluded = [lab for lab, ok in zip(labels, complete, strict=True) if not ok]
    Y = Y_all[complete]
    n = int(Y.shape[0])

    def empty(reason: str, ssc: float | None = None, sss: float | None = None,
              sse: float | None = None) -> RMAnova:
        return RMAnova(None, None, None, None, None, None, None, None, None, None, None, None,
                       None, ssc, sss, sse, n, k, len(excluded), excluded, reason)

    if k < 2:
        return empty(f"RM ANOVA needs >= 2 conditions (got {k})")
    if n < 2:
        return empty(f"RM ANOVA needs >= 2 subjects with every condition (got {n})")
    grand = float(Y.mean())
    ss_total = float(np.sum((Y - grand) ** 2))
    ssc = float(n * np.sum((Y.mean(axis=0) - grand) ** 2))
    sss = float(k * np.sum((Y.mean(axis=1) - grand) ** 2))
    sse = max(ss_total - ssc - sss, 0.0)
    df1, df2 = k - 1, (n - 1) * (k - 1)
    tol = ZERO_SS_RTOL * max(ss_total, np.finfo(float).tiny)
    if ss_total <= tol:
        return empty("all values are equal", ssc=ssc, sss=sss, sse=sse)
    if sse <= tol:
        return empty("zero residual variance (subject x condition interaction is exactly zero;"
                     " F is infinite or undefined)", ssc=ssc, sss=sss, sse=sse)
    f = (ssc / df1) / (sse / df2)
    p = f_sf(f, df1, df2)
    S = np.cov(Y, rowvar=False, ddof=1)
    eps_gg = min(1.0, greenhouse_geisser_epsilon(S))  # min(): guard rounding just above 1
    eps_hf = huynh_feldt_epsilon(eps_gg, n, k)
    p_gg = f_sf(f, eps_gg * df1, eps_gg * df2)
    p_hf = f_sf(f, eps_hf * df1, eps_hf * df2)
    w, chi2, mdf, mp, mreason = _mauchly(S, n, k)
    return RMAnova(float(f), df1, df2, p, eps_gg, p_gg, eps_hf, p_hf, w, chi2, mdf, mp,
                   ssc / (ssc + sse), ssc, sss, sse, n, k, len(excluded), excluded,
                   mauchly_reason=mreason)


def _mauchly(
    S: np.ndarray, n: int, k: int
) -> tuple[float | None, float | None, int | None, float | None, str | None]:
    """Mauchly's W, chi-square, df, p and a reason (module docstring)."""
    p = k - 1
    if p == 1:
        return 1.0, 0.0, 0, 1.0, "two conditions: sphericity holds trivially"
    if n < k:
        return None, None, None, None, f"Mauchly's test needs >= {k} complete subjects (got {n})"
    M = orthonormal_contrasts(k)
    Sig = M.T @ S @ M
    tr = float(np.trace(Sig))
    sign, logdet = np.linalg.slogdet(Sig)
    if sign <= 0 or tr <= 0:
        return 0.0, None, None, None, "singular contrast covariance (W = 0)"
    log_w = logdet - p * math.log(tr / p)
    w = math.exp(log_w)
    d = 1.0 - (2 * p * p + p + 2) / (6.0 * p * (n - 1))
    chi2 = -(n - 1) * d * log_w
    df = p * (p + 1) // 2 - 1
    chi2 = max(chi2, 0.0)
    return float(min(w, 1.0)), float(chi2), df, chi2_sf(chi2, df), None


def format_p(p: float | None) -> str:
    """A p-value for text output: ``p = 0.034``, ``p < 0.001`` or ``p = n/a``."""
    if p is None:
        return "p = n/a"
    return "p < 0.001" if p < 0.001 else f"p = {p:.3f}"


__all__ = [
    "Descriptive",
    "OneWayAnova",
    "RMAnova",
    "StatsError",
    "describe",
    "format_p",
    "greenhouse_geisser_epsilon",
    "huynh_feldt_epsilon",
    "one_way_anova",
    "orthonormal_contrasts",
    "rm_anova",
]
