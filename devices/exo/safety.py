"""Host-side safety layer of the exoskeleton: limits and mode gating (pure, no I/O).

This is the first of the safety layers (``DESIGN.md``): the host refuses what it must never
send. The controller repeats the essential checks (its own gating, clamps and watchdog), and the
DBC ranges refuse out-of-range values at encoding, so each layer stands on its own.

Limits (:class:`ExoLimits`)
---------------------------
Every limit defaults to the hardware (or protocol) maximum and may be configured *lower*, never
higher: torque 35 N m per leg and speed 16.2 rad/s (``biomech.exo``), and the gain ranges of
the protocol (:data:`GAIN_MAXIMA`). A value above the maximum, negative or not finite raises
``ValueError`` naming the field.

Mode gating (:class:`ModeGate`)
-------------------------------
* ``off`` (zero torque) is always allowed, in every state.
* Enabling requires the controller to report mode ``off`` and no latched fault.
* A mode other than ``off`` requires an enabled controller and no latched fault.
* Switching directly between the two torque-producing modes (stiffness <-> pd_gravity) is
  refused: pass through ``off`` or ``transparent`` first.
* With a configured gait, ``stiffness`` is for ``stance`` only and ``pd_gravity`` for
  ``kneeling`` only.
* Clearing a fault requires the drive disabled with mode ``off``.

Every refusal raises :class:`CommandRefused` (a :class:`devices.core.DeviceError`) naming the
parameter, the value and the limit or rule.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Literal

from biomech.exo import PEAK_TORQUE_NM, PEAK_VELOCITY_RAD_S
from devices.core import DeviceError

from .codec import ControllerState, ControllerStatus, FaultCode, HostGains, LegTelemetry, Mode

__all__ = [
    "GAIN_MAXIMA",
    "HARDWARE_MAXIMA",
    "CommandRefused",
    "ExoLimits",
    "Gait",
    "ModeGate",
]

Gait = Literal["stance", "kneeling"]

GAIN_MAXIMA: dict[str, float] = {"k_r": 200.0, "k_p": 200.0, "k_d": 10.0, "gamma": 1.0}
"""Protocol maxima of the gains (the ``HostGains`` ranges of ``exo.dbc``): k_r, k_p [N m/rad],
k_d [N m s/rad], gamma [-]."""

_UNITS = {"k_r": "N m/rad", "k_p": "N m/rad", "k_d": "N m s/rad", "gamma": "",
          "torque_limit": "N m", "velocity_limit": "rad/s", "max_torque_nm": "N m",
          "max_velocity_rad_s": "rad/s"}

HARDWARE_MAXIMA: dict[str, float] = {
    "max_torque_nm": PEAK_TORQUE_NM,
    "max_velocity_rad_s": PEAK_VELOCITY_RAD_S,
    "max_k_r": GAIN_MAXIMA["k_r"],
    "max_k_p": GAIN_MAXIMA["k_p"],
    "max_k_d": GAIN_MAXIMA["k_d"],
    "max_gamma": GAIN_MAXIMA["gamma"],
}
"""Upper bound of every :class:`ExoLimits` field."""


class CommandRefused(DeviceError):  # noqa: N818 - the project's established name
    """A command was refused (host limits, mode gating, or the controller itself).

    Attributes
    ----------
    parameter : str
        What was refused (``k_r``, ``torque_limit``, ``mode``, ``enable``...).
    value : object
        The refused value.
    limit : object
        The limit or the rule that refused it.
    """

    def __init__(self, parameter: str, value: object, limit: object, reason: str) -> None:
        super().__init__(f"refused {parameter} = {value}: {reason} (limit: {limit})")
        self.parameter = parameter
        self.value = value
        self.limit = limit
        self.reason = reason


def _fmt(name: str, value: float) -> str:
    unit = _UNITS.get(name, "")
    return f"{value:g} {unit}".strip()


@dataclass(frozen=True)
class ExoLimits:
    """Host-side limits; each may be configured lower than, never above, the hardware maximum.

    Parameters
    ----------
    max_torque_nm : float
        Per-leg torque limit sent to the controller, N m (at most 35).
    max_velocity_rad_s : float
        Knee speed at which the controller trips over_velocity, rad/s (at most 16.2).
    max_k_r, max_k_p : float
        Upper bounds of the stiffness and proportional gains, N m/rad (at most 200).
    max_k_d : float
        Upper bound of the derivative gain, N m s/rad (at most 10).
    max_gamma : float
        Upper bound of the gravity-compensation weight (at most 1).
    torque_margin_nm : float
        Host-side monitor: a measured torque above ``max_torque_nm + torque_margin_nm`` is a
        fault, N m.

    Raises
    ------
    ValueError
        A field is negative, not finite, or above its hardware maximum; the message names it.
    """

    max_torque_nm: float = PEAK_TORQUE_NM
    max_velocity_rad_s: float = PEAK_VELOCITY_RAD_S
    max_k_r: float = GAIN_MAXIMA["k_r"]
    max_k_p: float = GAIN_MAXIMA["k_p"]
    max_k_d: float = GAIN_MAXIMA["k_d"]
    max_gamma: float = GAIN_MAXIMA["gamma"]
    torque_margin_nm: float = 2.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"ExoLimits.{f.name} must be a number, got {value!r}")
            if not math.isfinite(value) or value < 0:
                raise ValueError(f"ExoLimits.{f.name} must be finite and >= 0, got {value}")
            ceiling = HARDWARE_MAXIMA.get(f.name)
            if ceiling is not None and value > ceiling:
                raise ValueError(
                    f"ExoLimits.{f.name} = {value:g} exceeds the hardware maximum {ceiling:g}; "
                    "limits may only be configured lower")

    @classmethod
    def from_dict(cls, options: dict[str, float] | None) -> ExoLimits:
        """Build from a configuration table; unknown keys raise ``ValueError``."""
        options = dict(options or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ValueError(f"unknown exoskeleton limit(s): {', '.join(unknown)}; "
                             f"known: {', '.join(sorted(known))}")
        return cls(**options)

    # ------------------------------------------------------------------ checks
    def gain_maxima(self) -> dict[str, float]:
        return {"k_r": self.max_k_r, "k_p": self.max_k_p, "k_d": self.max_k_d,
                "gamma": self.max_gamma}

    def check_gains(self, gains: HostGains) -> None:
        """Refuse any gain outside ``[0, max]`` (or not finite)."""
        for name, ceiling in self.gain_maxima().items():
            value = getattr(gains, name)
            if not math.isfinite(value) or value < 0:
                raise CommandRefused(name, value, f"[0, {_fmt(name, ceiling)}]",
                                     "gains must be finite and non-negative")
            if value > ceiling:
                raise CommandRefused(name, _fmt(name, value), _fmt(name, ceiling),
                                     f"{name} above its configured limit")

    def check_torque_limit(self, torque_nm: float) -> None:
        """Refuse a per-leg torque limit outside ``[0, max_torque_nm]``."""
        if not math.isfinite(torque_nm) or torque_nm < 0:
            raise CommandRefused("torque_limit", torque_nm, _fmt("torque_limit",
                                 self.max_torque_nm), "must be finite and non-negative")
        if torque_nm > self.max_torque_nm:
            raise CommandRefused("torque_limit", _fmt("torque_limit", torque_nm),
                                 _fmt("torque_limit", self.max_torque_nm),
                                 "above the configured torque limit (hardware peak "
                                 f"{PEAK_TORQUE_NM:g} N m)")

    def check_velocity_limit(self, velocity_rad_s: float) -> None:
        """Refuse a velocity trip threshold outside ``[0, max_velocity_rad_s]``."""
        if not math.isfinite(velocity_rad_s) or velocity_rad_s < 0:
            raise CommandRefused("velocity_limit", velocity_rad_s,
                                 _fmt("velocity_limit", self.max_velocity_rad_s),
                                 "must be finite and non-negative")
        if velocity_rad_s > self.max_velocity_rad_s:
            raise CommandRefused("velocity_limit", _fmt("velocity_limit", velocity_rad_s),
                                 _fmt("velocity_limit", self.max_velocity_rad_s),
                                 "above the configured velocity limit")

    def telemetry_violation(self, telemetry: LegTelemetry,
                            torque_limit_nm: float) -> tuple[FaultCode, str] | None:
        """Host-side monitor: the fault code and a description of a limit crossed, or None.

        ``torque_limit_nm`` is the limit in force (the measured torque may exceed it by
        ``torque_margin_nm``); the knee speed may not exceed ``max_velocity_rad_s``.
        """
        speed = abs(telemetry.knee_velocity_rad_s)
        if speed > self.max_velocity_rad_s:
            return FaultCode.OVER_VELOCITY, (
                f"{telemetry.leg.name.lower()} knee speed {speed:.2f} rad/s above "
                f"{self.max_velocity_rad_s:g} rad/s")
        torque = abs(telemetry.torque_measured_nm)
        ceiling = min(torque_limit_nm, self.max_torque_nm) + self.torque_margin_nm
        if torque > ceiling:
            return FaultCode.OVER_TORQUE, (
                f"{telemetry.leg.name.lower()} measured torque {torque:.2f} N m above "
                f"{ceiling:g} N m")
        return None


@dataclass(frozen=True)
class ModeGate:
    """Which mode changes are allowed, given the controller's last status.

    Parameters
    ----------
    gait : {"stance", "kneeling"} or None
        When set, ``stiffness`` is allowed only for stance and ``pd_gravity`` only for kneeling.
    """

    gait: Gait | None = None

    def __post_init__(self) -> None:
        if self.gait not in (None, "stance", "kneeling"):
            raise ValueError(f"gait must be 'stance', 'kneeling' or None, got {self.gait!r}")

    @staticmethod
    def _require(status: ControllerStatus | None, parameter: str, value: object) -> \
            ControllerStatus:
        if status is None:
            raise CommandRefused(parameter, value, "a controller status",
                                 "no status received from the controller yet")
        return status

    def check_enable(self, status: ControllerStatus | None) -> None:
        """Enabling: controller reporting mode off and no latched fault."""
        st = self._require(status, "enable", True)
        if st.state == ControllerState.FAULT:
            raise CommandRefused("enable", True, f"fault {st.fault.name.lower()} latched",
                                 "clear the fault first")
        if st.mode != Mode.OFF:
            raise CommandRefused("enable", True, "mode off",
                                 f"enabling requires mode off first (mode is "
                                 f"{st.mode.law_name})")

    def check_mode(self, target: Mode, status: ControllerStatus | None) -> None:
        """Changing the mode to ``target`` (``off`` is always allowed)."""
        target = Mode(target)
        if target == Mode.OFF:
            return
        st = self._require(status, "mode", target.law_name)
        if st.state == ControllerState.FAULT:
            raise CommandRefused("mode", target.law_name, f"fault {st.fault.name.lower()} "
                                 "latched", "no active mode while a fault is latched")
        if st.state != ControllerState.ENABLED:
            raise CommandRefused("mode", target.law_name, "enabled controller",
                                 "enable the drive (with mode off) first")
        if target.applies_torque and st.mode.applies_torque and st.mode != target:
            raise CommandRefused("mode", target.law_name, "off or transparent in between",
                                 f"no direct switch from {st.mode.law_name}")
        if self.gait is not None:
            allowed = {"stance": Mode.STIFFNESS, "kneeling": Mode.PD_GRAVITY}[self.gait]
            if target.applies_torque and target != allowed:
                raise CommandRefused("mode", target.law_name, f"{allowed.law_name} for "
                                     f"{self.gait}", f"mode not allowed for gait {self.gait}")

    def check_clear(self, status: ControllerStatus | None) -> None:
        """Clearing a fault: drive disabled with mode off."""
        st = self._require(status, "clear_faults", True)
        if st.state == ControllerState.ENABLED or st.mode != Mode.OFF:
            raise CommandRefused("clear_faults", True, "disabled with mode off",
                                 "disable the drive first")
