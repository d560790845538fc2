"""Score one recorded session: ``metrics.json``, CSV tables, figures and ``report.html``.

:func:`score_session` reads the MCAP (:mod:`replay.io.trials`), computes every trial's metrics
(:mod:`replay.metrics`), validates the result against ``scenes_spec/schemas/metrics.json`` and
writes into ``out_dir``::

    metrics.json          per-trial metrics (schema exolab.metrics/1)
    trials.csv            one flat row per trial (the study statistics' input)
    weld/trial_NN.png     reconstructed weld images (+ _target / _weld masks)
    figures/*.png         IP curves, ellipses, PSD, heart rate, torque, weld bars
    report.html           one page that opens offline

A file that is not an exolab session raises :class:`replay.io.trials.SessionReadError` (the CLI
turns it into a one-line error); a metric that cannot be computed is recorded as not computed.
"""

from __future__ import annotations

import csv
import json
import platform
from dataclasses import dataclass
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

from replay.io.trials import SessionData, read_session
from replay.jsonready import json_ready
from replay.metrics import com_height_m, flat_row, trial_metrics
from scenes_spec import schemas

METRICS_SCHEMA = "metrics"


def software_versions() -> dict[str, str]:
    """Versions of exolab and the numerical libraries that produced the scores."""
    out = {"python": platform.python_version()}
    for name, dist in (("exolab", "exolab"), ("numpy", "numpy"), ("scipy", "scipy"),
                       ("opencv", "opencv-python-headless")):
        try:
            out[name] = importlib_metadata.version(dist)
        except importlib_metadata.PackageNotFoundError:
            out[name] = "unknown"
    return out


def session_metrics(session: SessionData, out_dir: Path | None = None) -> dict[str, Any]:
    """The ``metrics.json`` document of ``session`` (weld images go to ``out_dir``)."""
    com = com_height_m(session.gait)
    trials = [trial_metrics(t, session, out_dir=out_dir, com_m=com) for t in session.trials]
    notes = [str(m.get("text", "")) for _, m in session.markers if m.get("kind") == "note"]
    questionnaires = {str(m.get("phase")): {k: v for k, v in m.items() if k != "kind"}
                      for _, m in session.markers if m.get("kind") == "questionnaire"}
    doc = {
        "schema": "exolab.metrics/1",
        "generated_by": software_versions(),
        "session": {
            "file": session.path.name, "subject": session.subject, "gait": session.gait,
            "protocols": session.protocols, "seed": session.seed,
            "complete": session.complete, "read_error": session.read_error,
            "duration_s": session.duration_s, "message_counts": session.message_counts,
            "com_height_m": com,
            "trials_completed": sum(1 for t in trials if t["status"] == "completed"),
            "trials_interrupted": sum(1 for t in trials if t["status"] != "completed"),
            "notes": notes,
            "questionnaires": questionnaires,
        },
        "trials": trials,
    }
    return json_ready(doc)


def write_trials_csv(rows: list[dict[str, Any]], path: Path) -> Path:
    """Write flat per-trial rows as CSV (empty cells for not-computed values)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fields: list[str] = []
    for r in rows:
        fields.extend(k for k in r if k not in fields)
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for r in rows:
            w.writerow({k: "" if r.get(k) is None else r.get(k) for k in fields})
    return path


@dataclass
class SessionScore:
    """What :func:`score_session` produced."""

    metrics: dict[str, Any]
    rows: list[dict[str, Any]]
    out_dir: Path
    metrics_path: Path
    report_path: Path | None
    figures: dict[str, str]


def score_session(path: Path | str, out_dir: Path | str, *, figures: bool = True,
                  report: bool = True) -> SessionScore:
    """Score the session file ``path`` into ``out_dir`` (created)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    session = read_session(path)
    doc = session_metrics(session, out)
    rows = [flat_row(session, m) for m in doc["trials"]]
    figure_paths: dict[str, str] = {}
    if figures:
        from replay.session_figures import session_figures

        figure_paths = session_figures(doc, out)
        doc["figures"] = figure_paths
    schemas.validate(METRICS_SCHEMA, doc)
    metrics_path = out / "metrics.json"
    metrics_path.write_text(json.dumps(doc, allow_nan=False) + "\n", encoding="utf-8")
    write_trials_csv(rows, out / "trials.csv")
    report_path = None
    if report:
        from replay.report import write_session_report

        report_path = write_session_report(doc, out, {k: out / v for k, v in
                                                      figure_paths.items()})
    return SessionScore(doc, rows, out, metrics_path, report_path, figure_paths)
