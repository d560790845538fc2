"""Zenoh client of the VR scene: commands with acknowledgements, streams as samples, presence.

Every Zenoh callback here only stamps the receive time and ``put_nowait``\\ s the raw bytes
into one queue; a worker thread decodes, validates, maps device time to host time and calls
the sink. Commands run on the caller's thread (``session.get`` with a timeout).

Samples: ``weld_gun``, ``ink`` and ``scene_state`` with the wire payload as ``data``, the
device ``counter``, ``log_time_ns`` = host receive time and ``publish_time_ns`` = the
device time mapped to host time (offset = minimum of ``receive - device`` over the last
:data:`OFFSET_WINDOW` messages, i.e. clock offset plus the minimum transport delay).
"""

from __future__ import annotations

import base64
import logging
import queue
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from devices import zenoh_util
from devices.core import Clock, DeviceError, Driver, Sample, SampleSink, StreamStats
from scenes_spec import keys, vr

log = logging.getLogger(__name__)

OFFSET_WINDOW = 512


class CommandRejectedError(DeviceError):
    """The scene answered ``ok: false``; ``reply`` holds its acknowledgement."""

    def __init__(self, message: str, reply: dict[str, Any]) -> None:
        super().__init__(message)
        self.reply = reply


@dataclass(frozen=True)
class CommandResult:
    """Outcome of one command: the scene's state after it and the ack latency."""

    command: str
    ok: bool
    applied: dict[str, Any]
    latency_ns: int
    reply: dict[str, Any] = field(repr=False)
    error: str | None = None
    image_png: bytes | None = field(default=None, repr=False)


class _Offset:
    """Device-to-host clock offset: running minimum of ``host - device`` [ns]."""

    def __init__(self, window: int = OFFSET_WINDOW) -> None:
        self._values: deque[int] = deque(maxlen=window)

    def update(self, host_ns: int, device_ns: int) -> int:
        self._values.append(host_ns - device_ns)
        return min(self._values)


