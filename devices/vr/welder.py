"""A simulated welder: traces a workpiece's seam with the VR weld gun (pure, no transport).

Behaviour of one trial (started by :meth:`SimulatedWelder.start_trial`):

1. *wait* ``start_delay_s`` with the gun at rest, ``rest_standoff_m`` in front of the seam
   start, trigger released;
2. *approach* the seam start (tip at ``standoff_m`` from the plate) in ``approach_s``;
3. *weld*: trigger pressed, the nominal tip runs along the seam polyline at ``speed_m_s``
   (with +-``speed_jitter`` slow variation); the hand adds an error to the nominal point;
4. *done*: at the end of the seam, or earlier with probability ``early_stop_prob`` (the
   stop point is drawn uniformly in ``early_stop_fraction`` of the seam length), the trigger
   is released and the gun withdraws to the rest standoff.

Hand error (plate frame, metres): an Ornstein-Uhlenbeck drift (time constant
``drift_tau_s``) plus a physiological tremor at ``tremor_hz`` with 35 % of the drift's
amplitude. Its standard deviation is

    sigma = elevation_gain[elevation] * (tremor_m + sway_gain * sway)

where ``sway`` [m] is the postural sway read from ``sway_level()`` (smoothed with time
constant ``sway_tau_s``). So the error grows with sway and is larger at high elevation.
The welder never advances a subject: :func:`subject_sway` only *reads* one.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scenes_spec.vr import quaternion_from_axes
from scenes_spec.workpieces import Workpiece

SwayLevel = Callable[[], float]


@dataclass
class WelderConfig:
    """Parameters of the simulated welder (lengths in m, times in s)."""

    speed_m_s: float = 0.005
    speed_jitter: float = 0.15
    tremor_m: float = 0.0007
    sway_gain: float = 0.3
    elevation_gain: dict[str, float] = field(default_factory=lambda: {"LE": 1.0, "HE": 1.6})
    tremor_hz: float = 9.0
    drift_tau_s: float = 0.4
    sway_tau_s: float = 0.5
    early_stop_prob: float = 0.0
    early_stop_fraction: tuple[float, float] = (0.3, 0.9)
    start_delay_s: float = 0.3
    approach_s: float = 0.5
    standoff_m: float = 0.003
    standoff_noise_m: float = 0.0005
    rest_standoff_m: float = 0.15
    push_angle_deg: float = 15.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 <= self.early_stop_prob <= 1.0:
            raise ValueError(f"early_stop_prob must lie in [0, 1], got {self.early_stop_prob}")
        lo, hi = self.early_stop_fraction
        if not 0.0 <= lo <= hi <= 1.0:
            raise ValueError("early_stop_fraction must satisfy 0 <= lo <= hi <= 1")
        if self.speed_m_s <= 0:
            raise ValueError("speed_m_s must be positive")


@dataclass(frozen=True)
class GunPose:
    """The gun tip in the plate frame and the trigger."""

    position_m: tuple[float, float, float]
    orientation_wxyz: tuple[float, float, float, float]
    trigger: bool
    phase: str


class SharedValue:
    """A float another thread sets (e.g. RMS COP from the force-plate loop) and we read."""

    def __init__(self, value: float = 0.0) -> None:
        self._value = float(value)
        self._lock = threading.Lock()

    def set(self, value: float) -> None:
        with self._lock:
            self._value = float(value)

    def __call__(self) -> float:
        with self._lock:
            return self._value


def subject_sway(subject: Any, chest_height_m: float = 1.3) -> SwayLevel:
    """Sway reader for a ``devices.subject.SimulatedSubject`` (never calls ``advance``).

    Returns ``chest_height_m * hypot(pitch, roll)`` [m]: the chest's horizontal displacement
    for the current trunk tilt (sum of the relative joint angles of each plane's state).
    Reads the subject's state without locking: a torn read only perturbs one sample.
    """

    def level() -> float:
        sag, fro = subject.sagittal, subject.frontal
        pitch = float(np.sum(sag.x[: sag.n]))
        roll = float(np.sum(fro.x[: fro.n]))
        value = chest_height_m * math.hypot(pitch, roll)
        return value if math.isfinite(value) else 0.0

    return level


class _Path:
    """Arc-length parametrisation of a polyline."""

    def __init__(self, points: np.ndarray) -> None:
        self.points = points
        seg = np.diff(points, axis=0)
        self.lengths = np.hypot(seg[:, 0], seg[:, 1])
        self.cum = np.concatenate([[0.0], np.cumsum(self.lengths)])
        self.tangents = seg / self.lengths[:, None]
        self.length = float(self.cum[-1])

    def at(self, s: float) -> tuple[np.ndarray, np.ndarray]:
        """Point and unit tangent at arc length ``s`` (clipped to the path)."""
        s = min(max(s, 0.0), self.length)
        i = int(np.clip(np.searchsorted(self.cum, s, side="right") - 1, 0, len(self.lengths) - 1))
        return self.points[i] + self.tangents[i] * (s - self.cum[i]), self.tangents[i]


class SimulatedWelder:
    """Deterministic (seeded) welder; call :meth:`step` once per scene frame."""

    def __init__(self, config: WelderConfig | None = None,
                 sway_level: SwayLevel | None = None) -> None:
        self.config = config or WelderConfig()
        self.rng = np.random.default_rng(self.config.seed)
        self.sway_level = sway_level
        self.phase = "idle"
        self.workpiece: Workpiece | None = None
        self.elevation = "LE"
        self.path: _Path | None = None
        self.s_m = 0.0
        self.stop_at_m = math.inf
        self.stopped_early = False
        self.trials = 0
        self._t_phase = 0.0
        self._drift = np.zeros(3)
        self._speed_dev = 0.0
        self._tremor_phase = 0.0
        self._sway = 0.0
        self._last = np.zeros(3)

    # ------------------------------------------------------------------ trials
    def start_trial(self, workpiece: Workpiece, elevation: str) -> None:
        """Begin welding ``workpiece`` (draws the early stop for this trial)."""
        cfg = self.config
        self.workpiece, self.elevation = workpiece, elevation
        self.path = _Path(workpiece.seam)
        self.s_m = 0.0
        self.stopped_early = bool(self.rng.random() < cfg.early_stop_prob)
        lo, hi = cfg.early_stop_fraction
        fraction = self.rng.uniform(lo, hi)
        self.stop_at_m = fraction * self.path.length if self.stopped_early else math.inf
        self.phase = "wait"
        self._t_phase = 0.0
        self._drift[:] = 0.0
        self.trials += 1

    def abort(self) -> None:
        """Stop the current trial (scene left): trigger released, gun at rest."""
        if self.phase in ("wait", "approach", "weld"):
            self.phase = "done"
            self._t_phase = 0.0

    @property
    def active(self) -> bool:
        return self.phase in ("wait", "approach", "weld")

    def set_elevation(self, elevation: str) -> None:
        self.elevation = elevation

    # ------------------------------------------------------------------ motion
    def sigma_m(self) -> float:
        """Current hand-error standard deviation [m]."""
        cfg = self.config
        gain = cfg.elevation_gain.get(self.elevation, 1.0)
        return gain * (cfg.tremor_m + cfg.sway_gain * self._sway)

    def _update_noise(self, dt: float) -> None:
        cfg = self.config
        if self.sway_level is not None:
            try:
                sway = max(float(self.sway_level()), 0.0)
            except Exception:  # a broken reader must not stop the scene
                sway = self._sway
            a = min(dt / cfg.sway_tau_s, 1.0)
            self._sway += a * (sway - self._sway)
        sigma = self.sigma_m()
        decay = math.exp(-dt / cfg.drift_tau_s)
        self._drift = (self._drift * decay
                       + sigma * math.sqrt(1 - decay**2) * self.rng.standard_normal(3))
        sdecay = math.exp(-dt / 1.0)
        kick = cfg.speed_jitter * math.sqrt(1 - sdecay**2) * self.rng.standard_normal()
        self._speed_dev = self._speed_dev * sdecay + kick
        self._tremor_phase += 2 * math.pi * cfg.tremor_hz * dt + 0.3 * math.sqrt(dt) \
            * self.rng.standard_normal()

    def _hand_error(self) -> np.ndarray:
        amp = 0.35 * self.sigma_m()
        ph = self._tremor_phase
        tremor = amp * np.array([math.sin(ph), math.sin(ph + 1.1), 0.3 * math.sin(ph + 2.3)])
        return self._drift + tremor

    def _orientation(self, tangent: np.ndarray) -> tuple[float, ...]:
        push = math.radians(self.config.push_angle_deg)
        t3 = np.array([tangent[0], tangent[1], 0.0])
        nozzle = -math.cos(push) * np.array([0.0, 0.0, 1.0]) + math.sin(push) * t3
        return quaternion_from_axes(nozzle, [0.0, 1.0, 0.0])

    def step(self, dt_s: float) -> GunPose:
        """Advance ``dt_s`` seconds and return the gun pose and trigger."""
        cfg = self.config
        dt = max(float(dt_s), 0.0)
        self._update_noise(dt)
        self._t_phase += dt
        if self.path is None:
            pose = GunPose((0.0, 0.0, cfg.rest_standoff_m), (1.0, 0.0, 0.0, 0.0), False, "idle")
            return pose
        start, t0 = self.path.at(0.0)
        rest = np.array([start[0], start[1], cfg.rest_standoff_m])
        if self.phase == "wait" and self._t_phase >= cfg.start_delay_s:
            self.phase, self._t_phase = "approach", 0.0
        if self.phase == "approach" and self._t_phase >= cfg.approach_s:
            self.phase, self._t_phase = "weld", 0.0
        trigger = False
        tangent = t0
        if self.phase in ("idle", "wait"):
            nominal = rest
        elif self.phase == "approach":
            a = min(self._t_phase / cfg.approach_s, 1.0)
            target = np.array([start[0], start[1], cfg.standoff_m])
            nominal = rest + (target - rest) * (0.5 - 0.5 * math.cos(math.pi * a))
        elif self.phase == "weld":
            self.s_m += cfg.speed_m_s * max(1.0 + self._speed_dev, 0.2) * dt
            if self.s_m >= min(self.stop_at_m, self.path.length):
                self.s_m = min(self.s_m, self.stop_at_m, self.path.length)
                self.phase, self._t_phase = "done", 0.0
            point, tangent = self.path.at(self.s_m)
            nominal = np.array([point[0], point[1], cfg.standoff_m])
            trigger = self.phase == "weld"
        else:  # done: withdraw from where the weld ended
            point, tangent = self.path.at(self.s_m)
            a = min(self._t_phase / cfg.approach_s, 1.0)
            nominal = np.array([point[0], point[1],
                                cfg.standoff_m + (cfg.rest_standoff_m - cfg.standoff_m) * a])
        pos = nominal + self._hand_error()
        if trigger:
            pos[2] = max(cfg.standoff_m + cfg.standoff_noise_m * self.rng.standard_normal()
                         + 0.2 * self._drift[2], 0.0)
        pos[2] = max(pos[2], 0.0)
        self._last = pos
        return GunPose((float(pos[0]), float(pos[1]), float(pos[2])),
                       self._orientation(tangent), trigger, self.phase)
