"""The runtime's Zenoh bus: publish device samples, dispatch everything received, commands.

Wire format of a device sample on ``exolab/<rig>/<device>/<stream>``: the payload is the
sample's JSON object (its device counter included as ``counter``), and the Zenoh *attachment*
carries the times, 16 bytes little-endian ``<q log_time_ns><q publish_time_ns>``. The
recorder writes the payload bytes as they are (no decode and re-encode); consumers that need
the values decode them lazily (:attr:`BusMessage.data`).

Messages of peers that speak a contract of their own (the VR scene, see ``scenes_spec.vr``)
have no attachment; the bus stamps them with the host receive time and takes
``device_time_ns`` (when present) as the publish time.

Never block in a Zenoh callback: the subscriber callback only enqueues the raw bytes; one
dispatcher thread decodes and calls the sinks (recorder, safety monitor, status line). Sinks
must be quick; the queue is bounded and overflow is counted, never blocking Zenoh.
"""

from __future__ import annotations

import contextlib
import json
import math
import queue
import struct
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import zenoh

from devices.core import Clock, RealClock, Sample
from devices.zenoh_util import (
    JsonQueryable,
    QueryFailedError,
    QueryTimeoutError,
    liveliness_present,
    open_session,
    query_json,
)
from scenes_spec.keys import (
    DEFAULT_RIG,
    PREFIX,
    command_key,
    liveliness_key,
    stream_key,
)


class BusMessage:
    """One message received from the bus; the JSON payload is decoded on first use."""

    __slots__ = ("_data", "device", "log_time_ns", "payload", "publish_time_ns", "stream",
                 "topic")

    def __init__(self, device: str, stream: str, log_time_ns: int, publish_time_ns: int,
                 payload: bytes, data: dict[str, Any] | None = None) -> None:
        self.device = device
        self.stream = stream
        self.topic = f"/{device}/{stream}"
        self.log_time_ns = log_time_ns
        self.publish_time_ns = publish_time_ns
        self.payload = payload
        self._data = data

    @property
    def data(self) -> dict[str, Any]:
        if self._data is None:
            obj = json.loads(self.payload)
            self._data = obj if isinstance(obj, dict) else {"value": obj}
        return self._data

    @property
    def counter(self) -> int | None:
        value = self.data.get("counter")
        return value if isinstance(value, int) else None


BusSink = Callable[[BusMessage], None]


class CommandError(RuntimeError):
    """A device command was refused, failed or timed out; the message names it."""


@dataclass(frozen=True)
class Ack:
    """A command's reply and its round-trip latency."""

    command: str
    reply: dict[str, Any]
    latency_ns: int


