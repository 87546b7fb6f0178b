"""The one table reader: CSV (or Parquet) with a header row, numeric columns, located errors.

Every table of the project goes through :func:`read_table`: dataset force logs, demonstration
trajectories and pass logs, scan CSVs (x, y, z) and the calibration inputs. Errors name the
place in the one format of :func:`location` (``"forces.csv:row 12:t"``, see the package
docstring).
"""

from __future__ import annotations

import csv
import importlib.util
import os
from pathlib import Path

import numpy as np

from lfd_deburr.datasets.text import (
    MAX_COLUMNS,
    MAX_LINE_CHARS,
    RowProblem,
    open_data_file,
    read_line,
    read_rows,
)
from lfd_deburr.errors import InputError

__all__ = ["MAX_TABLE_CELLS", "TABLE_SUFFIXES", "Table", "location", "read_table"]

TABLE_SUFFIXES = (".csv", ".parquet")
#: Most values (rows x columns) a table may hold: 40 M float64 are 320 MB.
MAX_TABLE_CELLS = 40_000_000


def location(label: str, row: int | str | None = None, column: str | None = None) -> str:
    """The field of a table error: ``"<file>[:row <R> | :header][:<column>]"``.

    Parameters
    ----------
    label : str
        The file as the caller names it (``"forces.csv"``).
    row : int or str, optional
        The 1-based line of the file (the header is row 1, so it is the line an editor
        shows), or ``"header"``.
    column : str, optional
        The column's name as in the header.

    Examples
    --------
    >>> location("forces.csv", 12, "t"), location("f.csv", "header"), location("f.csv", None, "fn")
    ('forces.csv:row 12:t', 'f.csv:header', 'f.csv:fn')
    """
    parts = [label]
    if isinstance(row, str):
        parts.append(row)
    elif row is not None:
        parts.append(f"row {int(row)}")
    if column is not None:
        parts.append(column)
    return ":".join(parts)


class Table(dict):
    """A read table: column name → float64 array of shape (n_rows,) (a ``dict``).

    Attributes
    ----------
    label : str
        The file's name in errors.
    header : list of str
        Every column name (stripped, lower case), in file order.
    lines : numpy.ndarray of int, shape (n_rows,), or None
        The 1-based file line of each row (None for a streamed table that skipped lines).

    A ``lazy`` table (:func:`read_table`) keeps its cells as text and converts a column when
    :meth:`numbers` asks for it, so a file may hold text columns (names, groups).
    """

    def __init__(self, label: str, header: list[str], lines=None, cells=None, finite=True):
        super().__init__()
        self.label = label
        self.header = header
        self.lines = lines
        self._cells = cells
        self._finite = finite

    @property
    def n_rows(self) -> int:
        """Number of data rows."""
        if self._cells is not None:
            return len(self._cells)
        return next(iter(self.values())).size if self else 0

    def has(self, *names: str) -> bool:
        """Whether every one of ``names`` is a column."""
        return all(name in self.header for name in names)

    def require(self, names, what: str = "") -> None:
        """Raise ``"<file>:header"`` naming the missing columns unless all ``names`` are there."""
        missing = [name for name in names if name not in self.header]
        if missing:
            why = f" ({what})" if what else ""
            raise InputError(
                location(self.label, "header"),
                f"missing column(s) {', '.join(missing)}{why}; the header has "
                f"{', '.join(self.header) or 'nothing'}",
            )

    def row_of(self, index: int) -> int | None:
        """The 1-based file line of data row ``index`` (0-based), if known."""
        return None if self.lines is None else int(self.lines[index])

    def numbers(self, names) -> np.ndarray:
        """Columns ``names`` as a float64 array of shape (n_rows, len(names)).

        Raises
        ------
        InputError
            ``"<file>:row R:<column>"`` for a cell that is not a finite number.
        """
        self.require(names)
        for name in names:
            if name not in self:
                self[name] = self._convert(name)
        if not names:
            return np.empty((self.n_rows, 0))
        return np.column_stack([self[name] for name in names])

    def text(self, name: str) -> list[str]:
        """A column as stripped strings (lazy tables)."""
        self.require([name])
        if self._cells is None:
            return [f"{v:.17g}" for v in self[name]]
        j = self.header.index(name)
        return [row[j].strip() for row in self._cells]

    def _convert(self, name: str) -> np.ndarray:
        j = self.header.index(name)
        out = np.empty(len(self._cells))
        for i, row in enumerate(self._cells):
            cell = row[j].strip()
            try:
                out[i] = float(cell)
            except ValueError:
                raise InputError(
                    location(self.label, self.row_of(i), name), f"not a number: {cell[:40]!r}"
                ) from None
            if self._finite and not np.isfinite(out[i]):
                raise InputError(
                    location(self.label, self.row_of(i), name),
                    f"must be a finite number, got {cell[:40]!r}",
                )
        return out


