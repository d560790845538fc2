"""Exoskeleton driver: the host side of ``exo.dbc`` over any python-can bus.

Transport
---------
``can.Bus(interface=..., channel=..., bitrate=...)``: ``virtual`` in tests, ``socketcan``
(``can0``/``vcan0``), ``pcan``, ``kvaser``... in the lab. A missing vendor backend raises
:class:`~devices.core.MissingDependencyError` at :meth:`ExoDriver.connect`, never at import.

Threads
-------
* A ``can.Notifier`` receive thread decodes every frame (:class:`~.codec.ExoDecoder`: bad
  frames are counted, never raised) and emits samples on the streams ``telemetry_left``,
  ``telemetry_right``, ``status`` and ``faults``. It never blocks and never sends.
* The heartbeat thread sends ``HostHeartbeat`` at 50 Hz on phase-locked deadlines and
  supervises the link. python-can's notifier stops for good on the first exception, so each
  period the thread checks ``notifier.exception``; a dead notifier (or persistent send errors)
  is a fault: the driver sends zero torque on the old bus (best effort), emits a
  ``can_error`` fault sample, rebuilds the bus and the notifier, and sends zero torque again,
  now acknowledged. A telemetry sample beyond the host limits (:class:`~.safety.ExoLimits`)
  also makes this thread send zero torque. So does a silent controller (no frame for
  ``silence_timeout_s``, 200 ms): the host is blind, so it also withholds the heartbeat and
  the controller's watchdog zeroes the torque should the command be lost; the heartbeat
  resumes when the controller is heard again.

Commands
--------
:meth:`~ExoDriver.enable`, :meth:`~ExoDriver.disable`, :meth:`~ExoDriver.set_mode`,
:meth:`~ExoDriver.set_gains`, :meth:`~ExoDriver.set_torque_limit`,
:meth:`~ExoDriver.clear_faults` pass the host limits and mode gating first
(:class:`~.safety.CommandRefused`), then wait for the controller's acknowledgement (a
``ControllerStatus`` echoing the frame's counter) and return the applied
:class:`ExoState`; a controller refusal also raises ``CommandRefused``, a missing
acknowledgement :class:`~devices.core.DeviceError`. :meth:`~ExoDriver.zero_torque` (mode off,
enable false) works in every state, is idempotent and never raises; :meth:`~ExoDriver.stop` and
:meth:`~ExoDriver.close` call it first.

Time stamps: ``log_time`` is the host clock at reception. The protocol carries no controller
clock (its 8-byte frames are full), so ``publish_time`` is the frame's bus time stamp (kernel
receive time on socketcan, send time on ``virtual``) mapped onto the host clock (the log time
minus the frame's real age times the clock's ``speed``), or the log time when the bus gives
none or an implausible one.

Clocks
------
The safety timings are all on the driver's clock (``clock``: in a dry run the
:class:`~devices.core.ScaledClock` shared with the controller twin, whose watchdog measures
the heartbeat age on the same clock): the heartbeat period (``1 / heartbeat_hz`` of clock
time, so ``heartbeat_hz * speed`` per real second), the controller-silence timeout
(``silence_timeout_s``, from the clock time of the last controller frame), the hold of the
torque monitor after the limit is lowered and every sample stamp. A clock
:meth:`~devices.core.ScaledClock.skip` (an idle jump) is not controller silence. Waits of the
host's own bookkeeping are real time (``time.monotonic``): the acknowledgement and connect
timeouts (``ack_timeout_s``, ``connect_timeout_s``), the heartbeat thread's sleeps (in real
seconds, the clock period divided by ``speed``) and the retry of a failed bus rebuild
(0.5 s). On a scaled clock a heartbeat that goes out later than ``stall_s`` (4 ms of real
time) after its deadline marks a stall of the process (the simulator): it is recorded in the
clock's :class:`~devices.exo.stalls.StallLog` (:attr:`ExoDriver.stalls`), and stalled clock
time (recorded by this driver or by a controller twin on the same clock) is not counted as
controller silence; the twin's watchdog leaves it out of the heartbeat age likewise.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import can

from devices.core import (
    Clock,
    DeviceError,
    Driver,
    MissingDependencyError,
    RealClock,
    Sample,
    SampleSink,
    StreamStats,
)

from .codec import (
    ControllerState,
    ControllerStatus,
    DecodeError,
    EncodeRangeError,
    ExoDecoder,
    ExoMessage,
    FaultCode,
    FaultReport,
    HostCommand,
    HostGains,
    HostHeartbeat,
    LegTelemetry,
    Mode,
    RollingCounter,
    decode_frame,
    encode,
    record_of,
    stream_of,
)
from .safety import CommandRefused, ExoLimits, Gait, ModeGate
from .stalls import DEFAULT_STALL_S, StallDetector, stall_log
from .wire import WireMessage

__all__ = ["STREAMS", "ExoDriver", "ExoState"]

log = logging.getLogger(__name__)

STREAMS = ("telemetry_left", "telemetry_right", "status", "faults")
"""Streams the driver emits."""


@dataclass(frozen=True)
class ExoState:
    """The controller state after a command (from its acknowledging ``ControllerStatus``).

    Attributes
    ----------
    state : ControllerState
        Disabled, enabled or fault.
    mode : Mode
        Active mode.
    fault : FaultCode
        Latched fault.
    torque_limit_nm : float
        Torque clamp in force, N m.
    heartbeat_age_s : float
        Controller's view of the heartbeat age, s.
    gains : HostGains
        Gains the controller applied (quantised as sent).
    acknowledged : bool
        The controller acknowledged the command (False only from :meth:`ExoDriver.zero_torque`
        when no acknowledgement came).
    ack_latency_s : float
        Time from sending the command to its acknowledgement, s (NaN when unacknowledged).
    """

    state: ControllerState
    mode: Mode
    fault: FaultCode
    torque_limit_nm: float
    heartbeat_age_s: float
    gains: HostGains
    acknowledged: bool = True
    ack_latency_s: float = float("nan")


def _open_bus(name: str, interface: str, channel: str, bitrate: int | None,
              kwargs: dict[str, Any]) -> can.BusABC:
    """``can.Bus`` with errors mapped: a missing backend -> MissingDependencyError."""
    options = dict(kwargs)
    if bitrate is not None and interface != "virtual":
        options.setdefault("bitrate", bitrate)
    try:
        return can.Bus(interface=interface, channel=channel, **options)
    except (can.CanInterfaceNotImplementedError, ImportError) as exc:
        raise MissingDependencyError(
            f"exo {name!r}: python-can interface {interface!r} is not available ({exc}); "
            "install its backend (e.g. 'pip install python-can[<extra>]' or the vendor "
            "driver library) or choose another interface") from exc
    except OSError as exc:
        text = str(exc).lower()
        if "library" in text and ("not found" in text or "cannot" in text):
            raise MissingDependencyError(
                f"exo {name!r}: the vendor library of interface {interface!r} is missing: "
                f"{exc}") from exc
        raise DeviceError(f"exo {name!r}: cannot open {interface} channel {channel!r}: "
                          f"{exc}") from exc
    except (can.CanError, ValueError, TypeError) as exc:
        raise DeviceError(f"exo {name!r}: cannot open {interface} channel {channel!r}: "
                          f"{exc}") from exc


class _Receiver(can.Listener):
    """Notifier callback: hands every frame to the driver; never raises."""

    def __init__(self, handle: Callable[[can.Message], None]) -> None:
        self._handle = handle
        self.errors = 0

    def on_message_received(self, msg: can.Message) -> None:
        try:
            self._handle(msg)
        except Exception:  # a bug in handling must not kill the receive thread
            self.errors += 1
            log.exception("exo driver: frame handling failed")


class ExoDriver(Driver):
    """Host driver of the knee exoskeleton controller (see the module docstring).

    Parameters
    ----------
    name : str
        Device name (samples carry it).
    interface, channel : str
        python-can interface and channel.
    bitrate : int, optional
        Bus bitrate, bit/s (1 Mbit/s; not passed to ``virtual``).
    limits : ExoLimits, optional
        Host-side limits (default: the hardware maxima).
    gait : {"stance", "kneeling"}, optional
        Restricts the torque modes (see :class:`~.safety.ModeGate`).
    ack_timeout_s : float
        Time to wait for a command's acknowledgement, s.
    heartbeat_hz : float
        Heartbeat rate, Hz (the controller's watchdog expects 50 Hz).
    connect_timeout_s : float
        Time :meth:`connect` waits for the first ControllerStatus, s.
    silence_timeout_s : float
        No frame from the controller for this long is a link fault: zero torque is sent and
        the heartbeat withheld until the controller is heard again, s.
    bus_kwargs : dict, optional
        Extra keyword arguments of ``can.Bus``.
    clock : Clock, optional
        Host time source.
    """

    family = "exo"

    def __init__(self, name: str = "exo", *, interface: str = "socketcan",
                 channel: str = "can0", bitrate: int | None = 1_000_000,
                 limits: ExoLimits | None = None, gait: Gait | None = None,
                 ack_timeout_s: float = 0.25, heartbeat_hz: float = 50.0,
                 connect_timeout_s: float = 1.0, silence_timeout_s: float = 0.2,
                 bus_kwargs: dict[str, Any] | None = None, clock: Clock | None = None) -> None:
        super().__init__(name, clock=clock)
        if not 20.0 <= heartbeat_hz <= 200.0:
            raise ValueError(f"heartbeat_hz must lie in [20, 200] Hz, got {heartbeat_hz}")
        if ack_timeout_s <= 0:
            raise ValueError("ack_timeout_s must be positive")
        self.interface = interface
        self.channel = channel
        self.bitrate = bitrate
        self.bus_kwargs = dict(bus_kwargs or {})
        self.limits = limits or ExoLimits()
        self.gate = ModeGate(gait)
        self.ack_timeout_s = ack_timeout_s
        self.heartbeat_hz = heartbeat_hz
        self.connect_timeout_s = connect_timeout_s
        self.silence_timeout_s = silence_timeout_s
        self.stream_stats = {s: StreamStats(counter_modulo=16) for s in STREAMS}
        self.recoveries = 0
        self.tx_errors = 0
        self.last_heartbeat_ns: int | None = None
        """Host time of the last heartbeat sent."""

        self._bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None
        self._receiver: _Receiver | None = None
        self._decoder = ExoDecoder()
        self._bus_lock = threading.RLock()
        self._cmd_lock = threading.RLock()
        self._cond = threading.Condition()
        self._status: ControllerStatus | None = None
        self._status_seq = 0
        self._last_rx_ns = 0
        self._controller_silent = False
        self._fault_report: FaultReport | None = None
        self._counters = {"cmd": RollingCounter(), "gains": RollingCounter(),
                          "hb": RollingCounter()}
        self._torque_limit = self.limits.max_torque_nm
        self._monitor_hold: tuple[float, int] = (0.0, 0)
        self._gains = HostGains()
        self._hb_thread: threading.Thread | None = None
        self._hb_stop = threading.Event()
        self._hb_paused = threading.Event()
        self._safety_trip: tuple[FaultCode, str] | None = None
        self._consecutive_tx_errors = 0
        self._link_down_since: float | None = None
        self._counter_lock = threading.Lock()
        self._speed = float(getattr(self.clock, "speed", 1.0)) or 1.0
        self._epoch = getattr(self.clock, "epoch", 0)
        self.stall_s = DEFAULT_STALL_S
        """On a scaled clock, a heartbeat sent later than this after its deadline (real time,
        s) marks a stall of the simulator: that clock time is not controller silence (see
        the module docstring)."""
        self.stalls = 0
        self._stall_log = stall_log(self.clock)

    # ------------------------------------------------------------------ life cycle
    @property
    def connected(self) -> bool:
        return self._bus is not None

    @property
    def notifier(self) -> can.Notifier | None:
        """The current receive notifier (replaced after a recovery)."""
        return self._notifier

    @property
    def codec_stats(self) -> dict[str, int]:
        """Decoder counts: good frames, bad checksums, counter gaps..."""
        return self._decoder.stats.summary()

    @property
    def last_status(self) -> ControllerStatus | None:
        return self._status

    @property
    def last_fault(self) -> FaultReport | None:
        """The last fault report received from the controller."""
        return self._fault_report

    @property
    def gains(self) -> HostGains:
        """Gains last acknowledged by the controller."""
        return self._gains

    def connect(self) -> None:
        """Open the bus, start receiving and the heartbeat, and wait until the controller's
        status shows that it receives the heartbeat.

        Raises
        ------
        MissingDependencyError
            The python-can backend of ``interface`` is not installed.
        DeviceError
            The bus cannot be opened or the controller sends no status.
        """
        if self._bus is not None:
            return
        with self._cond:
            self._status, self._status_seq, self._fault_report = None, 0, None
        self._hb_paused.clear()
        self._controller_silent = False
        self._open()
        self._last_rx_ns = self.clock.now_ns()
        self._epoch = getattr(self.clock, "epoch", 0)
        self._hb_stop.clear()
        self._hb_thread = threading.Thread(target=self._heartbeat_loop,
                                           name=f"exo-heartbeat-{self.name}", daemon=True)
        self._hb_thread.start()
        # the link works both ways once the controller reports a fresh heartbeat of ours
        if self._wait_status(lambda s: s.heartbeat_age_s < 0.1, 0,
                             self.connect_timeout_s) is None:
            self._send_zero_unacknowledged()
            self._hb_stop.set()
            self._hb_thread.join(timeout=2.0)
            self._hb_thread = None
            self._teardown()
            raise DeviceError(f"exo {self.name!r}: no ControllerStatus acknowledging the "
                              f"heartbeat on {self.interface} "
                              f"channel {self.channel!r} within {self.connect_timeout_s:g} s "
                              "(controller off?)")

    def configure(self) -> None:
        """Bring the controller to a known safe state: zero torque, acknowledged."""
        state = self.zero_torque()
        if not state.acknowledged:
            raise DeviceError(f"exo {self.name!r}: zero-torque command not acknowledged")

    def start(self, sink: SampleSink) -> None:
        """Deliver samples to ``sink`` (from the receive thread; the sink must not block)."""
        if self._bus is None:
            raise DeviceError(f"exo {self.name!r}: start() before connect()")
        self._sink = sink
        self._running.set()

    def stop(self) -> None:
        """Zero the torque (best effort), then stop delivering samples."""
        self.zero_torque()
        self._running.clear()
        self._sink = None

    def close(self) -> None:
        """Zero the torque (best effort), stop the heartbeat and release the bus."""
        if self._bus is not None:
            self.zero_torque()
        self._running.clear()
        self._sink = None
        self._hb_stop.set()
        thread, self._hb_thread = self._hb_thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=2.0)
        self._teardown()
        self._link_down_since = None

    def _open(self) -> None:
        with self._bus_lock:
            bus = _open_bus(self.name, self.interface, self.channel, self.bitrate,
                            self.bus_kwargs)
            receiver = _Receiver(self._on_frame)
            try:
                notifier = can.Notifier(bus, [receiver], timeout=0.1)
            except Exception as exc:
                bus.shutdown()
                raise DeviceError(f"exo {self.name!r}: cannot start the receiver: {exc}") \
                    from exc
            self._bus, self._notifier, self._receiver = bus, notifier, receiver

    def _teardown(self) -> None:
        with self._bus_lock:
            notifier, self._notifier = self._notifier, None
            bus, self._bus = self._bus, None
        if notifier is not None:
            with contextlib.suppress(Exception):
                notifier.stop(timeout=1.0)
        if bus is not None:
            with contextlib.suppress(Exception):
                bus.shutdown()

    # ------------------------------------------------------------------ heartbeat
    def pause_heartbeat(self) -> None:
        """Stop sending heartbeats (test and diagnostics hook: the controller must zero the
        torque within 100 ms)."""
        self._hb_paused.set()

    def resume_heartbeat(self) -> None:
        self._hb_paused.clear()

    @property
    def heartbeat_paused(self) -> bool:
        return self._hb_paused.is_set()

    def _heartbeat_loop(self) -> None:
        # The heartbeat rate is in the clock's time (a dry run at --speed N beats N x faster in
        # real time), because the controller's watchdog measures heartbeat age on that clock.
        period = 1.0 / (self.heartbeat_hz * self._speed)
        heartbeats = [encode(HostHeartbeat(counter)) for counter in range(16)]
        scaled = not (isinstance(self.clock, RealClock) and self._speed == 1.0)
        stalls = StallDetector(self._stall_log, self._speed, self.stall_s) if scaled else None
        start = time.monotonic()
        k = 0
        while not self._hb_stop.is_set():
            if not self._hb_paused.is_set() and not self._controller_silent:
                frame = heartbeats[self._next_counter("hb")]
                if self._send_frame(frame.arbitration_id, frame.data):
                    self.last_heartbeat_ns = self.clock.now_ns()
            if stalls is not None and k:  # how late the heartbeat went out
                now = self.clock.now_ns()
                late_ns = int((time.monotonic() - (start + k * period)) * self._speed * 1e9)
                if stalls.wake(now - late_ns, now):
                    self.stalls += 1
            try:
                self._supervise()
            except Exception:
                log.exception("exo %s: supervision failed", self.name)
            k += 1
            delay = start + k * period - time.monotonic()
            if delay < 0:  # fell behind: keep the phase
                k += int(-delay // period) + 1
                delay = start + k * period - time.monotonic()
            self._hb_stop.wait(max(delay, 0.0))

    def _supervise(self) -> None:
        notifier = self._notifier
        if self._link_down_since is not None:
            if time.monotonic() - self._link_down_since >= 0.5:  # retry a failed rebuild
                self._recover("bus still down")
        elif notifier is not None and notifier.exception is not None:
            self._recover(f"receive thread died: {notifier.exception!r}")
        elif self._consecutive_tx_errors >= 5:
            self._recover(f"{self._consecutive_tx_errors} consecutive send errors")
        self._check_silence()
        trip, self._safety_trip = self._safety_trip, None
        if trip is not None:
            code, reason = trip
            log.error("exo %s: host limit crossed (%s): zero torque", self.name, reason)
            self._emit_host_fault(code, reason)
            self.zero_torque()

    def _check_silence(self) -> None:
        """No frame from the controller for ``silence_timeout_s``: the host is blind, so it
        sends zero torque and withholds its heartbeat (the controller's watchdog then zeroes
        the torque even if it missed the command) until the controller is heard again.

        Measured on the driver's clock (the clock time of the last controller frame); a
        clock skip restarts the measurement unless the controller is already silent."""
        now = self.clock.now_ns()
        epoch = getattr(self.clock, "epoch", 0)
        if epoch != self._epoch:
            self._epoch = epoch
            if not self._controller_silent:
                self._last_rx_ns = max(self._last_rx_ns, now)
        silent_ns = now - self._last_rx_ns
        if silent_ns > 50_000_000:  # leave out the simulator's stalls (none on a real clock)
            silent_ns -= self._stall_log.excluded(self._last_rx_ns, now)
        silent_s = silent_ns / 1e9
        if not self._controller_silent and silent_s > self.silence_timeout_s:
            self._controller_silent = True
            reason = f"no frame from the controller for {silent_s * 1e3:.0f} ms"
            log.error("exo %s: %s: zero torque, heartbeat withheld", self.name, reason)
            self._emit_host_fault(FaultCode.CAN_ERROR, reason)
            self._send_zero_unacknowledged()
        elif self._controller_silent and silent_s <= self.silence_timeout_s:
            log.warning("exo %s: controller heard again", self.name)
            self._controller_silent = False

    @property
    def controller_silent(self) -> bool:
        """The controller has been silent for longer than ``silence_timeout_s``."""
        return self._controller_silent

    def _recover(self, reason: str) -> None:
        """Link fault: zero torque on the old bus, rebuild bus and notifier, zero torque."""
        if self._link_down_since is None:
            log.error("exo %s: CAN link fault (%s): zero torque and rebuild", self.name, reason)
            self._emit_host_fault(FaultCode.CAN_ERROR, reason)
            self._send_zero_unacknowledged()
            self._teardown()
        try:
            self._open()
        except DeviceError as exc:
            log.error("exo %s: rebuild failed: %s (retrying)", self.name, exc)
            self._link_down_since = time.monotonic()
            return
        self._link_down_since = None
        self._consecutive_tx_errors = 0
        self.recoveries += 1
        self.stats.reconnects += 1
        state = self.zero_torque()
        if not state.acknowledged:
            log.error("exo %s: zero torque not acknowledged after the rebuild", self.name)

    def _emit_host_fault(self, code: FaultCode, reason: str) -> None:
        if self._running.is_set():
            self.emit("faults", {"code": code.name.lower(), "leg": "none", "latched": False,
                                 "value": 0.0, "limit": 0.0, "counter": None,
                                 "source": "host", "reason": reason})

    # ------------------------------------------------------------------ send / receive
    def _send_frame(self, arbitration_id: int, data: bytes) -> bool:
        msg = WireMessage(arbitration_id=arbitration_id, data=data, is_extended_id=False)
        with self._bus_lock:
            bus = self._bus
            if bus is None:
                return False
            try:
                bus.send(msg, timeout=0.02)
            except (can.CanError, OSError, ValueError) as exc:
                self.tx_errors += 1
                self._consecutive_tx_errors += 1
                log.warning("exo %s: send of 0x%03X failed: %s", self.name, arbitration_id, exc)
                return False
        self._consecutive_tx_errors = 0
        return True

    def _on_frame(self, msg: can.Message) -> None:
        now = self.clock.now_ns()
        wall = time.time()  # read together with now: the bus time stamp's reference
        result = self._decoder.decode_message(msg)
        kind = type(result)  # the decoder returns these exact classes
        if kind is LegTelemetry:
            self._last_rx_ns = now
            limit = self._torque_limit
            previous, until_ns = self._monitor_hold
            if now < until_ns:  # a lowered limit: the measured torque takes a moment to follow
                limit = max(limit, previous)
            trip = self.limits.telemetry_violation(result, limit)  # type: ignore[arg-type]
            if trip is not None and self._safety_trip is None:
                self._safety_trip = trip
        elif kind is ControllerStatus:
            self._last_rx_ns = now
            with self._cond:
                self._status = result  # type: ignore[assignment]
                self._status_seq += 1
                self._cond.notify_all()
        elif kind is FaultReport:
            self._last_rx_ns = now
            self._fault_report = result  # type: ignore[assignment]
        elif kind is DecodeError:
            if result.kind not in ("unknown_id", "extended_id", "remote_frame"):  # type: ignore[union-attr]
                self.stats.bad_frames += 1
            return
        else:  # our own frames echoed by the bus, or another host: not streamed
            return
        if self._running.is_set():
            self._emit_message(result, now, msg.timestamp, wall)

    def _emit_message(self, msg: ExoMessage, now: int, bus_time_s: float | None,
                      wall_s: float | None = None) -> None:
        stream = stream_of(msg)
        data = record_of(msg)
        if isinstance(msg, FaultReport):
            data["source"] = "controller"
        publish = now
        if bus_time_s:  # its real age, in clock time
            age_s = (time.time() if wall_s is None else wall_s) - bus_time_s
            if 0.0 <= age_s < 1.0:
                publish = now - int(age_s * self._speed * 1e9)
        self.emit(stream, data, counter=msg.counter, device_time_ns=publish, log_time_ns=now)

    def emit(self, stream: str, data: dict[str, Any], *, counter: int | None = None,
             device_time_ns: int | None = None, log_time_ns: int | None = None) -> Sample:
        """Stamp and deliver one sample; counters are tracked per stream (4-bit rolling)."""
        t = self.clock.now_ns() if log_time_ns is None else log_time_ns
        sample = Sample(self.name, stream, t, device_time_ns if device_time_ns else t, counter,
                        data)
        self.stats.record(t)
        per_stream = self.stream_stats.get(stream)
        if per_stream is not None:
            per_stream.record(t, counter)
        sink = self._sink
        if sink is not None:
            sink(sample)
        return sample

    def _wait_status(self, predicate: Callable[[ControllerStatus], bool], after_seq: int,
                     timeout_s: float) -> ControllerStatus | None:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                status = self._status
                if self._status_seq > after_seq and status is not None and predicate(status):
                    return status
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)

    # ------------------------------------------------------------------ commands
    def _state_from(self, status: ControllerStatus, *, acknowledged: bool = True,
                    latency_s: float = float("nan")) -> ExoState:
        return ExoState(status.state, status.mode, status.fault, status.torque_limit_nm,
                        status.heartbeat_age_s, self._gains, acknowledged, latency_s)

    def _require_status(self) -> ControllerStatus | None:
        if self._bus is None:
            raise DeviceError(f"exo {self.name!r}: not connected")
        return self._status

    def _command(self, enable: bool, mode: Mode, *, clear_faults: bool = False,
                 timeout_s: float | None = None) -> tuple[ControllerStatus, float]:
        """Send one HostCommand and wait for its echo; returns (status, latency_s)."""
        counter = self._next_counter("cmd")
        cmd = HostCommand(enable=enable, mode=mode, torque_limit_nm=self._torque_limit,
                          velocity_limit_rad_s=self.limits.max_velocity_rad_s,
                          clear_faults=clear_faults, counter=counter)
        frame = encode(cmd)
        with self._cond:
            seq = self._status_seq
        sent = time.monotonic()
        if not self._send_frame(frame.arbitration_id, frame.data):
            raise DeviceError(f"exo {self.name!r}: could not send HostCommand")
        status = self._wait_status(lambda s: s.command_counter_echo == counter, seq,
                                   timeout_s or self.ack_timeout_s)
        if status is None:
            raise DeviceError(f"exo {self.name!r}: HostCommand (enable={enable}, "
                              f"mode={mode.law_name}) not acknowledged within "
                              f"{(timeout_s or self.ack_timeout_s) * 1e3:.0f} ms"
                              f"{self._backlog_note()}")
        return status, time.monotonic() - sent

    def _backlog_note(self) -> str:
        """`` (N frames waiting to be received)`` when the bus shows a receive backlog: an
        acknowledgement waits behind every frame received before it, so a host that cannot
        keep up with the telemetry misses its acknowledgements."""
        waiting = getattr(getattr(self._bus, "queue", None), "qsize", None)
        try:
            n = int(waiting()) if waiting is not None else 0
        except Exception:
            return ""
        return f" ({n} received frames not yet handled: the host is overloaded)" if n > 50 \
            else ""

    def enable(self) -> ExoState:
        """Enable the drive with mode off (refused while faulted or in another mode)."""
        with self._cmd_lock:
            self.gate.check_enable(self._require_status())
            status, latency = self._command(True, Mode.OFF)
            if status.state != ControllerState.ENABLED:
                raise CommandRefused("enable", True, f"controller state {status.state.name}",
                                     "the controller refused to enable (stale heartbeat or "
                                     f"fault {status.fault.name.lower()})")
            return self._state_from(status, latency_s=latency)

    def disable(self) -> ExoState:
        """Disable the drive (zero torque, mode off); acknowledged."""
        with self._cmd_lock:
            self._require_status()
            status, latency = self._command(False, Mode.OFF)
            return self._state_from(status, latency_s=latency)

    def set_mode(self, mode: Mode | str) -> ExoState:
        """Change the assistance mode (``off`` always allowed; see :class:`ModeGate`)."""
        target = Mode[mode.upper()] if isinstance(mode, str) else Mode(mode)
        with self._cmd_lock:
            status0 = self._require_status()
            self.gate.check_mode(target, status0)
            enable = target != Mode.OFF or (status0 is not None
                                            and status0.state == ControllerState.ENABLED)
            status, latency = self._command(enable, target)
            if status.mode != target or status.command_rejected:
                raise CommandRefused("mode", target.law_name,
                                     f"controller in {status.state.name.lower()} / "
                                     f"{status.mode.law_name}", "the controller refused the mode")
            return self._state_from(status, latency_s=latency)

    def set_gains(self, *, k_r: float | None = None, k_p: float | None = None,
                  k_d: float | None = None, gamma: float | None = None) -> ExoState:
        """Set torque-law gains (per leg; unspecified gains keep their last value).

        Parameters
        ----------
        k_r : float, optional
            Stance stiffness, N m/rad.
        k_p : float, optional
            Kneeling proportional gain, N m/rad.
        k_d : float, optional
            Kneeling derivative gain, N m s/rad.
        gamma : float, optional
            Gravity-compensation weight in [0, 1].

        Raises
        ------
        CommandRefused
            A gain outside ``[0, limit]`` (nothing is sent).
        """
        with self._cmd_lock:
            self._require_status()
            base = self._gains
            gains = HostGains(k_r=base.k_r if k_r is None else float(k_r),
                              k_p=base.k_p if k_p is None else float(k_p),
                              k_d=base.k_d if k_d is None else float(k_d),
                              gamma=base.gamma if gamma is None else float(gamma))
            self.limits.check_gains(gains)
            counter = self._next_counter("gains")
            try:
                frame = encode(replace(gains, counter=counter))
            except EncodeRangeError as exc:
                raise CommandRefused(exc.signal, exc.value, f"[{exc.minimum:g}, "
                                     f"{exc.maximum:g}]", "outside the protocol range") from exc
            with self._cond:
                seq = self._status_seq
            sent = time.monotonic()
            if not self._send_frame(frame.arbitration_id, frame.data):
                raise DeviceError(f"exo {self.name!r}: could not send HostGains")
            status = self._wait_status(lambda s: s.gains_counter_echo == counter, seq,
                                       self.ack_timeout_s)
            if status is None:
                raise DeviceError(f"exo {self.name!r}: HostGains not acknowledged within "
                                  f"{self.ack_timeout_s * 1e3:.0f} ms")
            applied = decode_frame(frame.arbitration_id, frame.data)
            assert isinstance(applied, HostGains)
            self._gains = replace(applied, counter=0)
            return self._state_from(status, latency_s=time.monotonic() - sent)

    def set_torque_limit(self, torque_nm: float) -> ExoState:
        """Lower (or restore) the per-leg torque clamp, N m (at most ``limits.max_torque_nm``)."""
        with self._cmd_lock:
            status0 = self._require_status()
            self.limits.check_torque_limit(float(torque_nm))
            # the acknowledgement may take ack_timeout_s of real time; the torque then needs
            # clock time to come down (100 ms covers the motor lag many times over)
            self._monitor_hold = (self._torque_limit, self.clock.now_ns() + 100_000_000
                                  + int(self.ack_timeout_s * self._speed * 1e9))
            self._torque_limit = float(torque_nm)
            enabled = status0 is not None and status0.state == ControllerState.ENABLED
            mode = status0.mode if (status0 is not None and enabled) else Mode.OFF
            status, latency = self._command(enabled, mode)
            return self._state_from(status, latency_s=latency)

    def clear_faults(self) -> ExoState:
        """Clear the latched fault (drive disabled, mode off; refused while the cause lasts)."""
        with self._cmd_lock:
            self.gate.check_clear(self._require_status())
            status, latency = self._command(False, Mode.OFF, clear_faults=True)
            if status.state == ControllerState.FAULT:
                raise CommandRefused("clear_faults", True, f"fault {status.fault.name.lower()}",
                                     "the fault's cause persists (heartbeat, temperature or "
                                     "speed)")
            return self._state_from(status, latency_s=latency)

    def zero_torque(self, attempts: int = 3) -> ExoState:
        """Mode off and drive disabled, in any state; idempotent; never raises.

        Sends the command up to ``attempts`` times until acknowledged. Returns the
        acknowledged state, or the last known state with ``acknowledged=False`` (also when
        not connected).
        """
        last_error: Exception | None = None
        with self._cmd_lock:
            for _ in range(max(1, attempts)):
                if self._bus is None:
                    break
                try:
                    status, latency = self._command(False, Mode.OFF)
                    return self._state_from(status, latency_s=latency)
                except Exception as exc:  # keep trying; never raise from the safe path
                    last_error = exc
            if last_error is not None:
                log.error("exo %s: zero torque not acknowledged: %s", self.name, last_error)
            status = self._status
            if status is None:
                return ExoState(ControllerState.DISABLED, Mode.OFF, FaultCode.NONE, 0.0,
                                float("nan"), self._gains, acknowledged=False)
            return self._state_from(status, acknowledged=False)

    def _next_counter(self, name: str) -> int:
        with self._counter_lock:
            return self._counters[name].next()

    def _send_zero_unacknowledged(self) -> None:
        counter = self._next_counter("cmd")
        frame = encode(HostCommand(False, Mode.OFF, self._torque_limit,
                                   self.limits.max_velocity_rad_s, counter=counter))
        self._send_frame(frame.arbitration_id, frame.data)
