"""``exolab protocol`` and ``exolab study``: protocol files, subject schedules, study plans.

- ``protocol show``: one subject's schedule (TOI order, rests, start offsets) without touching
  any device; ``--order random`` (seeded shuffle per protocol) or ``--order latin`` (the
  subject's row of the study's Williams squares, needs ``--subjects``).
- ``protocol validate``: check protocol and questionnaire TOML files (the built-ins by default).
- ``study plan``: every subject's TOI order for a study, with the position and first-order
  carry-over balance check.

Subject ids must be pseudonyms (``^S\\d{2,3}$`` unless ``--id-pattern``): names and birth dates
are refused. Input problems are one ``exolab: error:`` line with exit status 2.
"""

from __future__ import annotations

import json
import secrets
from collections.abc import Callable, Sequence
from pathlib import Path

import click

from protocols import (
    DEFAULT_ID_PATTERN,
    ProtocolError,
    Schedule,
    StudyPlan,
    build_schedule,
    builtin_protocol_names,
    load_builtin,
    load_definition,
    load_questionnaires,
    study_plan,
)
from protocols.model import GAITS, Protocol, QuestionnaireSet
from protocols.schedule import ORDERS, builtin_protocols, parse_letters
from protocols.subjects import check_subject_id, parse_subject_list, read_subject_file

from . import ERROR_PREFIX, INPUT_ERROR_EXIT_CODE, InputError, echo_json

JSON_HELP = "Print machine-readable JSON instead of a table."
SEED_RANGE = click.IntRange(min=0)
OUTPUT_FILE = click.Path(dir_okay=False, writable=True, path_type=Path)


@click.group()
def protocol() -> None:
    """Protocol definitions and per-subject schedules (no device is touched)."""


@click.group()
def study() -> None:
    """Studies: counterbalanced TOI orders (plan) and scoring many sessions (score)."""


PROTOCOL_GROUPS: tuple[click.Group, ...] = (protocol, study)
"""The groups this module registers on the ``exolab`` CLI."""


# =========================================================================== helpers
def clock(seconds: float) -> str:
    """``mm:ss``, or ``h:mm:ss`` from one hour."""
    total = round(seconds)
    hours, rest = divmod(total, 3600)
    minutes, secs = divmod(rest, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes:02d}:{secs:02d}"


def seconds_text(seconds: float) -> str:
    """``60 s`` (``62.5 s`` when fractional)."""
    return f"{seconds:g} s"


def table(headers: Sequence[str], rows: Sequence[Sequence[str]], right: Sequence[int] = ()
          ) -> str:
    """Plain-text table: columns left-aligned, those in ``right`` (numbers, times) right."""
    widths = [max([len(h), *(len(r[i]) for r in rows)]) for i, h in enumerate(headers)]

    def line(cells: Sequence[str]) -> str:
        return "  ".join(c.rjust(w) if i in right else c.ljust(w)
                         for i, (c, w) in enumerate(zip(cells, widths, strict=True))).rstrip()

    return "\n".join([line(headers), *(line(r) for r in rows)])


def option_error(option: str, exc: ProtocolError) -> InputError:
    """An input error naming ``option`` (the file and key too when the problem is in a file)."""
    return InputError(f"{option}: {exc if exc.file else exc.message}")


def letters_option(value: str) -> tuple[str, ...]:
    """``--protocols`` value -> letters, as an input error naming the option."""
    try:
        return parse_letters(value)
    except ProtocolError as exc:
        raise option_error("--protocols", exc) from exc


def load_protocols(gait: str, letters: Sequence[str]) -> tuple[Protocol, ...]:
    """Built-in protocols; problems become input errors naming ``--protocols``."""
    try:
        return builtin_protocols(gait, letters)
    except ProtocolError as exc:
        raise option_error("--protocols", exc) from exc


def subjects_option(spec: str, pattern: str) -> tuple[str, ...]:
    """``--subjects``: a file with one pseudonym per line, or ``S01..S12,S15``."""
    try:
        if Path(spec).is_file():
            return read_subject_file(spec, pattern)
        return parse_subject_list(spec, pattern)
    except ProtocolError as exc:
        raise option_error("--subjects", exc) from exc


def resolve_seed(seed: int | None, as_json: bool) -> int:
    """The given seed, or a fresh one announced so the schedule can be reproduced."""
    if seed is not None:
        return seed
    drawn = secrets.randbelow(2**31)
    click.echo(f"seed {drawn} drawn now; pass --seed {drawn} to reproduce this schedule",
               err=as_json)
    return drawn


def plan_or_error(subjects: Sequence[str], protocols: Sequence[Protocol], seed: int,
                  order: str, pattern: str) -> StudyPlan:
    """:func:`protocols.study_plan` with problems as input errors."""
    try:
        return study_plan(subjects, protocols[0].gait, seed=seed, order=order,
                          id_pattern=pattern, definitions=protocols)
    except ProtocolError as exc:
        raise InputError(str(exc)) from exc


