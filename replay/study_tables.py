"""The paper's study tables from per-trial rows: descriptives per TOI, one-way and RM ANOVA.

Input: flat per-trial rows (``replay.metrics.flat_row``, or the rows of ``trials.csv``), one per
trial per session, with the keys

    subject, gait ("stance" | "kneeling"), session, protocol ("A" | "B"), toi (1-8), case,
    status ("completed" | "interrupted"), and the metrics cop_sway_area_cm2 [cm^2],
    acc_area_cm2_s4 [(cm/s^2)^2 = cm^2/s^4], cf_hz [Hz], hfa_slope [1/Hz], hr_mean_bpm [1/min],
    weld_accuracy [-], weld_precision [-], weld_completion_pct [%], exo_torque_rms_nm [N m].

A metric may be absent, ``None``, NaN or an empty string (missing); numbers may be given as
strings (CSV). Only ``status == "completed"`` rows count.

Per-subject value. For each (gait, subject, TOI, metric) the value is the mean over that
subject's completed trials of the TOI with a finite value (a redone trial, or the same TOI in
two sessions, is averaged, not picked); ``n_trials`` records how many were averaged.

Tables per gait (:data:`TABLES`):

- ``ip_descriptors``: CF [Hz] and |HFA| [1/Hz] per TOI 1-8 (``|k|`` per subject, then
  mean +- SD; equal to the paper's ``|mean k|`` when all slopes share a sign);
- ``ellipses``: A_Acc [cm^2/s^4] and A_Sway [cm^2] per TOI 1-8;
- ``heart_rate``: mean HR per subject for TOI 5-8 plus the mean +- SD row;
- ``weld``: accuracy, precision, completion per TOI 5-8 with mean, SD and SE.

Every metric gets, per test scope, the paper's one-way ANOVA across TOIs (TOIs as independent
groups) and a one-way repeated-measures ANOVA over the subjects x TOIs matrix with the
Greenhouse-Geisser correction (:mod:`replay.stats`). Tables over TOI 1-8 are tested over all
eight TOIs (as the paper did) and per protocol (TOI 1-4 and 5-8: the 2 x 2 elevation x exo
design); tables over TOI 5-8 once. Statistics that the data cannot support are ``None`` with
the reason.
"""

from __future__ import annotations

import csv
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from replay.stats import (
    Descriptive,
    OneWayAnova,
    RMAnova,
    describe,
    format_p,
    one_way_anova,
    rm_anova,
)

GAITS = ("stance", "kneeling")
STATUSES = ("completed", "interrupted")
TOI_CASES: dict[int, str] = {
    1: "LE", 2: "HE", 3: "LE+Exo", 4: "HE+Exo",
    5: "LE Weld", 6: "HE Weld", 7: "LE+Exo Weld", 8: "HE+Exo Weld",
}
"""The paper's case label per TOI (used when the rows carry none)."""


class StudyTableError(ValueError):
    """A malformed input row (the message names the row and the key)."""


@dataclass(frozen=True)
class MetricSpec:
    """A table row's metric: row key, label, unit and whether |value| is tabulated."""

    key: str
    label: str
    unit: str
    absolute: bool = False


@dataclass(frozen=True)
class TableSpec:
    """A table: its name, title, TOIs, metrics, test scopes and per-subject listing."""

    name: str
    title: str
    tois: tuple[int, ...]
    metrics: tuple[MetricSpec, ...]
    scopes: tuple[tuple[int, ...], ...]
    per_subject: bool = False
    show_se: bool = False


_ALL, _A, _B = (1, 2, 3, 4, 5, 6, 7, 8), (1, 2, 3, 4), (5, 6, 7, 8)
TABLES: dict[str, TableSpec] = {
    "ip_descriptors": TableSpec(
        "ip_descriptors", "Mean IP descriptor values", _ALL,
        (MetricSpec("cf_hz", "CF", "Hz"), MetricSpec("hfa_slope", "|HFA|", "1/Hz", True)),
        (_ALL, _A, _B)),
    "ellipses": TableSpec(
        "ellipses", "Mean sway area and sway acceleration area", _ALL,
        (MetricSpec("acc_area_cm2_s4", "A_Acc", "cm^2/s^4"),
         MetricSpec("cop_sway_area_cm2", "A_Sway", "cm^2")),
        (_ALL, _A, _B)),
    "heart_rate": TableSpec(
        "heart_rate", "Mean heart rate", _B, (MetricSpec("hr_mean_bpm", "HR", "BPM"),),
        (_B,), per_subject=True),
    "weld": TableSpec(
        "weld", "Welding performance", _B,
        (MetricSpec("weld_accuracy", "Accuracy", "-"),
         MetricSpec("weld_precision", "Precision", "-"),
         MetricSpec("weld_completion_pct", "Completion", "%")),
        (_B,), show_se=True),
}
METRIC_KEYS = (
    "cop_sway_area_cm2", "acc_area_cm2_s4", "cf_hz", "hfa_slope", "hr_mean_bpm",
    "weld_accuracy", "weld_precision", "weld_completion_pct", "exo_torque_rms_nm",
)


