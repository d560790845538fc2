"""Crossover frequency and HFA slope on synthetic curves with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from biomech.ipcurve import band_centres, crossover_frequency, hfa_slope


def test_band_centres_of_the_paper():
    c = band_centres()
    assert c.size == 38 and c[0] == pytest.approx(0.5) and c[-1] == pytest.approx(7.9)
    assert band_centres(1.0, 6.0, 0.5).size == 11


def test_crossover_is_linearly_interpolated():
    f = np.array([1.0, 2.0, 3.0, 4.0])
    r = np.array([1.5, 1.2, 0.8, 0.6])
    assert crossover_frequency(f, r).frequency_hz == pytest.approx(2.5)


def test_crossover_none_with_reasons():
    f = np.arange(1.0, 6.0)
    above = crossover_frequency(f, np.full(5, 1.3))
    assert above.frequency_hz is None and "above" in above.reason
    below = crossover_frequency(f, np.full(5, 0.3))
    assert below.frequency_hz is None and "below" in below.reason
    rising = crossover_frequency(f, np.array([0.5, 0.7, 1.1, 1.3, 1.4]))
    assert rising.frequency_hz is None and "rises" in rising.reason


def test_crossover_takes_the_first_downward_crossing_and_skips_nan():
    f = np.arange(1.0, 8.0)
    r = np.array([1.4, np.nan, 0.9, 1.2, 0.8, 0.7, 0.6])
    assert crossover_frequency(f, r).frequency_hz == pytest.approx(1.0 + 0.4 / 0.5 * 2.0)


def test_hfa_of_an_exact_exponential():
    f = np.linspace(0.5, 7.9, 38)
    a, b, c = 2.0, 0.9, 0.4
    r = a * np.exp(-b * f) + c
    out = hfa_slope(f, r)
    assert out.asymptote == pytest.approx(c, rel=1e-6)
    assert out.rate == pytest.approx(b, rel=1e-6)
    expected = (a * np.exp(-b * 7.9) - a * np.exp(-b * 4.0)) / 3.9
    assert out.slope == pytest.approx(expected, rel=1e-6)
    assert out.fit_rmse < 1e-8


def test_hfa_needs_high_bands():
    out = hfa_slope(np.array([1.0, 2.0, 3.0, 3.5]), np.array([1.5, 1.0, 0.8, 0.7]))
    assert out.slope is None and "above 4.0 Hz" in out.reason
