"""Tests for the Welch COP spectrum and its descriptors (replay.analysis.psd)."""

import numpy as np
import pytest

from replay.analysis.psd import Spectrum, cop_psd, spectral_descriptors

FS_HZ = 100.0
DURATION_S = 60.0


def time_axis(duration_s: float = DURATION_S, fs: float = FS_HZ) -> np.ndarray:
    return np.arange(round(duration_s * fs)) / fs


def tone(frequency_hz: float, amplitude: float = 1.0, t: np.ndarray | None = None) -> np.ndarray:
    t = time_axis() if t is None else t
    return amplitude * np.sin(2.0 * np.pi * frequency_hz * t)


def test_defaults_suit_a_60_s_trial_at_100_hz() -> None:
    spectrum = cop_psd(np.random.default_rng(0).standard_normal(6000), FS_HZ)
    assert spectrum.nperseg == 2000
    assert spectrum.noverlap == 1000
    assert spectrum.window == "hann"
    assert spectrum.detrend == "linear"
    assert spectrum.resolution_hz == pytest.approx(0.05)
    assert spectrum.frequency_hz[1] - spectrum.frequency_hz[0] == pytest.approx(0.05)
    assert spectrum.frequency_hz[-1] == pytest.approx(FS_HZ / 2)


def test_short_record_uses_one_whole_segment() -> None:
    x = np.random.default_rng(1).standard_normal(1000)  # 10 s < 20 s segment
    spectrum = cop_psd(x, FS_HZ)
    assert spectrum.nperseg == 1000
    assert spectrum.noverlap == 500
    assert spectrum.resolution_hz == pytest.approx(0.1)


def test_sinusoid_peak_is_found_within_one_bin() -> None:
    rng = np.random.default_rng(2)
    x = tone(0.7, amplitude=0.01) + 0.005 * rng.standard_normal(6000)
    spectrum = cop_psd(x, FS_HZ)
    peak_hz = spectrum.frequency_hz[np.argmax(spectrum.psd)]
    assert abs(peak_hz - 0.7) <= spectrum.resolution_hz


def test_parseval_integral_equals_variance() -> None:
    rng = np.random.default_rng(3)
    x = tone(0.4, amplitude=2.0) + tone(3.1, amplitude=0.5) + rng.standard_normal(6000)
    descriptors = spectral_descriptors(cop_psd(x, FS_HZ))
    assert descriptors["total_power"] == pytest.approx(np.var(x), rel=0.05)


def test_psd_units_scale_with_square_of_input() -> None:
    x = np.random.default_rng(4).standard_normal(6000)
    in_m = cop_psd(x, FS_HZ)
    in_mm = cop_psd(1000.0 * x, FS_HZ)
    np.testing.assert_allclose(in_mm.psd, 1.0e6 * in_m.psd, rtol=1e-10)


def test_median_frequency_of_three_equal_tones_is_the_middle_tone() -> None:
    # Equal power at 0.2, 0.6 and 1.0 Hz: half the power lies below the 0.6 Hz peak centre.
    x = tone(0.2) + tone(0.6) + tone(1.0)
    spectrum = cop_psd(x, FS_HZ)
    descriptors = spectral_descriptors(spectrum)
    assert descriptors["median_frequency_hz"] == pytest.approx(0.6, abs=spectrum.resolution_hz / 2)
    assert descriptors["mean_frequency_hz"] == pytest.approx(0.6, abs=0.01)
    assert 1.0 - spectrum.resolution_hz < descriptors["f95_hz"] < 1.0 + spectrum.resolution_hz


def test_median_frequency_of_two_tones_with_unequal_power() -> None:
    # 3/4 of the power at 0.3 Hz, 1/4 at 1.5 Hz: the median lies in the 0.3 Hz peak.
    x = tone(0.3, amplitude=np.sqrt(3.0)) + tone(1.5)
    spectrum = cop_psd(x, FS_HZ)
    descriptors = spectral_descriptors(spectrum)
    assert descriptors["median_frequency_hz"] == pytest.approx(0.3, abs=2 * spectrum.resolution_hz)
    assert descriptors["f95_hz"] == pytest.approx(1.5, abs=2 * spectrum.resolution_hz)
    assert descriptors["power_0_to_0p5_hz"] == pytest.approx(1.5, rel=0.02)
    assert descriptors["power_0p5_to_2_hz"] == pytest.approx(0.5, rel=0.02)
    assert descriptors["power_above_2_hz"] == pytest.approx(0.0, abs=1e-6)


