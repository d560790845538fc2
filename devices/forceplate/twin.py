"""Simulated force plate: a TCP server speaking :mod:`scenes_spec.forceplate_wire`.

Physics
-------
The twin owns a :class:`~devices.subject.SimulatedSubject` (given, or built from a
``SubjectConfig``) and advances it in real time by the frame period in the subject's 1 ms
steps; frame ``k`` shows the subject at ``t = k / rate``. The subject's lab-frame ground
reaction ``grf`` and COP become the plate-frame wrench at the transducer origin, a height
``h`` below the surface (:func:`devices.forceplate.codec.lab_to_plate`)::

    F_lab = -grf,   M_lab = r x F_lab with r = (cop_x, cop_y, h),   v_plate = diag(1,-1,-1) v_lab

plus Gaussian channel noise (``noise_n``, ``noise_nm``) and a constant channel offset
(``channel_offsets``: the residual baseline the Bertec manual says to remove in software
even after the hardware autozero; the driver's ``tare`` removes it). When the subject steps
off (:meth:`step_off`) the plate sees only offsets and noise.

Timing
------
Frame ``k`` is due at ``start + k / rate`` (host clock). The twin sends in blocks of
``send_block_s`` (default 10 ms of *clock* time, i.e. 10 frames at 1000 Hz): it wakes once
per block deadline (the due time of the block's last frame), advances the subject once by the
block's steps, and writes the block's frames in one ``sendall``; ``send_block_s=0`` keeps one
write per frame. When the loop is late it sends every due frame in one batch, so the stream
never drifts. Every frame keeps its own counter and device timestamp, so rates, counts and
gaps do not depend on the block size; only the receive time of a block's earlier frames is up
to one block later than their due time. The device timestamp of frame ``k`` is
``device_time_origin_ns + k / rate (1 + drift_ppm 1e-6)`` (clock drift against the host).

Connection sequence
-------------------
Per client: HELLO, then one status every ``status_step_s``: LOOKING_FOR_DEVICES,
INITIALIZING_DEVICES, DEVICES_READY, STREAM_SUCCESSFUL (data frames start), and with
``autozero`` AUTOZERO_WORKING and, ``autozero_s`` later, AUTOZERO_ZEROFOUND. The plate keeps
running while nobody is connected (its counter advances), as a real bridge does. Commands:
SEND_HELLO, SEND_STATUS.

Faults
------
:class:`~devices.core.FaultPlan`: ``dropout_prob`` (frame generated, not sent: a counter
gap), ``corrupt_prob`` (one byte flipped: the parser counts it), ``jitter_s`` (extra send
delay, order kept), ``disconnect_after_s`` / ``reconnect_after_s`` (drop the client once,
refuse connections for a while), ``stuck_after_s`` (values freeze). Drops and corruption are
drawn per frame whatever the block size; with blocks (``send_block_s`` > 0) the jitter delays
each frame from its block's send time. On demand:
:meth:`inject_no_data` (NO_DATA_RECEIVED and a pause), :meth:`inject_fault` /
:meth:`clear_fault` (DEVICE_HAS_FAULTED, no data until cleared), :meth:`disconnect_client`.
"""

from __future__ import annotations

import contextlib
import queue
import select
import socket
import threading
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from devices.core import Clock, FaultPlan, Twin
from devices.forceplate.codec import FrameParser
from devices.subject import SimulatedSubject, SubjectConfig, SubjectFrame
from scenes_spec.forceplate_wire import (
    CHANNEL_NAMES,
    COUNTER_MODULO,
    Command,
    CommandMessage,
    Status,
    encode_data,
    encode_hello,
    encode_status,
)

__all__ = ["DEFAULT_CHANNEL_OFFSETS", "ForcePlateTwin"]

DEFAULT_CHANNEL_OFFSETS = (2.5, -1.8, 9.0, 0.35, -0.25, 0.05)
"""Constant baseline per channel (Fx, Fy, Fz [N], Mx, My, Mz [N m]) that tare removes."""