class Bus:
    """A Zenoh session with exolab's conventions (see module docstring)."""

    def __init__(self, *, rig: str = DEFAULT_RIG, listen: Any = None, connect: Any = None,
                 mode: str = "peer", clock: Clock | None = None, queue_size: int = 100_000,
                 session_options: Mapping[str, Any] | None = None) -> None:
        self.rig = rig
        self.clock: Clock = clock or RealClock()
        self.session = open_session(listen=listen, connect=connect, mode=mode,
                                    **dict(session_options or {}))
        self._publishers: dict[str, Any] = {}
        self._pub_lock = threading.Lock()
        self._sinks: list[BusSink] = []
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._subscriber = None
        self._dispatcher: threading.Thread | None = None
        self._queryables: list[JsonQueryable] = []
        self._tokens: list[Any] = []
        self.dropped = 0
        self.received = 0
        self.bad = 0
        self.published = 0
        self._prefix_len = len(f"{PREFIX}/{rig}/")

    # ------------------------------------------------------------------ publishing
    def _publisher(self, key: str) -> Any:
        pub = self._publishers.get(key)
        if pub is None:
            with self._pub_lock:
                pub = self._publishers.get(key)
                if pub is None:
                    pub = self.session.declare_publisher(
                        key, encoding=zenoh.Encoding.APPLICATION_JSON,
                        congestion_control=zenoh.CongestionControl.BLOCK)
                    self._publishers[key] = pub
        return pub

    def publish_sample(self, sample: Sample) -> None:
        """Publish a driver's sample on its stream key."""
        self.publish(sample.device, sample.stream, sample.data, log_time_ns=sample.log_time_ns,
                     publish_time_ns=sample.publish_time_ns, counter=sample.counter)

    def publish(self, device: str, stream: str, data: Mapping[str, Any], *,
                log_time_ns: int | None = None, publish_time_ns: int | None = None,
                counter: int | None = None) -> None:
        """Publish one payload in the envelope format."""
        t = self.clock.now_ns() if log_time_ns is None else int(log_time_ns)
        p = int(publish_time_ns) if publish_time_ns else t
        if counter is not None and "counter" not in data:
            data = {**data, "counter": counter}
        body = json.dumps(data, separators=(",", ":"), default=_default,
                          allow_nan=False).encode() if _finite_ok(data) else json.dumps(
            _finite(data), separators=(",", ":"), default=_default).encode()
        self._publisher(stream_key(device, stream, self.rig)).put(
            body, attachment=_TIMES.pack(t, p))
        self.published += 1

    # ------------------------------------------------------------------ receiving
    def add_sink(self, sink: BusSink) -> None:
        """Deliver every received stream message to ``sink`` (from the dispatcher thread)."""
        self._sinks.append(sink)
        if self._subscriber is None:
            self._dispatcher = threading.Thread(target=self._dispatch, name="bus-dispatch",
                                                daemon=True)
            self._dispatcher.start()
            self._subscriber = self.session.declare_subscriber(
                f"{PREFIX}/{self.rig}/*/*", self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Zenoh callback: enqueue only.
        attachment = sample.attachment
        try:
            self._queue.put_nowait((self.clock.now_ns(), str(sample.key_expr),
                                    sample.payload.to_bytes(),
                                    attachment.to_bytes() if attachment is not None else None))
        except queue.Full:
            self.dropped += 1

    def _dispatch(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            recv_ns, key, body, times = item
            message = self._decode(recv_ns, key, body, times)
            if message is None:
                self.bad += 1
                continue
            self.received += 1
            for sink in list(self._sinks):
                try:
                    sink(message)
                except Exception:
                    self.bad += 1

    def _decode(self, recv_ns: int, key: str, body: bytes,
                times: bytes | None) -> BusMessage | None:
        rest = key[self._prefix_len:]
        device, _, stream = rest.partition("/")
        if not device or not stream or "/" in stream or not body:
            return None
        if times is not None and len(times) == _TIMES.size:
            t, p = _TIMES.unpack(times)
            return BusMessage(device, stream, t, p, body)
        try:  # a contract peer (no attachment): stamp on receipt
            obj = json.loads(body)
        except (ValueError, UnicodeDecodeError):
            return None
        if not isinstance(obj, dict):
            return None
        publish = obj.get("device_time_ns")
        return BusMessage(device, stream, recv_ns, int(publish) if publish else recv_ns, body,
                          obj)

    def wait_idle(self, timeout_s: float = 2.0) -> None:
        """Wait until the dispatcher has handled everything received so far."""
        end = time.monotonic() + timeout_s
        while not self._queue.empty() and time.monotonic() < end:
            time.sleep(0.005)

    # ------------------------------------------------------------------ commands
    def serve(self, device: str, command: str, handler: Callable[[Any], Any]) -> JsonQueryable:
        """Serve ``command`` of ``device``; ``handler(request) -> reply`` runs off-callback."""
        q = JsonQueryable(self.session, command_key(device, command, self.rig), handler,
                          on_error=lambda msg: {"ok": False, "error": msg})
        self._queryables.append(q)
        return q

    def command(self, device: str, command: str, payload: Any = None, *,
                timeout_s: float = 2.0) -> Ack:
        """Send a command and wait for its acknowledgement (``{"ok": true, ...}``)."""
        key = command_key(device, command, self.rig)
        try:
            reply = query_json(self.session, key, payload or {}, timeout_s=timeout_s)
        except (QueryTimeoutError, QueryFailedError) as exc:
            raise CommandError(f"{device}.{command}: {exc}") from exc
        body = reply.payload if isinstance(reply.payload, dict) else {"value": reply.payload}
        if body.get("ok") is False:
            raise CommandError(f"{device}.{command} refused: {body.get('error', 'no reason')}")
        return Ack(f"{device}.{command}", body, reply.latency_ns)

    # ------------------------------------------------------------------ presence
    def announce(self, device: str) -> None:
        """Declare the liveliness token of a device service."""
        self._tokens.append(self.session.liveliness().declare_token(
            liveliness_key(device, self.rig)))

    def present(self, device: str, timeout_s: float = 0.5) -> bool:
        return liveliness_present(self.session, liveliness_key(device, self.rig),
                                  timeout_s=timeout_s)

    # ------------------------------------------------------------------ shutdown
    def close(self) -> None:
        """Undeclare everything, then close the session (idempotent)."""
        for q in self._queryables:
            q.close()
        self._queryables.clear()
        for token in self._tokens:
            with contextlib.suppress(Exception):
                token.undeclare()
        self._tokens.clear()
        if self._subscriber is not None:
            with contextlib.suppress(Exception):
                self._subscriber.undeclare()
            self._subscriber = None
            self._queue.put(None)
            if self._dispatcher is not None:
                self._dispatcher.join(timeout=2.0)
        for pub in self._publishers.values():
            with contextlib.suppress(Exception):
                pub.undeclare()
        self._publishers.clear()
        with contextlib.suppress(Exception):
            self.session.close()


_TIMES = struct.Struct("<qq")


def _finite_ok(data: Mapping[str, Any]) -> bool:
    return all(not (isinstance(v, float) and not math.isfinite(v)) for v in data.values())


def _finite(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def _default(value: Any) -> Any:
    import numpy as np

    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")
