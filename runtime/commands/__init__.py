"""Shared plumbing of the ``exolab`` command groups: errors, parameter types and output.

Error policy: every input problem reaches the user as ONE line on stderr,
``exolab: error: <what, where>``, with exit status 2 and never a traceback.
:class:`ExolabGroup` (the top-level group class) enforces it for click's own usage errors,
:class:`InputError` and the library exceptions in :data:`INPUT_ERRORS` alike; commands raise
:class:`InputError` with a message that names the file, column and line or the parameter.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Sequence
from typing import Any

import click

from replay.jsonready import json_ready

ERROR_PREFIX = "exolab: error: "
INPUT_ERROR_EXIT_CODE = 2
INPUT_ERRORS: tuple[type[Exception], ...] = (ValueError, OSError)
"""Library exceptions reported as input errors (TableError, SignalError, ControllerError and
json.JSONDecodeError are ValueErrors)."""


class InputError(click.ClickException):
    """Bad user input: reported as one ``exolab: error:`` line, exit status 2."""

    exit_code = INPUT_ERROR_EXIT_CODE


def one_line(text: str) -> str:
    """Collapse a message onto one line."""
    return " ".join(part.strip() for part in str(text).splitlines() if part.strip())


def error_message(exc: BaseException) -> str:
    """The one-line text of an exception (click usage errors name the command)."""
    if isinstance(exc, click.UsageError) and exc.ctx is not None:
        hint = f" (see '{exc.ctx.command_path} --help')"
        return one_line(exc.format_message()) + hint
    if isinstance(exc, click.ClickException):
        return one_line(exc.format_message())
    if isinstance(exc, OSError) and exc.strerror:
        where = f"{exc.filename}: " if exc.filename else ""
        return f"{where}{exc.strerror}"
    return one_line(str(exc)) or type(exc).__name__


class ExolabGroup(click.Group):
    """Top-level group whose failures are one ``exolab: error:`` line on stderr."""

    def main(  # type: ignore[override]
        self,
        args: Sequence[str] | None = None,
        prog_name: str | None = None,
        complete_var: str | None = None,
        standalone_mode: bool = True,
        **extra: Any,
    ) -> Any:
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        try:
            result = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except click.exceptions.NoArgsIsHelpError as exc:
            exc.show()
            sys.exit(exc.exit_code)
        except click.Abort:
            click.echo("Aborted!", err=True)
            sys.exit(1)
        except click.ClickException as exc:
            click.echo(ERROR_PREFIX + error_message(exc), err=True)
            sys.exit(exc.exit_code)
        except INPUT_ERRORS as exc:
            click.echo(ERROR_PREFIX + error_message(exc), err=True)
            sys.exit(INPUT_ERROR_EXIT_CODE)
        sys.exit(result if isinstance(result, int) else 0)


class FloatList(click.ParamType):
    """Comma-separated finite numbers, e.g. ``0.2,0.1,0.3`` -> ``(0.2, 0.1, 0.3)``."""

    name = "LIST"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None
                ) -> tuple[float, ...]:
        if isinstance(value, tuple):
            return value
        items = [item.strip() for item in str(value).split(",")]
        try:
            numbers = tuple(float(item) for item in items)
        except ValueError:
            self.fail(f"{value!r} is not a comma-separated list of numbers", param, ctx)
        if not all(math.isfinite(v) for v in numbers):
            self.fail(f"{value!r} has a non-finite number", param, ctx)
        return numbers


FLOAT_LIST = FloatList()
POSITIVE = click.FloatRange(min=0.0, min_open=True)


def echo_json(value: Any) -> None:
    """Print ``value`` as indented JSON (NaN written as null)."""
    click.echo(json.dumps(json_ready(value), indent=2, allow_nan=False))


def aligned_table(
    headers: Sequence[str], rows: Sequence[Sequence[str]], *, label_column: bool = False
) -> str:
    """Plain-text table, columns right-aligned (the first left-aligned with ``label_column``)."""
    widths = [max([len(h), *(len(r[i]) for r in rows)]) for i, h in enumerate(headers)]

    def line(cells: Sequence[str]) -> str:
        return "  ".join(
            c.ljust(w) if label_column and i == 0 else c.rjust(w)
            for i, (c, w) in enumerate(zip(cells, widths, strict=True))
        ).rstrip()

    return "\n".join([line(headers), *(line(r) for r in rows)])


def format_number(value: float | None, digits: int = 4) -> str:
    """Fixed-point text, or ``n/a`` for None/NaN."""
    if value is None or not math.isfinite(value):
        return "n/a"
    return f"{value:.{digits}f}"
