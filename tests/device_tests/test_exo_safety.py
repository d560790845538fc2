"""Tests of the exoskeleton host-side limits and mode gating (devices.exo.safety)."""

from __future__ import annotations

import math

import pytest

from biomech.exo import PEAK_TORQUE_NM, PEAK_VELOCITY_RAD_S
from devices.core import DeviceError
from devices.exo.codec import (
    ControllerState,
    ControllerStatus,
    FaultCode,
    HostGains,
    Leg,
    LegTelemetry,
    Mode,
)
from devices.exo.safety import HARDWARE_MAXIMA, CommandRefused, ExoLimits, ModeGate


def _status(state: ControllerState = ControllerState.DISABLED, mode: Mode = Mode.OFF,
            fault: FaultCode = FaultCode.NONE) -> ControllerStatus:
    return ControllerStatus(state, mode, fault, 0.01, 35.0)


DISABLED = _status()
ENABLED_OFF = _status(ControllerState.ENABLED)
FAULTED = _status(ControllerState.FAULT, fault=FaultCode.OVER_VELOCITY)


# --------------------------------------------------------------------------- limits
def test_default_limits_are_the_hardware_peaks() -> None:
    limits = ExoLimits()
    assert limits.max_torque_nm == PEAK_TORQUE_NM == 35.0
    assert limits.max_velocity_rad_s == PEAK_VELOCITY_RAD_S == 16.2


def test_limits_can_be_lowered() -> None:
    limits = ExoLimits(max_torque_nm=20.0, max_velocity_rad_s=5.0, max_k_r=80.0, max_gamma=0.5)
    assert limits.max_torque_nm == 20.0 and limits.max_k_r == 80.0


@pytest.mark.parametrize("name", sorted(HARDWARE_MAXIMA))
def test_limits_above_hardware_raise_naming_the_field(name: str) -> None:
    with pytest.raises(ValueError, match=name):
        ExoLimits(**{name: HARDWARE_MAXIMA[name] * 1.01 + 0.01})


@pytest.mark.parametrize("value", [-1.0, math.nan, math.inf])
def test_limits_must_be_finite_and_non_negative(value: float) -> None:
    with pytest.raises(ValueError, match="max_torque_nm"):
        ExoLimits(max_torque_nm=value)


def test_limits_from_dict_rejects_unknown_keys() -> None:
    assert ExoLimits.from_dict({"max_torque_nm": 30}).max_torque_nm == 30
    with pytest.raises(ValueError, match="max_torqe_nm"):
        ExoLimits.from_dict({"max_torqe_nm": 30})


@pytest.mark.parametrize(("gains", "parameter"), [
    (HostGains(k_r=201.0), "k_r"),
    (HostGains(k_p=500.0), "k_p"),
    (HostGains(k_d=11.0), "k_d"),
    (HostGains(gamma=1.2), "gamma"),
    (HostGains(k_r=-1.0), "k_r"),
    (HostGains(k_d=math.nan), "k_d"),
])
def test_out_of_range_gains_are_refused(gains: HostGains, parameter: str) -> None:
    with pytest.raises(CommandRefused) as info:
        ExoLimits().check_gains(gains)
    assert info.value.parameter == parameter
    assert parameter in str(info.value)
    assert isinstance(info.value, DeviceError)


def test_lowered_gain_limit_is_enforced_and_named() -> None:
    limits = ExoLimits(max_k_r=60.0)
    limits.check_gains(HostGains(k_r=60.0))
    with pytest.raises(CommandRefused, match=r"k_r.*60 N m/rad"):
        limits.check_gains(HostGains(k_r=61.0))


def test_torque_and_velocity_limits_are_refused_above_the_configured_limit() -> None:
    limits = ExoLimits(max_torque_nm=25.0)
    limits.check_torque_limit(25.0)
    with pytest.raises(CommandRefused) as info:
        limits.check_torque_limit(30.0)
    assert info.value.parameter == "torque_limit" and "25 N m" in str(info.value)
    with pytest.raises(CommandRefused, match="torque_limit"):
        ExoLimits().check_torque_limit(35.5)
    with pytest.raises(CommandRefused, match="velocity_limit"):
        ExoLimits().check_velocity_limit(17.0)


