"""``exolab score`` (one session) and ``exolab study score`` (a study, in parallel)."""

from __future__ import annotations

import time
from pathlib import Path

import click

from runtime.commands import InputError, aligned_table, echo_json, format_number
from runtime.commands.protocol import study


def trial_table(rows: list[dict]) -> str:
    """The per-trial rows of a scored session as a terminal table."""
    headers = ["#", "TOI", "case", "status", "sway cm2", "acc cm2/s4", "CF Hz", "HFA",
               "HR bpm", "exo Nm", "weld acc", "compl %"]
    body = []
    for r in rows:
        body.append([str(r["index"]), str(r["toi"]), r["case"], r["status"],
                     format_number(r["cop_sway_area_cm2"], 2),
                     format_number(r["acc_area_cm2_s4"], 0), format_number(r["cf_hz"], 2),
                     format_number(r["hfa_slope"], 3), format_number(r["hr_mean_bpm"], 1),
                     format_number(r["exo_torque_rms_nm"], 2),
                     format_number(r["weld_accuracy"], 3),
                     format_number(r["weld_completion_pct"], 1)])
    return aligned_table(headers, body)


@click.command("score")
@click.argument("session_file", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="output directory (metrics.json, trials.csv, figures, report.html)")
@click.option("--no-figures", is_flag=True, help="metrics and tables only (faster)")
@click.option("--json", "as_json", is_flag=True, help="print the per-trial rows as JSON")
def score(session_file: Path, out: Path, no_figures: bool, as_json: bool) -> None:
    """Score one recorded session (MCAP) into --out."""
    from replay.io.trials import SessionReadError
    from replay.score import score_session

    if not session_file.is_file():
        raise InputError(f"{session_file}: no such file")
    t0 = time.perf_counter()
    try:
        res = score_session(session_file, out, figures=not no_figures,
                            report=not no_figures)
    except SessionReadError as exc:
        raise InputError(str(exc)) from None
    wall = time.perf_counter() - t0
    if as_json:
        echo_json({"metrics": str(res.metrics_path), "report": str(res.report_path or ""),
                   "seconds": wall, "trials": res.rows})
        return
    s = res.metrics["session"]
    state = "complete" if s["complete"] else f"TRUNCATED ({s['read_error']})"
    click.echo(f"{session_file.name}: subject {s['subject']}, {s['gait']}, "
               f"{s['trials_completed']} completed / {s['trials_interrupted']} interrupted "
               f"trials, file {state}")
    click.echo(trial_table(res.rows))
    for t in res.metrics["trials"]:
        for name, why in t["not_computed"].items():
            click.echo(f"  trial {t['index']} TOI {t['toi']}: {name} not computed: {why}")
    click.echo(f"metrics: {res.metrics_path}")
    if res.report_path:
        click.echo(f"report:  {res.report_path}")
    click.echo(f"scored in {wall:.1f} s")


@study.command("score")
@click.argument("sessions", nargs=-1, required=True,
                type=click.Path(path_type=Path))
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="output directory (tables, fits, study report, per-session scores)")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="processes in the pool (default: CPU count)")
@click.option("--scheduler", default=None, metavar="ADDRESS",
              help="Dask distributed scheduler (tcp://host:port, or 'local')")
@click.option("--session-reports", is_flag=True,
              help="also write each session's figures and report")
@click.option("--no-fit", is_flag=True, help="skip the Table 6 LQR fits")
def study_score(sessions: tuple[Path, ...], out: Path, workers: int | None,
                scheduler: str | None, session_reports: bool, no_fit: bool) -> None:
    """Score a study: SESSIONS are MCAP files or folders holding them."""
    from replay.study import score_study

    files: list[Path] = []
    for p in sessions:
        if p.is_dir():
            found = sorted(q for q in p.rglob("*.mcap") if ".crashed" not in q.suffixes)
            if not found:
                raise InputError(f"{p}: folder holds no .mcap file")
            files.extend(found)
        elif p.is_file():
            files.append(p)
        else:
            raise InputError(f"{p}: no such file or folder")

    def progress(o) -> None:
        state = f"{o.seconds:.1f} s" if o.ok else f"FAILED: {o.error}"
        click.echo(f"  {Path(o.path).name}: {state}", err=True)

    try:
        res = score_study(files, out, workers=workers, scheduler=scheduler,
                          session_figures=session_reports, fit=not no_fit,
                          progress=progress)
    except RuntimeError as exc:
        raise InputError(str(exc)) from None
    ok = len(res.outcomes) - len(res.failures)
    click.echo(f"{ok}/{len(res.outcomes)} sessions scored in {res.seconds:.1f} s -> {out}")
    for text in res.tables.get("text", []):
        click.echo(text)
    if res.report_path:
        click.echo(f"report: {res.report_path}")
    if res.failures:
        raise InputError(f"{len(res.failures)} session(s) could not be scored: "
                         + "; ".join(f"{o.path}: {o.error}" for o in res.failures))


SCORE_GROUPS = (score,)

