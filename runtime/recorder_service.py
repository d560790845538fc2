"""Record whatever is on the bus into one MCAP (``exolab record``), e.g. a replayed session.

Every stream message (``exolab/<rig>/<device>/<stream>``) is written as it arrives with the
times of its envelope, through the same :class:`~runtime.recorder.SessionRecorder` as a live
session. When the ``session_start`` marker passes, its subject, gait and seed are written as
the file's ``session`` metadata record (MCAP metadata may come anywhere in a file).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from runtime.bus import Bus, BusMessage
from runtime.recorder import SessionRecorder
from runtime.replayer import METADATA_DEVICE, METADATA_STREAM
from scenes_spec.keys import DEFAULT_RIG, MARKERS_TOPIC

METADATA_TOPIC = f"/{METADATA_DEVICE}/{METADATA_STREAM}"


@dataclass
class RecordResult:
    path: Path
    messages: int = 0
    dropped: int = 0
    per_topic: dict[str, int] = field(default_factory=dict)


def record_bus(path: Path, *, listen: list | None = None, connect: list | None = None,
               rig: str = DEFAULT_RIG, idle_stop_s: float | None = None,
               duration_s: float | None = None,
               should_stop: Callable[[], bool] | None = None,
               ready: Callable[[Bus], None] | None = None) -> RecordResult:
    """Record until ``should_stop()``, ``duration_s`` or ``idle_stop_s`` of silence."""
    result = RecordResult(path)
    bus = Bus(rig=rig, listen=listen, connect=connect)
    recorder = SessionRecorder(path, flush_interval_s=0.025)
    recorder.start()
    last = [time.monotonic(), False]
    have_metadata: set[str] = set()

    def sink(message: BusMessage) -> None:
        if message.topic == METADATA_TOPIC:  # a replay's metadata records: not a stream
            for name, record in message.data.items():
                if isinstance(record, dict):
                    recorder.add_metadata(name, {str(k): str(v) for k, v in record.items()})
                    have_metadata.add(name)
            return
        if not recorder.write_raw(message.topic, message.payload,
                                  log_time_ns=message.log_time_ns,
                                  publish_time_ns=message.publish_time_ns):
            result.dropped += 1
            return
        result.messages += 1
        result.per_topic[message.topic] = result.per_topic.get(message.topic, 0) + 1
        last[0], last[1] = time.monotonic(), True
        if (message.topic == MARKERS_TOPIC and "session" not in have_metadata
                and message.data.get("kind") == "session_start"):
            d = message.data
            recorder.add_metadata("session", {
                "subject": str(d.get("subject", "")), "gait": str(d.get("gait", "")),
                "seed": str(d.get("seed", "")), "recorded_from": "bus",
                "marker": json.dumps(d)})

    bus.add_sink(sink)
    if ready is not None:
        ready(bus)
    t0 = time.monotonic()
    try:
        while True:
            time.sleep(0.02)
            now = time.monotonic()
            if should_stop is not None and should_stop():
                break
            if duration_s is not None and now - t0 >= duration_s:
                break
            if idle_stop_s is not None and last[1] and now - last[0] >= idle_stop_s:
                break
        bus.wait_idle(5.0)
    finally:
        bus.close()
        recorder.close()
    result.dropped += bus.dropped
    return result
