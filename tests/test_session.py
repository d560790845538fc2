"""Runtime acceptance on twins: a session end to end, step-off safety, kill -9 and resume.

The sessions use ``--speed max`` with the max factor set to 1 (real time; rests and countdowns
compressed) and short trials, so they exercise the full code path (device process, Zenoh bus,
recorder, safety monitor, engine) within seconds.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

import runtime.session as session_mod
from replay.io.mcap_file import load_session, summary_is_readable
from runtime.bus import Bus
from runtime.session import RunOptions, run_session

ROOT = Path(__file__).resolve().parents[1]
CONTINUOUS = {"/forceplate/wrench": 1000.0, "/forceplate/wrench_100hz": 100.0,
              "/imu/imu": 100.0, "/heart/ppg": 500.0, "/exo/telemetry_left": 200.0,
              "/exo/telemetry_right": 200.0}


@pytest.fixture()
def realtime_max(monkeypatch):
    monkeypatch.setattr(session_mod, "MAX_SPEED", 1.0)


def markers(data):
    return [m[2] for m in data.messages["/protocol/markers"]]


def test_session_records_every_stream_at_its_rate(tmp_path, realtime_max):
    result = run_session(RunOptions(subject="S07", gait="stance", protocols="A", twin=True,
                                    speed="max", seed=11, out=tmp_path, trial_seconds=2.0,
                                    echo=lambda _: None))
    data = load_session(result.path)
    assert data.complete and summary_is_readable(result.path)
    kinds = [m["kind"] for m in markers(data)]
    assert kinds[0] == "session_start" and kinds[-1] == "session_end"
    assert kinds.count("toi_start") == 4 and kinds.count("toi_stop") == 4
    order = [m["toi"] for m in markers(data) if m["kind"] == "toi_start"]
    assert sorted(order) == [1, 2, 3, 4]
    for topic, rate in CONTINUOUS.items():
        msgs = data.messages[topic]
        span = (msgs[-1][0] - msgs[0][0]) / 1e9
        expected = rate * span + 1
        # The exoskeleton controller twin skips control ticks (and their telemetry) when the
        # OS delays its thread; on a loaded 2-core CI machine that costs up to ~2 %.
        tolerance = 0.025 if topic.startswith("/exo/") else 0.01
        assert abs(len(msgs) - expected) <= tolerance * expected, (topic, len(msgs), expected)
    health = data.messages["/health/streams"][-1][2]["topics"]
    assert all(v["dropped"] == 0 for v in health.values())
    meta = data.metadata["session"]
    assert meta["subject"] == "S07" and meta["seed"] == "11"
    assert "stance_A.toml" in data.attachments and "schedule.json" in data.attachments
    acks = [m[2] for m in data.messages["/protocol/commands"]]
    assert acks and all(a["ok"] for a in acks) and all("latency_ms" in a for a in acks)


def _find_torque_zero_latency(data) -> float:
    """Time from the first unloaded wrench sample to both exo legs measuring zero [ms]."""
    wrench = data.messages["/forceplate/wrench"]
    t_off = next(t for t, _, m in wrench if not m["loaded"])
    zero_at = []
    for topic in ("/exo/telemetry_left", "/exo/telemetry_right"):
        zero_at.append(next(t for t, _, m in data.messages[topic]
                            if t >= t_off and abs(m["torque_measured_nm"]) < 1e-6))
    return (max(zero_at) - t_off) / 1e6


def test_subject_stepping_off_pauses_with_zero_torque_within_100_ms(tmp_path, realtime_max):
    holder = {}

    def on_engine(engine):
        holder["engine"] = engine

    def operator():
        while "engine" not in holder:
            time.sleep(0.05)
        engine = holder["engine"]
        while engine.state.value != "recording" or engine.current is None or \
                engine.current.exo_mode == "off":
            time.sleep(0.02)
        time.sleep(0.8)
        bus = Bus(connect=[holder["port"]])
        try:
            bus.command("rig", "step_off", {})
            time.sleep(1.5)
            bus.command("rig", "step_on", {})
        finally:
            bus.close()

    original = session_mod._start_device_process

    def start_and_remember(*args, **kwargs):
        proc, info = original(*args, **kwargs)
        holder["port"] = info["port"]
        return proc, info

    session_mod._start_device_process = start_and_remember
    try:
        threading.Thread(target=operator, daemon=True).start()
        result = run_session(RunOptions(subject="S08", gait="stance", protocols="A", twin=True,
                                        speed="max", seed=5, out=tmp_path, trial_seconds=3.0,
                                        echo=lambda _: None, on_engine=on_engine))
    finally:
        session_mod._start_device_process = original
    data = load_session(result.path)
    marks = markers(data)
    kinds = [m["kind"] for m in marks]
    assert "pause" in kinds and "resume" in kinds and "redo" in kinds
    pause = next(m for m in marks if m["kind"] == "pause")
    assert "stepped off" in pause["reason"]
    interrupted = [m for m in marks if m["kind"] == "toi_stop" and m["status"] == "interrupted"]
    assert len(interrupted) == 1
    completed = [m["index"] for m in marks if m["kind"] == "toi_stop" and
                 m["status"] == "completed"]
    assert sorted(completed) == [1, 2, 3, 4]
    latency_ms = _find_torque_zero_latency(data)
    assert latency_ms <= 100.0, f"zero torque after {latency_ms:.1f} ms"


def test_kill_minus_nine_then_resume(tmp_path):
    env = {**os.environ, "EXOLAB_MAX_SPEED": "1", "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "runtime.cli", "run", "--twin", "--subject", "S09", "--gait",
           "stance", "--protocols", "A", "--speed", "max", "--trial-seconds", "2.5", "--seed",
           "21", "--yes", "--out", str(tmp_path)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env, cwd=ROOT)
    path = None
    for line in proc.stdout:
        if line.startswith("session "):
            path = Path(line.rsplit("-> ", 1)[1].strip())
        if "recording trial 3/" in line:
            time.sleep(1.2)
            break
    killed_at = time.time_ns()
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert path is not None and path.exists()
    before = load_session(path)
    assert not before.complete
    last = max(m[0] for m in before.messages["/forceplate/wrench"])
    assert (killed_at - last) / 1e9 < 1.5  # at most about a second lost
    first_order = [m["toi"] for m in markers(before) if m["kind"] == "toi_start"]
    done_before = [m["index"] for m in markers(before) if m["kind"] == "toi_stop"
                   and m["status"] == "completed"]
    assert done_before == [1, 2]
    time.sleep(1.0)  # the orphaned device process notices its parent died and stops
    resume = subprocess.run([sys.executable, "-m", "runtime.cli", "run", "--resume", str(path),
                             "--yes", "--out", str(tmp_path)], env=env, cwd=ROOT,
                            capture_output=True, text=True, timeout=120)
    assert resume.returncode == 0, resume.stdout + resume.stderr
    after = load_session(path)
    assert after.complete
    marks = markers(after)
    starts = [m["index"] for m in marks if m["kind"] == "toi_start"]
    assert starts == [1, 2, 3, 3, 4]  # trial 3 was cut off and redone; 1 and 2 not repeated
    stops = [(m["index"], m["status"]) for m in marks if m["kind"] == "toi_stop"]
    assert (3, "interrupted") in stops
    assert sorted(i for i, s in stops if s == "completed") == [1, 2, 3, 4]
    order = [m["toi"] for m in marks if m["kind"] == "toi_start"]
    assert order[:len(first_order)] == first_order
    assert path.with_suffix(".crashed.mcap").exists()
    # the old data is all there
    assert len(after.messages["/forceplate/wrench"]) > len(before.messages["/forceplate/wrench"])
