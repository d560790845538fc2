"""Build the exoskeleton driver and twin from configuration tables.

Driver options (all optional): ``interface`` (python-can interface, default ``socketcan``),
``channel`` (default ``can0``), ``bitrate`` (bit/s, default 1 000 000), ``limits`` (a table of
:class:`~devices.exo.safety.ExoLimits` fields), ``gait`` (``stance``/``kneeling``),
``ack_timeout_s``, ``heartbeat_hz``, ``connect_timeout_s``, ``silence_timeout_s``,
``bus_kwargs`` (extra ``can.Bus`` arguments).

Twin options (all optional): ``interface`` (default ``virtual``), ``channel`` (default a
unique name), ``bus_kwargs``, ``advance_subject``, ``faults`` (a table of
:class:`~devices.core.FaultPlan` fields) and every :class:`~devices.exo.twin.ControllerConfig`
field (``loop_hz``, ``telemetry_hz``, ``watchdog_timeout_s``, ``over_temperature_c``...).

Unknown keys raise ``ValueError`` (a typo in a safety setting must not pass silently).
Building never imports a vendor backend: a missing one fails at ``connect()`` with
:class:`~devices.core.MissingDependencyError`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from devices.core import Clock, FaultPlan

from .driver import ExoDriver
from .safety import ExoLimits

if TYPE_CHECKING:  # the twin (and the simulated body) load only when a twin is built
    from devices.subject import SimulatedSubject

    from .twin import ExoControllerTwin

__all__ = ["DRIVER_OPTIONS", "TWIN_BASE_OPTIONS", "driver_from_config", "twin_from_config"]

DRIVER_OPTIONS = frozenset({"interface", "channel", "bitrate", "limits", "gait",
                            "ack_timeout_s", "heartbeat_hz", "connect_timeout_s",
                            "silence_timeout_s", "bus_kwargs"})
TWIN_BASE_OPTIONS = frozenset({"interface", "channel", "bus_kwargs", "advance_subject",
                               "faults"})
"""Twin options besides the :class:`~devices.exo.twin.ControllerConfig` fields."""


def _check_keys(kind: str, name: str, options: dict[str, Any], allowed: frozenset[str]) -> None:
    unknown = sorted(set(options) - allowed)
    if unknown:
        raise ValueError(f"exo {kind} {name!r}: unknown option(s) {', '.join(unknown)}; "
                         f"known: {', '.join(sorted(allowed))}")


def driver_from_config(name: str, options: dict[str, Any] | None = None,
                       clock: Clock | None = None) -> ExoDriver:
    """An :class:`ExoDriver` from a configuration table (see the module docstring)."""
    options = dict(options or {})
    _check_keys("driver", name, options, DRIVER_OPTIONS)
    bitrate = options.get("bitrate", 1_000_000)
    return ExoDriver(
        name,
        interface=str(options.get("interface", "socketcan")),
        channel=str(options.get("channel", "can0")),
        bitrate=None if bitrate is None else int(bitrate),
        limits=ExoLimits.from_dict(options.get("limits")),
        gait=options.get("gait"),
        ack_timeout_s=float(options.get("ack_timeout_s", 0.25)),
        heartbeat_hz=float(options.get("heartbeat_hz", 50.0)),
        connect_timeout_s=float(options.get("connect_timeout_s", 1.0)),
        silence_timeout_s=float(options.get("silence_timeout_s", 0.2)),
        bus_kwargs=dict(options.get("bus_kwargs") or {}),
        clock=clock,
    )


def twin_from_config(name: str, options: dict[str, Any] | None = None,
                     subject: SimulatedSubject | None = None,
                     clock: Clock | None = None) -> ExoControllerTwin:
    """An :class:`ExoControllerTwin` from a configuration table (see the module docstring)."""
    from dataclasses import fields

    from .twin import ControllerConfig, ExoControllerTwin

    options = dict(options or {})
    config_fields = frozenset(f.name for f in fields(ControllerConfig))
    _check_keys("twin", name, options, TWIN_BASE_OPTIONS | config_fields)
    config = ControllerConfig(**{k: v for k, v in options.items() if k in config_fields})
    faults = options.get("faults")
    plan = FaultPlan(**faults) if isinstance(faults, dict) else faults
    return ExoControllerTwin(
        name,
        channel=options.get("channel"),
        interface=str(options.get("interface", "virtual")),
        bus_kwargs=dict(options.get("bus_kwargs") or {}),
        subject=subject,
        advance_subject=bool(options.get("advance_subject", True)),
        config=config,
        clock=clock,
        faults=plan,
    )
