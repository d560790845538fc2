"""Force-plate driver for the wire protocol of :mod:`scenes_spec.forceplate_wire`.

Transport: ``tcp://host:port`` (a network bridge or the twin) or any pyserial URL (a serial
bridge, ``socket://``). Life cycle::

    connect()    open the transport, send SEND_HELLO, wait for the HELLO (DeviceError if none)
    configure()  check the announced rate against the configuration, build the streams
    start(sink)  a daemon thread reads, parses, follows status events and emits samples
    tare()       software zero from the last unloaded window (refuses when loaded)
    stop()       joins the thread;  close() releases the transport

The reader thread survives the link: on EOF, a transport error or ``link_timeout_s`` of
silence it closes the transport, reports DISCONNECTED on the ``status`` stream and reconnects
with exponential backoff (``reconnect=True``), counting ``stats.reconnects``. Frames lost
meanwhile show up as counter gaps (``stats.gaps``, ``stats.missed``). Parser health
(``bad_frames``, ``skipped_bytes``) is copied into ``stats`` after every read. Streams and
fields: :mod:`devices.forceplate.base`.

Reads and time stamps: the reader takes whatever has arrived, up to ``read_size`` (64 KiB)
at once, parses it in one go and processes each run of DATA frames as a block
(:meth:`~devices.forceplate.base.PlateDriverBase.handle_data_block`). Every frame of a read
gets ``log_time_ns`` = the host receive time of that read (as before, so a bridge that sends
several frames per write gives them the same log time; log times never decrease), and its own
``publish_time_ns`` = its device timestamp mapped to host time
(:class:`~devices.forceplate.timing.DeviceClockMap`), which keeps the per-frame spacing.
"""

from __future__ import annotations

import contextlib
import threading
from typing import Any

from devices.core import Clock, DeviceError, SampleSink, backoff_delays
from devices.forceplate.base import PlateDriverBase
from devices.forceplate.codec import FrameParser
from devices.forceplate.state import PlateState
from devices.forceplate.transport import Transport, open_transport
from scenes_spec.forceplate_wire import (
    Command,
    DataMessage,
    HelloMessage,
    Message,
    StatusMessage,
    encode_command,
)

__all__ = ["ForcePlateDriver"]


