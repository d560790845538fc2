"""What every force-plate backend shares: per-frame processing, streams, state, tare.

A backend (the wire driver, the Bertec SDK adapter) hands each plate sample to
:meth:`PlateDriverBase.handle_data` and each status event to :meth:`handle_status`. This
class calibrates, converts to the lab frame, maps the device time to host time, counts gaps
and delivers the streams:

``wrench`` (device rate, counted in ``stats``)
    ``frame_counter``, ``device_time_ns``, ``aux``, ``sync``; the raw plate-frame channels
    as received ``fx_plate_n`` ... ``mz_plate_nm``; calibrated lab-frame ground reaction on
    the subject ``grf_x_n``, ``grf_y_n``, ``grf_z_n`` [N], ``cop_x_m``, ``cop_y_m`` [m] and
    ``free_moment_nm`` [N m] (None while unloaded), ``loaded`` (calibrated Fz above
    ``fz_threshold_n``). ``publish_time_ns`` is the device time mapped to host time.
``wrench_100hz`` (optional, ``decimate_hz``)
    The calibrated plate channels through an anti-alias FIR, decimated, then converted to
    the same lab fields (COP from filtered forces and moments: low-pass before dividing).
``status``
    Every status event and state change: ``code``, ``name``, ``text``, ``state``,
    ``autozero``.
``info``
    The device's HELLO (serial, model, rate, surface offset, channel names).
``calibration``
    After every tare: scale, offsets and the tare history.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from typing import Any

import numpy as np

from devices.core import Clock, DeviceError, Driver, Sample, SampleSink, StreamStats
from devices.forceplate.calibration import Calibration, TareRecord
from devices.forceplate.codec import DEFAULT_FZ_MIN_N, LabWrench, plate_to_lab
from devices.forceplate.decimate import FirDecimator
from devices.forceplate.state import PlateState, PlateStateMachine, StateChange
from devices.forceplate.timing import DeviceClockMap
from scenes_spec.forceplate_wire import COUNTER_MODULO, DataMessage, HelloMessage, status_name

__all__ = ["PlateDriverBase"]

_RAW_KEYS = ("fx_plate_n", "fy_plate_n", "fz_plate_n", "mx_plate_nm", "my_plate_nm",
             "mz_plate_nm")


def _opt(value: float) -> float | None:
    return None if math.isnan(value) else value


def _lab_fields(lab: LabWrench) -> dict[str, Any]:
    return {
        "grf_x_n": lab.grf_x_n, "grf_y_n": lab.grf_y_n, "grf_z_n": lab.grf_z_n,
        "cop_x_m": _opt(lab.cop_x_m), "cop_y_m": _opt(lab.cop_y_m),
        "free_moment_nm": _opt(lab.free_moment_nm), "loaded": lab.loaded,
    }


class PlateDriverBase(Driver):
    """Shared processing of the force-plate drivers (see the module docstring).

    Parameters
    ----------
    name : str
        Device name (``forceplate``).
    clock : Clock, optional
        Host clock.
    rate_hz : float, optional
        Expected device rate; ``configure`` fails if the device announces another one.
    surface_offset_m : float, optional
        Height ``h`` of the contact surface above the transducer origin, m; overrides the
        device's HELLO value when given.
    fz_threshold_n : float
        Loaded / COP threshold on calibrated Fz, N.
    decimate_hz : float or None
        Rate of the ``wrench_100hz`` stream (None: off). The device rate must be an integer
        multiple of it.
    calibration : Calibration, optional
        Scale and offsets (default: unit scale, zero offsets).
    tare_buffer_s : float
        Seconds of raw samples kept for :meth:`tare`.
    no_data_timeout_s : float
        Host-side NO_DATA state after this long without data frames while streaming.
    """

    family = "forceplate"

    def __init__(self, name: str, *, clock: Clock | None = None, rate_hz: float | None = None,
                 surface_offset_m: float | None = None,
                 fz_threshold_n: float = DEFAULT_FZ_MIN_N, decimate_hz: float | None = 100.0,
                 calibration: Calibration | None = None, tare_buffer_s: float = 2.0,
                 no_data_timeout_s: float = 3.0) -> None:
        super().__init__(name, clock=clock)
        if surface_offset_m is not None and not surface_offset_m >= 0:
            raise ValueError(f"surface_offset_m must be >= 0, got {surface_offset_m}")
        self.stats = StreamStats(counter_modulo=COUNTER_MODULO)
        self.stats_decimated = StreamStats(counter_modulo=COUNTER_MODULO)
        self.machine = PlateStateMachine()
        self.calibration = calibration or Calibration()
        self.expected_rate_hz = rate_hz
        self.surface_offset_override_m = surface_offset_m
        self.fz_threshold_n = float(fz_threshold_n)
        self.decimate_hz = decimate_hz
        self.tare_buffer_s = float(tare_buffer_s)
        self.no_data_timeout_ns = int(no_data_timeout_s * 1e9)
        self.hello: HelloMessage | None = None
        self.rate_hz: float | None = rate_hz
        self.surface_offset_m: float = surface_offset_m or 0.0
        self.clock_map = DeviceClockMap()
        self.decimator: FirDecimator | None = None
        self.latest: dict[str, Any] | None = None
        self._raw: deque[tuple[float, ...]] = deque(maxlen=2)
        self._raw_lock = threading.Lock()
        self._new_raw = threading.Condition(self._raw_lock)
        self._last_data_ns: int | None = None
        self._stream_rate: float | None = None
        self.sink_errors = 0
        self.last_sink_error: str | None = None

    def guard_sink(self, sink: SampleSink) -> SampleSink:
        """Wrap ``sink`` so that its exceptions are counted (``sink_errors``), not fatal."""

        def guarded(sample: Sample) -> None:
            try:
                sink(sample)
            except Exception as exc:
                self.sink_errors += 1
                self.last_sink_error = f"{type(exc).__name__}: {exc}"

        return guarded

    def publish_info(self) -> None:
        """Deliver the device description (HELLO) on the ``info`` stream again."""
        if self.hello is not None:
            self.handle_hello(self.hello, self.clock.now_ns())

    # ------------------------------------------------------------------ state
    @property
    def state(self) -> PlateState:
        return self.machine.state

    def wait_for_state(self, states: set[PlateState] | PlateState,
                       timeout_s: float = 5.0) -> bool:
        """Block until the plate is in one of ``states``; False on timeout."""
        return self.machine.wait_for(states, timeout_s)

    # ------------------------------------------------------------------ setup
    def setup_stream(self, rate_hz: float, surface_offset_m: float) -> None:
        """(Re)build the rate-dependent parts: tare buffer, decimator. Idempotent."""
        if not rate_hz > 0:
            raise DeviceError(f"{self.name}: device rate must be > 0, got {rate_hz}")
        if self.expected_rate_hz is not None and abs(rate_hz - self.expected_rate_hz) > 1e-6:
            raise DeviceError(f"{self.name}: device streams at {rate_hz:g} Hz, configuration "
                              f"expects {self.expected_rate_hz:g} Hz")
        self.surface_offset_m = (self.surface_offset_override_m
                                 if self.surface_offset_override_m is not None
                                 else float(surface_offset_m))
        if self._stream_rate == rate_hz:
            return
        decimator = None
        if self.decimate_hz:
            try:
                decimator = FirDecimator(rate_hz, self.decimate_hz)
            except ValueError as exc:
                raise DeviceError(f"{self.name}: cannot decimate to {self.decimate_hz:g} Hz: "
                                  f"{exc}; set decimate_hz to a divisor of the rate or None"
                                  ) from exc
        self.rate_hz = float(rate_hz)
        self.decimator = decimator
        self.stats_decimated.counter_step = decimator.q if decimator else 1
        with self._raw_lock:
            self._raw = deque(self._raw, maxlen=max(2, int(self.tare_buffer_s * rate_hz)))
        self._stream_rate = float(rate_hz)

    def handle_hello(self, hello: HelloMessage, host_ns: int) -> None:
        """Record the device description and set the stream up from it."""
        self.hello = hello
        self.setup_stream(hello.rate_hz, hello.surface_offset_m)
        self.deliver("info", {
            "serial": hello.serial, "model": hello.model, "rate_hz": hello.rate_hz,
            "surface_offset_m": hello.surface_offset_m,
            "surface_offset_used_m": self.surface_offset_m, "channels": list(hello.channels),
        }, counter=hello.counter, log_time_ns=host_ns)

    # ------------------------------------------------------------------ delivery
    def deliver(self, stream: str, data: dict[str, Any], *, counter: int | None = None,
                publish_time_ns: int | None = None, log_time_ns: int | None = None) -> Sample:
        """Deliver a non-``wrench`` sample (not counted in :attr:`stats`)."""
        t = self.clock.now_ns() if log_time_ns is None else log_time_ns
        sample = Sample(self.name, stream, t, t if publish_time_ns is None else publish_time_ns,
                        counter, data)
        sink = self._sink
        if sink is not None:
            sink(sample)
        return sample

    def _status_sample(self, code: int | None, name: str, text: str, counter: int | None,
                       host_ns: int) -> None:
        self.deliver("status", {"code": code, "name": name, "text": text,
                                "state": self.machine.state.value,
                                "autozero": self.machine.autozero},
                     counter=counter, log_time_ns=host_ns)

    def note_state(self, change: StateChange | None, host_ns: int) -> None:
        """Publish a host-side state change on the ``status`` stream."""
        if change is not None:
            self._status_sample(change.code, f"STATE_{change.new.name}", change.reason, None,
                                host_ns)

    def handle_status(self, code: int, text: str, counter: int | None, host_ns: int) -> None:
        """Apply a device status event and publish it."""
        self.machine.on_status(code, host_ns)
        self._status_sample(code, status_name(code), text, counter, host_ns)

    def check_silence(self, host_ns: int) -> None:
        """Enter NO_DATA when streaming but silent for ``no_data_timeout_s``."""
        last = self._last_data_ns
        if (last is not None and self.machine.state is PlateState.STREAMING
                and host_ns - last > self.no_data_timeout_ns):
            self.note_state(self.machine.on_event(PlateState.NO_DATA, host_ns,
                                                  "no data frames (host watchdog)"), host_ns)

    # ------------------------------------------------------------------ per frame
    def handle_data(self, msg: DataMessage, host_ns: int) -> None:
        """Process one plate sample received at host time ``host_ns`` (hot path)."""
        raw = (msg.fx, msg.fy, msg.fz, msg.mx, msg.my, msg.mz)
        with self._raw_lock:
            self._raw.append(raw)
            self._new_raw.notify_all()
        cal = self.calibration.apply(raw)
        lab = plate_to_lab(*cal, self.surface_offset_m, self.fz_threshold_n)
        publish = self.clock_map.update(msg.timestamp_ns, host_ns)
        self._last_data_ns = host_ns
        data = {
            "frame_counter": msg.counter, "device_time_ns": msg.timestamp_ns,
            "aux": msg.aux, "sync": msg.sync, **dict(zip(_RAW_KEYS, raw, strict=True)),
            **_lab_fields(lab),
        }
        self.latest = data
        change = self.machine.on_data(host_ns)
        if change is not None:
            self.note_state(change, host_ns)
        self.emit("wrench", data, counter=msg.counter, device_time_ns=publish,
                  log_time_ns=host_ns)
        decimator = self.decimator
        if decimator is not None:
            for counter, t_ns, values in decimator.push(msg.counter, publish, cal):
                lab_f = plate_to_lab(*values.tolist(), self.surface_offset_m,
                                     self.fz_threshold_n)
                self.stats_decimated.record(host_ns, counter)
                self.deliver("wrench_100hz", {"frame_counter": counter, **_lab_fields(lab_f)},
                             counter=counter, publish_time_ns=t_ns, log_time_ns=host_ns)

    def handle_data_block(self, msgs: list[DataMessage], host_ns: int) -> None:
        """Process the DATA frames of one read, all received at ``host_ns`` (hot path).

        The same samples, values and order as :meth:`handle_data` frame by frame (each
        ``wrench`` sample followed by the ``wrench_100hz`` outputs it completes), with the
        per-block work done once: one lock for the tare buffer, calibration and
        decimation as arrays. Every frame of the read shares ``log_time_ns = host_ns`` (the
        receive time); its ``publish_time_ns`` is its own device time mapped to host time.
        """
        if len(msgs) < 2:
            for msg in msgs:
                self.handle_data(msg, host_ns)
            return
        raws = [msg[4:10] for msg in msgs]
        with self._raw_lock:
            self._raw.extend(raws)
            self._new_raw.notify_all()
        cal = self.calibration.apply_array(raws)
        update = self.clock_map.update
        publish = [update(msg.timestamp_ns, host_ns) for msg in msgs]
        self._last_data_ns = host_ns
        decimator = self.decimator
        outputs = (decimator.push_block([msg.counter for msg in msgs], publish, cal)
                   if decimator is not None else [])
        change = self.machine.on_data(host_ns)
        if change is not None:
            self.note_state(change, host_ns)
        h, threshold = self.surface_offset_m, self.fz_threshold_n
        emit = self.emit
        next_out = outputs[0][0] if outputs else -1
        k = 0
        for i, (msg, row) in enumerate(zip(msgs, cal.tolist(), strict=True)):
            lab = plate_to_lab(*row, h, threshold)
            x, y, tz = lab.cop_x_m, lab.cop_y_m, lab.free_moment_nm
            data = {
                "frame_counter": msg.counter, "device_time_ns": msg.timestamp_ns,
                "aux": msg.aux, "sync": msg.sync, "fx_plate_n": msg.fx, "fy_plate_n": msg.fy,
                "fz_plate_n": msg.fz, "mx_plate_nm": msg.mx, "my_plate_nm": msg.my,
                "mz_plate_nm": msg.mz, "grf_x_n": lab.grf_x_n, "grf_y_n": lab.grf_y_n,
                "grf_z_n": lab.grf_z_n, "cop_x_m": None if x != x else x,
                "cop_y_m": None if y != y else y, "free_moment_nm": None if tz != tz else tz,
                "loaded": lab.loaded,
            }
            self.latest = data
            emit("wrench", data, counter=msg.counter, device_time_ns=publish[i],
                 log_time_ns=host_ns)
            while next_out == i:
                _, counter, t_ns, values = outputs[k]
                k += 1
                next_out = outputs[k][0] if k < len(outputs) else -1
                lab_f = plate_to_lab(*values.tolist(), h, threshold)
                self.stats_decimated.record(host_ns, counter)
                self.deliver("wrench_100hz", {"frame_counter": counter, **_lab_fields(lab_f)},
                             counter=counter, publish_time_ns=t_ns, log_time_ns=host_ns)

    # ------------------------------------------------------------------ tare
    def raw_window(self, samples: int) -> np.ndarray:
        """The last ``samples`` raw samples, shape (n, 6) (fewer if not yet received)."""
        with self._raw_lock:
            rows = list(self._raw)[-samples:]
        return np.asarray(rows, dtype=float).reshape(-1, 6)

    def tare(self, window_s: float = 0.5, timeout_s: float = 2.0) -> TareRecord:
        """Zero the plate from the last ``window_s`` of samples (must be unloaded).

        Waits up to ``timeout_s`` for enough samples. Publishes the new calibration on the
        ``calibration`` stream.

        Raises
        ------
        TareError
            When the plate is loaded or moving (the offsets stay as they were).
        DeviceError
            When not enough samples arrive in time.
        """
        rate = self.rate_hz
        if not rate:
            raise DeviceError(f"{self.name}: cannot tare before the device rate is known")
        needed = max(self.calibration.min_samples, int(round(window_s * rate)))
        with self._raw_lock:
            if needed > (self._raw.maxlen or 0):
                raise DeviceError(f"{self.name}: tare window {window_s:g} s exceeds the "
                                  f"{self.tare_buffer_s:g} s buffer")
            ok = self._new_raw.wait_for(lambda: len(self._raw) >= needed, timeout_s)
            rows = list(self._raw)[-needed:]
        if not ok:
            raise DeviceError(f"{self.name}: tare needs {needed} samples, got {len(rows)} "
                              f"within {timeout_s:g} s (is the plate streaming?)")
        record = self.calibration.tare(np.asarray(rows, dtype=float), self.clock.now_ns())
        self.deliver("calibration", {"tare": record.to_dict(), **self.calibration.to_dict()})
        return record
