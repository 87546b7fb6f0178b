"""Numeric text rows, streamed with bounded memory: the parser under every table and text scan.

:func:`read_rows` parses lines of numbers (CSV tables, ASCII PLY/PCD bodies, XYZ scans) in
blocks of about 1 MiB; a bad line comes back as a :class:`RowProblem` with its 1-based line
of the file, which the caller turns into an :class:`~lfd_deburr.errors.InputError` naming
the place (:func:`lfd_deburr.datasets.tables.location` for tables).
"""

from __future__ import annotations

import io as _io
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from lfd_deburr.errors import InputError

__all__ = [
    "MAX_LINE_CHARS",
    "MAX_COLUMNS",
    "MAX_ROWS",
    "RowProblem",
    "read_rows",
    "open_data_file",
    "read_line",
]

#: Longest data line of a text scan or table (characters).
MAX_LINE_CHARS = 64 * 1024
#: Most values per data line / properties per element.
MAX_COLUMNS = 64
#: Most rows :func:`read_rows` accepts unless told otherwise.
MAX_ROWS = 20_000_000

# Text is parsed in blocks of about this many bytes: numpy speed, bounded memory.
_BLOCK_BYTES = 1 << 20


class RowProblem(Exception):
    """A bad data line met by :func:`read_rows`: ``line`` (1-based line of the file),
    ``column`` (0-based value index, or None for the whole line) and what is wrong."""

    def __init__(self, line: int, column: int | None, message: str):
        self.line, self.column, self.message = line, column, message
        super().__init__(f"line {line}: {message}")


def _split(text: str, delimiter: str | None) -> list[str]:
    return text.split(delimiter) if delimiter is not None else text.split()


def read_rows(
    fh,
    *,
    first_line: int = 1,
    delimiter: str | None = None,
    ncols: int | None = None,
    count: int | None = None,
    max_rows: int = MAX_ROWS,
    blank: str = "error",
    comment: str | None = None,
    max_line: int = MAX_LINE_CHARS,
) -> np.ndarray:
    """Parse numeric text rows from an open binary file, streaming, with bounded memory.

    The file is read in blocks of about 1 MiB cut at line ends; a block with no blank or
    comment line is parsed by numpy in one go, so memory is the rows kept plus one block.

    Parameters
    ----------
    fh : binary file
        Positioned at the first data line (UTF-8 text).
    first_line : int
        Line number (1-based, of the whole file) of that first line, for messages.
    delimiter : str or None
        Value separator; None splits on white space.
    ncols : int, optional
        Values each row must have (default: as many as the first row has).
    count : int, optional
        Rows to read exactly (a declared count); the file ending before raises
        ``RowProblem`` with ``column=-1`` ("holds only M"). Lines after them are not read.
    max_rows : int
        Most rows accepted.
    blank : {"error", "trailing", "skip"}
        A blank line: always an error, an error unless only blank lines follow it, or skipped.
    comment : str, optional
        Lines starting with it (after white space) are skipped.
    max_line : int
        Longest line (characters).

    Returns
    -------
    numpy.ndarray, shape (rows, ncols), float64

    Raises
    ------
    RowProblem
        The first bad line: too long, blank inside the data, a wrong number of values,
        a value that is not a number, too many rows, or fewer rows than ``count``.
    UnicodeDecodeError
        The text is not UTF-8.
    """
    # what the blocks share: columns (None: from the first row), rows, line, first blank
    state: dict[str, Any] = {"ncols": ncols, "rows": 0, "line": first_line - 1, "blank_at": None}
    blocks: list[np.ndarray] = []
    tail = b""
    while count is None or state["rows"] < count:
        data = fh.read(_BLOCK_BYTES)
        if not data:
            if not tail:
                break
            body, tail = tail, b""
        else:
            buf = tail + data
            cut = buf.rfind(b"\n")
            if cut < 0:
                if len(buf) > max_line + 1:
                    raise RowProblem(
                        state["line"] + 1, None, f"is longer than {max_line} characters"
                    )
                tail = buf
                continue
            body, tail = buf[:cut], buf[cut + 1 :]
            if len(tail) > max_line + 1:
                raise RowProblem(
                    state["line"] + body.count(b"\n") + 2,
                    None,
                    f"is longer than {max_line} characters",
                )
        if b"\r" in body:
            body = body.replace(b"\r\n", b"\n").removesuffix(b"\r")
        _rows_block(body, blocks, state, delimiter, count, max_rows, blank, comment, max_line)
    if count is not None and state["rows"] < count:
        raise RowProblem(state["line"] + 1, -1, f"holds only {state['rows']}")
    if not blocks:
        return np.empty((0, state["ncols"] or 0))
    return blocks[0] if len(blocks) == 1 else np.concatenate(blocks)


