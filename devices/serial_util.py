"""Serial transport shared by the serial device drivers (IMU, heart rate) and their twins.

Driver side
-----------
* :func:`open_serial` opens a port by pyserial URL: a device path (``/dev/ttyUSB0``), a pty
  path or a stable symlink to one, ``socket://127.0.0.1:PORT`` or ``loop://``; with an
  exclusive lock where the backend supports it (native ports: ``flock``). Every failure
  becomes a :class:`PortUnavailableError` naming the device and the URL; a missing pyserial
  raises :class:`~devices.core.MissingDependencyError` at that moment, never at import.
* Ports are opened with ``timeout=0``; :func:`read_some` waits with ``select`` on the
  port's file descriptor and then drains everything available in one call, for native ports
  and ``socket://`` alike (pyserial's own ``socket://`` ``in_waiting`` only says 0 or 1).
* :class:`SerialReader` is a daemon reader thread: bytes go to a callback together with the
  host receive time; an unplug (``SerialException``/``OSError``: "device reports readiness
  to read but returned no data", EIO on a hung-up pty, a closed socket) ends the thread
  cleanly and raises a reconnect request (:attr:`SerialReader.reconnect_requested`) instead
  of propagating.
* :class:`SerialStreamDriver` is the life cycle both serial drivers share: open and
  handshake in ``connect()``, device set-up in ``configure()``, ``start()`` begins the
  stream, then a supervisor thread watches for a reconnect request or a silent stream
  (``watchdog_s`` without a sample) and re-runs open, handshake, set-up and stream start
  with exponential backoff until it succeeds or ``stop()`` is called.

Twin side
---------
* :class:`PtyPair`: ``os.openpty`` with both ends in raw mode (``tty.setraw``; otherwise
  CR/LF translation corrupts binary frames). The driver opens :attr:`PtyPair.url` (the
  slave path, or a stable symlink to it when ``link`` is given), the twin reads and writes
  the non-blocking master fd. The twin keeps its own slave fd open, so a driver closing and
  reopening the port does not hang the pair up. :meth:`PtyPair.disconnect` closes both ends
  (the driver sees the unplug) and, with a link, creates a fresh pair behind the same link
  path after ``down_s``, like a USB adapter that is unplugged and plugged in again.
* :class:`TcpSerialServer`: listens on ``127.0.0.1:port`` (0 picks a free port), serves one
  client at a time (a newly connecting client replaces the current one), survives client
  disconnects, and supports a forced disconnect with an optional refusal window (the
  listening socket is closed, so connects are refused, as with an unplugged device).
* :class:`SerialTwin`: the serving loop both serial twins share (transport, thread,
  streamed-output scheduling, the :class:`~devices.core.FaultPlan` faults).
"""

from __future__ import annotations

import abc
import contextlib
import errno
import importlib
import logging
import os
import random
import select
import shutil
import socket
import tempfile
import termios
import threading
import time
import tty
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal, Protocol

from devices.core import (
    Clock,
    DeviceError,
    Driver,
    FaultPlan,
    MissingDependencyError,
    Sample,
    SampleSink,
    Twin,
    backoff_delays,
)

__all__ = [
    "BAUD_IGNORED_SCHEMES",
    "DEFAULT_MIN_WAKE_S",
    "DEFAULT_WRITE_BLOCK_S",
    "DeviceTimeMapper",
    "FaultInjector",
    "LinkLostError",
    "PortUnavailableError",
    "PtyPair",
    "SerialReader",
    "SerialStreamDriver",
    "SerialTwin",
    "TcpSerialServer",
    "TwinPipe",
    "baud_is_ignored",
    "fault_plan",
    "import_pyserial",
    "open_serial",
    "read_some",
    "take_options",
]

log = logging.getLogger(__name__)

BAUD_IGNORED_SCHEMES = ("socket://", "loop://")
"""URL schemes whose transport ignores the baud rate (probing bauds there is pointless)."""
_READ_CHUNK = 65536  # bytes drained per read call
_POLL_S = 0.05  # longest blocking wait of the reader and twin threads, s
DEFAULT_WRITE_BLOCK_S = 0.016
"""Clock time a serial twin gathers into one write, s (an FTDI adapter's latency timer)."""
DEFAULT_MIN_WAKE_S = 0.004
"""Shortest real time between a serial twin's block writes, s (clocks faster than real)."""
_JOIN_S = 2.0  # how long stop() waits for a thread, s


class PortUnavailableError(DeviceError):
    """The serial port could not be opened (absent, busy, refused): "no port"."""


class LinkLostError(DeviceError):
    """An open link failed (unplug, hang-up, closed socket, silent stream)."""


# --------------------------------------------------------------------------------------
# Opening and reading ports (driver side)
# --------------------------------------------------------------------------------------


def import_pyserial(device: str) -> Any:
    """Import pyserial, mapping its absence to :class:`MissingDependencyError`.

    Parameters
    ----------
    device : str
        Device name used in the error message.
    """
    try:
        return importlib.import_module("serial")
    except ImportError as exc:
        raise MissingDependencyError(
            f"{device}: pyserial is not installed (pip install pyserial>=3.5)"
        ) from exc


def baud_is_ignored(url: str) -> bool:
    """True for transports that carry bytes regardless of the baud rate (socket, loop)."""
    return url.startswith(BAUD_IGNORED_SCHEMES)


