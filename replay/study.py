"""Score a whole study: every session in parallel, then the paper's tables and Table 6 fits.

:func:`score_study` scores each session file with :func:`replay.score.score_session` into
``out_dir/sessions/<file stem>/`` on a process pool (``workers`` processes, default the CPU
count) or, with ``scheduler`` (a ``tcp://host:port`` address, or ``"local"`` for an in-process
test cluster), on a Dask distributed cluster. The per-trial rows of all sessions feed
:mod:`replay.study_tables` (Tables 3-5 layouts with one-way and repeated-measures ANOVA) and
the TOI-mean IP curves feed :mod:`replay.study_fit` (Table 6).

A session that fails to read is reported in ``failures`` (file and reason) and left out of the
tables; it does not stop the others.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from replay.io.trials import SessionReadError
from replay.jsonready import json_ready
from replay.score import score_session, write_trials_csv


@dataclass
class SessionOutcome:
    """One session's result as it comes back from a worker (plain data, picklable)."""

    path: str
    out_dir: str
    ok: bool
    error: str | None = None
    rows: list[dict[str, Any]] = field(default_factory=list)
    curves: list[dict[str, Any]] = field(default_factory=list)
    questionnaires: dict[str, Any] = field(default_factory=dict)
    subject: str = ""
    gait: str = ""
    seconds: float = 0.0


def _score_one(path: str, out_dir: str, figures: bool) -> SessionOutcome:
    """Worker: score one session; never raises (errors come back as data)."""
    t0 = time.perf_counter()
    try:
        res = score_session(path, out_dir, figures=figures, report=figures)
    except (SessionReadError, OSError, ValueError) as exc:
        return SessionOutcome(path, out_dir, False, str(exc),
                              seconds=time.perf_counter() - t0)
    curves = []
    for t in res.metrics["trials"]:
        ip = t.get("ip")
        if t["status"] == "completed" and ip:
            curves.append({"subject": res.metrics["session"]["subject"],
                           "gait": res.metrics["session"]["gait"], "toi": t["toi"],
                           "case": t["case"], "frequencies_hz": ip["frequencies_hz"],
                           "ip_ratio": ip["ip_ratio"]})
    info = res.metrics["session"]
    return SessionOutcome(path, out_dir, True, None, res.rows, curves,
                          info.get("questionnaires", {}), info["subject"], info["gait"],
                          time.perf_counter() - t0)


def _session_dirs(paths: Sequence[Path], out: Path) -> list[Path]:
    """``out/sessions/<stem>``, made unique when two files share a stem."""
    seen: dict[str, int] = {}
    dirs = []
    for p in paths:
        stem = p.stem
        seen[stem] = seen.get(stem, 0) + 1
        dirs.append(out / "sessions" / (stem if seen[stem] == 1 else f"{stem}_{seen[stem]}"))
    return dirs


def run_sessions(paths: Sequence[Path], out: Path, *, workers: int | None = None,
                 scheduler: str | None = None, figures: bool = True,
                 progress: Callable[[SessionOutcome], None] | None = None
                 ) -> list[SessionOutcome]:
    """Score ``paths`` in parallel; outcomes in the order of ``paths``."""
    dirs = _session_dirs(paths, out)
    jobs = [(str(p), str(d), figures) for p, d in zip(paths, dirs, strict=True)]
    if scheduler:
        return _run_dask(jobs, scheduler, progress)
    n = max(1, min(workers or os.cpu_count() or 1, len(jobs)))
    if n == 1:
        results = []
        for job in jobs:
            results.append(_score_one(*job))
            if progress:
                progress(results[-1])
        return results
    with ProcessPoolExecutor(max_workers=n) as pool:
        futures = [pool.submit(_score_one, *job) for job in jobs]
        results = []
        for f in futures:
            results.append(f.result())
            if progress:
                progress(results[-1])
    return results


def _run_dask(jobs: list[tuple[str, str, bool]], scheduler: str,
              progress: Callable[[SessionOutcome], None] | None) -> list[SessionOutcome]:
    try:
        from distributed import Client, LocalCluster
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise RuntimeError("--scheduler needs Dask distributed: pip install 'exolab[cluster]'"
                           ) from exc
    cluster = None
    if scheduler == "local":
        cluster = LocalCluster(n_workers=min(2, len(jobs)) or 1, threads_per_worker=1,
                               processes=True, dashboard_address=None)
        client = Client(cluster)
    else:
        try:
            client = Client(scheduler, timeout="10s")
        except OSError as exc:
            raise RuntimeError(f"cannot reach the Dask scheduler at {scheduler}: {exc}"
                               ) from None
    try:
        futures = [client.submit(_score_one, *job, pure=False) for job in jobs]
        results = client.gather(futures)
        if progress:
            for r in results:
                progress(r)
        return list(results)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


@dataclass
class StudyScore:
    """What :func:`score_study` produced."""

    out_dir: Path
    outcomes: list[SessionOutcome]
    tables: dict[str, Any]
    fits: list[dict[str, Any]]
    report_path: Path | None
    seconds: float

    @property
    def failures(self) -> list[SessionOutcome]:
        return [o for o in self.outcomes if not o.ok]


