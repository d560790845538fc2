"""Session recorder: schemas, metadata, attachments, health, drops, crash recovery."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from replay.io.mcap_file import NotMcapError, load_session, recover, summary_is_readable
from runtime.recorder import SessionRecorder

SCHEMA = {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": "exolab.Test",
          "type": "object", "properties": {"x": {"type": "number"}}}


def test_round_trip_with_metadata_attachments_and_health(tmp_path):
    path = tmp_path / "s.mcap"
    rec = SessionRecorder(path, schemas={"/test/a": SCHEMA}, health_interval_s=0.05)
    rec.start({"subject": "S01", "seed": 7, "config": {"rate": 100}})
    rec.attach("protocol.toml", b"[protocol]\nname='A'\n", "application/toml")
    t0 = time.time_ns()
    for i in range(1000):
        rec.write("/test/a", {"x": i * 0.5, "nan": float("nan")}, log_time_ns=t0 + i * 1_000_000)
    rec.write("/test/b", {"y": "hello"}, log_time_ns=t0)
    time.sleep(0.12)
    rec.close()
    assert summary_is_readable(path)
    data = load_session(path)
    assert data.complete and data.error is None
    assert data.count("/test/a") == 1000 and data.count("/test/b") == 1
    assert data.messages["/test/a"][10][2] == {"x": 5.0, "nan": None}
    assert data.metadata["session"]["subject"] == "S01"
    assert json.loads(data.metadata["session"]["config"]) == {"rate": 100}
    assert data.attachments["protocol.toml"].data.startswith(b"[protocol]")
    assert data.count("/health/streams") >= 1
    schema_names = {s.name for s in data.schemas.values()}
    assert "exolab.Test" in schema_names


def test_full_queue_drops_and_counts(tmp_path):
    rec = SessionRecorder(tmp_path / "d.mcap", queue_size=10, health_interval_s=0)
    # not started: nothing drains the queue
    accepted = [rec.write("/t", {"i": i}, log_time_ns=i) for i in range(25)]
    assert accepted.count(True) == 10
    assert rec.stats.topics["/t"].dropped == 15


def test_not_mcap_is_reported(tmp_path):
    bogus = tmp_path / "x.mcap"
    bogus.write_text("hello")
    with pytest.raises(NotMcapError, match=r"x\.mcap: not an MCAP file"):
        load_session(bogus)


WRITER_SCRIPT = textwrap.dedent("""
    import sys, time
    from runtime.recorder import SessionRecorder
    rec = SessionRecorder(sys.argv[1], flush_interval_s=1.0)
    rec.start({"subject": "S01"})
    i = 0
    while True:
        now = time.time_ns()
        rec.write("/forceplate/wrench", {"i": i, "fz": 700.0}, log_time_ns=now)
        i += 1
        if i == 200:
            print("ready", flush=True)
        time.sleep(0.001)
""")


def test_kill_minus_nine_loses_at_most_about_one_second(tmp_path):
    path = tmp_path / "crash.mcap"
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen([sys.executable, "-c", WRITER_SCRIPT, str(path)], cwd=root,
                            stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(root)})
    assert proc.stdout.readline().strip() == "ready"
    time.sleep(2.6)
    killed_at = time.time_ns()
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not summary_is_readable(path)
    data = load_session(path)
    assert not data.complete
    msgs = data.messages["/forceplate/wrench"]
    assert len(msgs) > 1000
    lost_s = (killed_at - msgs[-1][0]) / 1e9
    assert lost_s < 1.3, f"lost {lost_s:.2f} s of data"
    counters = [m[2]["i"] for m in msgs]
    assert counters == list(range(len(counters)))  # no hole before the cut
    report = recover(path)
    assert report.messages == len(msgs) + data.count("/health/streams")
    assert summary_is_readable(report.output)
    again = load_session(report.output)
    assert again.complete and again.count("/forceplate/wrench") == len(msgs)
    assert again.metadata["session"]["subject"] == "S01"
