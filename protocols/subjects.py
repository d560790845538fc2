"""Subject ids: pseudonyms only, never names or birth dates.

A subject id must fully match a pattern (default :data:`DEFAULT_ID_PATTERN`, ``S01``-``S999``)
and must not look like a date, whatever the pattern. Lists are written ``S01,S02,S05``, with
ranges ``S01..S12`` (zero padding kept), or read from a file with one pseudonym per line
(blank lines and ``#`` comments ignored).
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from pathlib import Path

from .errors import ProtocolError

DEFAULT_ID_PATTERN = r"^S\d{2,3}$"
"""Default pseudonym pattern: ``S`` and two or three digits (``S01``, ``S112``)."""
MAX_RANGE = 10_000
"""Longest ``A..B`` range accepted (a typo guard)."""

_DATE_LIKE = re.compile(
    r"\d{4}[-/.]\d{1,2}[-/.]\d{1,2}"  # 1990-01-31
    r"|\d{1,2}[-/.]\d{1,2}[-/.]\d{2,4}"  # 31.01.1990, 1/31/90
    r"|(?:19|20)\d{2}(?:0[1-9]|1[0-2])(?:0[1-9]|[12]\d|3[01])"  # 19900131
)
_RANGE = re.compile(r"^(?P<p1>\D*)(?P<a>\d+)\.\.(?P<p2>\D*)(?P<b>\d+)$")


def compile_id_pattern(pattern: str = DEFAULT_ID_PATTERN) -> re.Pattern[str]:
    """Compile a pseudonym pattern; a bad regular expression is a :class:`ProtocolError`."""
    try:
        return re.compile(pattern)
    except re.error as exc:
        raise ProtocolError("", "id pattern", f"{pattern!r} is not a valid regular "
                                              f"expression: {exc}") from exc


def check_subject_id(subject: str, pattern: str = DEFAULT_ID_PATTERN, *, where: str = ""
                     ) -> str:
    """Return ``subject`` when it is a pseudonym, else raise :class:`ProtocolError`.

    Parameters
    ----------
    subject
        The id to check.
    pattern
        Regular expression the whole id must match.
    where
        Location for the message (e.g. ``subjects.txt: line 3``).
    """
    if not isinstance(subject, str):
        raise ProtocolError("", where, f"subject id {subject!r} is not text")
    if _DATE_LIKE.search(subject):
        raise ProtocolError("", where, f"subject id {subject!r} looks like a date: use a "
                                       "pseudonym such as S01 (no names or birth dates)")
    if not compile_id_pattern(pattern).fullmatch(subject):
        raise ProtocolError("", where, f"subject id {subject!r} is not a pseudonym matching "
                                       f"{pattern} (e.g. S01): never use names or birth dates")
    return subject


def check_subjects(subjects: Iterable[str], pattern: str = DEFAULT_ID_PATTERN
                   ) -> tuple[str, ...]:
    """Every id a pseudonym, none twice, at least one."""
    out: list[str] = []
    for subject in subjects:
        check_subject_id(subject, pattern)
        if subject in out:
            raise ProtocolError("", "", f"subject id {subject!r} is listed twice")
        out.append(subject)
    if not out:
        raise ProtocolError("", "", "no subjects given")
    return tuple(out)


def expand_range(token: str) -> list[str]:
    """``S01..S12`` -> ``S01, S02, ..., S12`` (the first bound's zero padding); else ``[token]``."""
    match = _RANGE.match(token)
    if match is None:
        return [token]
    prefix, second_prefix = match["p1"], match["p2"]
    if second_prefix not in ("", prefix):
        raise ProtocolError("", "", f"range {token!r}: both ends need the same prefix")
    first, last = int(match["a"]), int(match["b"])
    if last < first:
        raise ProtocolError("", "", f"range {token!r} runs backwards")
    if last - first >= MAX_RANGE:
        raise ProtocolError("", "", f"range {token!r} has more than {MAX_RANGE} ids")
    width = len(match["a"])
    return [f"{prefix}{k:0{width}d}" for k in range(first, last + 1)]


def parse_subject_list(spec: str, pattern: str = DEFAULT_ID_PATTERN) -> tuple[str, ...]:
    """Comma-separated ids and ranges, e.g. ``S01..S04,S07`` -> checked pseudonyms."""
    ids: list[str] = []
    for token in spec.split(","):
        token = token.strip()
        if token:
            ids.extend(expand_range(token))
    return check_subjects(ids, pattern)


def read_subject_file(path: str | Path, pattern: str = DEFAULT_ID_PATTERN) -> tuple[str, ...]:
    """One pseudonym per line; errors name the file and the line."""
    name = str(path)
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise ProtocolError(name, "", f"cannot read the subject list: {exc}") from exc
    ids: list[str] = []
    for number, line in enumerate(lines, start=1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        try:
            check_subject_id(text, pattern)
        except ProtocolError as exc:
            raise ProtocolError(name, f"line {number}", exc.message) from exc
        if text in ids:
            raise ProtocolError(name, f"line {number}", f"subject id {text!r} is listed twice")
        ids.append(text)
    if not ids:
        raise ProtocolError(name, "", "no subject ids in the file")
    return tuple(ids)