def test_telemetry_monitor() -> None:
    limits = ExoLimits(max_velocity_rad_s=5.0)
    ok = LegTelemetry(Leg.LEFT, 0.1, 4.9, -5.0, -5.0, 30.0)
    fast = LegTelemetry(Leg.LEFT, 0.1, -5.5, -5.0, -5.0, 30.0)
    strong = LegTelemetry(Leg.RIGHT, 0.1, 0.0, -20.0, -23.0, 30.0)
    assert limits.telemetry_violation(ok, 20.0) is None
    trip = limits.telemetry_violation(fast, 20.0)
    assert trip is not None and trip[0] == FaultCode.OVER_VELOCITY
    trip = limits.telemetry_violation(strong, 20.0)
    assert trip is not None and trip[0] == FaultCode.OVER_TORQUE and "right" in trip[1]


# --------------------------------------------------------------------------- mode gating
def test_off_is_always_allowed() -> None:
    gate = ModeGate("stance")
    for status in (None, DISABLED, ENABLED_OFF, FAULTED,
                   _status(ControllerState.ENABLED, Mode.STIFFNESS)):
        gate.check_mode(Mode.OFF, status)


def test_enable_requires_mode_off_and_no_fault() -> None:
    gate = ModeGate()
    gate.check_enable(DISABLED)
    with pytest.raises(CommandRefused, match="clear the fault"):
        gate.check_enable(FAULTED)
    with pytest.raises(CommandRefused, match="mode off"):
        gate.check_enable(_status(ControllerState.ENABLED, Mode.STIFFNESS))
    with pytest.raises(CommandRefused, match="no status"):
        gate.check_enable(None)


def test_no_active_mode_while_faulted_or_disabled() -> None:
    gate = ModeGate()
    for mode in (Mode.TRANSPARENT, Mode.STIFFNESS, Mode.PD_GRAVITY):
        with pytest.raises(CommandRefused, match="fault") as info:
            gate.check_mode(mode, FAULTED)
        assert info.value.parameter == "mode"
        with pytest.raises(CommandRefused, match="enable"):
            gate.check_mode(mode, DISABLED)
        gate.check_mode(mode, ENABLED_OFF)


def test_no_direct_switch_between_torque_modes() -> None:
    gate = ModeGate()
    stiff = _status(ControllerState.ENABLED, Mode.STIFFNESS)
    with pytest.raises(CommandRefused, match="direct switch"):
        gate.check_mode(Mode.PD_GRAVITY, stiff)
    gate.check_mode(Mode.TRANSPARENT, stiff)
    gate.check_mode(Mode.STIFFNESS, stiff)
    gate.check_mode(Mode.PD_GRAVITY, _status(ControllerState.ENABLED, Mode.TRANSPARENT))


def test_gait_restricts_torque_modes() -> None:
    with pytest.raises(CommandRefused, match="gait stance"):
        ModeGate("stance").check_mode(Mode.PD_GRAVITY, ENABLED_OFF)
    with pytest.raises(CommandRefused, match="gait kneeling"):
        ModeGate("kneeling").check_mode(Mode.STIFFNESS, ENABLED_OFF)
    ModeGate("stance").check_mode(Mode.STIFFNESS, ENABLED_OFF)
    ModeGate("kneeling").check_mode(Mode.PD_GRAVITY, ENABLED_OFF)
    ModeGate("kneeling").check_mode(Mode.TRANSPARENT, ENABLED_OFF)
    with pytest.raises(ValueError, match="gait"):
        ModeGate("sitting")  # type: ignore[arg-type]


def test_clear_requires_disabled_mode_off() -> None:
    gate = ModeGate()
    gate.check_clear(FAULTED)
    with pytest.raises(CommandRefused, match="disable"):
        gate.check_clear(_status(ControllerState.ENABLED, Mode.STIFFNESS))
