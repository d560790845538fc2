"""Offline PPG beat detection on the host, from raw PulseSensor samples (numpy only).

The detector marks each beat at the steepest point of its systolic upstroke: the maximum
of the first derivative of the band-passed pulse wave. That fiducial is sharper and more
stable than the systolic peak, ignores the baseline, and sits in the upstroke, where the
PulseSensor Playground's own 50 % threshold fires.

Steps of :func:`detect_beats`:

1. Zero-phase band-pass (default 0.5-8 Hz, raised-cosine edges) and differentiation in one
   FFT pass, on a mirror-padded copy so the ends do not ring.
2. Candidates: local maxima of the positive slope.
3. Running amplitude: the slope maximum of each ``amplitude_window_s`` block, smoothed by a
   median over five neighbouring blocks (so a motion spike does not raise it), and floored
   at a fraction of the record's median so that flat or finger-off stretches yield nothing.
4. Keep candidates above ``threshold_fraction`` times the running amplitude. The dicrotic
   wave's upslope is far smaller than the systolic one and falls below it.
5. Refractory period: within ``refractory_s`` of an accepted beat only a steeper candidate
   replaces it.
6. Early-beat guard: a beat closer than ``min_interval_fraction`` of the running median
   interval to the previous one survives only if its upslope is comparable to (at least
   0.7 times) the previous beat's; a sudden rate increase therefore still gets through.
7. Parabolic interpolation of the slope maximum gives sub-sample beat times.
"""

from __future__ import annotations

import statistics

import numpy as np

__all__ = ["detect_beats", "synthetic_ppg"]

_MEDIAN_BLOCKS = 5  # neighbourhood of the running-amplitude median, blocks
_FLOOR_FRACTION = 0.2  # amplitude floor relative to the record's median block maximum
_EDGE_PAD_S = 4.0  # mirror padding against FFT edge effects, s
_IBI_HISTORY = 8  # intervals in the running median of the early-beat guard
_SIMILAR_UPSLOPE = 0.7  # early beats at least this steep relative to the previous are kept


def _fast_fft_length(minimum: int) -> int:
    """Smallest 2**a * 3**b * 5**c >= ``minimum`` (sizes pocketfft handles quickly)."""
    best = 1 << max(minimum - 1, 0).bit_length()
    power5 = 1
    while power5 < best:
        power35 = power5
        while power35 < best:
            size = power35
            while size < minimum:
                size *= 2
            best = min(best, size)
            power35 *= 3
        power5 *= 5
    return best


def _band_passed_slope(signal: np.ndarray, fs: float, band_hz: tuple[float, float]) -> np.ndarray:
    """Zero-phase band-pass and time derivative of ``signal``, units per second."""
    low_hz, high_hz = band_hz
    n = signal.size
    pad = min(n - 1, round(_EDGE_PAD_S * fs))
    padded = np.pad(signal - signal.mean(), pad, mode="reflect") if pad > 0 else signal
    size = _fast_fft_length(padded.size)
    spectrum = np.fft.rfft(padded, size)
    freqs = np.fft.rfftfreq(size, 1.0 / fs)
    # Raised-cosine high-pass edge from low/2 to 3 low/2 and low-pass edge from
    # 3 high/4 to 5 high/4: -6 dB at the nominal corners, short impulse response.
    rise = np.clip((freqs - 0.5 * low_hz) / low_hz, 0.0, 1.0)
    fall = np.clip((1.25 * high_hz - freqs) / (0.5 * high_hz), 0.0, 1.0)
    gain = (0.5 - 0.5 * np.cos(np.pi * rise)) * (0.5 - 0.5 * np.cos(np.pi * fall))
    spectrum *= gain * (2j * np.pi * freqs)
    slope = np.fft.irfft(spectrum, size)
    return slope[pad : pad + n]