class VRDriver(Driver):
    """Driver of the VR scene (a Unity app or :class:`devices.vr.twin.VRSceneTwin`).

    Parameters
    ----------
    name : str
        Device name in samples.
    port : int
        Port of the scene's listener on ``host`` (ignored when ``connect`` is given).
    host : str
        Address of the scene peer (loopback by default).
    rig : str
        Rig segment of the keys.
    connect, listen : list of str, optional
        Explicit endpoints (e.g. a router ``tcp/10.0.0.2:7447``).
    mode : {"peer", "client"}
        Zenoh mode (``client`` when going through a router).
    timeout_s : float
        Command timeout [s].
    image_timeout_s : float
        Timeout of ``get_workpiece_image`` [s].
    presence_timeout_s : float
        ``connect()`` waits this long for the scene's liveliness token and raises
        :class:`DeviceError` when it does not appear; 0 does not wait.
    validate : bool
        Check replies and stream messages against the contract's schemas; invalid stream
        messages are still delivered but counted in ``invalid`` (per stream).
    zenoh_options : dict, optional
        More :func:`devices.zenoh_util.session_config` arguments (``tls``, ``lease_ms``...).
    queue_size : int
        Capacity of the callback-to-worker queue; overflow is counted in ``dropped``.
    on_presence : callable, optional
        ``on_presence(present: bool)``, called from the worker thread on every change.
    """

    family = "vr"

    def __init__(self, name: str = "vr", *, port: int = vr.DEFAULT_PORT,
                 host: str = zenoh_util.LOOPBACK, rig: str = keys.DEFAULT_RIG,
                 connect: list[str] | None = None, listen: list[str] | None = None,
                 mode: zenoh_util.Mode = "peer", timeout_s: float = 1.0,
                 image_timeout_s: float = 3.0, presence_timeout_s: float = 0.0,
                 validate: bool = True, zenoh_options: dict[str, Any] | None = None,
                 queue_size: int = 20000, on_presence: Callable[[bool], None] | None = None,
                 clock: Clock | None = None) -> None:
        super().__init__(name, clock=clock)
        self.port, self.host, self.rig, self.mode = int(port), host, rig, mode
        self._connect = list(connect) if connect else [zenoh_util.endpoint(port, host)]
        self._listen = list(listen or [])
        self.timeout_s = float(timeout_s)
        self.image_timeout_s = float(image_timeout_s)
        self.presence_timeout_s = float(presence_timeout_s)
        self.validate = validate
        self._zenoh_options = dict(zenoh_options or {})
        self.on_presence = on_presence
        self.stream_stats = {s: StreamStats() for s in vr.STREAMS}
        self.stats = self.stream_stats["weld_gun"]
        self.invalid = dict.fromkeys(vr.STREAMS, 0)
        self.last_invalid: str | None = None
        self.dropped = 0
        self.last_state: dict[str, Any] | None = None
        self.presence_log: list[tuple[int, bool]] = []
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._session: zenoh.Session | None = None
        self._subscribers: list[Any] = []
        self._live_sub: Any = None
        self._worker: threading.Thread | None = None
        self._tokens = 0
        self._presence = threading.Condition()
        self._offset = _Offset()

    # ------------------------------------------------------------------ life cycle
    def connect(self) -> None:
        """Open the Zenoh session and watch the scene's liveliness token."""
        if self._session is not None:
            return
        try:
            self._session = zenoh_util.open_session(connect=self._connect, listen=self._listen,
                                                    mode=self.mode, **self._zenoh_options)
        except zenoh_util.ZenohSetupError as exc:
            raise DeviceError(f"{self.name}: {exc}") from exc
        self._worker = threading.Thread(target=self._run, name=f"{self.name}-rx", daemon=True)
        self._worker.start()
        self._live_sub = self._session.liveliness().declare_subscriber(
            vr.liveliness_key(self.rig), self._on_liveliness, history=True)
        if self.presence_timeout_s > 0 and not self.wait_present(self.presence_timeout_s):
            key = vr.liveliness_key(self.rig)
            self.close()
            raise DeviceError(f"{self.name}: no VR scene present (liveliness {key}) within "
                              f"{self.presence_timeout_s:g} s via {self._connect}")

    def start(self, sink: SampleSink) -> None:
        """Subscribe to ``weld_gun``, ``ink`` and ``scene_state``; samples go to ``sink``."""
        if self._session is None:
            raise DeviceError(f"{self.name}: start() before connect()")
        self._sink = sink
        if not self._subscribers:
            for stream in vr.STREAMS:
                self._subscribers.append(self._session.declare_subscriber(
                    vr.stream_key(stream, self.rig),
                    lambda s, st=stream: self._on_sample(st, s)))
        self._running.set()

    def stop(self) -> None:
        self._running.clear()
        for sub in self._subscribers:
            sub.undeclare()
        self._subscribers.clear()

    def close(self) -> None:
        self.stop()
        if self._live_sub is not None:
            self._live_sub.undeclare()
            self._live_sub = None
        if self._worker is not None:
            self._queue.put(None)
            self._worker.join(timeout=2.0)
            self._worker = None
        if self._session is not None:
            self._session.close()
            self._session = None

    # ------------------------------------------------------------------ callbacks
    def _enqueue(self, item: tuple) -> None:
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    def _on_sample(self, stream: str, sample: zenoh.Sample) -> None:
        self._enqueue(("sample", stream, sample.payload.to_bytes(), self.clock.now_ns()))

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._presence:  # held for a counter update only
            was = self._tokens > 0
            self._tokens = self._tokens + 1 if alive else max(self._tokens - 1, 0)
            now = self._tokens > 0
            self._presence.notify_all()
        if now != was:
            self._enqueue(("presence", now, self.clock.now_ns()))

    # ------------------------------------------------------------------ worker
    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            try:
                if item[0] == "presence":
                    self._handle_presence(item[1], item[2])
                else:
                    self._handle_sample(*item[1:])
            except Exception:
                log.exception("%s: worker failed on %s", self.name, item[0])

    def _handle_presence(self, present: bool, t_ns: int) -> None:
        self.presence_log.append((t_ns, present))
        log.info("%s: VR scene %s", self.name, "present" if present else "gone")
        if self.on_presence is not None:
            self.on_presence(present)

    def _handle_sample(self, stream: str, data: bytes, t_ns: int) -> None:
        stats = self.stream_stats[stream]
        try:
            payload = zenoh_util.decode_json(data)
        except ValueError:
            stats.bad_frames += 1
            return
        if self.validate:
            problems = vr.message_errors(vr.STREAM_SCHEMAS[stream], payload)
            if problems:
                self.invalid[stream] += 1
                self.last_invalid = f"{stream}: {'; '.join(problems)}"
        if not isinstance(payload, dict):
            stats.bad_frames += 1
            return
        if stream == "scene_state" and isinstance(payload.get("state"), dict):
            self.last_state = payload["state"]
        device_ns = payload.get("device_time_ns")
        publish_ns = t_ns
        if isinstance(device_ns, int):
            publish_ns = device_ns + self._offset.update(t_ns, device_ns)
        counter = payload.get("counter")
        self.emit(stream, payload, counter=counter if isinstance(counter, int) else None,
                  device_time_ns=publish_ns, log_time_ns=t_ns)

    def emit(self, stream: str, data: dict[str, Any], *, counter: int | None = None,
             device_time_ns: int | None = None, log_time_ns: int | None = None) -> Sample:
        """Like :meth:`Driver.emit`, with one :class:`StreamStats` per stream."""
        t = self.clock.now_ns() if log_time_ns is None else log_time_ns
        sample = Sample(self.name, stream, t, device_time_ns if device_time_ns else t,
                        counter, data)
        self.stream_stats[stream].record(t, counter)
        if self._sink is not None and self._running.is_set():
            self._sink(sample)
        return sample

    # ------------------------------------------------------------------ presence
    @property
    def present(self) -> bool:
        """True while the scene's liveliness token is seen."""
        with self._presence:
            return self._tokens > 0

    def wait_present(self, timeout_s: float, present: bool = True) -> bool:
        """Wait until presence equals ``present``; returns whether it does."""
        with self._presence:
            return self._presence.wait_for(lambda: (self._tokens > 0) == present,
                                           timeout=timeout_s)

    def check_presence(self, timeout_s: float = 0.5) -> bool:
        """Ask the network now (a liveliness query; blocking, never from a callback)."""
        if self._session is None:
            return False
        return zenoh_util.liveliness_present(self._session, vr.liveliness_key(self.rig),
                                             timeout_s=timeout_s)

    # ------------------------------------------------------------------ commands
    def command(self, command: str, payload: dict[str, Any] | None = None, *,
                timeout_s: float | None = None, check: bool = True) -> CommandResult:
        """Send one command and wait for its acknowledgement.

        Raises
        ------
        DeviceError
            Not connected, no acknowledgement within the timeout, or a malformed reply.
        CommandRejectedError
            The scene answered ``ok: false`` (only when ``check``).
        """
        if self._session is None:
            raise DeviceError(f"{self.name}: {command}: not connected")
        key = vr.command_key(command, self.rig)
        if timeout_s is None:
            timeout_s = self.image_timeout_s if command == "get_workpiece_image" \
                else self.timeout_s
        try:
            answer = zenoh_util.query_json(self._session, key, payload or {},
                                           timeout_s=timeout_s)
        except zenoh_util.QueryTimeoutError as exc:
            state = "present" if self.present else "absent"
            raise DeviceError(f"{self.name}: {command}: no acknowledgement within "
                              f"{timeout_s:g} s from {key} (scene {state}; {exc})") from exc
        except zenoh_util.QueryFailedError as exc:
            raise DeviceError(f"{self.name}: {command}: {exc}") from exc
        reply = answer.payload
        if self.validate:
            problems = vr.message_errors(vr.REPLY_SCHEMA, reply)
            if problems:
                raise DeviceError(f"{self.name}: {command}: malformed acknowledgement: "
                                  + "; ".join(problems))
        if not isinstance(reply, dict) or "ok" not in reply:
            raise DeviceError(f"{self.name}: {command}: acknowledgement without 'ok'")
        self.last_state = reply.get("applied", self.last_state)
        image = None
        if reply.get("image"):
            image = base64.b64decode(reply["image"]["data_b64"])
        result = CommandResult(command, bool(reply["ok"]), reply.get("applied", {}),
                               answer.latency_ns, reply, reply.get("error"), image)
        if check and not result.ok:
            raise CommandRejectedError(f"{self.name}: {command} rejected: {result.error}", reply)
        return result

    def set_elevation(self, elevation: str, elevation_m: float | None = None) -> CommandResult:
        """Set LE or HE (optionally with its height [m])."""
        return self.command("set_elevation", vr.set_elevation_request(elevation, elevation_m))

    def set_scene(self, scene: str) -> CommandResult:
        """Show the ``balance`` or the ``welding`` scene."""
        return self.command("set_scene", vr.set_scene_request(scene))

    def set_workpiece(self, workpiece: str) -> CommandResult:
        """Load a clean plate of ``workpiece`` (starts a welding trial)."""
        return self.command("set_workpiece", vr.set_workpiece_request(workpiece))

    def get_workpiece_image(self) -> CommandResult:
        """Screenshot of the plate; ``result.image_png`` holds the PNG bytes."""
        return self.command("get_workpiece_image", {})

    def get_state(self) -> CommandResult:
        """The scene's current state."""
        return self.command("get_state", {})
