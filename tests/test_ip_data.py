"""Band-pass and CPSD IP from data: published reference values, engines, bad input."""

from __future__ import annotations

import csv
from dataclasses import replace

import numpy as np
import pytest

from replay.analysis.ip import (
    PAPER_SETTINGS,
    REFERENCE_SETTINGS,
    CpsdSettings,
    SignalError,
    Trial,
    ip_curve_bandpass,
    ip_curve_cpsd,
)


def load_reference(dossantos_dir):
    rows = list(csv.reader((dossantos_dir / "zip_published.csv").open()))
    header = rows[0]
    table = np.array([[float(v) if v else np.nan for v in r] for r in rows[1:]])
    heights: dict[str, list[float]] = {}
    for line in (dossantos_dir / "heights.txt").read_text().splitlines():
        if line.strip():
            name, value = line.rsplit(None, 1)
            heights.setdefault(name, []).append(float(value))
    return header, table, heights


def load_trial(dossantos_dir, subject, trial, limb):
    data = np.loadtxt(dossantos_dir / "raw" / f"Control {subject} trial {trial}.txt", skiprows=1)
    col = 1 if limb == "dominant" else 4
    return Trial(cop=data[:, col + 2], fx=data[:, col], fz=data[:, col + 1], fs=100.0)


CASES = [(s, t, limb) for s in range(4) for t in range(3) for limb in ("dominant", "non-dominant")]


@pytest.mark.parametrize(("subject", "trial", "limb"), CASES)
def test_reference_trials_match_published_zip(dossantos_dir, subject, trial, limb):
    header, table, heights = load_reference(dossantos_dir)
    tr = load_trial(dossantos_dir, subject, trial, limb)
    height = heights[f"Control {subject}"][trial]
    curve = ip_curve_bandpass(tr, 0.56 * height, REFERENCE_SETTINGS)
    published = table[:, header.index(f"{limb} subject{subject} trial{trial}")]
    np.testing.assert_allclose(curve.frequency_hz, table[:, 0])
    ok = np.isfinite(published)
    np.testing.assert_allclose(curve.ip_ratio[ok], published[ok], rtol=1e-6)


def test_paper_settings_on_real_data_show_ip_above_com_at_low_frequency(dossantos_dir):
    tr = load_trial(dossantos_dir, 0, 0, "dominant")
    curve = ip_curve_bandpass(tr, 0.98, PAPER_SETTINGS)
    assert curve.frequency_hz.size == 38
    assert curve.ip_ratio[:3].mean() > 1.0  # sign test: IP above the COM at 0.5-0.9 Hz
    assert curve.ip_ratio[-10:].mean() < 0.6
    flipped = ip_curve_bandpass(tr, 0.98, replace(PAPER_SETTINGS, negate_fx=True))
    np.testing.assert_allclose(flipped.ip_ratio, -curve.ip_ratio)


def test_spectral_engine_equals_filtfilt(dossantos_dir):
    tr = load_trial(dossantos_dir, 1, 2, "non-dominant")
    fast = ip_curve_bandpass(tr, 0.84, replace(PAPER_SETTINGS, engine="spectral")).ip_ratio
    slow = ip_curve_bandpass(tr, 0.84, replace(PAPER_SETTINGS, engine="filtfilt")).ip_ratio
    np.testing.assert_allclose(fast, slow, atol=5e-5 * np.abs(slow).max())


def synthetic_trial(z_ip=1.2, n=6000, fs=100.0, seed=0):
    """Forces through a fixed point at height z_ip: COP = z_ip * q exactly in every band."""
    rng = np.random.default_rng(seed)
    q = np.cumsum(rng.normal(size=n)) * 1e-4
    q -= q.mean()
    fz = 700.0 + rng.normal(size=n)
    return Trial(cop=z_ip * q + 0.3, fx=q * fz, fz=fz, fs=fs)


@pytest.mark.parametrize("slope", ["ols", "tls"])
def test_fixed_intersection_point_is_recovered_by_every_method(slope):
    tr = synthetic_trial(z_ip=1.2)
    for settings in (replace(PAPER_SETTINGS, slope=slope), replace(REFERENCE_SETTINGS, slope=slope),
                     replace(PAPER_SETTINGS, detrend="none", window="rect", zero_pad=0.0,
                             slope=slope)):
        curve = ip_curve_bandpass(tr, 1.0, settings)
        np.testing.assert_allclose(curve.ip_ratio, 1.2, rtol=1e-6)
    cp = ip_curve_cpsd(tr, 0.6, CpsdSettings(slope=slope))
    np.testing.assert_allclose(cp.ip_ratio, 2.0, rtol=1e-6)


def test_pooling_trials():
    a, b = synthetic_trial(1.0, seed=1), synthetic_trial(1.0, seed=2)
    pooled = ip_curve_bandpass([a, b], 1.0)
    mean = ip_curve_bandpass([a, b], 1.0, pool="mean")
    np.testing.assert_allclose(pooled.ip_ratio, 1.0, rtol=1e-6)
    np.testing.assert_allclose(mean.ip_ratio, 1.0, rtol=1e-6)


def test_bad_input_is_located():
    tr = synthetic_trial()
    cop = tr.cop.copy()
    cop[123] = np.nan
    with pytest.raises(SignalError, match="sample 123") as err:
        ip_curve_bandpass(Trial(cop, tr.fx, tr.fz, tr.fs), 1.0)
    assert err.value.signal_name == "cop" and err.value.index == 123
    fz = tr.fz.copy()
    fz[77] = 0.0
    with pytest.raises(SignalError, match="vertical force is zero at sample 77"):
        ip_curve_bandpass(Trial(tr.cop, tr.fx, fz, tr.fs), 1.0)
    short = Trial(tr.cop[:500], tr.fx[:500], tr.fz[:500], tr.fs)
    with pytest.raises(SignalError, match="too short for the lowest band"):
        ip_curve_bandpass(short, 1.0)
    with pytest.raises(SignalError, match="Nyquist"):
        ip_curve_bandpass(Trial(tr.cop, tr.fx, tr.fz, 15.0), 1.0)
    with pytest.raises(ValueError, match="trim"):
        ip_curve_bandpass(tr, 1.0, replace(PAPER_SETTINGS, trim=0.7))