def read_table(
    path: str | os.PathLike,
    required: tuple[str, ...] = (),
    label: str | None = None,
    increasing: str | None = "t",
    min_rows: int = 2,
    *,
    finite: bool = True,
    delimiter: str = ",",
    header: bool | None = True,
    comment: str | None = None,
    blank: str = "trailing",
    lazy: bool = False,
) -> Table:
    """Read a numeric table with a header row (CSV; Parquet when pyarrow is installed).

    Parameters
    ----------
    path : path-like
        The file.
    required : tuple of str
        Columns that must be present (any order; more columns are allowed).
    label : str, optional
        Name used in errors (default: the file name).
    increasing : str or None
        A column that must increase strictly (time), or None.
    min_rows : int
        Fewest data rows accepted.
    finite : bool
        Refuse NaN/inf values (False: keep them, e.g. a scanner's no-return points).
    delimiter : {",", ";", "auto"}
        Value separator; ``"auto"`` takes ``;`` when the first row has more of them than
        commas. With ``","`` a ``;``- or tab-separated header is refused with a hint.
    header : bool or None
        True: the first row names the columns (a row of numbers there is refused). None:
        optional, a first row of numbers is data and the columns are ``"column 1"``, ...
    comment : str, optional
        Lines starting with it (after white space) are skipped, before the header too.
    blank : {"trailing", "skip", "error"}
        Blank lines: allowed only at the end, skipped anywhere, or refused.
    lazy : bool
        Keep the cells as text (a small file with text columns: calibration inputs); only
        ``required`` is converted now, other columns by :meth:`Table.numbers` (blank lines
        are then skipped unless ``blank="error"``).

    Returns
    -------
    Table
        Column name → float64 array, shape (n_rows,), in the file's units.

    Raises
    ------
    InputError
        ``"<file>:header"`` for missing/duplicate columns, ``"<file>:row R:<column>"`` for
        a non-numeric, NaN/inf or non-increasing value, ``"<file>:row R"`` for a bad line
        (R is the file's line, the header is row 1).
    """
    path = Path(path)
    label = label or path.name
    if not path.is_file():
        raise InputError(label, "missing: no such file")
    if path.suffix.lower() == ".parquet":
        table = _read_parquet(path, label)
    else:
        table = _read_csv(path, label, delimiter, header, comment, blank, lazy, finite)
    table.require(required)
    if table.n_rows < min_rows:
        raise InputError(label, f"needs at least {min_rows} data rows, got {table.n_rows}")
    if lazy and required:
        table.numbers(list(required))
    if finite:
        _check_finite(table)
    if increasing is not None and increasing in table:
        _check_increasing(table, increasing)
    return table


def _data_row(table: Table, index: int, column: str) -> tuple[str, str]:
    """(field, message suffix) of data row ``index``: by file line when known."""
    row = table.row_of(index)
    if row is not None:
        return location(table.label, row, column), ""
    return location(table.label, None, column), f" (data row {index + 1})"


