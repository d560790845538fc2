"""Tests for the prediction ellipse (replay.analysis.sway)."""

import itertools
import math

import numpy as np
import pytest
from scipy import stats

from replay.analysis.sway import (
    Ellipse,
    cop_sway_area_cm2,
    ellipse_factor,
    prediction_ellipse,
)

CHI2_95 = 5.991464547107979  # -2 ln 0.05


def rotated_gaussian(
    sd_major: float, sd_minor: float, angle_rad: float, n: int, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Samples of a zero-mean 2-D Gaussian with the given principal SDs and orientation."""
    rotation = np.array(
        [[math.cos(angle_rad), -math.sin(angle_rad)], [math.sin(angle_rad), math.cos(angle_rad)]]
    )
    sigma = rotation @ np.diag([sd_major**2, sd_minor**2]) @ rotation.T
    samples = np.random.default_rng(seed).multivariate_normal([0.0, 0.0], sigma, size=n)
    return samples[:, 0], samples[:, 1], sigma


def test_chi2_factor_is_minus_two_log_alpha() -> None:
    assert ellipse_factor(10) == pytest.approx(-2.0 * math.log(0.05), rel=1e-12)
    assert ellipse_factor(10, coverage=0.5) == pytest.approx(-2.0 * math.log(0.5), rel=1e-12)


def test_area_and_coverage_of_known_gaussian() -> None:
    sigma = np.array([[4.0, 1.5], [1.5, 2.0]])  # non-diagonal covariance
    samples = np.random.default_rng(42).multivariate_normal([1.0, -2.0], sigma, size=200_000)
    x, y = samples[:, 0], samples[:, 1]

    ellipse = prediction_ellipse(x, y)

    expected_area = math.pi * CHI2_95 * math.sqrt(np.linalg.det(sigma))
    assert ellipse.area == pytest.approx(expected_area, rel=0.02)
    assert ellipse.center_x == pytest.approx(1.0, abs=0.02)
    assert ellipse.center_y == pytest.approx(-2.0, abs=0.02)
    inside_fraction = float(np.mean(ellipse.contains(x, y)))
    assert inside_fraction == pytest.approx(0.95, abs=0.003)


def test_area_equals_pi_times_semi_axes() -> None:
    x, y, _ = rotated_gaussian(2.0, 0.5, 0.3, 1000)
    ellipse = prediction_ellipse(x, y)
    assert ellipse.area == pytest.approx(math.pi * ellipse.semi_major * ellipse.semi_minor)
    covariance = np.cov(x, y, ddof=1)
    direct = math.pi * CHI2_95 * math.sqrt(np.linalg.det(covariance))
    assert ellipse.area == pytest.approx(direct, rel=1e-10)


@pytest.mark.parametrize("angle_deg", [30.0, -50.0, 75.0, 120.0])
def test_angle_of_rotated_gaussian_is_recovered(angle_deg: float) -> None:
    true_angle = math.radians(angle_deg)
    x, y, _ = rotated_gaussian(3.0, 1.0, true_angle, 50_000, seed=7)

    ellipse = prediction_ellipse(x, y)

    expected = math.atan(math.tan(true_angle))  # folded into (-pi/2, pi/2)
    assert -math.pi / 2 < ellipse.angle_rad <= math.pi / 2
    assert ellipse.angle_rad == pytest.approx(expected, abs=0.01)
    assert ellipse.semi_major == pytest.approx(math.sqrt(CHI2_95) * 3.0, rel=0.02)
    assert ellipse.semi_minor == pytest.approx(math.sqrt(CHI2_95) * 1.0, rel=0.02)


def test_vertical_major_axis_gives_plus_half_pi() -> None:
    y = np.linspace(-1.0, 1.0, 101)
    ellipse = prediction_ellipse(np.zeros_like(y), y)
    assert ellipse.angle_rad == pytest.approx(math.pi / 2)


def test_f_factor_matches_duarte_values() -> None:
    assert ellipse_factor(3000, method="f") == pytest.approx(6.0015, abs=1e-3)
    assert ellipse_factor(300, method="f") == pytest.approx(6.093, abs=1e-3)
    assert ellipse_factor(6000, method="f") == pytest.approx(5.9965, abs=1e-3)


def test_f_factor_decreases_towards_chi2() -> None:
    sizes = [10, 100, 1000, 10_000, 1_000_000]
    factors = [ellipse_factor(n, method="f") for n in sizes]
    assert all(a > b for a, b in itertools.pairwise(factors))
    assert all(f > CHI2_95 for f in factors)
    assert factors[-1] == pytest.approx(CHI2_95, rel=1e-5)
    assert ellipse_factor(10**7, method="f", coverage=0.9) == pytest.approx(
        stats.chi2.ppf(0.9, 2), rel=1e-6
    )


def test_f_method_area_uses_f_factor() -> None:
    x, y, _ = rotated_gaussian(2.0, 1.0, 0.4, 300, seed=3)
    chi2_ellipse = prediction_ellipse(x, y)
    f_ellipse = prediction_ellipse(x, y, method="f")
    assert f_ellipse.method == "f"
    assert f_ellipse.n == 300
    ratio = f_ellipse.area / chi2_ellipse.area
    assert ratio == pytest.approx(ellipse_factor(300, method="f") / CHI2_95, rel=1e-12)
    assert f_ellipse.angle_rad == pytest.approx(chi2_ellipse.angle_rad)


def test_cm2_conversion() -> None:
    x_cm, y_cm, _ = rotated_gaussian(1.5, 0.8, 0.2, 3000, seed=11)
    area_cm2_direct = prediction_ellipse(x_cm, y_cm).area
    assert cop_sway_area_cm2(x_cm / 100.0, y_cm / 100.0) == pytest.approx(area_cm2_direct)
    # 1 cm SD isotropic in metres: pi * chi2 * (1 cm)^2
    rng = np.random.default_rng(5)
    x_m, y_m = rng.normal(0.0, 0.01, 200_000), rng.normal(0.0, 0.01, 200_000)
    assert cop_sway_area_cm2(x_m, y_m) == pytest.approx(math.pi * CHI2_95, rel=0.02)


def test_degenerate_data_gives_zero_area() -> None:
    constant = prediction_ellipse(np.full(10, 2.0), np.full(10, -1.0))
    assert constant.area == 0.0
    assert constant.semi_major == 0.0
    assert constant.angle_rad == 0.0
    t = np.linspace(0.0, 1.0, 50)
    collinear = prediction_ellipse(t, 2.0 * t)
    assert collinear.area == pytest.approx(0.0, abs=1e-12)
    assert collinear.semi_major > 0.0
    assert collinear.angle_rad == pytest.approx(math.atan(2.0))


def test_ellipse_is_frozen() -> None:
    ellipse = prediction_ellipse([0.0, 1.0, 0.0], [0.0, 0.0, 1.0])
    assert isinstance(ellipse, Ellipse)
    with pytest.raises(AttributeError):
        ellipse.area = 1.0  # type: ignore[misc]


@pytest.mark.parametrize(
    ("x", "y", "message"),
    [
        ([0.0, 1.0], [0.0, 1.0], "at least 3"),
        ([0.0, 1.0, 2.0], [0.0, 1.0], "same length"),
        ([0.0, np.nan, 2.0], [0.0, 1.0, 2.0], "non-finite"),
        ([0.0, 1.0, 2.0], [0.0, np.inf, 2.0], "non-finite"),
        ([[0.0, 1.0, 2.0]], [[0.0, 1.0, 2.0]], "1-D"),
    ],
)
def test_bad_input_raises(x: list, y: list, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        prediction_ellipse(x, y)


def test_bad_options_raise() -> None:
    x, y = [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]
    with pytest.raises(ValueError, match="method"):
        prediction_ellipse(x, y, method="normal")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="coverage"):
        prediction_ellipse(x, y, coverage=1.0)
    with pytest.raises(ValueError, match="n >= 3"):
        ellipse_factor(2, method="f")
