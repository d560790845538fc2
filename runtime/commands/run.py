"""``exolab run``: one subject's session on real devices or twins (resumable)."""

from __future__ import annotations

from pathlib import Path

import click

from runtime.commands import InputError


def parse_speed(value: str) -> float | str:
    """``--speed``: a positive factor, or ``max``."""
    if value == "max":
        return "max"
    try:
        speed = float(value)
    except ValueError as exc:
        raise click.BadParameter(f"{value!r} is not a number or 'max'") from exc
    if speed <= 0:
        raise click.BadParameter("must be positive")
    return speed


@click.command("run")
@click.option("--subject", default=None, help="subject pseudonym, e.g. S01")
@click.option("--gait", type=click.Choice(["stance", "kneeling"]), default="stance",
              show_default=True)
@click.option("--protocols", default="A,B", show_default=True, help="protocol letters in order")
@click.option("--twin", is_flag=True, help="run on simulated devices (dry run)")
@click.option("--speed", default=None,
              help="simulated time factor N, or 'max' (twins only); default 1, or the "
              "recorded speed with --resume")
@click.option("--seed", type=int, default=None, help="randomisation seed (recorded)")
@click.option("--yes", is_flag=True, help="unattended: no prompts; resume after a safety "
              "pause once its cause has cleared")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("sessions"),
              show_default=True, help="output directory")
@click.option("--config", "config_path", type=click.Path(dir_okay=False, path_type=Path),
              default=None, help="rig configuration (TOML)")
@click.option("--resume", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              default=None, help="continue a crashed session file")
@click.option("--trial-seconds", type=float, default=None,
              help="dry runs only: override every trial's duration")
@click.option("--hr-ceiling", type=float, default=180.0, show_default=True,
              help="heart-rate ceiling that pauses the session [bpm]")
@click.option("--answers", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              default=None, help="questionnaire answers (JSON {pre: {item: value}, post: ...});"
              " without it they are asked at the console, simulated in unattended dry runs")
def run(subject: str | None, gait: str, protocols: str, twin: bool, speed: str,
        seed: int | None, yes: bool, out: Path, config_path: Path | None, resume: Path | None,
        trial_seconds: float | None, hr_ceiling: float, answers: Path | None) -> None:
    """Run a protocol session; prints the path of the session file when done."""
    from runtime.engine import EngineError, SessionAbortedError
    from runtime.questionnaires import AnswersError, console_ask, load_answers
    from runtime.session import RunOptions, main_echo, run_session

    if resume is None and not subject:
        raise InputError("--subject is required (or --resume FILE)")
    parsed_speed = parse_speed(speed) if speed is not None else (None if resume else 1.0)
    if parsed_speed not in (None, 1.0) and not twin and resume is None:
        raise InputError("--speed other than 1 needs --twin (real devices run in real time)")
    if not yes and resume is None:
        click.confirm(f"start the session of {subject} ({gait}, protocols {protocols})?",
                      default=True, abort=True)
    if answers is not None:
        try:
            load_answers(answers)  # fail before any device starts
        except AnswersError as exc:
            raise InputError(str(exc)) from None
    options = RunOptions(subject=subject or "S01", gait=gait, protocols=protocols,
                         twin=twin, speed=parsed_speed, seed=seed, yes=yes,
                         out=out, config=config_path, resume=resume, trial_seconds=trial_seconds,
                         heart_rate_ceiling_bpm=hr_ceiling, echo=main_echo, answers=answers,
                         ask=None if yes else console_ask(click.echo, click.prompt))
    try:
        result = run_session(options)
    except SessionAbortedError as exc:
        raise click.ClickException(str(exc)) from exc
    except (EngineError, AnswersError, ValueError) as exc:
        raise InputError(str(exc)) from exc
    except KeyboardInterrupt:
        raise click.ClickException("interrupted: exoskeleton zeroed, file closed") from None
    click.echo(str(result.path))


RUN_GROUPS = (run,)
