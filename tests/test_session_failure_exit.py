"""A session whose trial setup keeps failing ends cleanly: error raised, file complete, the
device process gone and no thread left behind (earlier builds kept recording after the error)."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

from replay.io.mcap_file import load_session, summary_is_readable
from runtime.engine import EngineError
from runtime.session import RunOptions, run_session
from scenes_spec.keys import MARKERS_TOPIC


def test_setup_failure_ends_the_session_cleanly(tmp_path: Path) -> None:
    def inject(engine) -> None:
        def refuse(setting):
            raise RuntimeError("injected exoskeleton failure")
        engine.control.set_exo = refuse

    before = {t.ident for t in threading.enumerate()}
    t0 = time.monotonic()
    with pytest.raises(EngineError, match="setup failed 3 times: injected"):
        run_session(RunOptions(subject="S01", gait="stance", protocols="A", twin=True,
                               speed="max", seed=1, yes=True, out=tmp_path, trial_seconds=3,
                               echo=lambda s: None, on_engine=inject))
    assert time.monotonic() - t0 < 60
    time.sleep(0.5)
    left = [t.name for t in threading.enumerate() if t.ident not in before and t.is_alive()]
    assert left == []
    (path,) = tmp_path.glob("*.mcap")
    size = path.stat().st_size
    time.sleep(1.0)
    assert path.stat().st_size == size  # nothing is still writing
    assert summary_is_readable(path)
    kinds = [m["kind"] for _, _, m in load_session(path).messages[MARKERS_TOPIC]]
    assert kinds.count("setup_failed") == 3
