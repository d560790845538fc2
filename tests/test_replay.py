"""``exolab replay`` on a real Zenoh bus: a replayed and re-recorded session scores the same."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from devices.zenoh_util import free_port, open_session
from replay.score import score_session
from runtime.recorder_service import record_bus
from runtime.replayer import replay_session
from tests.session_factory import SyntheticSpec, write_session


def _comparable(doc: dict) -> dict:
    out = {k: v for k, v in doc.items() if k not in ("generated_by", "figures")}
    out["session"] = {k: v for k, v in doc["session"].items() if k not in ("file",)}
    # the re-recording has the recorder's own health channel instead of the original's
    out["session"]["message_counts"] = {k: v for k, v in doc["session"]["message_counts"].items()
                                        if not k.startswith("/health/")}
    return out


def test_replayed_and_rerecorded_session_scores_the_same(tmp_path: Path) -> None:
    spec = SyntheticSpec(tois=(2, 6), trial_s=12.0)
    original = write_session(tmp_path / "S07_stance_orig.mcap", spec)
    copy = tmp_path / "S07_stance_rerecorded.mcap"
    port = free_port()
    ready = threading.Event()
    result: dict = {}

    def recorder() -> None:
        result["r"] = record_bus(copy, listen=[port], idle_stop_s=1.5, duration_s=60,
                                 ready=lambda bus: ready.set())

    th = threading.Thread(target=recorder)
    th.start()
    assert ready.wait(10)
    session = open_session(connect=[port])
    try:
        time.sleep(0.5)  # let the peers connect and the subscription propagate
        stats = replay_session(original, session, speed=40.0)
    finally:
        session.close()
    th.join(30)
    assert not th.is_alive()
    rec = result["r"]
    assert rec.dropped == 0
    assert rec.messages == stats.messages
    assert stats.late_max_s < 1.0
    a = score_session(original, tmp_path / "a", figures=False, report=False).metrics
    b = score_session(copy, tmp_path / "b", figures=False, report=False).metrics
    ca, cb = _comparable(a), _comparable(b)
    assert ca == cb, list(_diff(ca, cb))[:10]


def test_replay_paces_by_speed(tmp_path: Path) -> None:
    spec = SyntheticSpec(tois=(1,), trial_s=4.0)
    path = write_session(tmp_path / "S07_stance_pace.mcap", spec)
    session = open_session()
    try:
        stats = replay_session(path, session, speed=4.0)
    finally:
        session.close()
    # 4 s of trial plus the 2 s lead-in, at 4x: ~1.5 s of wall time
    assert stats.span_s / 4.0 - 0.01 <= stats.wall_s <= stats.span_s / 4.0 + 0.5


def _diff(a, b, path="$"):  # debugging aid for the equality assertion
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            yield from _diff(a.get(k), b.get(k), f"{path}.{k}")
    elif isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            yield from _diff(x, y, f"{path}[{i}]")
    elif a != b:
        yield f"{path}: {str(a)[:80]} != {str(b)[:80]}"
