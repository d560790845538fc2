r"""Power spectral density of COP (or any sway) signals by Welch's method, and its descriptors.

Defaults are chosen for a 60 s trial sampled at 100 Hz: 20 s Hann segments (2000 samples,
frequency resolution :math:`\Delta f = f_s / N_{seg}` = 0.05 Hz), 50 % overlap (five segments),
linear detrending of each segment and one-sided density scaling, so the PSD is in
(input unit)²/Hz and :math:`\int_0^{f_s/2} P(f)\,df` ≈ the variance of the signal.
SciPy's own default (256 samples, 0.39 Hz at 100 Hz) is far too coarse for sway, whose power is
mostly below 1 Hz. Report these settings with any result: the median frequency is known to move by
large amounts with segment count, duration, sampling rate and detrending (Vieira et al. 2009).
"""

from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
from scipy import integrate, signal

DetrendOption = Literal["linear", "constant", False]

#: Band edges (Hz) of the low / medium / high band powers reported by :func:`spectral_descriptors`.
BAND_EDGES_HZ: tuple[float, float] = (0.5, 2.0)


@dataclass(frozen=True)
class Spectrum:
    """One-sided Welch power spectral density and the settings that produced it.

    Attributes
    ----------
    frequency_hz : numpy.ndarray
        Frequencies (Hz), increasing, from 0 to fs/2 (or to ``fmax`` if one was given).
    psd : numpy.ndarray
        Power spectral density at ``frequency_hz``, in (input unit)²/Hz (m²/Hz for COP in m).
    fs_hz : float
        Sampling rate (Hz).
    nperseg : int
        Samples per segment actually used.
    noverlap : int
        Overlapping samples between consecutive segments.
    window : str or tuple
        Window specification passed to :func:`scipy.signal.get_window` (periodic window).
    detrend : str or False
        Per-segment detrending: ``"linear"``, ``"constant"`` or ``False``.
    """

    frequency_hz: np.ndarray
    psd: np.ndarray
    fs_hz: float
    nperseg: int
    noverlap: int
    window: str | tuple
    detrend: str | bool

    @property
    def resolution_hz(self) -> float:
        r"""Frequency resolution :math:`\Delta f = f_s / N_{seg}` (Hz)."""
        return self.fs_hz / self.nperseg


def cop_psd(
    x: npt.ArrayLike,
    fs: float,
    *,
    segment_s: float = 20.0,
    overlap: float = 0.5,
    window: str | tuple = "hann",
    detrend: DetrendOption = "linear",
    fmax: float | None = None,
) -> Spectrum:
    r"""Welch PSD of a 1-D sway signal.

    :math:`N_{seg} = \mathrm{round}(T_{seg} f_s)`, :math:`N_{ov} = \mathrm{round}(o N_{seg})`
    (capped at :math:`N_{seg} - 1`), density scaling, one-sided. **If the record is shorter than
    one segment, the whole record is used as a single segment** (``nperseg = len(x)``, so the
    estimate is a windowed periodogram with resolution fs/len(x)), instead of failing or
    zero-padding.

    Parameters
    ----------
    x : array_like
        1-D finite signal (e.g. COP A-P in m), at least 4 samples.
    fs : float
        Sampling rate (Hz), > 0.
    segment_s : float, optional
        Segment duration :math:`T_{seg}` (s). Default 20 s (2000 samples, 0.05 Hz at 100 Hz).
    overlap : float, optional
        Overlap fraction :math:`o` of consecutive segments, 0 ≤ o < 1. Default 0.5.
    window : str or tuple, optional
        SciPy window name (``"hann"``, not the removed alias ``"hanning"``). Default ``"hann"``.
    detrend : {"linear", "constant", False}, optional
        Detrending applied to each segment. Default ``"linear"``.
    fmax : float or None, optional
        If given, only frequencies ≤ ``fmax`` (Hz) are kept in the result.

    Returns
    -------
    Spectrum
        Frequencies (Hz), PSD ((input unit)²/Hz) and the settings used.

    Raises
    ------
    ValueError
        Non-1-D, too short or non-finite ``x``; ``fs``, ``segment_s`` or ``fmax`` not positive;
        ``overlap`` outside [0, 1).
    """
    samples = _validated_signal(x)
    _check_settings(fs, segment_s, overlap, fmax)
    nperseg = min(round(segment_s * fs), samples.size)
    nperseg = max(nperseg, 2)
    noverlap = min(round(overlap * nperseg), nperseg - 1)
    frequency_hz, psd = signal.welch(
        samples,
        fs=fs,
        window=window,
        nperseg=nperseg,
        noverlap=noverlap,
        detrend=detrend,
        return_onesided=True,
        scaling="density",
    )
    if fmax is not None:
        keep = frequency_hz <= fmax
        frequency_hz, psd = frequency_hz[keep], psd[keep]
    return Spectrum(
        frequency_hz=frequency_hz,
        psd=psd,
        fs_hz=float(fs),
        nperseg=int(nperseg),
        noverlap=int(noverlap),
        window=window,
        detrend=detrend,
    )


