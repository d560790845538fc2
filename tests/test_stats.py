"""Study statistics: descriptives, one-way ANOVA and repeated-measures ANOVA."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats as sps

from replay.stats import (
    StatsError,
    describe,
    greenhouse_geisser_epsilon,
    huynh_feldt_epsilon,
    one_way_anova,
    orthonormal_contrasts,
    rm_anova,
)


# --------------------------------------------------------------------------- descriptive
def test_describe_by_hand_with_missing_values():
    d = describe([1.0, 2.0, None, 3.0, float("nan"), 4.0])
    assert (d.n, d.n_missing) == (4, 2)
    assert d.mean == pytest.approx(2.5)
    # sum of squared deviations = 2.25 + 0.25 + 0.25 + 2.25 = 5, SD = sqrt(5/3)
    assert d.sd == pytest.approx(math.sqrt(5 / 3))
    assert d.se == pytest.approx(math.sqrt(5 / 3) / 2)


def test_describe_small_samples_give_reasons():
    one = describe([7.0, None])
    assert one.mean == 7.0 and one.sd is None and one.se is None and one.reason
    none = describe([None, None])
    assert none.n == 0 and none.n_missing == 2 and none.mean is None and none.reason


def test_describe_rejects_non_numbers():
    with pytest.raises(StatsError, match="expected a number"):
        describe([1.0, "x"])  # type: ignore[list-item]


# --------------------------------------------------------------------------- one-way ANOVA
def test_one_way_by_hand():
    groups = [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0, 7.0]]
    # means 2 and 5.5, grand mean 28/7 = 4
    ssb = 3 * (2 - 4) ** 2 + 4 * (5.5 - 4) ** 2  # 12 + 9 = 21
    ssw = (1 + 0 + 1) + (2.25 + 0.25 + 0.25 + 2.25)  # 2 + 5 = 7
    res = one_way_anova(groups)
    assert (res.df_between, res.df_within) == (1, 5)
    assert res.ss_between == pytest.approx(ssb)
    assert res.ss_within == pytest.approx(ssw)
    assert res.f == pytest.approx((ssb / 1) / (ssw / 5))
    assert res.eta_squared == pytest.approx(21 / 28)
    assert res.p == pytest.approx(sps.f.sf(15.0, 1, 5))


@pytest.mark.parametrize("seed", range(5))
def test_one_way_matches_scipy_on_unequal_groups(seed):
    rng = np.random.default_rng(seed)
    groups = [rng.normal(j * 0.4, 1.0, size=n) for j, n in enumerate([3, 8, 5, 11])]
    ref = sps.f_oneway(*groups)
    res = one_way_anova([list(g) for g in groups])
    assert res.f == pytest.approx(ref.statistic, rel=1e-12)
    assert res.p == pytest.approx(ref.pvalue, rel=1e-10)
    assert res.group_sizes == [3, 8, 5, 11]


def test_one_way_missing_values_and_empty_groups():
    res = one_way_anova([[1.0, None, 2.0], [], [3.0, 5.0, float("nan")]])
    ref = sps.f_oneway([1.0, 2.0], [3.0, 5.0])
    assert res.k == 2 and res.n_missing == 2 and res.group_sizes == [2, 0, 2]
    assert res.f == pytest.approx(ref.statistic)


def test_one_way_degenerate_inputs_have_reasons():
    assert one_way_anova([[1.0, 2.0]]).reason.startswith("one-way ANOVA needs >= 2 groups")
    assert one_way_anova([[1.0], [2.0]]).reason.startswith("one-way ANOVA needs more values")
    flat = one_way_anova([[2.0, 2.0], [2.0, 2.0]])
    assert flat.f is None and flat.p is None and flat.reason == "all values are equal"
    step = one_way_anova([[1.0, 1.0], [3.0, 3.0]])
    assert step.f is None and "zero within-group variance" in step.reason


# --------------------------------------------------------------------------- RM ANOVA
HAND = [  # 5 subjects x 3 conditions
    [3.0, 5.0, 7.0],
    [2.0, 4.0, 9.0],
    [4.0, 4.0, 8.0],
    [5.0, 7.0, 6.0],
    [1.0, 5.0, 10.0],
]


def test_rm_anova_by_hand():
    Y = HAND
    n, k = len(Y), len(Y[0])
    grand = sum(map(sum, Y)) / (n * k)
    col = [sum(Y[i][j] for i in range(n)) / n for j in range(k)]
    row = [sum(r) / k for r in Y]
    ss_total = sum((Y[i][j] - grand) ** 2 for i in range(n) for j in range(k))
    ss_cond = n * sum((c - grand) ** 2 for c in col)
    ss_subj = k * sum((r - grand) ** 2 for r in row)
    ss_err = sum((Y[i][j] - row[i] - col[j] + grand) ** 2 for i in range(n) for j in range(k))
    assert ss_err == pytest.approx(ss_total - ss_cond - ss_subj)
    f = (ss_cond / (k - 1)) / (ss_err / ((n - 1) * (k - 1)))
    res = rm_anova(Y)
    assert (res.df1, res.df2) == (2, 8)
    assert res.ss_conditions == pytest.approx(ss_cond)
    assert res.ss_subjects == pytest.approx(ss_subj)
    assert res.ss_error == pytest.approx(ss_err)
    assert res.f == pytest.approx(f)
    assert res.p == pytest.approx(sps.f.sf(f, 2, 8))
    assert res.partial_eta_squared == pytest.approx(ss_cond / (ss_cond + ss_err))
    # GG epsilon through a different orthonormal contrast basis (QR of a random matrix)
    S = np.cov(np.array(Y), rowvar=False)
    basis = np.column_stack([np.ones(k), np.random.default_rng(0).normal(size=(k, k - 1))])
    q, _ = np.linalg.qr(basis)
    M = q[:, 1:]
    sig = M.T @ S @ M
    eps = np.trace(sig) ** 2 / ((k - 1) * np.trace(sig @ sig))
    assert res.epsilon_gg == pytest.approx(min(eps, 1.0))
    assert res.p_gg == pytest.approx(sps.f.sf(f, eps * 2, eps * 8))
    hf = min(1.0, (n * (k - 1) * eps - 2) / ((k - 1) * (n - 1 - (k - 1) * eps)))
    assert res.epsilon_hf == pytest.approx(hf)
    # Mauchly's W from the eigenvalues of the contrast covariance (basis-independent)
    lam = np.linalg.eigvalsh(sig)
    w = np.prod(lam) / np.mean(lam) ** (k - 1)
    assert res.mauchly_w == pytest.approx(w)
    d = 1 - (2 * 4 + 2 + 2) / (6 * 2 * (n - 1))
    chi2 = -(n - 1) * d * math.log(w)
    assert res.mauchly_chi2 == pytest.approx(chi2)
    assert res.mauchly_df == 2
    assert res.mauchly_p == pytest.approx(sps.chi2.sf(chi2, 2))


def _compound_symmetric_data(n: int, k: int, a: float, b: float, seed: int) -> np.ndarray:
    """Data whose sample covariance is exactly a I + b J (plus condition means)."""
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(np.column_stack([np.ones(n), rng.normal(size=(n, k + 1))]))
    E = q[:, 1:k + 1] * math.sqrt(a * (n - 1))  # centred, orthogonal columns: cov = a I
    u = q[:, k + 1] * math.sqrt(b * (n - 1))  # centred, orthogonal to E: var = b
    return E + u[:, None] + np.arange(k) * 0.3


def test_sphericity_gives_epsilon_one():
    Y = _compound_symmetric_data(9, 4, a=2.0, b=5.0, seed=1)
    np.testing.assert_allclose(np.cov(Y, rowvar=False), 2.0 * np.eye(4) + 5.0, atol=1e-12)
    res = rm_anova(Y)
    assert res.epsilon_gg == pytest.approx(1.0, abs=1e-12)
    assert res.epsilon_hf == 1.0
    assert res.p_gg == pytest.approx(res.p, rel=1e-9)
    assert res.mauchly_w == pytest.approx(1.0, abs=1e-12)
    assert res.mauchly_p == pytest.approx(1.0, abs=1e-9)


def test_epsilon_reaches_its_lower_bound_for_rank_one_contrast_covariance():
    k = 5
    rng = np.random.default_rng(2)
    v = orthonormal_contrasts(k)[:, 2]
    Y = rng.normal(size=(8, 1)) * v + rng.normal(size=(8, 1)) * 3.0  # subject shifts only add J
    S = np.cov(Y, rowvar=False)
    assert greenhouse_geisser_epsilon(S) == pytest.approx(1 / (k - 1))


@pytest.mark.parametrize(("n", "k"), [(3, 3), (6, 4), (12, 8), (4, 8), (20, 5)])
def test_epsilon_bounds(n, k):
    rng = np.random.default_rng(100 * n + k)
    for _ in range(20):
        scale = rng.uniform(0.1, 5.0, size=k)
        Y = rng.normal(size=(n, k)) * scale + rng.normal(size=(n, 1))
        res = rm_anova(Y)
        assert 1 / (k - 1) - 1e-12 <= res.epsilon_gg <= 1.0
        assert 1 / (k - 1) - 1e-12 <= res.epsilon_hf <= 1.0


def test_orthonormal_contrasts():
    M = orthonormal_contrasts(6)
    np.testing.assert_allclose(M.T @ M, np.eye(5), atol=1e-14)
    np.testing.assert_allclose(M.T @ np.ones(6), 0.0, atol=1e-14)


def test_two_conditions_equal_paired_t_squared():
    rng = np.random.default_rng(3)
    x = rng.normal(size=9)
    y = x + rng.normal(0.5, 1.0, size=9)
    res = rm_anova(np.column_stack([x, y]))
    t = sps.ttest_rel(x, y)
    assert res.f == pytest.approx(t.statistic**2)
    assert res.p == pytest.approx(t.pvalue)
    assert res.epsilon_gg == pytest.approx(1.0) and res.epsilon_hf == 1.0
    assert res.mauchly_w == 1.0 and res.mauchly_p == 1.0 and res.mauchly_df == 0


def test_listwise_exclusion_is_counted():
    data = [*HAND, [1.0, None, 3.0], [float("nan"), 2.0, 2.0]]
    labels = ["S1", "S2", "S3", "S4", "S5", "S6", "S7"]
    res = rm_anova(data, labels)
    ref = rm_anova(HAND)
    assert res.n_subjects == 5 and res.n_excluded == 2 and res.excluded == ["S6", "S7"]
    assert res.f == pytest.approx(ref.f) and res.p_gg == pytest.approx(ref.p_gg)


def test_rm_degenerate_inputs_have_reasons():
    one = rm_anova([[1.0, 2.0, 3.0], [1.0, None, 2.0]])
    assert one.f is None and one.p is None
    assert one.reason == "RM ANOVA needs >= 2 subjects with every condition (got 1)"
    assert rm_anova([[1.0], [2.0]]).reason.startswith("RM ANOVA needs >= 2 conditions")
    additive = rm_anova([[1.0, 2.0, 4.0], [3.0, 4.0, 6.0], [0.0, 1.0, 3.0]])
    assert additive.f is None and "zero residual variance" in additive.reason
    # column means 4/3, 7/3, 13/3 around 8/3: SS = 3 (16 + 1 + 25) / 9 = 14
    assert additive.ss_conditions == pytest.approx(14.0)
    flat = rm_anova([[2.0, 2.0], [2.0, 2.0]])
    assert flat.f is None and flat.reason == "all values are equal"


def test_mauchly_needs_enough_subjects():
    rng = np.random.default_rng(4)
    res = rm_anova(rng.normal(size=(3, 5)))
    assert res.f is not None and res.epsilon_gg is not None
    assert res.mauchly_w is None and "needs >= 5" in res.mauchly_reason


def test_rm_bad_shapes_raise():
    with pytest.raises(StatsError, match="same number of conditions"):
        rm_anova([[1.0, 2.0], [1.0]])
    with pytest.raises(StatsError, match="no rows"):
        rm_anova([])
    with pytest.raises(StatsError, match="labels"):
        rm_anova(HAND, ["a"])


def test_huynh_feldt_edge():
    assert huynh_feldt_epsilon(0.9, 2, 4) == 1.0  # denominator <= 0: the limit, capped


def test_results_are_json_ready():
    import json

    json.dumps(rm_anova(HAND).to_dict())
    json.dumps(one_way_anova(HAND).to_dict())
    json.dumps(describe([1.0, 2.0]).to_dict())
