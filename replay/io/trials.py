"""A recorded session as typed trials, cut by the protocol markers.

:func:`read_session` scans one session MCAP (a recovered or truncated one too) with
:mod:`replay.io.fast_mcap`, finds the trials from the ``/protocol/markers`` channel
(``toi_start`` ... ``toi_stop``; a start without a stop, e.g. at a crash, is an interrupted
trial ending at the last recorded message) and hands each trial the slices of its streams.

Streams are decoded lazily per trial (JSON payloads -> numpy columns), so scoring pays only
for the fields it uses. Times are integer ns on the session clock (the simulated clock in a dry
run); ``t_s`` columns are seconds from the trial start.

Errors: a file that is not MCAP, or an MCAP without exolab's markers or session metadata, raises
:class:`SessionReadError` with the file name and the reason; nothing else raises for bad data:
undecodable payloads are counted per topic (``bad_payloads``).
"""

from __future__ import annotations

import bisect
import json
import re
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from replay.io.fast_mcap import McapFormatError, RawSession, RawTopic, scan
from scenes_spec.keys import HEALTH_TOPIC, MARKERS_TOPIC

#: topics that scoring reads (the 1 kHz plate and 500 Hz PPG raw streams are not needed)
SCORING_TOPICS: frozenset[str] = frozenset({
    MARKERS_TOPIC, HEALTH_TOPIC, "/protocol/commands",
    "/forceplate/wrench_100hz", "/imu/imu", "/heart/beat",
    "/exo/telemetry_left", "/exo/telemetry_right", "/exo/status",
    "/vr/weld_gun", "/vr/ink", "/vr/scene_state",
})

#: nominal rates of the streams that data-quality flags check [Hz]
EXPECTED_RATES_HZ: dict[str, float] = {
    "/forceplate/wrench": 1000.0, "/forceplate/wrench_100hz": 100.0, "/imu/imu": 100.0,
    "/heart/ppg": 500.0, "/exo/telemetry_left": 200.0, "/exo/telemetry_right": 200.0,
}


class SessionReadError(ValueError):
    """The file cannot be read as an exolab session (message names the file and why)."""


def _decode_all(payloads: list[bytes]) -> tuple[list[Any], int]:
    """Decode JSON payloads; one ``json.loads`` for the whole list when all are valid."""
    if not payloads:
        return [], 0
    try:
        return json.loads(b"[" + b",".join(payloads) + b"]"), 0
    except (ValueError, UnicodeDecodeError):
        out, bad = [], 0
        for p in payloads:
            try:
                out.append(json.loads(p))
            except (ValueError, UnicodeDecodeError):
                out.append(None)
                bad += 1
        return out, bad


_NUMBER = rb"(-?(?:0|[1-9][0-9]*)(?:\.[0-9]+)?(?:[eE][-+]?[0-9]+)?)"


def _column_by_regex(payloads: list[bytes], name: str) -> np.ndarray | None:
    """``"name":<number>`` of every payload, or None unless each holds exactly one.

    The payloads are joined with newlines (which compact JSON never holds) and each match
    runs from the key to the end of its payload, so no payload yields two matches; with as
    many key occurrences and matches as payloads, match ``i`` belongs to payload ``i``.
    """
    key = re.escape(json.dumps(name).encode())
    joined = b"\n".join(payloads) + b"\n"
    if joined.count(key) != len(payloads) or joined.count(b"\n") != len(payloads):
        return None  # some payload lacks the key or repeats it (or holds a newline)
    found = re.findall(key + rb"\s*:\s*" + _NUMBER + rb"\s*[,}][^\n]*\n", joined)
    if len(found) != len(payloads):
        return None
    return np.array(found, dtype=np.float64)


