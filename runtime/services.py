"""Device services: a driver behind the bus (samples out, commands in, presence).

A :class:`DeviceService` starts a driver with a sink that publishes its samples on the bus
and declares the device's liveliness token. Samples are published one bus message per sample
(the recorder and the safety monitor see them individually, with their own times).

:class:`ExoService` also serves the exoskeleton's commands as queryables
(``exolab/<rig>/exo/cmd/<command>``): ``apply`` (mode, gains and torque limit of a trial,
acknowledged with the controller's applied state) and ``zero`` (zero torque; always
answered). The engine reaches the device only through these.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import math
from typing import Any

from devices.core import DeviceError, Driver, Sample

from .bus import Bus


def _plain(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, enum.Enum):
        return value.name.lower()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


class DeviceService:
    """Run ``driver`` and publish its samples on ``bus``."""

    def __init__(self, name: str, driver: Driver, bus: Bus) -> None:
        self.name = name
        self.driver = driver
        self.bus = bus
        self.published = 0
        self.failed = 0

    def _sink(self, sample: Sample) -> None:
        try:
            self.bus.publish_sample(sample)
            self.published += 1
        except Exception:
            self.failed += 1

    def start(self) -> None:
        self.driver.connect()
        self.driver.configure()
        self.driver.start(self._sink)
        self.bus.announce(self.name)

    def stop(self) -> None:
        with contextlib.suppress(DeviceError, OSError):
            self.driver.stop()
        with contextlib.suppress(DeviceError, OSError):
            self.driver.close()


class ExoService(DeviceService):
    """The exoskeleton's service: telemetry out, ``apply`` / ``zero`` commands in."""

    def start(self) -> None:
        super().start()
        self.bus.serve(self.name, "apply", self._apply)
        self.bus.serve(self.name, "zero", self._zero)
        self.bus.serve(self.name, "clear", self._clear)

    def zero_now(self) -> dict[str, Any]:
        """Zero torque through the driver (never raises)."""
        state = self.driver.zero_torque()  # type: ignore[attr-defined]
        return {"ok": True, "applied": _plain(state)}

    def _zero(self, request: Any) -> dict[str, Any]:
        return self.zero_now()

    def _clear(self, request: Any) -> dict[str, Any]:
        """Clear a latched fault (refused by the controller while its cause lasts)."""
        try:
            state = self.driver.clear_faults()  # type: ignore[attr-defined]
        except (DeviceError, ValueError) as exc:
            return {"ok": False, "error": str(exc)}
        return {"ok": True, "applied": _plain(state)}

    def _apply(self, request: Any) -> dict[str, Any]:
        """``{mode, torque_limit_nm, gains: {k_r|k_p,k_d,gamma}}`` -> acknowledged state."""
        drv = self.driver
        mode = str(request.get("mode", "off"))
        try:
            drv.zero_torque()  # type: ignore[attr-defined]
            if mode == "off":
                return {"ok": True, "applied": _plain(drv.zero_torque())}  # type: ignore[attr-defined]
            state = drv.clear_faults() if _faulted(drv) else None  # type: ignore[attr-defined]
            drv.set_torque_limit(float(request.get("torque_limit_nm", 35.0)))  # type: ignore[attr-defined]
            gains = {k: float(v) for k, v in (request.get("gains") or {}).items()}
            if gains:
                drv.set_gains(**gains)  # type: ignore[attr-defined]
            drv.enable()  # type: ignore[attr-defined]
            state = drv.set_mode(mode)  # type: ignore[attr-defined]
            return {"ok": True, "applied": _plain(state)}
        except (DeviceError, ValueError) as exc:
            with contextlib.suppress(Exception):
                drv.zero_torque()  # type: ignore[attr-defined]
            return {"ok": False, "error": str(exc)}


def _faulted(driver: Any) -> bool:
    status = getattr(driver, "last_status", None)
    state = getattr(status, "state", None)
    return getattr(state, "name", "") == "FAULT"
