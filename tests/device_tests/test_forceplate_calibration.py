"""Tests of force-plate calibration and tare (devices.forceplate.calibration)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from devices.core import DeviceError
from devices.forceplate.calibration import Calibration, TareError

OFFSETS = np.array([2.5, -1.8, 9.0, 0.35, -0.25, 0.05])


def window(n: int = 500, fz: float = 0.0, noise: float = 0.25, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    w = OFFSETS + rng.normal(0, noise, (n, 6))
    w[:, 2] += fz
    return w


def test_apply_scale_and_offset() -> None:
    cal = Calibration(scale=[2, 2, 2, 1, 1, 1], offset=[1, 0, 0, 0, 0, 0.5])
    assert cal.apply((1.0, 1.0, 1.0, 1.0, 1.0, 1.0)) == (1.0, 2.0, 2.0, 1.0, 1.0, 0.5)
    np.testing.assert_allclose(cal.apply_array(np.ones((3, 6))),
                               np.tile([1.0, 2.0, 2.0, 1.0, 1.0, 0.5], (3, 1)))


def test_tare_when_unloaded_removes_offsets_and_is_recorded() -> None:
    cal = Calibration()
    record = cal.tare(window(), time_ns=123)
    np.testing.assert_allclose(cal.offset, OFFSETS, atol=0.05)
    assert record.samples == 500 and record.time_ns == 123
    assert cal.history == [record]
    residual = cal.apply_array(window(seed=1)).mean(axis=0)
    np.testing.assert_allclose(residual, 0.0, atol=0.06)
    doc = json.loads(json.dumps(cal.to_dict()))
    assert doc["history"][0]["offsets"]["Fz"] == pytest.approx(record.offsets[2])
    assert doc["channels"] == ["Fx", "Fy", "Fz", "Mx", "My", "Mz"]


def test_tare_refuses_when_loaded() -> None:
    cal = Calibration()
    with pytest.raises(TareError, match="loaded"):
        cal.tare(window(fz=667.0))
    assert isinstance(TareError("x"), DeviceError)
    np.testing.assert_array_equal(cal.offset, np.zeros(6))  # unchanged
    assert cal.history == []


def test_tare_refuses_when_moving_or_short() -> None:
    cal = Calibration()
    moving = window()
    moving[:, 2] += np.linspace(-15, 15, moving.shape[0])  # someone stepping on or off
    with pytest.raises(TareError, match="not still"):
        cal.tare(moving)
    with pytest.raises(TareError, match="at least"):
        cal.tare(window(n=5))
    bad = window()
    bad[3, 1] = np.nan
    with pytest.raises(TareError, match="non-finite"):
        cal.tare(bad)


def test_tare_check_uses_scaled_fz() -> None:
    # a DAQ bridge sending volts: 0.02 V at 500 N/V is 10 N (fine), 0.1 V is 50 N (loaded)
    cal = Calibration(scale=[500.0] * 3 + [50.0] * 3, max_fz_std_n=50.0)
    volts = np.zeros((100, 6))
    volts[:, 2] = 0.02
    cal.tare(volts)
    assert cal.offset[2] == pytest.approx(10.0)
    volts[:, 2] = 0.1
    with pytest.raises(TareError):
        cal.tare(volts)


def test_calibration_validates() -> None:
    with pytest.raises(ValueError):
        Calibration(scale=[1, 2, 3])
    with pytest.raises(ValueError):
        Calibration(unloaded_fz_n=0)
