"""IP height frequency curves and their descriptors (crossover frequency, HFA slope).

An :class:`IPCurve` holds ``zIP / zCOM`` against band-centre frequency, from data or a model.

Crossover frequency (CF)
    The first *downward* crossing of ratio 1, linearly interpolated between the two bracketing
    band centres. ``None`` with a reason when the curve never crosses (e.g. kneeling curves,
    whose IP usually stays above the COM: use the 'virtual' normalisation).

High-frequency-asymptote slope (HFA, ``k_HFA``)
    Definition chosen here (the paper says only "determined with an exponential fit"):
    fit ``r(f) = a exp(-b f) + c`` (least squares, ``b > 0``) to the whole curve, then take the
    mean slope of the *fitted* curve over the high-frequency region ``[f_hfa, f_max]``::

        k_HFA = (r_fit(f_max) - r_fit(f_hfa)) / (f_max - f_hfa),   f_hfa = 4 Hz by default.

    Why: the exponential fit follows the paper's wording and smooths band-to-band spikes; the
    instantaneous slope ``-a b exp(-b f_max)`` of the fit is ~0 by construction (an asymptote
    is flat), so the paper's non-zero |k_HFA| of 0.01-0.12 must describe the approach to the
    asymptote over a frequency range. The asymptote value ``c`` is reported as well.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy import optimize

PAPER_BAND_WIDTH_HZ = 0.2
PAPER_FMIN_HZ = 0.5
PAPER_FMAX_HZ = 7.9
HFA_FMIN_HZ = 4.0


def band_centres(
    fmin: float = PAPER_FMIN_HZ, fmax: float = PAPER_FMAX_HZ, width: float = PAPER_BAND_WIDTH_HZ
) -> np.ndarray:
    """Band centres from ``fmin`` to ``fmax`` inclusive in steps of ``width`` [Hz].

    The paper's defaults give 38 bands of 0.2 Hz centred 0.5-7.9 Hz.
    """
    if width <= 0 or fmin <= 0 or fmax < fmin:
        raise ValueError(f"bad band layout: fmin={fmin}, fmax={fmax}, width={width}")
    count = int(np.floor((fmax - fmin) / width + 1e-9)) + 1
    return np.round(fmin + width * np.arange(count), 10)


@dataclass(frozen=True)
class Crossover:
    """Crossover frequency [Hz] or ``None`` with the reason."""

    frequency_hz: float | None
    reason: str | None = None


@dataclass(frozen=True)
class HFASlope:
    """High-frequency-asymptote slope of an exponential fit (see module docstring)."""

    slope: float | None
    asymptote: float | None = None
    amplitude: float | None = None
    rate: float | None = None
    fit_rmse: float | None = None
    f_hfa_hz: float = HFA_FMIN_HZ
    reason: str | None = None


@dataclass(frozen=True)
class IPCurve:
    """``zIP / zCOM`` per band-centre frequency."""

    frequency_hz: np.ndarray
    ip_ratio: np.ndarray
    com_height_m: float | None = None
    meta: dict = field(default_factory=dict, compare=False)

    def crossover(self) -> Crossover:
        return crossover_frequency(self.frequency_hz, self.ip_ratio)

    def hfa(self, f_hfa_hz: float = HFA_FMIN_HZ) -> HFASlope:
        return hfa_slope(self.frequency_hz, self.ip_ratio, f_hfa_hz=f_hfa_hz)

    def to_dict(self) -> dict:
        """JSON-ready summary with the descriptors (keys of the CLI's JSON output)."""
        cf = self.crossover()
        hfa = self.hfa()
        out = {
            "frequency_hz": [float(v) for v in self.frequency_hz],
            "ip_ratio": [None if not np.isfinite(v) else float(v) for v in self.ip_ratio],
            "crossover_hz": cf.frequency_hz,
            "hfa_slope": hfa.slope,
            "hfa_asymptote": hfa.asymptote,
        }
        if cf.reason:
            out["crossover_reason"] = cf.reason
        if hfa.reason:
            out["hfa_reason"] = hfa.reason
        if self.com_height_m is not None:
            out["com_height_m"] = float(self.com_height_m)
        return out


def crossover_frequency(frequency_hz: np.ndarray, ratio: np.ndarray) -> Crossover:
    """First downward crossing of ratio 1, linearly interpolated (NaN bands are skipped)."""
    f = np.asarray(frequency_hz, dtype=float)
    r = np.asarray(ratio, dtype=float)
    ok = np.isfinite(r)
    f, r = f[ok], r[ok]
    if r.size < 2:
        return Crossover(None, "fewer than two finite bands")
    above = r >= 1.0
    idx = np.flatnonzero(above[:-1] & ~above[1:])
    if idx.size == 0:
        if not above.any():
            return Crossover(None, "the IP stays below the COM at every band (ratio < 1)")
        if above.all():
            return Crossover(None, "the IP stays above the COM at every band (ratio >= 1)")
        return Crossover(None, "the ratio only rises through 1 (no downward crossing)")
    i = int(idx[0])
    f_cross = f[i] + (r[i] - 1.0) * (f[i + 1] - f[i]) / (r[i] - r[i + 1])
    return Crossover(float(f_cross))


def _exponential(f: np.ndarray, a: float, b: float, c: float) -> np.ndarray:
    return a * np.exp(-b * f) + c


def hfa_slope(
    frequency_hz: np.ndarray, ratio: np.ndarray, *, f_hfa_hz: float = HFA_FMIN_HZ
) -> HFASlope:
    """HFA slope from an exponential fit (definition in the module docstring)."""
    f = np.asarray(frequency_hz, dtype=float)
    r = np.asarray(ratio, dtype=float)
    ok = np.isfinite(r)
    f, r = f[ok], r[ok]
    if f.size < 4:
        return HFASlope(None, f_hfa_hz=f_hfa_hz, reason="fewer than four finite bands")
    f_max = float(f.max())
    if f_max <= f_hfa_hz:
        return HFASlope(
            None, f_hfa_hz=f_hfa_hz, reason=f"no band above {f_hfa_hz} Hz for the asymptote"
        )
    c0 = float(np.min(r[-max(3, r.size // 5):]))
    a0 = float(max(r[0] - c0, 1e-3))
    half = r[0] - a0 / 2
    b0 = float(np.log(2) / max(f[np.argmin(np.abs(r - half))] - f[0], 0.1))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optimize.OptimizeWarning)
            params, _ = optimize.curve_fit(
                _exponential,
                f,
                r,
                p0=(a0 * np.exp(b0 * f[0]), b0, c0),
                bounds=([-np.inf, 1e-6, -np.inf], [np.inf, 50.0, np.inf]),
                maxfev=5000,
            )
    except (RuntimeError, ValueError) as exc:
        return HFASlope(None, f_hfa_hz=f_hfa_hz, reason=f"exponential fit failed: {exc}")
    a, b, c = (float(v) for v in params)
    fitted = _exponential(np.array([f_hfa_hz, f_max]), a, b, c)
    rmse = float(np.sqrt(np.mean((_exponential(f, a, b, c) - r) ** 2)))
    slope = float((fitted[1] - fitted[0]) / (f_max - f_hfa_hz))
    return HFASlope(slope, asymptote=c, amplitude=a, rate=b, fit_rmse=rmse, f_hfa_hz=f_hfa_hz)