def _rows_block(
    body: bytes, blocks, state, delimiter, count, max_rows, blank, comment, max_line
) -> None:
    """Parse one block of whole lines (``body``, no final line end) into ``blocks``."""
    first = state["line"] + 1
    ends = np.flatnonzero(np.frombuffer(body, np.uint8) == 10)
    n = ends.size + 1
    if count is not None and state["rows"] + n > count:
        # the declared rows end inside this block: what follows is not ours to read
        n = count - state["rows"]
        body = body[: ends[n - 1]]
        ends = ends[: n - 1]
    lengths = np.diff(ends, prepend=-1, append=len(body)) - 1
    if lengths.size and lengths.max() > max_line:
        i = int(np.argmax(lengths > max_line))
        raise RowProblem(first + i, None, f"is longer than {max_line} characters")
    if state["rows"] + n > max_rows:
        raise RowProblem(first + max_rows - state["rows"], None, f"more than {max_rows} rows")
    text = body.decode("utf-8")
    block = None
    if state["blank_at"] is None:
        # the fast lane: numpy parses the block at once; a blank or comment line (numpy
        # would skip it) or a bad value sends it down the slow lane, which names the line
        try:
            with warnings.catch_warnings():  # an empty block is the slow lane's to name
                warnings.simplefilter("ignore")
                block = np.loadtxt(
                    _io.StringIO(text),
                    delimiter=delimiter,
                    dtype=np.float64,
                    ndmin=2,
                    comments=None,
                )
            if block.shape[0] != n or (
                state["ncols"] is not None and block.shape[1] != state["ncols"]
            ):
                block = None
        except ValueError:
            block = None
    if block is None:
        lines = text.split("\n")
        kept, numbers = [], []
        for line, row in enumerate(lines, start=first):
            if not row.strip():
                if blank == "error":
                    raise RowProblem(line, None, "blank line inside the data")
                if blank == "trailing" and state["blank_at"] is None:
                    state["blank_at"] = line
                continue
            if comment is not None and row.lstrip().startswith(comment):
                continue
            if state["blank_at"] is not None:
                raise RowProblem(state["blank_at"], None, "blank line inside the data")
            kept.append(row)
            numbers.append(line)
        if kept:
            if state["ncols"] is None:
                state["ncols"] = len(_split(kept[0], delimiter))
            block = _parse_slowly(kept, numbers, delimiter, state["ncols"])
    state["line"] += n
    if block is None:
        return
    if state["ncols"] is None:
        state["ncols"] = block.shape[1]
    if block.shape[1] > MAX_COLUMNS:
        raise RowProblem(first, None, f"has {block.shape[1]} values, at most {MAX_COLUMNS}")
    state["rows"] += block.shape[0]
    blocks.append(block)


def _parse_slowly(lines, numbers, delimiter, ncols) -> np.ndarray:
    """Row by row: name the first bad line and value."""
    out = np.empty((len(lines), ncols))
    for i, (text, line) in enumerate(zip(lines, numbers)):
        cells = _split(text, delimiter)
        if len(cells) != ncols:
            raise RowProblem(line, None, f"has {len(cells)} values, expected {ncols}")
        for j, cell in enumerate(cells):
            try:
                out[i, j] = float(cell)
            except ValueError:
                raise RowProblem(line, j, f"not a number: {cell.strip()[:40]!r}") from None
    return out


def open_data_file(path: Path, label: str, offset: int = 0):
    """The file as binary, at ``offset`` (at 0: after a UTF-8 byte-order mark)."""
    try:
        fh = open(path, "rb")
    except OSError as exc:
        raise InputError(label, f"cannot read: {exc}") from None
    fh.seek(offset)
    if offset == 0 and fh.read(3) != b"\xef\xbb\xbf":
        fh.seek(0)
    return fh


def read_line(fh, max_line: int = MAX_LINE_CHARS) -> str | None:
    """The next line as text without its end, or None at the end of the file; a line over
    ``max_line`` characters comes back longer than that (the caller refuses it)."""
    raw = fh.readline(max_line + 2)
    return None if not raw else raw.decode("utf-8").rstrip("\r\n")
