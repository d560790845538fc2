"""Safety monitor: conditions that must stop assistance and pause the session.

Watched conditions (each a *cause* that is either active or clear):

- ``exo_fault``: an exoskeleton fault or a lost heartbeat reported by the controller;
- ``unloaded``: the force plate is unloaded (the subject stepped off);
- ``heart_rate``: heart rate above the configured ceiling;
- ``silent:<topic>``: a required stream silent for more than ``silence_s`` (0.5 s).

When a cause becomes active the monitor first commands **zero torque** (``zero()``, directly,
before anything else), then asks the engine to pause (``pause(reason)``) and tells the
operator. When every cause has cleared it offers ``resume`` (the engine resumes on the
operator's confirmation, or by itself when unattended). The monitor runs on the bus
dispatcher (``on_batch`` for a bus batch, ``on_message`` for one message; quick and
non-blocking) plus a watchdog thread for silences. Every sample of a batch is checked, in
order; the plate's ``loaded`` flag is read from the payload bytes without decoding them.
Times are the shared clock's, so the rules hold at any ``--speed``.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any


@dataclass
class SafetyConfig:
    """Thresholds of the monitor."""

    silence_s: float = 0.5
    heart_rate_ceiling_bpm: float = 180.0
    required_topics: tuple[str, ...] = ()
    unloaded_topic: str = "/forceplate/wrench"
    exo_fault_topics: tuple[str, ...] = ("/exo/faults", "/exo/status")
    heart_topics: tuple[str, ...] = ("/heart/beat",)


@dataclass
class SafetyEvent:
    """A change of a cause, for the log and the markers."""

    cause: str
    active: bool
    time_ns: int
    detail: str = ""


@dataclass
class SafetyMonitor:
    """See module docstring.

    Parameters
    ----------
    zero : callable
        Command zero torque now; must be fast and must not raise.
    pause, resume : callable
        ``pause(reason)`` / ``resume(reason)`` towards the engine.
    clock : object
        ``now_ns()`` and ``speed``.
    notify : callable, optional
        ``notify(SafetyEvent)`` for the operator console and the markers.
    """

    zero: Callable[[], None]
    pause: Callable[[str], None]
    resume: Callable[[str], None]
    clock: Any
    config: SafetyConfig = field(default_factory=SafetyConfig)
    notify: Callable[[SafetyEvent], None] | None = None
    clear_exo_fault: Callable[[], bool] | None = None  # unattended: try to clear a latch
    active: dict[str, str] = field(default_factory=dict)
    events: list[SafetyEvent] = field(default_factory=list)
    armed: bool = False

    def __post_init__(self) -> None:
        self._last_seen: dict[str, int] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._armed_since_ns: int = 0

    # ------------------------------------------------------------------ life cycle
    def start(self) -> None:
        self._thread = threading.Thread(target=self._watch, name="safety-watchdog", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def arm(self, required_topics: Iterable[str] | None = None) -> None:
        """Start enforcing (during trials); silences count from now."""
        with self._lock:
            if required_topics is not None:
                self.config.required_topics = tuple(required_topics)
            self._armed_since_ns = self.clock.now_ns()
            self.armed = True

    def disarm(self) -> None:
        """Stop enforcing silence rules (rests); faults and unloading still zero the torque."""
        with self._lock:
            self.armed = False
            for cause in [c for c in self.active if c.startswith("silent:")]:
                self._clear(cause, self.clock.now_ns())

    # ------------------------------------------------------------------ inputs
    def on_batch(self, batch: Any) -> None:
        """Feed one bus batch (``topic``, ``payloads``, ``messages()``): every sample counts
        for the stream's liveness and is checked in order."""
        topic = batch.topic
        cfg = self.config
        if topic == cfg.unloaded_topic:
            now = self.clock.now_ns()
            with self._lock:
                self._seen(topic, now)
                for payload in batch.payloads:
                    if _UNLOADED in payload:
                        self._raise("unloaded", now,
                                    "force plate unloaded: subject stepped off")
                    elif _LOADED in payload:
                        if "unloaded" in self.active:
                            self._clear("unloaded", now)
                    else:  # not our compact encoding: decode
                        loaded = _loaded(payload)
                        if loaded is False:
                            self._raise("unloaded", now,
                                        "force plate unloaded: subject stepped off")
                        elif loaded and "unloaded" in self.active:
                            self._clear("unloaded", now)
            return
        if topic in cfg.exo_fault_topics or topic in cfg.heart_topics:
            for message in batch.messages():
                self.on_message(message)
            return
        now = self.clock.now_ns()
        with self._lock:
            self._seen(topic, now)

    def _seen(self, topic: str, now: int) -> None:
        self._last_seen[topic] = now
        silent = f"silent:{topic}"
        if silent in self.active:
            self._clear(silent, now)

    def on_message(self, message: Any) -> None:
        """Feed one bus message (``topic``, ``log_time_ns``, ``data``)."""
        topic = message.topic
        now = self.clock.now_ns()
        with self._lock:
            self._seen(topic, now)
            cfg = self.config
            if (topic != cfg.unloaded_topic and topic not in cfg.exo_fault_topics
                    and topic not in cfg.heart_topics):
                return  # nothing to check: do not decode the payload
            data = message.data
            if topic == cfg.unloaded_topic and "loaded" in data:
                if not data["loaded"]:
                    self._raise("unloaded", now, "force plate unloaded: subject stepped off")
                elif "unloaded" in self.active:
                    self._clear("unloaded", now)
            elif topic in cfg.exo_fault_topics:
                fault = _exo_fault(data)
                if fault:
                    self._raise("exo_fault", now, fault)
                elif "exo_fault" in self.active and _exo_clear(data):
                    self._clear("exo_fault", now)
            elif topic in cfg.heart_topics:
                bpm = data.get("bpm")
                if isinstance(bpm, int | float):
                    if bpm > cfg.heart_rate_ceiling_bpm:
                        self._raise("heart_rate", now, f"heart rate {bpm:.0f} bpm above "
                                    f"{cfg.heart_rate_ceiling_bpm:.0f}")
                    elif "heart_rate" in self.active:
                        self._clear("heart_rate", now)

    # ------------------------------------------------------------------ rules
    def _raise(self, cause: str, now: int, detail: str) -> None:
        if cause in self.active:
            return
        self.zero()  # first, always
        self.active[cause] = detail
        event = SafetyEvent(cause, True, now, detail)
        self.events.append(event)
        if self.notify:
            self.notify(event)
        self.pause(detail)

    def _clear(self, cause: str, now: int) -> None:
        detail = self.active.pop(cause, "")
        event = SafetyEvent(cause, False, now, f"cleared: {detail}")
        self.events.append(event)
        if self.notify:
            self.notify(event)
        if not self.active:
            self.resume(f"{cause} cleared")

    def _watch(self) -> None:
        next_clear = 0
        while not self._stop.is_set():
            speed = float(getattr(self.clock, "speed", 1.0))
            time.sleep(min(0.02, self.config.silence_s / speed / 5))
            now = self.clock.now_ns()
            limit = int(self.config.silence_s * 1e9)
            if ("exo_fault" in self.active and self.clear_exo_fault is not None
                    and now >= next_clear):
                next_clear = now + int(1e9)  # at most once a second of clock time
                try:
                    cleared = self.clear_exo_fault()
                except Exception:
                    cleared = False
                if cleared:
                    with self._lock:
                        if "exo_fault" in self.active:
                            self._clear("exo_fault", now)
            with self._lock:
                if not self.armed:
                    continue
                for topic in self.config.required_topics:
                    last = max(self._last_seen.get(topic, 0), self._armed_since_ns)
                    if now - last > limit and f"silent:{topic}" not in self.active:
                        self._raise(f"silent:{topic}", now,
                                    f"stream {topic} silent for more than "
                                    f"{self.config.silence_s:g} s")


_UNLOADED = b'"loaded":false'
_LOADED = b'"loaded":true'


def _loaded(payload: bytes) -> bool | None:
    """The ``loaded`` flag of a wrench payload (None when absent or unreadable)."""
    try:
        value = json.loads(payload).get("loaded")
    except (ValueError, AttributeError):
        return None
    return value if isinstance(value, bool) else None


def _exo_fault(data: dict[str, Any]) -> str:
    for key in ("fault", "fault_code", "code"):
        value = data.get(key)
        if value not in (None, 0, "none", "ok", "", False):
            return f"exoskeleton fault: {value}"
    state = data.get("state")
    if isinstance(state, str) and state.lower() == "fault":
        return f"exoskeleton fault: {data.get('fault_code', data.get('fault', 'unknown'))}"
    return ""


def _exo_clear(data: dict[str, Any]) -> bool:
    state = data.get("state")
    return isinstance(state, str) and state.lower() in ("disabled", "enabled")
