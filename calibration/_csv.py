"""Reading the calibration CSV files: a header row, numeric columns, errors naming row and column."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from lfd_deburr.errors import InputError

__all__ = ["CsvTable", "read_csv"]


class CsvTable:
    """Columns of a CSV file by header name, with the file name for error messages.

    Attributes
    ----------
    path : Path
    header : list of str
        Lower-cased, stripped column names.
    rows : list of list of str
        Data rows (comment lines starting with ``#`` and blank lines removed).
    line_numbers : list of int
        1-based line number in the file of each data row.
    """

    def __init__(
        self, path: Path, header: list[str], rows: list[list[str]], line_numbers: list[int]
    ):
        self.path = path
        self.header = header
        self.rows = rows
        self.line_numbers = line_numbers

    def __len__(self) -> int:
        return len(self.rows)

    def has(self, *names: str) -> bool:
        """Whether every one of ``names`` is a column."""
        return all(name in self.header for name in names)

    def require(self, names: list[str], what: str) -> None:
        """Raise naming the missing columns unless all ``names`` are present."""
        missing = [name for name in names if name not in self.header]
        if missing:
            raise InputError(
                f"{self.path.name}: columns",
                f"missing column(s) {', '.join(missing)} ({what}); the header has "
                f"{', '.join(self.header) or 'nothing'}",
            )

    def text(self, name: str) -> list[str]:
        """A column as stripped strings."""
        j = self.header.index(name)
        return [row[j].strip() for row in self.rows]

    def numbers(self, names: list[str]) -> np.ndarray:
        """Columns ``names`` as a float array (len, len(names)); raise naming a bad cell."""
        out = np.empty((len(self.rows), len(names)))
        for k, name in enumerate(names):
            j = self.header.index(name)
            for i, row in enumerate(self.rows):
                cell = row[j].strip()
                where = f"{self.path.name}: line {self.line_numbers[i]}, column {name}"
                try:
                    value = float(cell)
                except ValueError:
                    raise InputError(where, f"must be a number, got {cell!r}") from None
                if not math.isfinite(value):
                    raise InputError(where, f"must be finite, got {cell!r}")
                out[i, k] = value
        return out


def read_csv(path: str | Path) -> CsvTable:
    """Read a CSV file with a header row.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    CsvTable

    Raises
    ------
    InputError
        File missing/unreadable, no header, no data rows, or a row with the wrong number of
        cells (naming the line).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise InputError(str(path), "input file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(str(path), f"cannot read: {exc}") from None
    lines = [
        (number, line)
        for number, line in enumerate(text.splitlines(), start=1)
        if line.strip() and not line.lstrip().startswith("#")
    ]
    if not lines:
        raise InputError(path.name, "is empty: needs a header row and data rows")
    parsed = list(csv.reader([line for _, line in lines]))
    header = [name.strip().lower() for name in parsed[0]]
    duplicates = sorted({name for name in header if header.count(name) > 1})
    if duplicates:
        raise InputError(f"{path.name}: columns", f"repeated column(s) {', '.join(duplicates)}")
    rows, numbers = [], []
    for (number, _), row in zip(lines[1:], parsed[1:]):
        if len(row) != len(header):
            raise InputError(
                f"{path.name}: line {number}",
                f"has {len(row)} cells, the header has {len(header)}",
            )
        rows.append(row)
        numbers.append(number)
    if not rows:
        raise InputError(path.name, "has a header but no data rows")
    return CsvTable(path, header, rows, numbers)
