"""Scoring benchmarks: one 8-TOI session (<= 10 s) and a 16-session study (<= 60 s, 2 cores).

The session scored is the newest ``make demo`` recording (``out/demo/*.mcap``, a full twin
session: 8 x 60 s at 1 kHz), or a synthetic one of the same size when there is none. The
study is 16 copies of it re-labelled as subjects S01..S16, each with its own rotation of the
TOI labels within each protocol, so the tables have between-subject variance; the copies keep
every message (raw 1 kHz plate and 500 Hz PPG included) and are cached in ``out/bench/``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from mcap.writer import CompressionType, Writer

from replay.io.fast_mcap import scan
from scenes_spec.keys import MARKERS_TOPIC

ROOT = Path(__file__).resolve().parents[1]
BENCH_DIR = ROOT / "out" / "bench"
CASES = {1: "LE", 2: "HE", 3: "LE+Exo", 4: "HE+Exo", 5: "LE", 6: "HE", 7: "LE+Exo", 8: "HE+Exo"}
TRIAL_KINDS = ("trial_setup", "toi_start", "toi_stop")


def base_session() -> Path:
    """The newest demo session, or a synthetic full-size one (written once, cached)."""
    demo = sorted((ROOT / "out" / "demo").glob("*.mcap"), key=lambda p: p.stat().st_mtime)
    demo = [p for p in demo if ".crashed" not in p.suffixes and ".recovered" not in p.suffixes]
    if demo:
        return demo[-1]
    path = BENCH_DIR / "synthetic_full.mcap"
    if not path.exists():
        import sys

        sys.path.insert(0, str(ROOT))
        from tests.session_factory import SyntheticSpec, write_session

        BENCH_DIR.mkdir(parents=True, exist_ok=True)
        write_session(path, SyntheticSpec(subject="S01", tois=tuple(range(1, 9)), trial_s=60.0,
                                          raw_streams=True), direct=True)
    return path


def _relabel(marker: dict, subject: str, shift: int) -> dict:
    m = dict(marker)
    if m.get("kind") == "session_start":
        m["subject"] = subject
    if m.get("kind") in TRIAL_KINDS and isinstance(m.get("toi"), int):
        toi = m["toi"]
        base = 1 if toi <= 4 else 5
        new = base + (toi - base + shift) % 4
        m["toi"], m["case"] = new, CASES[new]
        m["elevation"] = "HE" if "HE" in CASES[new] else "LE"
    return m


def derive_study(base: Path, n: int = 16) -> list[Path]:
    """``n`` relabelled copies of ``base`` (cached by base file name and size)."""
    out = BENCH_DIR / f"study_{base.stem}_{base.stat().st_size}"
    paths = [out / f"S{k + 1:02d}_{base.stem.split('_', 1)[-1]}.mcap" for k in range(n)]
    if all(p.exists() for p in paths):
        return paths
    out.mkdir(parents=True, exist_ok=True)
    raw = scan(base)
    for k, path in enumerate(paths):
        subject = f"S{k + 1:02d}"
        tmp = path.with_suffix(".tmp")
        with open(tmp, "wb") as f:
            w = Writer(f, compression=CompressionType.ZSTD)
            w.start(profile="exolab", library="exolab-bench")
            for name, record in raw.metadata.items():
                meta = dict(record)
                if name == "session":
                    meta["subject"] = subject
                w.add_metadata(name, meta)
            for topic, t in raw.topics.items():
                cid = w.register_channel(topic, "json", 0)
                payloads = t.payloads
                if topic == MARKERS_TOPIC:
                    payloads = [json.dumps(_relabel(json.loads(p), subject, k)).encode()
                                for p in payloads]
                for log, pub, data in zip(t.log_ns, t.publish_ns, payloads, strict=True):
                    w.add_message(cid, log, data, pub)
            w.finish()
        tmp.replace(path)
    return paths


def run() -> list[tuple[str, float, str]]:
    """``(name, seconds, target)`` rows for ``make bench``."""
    from replay.score import score_session
    from replay.study import score_study

    base = base_session()
    rows = []
    out = BENCH_DIR / "score_one"
    score_session(base, out)  # warm-up (imports, caches)
    t0 = time.perf_counter()
    score_session(base, out)
    rows.append((f"score one 8-TOI session with figures + report ({base.name})",
                 time.perf_counter() - t0, "<= 10 s"))
    t0 = time.perf_counter()
    score_session(base, out, figures=False, report=False)
    rows.append(("score one session, metrics only", time.perf_counter() - t0, "info"))
    study = derive_study(base)
    t0 = time.perf_counter()
    res = score_study(study, BENCH_DIR / "study_out", workers=2)
    failed = len(res.failures)
    rows.append((f"score a 16-session study on 2 processes (tables, ANOVAs, Table 6, report;"
                 f" {failed} failed)", time.perf_counter() - t0, "<= 60 s"))
    return rows


if __name__ == "__main__":
    for name, value, target in run():
        print(f"{name}: {value:.2f} s (target {target})")