def order_text(order: str) -> str:
    """How the TOI order was drawn, for headers."""
    if order == "latin":
        return "latin (Williams squares across the study's subjects)"
    return "random (seeded shuffle per subject and protocol)"


# =========================================================================== protocol show
@protocol.command("show")
@click.option("--subject", required=True, metavar="ID", help="Subject pseudonym, e.g. S01.")
@click.option("--gait", type=click.Choice(GAITS), required=True, help="Posture of the session.")
@click.option("--protocols", "letters", default="A,B", show_default=True, metavar="A,B",
              help="Protocols in session order.")
@click.option("--seed", type=SEED_RANGE, metavar="N",
              help="Study seed (drawn and printed when omitted).")
@click.option("--order", type=click.Choice(ORDERS), default="random", show_default=True,
              help="TOI order: seeded shuffle, or the subject's Williams-square row.")
@click.option("--subjects", "subjects_spec", metavar="LIST|FILE",
              help="The study's subjects in enrolment order (with --order latin).")
@click.option("--id-pattern", default=DEFAULT_ID_PATTERN, show_default=True, metavar="REGEX",
              help="Pattern every subject id must match.")
@click.option("--json", "as_json", is_flag=True, help=JSON_HELP)
def protocol_show(subject: str, gait: str, letters: str, seed: int | None, order: str,
                  subjects_spec: str | None, id_pattern: str, as_json: bool) -> None:
    """Print one subject's schedule: TOI order, conditions, start offsets and rests."""
    try:
        check_subject_id(subject, id_pattern)
    except ProtocolError as exc:
        raise option_error("--subject", exc) from exc
    if order == "latin" and subjects_spec is None:
        raise click.UsageError("--order latin needs --subjects (the study's subject list)")
    if order == "random" and subjects_spec is not None:
        raise click.UsageError("--subjects: only with --order latin")
    protocols = load_protocols(gait, letters_option(letters))
    seed = resolve_seed(seed, as_json)
    if order == "latin":
        subjects = subjects_option(subjects_spec or "", id_pattern)
        if subject not in subjects:
            raise InputError(f"--subject: {subject} is not in --subjects")
        schedule = plan_or_error(subjects, protocols, seed, order, id_pattern).schedule(subject)
    else:
        try:
            schedule = build_schedule(subject, protocols, seed=seed, id_pattern=id_pattern)
        except ProtocolError as exc:
            raise InputError(str(exc)) from exc
    if as_json:
        echo_json(schedule.to_dict())
        return
    echo_schedule(schedule)


def scene_text(scene: str, task: str, workpiece: str | None) -> str:
    """``balance``, ``welding: butt-straight`` (task and workpiece) or ``welding (no task)``."""
    if task == "none":
        return scene if scene == "balance" else f"{scene} (no task)"
    return f"{task}: {workpiece}"


def echo_schedule(schedule: Schedule) -> None:
    """The schedule as a table with a header and a total line."""
    letters = " then ".join(schedule.letters)
    click.echo(f"schedule of {schedule.subject}: {schedule.gait}, protocol {letters}, "
               f"order {order_text(schedule.order)}, seed {schedule.seed}")
    rows = []
    for t in schedule.trials:
        scene = scene_text(t.scene, t.task, t.workpiece)
        rows.append((
            str(t.index), t.protocol, str(t.toi), t.case, t.elevation, scene, t.exo_mode,
            clock(t.start_offset_s), seconds_text(t.countdown_s), seconds_text(t.duration_s),
            clock(t.rest_after_s) if t.rest_after_s else "-",
        ))
    headers = ("#", "protocol", "TOI", "case", "elevation", "scene/task", "exo mode", "start",
               "countdown", "duration", "rest after")
    click.echo(table(headers, rows, right=(0, 2, 7, 8, 9, 10)))
    click.echo(f"total {clock(schedule.total_s)}: trials (countdown + recording) "
               f"{clock(schedule.trial_time_s)}, rests {clock(schedule.rest_time_s)}; "
               "questionnaires, donning and familiarisation not included")


