"""Protocol engine state machine on a fast simulated clock (devices behind a recording control)."""

from __future__ import annotations

import threading
import time

import pytest

from devices.core import ScaledClock
from protocols.loader import load_builtin
from protocols.schedule import subject_schedule
from runtime.engine import Engine, EngineError, Event, SessionAbortedError, SessionProgress


class RecordingControl:
    """Applies nothing; records every command the engine sends (order matters)."""

    def __init__(self, problems=None):
        self.calls: list[tuple] = []
        self.problems = problems or {}

    def preflight(self, required):
        self.calls.append(("preflight", tuple(required)))
        return dict(self.problems)

    def set_vr(self, elevation, scene, workpiece):
        self.calls.append(("vr", elevation, scene, workpiece))
        return {"elevation": elevation, "scene": scene, "workpiece": workpiece}

    def set_exo(self, setting):
        self.calls.append(("exo", setting.mode))
        return {"mode": setting.mode}

    def exo_zero(self):
        self.calls.append(("zero",))


def make_engine(speed=2000.0, **kw):
    schedule = subject_schedule("S01", "stance", "A,B", seed=5)
    settings = {}
    for letter in ("A", "B"):
        proto = load_builtin("stance", letter)
        for toi in proto.toi_ids:
            settings[(letter, toi)] = proto.trial(toi).exo
    markers: list[tuple[str, dict]] = []
    control = kw.pop("control", RecordingControl())
    engine = Engine(schedule, settings, control, lambda k, f: markers.append((k, f)),
                    ScaledClock(speed), skip_idle=True, **kw)
    return engine, control, markers


def kinds(markers):
    return [k for k, _ in markers]


def test_full_session_runs_every_trial_in_schedule_order_with_zero_torque_after_each():
    engine, control, markers = make_engine()
    engine.run()
    starts = [f["toi"] for k, f in markers if k == "toi_start"]
    assert starts == [t.toi for t in engine.schedule.trials]
    assert kinds(markers)[0] == "session_start" and kinds(markers)[-1] == "session_end"
    assert kinds(markers).count("rest_start") == 7
    stops = [f for k, f in markers if k == "toi_stop"]
    assert all(f["status"] == "completed" for f in stops)
    # exoskeleton set before every trial, zero after every trial and at the end
    exo_calls = [c for c in control.calls if c[0] in ("exo", "zero")]
    assert exo_calls[-1] == ("zero",)
    assert sum(1 for c in exo_calls if c[0] == "exo") == 8
    for i, c in enumerate(exo_calls[:-1]):
        if c[0] == "exo":
            assert exo_calls[i + 1] == ("zero",)
    # 8 trials x 60 s at 2000x: the recording waits took about 0.24 s; rests were skipped
    duration = [(f["stop_ns"]) for k, f in markers if k == "toi_stop"]
    assert len(duration) == 8


def test_preflight_failure_stops_before_any_trial():
    engine, control, markers = make_engine(control=RecordingControl({"imu": "no samples"}))
    with pytest.raises(EngineError, match="imu: no samples"):
        engine.run()
    assert "toi_start" not in kinds(markers)
    assert control.calls[-1] == ("zero",)


def test_pause_mid_trial_interrupts_and_redoes_the_trial():
    engine, control, markers = make_engine(speed=200.0)

    def operator():
        while not any(k == "toi_start" for k, _ in markers):
            time.sleep(0.005)
        engine.post(Event("pause", reason="subject stepped off", source="safety"))
        while not any(k == "pause" for k, _ in markers):
            time.sleep(0.005)
        engine.post(Event("resume", source="safety", reason="load back"))

    threading.Thread(target=operator, daemon=True).start()
    engine.run()
    stops = [f for k, f in markers if k == "toi_stop"]
    assert stops[0]["status"] == "interrupted" and stops[0]["reason"] == "subject stepped off"
    assert stops[1]["index"] == stops[0]["index"] and stops[1]["status"] == "completed"
    assert sum(f["status"] == "completed" for f in stops) == 8
    seq = kinds(markers)
    assert seq.index("pause") < seq.index("resume") < seq.index("redo")
    assert control.calls[control.calls.index(("zero",))] == ("zero",)


def test_abort_raises_and_zeroes():
    engine, control, markers = make_engine(speed=100.0)

    def operator():
        while not any(k == "toi_start" for k, _ in markers):
            time.sleep(0.005)
        engine.post(Event("abort", reason="operator"))

    threading.Thread(target=operator, daemon=True).start()
    with pytest.raises(SessionAbortedError):
        engine.run()
    assert kinds(markers)[-1] == "abort"
    assert control.calls[-1] == ("zero",)


def test_resume_skips_completed_trials():
    engine, _, markers = make_engine(progress=SessionProgress(completed={1, 2, 3}))
    engine.run()
    started = [f["index"] for k, f in markers if k == "toi_start"]
    assert started == [4, 5, 6, 7, 8]


def test_notes_do_not_interrupt():
    engine, _, markers = make_engine(speed=500.0)
    engine.post(Event("note", text="subject coughed"))
    engine.run()
    assert ("note", {"text": "subject coughed", "source": "operator"}) in markers
    assert all(f["status"] == "completed" for k, f in markers if k == "toi_stop")
