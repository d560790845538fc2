"""Build force-plate drivers and twins from configuration dictionaries.

Driver options (``backend`` selects the implementation)::

    backend           "wire" (default: TCP/serial bridge) or "bertec-sdk" (ctypes SDK)
    url               wire: tcp://host:port or a pyserial URL (required)
    rate_hz           expected device rate, Hz (wire: checked against HELLO)
    surface_offset_m  h, m (overrides the bridge's HELLO value)
    fz_threshold_n    loaded / COP threshold, N (default 20)
    decimate_hz       rate of the wrench_100hz stream (default 100; None: off)
    scale, offsets    6 values each (Fx, Fy, Fz, Mx, My, Mz)
    unloaded_fz_n, max_fz_std_n   tare checks, N
    tare_buffer_s, no_data_timeout_s
    wire only:        baudrate, connect_timeout_s, hello_timeout_s, reconnect,
                      reconnect_initial_s, reconnect_max_s, link_timeout_s
    bertec-sdk only:  library_path, device_index, ready_timeout_s, timestamp_source,
                      timestamp_unit_ns

Twin options: ``rate_hz``, ``surface_offset_m``, ``noise_n``, ``noise_nm``,
``channel_offsets``, ``drift_ppm``, ``device_time_origin_ns``, ``serial``, ``model``,
``host``, ``port``, ``status_step_s``, ``autozero``, ``autozero_s``, ``seed``, ``faults``
(a dict of :class:`~devices.core.FaultPlan` fields) and ``subject`` (a dict of
:class:`~devices.subject.SubjectConfig` fields; ignored when a subject object is passed).

Unknown keys raise ``ValueError`` (a misspelt option must not be ignored silently). Building a
driver never imports the twin.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from devices.core import Clock, FaultPlan
from devices.forceplate.base import PlateDriverBase
from devices.forceplate.calibration import Calibration
from devices.forceplate.driver import ForcePlateDriver
from devices.forceplate.sdk_bertec import BertecSdkDriver

if TYPE_CHECKING:  # the twin (and biomech behind it) is imported only when a twin is built
    from devices.forceplate.twin import ForcePlateTwin
    from devices.subject import SimulatedSubject

__all__ = ["driver_from_config", "twin_from_config"]

_COMMON = {"rate_hz", "surface_offset_m", "fz_threshold_n", "decimate_hz", "tare_buffer_s",
           "no_data_timeout_s"}
_CALIBRATION = {"scale", "offsets", "unloaded_fz_n", "max_fz_std_n"}
_WIRE = {"baudrate", "connect_timeout_s", "hello_timeout_s", "reconnect",
         "reconnect_initial_s", "reconnect_max_s", "link_timeout_s"}
_SDK = {"library_path", "device_index", "ready_timeout_s", "timestamp_source",
        "timestamp_unit_ns"}
_TWIN = {"rate_hz", "surface_offset_m", "noise_n", "noise_nm", "channel_offsets", "drift_ppm",
         "device_time_origin_ns", "serial", "model", "host", "port", "status_step_s",
         "autozero", "autozero_s", "seed", "truth_frames"}


def _check_keys(kind: str, options: Mapping[str, Any], allowed: set[str]) -> None:
    unknown = sorted(set(options) - allowed)
    if unknown:
        raise ValueError(f"unknown {kind} option(s) {unknown}; allowed: {sorted(allowed)}")


def _calibration(opts: dict[str, Any]) -> Calibration:
    kwargs: dict[str, Any] = {}
    if "scale" in opts:
        kwargs["scale"] = opts.pop("scale")
    if "offsets" in opts:
        kwargs["offset"] = opts.pop("offsets")
    for key in ("unloaded_fz_n", "max_fz_std_n"):
        if key in opts:
            kwargs[key] = float(opts.pop(key))
    return Calibration(**kwargs)


def driver_from_config(name: str, options: Mapping[str, Any],
                       clock: Clock | None = None) -> PlateDriverBase:
    """A force-plate driver from ``options`` (see the module docstring)."""
    opts = dict(options)
    backend = opts.pop("backend", "wire")
    if backend == "wire":
        _check_keys("force-plate wire driver", opts, {"url"} | _COMMON | _CALIBRATION | _WIRE)
        if "url" not in opts:
            raise ValueError("force-plate wire driver needs 'url' (tcp://host:port or a "
                             "serial URL)")
        url = str(opts.pop("url"))
        calibration = _calibration(opts)
        return ForcePlateDriver(name, url, clock=clock, calibration=calibration, **opts)
    if backend == "bertec-sdk":
        _check_keys("force-plate Bertec SDK driver", opts, _COMMON | _CALIBRATION | _SDK)
        calibration = _calibration(opts)
        return BertecSdkDriver(name, clock=clock, calibration=calibration, **opts)
    raise ValueError(f"unknown force-plate backend {backend!r}: use 'wire' or 'bertec-sdk'")


def twin_from_config(name: str, options: Mapping[str, Any],
                     subject: SimulatedSubject | None = None,
                     clock: Clock | None = None) -> ForcePlateTwin:
    """A force-plate twin from ``options``; ``subject`` is shared when given."""
    from devices.forceplate.twin import ForcePlateTwin
    from devices.subject import SubjectConfig

    opts = dict(options)
    _check_keys("force-plate twin", opts, _TWIN | {"faults", "subject"})
    faults_opts = opts.pop("faults", None)
    faults = FaultPlan(**faults_opts) if faults_opts else None
    subject_opts = opts.pop("subject", None)
    config = SubjectConfig(**subject_opts) if subject_opts and subject is None else None
    if "channel_offsets" in opts:
        opts["channel_offsets"] = tuple(float(v) for v in opts["channel_offsets"])
    return ForcePlateTwin(name, subject=subject, subject_config=config, clock=clock,
                          faults=faults, **opts)
