"""Republish a recorded session on the bus as if it were live (``exolab replay``).

Every recorded stream (``/<device>/<stream>``, markers and command records included; the
recorder's own ``/health/*`` channels excluded) goes out on its usual key
``exolab/<rig>/<device>/<stream>`` with its recorded payload bytes and, in the attachment, its
recorded times (``<q log_time_ns><q publish_time_ns>``, the bus's sample envelope). A recorder,
safety monitor or status line on the bus cannot tell a replay from a live session, and a
re-recording keeps the original times, so it scores the same as the original.

Pacing: message ``i`` leaves at ``(log_i - log_0) / speed`` seconds of wall time after the
start; ``speed=None`` sends as fast as the bus takes them (congestion control *block*).
"""

from __future__ import annotations

import heapq
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from replay.io.fast_mcap import RawSession, scan
from runtime.bus import SAMPLE_TIMES
from scenes_spec.keys import DEFAULT_RIG, stream_key

SKIPPED_PREFIXES = ("/health/",)
#: the stream that carries the recording's metadata records (JSON ``{name: {key: value}}``),
#: sent once before the first message; ``exolab record`` writes it back as MCAP metadata
METADATA_DEVICE, METADATA_STREAM = "replay", "metadata"


@dataclass
class ReplayStats:
    """What a replay sent."""

    messages: int = 0
    per_topic: dict[str, int] = field(default_factory=dict)
    skipped_topics: list[str] = field(default_factory=list)
    wall_s: float = 0.0
    span_s: float = 0.0
    late_max_s: float = 0.0


def _merged(raw: RawSession):
    """``(log_ns, topic, publish_ns, payload)`` of every topic, merged in log-time order."""
    iters = [zip(t.log_ns, [topic] * len(t.payloads), t.publish_ns, t.payloads, strict=True)
             for topic, t in raw.topics.items()
             if not topic.startswith(SKIPPED_PREFIXES) and topic.count("/") == 2]
    return heapq.merge(*iters, key=lambda m: m[0])


def replay_session(path: Path | str, session: zenoh.Session, *, rig: str = DEFAULT_RIG,
                   speed: float | None = 1.0,
                   progress: Callable[[float], None] | None = None,
                   should_stop: Callable[[], bool] | None = None) -> ReplayStats:
    """Publish ``path``'s streams on ``session`` (see the module docstring)."""
    if speed is not None and speed <= 0:
        raise ValueError(f"speed must be positive, got {speed}")
    raw = scan(path)
    stats = ReplayStats(skipped_topics=sorted(t for t in raw.topics
                                              if t.startswith(SKIPPED_PREFIXES)))
    publishers: dict[str, zenoh.Publisher] = {}
    t_first: int | None = None
    wall0 = time.monotonic()
    last_progress = wall0
    try:
        if raw.metadata:
            meta = session.declare_publisher(stream_key(METADATA_DEVICE, METADATA_STREAM, rig))
            meta.put(json.dumps(raw.metadata).encode())
            meta.undeclare()
        for log_ns, topic, pub_ns, payload in _merged(raw):
            if t_first is None:
                t_first = log_ns
            if speed is not None:
                due = wall0 + (log_ns - t_first) / 1e9 / speed
                delay = due - time.monotonic()
                if delay > 0.002:
                    time.sleep(delay)
                elif delay < 0:
                    stats.late_max_s = max(stats.late_max_s, -delay)
            pub = publishers.get(topic)
            if pub is None:
                device, stream = topic[1:].split("/")
                pub = session.declare_publisher(
                    stream_key(device, stream, rig), encoding=zenoh.Encoding.APPLICATION_JSON,
                    congestion_control=zenoh.CongestionControl.BLOCK)
                publishers[topic] = pub
            pub.put(payload, attachment=SAMPLE_TIMES.pack(log_ns, pub_ns or log_ns))
            stats.messages += 1
            stats.per_topic[topic] = stats.per_topic.get(topic, 0) + 1
            stats.span_s = (log_ns - t_first) / 1e9
            now = time.monotonic()
            if progress is not None and now - last_progress > 0.5:
                progress(stats.span_s)
                last_progress = now
            if should_stop is not None and stats.messages % 256 == 0 and should_stop():
                break
    finally:
        for pub in publishers.values():
            pub.undeclare()
        stats.wall_s = time.monotonic() - wall0
    return stats
