"""Heart-rate summary of one trial from beat (R-peak) times.

Inter-beat intervals (IBI, s) are the differences of consecutive beat times. Each interval is
accepted or rejected by the rule documented in :func:`accepted_interval_mask`; the summary
statistics use the accepted intervals only.
"""

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

SECONDS_PER_MINUTE = 60.0
#: Number of leading in-range intervals whose median seeds the jump-rule reference.
SEED_INTERVALS = 5


@dataclass(frozen=True)
class HeartRateSummary:
    r"""Heart-rate statistics of one record. Rates in beats/min, intervals in s.

    Attributes
    ----------
    mean_bpm : float or None
        :math:`60 / \overline{IBI}` over accepted intervals (beats per minute of accepted time).
    median_bpm : float or None
        :math:`60 / \mathrm{median}(IBI)`.
    min_bpm, max_bpm : float or None
        :math:`60 / \max(IBI)` and :math:`60 / \min(IBI)`: slowest and fastest accepted beat.
        (Not the rejection thresholds of the same name in :func:`heart_rate_summary`.)
    n_beats : int
        Number of beat times given.
    n_rejected : int
        Number of intervals rejected (out of ``n_beats - 1``).
    ibi_mean_s : float or None
        Mean accepted IBI (s).
    ibi_sd_s : float or None
        Sample standard deviation (ddof = 1) of accepted IBIs (s); None with < 2 intervals.
    rmssd_s : float or None
        Root mean square of successive differences (s), over pairs of *adjacent* intervals that
        were both accepted; None when there is no such pair.
    sdnn_s : float or None
        SDNN (s): the standard deviation of normal-to-normal (accepted) intervals. Identical to
        ``ibi_sd_s`` by definition; kept under the HRV-literature name.
    reason : str or None
        Why nothing could be computed (all statistics None), else None.
    """

    mean_bpm: float | None
    median_bpm: float | None
    min_bpm: float | None
    max_bpm: float | None
    n_beats: int
    n_rejected: int
    ibi_mean_s: float | None
    ibi_sd_s: float | None
    rmssd_s: float | None
    sdnn_s: float | None
    reason: str | None = None


def accepted_interval_mask(
    ibi_s: npt.ArrayLike, *, min_bpm: float = 40.0, max_bpm: float = 200.0, max_jump: float = 0.2
) -> np.ndarray:
    r"""Decide which inter-beat intervals are physiological.

    Rule, applied to intervals in time order:

    1. **Range**: reject IBI outside :math:`[60/\mathrm{max\_bpm},\ 60/\mathrm{min\_bpm}]` s
       (inclusive), i.e. [0.3, 1.5] s for the defaults.
    2. **Jump**: reject IBI with :math:`|IBI_i - R| / R > \mathrm{max\_jump}`, where the
       reference R is the most recent *accepted* interval. Before any interval is accepted,
       R is the median of the first ``SEED_INTERVALS`` (5) in-range intervals, so a premature
       or missed beat at the start cannot become the reference for the rest of the record,
       while a slow drift of rate over the record does not bias the seed (as a whole-record
       median would).

    A missed beat (doubled IBI) or a premature (ectopic) beat with its compensatory pause is
    therefore rejected, and the reference stays at the last normal interval. A genuine step
    change of rate by more than ``max_jump`` within one beat would also be rejected until the
    rate returns; gradual changes (< ``max_jump`` per beat) are tracked.

    Parameters
    ----------
    ibi_s : array_like
        Inter-beat intervals (s), 1-D.
    min_bpm, max_bpm : float, optional
        Physiological rate range (beats/min). Defaults 40 and 200.
    max_jump : float, optional
        Largest accepted relative change from the reference interval. Default 0.2 (20 %).

    Returns
    -------
    numpy.ndarray of bool
        True for accepted intervals.
    """
    _check_thresholds(min_bpm, max_bpm, max_jump)
    intervals = np.asarray(ibi_s, dtype=float)
    shortest_s = SECONDS_PER_MINUTE / max_bpm
    longest_s = SECONDS_PER_MINUTE / min_bpm
    in_range = (intervals >= shortest_s) & (intervals <= longest_s)
    accepted = np.zeros(intervals.shape, dtype=bool)
    if not np.any(in_range):
        return accepted
    in_range_indices = np.flatnonzero(in_range)
    reference = float(np.median(intervals[in_range_indices[:SEED_INTERVALS]]))
    for index in in_range_indices:
        interval = float(intervals[index])
        if abs(interval - reference) <= max_jump * reference:
            accepted[index] = True
            reference = interval
    return accepted