def _check_finite(table: Table) -> None:
    for name, values in table.items():
        bad = ~np.isfinite(values)
        if bad.any():
            i = int(np.argmax(bad))
            field, where = _data_row(table, i, name)
            raise InputError(field, f"must be a finite number, got {values[i]}{where}")


def _check_increasing(table: Table, name: str) -> None:
    values = table[name]
    steps = np.diff(values)
    if (steps <= 0).any():
        i = int(np.argmax(steps <= 0)) + 1
        field, where = _data_row(table, i, name)
        raise InputError(
            field,
            f"must increase strictly; {values[i]:.9g} follows {values[i - 1]:.9g}{where}",
        )


def _check_header(names: list[str], label: str) -> list[str]:
    names = [n.strip().lower() for n in names]
    if any(not n for n in names):
        raise InputError(location(label, "header"), "has an empty column name")
    seen = set()
    for n in names:
        if n in seen:
            raise InputError(location(label, "header"), f"column {n!r} appears twice")
        seen.add(n)
    if len(names) > MAX_COLUMNS:
        raise InputError(
            location(label, "header"), f"has {len(names)} columns, at most {MAX_COLUMNS}"
        )
    return names


def _check_separator(header: str, label: str) -> None:
    """Name a ';'- or tab-separated export (a spreadsheet's "CSV" in many locales)."""
    if "," in header:
        return
    for sep, name in ((";", "';'"), ("\t", "tab")):
        if sep in header:
            raise InputError(
                location(label, "header"),
                f"the file is {name}-separated; lfd-deburr "
                "reads comma-separated CSV with '.' decimals (export as "
                "'CSV, comma-delimited')",
            )


def _first_line(fh, label: str, comment: str | None, blank: str) -> tuple[str, int]:
    """The header line (or first data line) and its 1-based line number."""
    line_no = 0
    while True:
        text = read_line(fh)
        if text is None:
            raise InputError(location(label, "header"), "the file is empty or has no header row")
        line_no += 1
        if len(text) > MAX_LINE_CHARS:
            raise InputError(location(label, "header"), f"longer than {MAX_LINE_CHARS} characters")
        skip = (blank == "skip" and not text.strip()) or (
            comment is not None and text.lstrip().startswith(comment)
        )
        if not skip:
            if not text.strip():
                raise InputError(
                    location(label, "header"), "the file is empty or has no header row"
                )
            return text, line_no


def _numbers(cells: list[str]) -> list[float] | None:
    try:
        return [float(c) for c in cells]
    except ValueError:
        return None


def _header(first: str, label: str, delimiter: str, header: bool | None):
    """(delimiter, column names, first row as numbers or None) from the first line."""
    if delimiter == "auto":
        delimiter = ";" if first.count(";") > first.count(",") else ","
    elif delimiter == "," and header:
        _check_separator(first, label)
    cells = next(csv.reader([first], delimiter=delimiter))
    values = _numbers(cells) if header is None else None
    if values is not None:
        return delimiter, [f"column {j + 1}" for j in range(len(cells))], values
    names = _check_header(cells, label)
    if header and _numbers(names[:1]) is not None:
        raise InputError(
            location(label, "header"),
            "the first row must name the columns (e.g. t,y,fn,ft), got numbers",
        )
    return delimiter, names, None