def spectral_descriptors(
    spectrum: Spectrum, *, fmin: float = 0.0, fmax: float | None = None
) -> dict[str, float]:
    r"""Standard posturographic descriptors of a PSD, restricted to ``fmin ≤ f ≤ fmax``.

    With spectral moments :math:`m_k = \int f^k P(f)\,df` (trapezoidal rule over the bins in
    the band) and the cumulative power :math:`C(f) = \int_{f_{min}}^{f} P\,df`
    (:func:`scipy.integrate.cumulative_trapezoid`):

    * ``total_power`` = :math:`m_0` ((input unit)²);
    * ``mean_frequency_hz`` = :math:`m_1 / m_0` (spectral centroid);
    * ``median_frequency_hz``: f where :math:`C(f) = 0.5\,m_0`, linearly interpolated between
      bins;
    * ``f95_hz``: f where :math:`C(f) = 0.95\,m_0`, likewise;
    * ``centroidal_frequency_hz`` = :math:`\sqrt{m_2 / m_0}`;
    * ``frequency_dispersion`` = :math:`\sqrt{1 - m_1^2 / (m_0 m_2)}` (dimensionless, 0 for a
      pure tone, → 1 for a broad spectrum);
    * ``power_0_to_0p5_hz``, ``power_0p5_to_2_hz``, ``power_above_2_hz``: band powers
      :math:`C(b) - C(a)` over [0, 0.5], [0.5, 2] and [2, ∞) Hz, each intersected with
      [fmin, fmax], with C linearly interpolated at the edges so the three bands add up to
      ``total_power`` exactly.

    Parameters
    ----------
    spectrum : Spectrum
        Output of :func:`cop_psd`.
    fmin : float, optional
        Lower analysis limit (Hz). Default 0.
    fmax : float or None, optional
        Upper analysis limit (Hz). Default: the highest frequency of the spectrum.

    Returns
    -------
    dict of str to float
        The descriptors above. Frequencies (and the dispersion) are NaN when the total power in
        the band is zero.

    Raises
    ------
    ValueError
        If fewer than 2 frequency bins fall inside [fmin, fmax].
    """
    frequency_hz, psd = _band_limited(spectrum, fmin, fmax)
    cumulative = integrate.cumulative_trapezoid(psd, frequency_hz, initial=0.0)
    m0 = float(cumulative[-1])
    m1 = float(integrate.trapezoid(frequency_hz * psd, frequency_hz))
    m2 = float(integrate.trapezoid(frequency_hz**2 * psd, frequency_hz))
    return {
        "total_power": m0,
        **_frequency_descriptors(frequency_hz, cumulative, m0, m1, m2),
        **_band_powers(frequency_hz, cumulative),
    }