def open_serial(url: str, *, device: str, baudrate: int = 115200, exclusive: bool = True,
                write_timeout_s: float = 1.0) -> Any:
    """Open a serial port by pyserial URL, non-blocking (``timeout=0``).

    Parameters
    ----------
    url : str
        Device path, pty path or symlink, ``socket://host:port``, ``loop://`` or any other
        pyserial URL.
    device : str
        Device name for error messages.
    baudrate : int
        Line rate, baud (ignored by ptys, ``socket://`` and ``loop://``).
    exclusive : bool
        Take an exclusive lock (``flock``) on native ports so a second process cannot
        share the port (a classic cause of "readiness to read but returned no data").
    write_timeout_s : float
        Write timeout, s.

    Returns
    -------
    serial.SerialBase
        The open port.

    Raises
    ------
    MissingDependencyError
        If pyserial is not installed.
    PortUnavailableError
        If the port cannot be opened; the message names the device and the URL.
    """
    serial = import_pyserial(device)
    try:
        port = serial.serial_for_url(url, baudrate=baudrate, timeout=0,
                                     write_timeout=write_timeout_s, exclusive=exclusive,
                                     do_not_open=True)
        port.open()
    except (OSError, ValueError) as exc:  # SerialException is an OSError
        raise PortUnavailableError(f"{device}: cannot open serial port {url!r}: {exc}") from exc
    return port


def _fileno(port: Any) -> int | None:
    try:
        return int(port.fileno())
    except (AttributeError, OSError, ValueError):  # loop:// has no file descriptor
        return None


def read_some(port: Any, timeout_s: float, max_bytes: int = _READ_CHUNK) -> bytes:
    """Wait up to ``timeout_s`` for input, then return everything available.

    Parameters
    ----------
    port : serial.SerialBase
        A port opened by :func:`open_serial` (``timeout=0``).
    timeout_s : float
        Longest wait, s; 0 polls.
    max_bytes : int
        Most bytes returned.

    Returns
    -------
    bytes
        Possibly empty.

    Raises
    ------
    serial.SerialException
        On a disconnected device (an ``OSError`` subclass).
    """
    fd = _fileno(port)
    if fd is not None:
        ready, _, _ = select.select([fd], [], [], max(timeout_s, 0.0))
        return port.read(max_bytes) if ready else b""
    deadline = time.monotonic() + timeout_s
    while True:
        data = port.read(max_bytes)
        remaining = deadline - time.monotonic()
        if data or remaining <= 0:
            return data
        time.sleep(min(0.002, remaining))


class SerialReader:
    """Daemon thread feeding received bytes to a callback; an unplug never crashes it.

    Parameters
    ----------
    port : serial.SerialBase
        Open port (``timeout=0``); the reader never closes it.
    on_data : callable
        ``on_data(data, t_ns)`` with the bytes and their host receive time (``clock``). An
        exception in it is logged and counted in :attr:`callback_errors`; reading goes on.
    clock : Clock
        Stamps received chunks.
    name : str
        Device name (thread name, messages).
    url : str
        Port URL for messages.
    on_lost : callable or None
        Called once with the :class:`LinkLostError` when the link fails.
    """

    def __init__(self, port: Any, on_data: Callable[[bytes, int], None], *, clock: Clock,
                 name: str, url: str = "",
                 on_lost: Callable[[LinkLostError], None] | None = None) -> None:
        self.port = port
        self.on_data = on_data
        self.clock = clock
        self.name = name
        self.url = url
        self.on_lost = on_lost
        self.reconnect_requested = threading.Event()
        self.error: LinkLostError | None = None
        self.callback_errors = 0
        self.bytes_read = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"{name}-reader", daemon=True)

    def start(self) -> SerialReader:
        """Start the thread; returns ``self``."""
        self._thread.start()
        return self

    def stop(self) -> None:
        """Ask the thread to end and join it (idempotent)."""
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(_JOIN_S)
            if self._thread.is_alive():
                log.warning("%s: reader thread did not stop within %.1f s", self.name, _JOIN_S)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = read_some(self.port, _POLL_S)
            except (OSError, ValueError) as exc:  # SerialException, EBADF after a close
                if self._stop.is_set():
                    return
                self.error = LinkLostError(f"{self.name}: link lost on {self.url!r}: {exc}")
                self.reconnect_requested.set()
                if self.on_lost is not None:
                    self.on_lost(self.error)
                return
            if not data:
                continue
            self.bytes_read += len(data)
            try:
                self.on_data(data, self.clock.now_ns())
            except Exception:
                self.callback_errors += 1
                log.exception("%s: error while handling received bytes", self.name)


class DeviceTimeMapper:
    """Map a device clock to host time: ``host = device + offset``.

    The offset is the minimum of ``host - device`` over the last ``window`` samples: the
    least-delayed arrival bounds the transport latency, and a window (rather than an
    all-time minimum) follows slow drift between the clocks.

    Samples that arrive together in one read (a twin's write block, a USB transfer) share
    that read's host time (their ``log_time``); within such a chunk the last sample is the
    least delayed, so the minimum follows it and the mapped times stay evenly spaced at the
    device's own spacing. Right after a reset the mapped time of each sample is its own
    receive time until a less delayed one arrives (the first chunk maps to its receive
    time); drivers reset the mapper on a reconnect and on a clock skip.

    Parameters
    ----------
    window : int
        Samples in the sliding minimum.
    """

    def __init__(self, window: int = 256) -> None:
        self.window = window
        self._mins: deque[tuple[int, int]] = deque()  # (sample number, offset) increasing
        self._count = 0

    def reset(self) -> None:
        """Forget the offset (after a reconnect or a device clock reset)."""
        self._mins.clear()
        self._count = 0

    @property
    def offset_ns(self) -> int | None:
        """Current offset host - device, ns (None before the first sample)."""
        return self._mins[0][1] if self._mins else None

    def update(self, device_s: float, host_ns: int) -> int:
        """Add one observation and return the device time mapped to host time, ns."""
        offset = host_ns - round(device_s * 1e9)
        mins = self._mins
        while mins and mins[-1][1] >= offset:
            mins.pop()
        mins.append((self._count, offset))
        if mins[0][0] <= self._count - self.window:
            mins.popleft()
        self._count += 1
        return round(device_s * 1e9) + mins[0][1]

    def to_host(self, device_s: float) -> int | None:
        """Device time mapped with the current offset, ns (None before any sample)."""
        offset = self.offset_ns
        return None if offset is None else round(device_s * 1e9) + offset