@dataclass
class Stream:
    """One topic's messages inside a time window."""

    topic: str
    log_ns: np.ndarray
    publish_ns: np.ndarray
    payloads: list[bytes]
    t0_ns: int

    def __len__(self) -> int:
        return len(self.payloads)

    @cached_property
    def _decoded(self) -> tuple[list[Any], int]:
        return _decode_all(self.payloads)

    @property
    def records(self) -> list[dict[str, Any]]:
        """The decoded payloads (undecodable ones dropped)."""
        return [r for r in self._decoded[0] if isinstance(r, dict)]

    @property
    def bad_payloads(self) -> int:
        """Payloads that are not JSON objects (a cheap framing check unless already decoded)."""
        if "_decoded" in self.__dict__:
            return self._decoded[1] + sum(1 for r in self._decoded[0]
                                          if r is not None and not isinstance(r, dict))
        return sum(1 for p in self.payloads if not (p[:1] == b"{" and p[-1:] == b"}"))

    @property
    def t_s(self) -> np.ndarray:
        """Log times in seconds from the trial start."""
        return (self.log_ns - self.t0_ns) / 1e9

    def column(self, name: str) -> np.ndarray:
        """Field ``name`` as float64 aligned with :attr:`log_ns` (NaN where missing/invalid).

        Fast path: our payloads are compact JSON objects, so when a regular expression finds
        ``"name":<number>`` exactly once in every payload, those numbers are the column (one
        C-level scan instead of decoding every message). Any other case (a missing field,
        ``null``, a nested object with the same key) falls back to the decoded records.
        """
        if self.payloads and "_decoded" not in self.__dict__:
            fast = _column_by_regex(self.payloads, name)
            if fast is not None:
                return fast
        out = np.full(len(self.payloads), np.nan)
        for i, r in enumerate(self._decoded[0]):
            if isinstance(r, dict):
                v = r.get(name)
                if isinstance(v, int | float) and not isinstance(v, bool):
                    out[i] = v
        return out

    def max_gap_s(self) -> float:
        if len(self.log_ns) < 2:
            return float("nan")
        return float(np.max(np.diff(self.log_ns))) / 1e9


@dataclass
class TrialData:
    """One recorded attempt at a trial (a TOI)."""

    index: int
    protocol: str
    toi: int
    case: str
    elevation: str
    scene: str
    task: str
    workpiece: str | None
    exo_mode: str
    planned_s: float
    status: str  # completed | interrupted
    reason: str | None
    attempt: int
    start_ns: int
    stop_ns: int
    session_start_ns: int
    events: list[dict[str, Any]] = field(default_factory=list)
    _raw: dict[str, RawTopic] = field(default_factory=dict, repr=False)
    _cache: dict[str, Stream] = field(default_factory=dict, repr=False)

    @property
    def duration_s(self) -> float:
        return (self.stop_ns - self.start_ns) / 1e9

    @property
    def start_s(self) -> float:
        """Start in seconds from the session start."""
        return (self.start_ns - self.session_start_ns) / 1e9

    @property
    def welding(self) -> bool:
        return self.task == "welding" or self.scene == "welding"

    def has(self, topic: str) -> bool:
        return len(self.stream(topic)) > 0

    def recorded(self, topic: str) -> bool:
        """True when the file (as read) holds ``topic`` at all, inside this trial or not."""
        return topic in self._raw

    def stream(self, topic: str) -> Stream:
        """Messages of ``topic`` with ``start <= log_time < stop`` (empty when absent)."""
        cached = self._cache.get(topic)
        if cached is not None:
            return cached
        raw = self._raw.get(topic)
        if raw is None or not raw.log_ns:
            s = Stream(topic, np.zeros(0, np.int64), np.zeros(0, np.int64), [], self.start_ns)
        else:
            lo = bisect.bisect_left(raw.log_ns, self.start_ns)
            hi = bisect.bisect_left(raw.log_ns, self.stop_ns)
            s = Stream(topic, np.asarray(raw.log_ns[lo:hi], np.int64),
                       np.asarray(raw.publish_ns[lo:hi], np.int64), raw.payloads[lo:hi],
                       self.start_ns)
        self._cache[topic] = s
        return s

    def label(self) -> str:
        return f"trial {self.index} (TOI {self.toi} {self.case}, attempt {self.attempt})"


@dataclass
class SessionData:
    """A recorded session: metadata, markers and trials."""

    path: Path
    subject: str
    gait: str
    protocols: str
    seed: int | None
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, bytes]
    markers: list[tuple[int, dict[str, Any]]]
    trials: list[TrialData]
    message_counts: dict[str, int]
    complete: bool
    read_error: str | None
    start_ns: int
    end_ns: int
    health: list[dict[str, Any]]
    raw: RawSession = field(repr=False)

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9

    def completed(self) -> list[TrialData]:
        return [t for t in self.trials if t.status == "completed"]


def _sorted(raw: RawTopic) -> None:
    """Sort a topic's messages by log time in place (recorder order is nearly sorted)."""
    if all(a <= b for a, b in zip(raw.log_ns, raw.log_ns[1:], strict=False)):
        return
    order = sorted(range(len(raw.log_ns)), key=raw.log_ns.__getitem__)
    raw.log_ns = [raw.log_ns[i] for i in order]
    raw.publish_ns = [raw.publish_ns[i] for i in order]
    raw.payloads = [raw.payloads[i] for i in order]


