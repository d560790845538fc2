r"""Prediction ellipse of 2-D sway data (COP in metres, chest acceleration in m/s², ...).

The ellipse is the region expected to contain a fraction ``coverage`` of *new observations*
drawn from the same bivariate distribution (a prediction ellipse, Schubert & Kirchner 2014),
not the much smaller confidence ellipse of the mean.

With the sample covariance :math:`\hat\Sigma` (``np.cov(x, y)``, ddof = 1) and its eigenvalues
:math:`\lambda_1 \ge \lambda_2`, the ellipse is

.. math::

    A = \pi \, k \, \sqrt{\lambda_1 \lambda_2} = \pi \, k \, \sqrt{\det \hat\Sigma},
    \qquad a_i = \sqrt{k \, \lambda_i},

where ``k`` is the squared Mahalanobis radius of the ellipse boundary:

* ``method="chi2"`` (default, large-n form): :math:`k = \chi^2_{p}(2) = -2 \ln(1 - p)`,
  5.9915 for p = 0.95.
* ``method="f"`` (finite-sample form, Duarte 2015):
  :math:`k = F_{p}(2, n-2) \cdot 2 (n-1)(n+1) / (n (n-2))`, 6.0015 for n = 3000.

COP samples are strongly autocorrelated, so ``n`` in the F form is not an effective sample size;
the area is a descriptive statistic. Use the same duration and sampling rate in every condition.
"""

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
from scipy import stats

EllipseMethod = Literal["chi2", "f"]

_METHODS: tuple[str, ...] = ("chi2", "f")
_SQUARE_METRES_TO_SQUARE_CM = 1.0e4


@dataclass(frozen=True)
class Ellipse:
    r"""A prediction ellipse in the plane of the input data.

    Attributes
    ----------
    area : float
        Ellipse area :math:`\pi a b`, in the input unit squared (m² for COP in metres).
    semi_major : float
        Semi-major axis length ``a`` (input unit).
    semi_minor : float
        Semi-minor axis length ``b`` (input unit); 0 for degenerate (collinear or constant) data.
    angle_rad : float
        Angle of the major axis measured from the +x axis towards +y, in (-π/2, π/2] rad.
        0 when the direction is undefined (isotropic or constant data).
    center_x, center_y : float
        Sample means of ``x`` and ``y`` (input unit).
    n : int
        Number of samples used.
    method : str
        ``"chi2"`` or ``"f"`` (see :func:`ellipse_factor`).
    coverage : float
        Fraction of new observations the ellipse is meant to contain (e.g. 0.95).
    """

    area: float
    semi_major: float
    semi_minor: float
    angle_rad: float
    center_x: float
    center_y: float
    n: int
    method: str
    coverage: float

    def contains(self, x: npt.ArrayLike, y: npt.ArrayLike) -> np.ndarray:
        r"""Return a boolean mask of the points lying inside or on the ellipse.

        A point is inside when :math:`(u/a)^2 + (v/b)^2 \le 1`, where (u, v) are its offsets
        from the centre expressed along the major and minor axes. For a zero-length axis only
        points with a zero offset along that axis count as inside.

        Parameters
        ----------
        x, y : array_like
            Point coordinates, in the input unit of the ellipse; broadcast together.

        Returns
        -------
        numpy.ndarray of bool
            True where the point is inside the ellipse.
        """
        dx = np.asarray(x, dtype=float) - self.center_x
        dy = np.asarray(y, dtype=float) - self.center_y
        cos_a, sin_a = math.cos(self.angle_rad), math.sin(self.angle_rad)
        along_major = cos_a * dx + sin_a * dy
        along_minor = -sin_a * dx + cos_a * dy
        radius_sq = _normalised_square(along_major, self.semi_major) + _normalised_square(
            along_minor, self.semi_minor
        )
        return radius_sq <= 1.0


def _normalised_square(offset: np.ndarray, semi_axis: float) -> np.ndarray:
    """(offset / semi_axis)², with 0/0 → 0 and nonzero/0 → inf."""
    if semi_axis > 0.0:
        return (offset / semi_axis) ** 2
    return np.where(offset == 0.0, 0.0, np.inf)


def ellipse_factor(n: int, *, coverage: float = 0.95, method: EllipseMethod = "chi2") -> float:
    r"""Squared Mahalanobis radius ``k`` of the prediction-ellipse boundary.

    Parameters
    ----------
    n : int
        Number of samples (only used by the ``"f"`` form; must be ≥ 3).
    coverage : float, optional
        Target fraction p of new observations inside the ellipse, 0 < p < 1. Default 0.95.
    method : {"chi2", "f"}, optional
        ``"chi2"``: :math:`k = \chi^2_p(2) = -2 \ln(1-p)` (exact as n → ∞).
        ``"f"``: :math:`k = F_p(2, n-2) \cdot 2(n-1)(n+1) / (n(n-2))` (Duarte 2015).

    Returns
    -------
    float
        The dimensionless factor k; area = π k √det(Σ̂), semi-axes √(k λᵢ).

    Raises
    ------
    ValueError
        If ``coverage`` is not in (0, 1), ``method`` is unknown, or ``n < 3`` for ``"f"``.
    """
    _check_coverage(coverage)
    _check_method(method)
    if method == "chi2":
        return float(stats.chi2.ppf(coverage, 2))
    if n < 3:
        raise ValueError(f"the 'f' ellipse form needs n >= 3 samples, got n={n}")
    f_quantile = float(stats.f.ppf(coverage, 2, n - 2))
    return f_quantile * 2.0 * (n - 1) * (n + 1) / (n * (n - 2))


