"""Protocol engine: the state machine that runs one subject's session.

The engine interprets a frozen :class:`protocols.Schedule`; protocol definitions never touch
devices. It talks to devices only through a :class:`DeviceControl` (the bus in production),
publishes every transition as a marker, and takes operator and safety events from a queue::

    PREFLIGHT -> for each trial: SETUP -> COUNTDOWN -> RECORDING -> SAFE -> REST -> ... -> DONE
                 PAUSED from any active state; REDO repeats the trial; ABORT ends the session

Markers (topic ``/protocol/markers``): ``session_start``, ``preflight``, ``trial_setup``,
``toi_start``, ``toi_stop`` (status ``completed`` | ``interrupted``), ``rest_start``,
``rest_stop`` (``skipped``), ``pause``, ``resume``, ``redo``, ``abort``, ``note``,
``session_end``. A trial cut off by a pause, redo or abort is marked ``interrupted`` and run
again from its setup (its partial data stays in the file).

Exoskeleton safety: after every trial, and on every pause, abort, exception or exit, the
engine commands zero torque (``DeviceControl.exo_zero``), in a ``finally``.

Time: the engine waits on the shared clock. With ``skip_idle`` (``--speed max``) countdowns and
rests are compressed to ``idle_cap_s`` (1 s of clock time): the clock never jumps, so device
streams and watchdogs stay continuous; the markers keep the planned durations.
"""

from __future__ import annotations

import contextlib
import enum
import queue
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

from protocols.model import ExoSetting
from protocols.schedule import Schedule, ScheduledTrial


class State(enum.Enum):
    IDLE = "idle"
    PREFLIGHT = "preflight"
    SETUP = "setup"
    COUNTDOWN = "countdown"
    RECORDING = "recording"
    SAFE = "safe"
    REST = "rest"
    PAUSED = "paused"
    DONE = "done"
    ABORTED = "aborted"


class EngineError(RuntimeError):
    """The session cannot go on (preflight failed, a command was not acknowledged...)."""


class SessionAbortedError(EngineError):
    """The operator (or a fatal condition) aborted the session."""


class DeviceControl(Protocol):
    """What the engine needs from the devices (implemented over the bus)."""

    def preflight(self, required: Sequence[str]) -> dict[str, str]:
        """Problems per required device (empty dict when every device is present and streaming)."""
        ...

    def set_vr(self, elevation: str, scene: str, workpiece: str | None) -> Mapping[str, Any]:
        """Apply the VR condition; return the acknowledged state (raise on failure)."""
        ...

    def set_exo(self, setting: ExoSetting) -> Mapping[str, Any]:
        """Apply the exoskeleton mode and gains; return the acknowledged state."""
        ...

    def exo_zero(self) -> None:
        """Zero torque now (idempotent, must never raise)."""
        ...


MarkerSink = Callable[[str, dict[str, Any]], None]


@dataclass(frozen=True)
class Event:
    """An operator or safety event for the engine."""

    kind: str  # pause | resume | redo | abort | note | skip_rest
    reason: str = ""
    source: str = "operator"
    text: str = ""


@dataclass
class SessionProgress:
    """What has been done (used for ``--resume``)."""

    completed: set[int] = field(default_factory=set)
    interrupted: list[int] = field(default_factory=list)


