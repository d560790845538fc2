"""The runtime's Zenoh bus: publish device samples, dispatch everything received, commands.

Wire format of device samples on ``exolab/<rig>/<device>/<stream>``: one Zenoh message
carries ``n >= 1`` samples of one stream (D28). The payload is the samples' compact JSON
objects (each with its device counter as ``counter``) joined by ``b"\n"`` (JSON Lines; the
encoder, :mod:`runtime.jsonio`, never writes a raw newline), and the Zenoh *attachment*
carries every sample's own times, ``n`` times 16 bytes little-endian
``<q log_time_ns><q publish_time_ns>``. A single sample (``n = 1``) is therefore exactly one
JSON object with a 16-byte attachment. The recorder writes each sample's payload bytes as
they are (no decode and re-encode) as its own MCAP message; consumers that need the values
decode them lazily (:attr:`BusMessage.data`).

Messages of peers that speak a contract of their own (the VR scene, see ``scenes_spec.vr``)
have no attachment; the bus stamps them with the host receive time and takes
``device_time_ns`` (when present) as the publish time.

Never block in a Zenoh callback: the subscriber callback only enqueues the raw bytes; one
dispatcher thread splits and calls the sinks (recorder, safety monitor, status line). Batch
sinks (:meth:`Bus.add_batch_sink`) get one :class:`BusBatch` per Zenoh message; message
sinks (:meth:`Bus.add_sink`) get every sample as its own :class:`BusMessage`, in order.
Sinks must be quick; the queue is bounded and overflow is counted, never blocking Zenoh.
"""

from __future__ import annotations

import contextlib
import json
import queue
import struct
import threading
import time
from collections.abc import Callable, Mapping, Sequence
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

from .jsonio import dumps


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


class BusBatch:
    """The samples of one stream that came in one Zenoh message (``n >= 1``, in order).

    ``payloads[i]`` is sample ``i``'s JSON bytes, ``log_times[i]`` / ``publish_times[i]``
    its times (ns). :meth:`messages` gives them as :class:`BusMessage` objects.
    """

    __slots__ = ("_messages", "device", "log_times", "payloads", "publish_times", "stream",
                 "topic")

    def __init__(self, device: str, stream: str, payloads: Sequence[bytes],
                 log_times: Sequence[int], publish_times: Sequence[int],
                 messages: list[BusMessage] | None = None) -> None:
        self.device = device
        self.stream = stream
        self.topic = f"/{device}/{stream}"
        self.payloads = payloads
        self.log_times = log_times
        self.publish_times = publish_times
        self._messages = messages

    def __len__(self) -> int:
        return len(self.payloads)

    def messages(self) -> list[BusMessage]:
        """Every sample as a :class:`BusMessage` (built once)."""
        if self._messages is None:
            d, s = self.device, self.stream
            self._messages = [BusMessage(d, s, t, p, body) for t, p, body in
                              zip(self.log_times, self.publish_times, self.payloads,
                                  strict=True)]
        return self._messages

    def last(self) -> BusMessage:
        """The newest sample."""
        if self._messages is not None:
            return self._messages[-1]
        return BusMessage(self.device, self.stream, self.log_times[-1],
                          self.publish_times[-1], self.payloads[-1])