class SerialStreamDriver(Driver):
    """Base of the streaming serial drivers: open, handshake, stream, reconnect.

    Subclasses implement :meth:`_on_bytes` and, as needed, the hooks :meth:`_open_link`
    (open the port and make sure the device answers), :meth:`_handshake` (identify the
    device), :meth:`_setup` (configure it), :meth:`_begin_stream`, :meth:`_end_stream` and
    :meth:`_on_link_reset`. Samples must go through :meth:`emit` (main stream, counted in
    :attr:`stats`) or :meth:`emit_aux` (secondary streams, not counted) so that the
    watchdog sees them.

    Parameters
    ----------
    name : str
        Device name.
    url : str
        pyserial URL of the port.
    clock : Clock or None
        Host clock for sample stamps.
    baudrate : int
        Line rate, baud.
    exclusive : bool
        Exclusive lock on native ports.
    reconnect : bool
        Supervise the link and reconnect after an unplug or a silent stream.
    watchdog_s : float or None
        A streaming link without a main-stream sample for this long (real time) is
        reopened; None disables the watchdog (unplugs are still handled).
    backoff_initial_s, backoff_max_s : float
        Exponential backoff between reconnect attempts, s.
    settle_s : float
        Pause after opening the port before talking to the device, s (the LPMS start-up
        sequence waits about 0.25 s; an Arduino resets when the port opens).

    Attributes
    ----------
    link_state : {"closed", "open", "streaming", "reconnecting", "lost"}
        Where the link is; "lost" only when ``reconnect`` is off.
    last_error : Exception or None
        Why the link last failed (or the last failed reconnect attempt), for diagnosis.
    stats : StreamStats
        Main-stream health; ``stats.reconnects`` counts successful reconnects.

    Notes
    -----
    pyserial's ``socket://`` ``close()`` sleeps 0.3 s ("give the server some time"), so a
    reconnect over TCP takes at least that long.
    """

    family = "serial"

    def __init__(self, name: str, url: str, *, clock: Clock | None = None,
                 baudrate: int = 115200, exclusive: bool = True, reconnect: bool = True,
                 watchdog_s: float | None = 1.0, backoff_initial_s: float = 0.1,
                 backoff_max_s: float = 2.0, settle_s: float = 0.0) -> None:
        super().__init__(name, clock=clock)
        self.url = url
        self.baudrate = baudrate
        self.exclusive = exclusive
        self.reconnect = reconnect
        self.watchdog_s = watchdog_s
        self.backoff_initial_s = backoff_initial_s
        self.backoff_max_s = backoff_max_s
        self.settle_s = settle_s
        self.last_error: Exception | None = None
        self.link_state: Literal["closed", "open", "streaming", "reconnecting", "lost"] = (
            "closed")
        self._port: Any = None
        self._reader: SerialReader | None = None
        self._supervisor: threading.Thread | None = None
        self._stop_evt = threading.Event()
        self._lock = threading.RLock()
        self._last_alive = time.monotonic()

    # ------------------------------------------------------------------ hooks
    def _open_link(self) -> Any:
        """Open the port (and make sure the device answers); return it."""
        return open_serial(self.url, device=self.name, baudrate=self.baudrate,
                           exclusive=self.exclusive)

    def _handshake(self, port: Any) -> None:
        """Identify the device on a freshly opened port (connect phase)."""

    def _setup(self, port: Any) -> None:
        """Configure the device (configure phase, and again after each reconnect)."""

    def _begin_stream(self, port: Any) -> None:
        """Make the device stream (start phase, and again after each reconnect)."""

    def _end_stream(self, port: Any) -> None:
        """Best effort: quiet the device on stop."""

    def _on_link_reset(self) -> None:
        """Forget per-link state (partial frames, clock offsets) before a reconnect."""

    @abc.abstractmethod
    def _on_bytes(self, data: bytes, t_ns: int) -> None:
        """Handle bytes received at host time ``t_ns`` (reader thread)."""

    # ------------------------------------------------------------------ life cycle
    @property
    def port(self) -> Any:
        """The open pyserial port, or None."""
        return self._port

    def _require_port(self) -> Any:
        if self._port is None:
            raise DeviceError(f"{self.name}: not connected (call connect() first)")
        return self._port

    def _check_cancel(self) -> None:
        """Raise inside a wait loop once :meth:`stop` was called during a reconnect."""
        if self._stop_evt.is_set() and self.link_state == "reconnecting":
            raise DeviceError(f"{self.name}: stopped")

    def _settle(self) -> None:
        if self.settle_s > 0:
            time.sleep(self.settle_s)

    def _close_port(self, port: Any) -> None:
        with contextlib.suppress(Exception):
            port.close()

    def connect(self) -> None:
        """Open the port and run the handshake; idempotent while connected.

        Raises
        ------
        MissingDependencyError
            If pyserial is not installed.
        PortUnavailableError
            If the port does not open (the message names the URL).
        DeviceError
            If the device does not answer as expected.
        """
        with self._lock:
            if self._port is not None:
                return
            self._stop_evt.clear()
            port = self._open_link()
            try:
                self._handshake(port)
            except BaseException:
                self._close_port(port)
                raise
            self._port = port
            self.link_state = "open"

    def configure(self) -> None:
        """Put the device in its configured state (raises :class:`DeviceError`)."""
        with self._lock:
            self._setup(self._require_port())

    def start(self, sink: SampleSink) -> None:
        """Start streaming into ``sink`` from the reader thread (and supervise the link)."""
        with self._lock:
            if self.streaming:
                return
            port = self._require_port()
            self._sink = sink
            self._begin_stream(port)
            self._stop_evt.clear()
            self._running.set()
            self.link_state = "streaming"
            self._mark_alive()
            self._start_reader(port)
            if self.reconnect:
                self._supervisor = threading.Thread(target=self._supervise,
                                                    name=f"{self.name}-link", daemon=True)
                self._supervisor.start()

    def stop(self) -> None:
        """Stop streaming and join the threads (idempotent); the port stays open."""
        self._stop_evt.set()
        supervisor, self._supervisor = self._supervisor, None
        if supervisor is not None and supervisor is not threading.current_thread():
            supervisor.join(_JOIN_S + 5.0)
            if supervisor.is_alive():
                log.warning("%s: link supervisor did not stop in time", self.name)
        self._stop_reader()
        with self._lock:
            if self._running.is_set() and self._port is not None:
                with contextlib.suppress(Exception):
                    self._end_stream(self._port)
            self._running.clear()
            if self._port is not None:
                self.link_state = "open"

    def close(self) -> None:
        """Stop and release the port (idempotent)."""
        self.stop()
        with self._lock:
            port, self._port = self._port, None
            if port is not None:
                self._close_port(port)
            self.link_state = "closed"

    # ------------------------------------------------------------------ samples
    def _mark_alive(self) -> None:
        self._last_alive = time.monotonic()

    def emit(self, stream: str, data: dict[str, Any], *, counter: int | None = None,
             device_time_ns: int | None = None, log_time_ns: int | None = None) -> Sample:
        """Deliver one main-stream sample (counted in :attr:`stats`, feeds the watchdog)."""
        self._mark_alive()
        return super().emit(stream, data, counter=counter, device_time_ns=device_time_ns,
                            log_time_ns=log_time_ns)

    def emit_aux(self, stream: str, data: dict[str, Any], *, publish_time_ns: int | None = None,
                 log_time_ns: int | None = None, counter: int | None = None) -> Sample:
        """Deliver one sample of a secondary stream (not counted in :attr:`stats`)."""
        t = self.clock.now_ns() if log_time_ns is None else log_time_ns
        sample = Sample(self.name, stream, t, publish_time_ns if publish_time_ns else t,
                        counter, data)
        if self._sink is not None:
            self._sink(sample)
        return sample

    # ------------------------------------------------------------------ supervision
    def _start_reader(self, port: Any) -> None:
        self._reader = SerialReader(port, self._on_bytes, clock=self.clock, name=self.name,
                                    url=self.url, on_lost=self._on_lost).start()

    def _on_lost(self, error: LinkLostError) -> None:
        self.last_error = error
        if not self.reconnect:  # nobody will reopen the link: say so
            self.link_state = "lost"
            log.warning("%s: %s (reconnect disabled)", self.name, error)

    def _stop_reader(self) -> None:
        reader, self._reader = self._reader, None
        if reader is not None:
            reader.stop()

    def _supervise(self) -> None:
        while not self._stop_evt.is_set():
            reader = self._reader
            lost = reader is None or reader.reconnect_requested.wait(_POLL_S)
            if self._stop_evt.is_set():
                return
            silent_s = time.monotonic() - self._last_alive
            if not lost and not (self.watchdog_s and silent_s > self.watchdog_s):
                continue
            if lost and reader is not None and reader.error is not None:
                self.last_error = reader.error
            else:
                self.last_error = LinkLostError(
                    f"{self.name}: no sample for {silent_s:.2f} s on {self.url!r}")
            log.warning("%s: %s; reconnecting", self.name, self.last_error)
            self._recover()

    def _recover(self) -> None:
        self.link_state = "reconnecting"
        self._stop_reader()
        with self._lock:
            port, self._port = self._port, None
        if port is not None:
            self._close_port(port)
        self._on_link_reset()
        for delay in backoff_delays(self.backoff_initial_s, self.backoff_max_s):
            if self._stop_evt.wait(delay):
                return
            port = None
            try:
                port = self._open_link()
                self._handshake(port)
                self._setup(port)
                self._begin_stream(port)
            except (DeviceError, OSError, ValueError) as exc:
                self.last_error = exc
                if port is not None:
                    self._close_port(port)
                log.info("%s: reconnect attempt failed: %s", self.name, exc)
                continue
            with self._lock:
                if self._stop_evt.is_set():
                    self._close_port(port)
                    return
                self._port = port
                self.stats.reconnects += 1
                self.stats.last_counter = None
                self.link_state = "streaming"
                self._mark_alive()
                self._start_reader(port)
            log.info("%s: reconnected to %s", self.name, self.url)
            return