def _read_csv(path, label, delimiter, header, comment, blank, lazy, finite) -> Table:
    try:
        with open_data_file(path, label) as fh:
            first, line_no = _first_line(fh, label, comment, blank)
            delimiter, names, head = _header(first, label, delimiter, header)
            start = line_no + (head is None)
            if lazy:
                return _read_cells(fh, label, names, start, delimiter, comment, blank, finite)
            try:
                data = read_rows(
                    fh,
                    first_line=start,
                    delimiter=delimiter,
                    ncols=len(names),
                    max_rows=max(1, MAX_TABLE_CELLS // len(names)),
                    blank=blank,
                    comment=comment,
                )
            except RowProblem as exc:
                raise _row_error(exc, label, names, delimiter) from None
    except UnicodeDecodeError:
        raise InputError(label, "not a UTF-8 text CSV file") from None
    except OSError as exc:
        raise InputError(label, f"cannot read: {exc}") from None
    data = data.reshape(-1, len(names))
    if head is not None:
        data = np.concatenate([np.array([head]), data])
        start = line_no
    contiguous = comment is None and blank != "skip"
    lines = np.arange(start, start + data.shape[0]) if contiguous else None
    table = Table(label, names, lines)
    for i, name in enumerate(names):
        table[name] = np.ascontiguousarray(data[:, i])
    return table


def _row_error(exc: RowProblem, label: str, names: list[str], delimiter: str) -> InputError:
    """The InputError of a bad line met by :func:`read_rows`."""
    where = location(label, exc.line)
    if exc.column is not None and exc.column >= 0:
        return InputError(location(label, exc.line, names[exc.column]), exc.message)
    if exc.message.startswith("has "):
        count = exc.message.split(", expected")[0]
        hint = ""
        if delimiter == "," and _value_count(count) > len(names):
            hint = "; decimal commas (0,25) split a number in two: write decimals with '.'"
        return InputError(where, f"{count}, the header has {len(names)} columns{hint}")
    return InputError(where, exc.message)


def _value_count(text: str) -> int:
    """The N of a ``"has N values"`` row problem (0 when it cannot be read)."""
    try:
        return int(text.split()[1])
    except (IndexError, ValueError):
        return 0


def _read_cells(fh, label, names, start, delimiter, comment, blank, finite) -> Table:
    """The rest of the file as text cells (a lazy table), each row with its file line.

    Blank lines are skipped unless ``blank="error"`` (a lazy table is a small, hand-made file).
    """
    rows: list[list[str]] = []
    lines: list[int] = []
    max_rows = max(1, MAX_TABLE_CELLS // len(names))
    line_no = start - 1
    while (text := read_line(fh)) is not None:
        line_no += 1
        if len(text) > MAX_LINE_CHARS:
            raise InputError(location(label, line_no), f"longer than {MAX_LINE_CHARS} characters")
        if not text.strip() and blank == "error":
            raise InputError(location(label, line_no), "blank line inside the data")
        if not text.strip() or (comment is not None and text.lstrip().startswith(comment)):
            continue
        cells = next(csv.reader([text], delimiter=delimiter))
        if len(cells) != len(names):
            raise InputError(
                location(label, line_no),
                f"has {len(cells)} values, the header has {len(names)} columns",
            )
        if len(rows) >= max_rows:
            raise InputError(location(label, line_no), f"more than {max_rows} rows")
        rows.append(cells)
        lines.append(line_no)
    return Table(label, names, np.array(lines, dtype=np.int64), rows, finite)


def _read_parquet(path: Path, label: str) -> Table:
    # Parquet is optional: the project does not depend on pyarrow; CSV is the format.
    if importlib.util.find_spec("pyarrow") is None:
        raise InputError(
            label,
            "Parquet needs the 'pyarrow' package, which is not installed; give the table as CSV",
        )
    import pyarrow.parquet as pq  # pragma: no cover - not installed in this project

    try:  # pragma: no cover
        data = pq.read_table(path)
    except Exception as exc:  # pragma: no cover
        raise InputError(label, f"not a readable Parquet file: {exc}") from None
    names = _check_header(list(data.column_names), label)  # pragma: no cover
    table = Table(label, names, np.arange(2, 2 + data.num_rows))  # pragma: no cover
    try:  # pragma: no cover
        for i, name in enumerate(names):
            table[name] = np.asarray(data.column(i).to_numpy(), dtype=np.float64)
    except (TypeError, ValueError) as exc:  # pragma: no cover
        raise InputError(label, f"has a non-numeric column: {exc}") from None
    return table  # pragma: no cover
