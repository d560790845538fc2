"""Load and validate protocol and questionnaire TOML files (built-in or the user's own).

Built-in definitions are package data, found with :mod:`importlib.resources`:
``protocols/<gait>_<letter>.toml`` (``stance_A``, ``stance_B``, ``kneeling_A``, ``kneeling_B``)
and ``protocols/questionnaires/<phase>.toml`` (``pre``, ``post``).

Every problem raises :class:`ProtocolError` (a ``ValueError``) with a one-line message
``<file>: <table.key>: <what is wrong>``, e.g.
``stance_A.toml: toi[2].elevation: 'XE' is not one of LE, HE`` (array indexes count from 0).
"""

from __future__ import annotations

import hashlib
import tomllib
from functools import cache
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

from .errors import ProtocolError
from .model import GAITS, PROTOCOL_LETTERS, QUESTIONNAIRE_PHASES, Protocol, QuestionnaireSet
from .parse_protocol import parse_protocol
from .parse_questionnaire import parse_questionnaires

__all__ = [
    "ProtocolError",
    "builtin_protocol_names",
    "load_builtin",
    "load_definition",
    "load_file",
    "load_questionnaire_file",
    "load_questionnaires",
]

PACKAGE = "protocols"
QUESTIONNAIRE_DIR = "questionnaires"


def builtin_protocol_names() -> tuple[str, ...]:
    """Ids of the built-in protocols, e.g. ``stance_A``."""
    return tuple(f"{gait}_{letter}" for gait in GAITS for letter in PROTOCOL_LETTERS)


def read_toml(source: Path | Traversable, name: str) -> tuple[dict[str, Any], str]:
    """Parse a TOML file; returns the table and the SHA-256 of its bytes."""
    try:
        raw = source.read_bytes()
    except OSError as exc:
        raise ProtocolError(name, "", f"cannot read the file: {exc.strerror or exc}") from exc
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ProtocolError(name, "", f"not UTF-8 text (byte {exc.start})") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProtocolError(name, "", f"invalid TOML: {exc}") from exc
    return data, hashlib.sha256(raw).hexdigest()


def load_file(path: str | Path) -> Protocol:
    """Load and validate a protocol file (the name in messages is ``path`` as given)."""
    name = str(path)
    data, digest = read_toml(Path(path), name)
    if "questionnaire" in data and "toi" not in data:
        raise ProtocolError(name, "", "this is a questionnaire file, not a protocol")
    return parse_protocol(data, name, sha256=digest)


def load_questionnaire_file(path: str | Path) -> QuestionnaireSet:
    """Load and validate a questionnaire file."""
    name = str(path)
    data, digest = read_toml(Path(path), name)
    if "toi" in data and "questionnaire" not in data:
        raise ProtocolError(name, "", "this is a protocol file, not a questionnaire file")
    return parse_questionnaires(data, name, sha256=digest)


def load_definition(path: str | Path) -> Protocol | QuestionnaireSet:
    """Load either kind of file, told apart by its ``[[toi]]`` or ``[[questionnaire]]`` tables."""
    name = str(path)
    data, digest = read_toml(Path(path), name)
    if "toi" in data:
        return parse_protocol(data, name, sha256=digest)
    if "questionnaire" in data:
        return parse_questionnaires(data, name, sha256=digest)
    raise ProtocolError(name, "", "neither a protocol ([[toi]] tables) nor a questionnaire "
                                  "file ([[questionnaire]] tables)")


@cache
def load_builtin(gait: str, protocol_letter: str) -> Protocol:
    """A built-in protocol, e.g. ``load_builtin("stance", "A")`` (the letter in any case).

    Raises
    ------
    ProtocolError
        For an unknown gait or letter, or when the file does not validate or does not declare
        the gait and letter its name promises.
    """
    letter = protocol_letter.upper()
    if gait not in GAITS:
        raise ProtocolError("", "gait", f"{gait!r} is not one of {', '.join(GAITS)}")
    if letter not in PROTOCOL_LETTERS:
        raise ProtocolError("", "protocol", f"{protocol_letter!r} is not one of "
                                            f"{', '.join(PROTOCOL_LETTERS)}")
    name = f"{gait}_{letter}.toml"
    data, digest = read_toml(resources.files(PACKAGE) / name, name)
    protocol = parse_protocol(data, name, sha256=digest)
    if (protocol.gait, protocol.letter) != (gait, letter):
        raise ProtocolError(name, "gait", f"file declares {protocol.gait} {protocol.letter}, "
                                          f"its name promises {gait} {letter}")
    return protocol


@cache
def load_questionnaires(phase: str) -> QuestionnaireSet:
    """The built-in questionnaires of ``phase`` (``pre`` or ``post``)."""
    if phase not in QUESTIONNAIRE_PHASES:
        raise ProtocolError("", "phase", f"{phase!r} is not one of "
                                         f"{', '.join(QUESTIONNAIRE_PHASES)}")
    name = f"{QUESTIONNAIRE_DIR}/{phase}.toml"
    data, digest = read_toml(resources.files(PACKAGE) / QUESTIONNAIRE_DIR / f"{phase}.toml",
                             name)
    qset = parse_questionnaires(data, name, sha256=digest)
    if qset.phase != phase:
        raise ProtocolError(name, "phase", f"file declares {qset.phase!r}, its name promises "
                                           f"{phase!r}")
    return qset
