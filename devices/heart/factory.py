"""Build the heart-rate driver and twin from configuration mappings.

Driver options: ``url`` (or ``port``), ``baudrate``, ``sample_rate_hz`` (or ``rate``),
``window_s``, ``analysis_interval_s``, ``edge_guard_s``, ``min_window_s``, ``dedup_s``,
``max_ibi_s``, ``multi_sensor``, ``settle_s``, ``reconnect``, ``watchdog_s``,
``backoff_initial_s``, ``backoff_max_s``, ``exclusive``.

Twin options: ``transport`` (``"pty"`` or ``"tcp"``), ``port`` (TCP port, 0 = free),
``link``, ``output_format`` (or ``format``: ``"visualizer"`` or ``"plotter"``), ``bpm``,
``sample_rate_hz`` (or ``rate``), ``report_every``, ``threshold``, ``seed``, ``faults`` (a
mapping of :class:`~devices.core.FaultPlan` fields), ``ppg`` (a mapping of
:class:`~devices.heart.ppg.PpgConfig` fields), ``write_block_s`` and ``min_wake_s`` (clock time
gathered into one write, shortest real time between writes, s; see
:class:`~devices.serial_util.SerialTwin`).

Building never imports pyserial: a missing pyserial surfaces as
:class:`~devices.core.MissingDependencyError` from ``connect()``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from devices.core import Clock
from devices.heart.driver import HeartRateDriver
from devices.heart.ppg import PpgConfig
from devices.heart.twin import HeartRateTwin
from devices.serial_util import fault_plan, take_options

__all__ = ["driver_from_config", "twin_from_config"]

_DRIVER_KEYS = ("url", "baudrate", "sample_rate_hz", "window_s", "analysis_interval_s",
                "edge_guard_s", "min_window_s", "dedup_s", "max_ibi_s", "multi_sensor",
                "settle_s", "reconnect", "watchdog_s", "backoff_initial_s", "backoff_max_s",
                "exclusive")
_TWIN_KEYS = ("transport", "port", "link", "output_format", "bpm", "sample_rate_hz",
              "report_every", "threshold", "seed", "faults", "ppg", "write_block_s",
              "min_wake_s")


def driver_from_config(name: str, options: Mapping[str, Any] | None,
                       clock: Clock | None = None) -> HeartRateDriver:
    """A :class:`~devices.heart.driver.HeartRateDriver` from configuration.

    Raises
    ------
    ValueError
        On unknown options or a missing ``url``.
    """
    opts = take_options(name, options, _DRIVER_KEYS, {"port": "url", "rate": "sample_rate_hz"})
    url = opts.pop("url", None)
    if not url or not isinstance(url, str):
        raise ValueError(f"{name}: the heart-rate driver needs 'url' (serial port path or URL)")
    return HeartRateDriver(name, url, clock=clock, **opts)


def twin_from_config(name: str, options: Mapping[str, Any] | None, subject: Any = None,
                     clock: Clock | None = None) -> HeartRateTwin:
    """A :class:`~devices.heart.twin.HeartRateTwin` from configuration (not started).

    ``subject`` is accepted for a uniform factory signature; the heart rate is set by
    ``bpm`` and :meth:`~devices.heart.twin.HeartRateTwin.set_heart_rate`, not by the body.
    """
    del subject
    opts = take_options(name, options, _TWIN_KEYS,
                        {"format": "output_format", "rate": "sample_rate_hz"})
    opts["faults"] = fault_plan(opts.get("faults"))
    if isinstance(opts.get("ppg"), Mapping):
        opts["ppg"] = PpgConfig(**opts["ppg"])
    return HeartRateTwin(name, clock=clock, **opts)