def score_study(paths: Sequence[Path | str], out_dir: Path | str, *,
                workers: int | None = None, scheduler: str | None = None,
                session_figures: bool = False, fit: bool = True, report: bool = True,
                progress: Callable[[SessionOutcome], None] | None = None) -> StudyScore:
    """Score every session, then write the study tables, fits and report into ``out_dir``."""
    t0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = [Path(p) for p in paths]
    outcomes = run_sessions(files, out, workers=workers, scheduler=scheduler,
                            figures=session_figures, progress=progress)
    rows = [r for o in outcomes if o.ok for r in o.rows]
    curves = [c for o in outcomes if o.ok for c in o.curves]
    write_trials_csv(rows, out / "trials.csv")
    tables = _tables(rows, out)
    q_table = questionnaire_table([o for o in outcomes if o.ok])
    if q_table is not None:
        _write_generic_csv(q_table, out / "tables" / "questionnaires.csv")
        tables.setdefault("gaits", {}).setdefault("all", {"tables": []})["tables"].append(q_table)
    fits = _fits(curves, out) if fit else []
    summary = {
        "schema": "exolab.study/1",
        "sessions": [{"file": o.path, "ok": o.ok, "error": o.error, "out_dir": o.out_dir,
                      "seconds": round(o.seconds, 3)} for o in outcomes],
        "tables": tables, "fits": fits,
    }
    (out / "study.json").write_text(json.dumps(json_ready(summary), indent=1) + "\n",
                                    encoding="utf-8")
    report_path = None
    if report:
        report_path = _report(summary, out)
    return StudyScore(out, outcomes, tables, fits, report_path, time.perf_counter() - t0)


def _tables(rows: list[dict[str, Any]], out: Path) -> dict[str, Any]:
    """Tables 3-5 layouts per gait: CSV files, terminal text and report-ready tables."""
    from replay import study_tables as st

    study = st.build_study_tables(rows)
    st.write_all_csv(study, out / "tables")
    report: dict[str, Any] = {}
    for gait, by_name in study.tables.items():
        report[gait] = {"tables": [st.report_table(t) for t in by_name.values()]}
    return {"text": [st.render_study_text(study)], "gaits": report,
            "data": study.to_dict(), "n_rows": study.n_rows, "notes": study.notes}


def questionnaire_table(outcomes: Sequence[SessionOutcome]) -> dict[str, Any] | None:
    """Table 5 layout: per subject, the pre-session subscale sums, plus the mean +- SD.

    Columns are the subjects (``gait`` noted), rows ``<instrument> <subscale>``; simulated or
    placeholder answers are said so in the notes.
    """
    from replay.stats import describe

    per_subject: dict[str, dict[str, int]] = {}
    sources: set[str] = set()
    placeholder = False
    for o in outcomes:
        pre = o.questionnaires.get("pre")
        if not pre or not pre.get("scores"):
            continue
        sources.add(str(pre.get("source")))
        placeholder = placeholder or bool(pre.get("placeholder"))
        for qid, subs in pre["scores"].items():
            for sub, value in subs.items():
                per_subject.setdefault(f"{o.subject} ({o.gait})", {})[f"{qid} {sub}"] = value
    if not per_subject:
        return None
    subjects = sorted(per_subject)
    keys = sorted({k for v in per_subject.values() for k in v})
    rows = []
    for k in keys:
        values = [per_subject[s].get(k) for s in subjects]
        d = describe([v for v in values if v is not None])
        summary = "-" if d.mean is None else f"{d.mean:.1f} +- {d.sd or 0:.1f} ({d.n})"
        rows.append([k, *["-" if v is None else str(v) for v in values], summary])
    notes = [f"pre-session subscale sums; answers from: {', '.join(sorted(sources))}"]
    if placeholder:
        notes.append("placeholder item wording (not the licensed instruments): totals are not "
                     "comparable with the paper's")
    return {"name": "questionnaires", "title": "Subject questionnaire results (Table 5)",
            "columns": ["Scale", *subjects, "mean +- SD (n)"], "rows": rows, "notes": notes}


def _write_generic_csv(table: dict[str, Any], path: Path) -> None:
    import csv

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(table["columns"])
        w.writerows(table["rows"])


def _fits(curves: list[dict[str, Any]], out: Path) -> list[dict[str, Any]]:
    """Table 6 per gait: LQR parameters fitted to the TOI-mean IP curves."""
    from replay import study_fit

    rows: list[dict[str, Any]] = []
    for gait in sorted({c["gait"] for c in curves}):
        by_toi: dict[int, list[dict[str, Any]]] = {}
        for c in curves:
            if c["gait"] == gait:
                by_toi.setdefault(int(c["toi"]), []).append(
                    {"frequency_hz": c["frequencies_hz"], "ip_ratio": c["ip_ratio"]})
        try:
            fitted = study_fit.fit_table6(by_toi, gait=gait)
        except study_fit.StudyFitError as exc:
            rows.append({"gait": gait, "error": str(exc)})
            continue
        study_fit.write_table6_csv(fitted, out / "tables" / f"{gait}_table6_fits.csv")
        rows.extend(r.to_dict(curves=True) for r in fitted)
    return rows


def _report(summary: dict[str, Any], out: Path) -> Path:
    from replay.report import write_study_report
    from replay.session_figures import study_figures

    figures = study_figures(summary, out)
    study = {"gaits": summary["tables"].get("gaits", {}), "fits": summary["fits"],
             "sessions": summary["sessions"]}
    return write_study_report(study, out, {k: out / v for k, v in figures.items()})