class ForcePlateDriver(PlateDriverBase):
    """Driver of a force-plate bridge speaking the exolab wire protocol.

    Parameters
    ----------
    name : str
        Device name.
    url : str
        ``tcp://host:port`` or a pyserial URL.
    clock : Clock, optional
        Host clock (receive stamps).
    baudrate : int
        Serial baud rate (ignored for TCP and ptys).
    connect_timeout_s, hello_timeout_s : float
        Limits for opening the transport and for the HELLO.
    reconnect : bool
        Reconnect from the reader thread after a lost link.
    reconnect_initial_s, reconnect_max_s : float
        Exponential backoff bounds.
    link_timeout_s : float or None
        Treat this long without any byte as a lost link (None: never).
    **kwargs
        Processing options of :class:`~devices.forceplate.base.PlateDriverBase`
        (``rate_hz``, ``surface_offset_m``, ``fz_threshold_n``, ``decimate_hz``,
        ``calibration``, ``tare_buffer_s``, ``no_data_timeout_s``).
    """

    def __init__(self, name: str, url: str, *, clock: Clock | None = None,
                 baudrate: int = 921600, connect_timeout_s: float = 2.0,
                 hello_timeout_s: float = 2.0, reconnect: bool = True,
                 reconnect_initial_s: float = 0.05, reconnect_max_s: float = 2.0,
                 link_timeout_s: float | None = 5.0, read_size: int = 1 << 16,
                 **kwargs: Any) -> None:
        super().__init__(name, clock=clock, **kwargs)
        self.url = url
        self.baudrate = baudrate
        self.connect_timeout_s = connect_timeout_s
        self.hello_timeout_s = hello_timeout_s
        self.reconnect = reconnect
        self.reconnect_initial_s = reconnect_initial_s
        self.reconnect_max_s = reconnect_max_s
        self.link_timeout_ns = None if link_timeout_s is None else int(link_timeout_s * 1e9)
        self.read_size = read_size
        self.parser = FrameParser()
        self._transport: Transport | None = None
        self._backlog: list[Message] = []
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._command_seq = 0
        self.last_error: str | None = None

    # ------------------------------------------------------------------ life cycle
    def connect(self) -> None:
        """Open the transport and wait for the device's HELLO."""
        if self._transport is not None:
            return
        now = self.clock.now_ns()
        self.note_state(self.machine.on_event(PlateState.CONNECTING, now, self.url), now)
        try:
            transport = open_transport(self.url, connect_timeout_s=self.connect_timeout_s,
                                       baudrate=self.baudrate)
        except (OSError, ValueError) as exc:
            self.note_state(self.machine.on_event(PlateState.DISCONNECTED, self.clock.now_ns(),
                                                  str(exc)), self.clock.now_ns())
            raise DeviceError(f"{self.name}: cannot open {self.url}: {exc}") from exc
        self.parser.reset()
        self._transport = transport
        try:
            self._await_hello()
        except (DeviceError, OSError) as exc:
            self._drop_transport(str(exc))
            if isinstance(exc, DeviceError):
                raise
            raise DeviceError(f"{self.name}: {self.url}: {exc}") from exc

    def send_command(self, command: Command) -> None:
        """Send a COMMAND frame to the device."""
        transport = self._transport
        if transport is None:
            raise DeviceError(f"{self.name}: not connected")
        self._command_seq = (self._command_seq + 1) & 0xFFFFFFFF
        transport.write(encode_command(command, self._command_seq, self.clock.now_ns()))

    def _await_hello(self) -> None:
        assert self._transport is not None
        self.send_command(Command.SEND_HELLO)
        deadline = self.clock.now_ns() + int(self.hello_timeout_s * 1e9)
        backlog: list[Message] = []
        hello: HelloMessage | None = None
        while hello is None:
            now = self.clock.now_ns()
            if now > deadline:
                raise DeviceError(f"{self.name}: no HELLO from {self.url} within "
                                  f"{self.hello_timeout_s:g} s (is it a force-plate bridge?)")
            data = self._transport.read(self.read_size)
            if not data:
                continue
            for msg in self.parser.feed(data):
                if hello is None and isinstance(msg, HelloMessage):
                    hello = msg
                elif hello is None and isinstance(msg, StatusMessage):
                    self.handle_status(msg.code, msg.text, msg.counter, now)
                else:
                    backlog.append(msg)
        self.handle_hello(hello, self.clock.now_ns())
        self._backlog = backlog
        self._sync_parser_stats()

    def configure(self) -> None:
        """Check the announced device against the configuration (rate, decimation)."""
        if self.hello is None:
            raise DeviceError(f"{self.name}: configure() before connect()")
        self.setup_stream(self.hello.rate_hz, self.hello.surface_offset_m)

    def start(self, sink: SampleSink) -> None:
        """Start the reader thread, delivering samples into ``sink``."""
        if self._transport is None:
            raise DeviceError(f"{self.name}: start() before connect()")
        self._sink = self.guard_sink(sink)
        if self._thread is not None and self._thread.is_alive():
            return
        self.publish_info()
        self._stop.clear()
        self._running.set()
        self._thread = threading.Thread(target=self._run, name=f"{self.name}-reader",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the reader thread and wait for it (idempotent)."""
        self._running.clear()
        self._stop.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=5.0)
        self._thread = None

    def close(self) -> None:
        """Release the transport (idempotent); stops the reader first."""
        self.stop()
        self._drop_transport("closed")

    def _drop_transport(self, reason: str) -> None:
        transport, self._transport = self._transport, None
        if transport is not None:
            with contextlib.suppress(Exception):
                transport.close()
            self.parser.reset()
            self._sync_parser_stats()
        now = self.clock.now_ns()
        self.note_state(self.machine.on_event(PlateState.DISCONNECTED, now, reason), now)

    # ------------------------------------------------------------------ reader thread
    def _sync_parser_stats(self) -> None:
        self.stats.bad_frames = self.parser.bad_frames
        self.stats.skipped_bytes = self.parser.skipped_bytes

    def _dispatch(self, messages: list[Message], now: int) -> None:
        """Handle one read's messages in stream order; runs of DATA frames as one block."""
        data: list[DataMessage] = []
        for msg in messages:
            if type(msg) is DataMessage:
                data.append(msg)
                continue
            if data:
                self.handle_data_block(data, now)
                data = []
            if isinstance(msg, StatusMessage):
                self.handle_status(msg.code, msg.text, msg.counter, now)
            elif isinstance(msg, HelloMessage):
                self.handle_hello(msg, now)
            # COMMAND frames are host -> device; a device echoing them is ignored
        if data:
            self.handle_data_block(data, now)

    def _run(self) -> None:
        backlog, self._backlog = self._backlog, []
        self._dispatch(backlog, self.clock.now_ns())
        last_rx = self.clock.now_ns()
        while self._running.is_set():
            transport = self._transport
            if transport is None:
                if not self.reconnect or not self._reconnect():
                    break
                last_rx = self.clock.now_ns()
                backlog, self._backlog = self._backlog, []
                self._dispatch(backlog, last_rx)
                continue
            try:
                data = transport.read(self.read_size)
                now = self.clock.now_ns()
                if data:
                    last_rx = now
                    self._dispatch(self.parser.feed(data), now)
                    self._sync_parser_stats()
                elif self.link_timeout_ns is not None and now - last_rx > self.link_timeout_ns:
                    raise ConnectionError("no bytes from the device (link timeout)")
                self.check_silence(now)
            except (OSError, DeviceError) as exc:
                self.last_error = str(exc)
                self._drop_transport(f"link lost: {exc}")
            except Exception as exc:  # a processing bug: keep the stream alive, remember why
                self.last_error = f"{type(exc).__name__}: {exc}"
        self._running.clear()

    def _reconnect(self) -> bool:
        """Reconnect with backoff until it works (True) or the driver is stopped (False)."""
        for delay in backoff_delays(self.reconnect_initial_s, self.reconnect_max_s):
            if self._stop.wait(delay):
                return False
            try:
                self.connect()
                self.configure()
            except DeviceError as exc:
                self.last_error = str(exc)
                continue
            self.stats.reconnects += 1
            return True
        return False  # pragma: no cover - backoff_delays never ends