def _frequency_descriptors(
    frequency_hz: np.ndarray, cumulative: np.ndarray, m0: float, m1: float, m2: float
) -> dict[str, float]:
    if m0 <= 0.0:
        nan = float("nan")
        keys = (
            "mean_frequency_hz",
            "median_frequency_hz",
            "f95_hz",
            "centroidal_frequency_hz",
            "frequency_dispersion",
        )
        return dict.fromkeys(keys, nan)
    dispersion_sq = 1.0 - m1**2 / (m0 * m2) if m2 > 0.0 else 0.0
    return {
        "mean_frequency_hz": m1 / m0,
        "median_frequency_hz": _power_quantile_frequency(frequency_hz, cumulative, 0.5),
        "f95_hz": _power_quantile_frequency(frequency_hz, cumulative, 0.95),
        "centroidal_frequency_hz": float(np.sqrt(m2 / m0)),
        "frequency_dispersion": float(np.sqrt(max(dispersion_sq, 0.0))),
    }


def _power_quantile_frequency(
    frequency_hz: np.ndarray, cumulative: np.ndarray, fraction: float
) -> float:
    """First frequency at which the cumulative power reaches ``fraction`` of the total.

    Linear interpolation inside the bin where the crossing happens; robust to flat stretches of
    the cumulative curve (zero-power bins), where :func:`numpy.interp` would be ill-defined.
    """
    target = fraction * cumulative[-1]
    upper = int(np.argmax(cumulative >= target))
    if upper == 0:
        return float(frequency_hz[0])
    c_lo, c_hi = cumulative[upper - 1], cumulative[upper]
    f_lo, f_hi = frequency_hz[upper - 1], frequency_hz[upper]
    return float(f_lo + (target - c_lo) / (c_hi - c_lo) * (f_hi - f_lo))


def _band_powers(frequency_hz: np.ndarray, cumulative: np.ndarray) -> dict[str, float]:
    low_edge, high_edge = BAND_EDGES_HZ
    at_edges = np.interp([low_edge, high_edge], frequency_hz, cumulative)
    return {
        "power_0_to_0p5_hz": float(at_edges[0]),
        "power_0p5_to_2_hz": float(at_edges[1] - at_edges[0]),
        "power_above_2_hz": float(cumulative[-1] - at_edges[1]),
    }


def _band_limited(
    spectrum: Spectrum, fmin: float, fmax: float | None
) -> tuple[np.ndarray, np.ndarray]:
    frequency_hz = np.asarray(spectrum.frequency_hz, dtype=float)
    psd = np.asarray(spectrum.psd, dtype=float)
    upper = np.inf if fmax is None else fmax
    keep = (frequency_hz >= fmin) & (frequency_hz <= upper)
    if np.count_nonzero(keep) < 2:
        raise ValueError(
            f"need at least 2 frequency bins in [{fmin}, {upper}] Hz, got {np.count_nonzero(keep)}"
        )
    return frequency_hz[keep], psd[keep]


def _validated_signal(x: npt.ArrayLike) -> np.ndarray:
    samples = np.asarray(x, dtype=float)
    if samples.ndim != 1:
        raise ValueError(f"x must be 1-D, got shape {samples.shape}")
    if samples.size < 4:
        raise ValueError(f"need at least 4 samples for a PSD, got {samples.size}")
    if not np.all(np.isfinite(samples)):
        bad = int(np.flatnonzero(~np.isfinite(samples))[0])
        raise ValueError(f"x contains non-finite values (first at index {bad})")
    return samples


def _check_settings(fs: float, segment_s: float, overlap: float, fmax: float | None) -> None:
    if not fs > 0.0:
        raise ValueError(f"fs must be > 0 Hz, got {fs}")
    if not segment_s > 0.0:
        raise ValueError(f"segment_s must be > 0 s, got {segment_s}")
    if not 0.0 <= overlap < 1.0:
        raise ValueError(f"overlap must be in [0, 1), got {overlap}")
    if fmax is not None and not fmax > 0.0:
        raise ValueError(f"fmax must be > 0 Hz, got {fmax}")