# --------------------------------------------------------------------------- results
@dataclass(frozen=True)
class Cell:
    """One TOI of one metric: descriptives over subjects (``n_missing``: subjects without)."""

    toi: int
    case: str
    n: int
    n_missing: int
    mean: float | None
    sd: float | None
    se: float | None


@dataclass(frozen=True)
class TestSet:
    """The two tests of one metric over one scope of TOIs."""

    scope: str
    tois: list[int]
    one_way: OneWayAnova
    rm: RMAnova


@dataclass(frozen=True)
class MetricRow:
    """A table row: per-TOI cells and the tests."""

    metric: str
    label: str
    unit: str
    absolute: bool
    cells: list[Cell]
    tests: list[TestSet]


@dataclass(frozen=True)
class StudyTable:
    """One table of one gait. ``per_subject`` maps metric -> subject -> TOI -> value."""

    name: str
    title: str
    gait: str
    tois: list[int]
    cases: dict[int, str]
    subjects: list[str]
    rows: list[MetricRow]
    per_subject: dict[str, dict[str, dict[int, float | None]]] = field(default_factory=dict)
    show_se: bool = False

    def to_dict(self) -> dict:
        """JSON-ready (TOI keys become strings in JSON)."""
        return asdict(self)


@dataclass(frozen=True)
class StudyTables:
    """All tables, ``tables[gait][name]``, with the input bookkeeping."""

    tables: dict[str, dict[str, StudyTable]]
    n_rows: int
    n_completed: int
    n_skipped: int
    averaged: list[dict]
    notes: list[str]

    def to_dict(self) -> dict:
        return asdict(self)


# --------------------------------------------------------------------------- input
_MISSING_STRINGS = {"", "none", "null", "nan", "na", "n/a"}


def _number(value: object, where: str) -> float:
    """A metric value as float (NaN for missing); numeric strings are accepted."""
    if value is None:
        return math.nan
    if isinstance(value, bool):
        raise StudyTableError(f"{where}: expected a number, got {value!r}")
    if isinstance(value, str):
        text = value.strip()
        if text.lower() in _MISSING_STRINGS:
            return math.nan
        try:
            value = float(text)
        except ValueError:
            raise StudyTableError(f"{where}: expected a number, got {value!r}") from None
    try:
        out = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise StudyTableError(f"{where}: expected a number, got {value!r}") from None
    if math.isinf(out):
        raise StudyTableError(f"{where}: infinite value")
    return out


def _toi(value: object, where: str) -> int:
    try:
        toi = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise StudyTableError(f"{where}: TOI must be an integer 1-8, got {value!r}") from None
    if isinstance(value, bool) or not toi.is_integer() or not 1 <= toi <= 8:
        raise StudyTableError(f"{where}: TOI must be an integer 1-8, got {value!r}")
    return int(toi)