_MAX_SLEEP_NS = 20_000_000


@dataclass
class _Client:
    sock: socket.socket
    statuses: deque[tuple[int, int, str]] = field(default_factory=deque)  # (due, code, text)
    streaming: bool = False
    last_status: int = int(Status.LOOKING_FOR_DEVICES)
    parser: FrameParser = field(default_factory=FrameParser)


class ForcePlateTwin(Twin):
    """A simulated force-plate bridge on ``tcp://127.0.0.1:PORT`` (module docstring).

    Parameters
    ----------
    name : str
        Device name.
    subject : SimulatedSubject, optional
        The body on the plate (shared with other twins through :attr:`subject`).
    subject_config : SubjectConfig, optional
        Used to build the subject when none is given.
    rate_hz : float
        Frame rate, 1..1000 Hz (the subject steps in 1 ms).
    surface_offset_m : float
        Height ``h`` of the surface above the transducer origin, m (announced in HELLO).
    noise_n, noise_nm : float
        Standard deviation of the channel noise (forces N, moments N m).
    channel_offsets : 6 floats
        Constant baseline per channel.
    drift_ppm : float
        Device clock rate error relative to the host.
    device_time_origin_ns : int
        Device timestamp of frame 0.
    host, port : str, int
        Listening address (port 0: a free port).
    status_step_s, autozero, autozero_s : float, bool, float
        The connection status sequence (see above).
    seed : int
        Noise and fault draws.
    truth_frames : int
        Keep the subject's values of the last ``truth_frames`` frames (for validation).
    send_block_s : float
        Send the frames in blocks of this much clock time, one write per block (at least
        one frame per block); 0 sends every frame on its own deadline.
    clock : Clock, optional
        Host clock; ``faults`` : FaultPlan, optional.
    """

    family = "forceplate"

    def __init__(self, name: str = "forceplate", *, subject: SimulatedSubject | None = None,
                 subject_config: SubjectConfig | None = None, rate_hz: float = 1000.0,
                 surface_offset_m: float = 0.0, noise_n: float = 0.25, noise_nm: float = 0.025,
                 channel_offsets: tuple[float, ...] = DEFAULT_CHANNEL_OFFSETS,
                 drift_ppm: float = 0.0, device_time_origin_ns: int = 0,
                 serial: str = "TWIN-FP-0001", model: str = "exolab ForcePlateTwin",
                 host: str = "127.0.0.1", port: int = 0, status_step_s: float = 0.02,
                 autozero: bool = True, autozero_s: float = 0.1, seed: int = 0,
                 truth_frames: int = 0, send_block_s: float = 0.01,
                 clock: Clock | None = None, faults: FaultPlan | None = None) -> None:
        super().__init__(name, clock=clock, faults=faults)
        if not 0 < rate_hz <= 1000:
            raise ValueError(f"rate_hz must lie in (0, 1000], got {rate_hz}")
        if surface_offset_m < 0:
            raise ValueError("surface_offset_m must be >= 0")
        if not send_block_s >= 0:
            raise ValueError(f"send_block_s must be >= 0, got {send_block_s}")
        self.subject = subject if subject is not None else SimulatedSubject(subject_config)
        self.subject_lock = threading.RLock()
        self.rate_hz = float(rate_hz)
        self.period_ns = int(round(1e9 / rate_hz))
        self.send_block_s = float(send_block_s)
        self.block_frames = max(1, int(round(send_block_s * 1e9)) // self.period_ns)
        self.surface_offset_m = float(surface_offset_m)
        self.noise = np.array([noise_n] * 3 + [noise_nm] * 3, dtype=float)
        self.channel_offsets = np.asarray(channel_offsets, dtype=float).reshape(6)
        self.drift_ppm = float(drift_ppm)
        self.device_time_origin_ns = int(device_time_origin_ns)
        self.serial = serial
        self.model = model
        self.host = host
        self._port = port
        self.status_step_ns = int(status_step_s * 1e9)
        self.autozero = autozero
        self.autozero_ns = int(autozero_s * 1e9)
        self.rng = np.random.default_rng(seed)
        self._fault_rng = np.random.default_rng(self.faults.seed)
        self.latest_frame: SubjectFrame | None = None
        self.truth: deque[tuple[int, float, float, float, float, float]] | None = (
            deque(maxlen=truth_frames) if truth_frames > 0 else None)
        # counters
        self.frames_generated = 0
        self.frames_sent = 0
        self.frames_dropped = 0
        self.frames_corrupted = 0
        self.data_writes = 0  # sendall calls carrying data frames
        self.connections = 0
        self.disconnects = 0
        # threads and sockets
        self._listener: socket.socket | None = None
        self._client: _Client | None = None
        self._pending: queue.Queue[socket.socket] = queue.Queue()
        self._requests: queue.Queue[tuple[str, float]] = queue.Queue()
        self._stop_event = threading.Event()
        self._threads: list[threading.Thread] = []
        self._ready = threading.Event()
        self.start_ns = 0
        self._k = 0
        self._steps_done = 0
        self._last_wrench = [0.0] * 6
        self._paused_until = 0
        self._faulted = False
        self._blackout_until = 0
        self._disconnect_done = False

    # ------------------------------------------------------------------ public API
    @property
    def address(self) -> str:
        """``tcp://127.0.0.1:PORT`` (valid after :meth:`start`)."""
        return f"tcp://{self.host}:{self._port}"

    @property
    def port(self) -> int:
        return self._port

    @property
    def next_counter(self) -> int:
        """Counter of the next frame the plate will generate."""
        return self._k % COUNTER_MODULO

    def scheduled_time_ns(self, counter: int) -> int:
        """Host-clock deadline at which frame ``counter`` was due (before the 2**32 wrap)."""
        return self.start_ns + counter * self.period_ns

    def device_time_ns(self, k: int) -> int:
        """Device timestamp of frame ``k``."""
        return self.device_time_origin_ns + int(round(k * self.period_ns
                                                      * (1.0 + self.drift_ppm * 1e-6)))

    def truth_by_counter(self) -> dict[int, tuple[float, float, float, float, float]]:
        """Subject values behind recent frames (``truth_frames`` > 0): counter -> (grf_x,
        grf_y, grf_z [N], cop_x, cop_y [m]), lab frame, before offsets and noise."""
        with self.subject_lock:
            rows = list(self.truth or ())
        return {row[0] % COUNTER_MODULO: row[1:] for row in rows}

    def step_off(self) -> None:
        """The subject steps off the plate (near-zero forces until :meth:`step_on`)."""
        with self.subject_lock:
            self.subject.step_off()

    def step_on(self) -> None:
        with self.subject_lock:
            self.subject.step_on()

    def inject_no_data(self, duration_s: float = 0.5) -> None:
        """Send NO_DATA_RECEIVED now and no data for ``duration_s`` (then STREAM_SUCCESSFUL)."""
        self._requests.put(("no_data", float(duration_s)))

    def inject_fault(self) -> None:
        """Send DEVICE_HAS_FAULTED and stop data until :meth:`clear_fault`."""
        self._requests.put(("fault", 0.0))

    def clear_fault(self) -> None:
        """Recover: INITIALIZING_DEVICES, DEVICES_READY, STREAM_SUCCESSFUL, then data."""
        self._requests.put(("clear_fault", 0.0))

    def disconnect_client(self) -> None:
        """Close the current client connection (the driver should reconnect)."""
        self._requests.put(("disconnect", 0.0))

    def start(self) -> None:
        """Bind, start the accept and device threads; returns once ``address`` works."""
        if self._threads:
            return
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind((self.host, self._port))
        listener.listen(4)
        listener.settimeout(0.05)
        self._listener = listener
        self._port = listener.getsockname()[1]
        self._stop_event.clear()
        self.start_ns = self.clock.now_ns()
        self._threads = [
            threading.Thread(target=self._accept_loop, name=f"{self.name}-twin-accept",
                             daemon=True),
            threading.Thread(target=self._device_loop, name=f"{self.name}-twin-device",
                             daemon=True),
        ]
        for thread in self._threads:
            thread.start()
        self._ready.wait(2.0)

    def stop(self) -> None:
        """Stop both threads, close every socket (idempotent)."""
        self._stop_event.set()
        for thread in self._threads:
            if thread is not threading.current_thread():
                thread.join(timeout=5.0)
        self._threads = []
        self._close_client()
        while True:
            try:
                self._pending.get_nowait().close()
            except queue.Empty:
                break
        if self._listener is not None:
            self._listener.close()
            self._listener = None

    # ------------------------------------------------------------------ accept thread
    def _accept_loop(self) -> None:
        listener = self._listener
        assert listener is not None
        while not self._stop_event.is_set():
            try:
                sock, _ = listener.accept()
            except TimeoutError:
                continue
            except OSError:
                break
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._pending.put(sock)

    # ------------------------------------------------------------------ device thread
    def _device_loop(self) -> None:
        period = self.period_ns
        block = self.block_frames
        out: deque[tuple[int, bytes, int]] = deque()  # (send at, bytes, frames)
        last_send_at = 0
        jitter_ns = int(self.faults.jitter_s * 1e9)
        self._ready.set()
        while not self._stop_event.is_set():
            now = self.clock.now_ns()
            self._service(now, out)
            due = (now - self.start_ns) // period + 1
            if due >= self._k + block:  # a whole block (or more, when late) is due
                ks, frames = self._generate(self._k, due)
                self._k = due
                newest = self.start_ns + (due - 1) * period  # the block's deadline
                if frames and jitter_ns:
                    for k, frame in zip(ks, frames, strict=True):
                        send_at = newest if block > 1 else self.start_ns + k * period
                        send_at += int(self._fault_rng.uniform(0, jitter_ns))
                        last_send_at = send_at = max(send_at, last_send_at)
                        out.append((send_at, frame, 1))
                elif frames:
                    last_send_at = send_at = max(newest, last_send_at)
                    out.append((send_at, b"".join(frames), len(frames)))
            self._flush(self.clock.now_ns(), out)
            wake = self.start_ns + (self._k + block - 1) * period
            if out:
                wake = min(wake, out[0][0])
            client = self._client
            if client is not None and client.statuses:
                wake = min(wake, client.statuses[0][0])
            now = self.clock.now_ns()
            self.clock.sleep_until(min(wake, now + _MAX_SLEEP_NS))
        self._ready.set()

    def _generate(self, k0: int, k1: int) -> tuple[list[int], list[bytes]]:
        """Frames ``k0 .. k1-1``: advance the subject, build, fault and encode them.

        Returns the frame numbers and the encoded frames to send (none while nobody streams;
        dropped frames are left out). A block is a few frames, so after the subject's step
        the per-frame maths runs in plain Python: the same operations, in the same order, as
        :func:`~devices.forceplate.codec.lab_to_plate` plus offsets and noise on arrays,
        without the fixed cost of many small array operations.
        """
        n = k1 - k0
        period = self.period_ns
        with self.subject_lock:
            dt = self.subject.dt_ns
            need = (k1 - 1) * period // dt + 1 - self._steps_done
            if need > 0:
                frame = self.subject.advance(need)
                self.latest_frame = frame
                base = self._steps_done
                self._steps_done += need
                columns = (frame.grf_x, frame.grf_y, frame.grf_z, frame.cop_x, frame.cop_y)
                if period == dt and k0 == base and need == n:  # one step per frame
                    lab = [column.tolist() for column in columns]
                else:
                    idx = [k * period // dt - base for k in range(k0, k1)]
                    lab = [column[idx].tolist() for column in columns]
                if self.truth is not None:
                    self.truth.extend(zip(range(k0, k1), *lab, strict=True))
            else:  # cannot happen for rate <= 1 / dt; hold the last values
                last = self.latest_frame
                assert last is not None
                lab = [[float(getattr(last, key)[-1])] * n for key in (
                    "grf_x", "grf_y", "grf_z", "cop_x", "cop_y")]
        h = self.surface_offset_m
        o0, o1, o2, o3, o4, o5 = self.channel_offsets.tolist()
        s0, s1, s2, s3, s4, s5 = self.noise.tolist()
        rows = []
        for gx, gy, gz, x, y, (d0, d1, d2, d3, d4, d5) in zip(
                *lab, self.rng.standard_normal((n, 6)).tolist(), strict=True):
            fx, fy, fz = -gx, -gy, -gz  # force on the plate, lab axes
            rows.append([fx + (o0 + d0 * s0), -fy + (o1 + d1 * s1), -fz + (o2 + d2 * s2),
                         (y * fz - h * fy) + (o3 + d3 * s3),
                         -(h * fx - x * fz) + (o4 + d4 * s4),
                         -(x * fy - y * fx - 0.0) + (o5 + d5 * s5)])
        stuck_after = self.faults.stuck_after_s
        if stuck_after is not None:
            hold = self._last_wrench
            for i, k in enumerate(range(k0, k1)):
                if k * period / 1e9 >= stuck_after:
                    rows[i] = hold
                hold = rows[i]
        self._last_wrench = rows[-1]
        self.frames_generated += n
        client = self._client
        now = self.clock.now_ns()
        live = (client is not None and client.streaming and not self._faulted
                and now >= self._paused_until)
        if not live:
            return [], []
        faults = self.faults
        drop = self._fault_rng.random(n) < faults.dropout_prob if faults.dropout_prob else None
        corrupt = (self._fault_rng.random(n) < faults.corrupt_prob if faults.corrupt_prob
                   else None)
        stamp = self.device_time_ns
        if drop is None and corrupt is None:  # the hot path
            return list(range(k0, k1)), [encode_data(k % COUNTER_MODULO, stamp(k), row)
                                         for k, row in zip(range(k0, k1), rows, strict=True)]
        kept: list[int] = []
        frames: list[bytes] = []
        for i in range(n):
            if drop is not None and drop[i]:
                self.frames_dropped += 1
                continue
            k = k0 + i
            frame = encode_data(k % COUNTER_MODULO, stamp(k), rows[i])
            if corrupt is not None and corrupt[i]:
                pos = int(self._fault_rng.integers(len(frame)))
                flip = int(self._fault_rng.integers(1, 256))
                frame = frame[:pos] + bytes((frame[pos] ^ flip,)) + frame[pos + 1 :]
                self.frames_corrupted += 1
            kept.append(k)
            frames.append(frame)
        return kept, frames

    def _flush(self, now: int, out: deque[tuple[int, bytes, int]]) -> None:
        if not out or out[0][0] > now:
            return
        batch = []
        count = 0
        while out and out[0][0] <= now:
            _, data, frames = out.popleft()
            batch.append(data)
            count += frames
        if self._send(batch[0] if len(batch) == 1 else b"".join(batch)):
            self.frames_sent += count
            self.data_writes += 1

    def _send(self, data: bytes) -> bool:
        client = self._client
        if client is None:
            return False
        try:
            client.sock.sendall(data)
        except OSError:
            self._close_client()
            return False
        return True

    def _close_client(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            self.disconnects += 1
            with contextlib.suppress(OSError):
                client.sock.shutdown(socket.SHUT_RDWR)
            client.sock.close()

    def _status(self, code: int, text: str = "") -> None:
        client = self._client
        if client is None:
            return
        client.last_status = code
        if code == Status.STREAM_SUCCESSFUL:
            client.streaming = True
        self._send(encode_status(code, self.next_counter, self.device_time_ns(self._k), text))

    def _hello(self) -> None:
        self._send(encode_hello(self.rate_hz, self.surface_offset_m, self.serial, self.model,
                                CHANNEL_NAMES, self.next_counter, self.device_time_ns(self._k)))

    def _schedule(self, now: int, codes: list[int], first_delay_ns: int = 0) -> None:
        client = self._client
        if client is None:
            return
        t = now + first_delay_ns
        for code in codes:
            client.statuses.append((t, code, ""))
            t += self.status_step_ns
        if self.autozero and Status.STREAM_SUCCESSFUL in codes:
            client.statuses.append((t, int(Status.AUTOZERO_WORKING), ""))
            client.statuses.append((t + self.autozero_ns, int(Status.AUTOZERO_ZEROFOUND), ""))

    def _accept_client(self, sock: socket.socket, now: int) -> None:
        if now < self._blackout_until:
            sock.close()
            return
        self._close_client()
        sock.settimeout(1.0)
        self._client = _Client(sock)
        self.connections += 1
        self._hello()
        self._schedule(now, [Status.LOOKING_FOR_DEVICES, Status.INITIALIZING_DEVICES,
                             Status.DEVICES_READY, Status.STREAM_SUCCESSFUL])

    def _service(self, now: int, out: deque[tuple[int, bytes, int]]) -> None:
        """New clients, scheduled disconnects, requests, commands and due statuses."""
        while self._pending.queue:  # (a lock-free peek; get_nowait below is the real take)
            try:
                sock = self._pending.get_nowait()
            except queue.Empty:
                break
            out.clear()
            self._accept_client(sock, now)
        plan = self.faults
        if (plan.disconnect_after_s is not None and not self._disconnect_done
                and now - self.start_ns >= plan.disconnect_after_s * 1e9):
            self._disconnect_done = True
            self._blackout_until = now + int(plan.reconnect_after_s * 1e9)
            out.clear()
            self._close_client()
        self._handle_requests(now, out)
        client = self._client
        if client is None:
            return
        self._read_commands(client)
        if self._paused_until and now >= self._paused_until:
            self._paused_until = 0
            if not self._faulted:
                self._status(Status.STREAM_SUCCESSFUL)
        while self._client is client and client.statuses and client.statuses[0][0] <= now:
            _, code, text = client.statuses.popleft()
            if self._faulted and code != Status.DEVICE_HAS_FAULTED:
                continue
            self._status(code, text)

    def _handle_requests(self, now: int, out: deque[tuple[int, bytes, int]]) -> None:
        while self._requests.queue:
            try:
                kind, value = self._requests.get_nowait()
            except queue.Empty:
                return
            if kind == "no_data":
                self._paused_until = now + int(value * 1e9)
                out.clear()
                self._status(Status.NO_DATA_RECEIVED, "no data (injected)")
            elif kind == "fault":
                self._faulted = True
                out.clear()
                self._status(Status.DEVICE_HAS_FAULTED, "device fault (injected)")
            elif kind == "clear_fault":
                self._faulted = False
                if self._client is not None:
                    self._client.streaming = False
                self._schedule(now, [Status.INITIALIZING_DEVICES, Status.DEVICES_READY,
                                     Status.STREAM_SUCCESSFUL])
            elif kind == "disconnect":
                out.clear()
                self._close_client()

    def _read_commands(self, client: _Client) -> None:
        try:
            readable, _, _ = select.select([client.sock], [], [], 0)
            if not readable:
                return
            data = client.sock.recv(4096)
        except OSError:
            self._close_client()
            return
        if not data:
            self._close_client()
            return
        for msg in client.parser.feed(data):
            if not isinstance(msg, CommandMessage):
                continue
            if msg.command == Command.SEND_HELLO:
                self._hello()
            elif msg.command == Command.SEND_STATUS:
                code = (Status.DEVICE_HAS_FAULTED if self._faulted
                        else Status.STREAM_SUCCESSFUL if client.streaming
                        else client.last_status)
                self._status(code)