class Engine:
    """Run a schedule.

    Parameters
    ----------
    schedule : Schedule
        The subject's frozen plan.
    settings : mapping
        ``(protocol letter, toi) -> ExoSetting`` (from the protocol definitions).
    control : DeviceControl
        Devices, through the bus.
    marker : callable
        ``marker(kind, fields)``: publish and record a marker.
    clock : object
        ``now_ns()``, ``sleep_until()``, ``speed``, optional ``skip(ns)``.
    skip_idle : bool
        Skip countdowns and rests on the clock (``--speed max``).
    auto_resume : bool
        Unattended (``--yes``): resume after a safety pause once the cause has cleared
        (``resume`` event from the safety monitor) without asking.
    progress : SessionProgress, optional
        Trials already completed (resume after a crash).
    on_state : callable, optional
        Called with ``(state, trial)`` on every transition (live status line).
    """

    def __init__(self, schedule: Schedule, settings: Mapping[tuple[str, int], ExoSetting],
                 control: DeviceControl, marker: MarkerSink, clock: Any, *,
                 skip_idle: bool = False, auto_resume: bool = True,
                 progress: SessionProgress | None = None,
                 on_state: Callable[[State, ScheduledTrial | None], None] | None = None,
                 preflight_devices: Iterable[str] | None = None,
                 questionnaire: Callable[[str], dict[str, Any] | None] | None = None) -> None:
        self.schedule = schedule
        self.settings = settings
        self.control = control
        self.marker = marker
        self.clock = clock
        self.skip_idle = skip_idle
        self.auto_resume = auto_resume
        self.progress = progress or SessionProgress()
        self.on_state = on_state
        self.preflight_devices = tuple(preflight_devices or ())
        #: ``questionnaire(phase)`` -> the answers to mark (None: skip), called after
        #: ``session_start`` ("pre") and before ``session_end`` ("post")
        self.questionnaire = questionnaire
        self.idle_cap_s = 1.0
        self.setup_attempts = 3
        self.events: queue.Queue[Event] = queue.Queue()
        self.state = State.IDLE
        self.current: ScheduledTrial | None = None

    # ------------------------------------------------------------------ operator API
    def post(self, event: Event) -> None:
        """Thread-safe: queue an operator or safety event."""
        self.events.put(event)

    # ------------------------------------------------------------------ helpers
    def _set_state(self, state: State) -> None:
        self.state = state
        if self.on_state is not None:
            self.on_state(state, self.current)

    def _mark(self, kind: str, **fields: Any) -> None:
        self.marker(kind, fields)

    def _trial_fields(self, trial: ScheduledTrial) -> dict[str, Any]:
        return {"index": trial.index, "protocol": trial.protocol, "toi": trial.toi,
                "case": trial.case, "elevation": trial.elevation, "scene": trial.scene,
                "task": trial.task, "workpiece": trial.workpiece, "exo_mode": trial.exo_mode,
                "duration_s": trial.duration_s}

    def _safe(self) -> None:
        # zeroing is best effort here and must not mask the error being handled
        with contextlib.suppress(Exception):
            self.control.exo_zero()

    def _wait(self, duration_s: float, *, skippable_by: str | None = None,
              idle: bool = False) -> Event | None:
        """Wait ``duration_s`` of clock time; return the first interrupting event, if any.

        Notes are marked and do not interrupt. With ``idle`` and ``skip_idle`` the clock skips
        the remaining time instead.
        """
        if idle and self.skip_idle:
            # compress idle time instead of jumping the clock: devices keep streaming and
            # their watchdogs never see a gap
            duration_s = min(duration_s, self.idle_cap_s)
        end = self.clock.now_ns() + int(duration_s * 1e9)
        speed = float(getattr(self.clock, "speed", 1.0))
        while True:
            remaining = end - self.clock.now_ns()
            if remaining <= 0:
                return None
            try:
                event = self.events.get(timeout=min(0.05, remaining / speed / 1e9))
            except queue.Empty:
                continue
            if event.kind == "note":
                self._mark("note", text=event.text, source=event.source)
                continue
            if skippable_by and event.kind == skippable_by:
                return event
            if event.kind in ("pause", "redo", "abort"):
                return event

    def _pause(self, event: Event) -> Event:
        """Paused: zero torque, wait for resume (or redo/abort). Returns the ending event."""
        self._safe()
        previous = self.state
        self._set_state(State.PAUSED)
        self._mark("pause", reason=event.reason, source=event.source,
                   trial=self.current.index if self.current else None)
        while True:
            nxt = self.events.get()
            if nxt.kind == "note":
                self._mark("note", text=nxt.text, source=nxt.source)
                continue
            if nxt.kind == "resume" and (nxt.source == "operator" or self.auto_resume):
                self._mark("resume", source=nxt.source, reason=nxt.reason)
                self._set_state(previous)
                return nxt
            if nxt.kind in ("redo", "abort"):
                return nxt

    # ------------------------------------------------------------------ the session
    def run(self) -> SessionProgress:
        """Run every not-yet-completed trial; zero torque on every exit path."""
        try:
            self._run()
        finally:
            self._safe()
        return self.progress

    def _run(self) -> None:
        sched = self.schedule
        self._mark("session_start", subject=sched.subject, gait=sched.gait, seed=sched.seed,
                   trials=len(sched.trials), resumed=bool(self.progress.completed))
        self._questionnaire("pre")
        self._preflight()
        remaining = [t for t in sched.trials if t.index not in self.progress.completed]
        for i, trial in enumerate(remaining):
            self._run_trial(trial)
            if i + 1 < len(remaining) and trial.rest_after_s > 0:
                self._rest(trial)
        self.current = None
        self._questionnaire("post")
        self._set_state(State.DONE)
        self._mark("session_end", completed=sorted(self.progress.completed))

    def _questionnaire(self, phase: str) -> None:
        if self.questionnaire is not None:
            answers = self.questionnaire(phase)
            if answers is not None:
                self._mark("questionnaire", **answers)

    def _preflight(self) -> None:
        self._set_state(State.PREFLIGHT)
        required = self.preflight_devices or tuple(
            sorted({"forceplate", "imu", "heart", "exo", "vr"}))
        problems = self.control.preflight(required)
        self._mark("preflight", ok=not problems, problems=problems)
        if problems:
            text = "; ".join(f"{k}: {v}" for k, v in sorted(problems.items()))
            raise EngineError(f"preflight failed: {text}")

    def _run_trial(self, trial: ScheduledTrial) -> None:
        self.current = trial
        while True:
            outcome = self._attempt(trial)
            if outcome == "completed":
                self.progress.completed.add(trial.index)
                return
            self.progress.interrupted.append(trial.index)

    def _attempt(self, trial: ScheduledTrial) -> str:
        """One attempt at a trial: ``completed`` or ``redo`` (raises on abort)."""
        fields = self._trial_fields(trial)
        self._set_state(State.SETUP)
        self._mark("trial_setup", **fields)
        setting = self.settings[(trial.protocol, trial.toi)]
        for attempt in range(self.setup_attempts):
            try:
                vr_ack = self.control.set_vr(trial.elevation, trial.scene, trial.workpiece)
                exo_ack = self.control.set_exo(setting)
                break
            except Exception as exc:
                self._safe()
                self._mark("setup_failed", trial=trial.index, attempt=attempt + 1,
                           error=str(exc))
                if attempt + 1 == self.setup_attempts:
                    raise EngineError(f"trial {trial.index} (TOI {trial.toi}) setup failed "
                                      f"{self.setup_attempts} times: {exc}") from exc
        self._set_state(State.COUNTDOWN)
        event = self._wait(trial.countdown_s, idle=True)
        if event is not None:
            return self._interrupt(trial, event, recording=False)
        self._set_state(State.RECORDING)
        self._mark("toi_start", **fields, vr_ack=dict(vr_ack), exo_ack=dict(exo_ack),
                   start_ns=self.clock.now_ns())
        event = self._wait(trial.duration_s)
        if event is not None:
            return self._interrupt(trial, event, recording=True)
        self._mark("toi_stop", **fields, status="completed", stop_ns=self.clock.now_ns())
        self._set_state(State.SAFE)
        self._safe()
        return "completed"

    def _interrupt(self, trial: ScheduledTrial, event: Event, *, recording: bool) -> str:
        if recording:
            self._mark("toi_stop", **self._trial_fields(trial), status="interrupted",
                       reason=event.reason or event.kind, stop_ns=self.clock.now_ns())
        self._safe()
        if event.kind == "pause":
            event = self._pause(event)
        if event.kind == "abort":
            self._set_state(State.ABORTED)
            self._mark("abort", reason=event.reason, source=event.source, trial=trial.index)
            raise SessionAbortedError(f"session aborted during trial {trial.index}: "
                                 f"{event.reason or 'operator'}")
        self._mark("redo", trial=trial.index, reason=event.reason or event.kind)
        return "redo"

    def _rest(self, trial: ScheduledTrial) -> None:
        self._set_state(State.REST)
        self._mark("rest_start", after=trial.index, duration_s=trial.rest_after_s)
        event = self._wait(trial.rest_after_s, skippable_by="skip_rest", idle=True)
        skipped = event is not None and event.kind == "skip_rest"
        if event is not None and event.kind == "pause":
            event = self._pause(event)
        if event is not None and event.kind == "abort":
            self._set_state(State.ABORTED)
            self._mark("abort", reason=event.reason, source=event.source, trial=None)
            raise SessionAbortedError("session aborted during a rest")
        self._mark("rest_stop", after=trial.index, skipped=skipped,
                   compressed=self.skip_idle and trial.rest_after_s > self.idle_cap_s)


def wall_clock_ns() -> int:
    return time.time_ns()