def natural_key(label: str) -> tuple:
    """Sort key putting ``S2`` before ``S10``."""
    return tuple(int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", label))


@dataclass
class _Acc:
    """Per (gait, subject, TOI): sums and counts of each metric over completed trials."""

    sums: dict[str, float] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    trials: int = 0


def aggregate(rows: Iterable[Mapping[str, object]]) -> tuple[
    dict[str, dict[str, dict[int, dict[str, float | None]]]], dict[str, dict[int, str]], dict
]:
    """Per-subject values ``values[gait][subject][toi][metric]`` and the cases seen per TOI.

    Returns ``(values, cases, info)``; ``info`` has ``n_rows``, ``n_completed``, ``n_skipped``
    and ``averaged`` (one entry per subject/TOI with more than one completed trial).
    """
    acc: dict[tuple[str, str, int], _Acc] = {}
    cases: dict[str, dict[int, dict[str, int]]] = {}
    n_rows = n_completed = 0
    for i, row in enumerate(rows):
        n_rows += 1
        where = f"row {i}"
        for key in ("subject", "gait", "toi", "status"):
            if row.get(key) in (None, ""):
                raise StudyTableError(f"{where}: missing {key!r}")
        status = str(row["status"]).strip()
        if status not in STATUSES:
            raise StudyTableError(f"{where}: status must be one of {STATUSES}, got {status!r}")
        gait = str(row["gait"]).strip()
        if gait not in GAITS:
            raise StudyTableError(f"{where}: gait must be one of {GAITS}, got {gait!r}")
        toi = _toi(row["toi"], f"{where} 'toi'")
        values = {k: _number(row.get(k), f"{where} {k!r}") for k in METRIC_KEYS}
        if status != "completed":
            continue
        n_completed += 1
        a = acc.setdefault((gait, str(row["subject"]).strip(), toi), _Acc())
        a.trials += 1
        for k, v in values.items():
            if math.isfinite(v):
                a.sums[k] = a.sums.get(k, 0.0) + v
                a.counts[k] = a.counts.get(k, 0) + 1
        case = str(row.get("case") or "").strip()
        if case:
            seen = cases.setdefault(gait, {}).setdefault(toi, {})
            seen[case] = seen.get(case, 0) + 1
    out: dict[str, dict[str, dict[int, dict[str, float | None]]]] = {}
    averaged = []
    for (gait, subject, toi), a in sorted(acc.items(), key=lambda kv: (kv[0][0],
                                                                        natural_key(kv[0][1]),
                                                                        kv[0][2])):
        out.setdefault(gait, {}).setdefault(subject, {})[toi] = {
            k: (a.sums[k] / a.counts[k] if a.counts.get(k) else None) for k in METRIC_KEYS
        }
        if a.trials > 1:
            averaged.append({"gait": gait, "subject": subject, "toi": toi, "n_trials": a.trials})
    case_labels = {g: {t: max(c, key=lambda s: c[s]) for t, c in per.items()}
                   for g, per in cases.items()}
    info = {"n_rows": n_rows, "n_completed": n_completed, "n_skipped": n_rows - n_completed,
            "averaged": averaged}
    return out, case_labels, info


# --------------------------------------------------------------------------- build
def _value(values: Mapping[int, Mapping[str, float | None]], toi: int, metric: MetricSpec
           ) -> float | None:
    v = values.get(toi, {}).get(metric.key)
    if v is None:
        return None
    return abs(v) if metric.absolute else v


def _scope_name(tois: Sequence[int]) -> str:
    return f"TOI {tois[0]}-{tois[-1]}" if list(tois) == list(range(tois[0], tois[-1] + 1)) \
        else "TOI " + ",".join(map(str, tois))


def build_table(
    spec: TableSpec,
    gait: str,
    values: Mapping[str, Mapping[int, Mapping[str, float | None]]],
    cases: Mapping[int, str] | None = None,
) -> StudyTable:
    """One table from per-subject values ``values[subject][toi][metric]`` (see module doc)."""
    subjects = sorted(values, key=natural_key)
    case_of = {t: (cases or {}).get(t, TOI_CASES[t]) for t in spec.tois}
    rows = []
    per_subject: dict[str, dict[str, dict[int, float | None]]] = {}
    for metric in spec.metrics:
        matrix = {s: {t: _value(values[s], t, metric) for t in spec.tois} for s in subjects}
        cells = []
        for t in spec.tois:
            d: Descriptive = describe([matrix[s][t] for s in subjects])
            cells.append(Cell(t, case_of[t], d.n, d.n_missing, d.mean, d.sd, d.se))
        tests = []
        for scope in spec.scopes:
            groups = [[matrix[s][t] for s in subjects] for t in scope]
            data = [[matrix[s][t] for t in scope] for s in subjects]
            rm = rm_anova(data if subjects else np.empty((0, len(scope))), subjects)
            tests.append(TestSet(_scope_name(scope), list(scope), one_way_anova(groups), rm))
        rows.append(MetricRow(metric.key, metric.label, metric.unit, metric.absolute, cells,
                              tests))
        if spec.per_subject:
            per_subject[metric.key] = matrix
    return StudyTable(spec.name, spec.title, gait, list(spec.tois), case_of, subjects, rows,
                      per_subject, spec.show_se)


def build_study_tables(
    rows: Iterable[Mapping[str, object]],
    *,
    gaits: Sequence[str] | None = None,
    tables: Sequence[str] | None = None,
) -> StudyTables:
    """All tables for the gaits present in ``rows`` (or those named in ``gaits``).

    A named gait without rows still gets its tables, with ``n = 0`` and the tests' reasons.
    """
    values, cases, info = aggregate(rows)
    chosen = list(gaits) if gaits is not None else [g for g in GAITS if g in values]
    for g in chosen:
        if g not in GAITS:
            raise StudyTableError(f"unknown gait {g!r}; choose from {GAITS}")
    names = list(tables) if tables is not None else list(TABLES)
    for n in names:
        if n not in TABLES:
            raise StudyTableError(f"unknown table {n!r}; choose from {tuple(TABLES)}")
    out = {g: {n: build_table(TABLES[n], g, values.get(g, {}), cases.get(g)) for n in names}
           for g in chosen}
    notes = [f"{info['n_skipped']} non-completed trial rows ignored"] if info["n_skipped"] else []
    if info["averaged"]:
        notes.append(f"{len(info['averaged'])} subject/TOI cells averaged over repeated "
                     "completed trials")
    return StudyTables(out, info["n_rows"], info["n_completed"], info["n_skipped"],
                       info["averaged"], notes)


def load_rows_csv(path: str | Path) -> list[dict[str, str]]:
    """Rows of a per-trial CSV (e.g. ``trials.csv``) as dicts of strings."""
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


# --------------------------------------------------------------------------- writers
CSV_COLUMNS = (
    "kind", "gait", "table", "metric", "unit", "toi", "case", "subject", "scope", "test",
    "n", "n_missing", "mean", "sd", "se", "value", "statistic", "df1", "df2", "p",
    "epsilon_gg", "p_gg", "epsilon_hf", "p_hf", "mauchly_w", "mauchly_p", "effect_size",
    "n_excluded", "reason",
)
"""Columns of :func:`write_csv`: ``kind`` is ``cell``, ``subject`` or ``test``."""


def _csv_num(v: float | int | None) -> str:
    if v is None:
        return ""
    return str(v) if isinstance(v, int) else f"{v:.10g}"


def table_records(table: StudyTable) -> list[dict[str, str]]:
    """The long-format records written by :func:`write_csv` (all values as strings)."""
    recs: list[dict[str, str]] = []
    base = {"gait": table.gait, "table": table.name}
    for row in table.rows:
        mbase = {**base, "metric": row.metric, "unit": row.unit}
        for c in row.cells:
            recs.append({**mbase, "kind": "cell", "toi": str(c.toi), "case": c.case,
                         "n": str(c.n), "n_missing": str(c.n_missing), "mean": _csv_num(c.mean),
                         "sd": _csv_num(c.sd), "se": _csv_num(c.se)})
        for subject, by_toi in table.per_subject.get(row.metric, {}).items():
            for toi, v in by_toi.items():
                recs.append({**mbase, "kind": "subject", "toi": str(toi),
                             "case": table.cases[toi], "subject": subject,
                             "value": _csv_num(v)})
        for t in row.tests:
            a, r = t.one_way, t.rm
            recs.append({**mbase, "kind": "test", "scope": t.scope, "test": "one_way_anova",
                         "n": str(a.n_total), "n_missing": str(a.n_missing),
                         "statistic": _csv_num(a.f), "df1": _csv_num(a.df_between),
                         "df2": _csv_num(a.df_within), "p": _csv_num(a.p),
                         "effect_size": _csv_num(a.eta_squared), "reason": a.reason or ""})
            recs.append({**mbase, "kind": "test", "scope": t.scope, "test": "rm_anova",
                         "n": str(r.n_subjects), "statistic": _csv_num(r.f),
                         "df1": _csv_num(r.df1), "df2": _csv_num(r.df2), "p": _csv_num(r.p),
                         "epsilon_gg": _csv_num(r.epsilon_gg), "p_gg": _csv_num(r.p_gg),
                         "epsilon_hf": _csv_num(r.epsilon_hf), "p_hf": _csv_num(r.p_hf),
                         "mauchly_w": _csv_num(r.mauchly_w), "mauchly_p": _csv_num(r.mauchly_p),
                         "effect_size": _csv_num(r.partial_eta_squared),
                         "n_excluded": str(r.n_excluded), "reason": r.reason or ""})
    return [{k: rec.get(k, "") for k in CSV_COLUMNS} for rec in recs]


def write_csv(table: StudyTable, path: str | Path) -> Path:
    """Write one table as long-format CSV (:data:`CSV_COLUMNS`); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=CSV_COLUMNS)
        w.writeheader()
        w.writerows(table_records(table))
    return path


def write_all_csv(study: StudyTables, directory: str | Path) -> list[Path]:
    """Write every table as ``<gait>_<table>.csv`` in ``directory``."""
    d = Path(directory)
    return [write_csv(t, d / f"{gait}_{name}.csv")
            for gait, by_name in study.tables.items() for name, t in by_name.items()]


def _decimals(v: float) -> int:
    a = abs(v)
    return 1 if a >= 10 else 2 if a >= 1 else 3


def fmt_num(v: float | None, decimals: int | None = None) -> str:
    """Compact number: 1 decimal from 10, 2 from 1, else 3 (the paper's style), or as given."""
    if v is None:
        return "-"
    return f"{v:.{_decimals(v) if decimals is None else decimals}f}"


def _cell_text(c: Cell, show_se: bool) -> str:
    """``mean +- SD [SE] (n)``, SD and SE with the mean's decimals."""
    if c.mean is None:
        return "-"
    d = _decimals(c.mean)
    text = fmt_num(c.mean) + (f" +- {fmt_num(c.sd, d)}" if c.sd is not None else "")
    if show_se and c.se is not None:
        text += f" [{fmt_num(c.se, d)}]"
    return text + f" ({c.n})"


def _test_text(t: TestSet) -> str:
    a, r = t.one_way, t.rm
    one = (f"one-way F({a.df_between}, {a.df_within}) = {a.f:.2f}, {format_p(a.p)}, "
           f"eta2 = {a.eta_squared:.2f}" if a.f is not None else f"one-way n/a ({a.reason})")
    if r.f is not None:
        rm = (f"RM F({r.df1}, {r.df2}) = {r.f:.2f}, {format_p(r.p)}, eps_GG = "
              f"{r.epsilon_gg:.2f}, GG {format_p(r.p_gg)} (n = {r.n_subjects}"
              + (f", {r.n_excluded} excluded" if r.n_excluded else "") + ")")
    else:
        rm = f"RM n/a ({r.reason})"
    return f"{one}; {rm}"


def render_text(table: StudyTable) -> str:
    """Plain-text rendering of one table for the terminal (mean +- SD [SE] (n))."""
    lines = [f"{table.gait.capitalize()}: {table.title} ({len(table.subjects)} subjects)"]
    head = ["TOI", *[str(t) for t in table.tois]]
    case = ["Case", *[table.cases[t] for t in table.tois]]
    body = [head, case]
    for row in table.rows:
        body.append([f"{row.label} ({row.unit})", *[_cell_text(c, table.show_se)
                                                     for c in row.cells]])
    if table.per_subject:
        labels = {row.metric: row.label for row in table.rows}
        for metric, by_subject in table.per_subject.items():
            for s, by_toi in by_subject.items():
                name = s if len(table.per_subject) == 1 else f"{s} {labels[metric]}"
                body.append([name, *[fmt_num(by_toi[t]) for t in table.tois]])
    widths = [max(len(r[i]) for r in body) for i in range(len(head))]
    for r in body:
        lines.append("  ".join(c.rjust(w) if i else c.ljust(w)
                               for i, (c, w) in enumerate(zip(r, widths, strict=True))))
    if table.show_se:
        lines.append("cells: mean +- SD [SE] (n)")
    for row in table.rows:
        for t in row.tests:
            lines.append(f"  {row.label} {t.scope}: {_test_text(t)}")
    return "\n".join(lines)


def report_table(table: StudyTable) -> dict[str, object]:
    """One study table as ``{name, title, columns, rows, notes}`` for the HTML report."""
    columns = ["Metric", *[f"TOI {t} ({table.cases[t]})" for t in table.tois]]
    body = []
    for row in table.rows:
        body.append([f"{row.label} ({row.unit})",
                     *[_cell_text(c, table.show_se) for c in row.cells]])
    for metric, by_subject in table.per_subject.items():
        for subject, by_toi in by_subject.items():
            body.append([f"{subject} {metric}", *[fmt_num(by_toi[t]) for t in table.tois]])
    notes = [f"{row.label} {t.scope}: {_test_text(t)}" for row in table.rows
             for t in row.tests]
    notes.append(f"{len(table.subjects)} subjects; cells: mean +- SD"
                 + (" [SE]" if table.show_se else "") + " (n)")
    return {"name": f"{table.gait}_{table.name}", "title": f"{table.gait}: {table.title}",
            "columns": columns, "rows": body, "notes": notes}


def render_study_text(study: StudyTables) -> str:
    """All tables, one after another, with the input notes."""
    parts = [render_text(t) for by_name in study.tables.values() for t in by_name.values()]
    if study.notes:
        parts.append("notes: " + "; ".join(study.notes))
    return "\n\n".join(parts)
