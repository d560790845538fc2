"""Tests for the heart-rate summary (replay.analysis.heart)."""

import numpy as np
import pytest

from replay.analysis.heart import accepted_interval_mask, heart_rate_summary


def beat_train(intervals_s: list[float] | np.ndarray, start_s: float = 10.0) -> np.ndarray:
    return start_s + np.concatenate([[0.0], np.cumsum(intervals_s)])


def test_regular_75_bpm() -> None:
    times = beat_train(np.full(80, 0.8))
    summary = heart_rate_summary(times)
    assert summary.mean_bpm == pytest.approx(75.0, abs=1e-9)
    assert summary.median_bpm == pytest.approx(75.0, abs=1e-9)
    assert summary.min_bpm == pytest.approx(75.0, abs=1e-9)
    assert summary.max_bpm == pytest.approx(75.0, abs=1e-9)
    assert summary.n_beats == 81
    assert summary.n_rejected == 0
    assert summary.ibi_mean_s == pytest.approx(0.8)
    assert summary.rmssd_s == pytest.approx(0.0, abs=1e-12)
    assert summary.reason is None


def test_missed_beat_is_rejected_and_counted() -> None:
    intervals = np.full(40, 0.8)
    intervals[20] = 1.6  # one beat not detected: doubled interval (37.5 bpm)
    summary = heart_rate_summary(beat_train(intervals))
    assert summary.n_rejected == 1
    assert summary.mean_bpm == pytest.approx(75.0, abs=1e-9)
    assert summary.min_bpm == pytest.approx(75.0, abs=1e-9)


def test_missed_beat_inside_rate_range_is_rejected_by_jump_rule() -> None:
    intervals = np.full(40, 0.6)  # 100 bpm; doubled = 1.2 s = 50 bpm, still in range
    intervals[10] = 1.2
    summary = heart_rate_summary(beat_train(intervals))
    assert summary.n_rejected == 1
    assert summary.mean_bpm == pytest.approx(100.0, abs=1e-9)


def test_ectopic_beat_and_compensatory_pause_are_rejected() -> None:
    intervals = np.full(40, 0.8)
    intervals[15], intervals[16] = 0.4, 1.2  # premature beat then compensatory pause
    summary = heart_rate_summary(beat_train(intervals))
    assert summary.n_rejected == 2
    assert summary.mean_bpm == pytest.approx(75.0, abs=1e-9)
    assert summary.max_bpm == pytest.approx(75.0, abs=1e-9)
    assert summary.rmssd_s == pytest.approx(0.0, abs=1e-12)


def test_premature_first_interval_does_not_become_reference() -> None:
    intervals = np.full(30, 0.8)
    intervals[0] = 0.5
    mask = accepted_interval_mask(intervals)
    assert not mask[0]
    assert mask[1:].all()


def test_gradual_rate_change_is_tracked() -> None:
    intervals = np.linspace(1.0, 0.5, 60)  # 60 -> 120 bpm, < 2 % change per beat
    summary = heart_rate_summary(beat_train(intervals))
    assert summary.n_rejected == 0
    assert summary.mean_bpm == pytest.approx(60.0 / np.mean(intervals))


def test_rate_outside_physiological_range_is_rejected() -> None:
    intervals = [0.25, 0.25, 0.25]  # 240 bpm
    summary = heart_rate_summary(beat_train(intervals))
    assert summary.n_rejected == 3
    assert summary.mean_bpm is None
    assert summary.reason is not None
    assert "rejected" in summary.reason


def test_rmssd_and_sdnn_of_alternating_series() -> None:
    intervals = np.tile([0.8, 0.9], 20)  # 40 intervals, successive differences all ±0.1 s
    summary = heart_rate_summary(beat_train(intervals))
    assert summary.n_rejected == 0
    assert summary.rmssd_s == pytest.approx(0.1, rel=1e-9)
    # SD (ddof=1) of n values alternating ±0.05 around the mean: 0.05 * sqrt(n / (n - 1))
    assert summary.sdnn_s == pytest.approx(0.05 * np.sqrt(40 / 39), rel=1e-9)
    assert summary.ibi_sd_s == summary.sdnn_s
    assert summary.ibi_mean_s == pytest.approx(0.85)
    assert summary.mean_bpm == pytest.approx(60.0 / 0.85)


def test_mean_bpm_is_reciprocal_of_mean_interval_not_mean_of_rates() -> None:
    intervals = np.tile([0.6, 0.7], 10)
    summary = heart_rate_summary(beat_train(intervals))
    assert summary.mean_bpm == pytest.approx(60.0 / 0.65)
    assert summary.mean_bpm < np.mean(60.0 / intervals)


def test_rmssd_skips_pairs_broken_by_a_rejection() -> None:
    intervals = np.array([0.8, 0.9, 0.8, 1.6, 0.9, 0.8])
    summary = heart_rate_summary(beat_train(intervals))
    assert summary.n_rejected == 1
    # adjacent accepted pairs: (0.8,0.9), (0.9,0.8), (0.9,0.8); the pair across 1.6 is skipped
    assert summary.rmssd_s == pytest.approx(0.1, rel=1e-9)


@pytest.mark.parametrize("times", [[], [12.0]])
def test_fewer_than_two_beats_gives_reason_not_error(times: list[float]) -> None:
    summary = heart_rate_summary(times)
    assert summary.mean_bpm is None
    assert summary.rmssd_s is None
    assert summary.n_beats == len(times)
    assert summary.reason is not None
    assert "fewer than 2 beats" in summary.reason


def test_single_interval_gives_rate_but_no_variability() -> None:
    summary = heart_rate_summary([1.0, 2.0])
    assert summary.mean_bpm == pytest.approx(60.0)
    assert summary.sdnn_s is None
    assert summary.rmssd_s is None
    assert summary.reason is None


@pytest.mark.parametrize(
    ("times", "index"),
    [([0.0, 0.8, 0.8, 2.4], 2), ([0.0, 0.8, 1.6, 1.5], 3), ([1.0, 0.5], 1)],
)
def test_non_increasing_times_raise_naming_the_index(times: list[float], index: int) -> None:
    with pytest.raises(ValueError, match=rf"beat_times_s\[{index}\]"):
        heart_rate_summary(times)


def test_non_finite_times_and_bad_thresholds_raise() -> None:
    with pytest.raises(ValueError, match="non-finite"):
        heart_rate_summary([0.0, np.nan, 1.6])
    with pytest.raises(ValueError, match="min_bpm"):
        heart_rate_summary([0.0, 0.8, 1.6], min_bpm=200.0, max_bpm=40.0)
    with pytest.raises(ValueError, match="max_jump"):
        heart_rate_summary([0.0, 0.8, 1.6], max_jump=0.0)


def test_missed_beat_at_start_does_not_become_reference() -> None:
    intervals = np.full(30, 0.7)
    intervals[0] = 1.4  # in range (43 bpm) but a doubled interval
    summary = heart_rate_summary(beat_train(intervals))
    assert summary.n_rejected == 1
    assert summary.mean_bpm == pytest.approx(60.0 / 0.7)