# =========================================================================== protocol validate
@protocol.command("validate")
@click.argument("files", nargs=-1, type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--json", "as_json", is_flag=True, help=JSON_HELP)
def protocol_validate(files: tuple[Path, ...], as_json: bool) -> None:
    """Check protocol and questionnaire TOML FILES (the built-in ones when none is given).

    Prints one line per file; each invalid file gets an 'exolab: error:' line on stderr and the
    exit status is 2 when any file is invalid.
    """
    results: list[dict[str, object]] = []
    if files:
        for path in files:
            results.append(validate_one(str(path), lambda p=path: load_definition(p)))
    else:
        for name in builtin_protocol_names():
            gait, letter = name.split("_")
            results.append(validate_one(f"{name}.toml",
                                        lambda g=gait, x=letter: load_builtin(g, x)))
        for phase in ("pre", "post"):
            results.append(validate_one(f"questionnaires/{phase}.toml",
                                        lambda ph=phase: load_questionnaires(ph)))
    failed = [r for r in results if not r["ok"]]
    if as_json:
        echo_json({"files": results, "ok": not failed})
    for r in results:
        if not r["ok"]:
            click.echo(f"{ERROR_PREFIX}{r['error']}", err=True)
        elif not as_json:
            click.echo(f"ok  {r['file']}: {r['summary']}")
    if failed:
        click.get_current_context().exit(INPUT_ERROR_EXIT_CODE)


def validate_one(name: str, load: Callable[[], Protocol | QuestionnaireSet]
                 ) -> dict[str, object]:
    """Load one definition; a result row with ``ok``, ``kind``, ``id`` and ``summary``/``error``."""
    try:
        definition = load()
    except ProtocolError as exc:
        return {"file": name, "ok": False, "kind": None, "id": None, "error": str(exc)}
    if isinstance(definition, QuestionnaireSet):
        parts = [f"{q.id} ({len(q.items)} items{', placeholder wording' if q.placeholder else ''})"
                 for q in definition.questionnaires]
        return {"file": name, "ok": True, "kind": "questionnaires", "id": definition.phase,
                "summary": f"{definition.phase} questionnaires: {', '.join(parts)}"}
    p = definition
    tois = ", ".join(f"{t.id} {t.case}" for t in p.trials)
    return {"file": name, "ok": True, "kind": "protocol", "id": p.id,
            "summary": f"protocol {p.id} ({p.gait} {p.letter}): TOI {tois}; rest "
                       f"{p.rest.between_trials_s:g} s; randomize {p.randomize}"}


# =========================================================================== study plan
@study.command("plan")
@click.option("--subjects", "subjects_spec", required=True, metavar="LIST|FILE",
              help="Pseudonyms in enrolment order: S01..S12,S15 or a file, one per line.")
@click.option("--gait", type=click.Choice(GAITS), required=True, help="Posture of the study.")
@click.option("--protocols", "letters", default="A,B", show_default=True, metavar="A,B",
              help="Protocols in session order.")
@click.option("--seed", type=SEED_RANGE, required=True, metavar="N", help="Study seed.")
@click.option("--order", type=click.Choice(ORDERS), default="latin", show_default=True,
              help="Williams squares (balanced) or independent seeded shuffles.")
@click.option("--id-pattern", default=DEFAULT_ID_PATTERN, show_default=True, metavar="REGEX",
              help="Pattern every subject id must match.")
@click.option("--out", type=OUTPUT_FILE, metavar="FILE", help="Also write the plan as JSON.")
@click.option("--json", "as_json", is_flag=True, help=JSON_HELP)
def study_plan_command(subjects_spec: str, gait: str, letters: str, seed: int, order: str,
                       id_pattern: str, out: Path | None, as_json: bool) -> None:
    """Every subject's TOI order, and whether positions and carry-over are balanced."""
    subjects = subjects_option(subjects_spec, id_pattern)
    protocols = load_protocols(gait, letters_option(letters))
    plan = plan_or_error(subjects, protocols, seed, order, id_pattern)
    if out is not None:
        try:
            out.write_text(json.dumps(plan.to_dict(), indent=2) + "\n", encoding="utf-8")
        except OSError as exc:
            raise InputError(f"--out {out}: {exc.strerror or exc}") from exc
    if as_json:
        echo_json(plan.to_dict())
        return
    echo_plan(plan)
    if out is not None:
        click.echo(f"plan written to {out}")


def echo_plan(plan: StudyPlan) -> None:
    """Per-subject orders, then the balance check per protocol."""
    click.echo(f"study plan: {len(plan.subjects)} subjects, {plan.gait}, protocol "
               f"{' then '.join(plan.letters)}, order {order_text(plan.order)}, seed {plan.seed}")
    latin = plan.order == "latin"
    headers = ["subject"]
    for letter in plan.letters:
        headers += [f"{letter} order", f"{letter} row"] if latin else [f"{letter} order"]
    headers.append("total")
    rows = []
    for s in plan.schedules:
        row = [s.subject]
        for p in s.protocols:
            row.append(" ".join(str(t) for t in p.toi_order))
            if latin:
                row.append(str(p.latin_row))
        row.append(clock(s.total_s))
        rows.append(row)
    click.echo(table(headers, rows, right=range(1, len(headers))))
    click.echo("balance check (positions: each TOI equally often in each position; carry-over: "
               "each TOI follows each other TOI equally often):")
    for report in plan.balance:
        click.echo(f"  {report.summary()}")
    if plan.balanced:
        click.echo("balanced")
    else:
        sizes = sorted({r.square_rows for r in plan.balance})
        hint = (" (Williams squares balance a multiple of "
                f"{' and '.join(map(str, sizes))} subjects)") if plan.order == "latin" else ""
        click.echo(f"NOT balanced{hint}")
