"""Read delimited text tables with a header row (force-plate exports, sway recordings...).

Format
------
- The first non-blank line is the header; its delimiter decides the file's: a tab if the header
  contains one, else a comma, else runs of whitespace. Column names may contain spaces and
  parentheses (``dominant Fap (N)``) with tab or comma delimiters; surrounding whitespace and
  double quotes are stripped from names and cells.
- Every following non-blank line is a data row with exactly as many fields as the header.
- The requested columns must hold finite numbers; other columns are not parsed.

Every problem raises :class:`TableError` with a one-line message naming the file, the column
and the 1-based line number of the file, e.g.
``data.txt: column 'CPap (m)', line 57: 'abc' is not a number``.

Speed: the whole table is parsed by ``np.loadtxt`` first (a 6000 x 7 file in a few ms); only
when that fails, or a requested column holds NaN/inf, are the rows scanned one by one to
locate the offending cell.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import numpy as np

WHITESPACE = None
"""Delimiter value meaning 'runs of whitespace' (as in ``str.split()``)."""


class TableError(ValueError):
    """A table cannot be read; the message is one line naming file, column and line."""


class Table(Mapping[str, np.ndarray]):
    """Columns of a text table (name -> float64 array) plus where each row came from.

    Attributes
    ----------
    source : str
        The file as named by the caller (used in messages).
    header : tuple of str
        Every column name of the header, in file order (also the unparsed ones).
    line_numbers : ndarray of int
        1-based file line of each data row (blank lines are skipped, so rows and lines need
        not differ by a constant).
    """

    def __init__(
        self,
        source: str,
        header: Sequence[str],
        columns: Mapping[str, np.ndarray],
        line_numbers: np.ndarray,
    ) -> None:
        self.source = source
        self.header = tuple(header)
        self._columns = dict(columns)
        self.line_numbers = np.asarray(line_numbers, dtype=int)

    def __getitem__(self, name: str) -> np.ndarray:
        return self._columns[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._columns)

    def __len__(self) -> int:
        return len(self._columns)

    @property
    def n_rows(self) -> int:
        """Number of data rows."""
        return int(self.line_numbers.size)

    def column(self, name: str) -> np.ndarray:
        """The column ``name``, or :class:`TableError` listing the available columns."""
        if name not in self._columns:
            raise TableError(_missing_column_message(self.source, name, self.header))
        return self._columns[name]

    def line_of(self, row: int) -> int:
        """1-based file line of data row ``row`` (0-based)."""
        return int(self.line_numbers[row])


def read_table(
    path: str | Path,
    columns: Sequence[str] | None = None,
    *,
    optional: Sequence[str] = (),
) -> Table:
    """Read the numeric columns of a delimited text table with a header row.

    Parameters
    ----------
    path : str or Path
        The file; named as given in error messages.
    columns : sequence of str, optional
        Columns that must exist and hold finite numbers; every column when None.
    optional : sequence of str
        Columns read (and checked) only when the header has them.

    Returns
    -------
    Table
        Mapping of the requested (and present optional) column names to float64 arrays.

    Raises
    ------
    TableError
        Unreadable or empty file, no data rows, a row with the wrong number of fields, a
        missing requested column, a non-numeric, empty or non-finite cell.
    """
    source = str(path)
    lines = _read_lines(path, source)
    header_index = _first_non_blank(lines)
    if header_index is None:
        raise TableError(f"{source}: empty file (no header row)")
    delimiter = detect_delimiter(lines[header_index])
    header = _parse_header(lines[header_index], delimiter, source, header_index + 1)
    wanted = _select_columns(header, columns, optional, source)
    line_numbers, rows = _data_rows(lines, header_index + 1)
    if not rows:
        raise TableError(f"{source}: no data rows after the header on line {header_index + 1}")
    values = _fast_parse(rows, delimiter, header, wanted)
    if values is None:
        values = _scan_rows(rows, line_numbers, delimiter, header, wanted, source)
    return Table(source, header, values, np.asarray(line_numbers))


def detect_delimiter(header_line: str) -> str | None:
    """Tab if the header has one, else comma, else :data:`WHITESPACE` (None)."""
    if "\t" in header_line:
        return "\t"
    if "," in header_line:
        return ","
    return WHITESPACE


def split_fields(line: str, delimiter: str | None) -> list[str]:
    """Split one line into stripped fields (surrounding double quotes removed)."""
    parts = line.split() if delimiter is WHITESPACE else line.split(delimiter)
    return [_unquote(part.strip()) for part in parts]


def _unquote(text: str) -> str:
    if len(text) >= 2 and text[0] == text[-1] == '"':
        return text[1:-1].strip()
    return text


def _read_lines(path: str | Path, source: str) -> list[str]:
    """All lines of the file (any newline convention), UTF-8 with a Latin-1 fallback."""
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise TableError(f"{source}: cannot read the file: {exc.strerror or exc}") from exc
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    return text.replace("\r\n", "\n").replace("\r", "\n").split("\n")


def _first_non_blank(lines: Sequence[str]) -> int | None:
    return next((i for i, line in enumerate(lines) if line.strip()), None)


def _parse_header(line: str, delimiter: str | None, source: str, line_no: int) -> list[str]:
    names = split_fields(line, delimiter)
    for position, name in enumerate(names, start=1):
        if not name:
            raise TableError(f"{source}: line {line_no}: header field {position} is empty")
    seen: set[str] = set()
    for name in names:
        if name in seen:
            raise TableError(f"{source}: line {line_no}: column {name!r} appears twice")
        seen.add(name)
    return names


def _missing_column_message(source: str, name: str, header: Sequence[str]) -> str:
    available = ", ".join(repr(h) for h in header)
    return f"{source}: no column {name!r}; available columns: {available}"


def _select_columns(
    header: Sequence[str],
    columns: Sequence[str] | None,
    optional: Sequence[str],
    source: str,
) -> list[str]:
    """Requested columns (all when None) then the optional ones the header has."""
    wanted = list(header) if columns is None else list(dict.fromkeys(columns))
    for name in wanted:
        if name not in header:
            raise TableError(_missing_column_message(source, name, header))
    wanted += [name for name in optional if name in header and name not in wanted]
    return wanted


def _data_rows(lines: Sequence[str], start: int) -> tuple[list[int], list[str]]:
    """1-based line numbers and text of the non-blank lines from index ``start`` on."""
    numbers: list[int] = []
    rows: list[str] = []
    for index in range(start, len(lines)):
        if lines[index].strip():
            numbers.append(index + 1)
            rows.append(lines[index])
    return numbers, rows


def _fast_parse(
    rows: list[str], delimiter: str | None, header: Sequence[str], wanted: Sequence[str]
) -> dict[str, np.ndarray] | None:
    """Whole-table ``np.loadtxt``; None when anything is off (the scan then says what)."""
    try:
        data = np.loadtxt(rows, delimiter=delimiter, comments=None, ndmin=2, dtype=np.float64)
    except ValueError:
        return None
    if data.shape != (len(rows), len(header)):
        return None
    out = {name: np.ascontiguousarray(data[:, header.index(name)]) for name in wanted}
    if not all(np.isfinite(values).all() for values in out.values()):
        return None
    return out


def _scan_rows(
    rows: Sequence[str],
    line_numbers: Sequence[int],
    delimiter: str | None,
    header: Sequence[str],
    wanted: Sequence[str],
    source: str,
) -> dict[str, np.ndarray]:
    """Row-by-row parse that raises :class:`TableError` at the first bad row or cell."""
    positions = [header.index(name) for name in wanted]
    out = np.empty((len(wanted), len(rows)))
    for r, (line, line_no) in enumerate(zip(rows, line_numbers, strict=True)):
        fields = split_fields(line, delimiter)
        if len(fields) != len(header):
            raise TableError(
                f"{source}: line {line_no}: expected {len(header)} fields like the header, "
                f"found {len(fields)}"
            )
        for c, position in enumerate(positions):
            out[c, r] = _parse_cell(fields[position], source, wanted[c], line_no)
    return {name: out[c].copy() for c, name in enumerate(wanted)}


def _parse_cell(cell: str, source: str, column: str, line_no: int) -> float:
    where = f"{source}: column {column!r}, line {line_no}"
    if not cell:
        raise TableError(f"{where}: empty cell is not a number")
    try:
        value = float(cell)
    except ValueError:
        raise TableError(f"{where}: {cell!r} is not a number") from None
    if not math.isfinite(value):
        raise TableError(f"{where}: {cell!r} is not a finite number (NaN or inf)")
    return value