BusSink = Callable[[BusMessage], None]
BatchSink = Callable[[BusBatch], None]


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
        self._batch_sinks: list[BatchSink] = []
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
        """Publish one driver sample on its stream key."""
        self.publish_batch(sample.device, sample.stream, [encode_sample(sample)],
                           [sample.log_time_ns], [sample.publish_time_ns or sample.log_time_ns])

    def publish_samples(self, samples: Sequence[Sample]) -> None:
        """Publish samples of one device stream (same ``device`` and ``stream``) as one
        message; each keeps its own times and counter."""
        if not samples:
            return
        first = samples[0]
        self.publish_batch(first.device, first.stream, [encode_sample(s) for s in samples],
                           [s.log_time_ns for s in samples],
                           [s.publish_time_ns or s.log_time_ns for s in samples])

    def publish_batch(self, device: str, stream: str, payloads: Sequence[bytes],
                      log_times: Sequence[int], publish_times: Sequence[int]) -> None:
        """Publish already-encoded samples of one stream as one message (module docstring)."""
        n = len(payloads)
        if not n:
            return
        times: list[int] = [0] * (2 * n)
        times[0::2] = log_times
        times[1::2] = publish_times
        body = payloads[0] if n == 1 else b"\n".join(payloads)
        self._publisher(stream_key(device, stream, self.rig)).put(
            body, attachment=struct.pack(f"<{2 * n}q", *times))
        self.published += n

    def publish(self, device: str, stream: str, data: Mapping[str, Any], *,
                log_time_ns: int | None = None, publish_time_ns: int | None = None,
                counter: int | None = None) -> None:
        """Publish one payload in the envelope format."""
        t = self.clock.now_ns() if log_time_ns is None else int(log_time_ns)
        p = int(publish_time_ns) if publish_time_ns else t
        self.publish_batch(device, stream, [encode_payload(data, counter)], [t], [p])

    # ------------------------------------------------------------------ receiving
    def add_sink(self, sink: BusSink) -> None:
        """Deliver every received sample to ``sink`` as a :class:`BusMessage` (from the
        dispatcher thread)."""
        self._sinks.append(sink)
        self._subscribe()

    def add_batch_sink(self, sink: BatchSink) -> None:
        """Deliver every received message to ``sink`` as a :class:`BusBatch` of its samples
        (from the dispatcher thread; cheaper than :meth:`add_sink` for high-rate streams)."""
        self._batch_sinks.append(sink)
        self._subscribe()

    def _subscribe(self) -> None:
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
            batch = self._decode(recv_ns, key, body, times)
            if batch is None:
                self.bad += 1
                continue
            self.received += len(batch)
            for batch_sink in list(self._batch_sinks):
                try:
                    batch_sink(batch)
                except Exception:
                    self.bad += 1
            if self._sinks:
                for message in batch.messages():
                    for sink in list(self._sinks):
                        try:
                            sink(message)
                        except Exception:
                            self.bad += 1

    def _decode(self, recv_ns: int, key: str, body: bytes,
                times: bytes | None) -> BusBatch | None:
        rest = key[self._prefix_len:]
        device, _, stream = rest.partition("/")
        if not device or not stream or "/" in stream or not body:
            return None
        if times is not None and len(times) == SAMPLE_TIMES.size:  # one sample
            t, p = SAMPLE_TIMES.unpack(times)
            return BusBatch(device, stream, (body,), (t,), (p,))
        if times is not None and len(times) % SAMPLE_TIMES.size == 0:
            n = len(times) // SAMPLE_TIMES.size
            payloads = body.split(b"\n")
            if len(payloads) != n:
                return None
            values = struct.unpack(f"<{2 * n}q", times)
            return BusBatch(device, stream, payloads, values[0::2], values[1::2])
        if times is not None:
            return None
        try:  # a contract peer (no attachment): stamp on receipt
            obj = json.loads(body)
        except (ValueError, UnicodeDecodeError):
            return None
        if not isinstance(obj, dict):
            return None
        publish = obj.get("device_time_ns")
        p = int(publish) if publish else recv_ns
        return BusBatch(device, stream, (body,), (recv_ns,), (p,),
                        [BusMessage(device, stream, recv_ns, p, body, obj)])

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


SAMPLE_TIMES = struct.Struct("<qq")
"""One sample's times in the attachment: ``<q log_time_ns><q publish_time_ns>``."""


def encode_payload(data: Mapping[str, Any], counter: int | None = None) -> bytes:
    """The JSON bytes of ``data`` with ``counter`` added (unless ``data`` has one)."""
    body = dumps(data if isinstance(data, dict) else dict(data))
    if counter is None or "counter" in data:
        return body
    tail = b'"counter":%d}' % counter
    return b"{" + tail if body == b"{}" else body[:-1] + b"," + tail


def encode_sample(sample: Sample) -> bytes:
    """A driver sample's bus payload (its data with its device counter)."""
    return encode_payload(sample.data, sample.counter)