def test_white_noise_mean_frequency_is_quarter_fs() -> None:
    x = np.random.default_rng(5).standard_normal(6000)
    descriptors = spectral_descriptors(cop_psd(x, FS_HZ))
    assert descriptors["mean_frequency_hz"] == pytest.approx(FS_HZ / 4, rel=0.03)
    assert descriptors["median_frequency_hz"] == pytest.approx(FS_HZ / 4, rel=0.05)
    # flat spectrum on [0, F]: sqrt(m2/m0) = F / sqrt(3), dispersion = 1/2
    assert descriptors["centroidal_frequency_hz"] == pytest.approx(50.0 / np.sqrt(3), rel=0.03)
    assert descriptors["frequency_dispersion"] == pytest.approx(0.5, abs=0.02)


def test_band_powers_add_up_to_total() -> None:
    x = np.random.default_rng(6).standard_normal(6000) + tone(0.25, 3.0)
    descriptors = spectral_descriptors(cop_psd(x, FS_HZ))
    bands = (
        descriptors["power_0_to_0p5_hz"]
        + descriptors["power_0p5_to_2_hz"]
        + descriptors["power_above_2_hz"]
    )
    assert bands == pytest.approx(descriptors["total_power"], rel=1e-12)


def test_pure_tone_has_near_zero_dispersion() -> None:
    descriptors = spectral_descriptors(cop_psd(tone(1.0), FS_HZ))
    assert descriptors["frequency_dispersion"] < 0.05
    assert descriptors["centroidal_frequency_hz"] == pytest.approx(1.0, abs=0.01)


def test_fmax_truncates_spectrum_and_descriptor_band() -> None:
    x = np.random.default_rng(7).standard_normal(6000)
    truncated = cop_psd(x, FS_HZ, fmax=10.0)
    assert truncated.frequency_hz[-1] == pytest.approx(10.0)
    full = cop_psd(x, FS_HZ)
    np.testing.assert_allclose(truncated.psd, full.psd[full.frequency_hz <= 10.0])
    band = spectral_descriptors(full, fmin=1.0, fmax=10.0)
    assert band["mean_frequency_hz"] == pytest.approx(5.5, rel=0.05)
    assert band["power_0_to_0p5_hz"] == 0.0


def test_zero_signal_gives_zero_power_and_nan_frequencies() -> None:
    descriptors = spectral_descriptors(cop_psd(np.zeros(6000), FS_HZ))
    assert descriptors["total_power"] == 0.0
    assert np.isnan(descriptors["median_frequency_hz"])


def test_linear_trend_is_removed_by_default() -> None:
    t = time_axis()
    x = 0.05 * t + 0.01 * np.random.default_rng(8).standard_normal(t.size)
    detrended = spectral_descriptors(cop_psd(x, FS_HZ))
    assert detrended["total_power"] == pytest.approx(1.0e-4, rel=0.1)
    constant_only = spectral_descriptors(cop_psd(x, FS_HZ, detrend="constant"))
    assert constant_only["total_power"] > 10 * detrended["total_power"]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"x": np.zeros((10, 2)), "fs": 100.0}, "1-D"),
        ({"x": np.zeros(3), "fs": 100.0}, "at least 4"),
        ({"x": np.array([0.0, 1.0, np.nan, 2.0]), "fs": 100.0}, "non-finite"),
        ({"x": np.zeros(100), "fs": 0.0}, "fs"),
        ({"x": np.zeros(100), "fs": 100.0, "overlap": 1.0}, "overlap"),
        ({"x": np.zeros(100), "fs": 100.0, "segment_s": -1.0}, "segment_s"),
    ],
)
def test_bad_input_raises(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        cop_psd(**kwargs)


def test_descriptors_need_two_bins() -> None:
    spectrum = cop_psd(np.random.default_rng(9).standard_normal(6000), FS_HZ)
    assert isinstance(spectrum, Spectrum)
    with pytest.raises(ValueError, match="2 frequency bins"):
        spectral_descriptors(spectrum, fmin=10.0, fmax=10.01)