# --------------------------------------------------------------------------------------
# Twin-side byte pipes
# --------------------------------------------------------------------------------------


class TwinPipe(Protocol):
    """The device end of a serial link, as a twin sees it."""

    @property
    def url(self) -> str:
        """Where the driver connects (pyserial URL)."""
        ...

    def read(self, max_bytes: int = _READ_CHUNK, timeout: float = 0.0) -> bytes: ...

    def write(self, data: bytes) -> int: ...

    def disconnect(self, down_s: float | None = 0.0) -> None: ...

    def line_baudrate(self) -> int | None: ...

    def close(self) -> None: ...


def _termios_bauds() -> dict[int, int]:
    rates = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 921600, 1000000)
    return {getattr(termios, f"B{r}"): r for r in rates if hasattr(termios, f"B{r}")}


_TERMIOS_BAUDS = _termios_bauds()


class PtyPair:
    """A raw pseudo-terminal pair: the driver opens :attr:`url`, the twin uses the master.

    Parameters
    ----------
    link : str or Path or None
        Optional stable symlink to the slave path (replaced atomically when the pair is
        recreated after :meth:`disconnect`). Without one, :attr:`url` is the slave path.
    """

    def __init__(self, link: str | Path | None = None) -> None:
        self.link = Path(link) if link is not None else None
        self.master_fd = -1
        self._slave_fd = -1
        self.slave_path = ""
        self._down_until: float | None = None
        self._closed = False
        self._open()

    def _open(self) -> None:
        master, slave = os.openpty()
        tty.setraw(master)
        tty.setraw(slave)
        os.set_blocking(master, False)
        self.master_fd, self._slave_fd = master, slave
        self.slave_path = os.ttyname(slave)
        if self.link is not None:
            tmp = self.link.with_name(self.link.name + ".tmp")
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            os.symlink(self.slave_path, tmp)
            os.replace(tmp, self.link)
        self._down_until = None

    @property
    def url(self) -> str:
        """Path the driver opens: the link if any, else the slave path."""
        return str(self.link) if self.link is not None else self.slave_path

    @property
    def is_up(self) -> bool:
        return self.master_fd >= 0

    def _revive_if_due(self) -> None:
        if (not self.is_up and not self._closed and self._down_until is not None
                and time.monotonic() >= self._down_until):
            self._open()

    def revive(self) -> None:
        """Recreate the pair now after :meth:`disconnect` (no-op when up)."""
        if not self.is_up and not self._closed:
            self._open()

    def read(self, max_bytes: int = _READ_CHUNK, timeout: float = 0.0) -> bytes:
        """Bytes the driver wrote (waits up to ``timeout`` s; empty when none or down)."""
        self._revive_if_due()
        if not self.is_up:
            if timeout > 0:
                time.sleep(timeout)
            return b""
        try:
            ready, _, _ = select.select([self.master_fd], [], [], max(timeout, 0.0))
            return os.read(self.master_fd, max_bytes) if ready else b""
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError as exc:  # EIO: no slave open (should not happen: we hold one)
            if exc.errno == errno.EIO:
                return b""
            raise

    def write(self, data: bytes) -> int:
        """Send bytes to the driver; returns the count written (drops on overflow/down)."""
        self._revive_if_due()
        if not self.is_up or not data:
            return 0
        try:
            return os.write(self.master_fd, data)
        except (BlockingIOError, InterruptedError):
            return 0  # the driver is not reading: the bytes are lost, as on a real UART
        except OSError as exc:
            if exc.errno == errno.EIO:
                return 0
            raise

    def line_baudrate(self) -> int | None:
        """Baud rate the driver set on its end (termios of the pair), or None."""
        if not self.is_up:
            return None
        try:
            speed = termios.tcgetattr(self.master_fd)[5]
        except termios.error:
            return None
        return _TERMIOS_BAUDS.get(speed)

    def disconnect(self, down_s: float | None = 0.0) -> None:
        """Unplug: close both ends (the driver's reads fail), recreate after ``down_s``.

        Parameters
        ----------
        down_s : float or None
            Seconds until a new pair appears (behind :attr:`link`, if any); None keeps it
            down until :meth:`revive`.
        """
        self._close_fds()
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()
        self._down_until = None if down_s is None else time.monotonic() + down_s

    def _close_fds(self) -> None:
        for fd in (self.master_fd, self._slave_fd):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self.master_fd = self._slave_fd = -1

    def close(self) -> None:
        """Close both ends and remove the link (idempotent)."""
        self._closed = True
        self._close_fds()
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()

    def __enter__(self) -> PtyPair:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class TcpSerialServer:
    """A TCP byte pipe for ``socket://`` drivers: one client at a time, survives drops.

    Parameters
    ----------
    port : int
        TCP port on 127.0.0.1; 0 picks a free one (see :attr:`port`).
    host : str
        Listening address.
    """

    def __init__(self, port: int = 0, host: str = "127.0.0.1") -> None:
        self.host = host
        self.port = port
        self._listener: socket.socket | None = None
        self._client: socket.socket | None = None
        self._down_until: float | None = None
        self._closed = False
        self.clients_accepted = 0
        self._listen()

    def _listen(self) -> None:
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            listener.bind((self.host, self.port))
            listener.listen(2)
        except OSError:
            listener.close()
            raise
        listener.setblocking(False)
        self.port = listener.getsockname()[1]
        self._listener = listener
        self._down_until = None

    @property
    def url(self) -> str:
        """``socket://host:port`` for pyserial."""
        return f"socket://{self.host}:{self.port}"

    @property
    def connected(self) -> bool:
        """True while a client is connected."""
        return self._client is not None

    def _revive_if_due(self) -> None:
        if (self._listener is None and not self._closed and self._down_until is not None
                and time.monotonic() >= self._down_until):
            self._listen()

    def revive(self) -> None:
        """Listen again now after :meth:`disconnect` (no-op when listening)."""
        if self._listener is None and not self._closed:
            self._listen()

    def _accept(self) -> None:
        if self._listener is None:
            return
        try:
            client, _ = self._listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        client.setblocking(False)
        client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._drop_client()  # a new client replaces the current one
        self._client = client
        self.clients_accepted += 1

    def _drop_client(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            with contextlib.suppress(OSError):
                client.shutdown(socket.SHUT_RDWR)
            client.close()

    def read(self, max_bytes: int = _READ_CHUNK, timeout: float = 0.0) -> bytes:
        """Bytes from the client (waits up to ``timeout`` s; accepts a pending client)."""
        self._revive_if_due()
        watched = [s for s in (self._listener, self._client) if s is not None]
        if not watched:
            if timeout > 0:
                time.sleep(timeout)
            return b""
        ready, _, _ = select.select(watched, [], [], max(timeout, 0.0))
        if self._listener is not None and self._listener in ready:
            self._accept()
            return b""
        client = self._client
        if client is None or client not in ready:
            return b""
        try:
            data = client.recv(max_bytes)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            data = b""
        if not data:  # the client went away
            self._drop_client()
        return data

    def write(self, data: bytes) -> int:
        """Send to the client; returns bytes sent (0 without a client; drops on overflow)."""
        self._revive_if_due()
        if self._client is None:
            self._accept()
        client = self._client
        if client is None or not data:
            return 0
        try:
            return client.send(data)
        except (BlockingIOError, InterruptedError):
            return 0
        except OSError:
            self._drop_client()
            return 0

    def line_baudrate(self) -> int | None:
        """Always None: a TCP link has no baud rate."""
        return None

    def disconnect(self, down_s: float | None = 0.0) -> None:
        """Drop the client; with ``down_s`` > 0 (or None) also refuse connections.

        Parameters
        ----------
        down_s : float or None
            Seconds during which connects are refused (the listener is closed and reopened
            on the same port); 0 only drops the client; None refuses until :meth:`revive`.
        """
        self._drop_client()
        if down_s == 0.0:
            return
        if self._listener is not None:
            self._listener.close()
            self._listener = None
        self._down_until = None if down_s is None else time.monotonic() + down_s

    def close(self) -> None:
        """Close the client and the listener (idempotent)."""
        self._closed = True
        self._drop_client()
        if self._listener is not None:
            self._listener.close()
            self._listener = None

    def __enter__(self) -> TcpSerialServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------------------
# Twin base
# --------------------------------------------------------------------------------------


class FaultInjector:
    """Seeded draws for a :class:`~devices.core.FaultPlan` (per streamed frame or line)."""

    def __init__(self, plan: FaultPlan) -> None:
        self.plan = plan
        self.rng = random.Random(plan.seed)
        self.dropped = 0
        self.corrupted = 0
        self.disconnects = 0

    def drop(self) -> bool:
        """True when this frame is to be dropped."""
        if self.plan.dropout_prob and self.rng.random() < self.plan.dropout_prob:
            self.dropped += 1
            return True
        return False

    def corrupt(self, data: bytes, *, keep_tail: int = 0, xor: int | None = None) -> bytes:
        """With ``corrupt_prob``, flip one byte of ``data`` (not in the last ``keep_tail``).

        ``xor`` fixes the bit pattern (e.g. 0x80 makes an ASCII byte invalid); by default a
        random non-zero pattern is used.
        """
        if not self.plan.corrupt_prob or len(data) <= keep_tail:
            return data
        if self.rng.random() >= self.plan.corrupt_prob:
            return data
        index = self.rng.randrange(len(data) - keep_tail)
        pattern = xor if xor is not None else self.rng.randrange(1, 256)
        self.corrupted += 1
        buf = bytearray(data)
        buf[index] ^= pattern
        return bytes(buf)

    def delay_ns(self) -> int:
        """Extra send delay, uniform in ``[0, jitter_s]``, ns."""
        if not self.plan.jitter_s:
            return 0
        return round(self.rng.uniform(0.0, self.plan.jitter_s) * 1e9)

    def disconnect_due(self, elapsed_s: float) -> bool:
        """True once, when ``elapsed_s`` first reaches ``disconnect_after_s``."""
        after = self.plan.disconnect_after_s
        if after is None or self.disconnects or elapsed_s < after:
            return False
        self.disconnects += 1
        return True

    def stuck(self, elapsed_s: float) -> bool:
        """True once ``elapsed_s`` has reached ``stuck_after_s``."""
        after = self.plan.stuck_after_s
        return after is not None and elapsed_s >= after


class SerialTwin(Twin):
    """Serving loop of a serial twin: transport, receive, streamed output with faults.

    Subclasses implement :meth:`_on_receive` (bytes from the driver), :meth:`_stream_due`
    (streamed items due by a time, each subject to dropout, corruption and jitter) and
    :meth:`_next_due_ns`; :meth:`_power_cycle` resets the device after a simulated unplug.
    Replies go straight out through :meth:`reply` (no faults: tests stay deterministic).

    Streamed output goes out in blocks of clock time: every ``write_block_s`` (on a grid
    from the start) the loop wakes, makes every item scheduled by then (each with its own
    scheduled time, so device counters and timestamps stay exact) and writes everything
    due in one write, as a USB-serial adapter does with its latency timer (FTDI: 16 ms).
    On a clock faster than real time a block lasts at least ``min_wake_s`` of real time
    (``max(write_block_s, min_wake_s * speed)`` of clock time), so a dry run at ``--speed
    N`` does not wake the loop N times as often. Bytes from the driver wake the loop at
    once; items due by then are written before the reply, so the wire order is that of the
    device. The loop waits in real time, the clock time divided by the clock's ``speed``.
    ``write_block_s=0`` writes each item when due. A clock
    :meth:`~devices.core.ScaledClock.skip` calls :meth:`_on_clock_skip`: the device pauses
    over the skipped time instead of catching it up in a burst.

    Parameters
    ----------
    name : str
        Device name.
    transport : {"pty", "tcp"}
        Byte pipe: a pty pair (behind a stable symlink in a private temporary folder,
        unless ``link`` is given) or a TCP server on 127.0.0.1.
    port : int
        TCP port (0 picks a free port).
    link : str or Path or None
        Symlink path for the pty (its folder must exist).
    clock : Clock or None
        Drives the output schedule.
    faults : FaultPlan or None
        Faults to inject.
    write_block_s : float
        Clock time gathered into one write, s (0: one write per item).
    min_wake_s : float
        Shortest real time between two block writes, s (matters above real-time speed).

    Attributes
    ----------
    bytes_sent : int
        Bytes written to the pipe.
    bytes_dropped : int
        Bytes the pipe did not take (no reader, full buffer): lost, as on a real UART.
    """

    family = "serial"

    def __init__(self, name: str, *, transport: Literal["pty", "tcp"] = "pty", port: int = 0,
                 link: str | Path | None = None, clock: Clock | None = None,
                 faults: FaultPlan | None = None,
                 write_block_s: float = DEFAULT_WRITE_BLOCK_S,
                 min_wake_s: float = DEFAULT_MIN_WAKE_S) -> None:
        super().__init__(name, clock=clock, faults=faults)
        if transport not in ("pty", "tcp"):
            raise ValueError(f"transport must be 'pty' or 'tcp', got {transport!r}")
        if not write_block_s >= 0 or not min_wake_s >= 0:
            raise ValueError(f"write_block_s and min_wake_s must be >= 0, got "
                             f"{write_block_s}, {min_wake_s}")
        self.write_block_s = float(write_block_s)
        self.min_wake_s = float(min_wake_s)
        speed = float(getattr(self.clock, "speed", 1.0)) or 1.0
        self._speed = speed
        self._block_ns = (round(max(self.write_block_s, self.min_wake_s * speed) * 1e9)
                          if self.write_block_s > 0 else 0)
        self._epoch = getattr(self.clock, "epoch", 0)
        self._next_flush_ns = 0
        self.transport = transport
        self.tcp_port = port
        self.link = link
        self.injector = FaultInjector(self.faults)
        self.pipe: PtyPair | TcpSerialServer | None = None
        self._tmpdir: str | None = None
        self._thread: threading.Thread | None = None
        self._stop_evt = threading.Event()
        self._outbox: deque[tuple[int, bytes]] = deque()  # (send time ns, bytes), in order
        self._last_send_ns = 0
        self._pending_disconnect: list[float | None] = []
        self.t_start_ns = 0
        self.bytes_sent = 0
        self.bytes_dropped = 0
        self.errors = 0

    # ------------------------------------------------------------------ hooks
    @abc.abstractmethod
    def _on_receive(self, data: bytes, now_ns: int) -> None:
        """Handle bytes from the driver."""

    @abc.abstractmethod
    def _stream_due(self, now_ns: int) -> Sequence[tuple[int, bytes]]:
        """Streamed items ``(scheduled time ns, bytes)`` due by ``now_ns``."""

    @abc.abstractmethod
    def _next_due_ns(self) -> int | None:
        """Clock time of the next streamed item (None: nothing scheduled)."""

    def _power_cycle(self, now_ns: int) -> None:
        """Return to the power-on state (after a simulated unplug)."""

    def _on_disconnect(self) -> bytes:
        """Bytes to send just before a simulated unplug (e.g. half a line)."""
        return b""

    def _keep_tail(self) -> int:
        """Trailing bytes of an item never corrupted (terminators)."""
        return 0

    def _corrupt_pattern(self) -> int | None:
        return None

    def _on_clock_skip(self, now_ns: int) -> None:
        """The clock jumped over idle time (:meth:`~devices.core.ScaledClock.skip`): restart
        the stream schedule at ``now_ns`` (the device pauses; nothing is made in a burst)."""

    # ------------------------------------------------------------------ life cycle
    @property
    def address(self) -> str:
        if self.pipe is None:
            raise RuntimeError(f"{self.name}: twin not started")
        return self.pipe.url

    def start(self) -> None:
        if self._thread is not None:
            return
        if self.transport == "pty":
            link = self.link
            if link is None:
                self._tmpdir = tempfile.mkdtemp(prefix="exolab-pty-")
                link = Path(self._tmpdir) / f"tty-{self.name}"
            self.pipe = PtyPair(link)
        else:
            self.pipe = TcpSerialServer(self.tcp_port)
        self._stop_evt.clear()
        self.t_start_ns = self._next_flush_ns = self.clock.now_ns()
        self._power_cycle(self.t_start_ns)
        self._thread = threading.Thread(target=self._serve, name=f"{self.name}-twin",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop_evt.set()
        thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join(_JOIN_S)
        if self.pipe is not None:
            self.pipe.close()
        if self._tmpdir is not None:
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self._tmpdir = None

    def reply(self, data: bytes) -> None:
        """Send a reply at once (no fault injection)."""
        if self.pipe is not None:
            self._write(self.pipe, data)

    def _write(self, pipe: PtyPair | TcpSerialServer, data: bytes) -> None:
        sent = pipe.write(data)
        self.bytes_sent += sent
        self.bytes_dropped += len(data) - sent

    def disconnect(self, down_s: float | None = 0.5) -> None:
        """Simulate an unplug (done by the serving thread at its next loop).

        Parameters
        ----------
        down_s : float or None
            Seconds until the device is back (new pty behind the same link, or the TCP
            port accepting again); None keeps it away until ``pipe.revive()``.
        """
        self._pending_disconnect.append(down_s)

    def _unplug(self, pipe: PtyPair | TcpSerialServer, down_s: float | None) -> None:
        tail = self._on_disconnect()
        if tail:
            pipe.write(tail)
        pipe.disconnect(down_s)
        self._outbox.clear()
        self._power_cycle(self.clock.now_ns())

    # ------------------------------------------------------------------ loop
    def _serve(self) -> None:
        pipe = self.pipe
        assert pipe is not None
        while not self._stop_evt.is_set():
            try:
                self._serve_once(pipe)
            except Exception:  # a twin must keep serving; count and go on
                self.errors += 1
                log.exception("%s: twin error", self.name)
                time.sleep(_POLL_S)

    def _serve_once(self, pipe: PtyPair | TcpSerialServer) -> None:
        now = self.clock.now_ns()
        epoch = getattr(self.clock, "epoch", 0)
        if epoch != self._epoch:
            self._epoch = epoch
            self._on_clock_skip(now)
            self._next_flush_ns = now
        if self.injector.disconnect_due((now - self.t_start_ns) / 1e9):
            self._pending_disconnect.append(self.faults.reconnect_after_s)
        if self._pending_disconnect:
            self._unplug(pipe, self._pending_disconnect.pop(0))
            return
        if now >= self._next_flush_ns:
            self._flush(pipe, now)
            if self._block_ns > 0:  # the next grid point after now
                blocks = (now - self.t_start_ns) // self._block_ns + 1
                self._next_flush_ns = self.t_start_ns + blocks * self._block_ns
        data = pipe.read(timeout=self._wait_s(now))
        if data:
            now = self.clock.now_ns()
            self._flush(pipe, now)  # what the device sent before it got the bytes
            self._on_receive(data, now)

    def _flush(self, pipe: PtyPair | TcpSerialServer, now: int) -> None:
        """Make the streamed items due by ``now`` and write every item due, in one write."""
        outbox = self._outbox
        for t_sched, item in self._stream_due(now):
            if self.injector.drop():
                continue
            item = self.injector.corrupt(item, keep_tail=self._keep_tail(),
                                         xor=self._corrupt_pattern())
            # a serial line never reorders: jitter delays, but keeps the order
            t_send = max(t_sched + self.injector.delay_ns(), self._last_send_ns)
            self._last_send_ns = t_send
            outbox.append((t_send, item))
        if outbox and outbox[0][0] <= now:
            chunks = []
            while outbox and outbox[0][0] <= now:
                chunks.append(outbox.popleft()[1])
            self._write(pipe, b"".join(chunks))

    def _wait_s(self, now: int) -> float:
        """Real time until the loop must wake for the next item or block, s."""
        due = self._next_due_ns()
        if self._outbox:
            head = self._outbox[0][0]
            due = head if due is None else min(due, head)
        if due is None:
            return _POLL_S
        if self._block_ns > 0:
            due = max(due, self._next_flush_ns)
        return min(max((due - now) / 1e9 / self._speed, 0.0), _POLL_S)


# --------------------------------------------------------------------------------------
# Configuration helpers (factories)
# --------------------------------------------------------------------------------------


def take_options(device: str, options: Any, allowed: Sequence[str],
                 aliases: dict[str, str] | None = None) -> dict[str, Any]:
    """Copy a configuration mapping, resolve aliases and reject unknown keys.

    Parameters
    ----------
    device : str
        Device name for the error message.
    options : mapping or None
        Configuration as read from a file.
    allowed : sequence of str
        Accepted keys (after alias resolution).
    aliases : dict or None
        ``{alias: key}``, e.g. ``{"rate": "rate_hz"}``.

    Raises
    ------
    ValueError
        On an unknown key or a key given twice through an alias.
    """
    result: dict[str, Any] = {}
    for key, value in dict(options or {}).items():
        real = (aliases or {}).get(key, key)
        if real not in allowed:
            raise ValueError(f"{device}: unknown option {key!r}; expected one of "
                             f"{sorted(set(allowed) | set(aliases or {}))}")
        if real in result:
            raise ValueError(f"{device}: option {real!r} given twice (alias {key!r})")
        result[real] = value
    return result


def fault_plan(value: Any) -> FaultPlan | None:
    """A :class:`~devices.core.FaultPlan` from None, a plan or a mapping of its fields."""
    if value is None or isinstance(value, FaultPlan):
        return value
    return FaultPlan(**dict(value))
