"""Device configuration: which devices a rig has, and for each ``real`` or ``twin``.

A rig configuration is TOML (or the built-in default)::

    [devices.forceplate]
    kind = "twin"            # or "real"
    rate_hz = 1000
    [devices.imu]
    kind = "real"
    url = "/dev/ttyUSB0"

Each device family provides ``devices.<family>.factory`` with
``driver_from_config(name, options, clock=None)`` and
``twin_from_config(name, options, subject=None, clock=None)``. Families are imported lazily,
so a missing optional vendor dependency fails when that device connects, with a clear
message, not when exolab is imported.
"""

from __future__ import annotations

import importlib
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from .core import Clock, DeviceError, Driver, Twin

Kind = Literal["real", "twin"]
FAMILIES = ("forceplate", "imu", "heart", "exo", "vr")

DEFAULT_CONFIG: dict[str, dict[str, Any]] = {
    "forceplate": {"kind": "twin", "rate_hz": 1000},
    "imu": {"kind": "twin", "rate_hz": 100},
    "heart": {"kind": "twin", "sample_rate_hz": 500},
    "exo": {"kind": "twin", "interface": "virtual"},
    "vr": {"kind": "twin"},
}


class ConfigError(ValueError):
    """Bad rig configuration; the message names the file and key."""


@dataclass(frozen=True)
class DeviceConfig:
    """One configured device."""

    name: str
    family: str
    kind: Kind
    options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class RigConfig:
    """All configured devices of a rig."""

    devices: dict[str, DeviceConfig]
    source: str = "<built-in>"

    def names(self) -> list[str]:
        return list(self.devices)

    def with_kind(self, kind: Kind) -> RigConfig:
        """The same rig with every device switched to ``kind`` (``--twin``)."""
        return RigConfig({n: DeviceConfig(d.name, d.family, kind, dict(d.options))
                          for n, d in self.devices.items()}, self.source)


def parse_config(data: Mapping[str, Any], source: str = "<built-in>") -> RigConfig:
    """Validate a configuration mapping ``{"devices": {name: {kind, family?, ...}}}``."""
    devices = data.get("devices")
    if not isinstance(devices, Mapping) or not devices:
        raise ConfigError(f"{source}: needs a [devices.NAME] table for at least one device")
    out: dict[str, DeviceConfig] = {}
    for name, table in devices.items():
        if not isinstance(table, Mapping):
            raise ConfigError(f"{source}: devices.{name} must be a table")
        options = dict(table)
        family = str(options.pop("family", name))
        if family not in FAMILIES:
            raise ConfigError(f"{source}: devices.{name}.family: {family!r} is not one of "
                              f"{', '.join(FAMILIES)}")
        kind = options.pop("kind", "twin")
        if kind not in ("real", "twin"):
            raise ConfigError(f"{source}: devices.{name}.kind: {kind!r} is not 'real' or 'twin'")
        out[name] = DeviceConfig(name, family, kind, options)
    return RigConfig(out, source)


def load_config(path: Path | str | None = None) -> RigConfig:
    """Load a rig configuration file, or the built-in all-twin rig when ``path`` is None."""
    if path is None:
        return parse_config({"devices": DEFAULT_CONFIG})
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError as exc:
        raise ConfigError(f"{path}: no such configuration file") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from exc
    return parse_config(data, str(path))


def _factory(family: str):
    try:
        return importlib.import_module(f"devices.{family}.factory")
    except ImportError as exc:
        raise DeviceError(f"device family {family!r} is not available: {exc}") from exc


def build_driver(device: DeviceConfig, *, clock: Clock | None = None,
                 options: Mapping[str, Any] | None = None) -> Driver:
    """The driver of ``device`` (for a twin, ``options`` carries the twin's address)."""
    merged = {**device.options, **(options or {})}
    return _factory(device.family).driver_from_config(device.name, merged, clock=clock)


def build_twin(device: DeviceConfig, *, subject: Any = None, clock: Clock | None = None) -> Twin:
    """The twin standing in for ``device``."""
    return _factory(device.family).twin_from_config(device.name, dict(device.options),
                                                    subject=subject, clock=clock)