def heart_rate_summary(
    beat_times_s: npt.ArrayLike,
    *,
    min_bpm: float = 40.0,
    max_bpm: float = 200.0,
    max_jump: float = 0.2,
) -> HeartRateSummary:
    r"""Summarise heart rate from beat times, rejecting non-physiological intervals.

    The mean rate is :math:`60 / \overline{IBI}` (accepted intervals), not the mean of the
    instantaneous rates :math:`60 / IBI_i`: it equals accepted beats per accepted time, which is
    what a beat count over the trial measures, whereas the mean of reciprocals is biased upwards
    (Jensen's inequality) and gives short intervals extra weight.

    Parameters
    ----------
    beat_times_s : array_like
        Beat times (s), 1-D, finite, strictly increasing.
    min_bpm, max_bpm, max_jump : float, optional
        Rejection thresholds; see :func:`accepted_interval_mask`.

    Returns
    -------
    HeartRateSummary
        Statistics over accepted intervals. With fewer than 2 beats, or when every interval is
        rejected, all statistics are None and ``reason`` says why (no exception).

    Raises
    ------
    ValueError
        If the times are not 1-D, contain NaN/inf, or are not strictly increasing (the message
        names the first offending index), or the thresholds are invalid.
    """
    times = _validated_beat_times(beat_times_s)
    _check_thresholds(min_bpm, max_bpm, max_jump)
    if times.size < 2:
        return _empty_summary(times.size, 0, f"fewer than 2 beats ({times.size})")
    intervals = np.diff(times)
    accepted = accepted_interval_mask(
        intervals, min_bpm=min_bpm, max_bpm=max_bpm, max_jump=max_jump
    )
    n_rejected = int(np.count_nonzero(~accepted))
    if not np.any(accepted):
        reason = f"all {intervals.size} inter-beat intervals rejected"
        return _empty_summary(times.size, n_rejected, reason)
    normal = intervals[accepted]
    ibi_sd = _sample_sd(normal)
    return HeartRateSummary(
        mean_bpm=SECONDS_PER_MINUTE / float(np.mean(normal)),
        median_bpm=SECONDS_PER_MINUTE / float(np.median(normal)),
        min_bpm=SECONDS_PER_MINUTE / float(np.max(normal)),
        max_bpm=SECONDS_PER_MINUTE / float(np.min(normal)),
        n_beats=int(times.size),
        n_rejected=n_rejected,
        ibi_mean_s=float(np.mean(normal)),
        ibi_sd_s=ibi_sd,
        rmssd_s=_rmssd(intervals, accepted),
        sdnn_s=ibi_sd,
    )


def _rmssd(intervals: np.ndarray, accepted: np.ndarray) -> float | None:
    r""":math:`\sqrt{\mathrm{mean}((IBI_{i+1} - IBI_i)^2)}` over adjacent accepted pairs."""
    both_accepted = accepted[1:] & accepted[:-1]
    if not np.any(both_accepted):
        return None
    successive = np.diff(intervals)[both_accepted]
    return float(np.sqrt(np.mean(successive**2)))


def _sample_sd(values: np.ndarray) -> float | None:
    if values.size < 2:
        return None
    return float(np.std(values, ddof=1))


def _empty_summary(n_beats: int, n_rejected: int, reason: str) -> HeartRateSummary:
    return HeartRateSummary(
        mean_bpm=None,
        median_bpm=None,
        min_bpm=None,
        max_bpm=None,
        n_beats=n_beats,
        n_rejected=n_rejected,
        ibi_mean_s=None,
        ibi_sd_s=None,
        rmssd_s=None,
        sdnn_s=None,
        reason=reason,
    )


def _validated_beat_times(beat_times_s: npt.ArrayLike) -> np.ndarray:
    times = np.asarray(beat_times_s, dtype=float)
    if times.ndim != 1:
        raise ValueError(f"beat_times_s must be 1-D, got shape {times.shape}")
    if not np.all(np.isfinite(times)):
        bad = int(np.flatnonzero(~np.isfinite(times))[0])
        raise ValueError(f"beat_times_s contains a non-finite value at index {bad}")
    not_increasing = np.flatnonzero(np.diff(times) <= 0.0)
    if not_increasing.size:
        index = int(not_increasing[0]) + 1
        raise ValueError(
            f"beat_times_s must be strictly increasing: beat_times_s[{index}] = {times[index]} "
            f"is not greater than beat_times_s[{index - 1}] = {times[index - 1]}"
        )
    return times


def _check_thresholds(min_bpm: float, max_bpm: float, max_jump: float) -> None:
    if not 0.0 < min_bpm < max_bpm:
        raise ValueError(f"need 0 < min_bpm < max_bpm, got min_bpm={min_bpm}, max_bpm={max_bpm}")
    if not max_jump > 0.0:
        raise ValueError(f"max_jump must be > 0, got {max_jump}")