def read_session(path: Path | str, *, topics: set[str] | frozenset[str] | None = SCORING_TOPICS
                 ) -> SessionData:
    """Read a session MCAP into :class:`SessionData` (``topics=None`` keeps every topic)."""
    path = Path(path)
    wanted = None if topics is None else set(topics) | {MARKERS_TOPIC, HEALTH_TOPIC}
    try:
        raw = scan(path, wanted)
    except McapFormatError as exc:
        raise SessionReadError(str(exc)) from None
    except OSError as exc:
        raise SessionReadError(f"{path}: cannot read: {exc.strerror or exc}") from None
    markers_raw = raw.topics.get(MARKERS_TOPIC)
    if markers_raw is None or not markers_raw.payloads:
        what = "the file holds no messages" if not raw.message_counts else (
            f"no {MARKERS_TOPIC} channel (topics: {', '.join(sorted(raw.message_counts))})")
        raise SessionReadError(f"{path}: not an exolab session recording: {what}")
    for t in raw.topics.values():
        _sorted(t)
    decoded, _bad = _decode_all(markers_raw.payloads)
    markers = [(t, m) for t, m in zip(markers_raw.log_ns, decoded, strict=True)
               if isinstance(m, dict)]
    meta = raw.metadata.get("session", {})
    first = next((m for _, m in markers if m.get("kind") == "session_start"), {})
    subject = str(meta.get("subject") or first.get("subject") or path.stem.split("_")[0])
    gait = str(meta.get("gait") or first.get("gait") or "stance")
    seed_text = meta.get("seed", first.get("seed"))
    try:
        seed = int(seed_text) if seed_text not in (None, "") else None
    except (TypeError, ValueError):
        seed = None
    # the recorder's health channel runs on its own clock: session times come from the data
    data_topics = [t for name, t in raw.topics.items() if t.log_ns and name != HEALTH_TOPIC]
    start_ns = min([markers[0][0], *(t.log_ns[0] for t in data_topics)])
    end_ns = max(t.log_ns[-1] for t in data_topics)
    health_raw = raw.topics.get(HEALTH_TOPIC)
    health = [h for h in _decode_all(health_raw.payloads)[0] if isinstance(h, dict)] \
        if health_raw else []
    trials = _cut_trials(markers, raw, start_ns, end_ns)
    return SessionData(path=path, subject=subject, gait=gait,
                       protocols=str(meta.get("protocols", "")), seed=seed,
                       metadata=raw.metadata, attachments=raw.attachments, markers=markers,
                       trials=trials, message_counts=raw.message_counts,
                       complete=raw.complete, read_error=raw.error, start_ns=start_ns,
                       end_ns=end_ns, health=health, raw=raw)


_TRIAL_KEYS = ("index", "protocol", "toi", "case")


def _cut_trials(markers: list[tuple[int, dict[str, Any]]], raw: RawSession, session_start: int,
                end_ns: int) -> list[TrialData]:
    trials: list[TrialData] = []
    attempts: dict[int, int] = {}
    open_: tuple[int, dict[str, Any]] | None = None

    def close(stop_ns: int, status: str, reason: str | None) -> None:
        nonlocal open_
        assert open_ is not None
        t0, m = open_
        idx = int(m["index"])
        attempts[idx] = attempts.get(idx, 0) + 1
        start = int(m.get("start_ns") or t0)
        events = [dict(mm, log_time_ns=tt) for tt, mm in markers
                  if start <= tt <= stop_ns and mm.get("kind") in ("pause", "resume", "note")]
        trials.append(TrialData(
            index=idx, protocol=str(m.get("protocol", "?")), toi=int(m["toi"]),
            case=str(m.get("case", "?")), elevation=str(m.get("elevation", "?")),
            scene=str(m.get("scene", "?")), task=str(m.get("task", "none")),
            workpiece=m.get("workpiece"), exo_mode=str(m.get("exo_mode", "off")),
            planned_s=float(m.get("duration_s") or 0.0), status=status, reason=reason,
            attempt=attempts[idx], start_ns=start, stop_ns=stop_ns,
            session_start_ns=session_start, events=events, _raw=raw.topics))
        open_ = None

    for t, m in markers:
        kind = m.get("kind")
        if kind == "toi_start" and all(k in m for k in _TRIAL_KEYS):
            if open_ is not None:  # a start without a stop: the previous attempt was cut off
                close(t, "interrupted", "no toi_stop marker before the next toi_start")
            open_ = (t, m)
        elif kind == "toi_stop" and open_ is not None and m.get("index") == open_[1]["index"]:
            stop = int(m.get("stop_ns") or t)
            status = "completed" if m.get("status") == "completed" else "interrupted"
            close(stop, status, None if status == "completed" else str(m.get("reason", "")))
    if open_ is not None:
        close(end_ns + 1, "interrupted", "recording ends inside the trial (crash or kill)")
    return trials
