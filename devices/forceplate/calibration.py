"""Per-channel scale and offset of the six plate channels, and tare (software zero).

Each channel ``i`` of (Fx, Fy, Fz, Mx, My, Mz), plate frame::

    calibrated_i = scale_i * raw_i - offset_i

``scale`` converts what the bridge sends to N or N m (1 for an SDK bridge that already sends
calibrated channels; ``N/V / gain`` for a DAQ sending amplifier volts). ``offset`` is the
unloaded baseline in N or N m, set by :meth:`Calibration.tare` from the mean of an unloaded
window. The Bertec manual advises removing a software baseline even after the hardware
autozero; tare at session start with nobody on the plate, and record the offsets (every tare
is kept in :attr:`Calibration.history`).

Tare refuses (:class:`TareError`) when the window does not look unloaded: ``|mean Fz|``
(scaled, before offsets) must be below ``unloaded_fz_n`` and the standard deviation of Fz
below ``max_fz_std_n``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from devices.core import DeviceError
from scenes_spec.forceplate_wire import CHANNEL_NAMES

__all__ = ["Calibration", "TareError", "TareRecord"]


class TareError(DeviceError):
    """Tare refused: the plate looks loaded or the window is too short or too noisy."""


@dataclass(frozen=True)
class TareRecord:
    """One accepted tare: when, over how many samples, the offsets and the window's spread."""

    time_ns: int
    samples: int
    offsets: tuple[float, ...]
    fz_mean_n: float
    fz_std_n: float

    def to_dict(self) -> dict[str, Any]:
        return {"time_ns": self.time_ns, "samples": self.samples,
                "offsets": dict(zip(CHANNEL_NAMES, self.offsets, strict=True)),
                "fz_mean_n": self.fz_mean_n, "fz_std_n": self.fz_std_n}


def _six(name: str, values: Any) -> np.ndarray:
    arr = np.asarray(values, dtype=float).reshape(-1)
    if arr.shape != (6,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} needs 6 finite values (Fx, Fy, Fz, Mx, My, Mz), got {values!r}")
    return arr


@dataclass
class Calibration:
    """Scale and offset per channel, with the tare logic.

    Parameters
    ----------
    scale : 6 floats
        Multiplier per channel (N or N m per wire unit).
    offset : 6 floats
        Baseline subtracted after scaling, N or N m.
    unloaded_fz_n : float
        Tare refuses when ``|mean scaled Fz| >= unloaded_fz_n`` (N).
    max_fz_std_n : float
        Tare refuses when the standard deviation of scaled Fz exceeds this (N).
    min_samples : int
        Tare refuses shorter windows.
    """

    scale: np.ndarray = field(default_factory=lambda: np.ones(6))
    offset: np.ndarray = field(default_factory=lambda: np.zeros(6))
    unloaded_fz_n: float = 20.0
    max_fz_std_n: float = 5.0
    min_samples: int = 20
    history: list[TareRecord] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.scale = _six("scale", self.scale)
        self.offset = _six("offset", self.offset)
        if self.unloaded_fz_n <= 0 or self.max_fz_std_n <= 0 or self.min_samples < 2:
            raise ValueError("unloaded_fz_n and max_fz_std_n must be > 0, min_samples >= 2")
        self._cache()

    def _cache(self) -> None:
        self._pairs = tuple(zip(self.scale.tolist(), self.offset.tolist(), strict=True))

    def apply(self, raw: tuple[float, ...] | list[float]) -> tuple[float, ...]:
        """Calibrate one sample of six raw channels (pure Python, per-frame fast path)."""
        return tuple(s * r - o for (s, o), r in zip(self._pairs, raw, strict=True))

    def apply_array(self, raw: np.ndarray) -> np.ndarray:
        """Calibrate an ``(n, 6)`` array."""
        return np.asarray(raw, dtype=float) * self.scale - self.offset

    def scaled(self, raw: np.ndarray) -> np.ndarray:
        """Scale without removing offsets (what the unloaded check looks at)."""
        return np.asarray(raw, dtype=float) * self.scale

    def check_unloaded(self, raw_window: np.ndarray) -> tuple[float, float]:
        """Raise :class:`TareError` unless ``raw_window`` (n, 6) looks unloaded.

        Returns
        -------
        (fz_mean_n, fz_std_n) : floats
            Of the scaled Fz channel.
        """
        window = np.asarray(raw_window, dtype=float).reshape(-1, 6)
        n = window.shape[0]
        if n < self.min_samples:
            raise TareError(f"tare needs at least {self.min_samples} samples, got {n}")
        if not np.all(np.isfinite(window)):
            raise TareError("tare window contains non-finite samples")
        fz = window[:, 2] * self.scale[2]
        mean, std = float(fz.mean()), float(fz.std())
        if abs(mean) >= self.unloaded_fz_n:
            raise TareError(
                f"plate is loaded (mean Fz {mean:.1f} N, limit {self.unloaded_fz_n:g} N): "
                "ask the subject to step off the plate before taring")
        if std > self.max_fz_std_n:
            raise TareError(
                f"plate is not still (Fz standard deviation {std:.2f} N, limit "
                f"{self.max_fz_std_n:g} N): make sure nothing touches the plate, then tare")
        return mean, std

    def tare(self, raw_window: np.ndarray, time_ns: int = 0) -> TareRecord:
        """Set the offsets to the mean of an unloaded window of raw samples (n, 6).

        Raises
        ------
        TareError
            When the window looks loaded or moving (see :meth:`check_unloaded`); the
            previous offsets stay in force.
        """
        window = np.asarray(raw_window, dtype=float).reshape(-1, 6)
        fz_mean, fz_std = self.check_unloaded(window)
        self.offset = (window * self.scale).mean(axis=0)
        self._cache()
        record = TareRecord(int(time_ns), int(window.shape[0]),
                            tuple(float(v) for v in self.offset), fz_mean, fz_std)
        self.history.append(record)
        return record

    def to_dict(self) -> dict[str, Any]:
        """Scale, offsets and tare history, JSON-ready (for a session attachment)."""
        return {
            "channels": list(CHANNEL_NAMES),
            "scale": self.scale.tolist(),
            "offset": self.offset.tolist(),
            "unloaded_fz_n": self.unloaded_fz_n,
            "max_fz_std_n": self.max_fz_std_n,
            "history": [record.to_dict() for record in self.history],
        }
