"""Session recorder: every stream and marker into one MCAP file, crash-safe.

Design (the lessons of peer recorders, see docs/decisions.md D14):

- **One writer thread** owns the ``mcap.Writer``; producers (driver threads, Zenoh callbacks,
  the engine) only put records on a bounded queue and never block: when the queue is full the
  record is dropped and counted per topic, and the counts are written to the health channel.
- **Time-bounded chunks**: the writer closes the current chunk (``Writer.flush``) and hands
  it to the OS at least every ``flush_interval_s`` as well as on size, so a crash or
  ``kill -9`` of the process loses at most that much data (the session default is 50 ms:
  the sample-to-file latency target); the file is fsynced every ``fsync_interval_s`` (1 s), the
  bound on what a power loss can take. Chunks are zstd-compressed, with message indexes.
- **Schemas**: every channel has a JSON Schema (``jsonschema`` encoding, JSON messages); topics
  without a registered schema get a permissive object schema named after the topic.
- **Metadata and attachments**: a ``session`` metadata record (subject pseudonym, protocol,
  seed, software versions, configuration) and attachments (protocol file, calibrations).
- **Health**: per topic message counts, rate and queue drops every ``health_interval_s`` on
  ``/health/streams``.

Times are integer nanoseconds (``log_time`` host receive time, ``publish_time`` device time).
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import threading
import time
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from scenes_spec.keys import HEALTH_TOPIC

from .jsonio import dumps

PROFILE = "exolab"
LIBRARY = "exolab-recorder"


@dataclass
class TopicCounters:
    """Per-topic bookkeeping of the recorder."""

    written: int = 0
    dropped: int = 0
    sequence: int = 0
    first_ns: int | None = None
    last_ns: int | None = None


@dataclass(frozen=True)
class _Message:
    topic: str
    payload: bytes
    log_time_ns: int
    publish_time_ns: int


@dataclass(frozen=True)
class _Batch:
    """Samples of one topic queued together; written as one MCAP message each."""

    topic: str
    payloads: Any  # sequence of bytes
    log_times: Any  # sequence of int, ns
    publish_times: Any  # sequence of int, ns


@dataclass(frozen=True)
class _Attachment:
    name: str
    media_type: str
    data: bytes
    log_time_ns: int


@dataclass(frozen=True)
class _Metadata:
    name: str
    data: dict[str, str]


_STOP = object()
_FLUSH = object()


def permissive_schema(topic: str) -> dict[str, Any]:
    """A JSON Schema that accepts any object (for topics without a contract schema)."""
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": topic,
            "type": "object"}


@dataclass
class RecorderStats:
    """Whole-recorder figures (also written to the health channel)."""

    topics: dict[str, TopicCounters] = field(default_factory=lambda: defaultdict(TopicCounters))
    flushes: int = 0
    max_queue_depth: int = 0
    writer_cpu_s: float = 0.0
    write_latency_ns: list[int] = field(default_factory=list)


class SessionRecorder:
    """Write one session's MCAP file (thread-safe producers, one writer thread).

    Parameters
    ----------
    path : Path
        Output file (``.mcap``); its directory is created.
    schemas : mapping, optional
        Topic -> JSON Schema (dict). Others get :func:`permissive_schema`.
    chunk_size : int
        Close a chunk when it holds this many bytes (before compression).
    flush_interval_s : float
        Close the chunk and fsync at least this often [s] (bounded crash loss).
    queue_size : int
        Bounded queue length; beyond it records are dropped and counted.
    health_interval_s : float
        Period of the ``/health/streams`` record [s] (0 disables it).
    clock : callable, optional
        ``() -> int`` host time in ns for health records and latency (default ``time.time_ns``).
    """

    def __init__(
        self,
        path: Path | str,
        *,
        schemas: Mapping[str, dict[str, Any]] | None = None,
        chunk_size: int = 1024 * 1024,
        flush_interval_s: float = 1.0,
        queue_size: int = 200_000,
        health_interval_s: float = 1.0,
        clock: Any = None,
        fsync: bool = True,
        fsync_interval_s: float = 1.0,
    ) -> None:
        self.path = Path(path)
        self.schemas = dict(schemas or {})
        self.chunk_size = chunk_size
        self.flush_interval_s = flush_interval_s
        self.health_interval_s = health_interval_s
        self.clock = clock or time.time_ns
        self.fsync = fsync
        self.fsync_interval_s = fsync_interval_s
        self._next_fsync = 0.0
        self.stats = RecorderStats()
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._channels: dict[str, int] = {}
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._file = None
        self._writer: Writer | None = None
        self._error: BaseException | None = None
        self._closed = False
        self._track_latency = False

    # ------------------------------------------------------------------ life cycle
    def start(self, metadata: Mapping[str, Any] | None = None) -> SessionRecorder:
        """Open the file, write the header and the ``session`` metadata, start the writer."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")  # noqa: SIM115 - owned by the writer thread
        self._writer = Writer(self._file, chunk_size=self.chunk_size,
                              compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        if metadata:
            self._writer.add_metadata("session", _stringify(metadata))
        self._writer.flush()
        self._sync()
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Drain the queue, write the summary (indexes, statistics) and close the file."""
        if self._closed:
            return
        self._closed = True
        if self._thread is not None:
            self._queue.put(_STOP)
            self._thread.join()
        if self._error is not None:
            raise RuntimeError(f"recorder for {self.path} failed: {self._error}") from self._error

    def __enter__(self) -> SessionRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ producers
    def write(self, topic: str, message: Mapping[str, Any], *, log_time_ns: int,
              publish_time_ns: int | None = None) -> bool:
        """Queue one JSON message; returns False (and counts a drop) when the queue is full."""
        payload = dumps(message if isinstance(message, dict) else dict(message))
        return self.write_raw(topic, payload, log_time_ns=log_time_ns,
                              publish_time_ns=publish_time_ns)

    def write_raw(self, topic: str, payload: bytes, *, log_time_ns: int,
                  publish_time_ns: int | None = None) -> bool:
        """Queue one already-encoded JSON message (bytes); False when dropped."""
        record = _Message(topic, payload, int(log_time_ns),
                          int(publish_time_ns if publish_time_ns is not None else log_time_ns))
        try:
            self._queue.put_nowait(record)
        except queue.Full:
            with self._lock:
                self.stats.topics[topic].dropped += 1
            return False
        return True

    def write_batch(self, topic: str, payloads: Sequence[bytes], log_times: Sequence[int],
                    publish_times: Sequence[int]) -> bool:
        """Queue encoded messages of one topic at once (a bus batch); each is written as its
        own MCAP message with its own times (ns). False (all counted as drops) when the
        queue is full."""
        if not payloads:
            return True
        try:
            self._queue.put_nowait(_Batch(topic, payloads, log_times, publish_times))
        except queue.Full:
            with self._lock:
                self.stats.topics[topic].dropped += len(payloads)
            return False
        return True

    def attach(self, name: str, data: bytes, media_type: str = "application/octet-stream",
               log_time_ns: int | None = None) -> None:
        """Queue an attachment (never dropped: blocks if the queue is full)."""
        self._queue.put(_Attachment(name, media_type, data,
                                    int(log_time_ns if log_time_ns is not None else self.clock())))

    def add_metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """Queue a metadata record (values are stringified; nested values as JSON)."""
        self._queue.put(_Metadata(name, _stringify(data)))

    def flush(self) -> None:
        """Ask the writer to close its chunk and fsync now."""
        self._queue.put(_FLUSH)

    def track_latency(self, enabled: bool = True) -> None:
        """Record the log-time-to-disk latency of each message (benchmarks)."""
        self._track_latency = enabled

    # ------------------------------------------------------------------ writer thread
    def _channel_id(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            assert self._writer is not None
            schema = self.schemas.get(topic) or permissive_schema(topic)
            name = schema.get("title", topic)
            sid = self._writer.register_schema(name=str(name), encoding="jsonschema",
                                               data=json.dumps(schema).encode())
            cid = self._writer.register_channel(topic=topic, message_encoding="json",
                                                schema_id=sid)
            self._channels[topic] = cid
        return cid

    def _run(self) -> None:
        assert self._writer is not None
        next_flush = time.monotonic() + self.flush_interval_s
        next_health = time.monotonic() + self.health_interval_s
        pending_latency: list[int] = []
        try:
            while True:
                timeout = max(0.0, min(next_flush, next_health) - time.monotonic())
                try:
                    item = self._queue.get(timeout=timeout)
                except queue.Empty:
                    item = None
                depth = self._queue.qsize()
                if depth > self.stats.max_queue_depth:
                    self.stats.max_queue_depth = depth
                if item is _STOP:
                    break
                if isinstance(item, _Batch):
                    self._write_batch(item)
                    if self._track_latency:
                        pending_latency.extend(item.log_times)
                elif isinstance(item, _Message):
                    self._write_message(item)
                    if self._track_latency:
                        pending_latency.append(item.log_time_ns)
                elif isinstance(item, _Attachment):
                    self._writer.add_attachment(create_time=item.log_time_ns,
                                                log_time=item.log_time_ns, name=item.name,
                                                media_type=item.media_type, data=item.data)
                elif isinstance(item, _Metadata):
                    self._writer.add_metadata(item.name, item.data)
                now = time.monotonic()
                if self.health_interval_s and now >= next_health:
                    self._write_health()
                    next_health = now + self.health_interval_s
                if item is _FLUSH or now >= next_flush:
                    self._flush_to_disk(pending_latency)
                    pending_latency = []
                    next_flush = time.monotonic() + self.flush_interval_s
            # drain: everything queued before STOP is written
            if self.health_interval_s:
                self._write_health()
            self._writer.finish()
            self._sync()
            self.stats.writer_cpu_s = time.thread_time()
        except BaseException as exc:  # keep the error for close(); never kill producers
            self._error = exc
        finally:
            if self._file is not None:
                with contextlib.suppress(OSError):
                    self._file.close()

    def _write_message(self, item: _Message) -> None:
        assert self._writer is not None
        cid = self._channel_id(item.topic)
        counters = self.stats.topics[item.topic]
        self._writer.add_message(channel_id=cid, log_time=item.log_time_ns,
                                 publish_time=item.publish_time_ns, data=item.payload,
                                 sequence=counters.sequence)
        with self._lock:
            counters.sequence += 1
            counters.written += 1
            if counters.first_ns is None:
                counters.first_ns = item.log_time_ns
            counters.last_ns = item.log_time_ns

    def _write_batch(self, item: _Batch) -> None:
        assert self._writer is not None
        cid = self._channel_id(item.topic)
        counters = self.stats.topics[item.topic]
        add = self._writer.add_message
        sequence = counters.sequence
        for payload, log_time, publish_time in zip(item.payloads, item.log_times,
                                                   item.publish_times, strict=True):
            add(channel_id=cid, log_time=log_time, publish_time=publish_time, data=payload,
                sequence=sequence)
            sequence += 1
        n = sequence - counters.sequence
        with self._lock:
            counters.sequence = sequence
            counters.written += n
            if counters.first_ns is None:
                counters.first_ns = item.log_times[0]
            counters.last_ns = item.log_times[-1]

    def _write_health(self) -> None:
        now = self.clock()
        with self._lock:
            topics = {
                t: {"written": c.written, "dropped": c.dropped,
                    "rate_hz": _rate(c), "last_log_time_ns": c.last_ns}
                for t, c in self.stats.topics.items() if t != HEALTH_TOPIC
            }
        record = {"time_ns": now, "queue_depth": self._queue.qsize(), "topics": topics}
        self._write_message(_Message(HEALTH_TOPIC, json.dumps(record).encode(), now, now))

    def _flush_to_disk(self, pending_latency: list[int]) -> None:
        assert self._writer is not None
        self._writer.flush()
        self._sync(force=False)
        self.stats.flushes += 1
        if pending_latency:
            done = self.clock()
            self.stats.write_latency_ns.extend(done - t for t in pending_latency)

    def _sync(self, force: bool = True) -> None:
        """Flush to the OS (survives a process kill); fsync at most every fsync_interval_s."""
        if self._file is not None:
            self._file.flush()
            now = time.monotonic()
            if self.fsync and (force or now >= self._next_fsync):
                os.fsync(self._file.fileno())
                self._next_fsync = now + self.fsync_interval_s


def _rate(c: TopicCounters) -> float:
    if c.first_ns is None or c.last_ns is None or c.last_ns <= c.first_ns or c.written < 2:
        return 0.0
    return (c.written - 1) * 1e9 / (c.last_ns - c.first_ns)


def _stringify(data: Mapping[str, Any]) -> dict[str, str]:
    return {str(k): v if isinstance(v, str) else dumps(v).decode() for k, v in data.items()}
