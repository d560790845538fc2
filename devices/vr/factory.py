"""Build the VR driver and twin from configuration mappings (e.g. a TOML ``[devices.vr]``).

Driver options: ``port``, ``host``, ``rig``, ``connect``, ``listen``, ``mode``,
``timeout_s``, ``image_timeout_s``, ``presence_timeout_s``, ``validate``, ``queue_size``,
``zenoh`` (a table of :func:`devices.zenoh_util.session_config` arguments: ``tls``,
``lease_ms``, ``multicast``, ``extra``, ``config_file``...).

Twin options: ``port``, ``host``, ``rig``, ``connect``, ``rate_hz``, ``workpiece``,
``scene``, ``elevation``, ``seed``, ``ack_delay_s``, ``validate_outgoing``, ``zenoh``,
``faults`` (a table of :class:`devices.core.FaultPlan` fields), and the welder's fields
(:class:`devices.vr.welder.WelderConfig`: ``speed_m_s``, ``tremor_m``, ``sway_gain``,
``early_stop_prob``...) either flat or under ``welder``. Unknown keys raise ``ValueError``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from devices.core import Clock, FaultPlan
from devices.vr.driver import VRDriver
from devices.vr.twin import VRSceneTwin
from devices.vr.welder import SwayLevel, WelderConfig, subject_sway

_DRIVER_KEYS = {"port", "host", "rig", "connect", "listen", "mode", "timeout_s",
                "image_timeout_s", "presence_timeout_s", "validate", "queue_size", "zenoh"}
_TWIN_KEYS = {"port", "host", "rig", "connect", "rate_hz", "workpiece", "scene", "elevation",
              "seed", "ack_delay_s", "validate_outgoing", "zenoh", "faults", "welder",
              "app_version"}
_WELDER_KEYS = {f.name for f in dataclasses.fields(WelderConfig)}


def _check_keys(name: str, options: Mapping[str, Any], allowed: set[str]) -> None:
    unknown = set(options) - allowed
    if unknown:
        raise ValueError(f"{name}: unknown option(s) {', '.join(sorted(unknown))}; "
                         f"allowed: {', '.join(sorted(allowed))}")


def driver_from_config(name: str, options: Mapping[str, Any],
                       clock: Clock | None = None) -> VRDriver:
    """A :class:`VRDriver` from ``options`` (see the module docstring)."""
    opts = dict(options)
    _check_keys(name, opts, _DRIVER_KEYS)
    zenoh_options = dict(opts.pop("zenoh", {}) or {})
    return VRDriver(name, zenoh_options=zenoh_options, clock=clock, **opts)


def twin_from_config(name: str, options: Mapping[str, Any], subject: Any = None,
                     clock: Clock | None = None,
                     sway_level: SwayLevel | None = None) -> VRSceneTwin:
    """A :class:`VRSceneTwin` from ``options``.

    ``subject`` (a ``devices.subject.SimulatedSubject`` advanced by someone else) feeds the
    welder's sway through :func:`devices.vr.welder.subject_sway`; ``sway_level`` (any
    ``() -> float`` in metres) takes precedence.
    """
    opts = dict(options)
    _check_keys(name, opts, _TWIN_KEYS | _WELDER_KEYS)
    welder_opts = dict(opts.pop("welder", {}) or {})
    _check_keys(f"{name}.welder", welder_opts, _WELDER_KEYS)
    for key in list(opts):
        if key in _WELDER_KEYS and key != "seed":
            welder_opts[key] = opts.pop(key)
    seed = int(opts.pop("seed", 0))
    welder_opts.setdefault("seed", seed)
    if "early_stop_fraction" in welder_opts:
        welder_opts["early_stop_fraction"] = tuple(welder_opts["early_stop_fraction"])
    faults = FaultPlan(**{"seed": seed, **dict(opts.pop("faults", {}) or {})})
    if sway_level is None and subject is not None:
        sway_level = subject_sway(subject)
    zenoh_options = dict(opts.pop("zenoh", {}) or {})
    return VRSceneTwin(name, welder=WelderConfig(**welder_opts), sway_level=sway_level,
                       zenoh_options=zenoh_options, clock=clock, faults=faults, **opts)