def _running_amplitude(slope: np.ndarray, block: int) -> tuple[np.ndarray, np.ndarray]:
    """Block centres (samples) and a robust running amplitude of ``slope`` at them."""
    n = slope.size
    n_blocks = -(-n // block)
    padded = np.full(n_blocks * block, -np.inf)
    padded[:n] = slope
    block_max = np.maximum(padded.reshape(n_blocks, block).max(axis=1), 0.0)
    half = _MEDIAN_BLOCKS // 2
    if n_blocks >= _MEDIAN_BLOCKS:
        edged = np.pad(block_max, half, mode="edge")
        windows = np.lib.stride_tricks.sliding_window_view(edged, _MEDIAN_BLOCKS)
        level = np.median(windows, axis=1)
    else:
        level = np.full(n_blocks, np.median(block_max))
    level = np.maximum(level, _FLOOR_FRACTION * np.median(block_max))
    centres = np.minimum(np.arange(n_blocks) * block + block / 2.0, n - 1)
    return centres, level


def _apply_refractory(indices: np.ndarray, heights: np.ndarray, gap: float) -> np.ndarray:
    """Greedy in time: a candidate within ``gap`` samples replaces the last one if higher."""
    kept: list[int] = []
    kept_heights: list[float] = []
    last = -np.inf
    for index, height in zip(indices.tolist(), heights.tolist(), strict=True):
        if index - last >= gap:
            kept.append(index)
            kept_heights.append(height)
            last = index
        elif height > kept_heights[-1]:
            kept[-1] = index
            kept_heights[-1] = height
            last = index
    return np.asarray(kept, dtype=np.int64)


def _suppress_early_beats(
    beats: np.ndarray, heights: np.ndarray, min_fraction: float
) -> np.ndarray:
    """Resolve beats closer than ``min_fraction`` of the running median interval.

    An early beat whose upslope is comparable to the previous beat's (ratio within
    ``_SIMILAR_UPSLOPE`` .. 1 / ``_SIMILAR_UPSLOPE``) is kept: both look real, as after a
    sudden rate increase. A much steeper one replaces the previous beat; a much smaller
    one (a diastolic wave or noise) is dropped. The running median covers the last
    ``_IBI_HISTORY`` kept intervals and is seeded with the median of all intervals.
    """
    if beats.size < 3:
        return beats
    history = [float(np.median(np.diff(beats)))] * _IBI_HISTORY
    kept = [int(beats[0])]
    kept_heights = [float(heights[0])]
    for index, height in zip(beats[1:].tolist(), heights[1:].tolist(), strict=True):
        early = index - kept[-1] < min_fraction * statistics.median(history)
        ratio = height / kept_heights[-1]
        if early and ratio * _SIMILAR_UPSLOPE > 1.0:
            kept[-1] = index
            kept_heights[-1] = height
            continue
        if early and ratio < _SIMILAR_UPSLOPE:
            continue
        if len(kept) >= 2:
            history.pop(0)
            history.append(kept[-1] - kept[-2])
        kept.append(index)
        kept_heights.append(height)
    return np.asarray(kept, dtype=np.int64)


def detect_beats(
    signal: np.ndarray,
    fs: float,
    *,
    band_hz: tuple[float, float] = (0.5, 8.0),
    refractory_s: float = 0.3,
    threshold_fraction: float = 0.5,
    amplitude_window_s: float = 2.0,
    min_interval_fraction: float = 0.6,
) -> np.ndarray:
    """Detect heart beats in a photoplethysmogram.

    Parameters
    ----------
    signal : array_like, shape (n,)
        PPG samples in any unit (raw ADC counts are fine), uniformly sampled, finite.
    fs : float
        Sampling rate, Hz.
    band_hz : tuple of float
        Band-pass corners (-6 dB), Hz; the upper corner is clipped below Nyquist.
    refractory_s : float
        Shortest accepted inter-beat interval, s (0.3 s caps the rate at 200 bpm).
    threshold_fraction : float
        Acceptance threshold as a fraction of the running upslope amplitude.
    amplitude_window_s : float
        Block length of the running amplitude, s (must hold at least one beat).
    min_interval_fraction : float
        Early-beat guard: a beat closer to the previous one than this fraction of the
        running median interval is dropped as a diastolic wave or noise unless its upslope
        is at least 0.7 times the previous beat's (the PulseSensor Playground uses 3/5 of
        the last interval). 0 disables the guard.

    Returns
    -------
    numpy.ndarray
        Beat times, s from the first sample, increasing (the instant of steepest systolic
        upstroke of each beat). Empty for signals shorter than one second or without
        pulsatile content.

    Raises
    ------
    ValueError
        If ``signal`` is not one-dimensional or not finite, or a parameter is out of range.
    """
    x = np.asarray(signal, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"signal must be one-dimensional, got shape {x.shape}")
    if not fs > 0:
        raise ValueError(f"fs must be positive, got {fs}")
    low_hz, high_hz = band_hz
    high_hz = min(high_hz, 0.4 * fs)  # keep the low-pass edge (1.25 high) below Nyquist
    if not 0 < low_hz < high_hz:
        raise ValueError(f"band_hz must satisfy 0 < low < high, got {band_hz}")
    if refractory_s <= 0 or amplitude_window_s <= 0:
        raise ValueError("refractory_s and amplitude_window_s must be positive")
    if not 0 < threshold_fraction < 1 or not 0 <= min_interval_fraction < 1:
        raise ValueError("threshold_fraction must be in (0, 1), min_interval_fraction in [0, 1)")
    if x.size < max(3, fs):
        return np.empty(0)
    if not np.isfinite(x).all():
        raise ValueError("signal must be finite (interpolate or cut gaps first)")

    slope = _band_passed_slope(x, fs, (low_hz, high_hz))
    middle = slope[1:-1]
    is_peak = (middle > slope[:-2]) & (middle >= slope[2:]) & (middle > 0)
    candidates = np.flatnonzero(is_peak) + 1
    if candidates.size == 0:
        return np.empty(0)

    block = max(1, round(amplitude_window_s * fs))
    centres, level = _running_amplitude(slope, block)
    threshold = threshold_fraction * np.interp(candidates, centres, level)
    heights = slope[candidates]
    above = heights > threshold
    candidates, heights = candidates[above], heights[above]
    if candidates.size == 0:
        return np.empty(0)

    beats = _apply_refractory(candidates, heights, refractory_s * fs)
    if min_interval_fraction > 0:
        beats = _suppress_early_beats(beats, slope[beats], min_interval_fraction)
    before, at, after = slope[beats - 1], slope[beats], slope[beats + 1]
    curvature = before - 2.0 * at + after
    safe = np.where(curvature < 0, curvature, -1.0)
    offset = np.where(curvature < 0, 0.5 * (before - after) / safe, 0.0)
    return (beats + np.clip(offset, -0.5, 0.5)) / fs


def synthetic_ppg(
    duration_s: float,
    fs: float,
    bpm: float,
    *,
    noise_std: float = 0.05,
    baseline_amplitude: float = 0.5,
    hrv_fraction: float = 0.03,
    seed: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Reference PPG for tests and benchmarks: a sum of Gaussians per beat.

    Each beat is a systolic wave plus a smaller, later diastolic wave (shapes scaled with
    the nominal beat period), on a baseline wander (0.1 Hz and a 0.25 Hz respiration
    component), with respiratory amplitude modulation, Gaussian white noise and random
    inter-beat jitter; scaled to 10-bit ADC counts around 512 and rounded.

    Parameters
    ----------
    duration_s : float
        Length, s.
    fs : float
        Sampling rate, Hz.
    bpm : float
        Mean heart rate, beats/min.
    noise_std : float
        White-noise standard deviation relative to the systolic amplitude.
    baseline_amplitude : float
        Baseline wander amplitude relative to the systolic amplitude.
    hrv_fraction : float
        Standard deviation of the inter-beat jitter relative to the mean interval.
    seed : int or None
        Random seed.

    Returns
    -------
    signal : numpy.ndarray
        PPG in ADC counts (float array of integers).
    onsets_s : numpy.ndarray
        True beat onset times, s (the start of each systolic upstroke model).
    """
    rng = np.random.default_rng(seed)
    period = 60.0 / bpm
    n = round(duration_s * fs)
    count = int(duration_s / period) + 2
    intervals = period * (1.0 + hrv_fraction * rng.standard_normal(count))
    onsets = np.cumsum(np.clip(intervals, 0.6 * period, 1.4 * period)) - period
    onsets = onsets[(onsets >= 0.0) & (onsets < duration_s - period)]
    t = np.arange(n) / fs
    pulse = np.zeros(n)
    shape = (  # (delay, width, amplitude) relative to the nominal period
        (0.20 * period, 0.070 * period, 1.0),
        (0.50 * period, 0.110 * period, 0.45),
    )
    span = round(period * fs)
    for onset in onsets:
        first = int(onset * fs)
        last = min(n, first + span + round(0.3 * period * fs))
        window = t[first:last] - onset
        for delay, width, amplitude in shape:
            pulse[first:last] += amplitude * np.exp(-0.5 * ((window - delay) / width) ** 2)
    respiration = np.sin(2 * np.pi * 0.25 * t)
    pulse *= 1.0 + 0.1 * respiration
    baseline = baseline_amplitude * (np.sin(2 * np.pi * 0.1 * t + 0.3) + 0.5 * respiration)
    noise = noise_std * rng.standard_normal(n)
    signal = np.round(512.0 + 150.0 * (pulse + baseline + noise))
    return signal, onsets
