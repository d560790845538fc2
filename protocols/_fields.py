"""Typed reads from parsed TOML tables that remember where they are (for error messages).

A :class:`Node` wraps one table with its file name and dotted path; each read checks the type
and the allowed values and raises :class:`~protocols.errors.ProtocolError` naming
``file: path.key: what is wrong``. :meth:`Node.finish` rejects keys nobody read (typos).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from .errors import ProtocolError

MISSING: Any = object()
"""Default meaning "the key is required"."""


def show(value: Any) -> str:
    """A TOML value as it reads in a message: strings quoted, numbers plain."""
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and math.isfinite(value) and value.is_integer():
        return f"{value:g}"
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return "[" + ", ".join(show(v) for v in value) + "]"
    return str(value)


def kind_of(value: Any) -> str:
    """The TOML type name of a value."""
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int):
        return "an integer"
    if isinstance(value, float):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "an array"
    if isinstance(value, dict):
        return "a table"
    return "a date/time"


def interval(low: float | None, high: float | None, low_open: bool, high_open: bool) -> str:
    """Interval text: ``(0, 35]``, ``> 0`` or ``>= 0``."""
    if high is None:
        return f"{'>' if low_open else '>='} {low:g}"
    if low is None:
        return f"{'<' if high_open else '<='} {high:g}"
    return f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"


def in_interval(value: float, low: float | None, high: float | None, low_open: bool,
                high_open: bool) -> bool:
    """Whether ``value`` lies in the interval."""
    if low is not None and (value <= low if low_open else value < low):
        return False
    return not (high is not None and (value >= high if high_open else value > high))


class Node:
    """One TOML table (or JSON object) with its file name and dotted path.

    Every read takes a ``default``; the key is required when it is :data:`MISSING`. A value
    that *is* the default (the key absent, or JSON ``null`` with a ``None`` default) is returned
    unchecked.
    """

    def __init__(self, data: Any, file: str, path: str = "") -> None:
        if not isinstance(data, dict):
            raise ProtocolError(file, path, f"expected a table, got {kind_of(data)}")
        self.data: dict[str, Any] = data
        self.file = file
        self.path = path
        self._read: set[str] = set()

    # ------------------------------------------------------------------ locations and errors
    def where(self, key: str | None = None) -> str:
        """Dotted path of ``key`` in this table (the table itself when None)."""
        if key is None:
            return self.path
        return f"{self.path}.{key}" if self.path else key

    def error(self, key: str | None, message: str) -> ProtocolError:
        """A :class:`ProtocolError` located at ``key``."""
        return ProtocolError(self.file, self.where(key), message)

    def has(self, key: str) -> bool:
        """Whether the key is present (marks it as known)."""
        self._read.add(key)
        return key in self.data

    def _get(self, key: str, default: Any) -> Any:
        self._read.add(key)
        if key in self.data:
            return self.data[key]
        if default is MISSING:
            raise self.error(key, "required key is missing")
        return default

    # ------------------------------------------------------------------ scalars
    def text(self, key: str, default: Any = MISSING, *, choices: Sequence[str] | None = None
             ) -> Any:
        """A non-empty string, optionally one of ``choices``."""
        value = self._get(key, default)
        if value is default:
            return value
        if not isinstance(value, str):
            raise self.error(key, f"expected a string, got {kind_of(value)} {show(value)}")
        if choices is not None and value not in choices:
            raise self.error(key, f"{show(value)} is not one of {', '.join(choices)}")
        if not value.strip():
            raise self.error(key, "must not be empty")
        return value

    def number(self, key: str, default: Any = MISSING, *, low: float | None = None,
               high: float | None = None, low_open: bool = False, high_open: bool = False
               ) -> Any:
        """A finite number (integer or float, not boolean) within the interval, as float."""
        value = self._get(key, default)
        if value is default:
            return value
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.error(key, f"expected a number, got {kind_of(value)} {show(value)}")
        if not math.isfinite(value):
            raise self.error(key, f"{show(value)} is not a finite number")
        if not in_interval(value, low, high, low_open, high_open):
            words = _range_words(low, high, low_open, high_open)
            raise self.error(key, f"{show(value)} is not {words}")
        return float(value)

    def integer(self, key: str, default: Any = MISSING, *, low: int | None = None) -> Any:
        """An integer (not boolean), at least ``low``."""
        value = self._get(key, default)
        if value is default:
            return value
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(key, f"expected an integer, got {kind_of(value)} {show(value)}")
        if low is not None and value < low:
            raise self.error(key, f"{value} is not >= {low}")
        return value

    def boolean(self, key: str, default: Any = MISSING) -> Any:
        """A boolean."""
        value = self._get(key, default)
        if value is default:
            return value
        if not isinstance(value, bool):
            raise self.error(key, f"expected true or false, got {kind_of(value)} {show(value)}")
        return value

    def texts(self, key: str, default: Any = MISSING, *, choices: Sequence[str] | None = None,
              unique: bool = False) -> Any:
        """A non-empty array of non-empty strings (optionally from ``choices``, unique)."""
        value = self._get(key, default)
        if value is default:
            return value
        if not isinstance(value, list):
            raise self.error(key, f"expected an array of strings, got {kind_of(value)} "
                                  f"{show(value)}")
        if not value:
            raise self.error(key, "must not be empty")
        for i, item in enumerate(value):
            where = f"{key}[{i}]"
            if not isinstance(item, str):
                raise self.error(where, f"expected a string, got {kind_of(item)} {show(item)}")
            if not item.strip():
                raise self.error(where, "must not be empty")
            if choices is not None and item not in choices:
                raise self.error(where, f"{show(item)} is not one of {', '.join(choices)}")
            if unique and item in value[:i]:
                raise self.error(where, f"{show(item)} is listed twice")
        return tuple(value)

    def integers(self, key: str, default: Any = MISSING) -> Any:
        """A non-empty array of integers."""
        value = self._get(key, default)
        if value is default:
            return value
        if not isinstance(value, list) or not value:
            raise self.error(key, f"expected a non-empty array of integers, got "
                                  f"{kind_of(value)} {show(value)}")
        for i, item in enumerate(value):
            if isinstance(item, bool) or not isinstance(item, int):
                raise self.error(f"{key}[{i}]", f"expected an integer, got {kind_of(item)} "
                                                f"{show(item)}")
        return tuple(value)

    # ------------------------------------------------------------------ tables
    def table(self, key: str, default: Any = MISSING) -> Any:
        """A sub-table as a :class:`Node` (``default`` when absent and not required)."""
        value = self._get(key, default)
        if value is default:
            return value
        return Node(value, self.file, self.where(key))

    def tables(self, key: str) -> list[Node]:
        """A non-empty array of tables (``[[key]]``), one :class:`Node` per entry."""
        value = self._get(key, MISSING)
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            raise self.error(key, f"expected an array of tables ([[{key}]]), got "
                                  f"{kind_of(value)}")
        if not value:
            raise self.error(key, "must not be empty")
        return [Node(v, self.file, f"{self.where(key)}[{i}]") for i, v in enumerate(value)]

    def finish(self) -> None:
        """Reject keys that were never read: they are typos or unsupported settings."""
        for key in self.data:
            if key not in self._read:
                known = ", ".join(sorted(self._read)) or "none"
                raise self.error(key, f"unknown key (expected one of: {known})")


def _range_words(low: float | None, high: float | None, low_open: bool, high_open: bool) -> str:
    text = interval(low, high, low_open, high_open)
    return text if text[0] in "<>" else f"in {text}"