def prediction_ellipse(
    x: npt.ArrayLike,
    y: npt.ArrayLike,
    *,
    coverage: float = 0.95,
    method: EllipseMethod = "chi2",
) -> Ellipse:
    r"""Prediction ellipse of paired samples ``(x, y)``.

    Area :math:`A = \pi k \sqrt{\det \hat\Sigma}` with :math:`\hat\Sigma` =
    ``np.cov(x, y, ddof=1)``; semi-axes :math:`\sqrt{k \lambda_i}` from the eigenvalues of
    :math:`\hat\Sigma`; orientation from the eigenvector of the largest eigenvalue. ``k`` is
    given by :func:`ellipse_factor`. The data are centred by the covariance itself, so no manual
    mean removal is needed.

    Parameters
    ----------
    x, y : array_like
        1-D samples of equal length (at least 3), in the same unit (e.g. m for COP, m/s² for
        acceleration). Must be finite.
    coverage : float, optional
        Target fraction of new observations inside the ellipse, 0 < coverage < 1. Default 0.95.
    method : {"chi2", "f"}, optional
        Large-sample χ² form (default) or finite-sample F form; see :func:`ellipse_factor`.

    Returns
    -------
    Ellipse
        Area in the input unit squared, semi-axes in the input unit, angle in rad.
        Constant or collinear data give a degenerate ellipse with area 0 (not an error).

    Raises
    ------
    ValueError
        Fewer than 3 samples, mismatched or non-1-D inputs, NaN/inf values, a ``coverage``
        outside (0, 1) or an unknown ``method``.
    """
    x_arr, y_arr = _validated_pair(x, y)
    n = x_arr.size
    factor = ellipse_factor(n, coverage=coverage, method=method)
    covariance = np.cov(x_arr, y_arr, ddof=1)
    eigenvalues, eigenvectors = np.linalg.eigh(covariance)
    lambda_minor, lambda_major = np.clip(eigenvalues, 0.0, None)
    semi_major = math.sqrt(factor * lambda_major)
    semi_minor = math.sqrt(factor * lambda_minor)
    return Ellipse(
        area=math.pi * semi_major * semi_minor,
        semi_major=semi_major,
        semi_minor=semi_minor,
        angle_rad=_major_axis_angle(eigenvectors[:, 1], lambda_major, lambda_minor),
        center_x=float(np.mean(x_arr)),
        center_y=float(np.mean(y_arr)),
        n=n,
        method=method,
        coverage=coverage,
    )


def cop_sway_area_cm2(
    x_m: npt.ArrayLike,
    y_m: npt.ArrayLike,
    *,
    coverage: float = 0.95,
    method: EllipseMethod = "chi2",
) -> float:
    r"""COP prediction-ellipse area in cm² from COP coordinates in metres.

    :math:`A_{cm^2} = 10^4 \cdot A_{m^2}`, with :math:`A_{m^2}` from :func:`prediction_ellipse`.

    Parameters
    ----------
    x_m, y_m : array_like
        COP coordinates (e.g. M-L and A-P), in m.
    coverage, method
        As in :func:`prediction_ellipse`.

    Returns
    -------
    float
        Sway area in cm².
    """
    ellipse = prediction_ellipse(x_m, y_m, coverage=coverage, method=method)
    return ellipse.area * _SQUARE_METRES_TO_SQUARE_CM


def _major_axis_angle(major_vector: np.ndarray, lambda_major: float, lambda_minor: float) -> float:
    """Angle of the major-axis eigenvector, folded into (-π/2, π/2]; 0 if undefined."""
    if lambda_major <= 0.0 or math.isclose(lambda_major, lambda_minor, rel_tol=1e-12):
        return 0.0
    angle = math.atan2(float(major_vector[1]), float(major_vector[0]))
    if angle <= -math.pi / 2:
        angle += math.pi
    elif angle > math.pi / 2:
        angle -= math.pi
    return angle


def _validated_pair(x: npt.ArrayLike, y: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    x_arr = np.asarray(x, dtype=float)
    y_arr = np.asarray(y, dtype=float)
    if x_arr.ndim != 1 or y_arr.ndim != 1:
        raise ValueError(f"x and y must be 1-D, got shapes {x_arr.shape} and {y_arr.shape}")
    if x_arr.size != y_arr.size:
        raise ValueError(f"x and y must have the same length, got {x_arr.size} and {y_arr.size}")
    if x_arr.size < 3:
        raise ValueError(f"need at least 3 samples for a prediction ellipse, got {x_arr.size}")
    for name, values in (("x", x_arr), ("y", y_arr)):
        if not np.all(np.isfinite(values)):
            bad = int(np.flatnonzero(~np.isfinite(values))[0])
            raise ValueError(f"{name} contains non-finite values (first at index {bad})")
    return x_arr, y_arr


def _check_coverage(coverage: float) -> None:
    if not 0.0 < coverage < 1.0:
        raise ValueError(f"coverage must be in (0, 1), got {coverage}")


def _check_method(method: str) -> None:
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
