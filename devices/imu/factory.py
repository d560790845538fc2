"""Build the IMU driver and twin from configuration mappings (e.g. a rig TOML table).

Driver options: ``url`` (or ``port``: the serial port path or pyserial URL), ``baudrate``
(int, or ``"auto"``/None to probe 921600, 460800, 230400, 115200), ``probe_bauds``,
``rate_hz`` (or ``rate``), ``generation`` (``"auto"``, ``"v0"``, ``"v1"``), ``sensor_id``,
``transmit_mask``, ``ack_timeout_s``, ``ack_retries``, ``settle_s``, ``acc_sign``,
``allow_any_rate``, ``reconnect``, ``watchdog_s``, ``backoff_initial_s``,
``backoff_max_s``, ``exclusive``.

Twin options: ``transport`` (``"pty"`` or ``"tcp"``), ``port`` (TCP port, 0 = free),
``link`` (pty symlink path), ``generation``, ``rate_hz`` (or ``rate``; power-on rate),
``transmit_mask``, ``sensor_id``, ``model``, ``firmware``, ``serial_number``,
``start_streaming``, ``baudrate`` (emulated line rate), ``silent``, ``acc_noise_mps2``,
``gyr_noise_rads``, ``gyr_bias_rads``, ``acc_sign``, ``seed``, ``faults`` (a mapping of
:class:`~devices.core.FaultPlan` fields), ``source`` (``"quiet"``: quiet-stance model, the
default without a subject; ``"subject"``: a private
:class:`~devices.subject.SimulatedSubject`), ``write_block_s`` and ``min_wake_s`` (clock time
gathered into one write, shortest real time between writes, s; see
:class:`~devices.serial_util.SerialTwin`).

Building never touches hardware nor imports pyserial: a missing pyserial surfaces as
:class:`~devices.core.MissingDependencyError` from ``connect()``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from devices.core import Clock
from devices.imu.driver import ImuDriver
from devices.imu.twin import ChestSource, ImuTwin, QuietStanceSource, SubjectChestSource
from devices.serial_util import fault_plan, take_options

__all__ = ["driver_from_config", "twin_from_config"]

_DRIVER_KEYS = ("url", "baudrate", "probe_bauds", "rate_hz", "generation", "sensor_id",
                "transmit_mask", "ack_timeout_s", "ack_retries", "settle_s", "acc_sign",
                "allow_any_rate", "reconnect", "watchdog_s", "backoff_initial_s",
                "backoff_max_s", "exclusive")
_TWIN_KEYS = ("transport", "port", "link", "generation", "rate_hz", "transmit_mask",
              "sensor_id", "model", "firmware", "serial_number", "start_streaming", "baudrate",
              "silent", "acc_noise_mps2", "gyr_noise_rads", "gyr_bias_rads", "acc_sign", "seed",
              "faults", "source", "write_block_s", "min_wake_s")


def driver_from_config(name: str, options: Mapping[str, Any] | None,
                       clock: Clock | None = None) -> ImuDriver:
    """An :class:`~devices.imu.driver.ImuDriver` from configuration (see the module docstring).

    Raises
    ------
    ValueError
        On unknown options or a missing ``url``.
    """
    opts = take_options(name, options, _DRIVER_KEYS, {"port": "url", "rate": "rate_hz"})
    url = opts.pop("url", None)
    if not url or not isinstance(url, str):
        raise ValueError(f"{name}: the IMU driver needs 'url' (serial port path or URL)")
    if opts.get("baudrate") == "auto":
        opts["baudrate"] = None
    if opts.get("generation") == "auto":
        opts["generation"] = None
    if "probe_bauds" in opts:
        opts["probe_bauds"] = tuple(int(b) for b in opts["probe_bauds"])
    return ImuDriver(name, url, clock=clock, **opts)


def _source(name: str, kind: Any, subject: Any, clock: Clock | None,
            seed: int) -> ChestSource:
    if subject is not None:
        if hasattr(subject, "latest"):
            return subject  # a ChestSource: someone else owns the subject
        if hasattr(subject, "advance"):
            return SubjectChestSource(subject, clock=clock)  # this twin owns it
        raise TypeError(f"{name}: subject must be a ChestSource or a SimulatedSubject")
    if kind in (None, "quiet"):
        return QuietStanceSource(clock=clock, seed=seed)
    if kind == "subject":
        return SubjectChestSource(clock=clock)
    raise ValueError(f"{name}: source must be 'quiet' or 'subject', got {kind!r}")


def twin_from_config(name: str, options: Mapping[str, Any] | None, subject: Any = None,
                     clock: Clock | None = None) -> ImuTwin:
    """An :class:`~devices.imu.twin.ImuTwin` from configuration (not started).

    Parameters
    ----------
    name : str
        Device name.
    options : mapping or None
        See the module docstring.
    subject : ChestSource, SimulatedSubject or None
        A :class:`~devices.imu.twin.ChestSource` (``latest()``) when another twin owns and
        advances the subject; a ``SimulatedSubject`` that this twin may advance itself;
        None for the ``source`` option.
    clock : Clock or None
        Twin clock.
    """
    opts = take_options(name, options, _TWIN_KEYS, {"rate": "rate_hz"})
    seed = int(opts.get("seed", 0))
    source = _source(name, opts.pop("source", None), subject, clock, seed)
    opts["faults"] = fault_plan(opts.get("faults"))
    return ImuTwin(name, source=source, clock=clock, **opts)
