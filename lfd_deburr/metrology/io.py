"""Reading laser scans into ``(N, 3)`` float64 arrays of x, y, z in mm (docs/design.md §3).

Every file is untrusted: a scan may come from an upload. So each format is checked before
anything is allocated for it, and read with bounded memory:

- PLY (ASCII, binary little/big endian) and PCD (ASCII, binary) are read by numpy from
  their header's declared layout; a header line over :data:`MAX_HEADER_LINE_CHARS`, a header
  over :data:`MAX_HEADER_BYTES`, or a body shorter than the declared count is refused
  naming the file ("declares 100000 vertices, holds 60000"), never padded. Open3D reads
  only what numpy cannot (list properties before the vertices, compressed PCD), and only
  after the same header checks: its PLY reader aborts the process on a header line over
  1,024 characters and pads a short body with garbage.
- XYZ, XYZN, XYZRGB and PTS are parsed line by line (a line at most
  :data:`~lfd_deburr.datasets.text.MAX_LINE_CHARS`), a bad value named by its line; CSV
  by the project's one table reader (:func:`lfd_deburr.datasets.read_table`, errors
  ``"<file>:row R:<column>"``); NPY by numpy (never with pickle).

Every failure is an :class:`~lfd_deburr.errors.InputError` naming the file.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from lfd_deburr.datasets.tables import read_table
from lfd_deburr.datasets.text import (
    MAX_COLUMNS,
    MAX_LINE_CHARS,
    RowProblem,
    open_data_file,
    read_line,
    read_rows,
)
from lfd_deburr.errors import InputError
from lfd_deburr.metrology import formats

OPEN3D_SUFFIXES = (".ply", ".pcd", ".xyz", ".xyzn", ".xyzrgb", ".pts")
NUMPY_SUFFIXES = (".csv", ".npy")
#: every suffix :func:`read_scan` reads (E57 and LAS/LAZ through optional packages)
SUPPORTED_SUFFIXES = OPEN3D_SUFFIXES + NUMPY_SUFFIXES + formats.SUFFIXES

#: A scan narrower than this (mm, largest in-plane extent) is taken to be in metres.
MIN_PLAUSIBLE_EXTENT_MM = 0.5
#: A scan wider than this (mm) is taken to be in µm or to hold stray points.
MAX_PLAUSIBLE_EXTENT_MM = 10_000.0

#: Longest PLY/PCD header line accepted (characters). Open3D's PLY reader (RPly) aborts
#: the process on a line of 1,024 or more; we stay well below.
MAX_HEADER_LINE_CHARS = 1000
#: Longest word in a PLY header (characters; RPly's buffer holds 256).
MAX_HEADER_WORD_CHARS = 200
#: Largest PLY/PCD header (bytes): real headers are a few hundred bytes.
MAX_HEADER_BYTES = 64 * 1024
#: Most points a scan may hold (declared or read): 20 M points are 480 MB as float64.
MAX_POINTS = 20_000_000

_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


def check_units(units: str, field: str = "units") -> str:
    """Return ``"mm"``; raise for any other unit (the library works in mm only).

    Parameters
    ----------
    units : str
        The unit the caller says the coordinates are in.
    field : str
        Name reported in the error.
    """
    if units != "mm":
        raise InputError(field, f"only 'mm' is supported, got {units!r}; convert the scan to mm")
    return units


def check_points(
    points, field: str = "points", *, check_extent: bool = True, allow_nonfinite: bool = False
) -> np.ndarray:
    """Validate a point cloud and return it as a C-contiguous ``(N, 3)`` float64 array.

    Parameters
    ----------
    points : array_like, shape (N, 3)
        x, y, z in mm.
    field : str
        Name reported in errors (a file name for scans read from disk).
    check_extent : bool
        Refuse clouds whose largest x/y extent is below ``MIN_PLAUSIBLE_EXTENT_MM``
        (metres passed as mm) or above ``MAX_PLAUSIBLE_EXTENT_MM``.
    allow_nonfinite : bool
        Keep points with NaN/inf coordinates (a scanner's no-return points) for the caller
        to drop and count; the extent is then judged on the finite points.

    Returns
    -------
    numpy.ndarray, shape (N, 3)
    """
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(field, "must be an array of numbers with shape (N, 3)") from None
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(field, f"must have shape (N, 3), got {arr.shape}")
    if arr.shape[0] == 0:
        raise InputError(field, "the point cloud has no points")
    finite = np.isfinite(arr).all(axis=1)
    if not finite.all() and allow_nonfinite:
        if not finite.any():
            raise InputError(field, "no point of the cloud has finite coordinates")
    elif not finite.all():
        i = int(np.argmin(finite))
        raise InputError(
            field,
            f"{int((~finite).sum())} point(s) have NaN/inf coordinates (first: point {i} = "
            f"{arr[i].tolist()})",
        )
    if check_extent:
        xy = arr[finite, :2] if allow_nonfinite else arr[:, :2]
        extent = float(np.ptp(xy, axis=0).max()) if xy.shape[0] > 1 else 0.0
        if extent < MIN_PLAUSIBLE_EXTENT_MM:
            raise InputError(
                field,
                f"the cloud spans only {extent:.6g} mm in x/y; it looks like metres, "
                "but coordinates must be in mm (multiply by 1000)",
            )
        if extent > MAX_PLAUSIBLE_EXTENT_MM:
            raise InputError(
                field,
                f"the cloud spans {extent:.6g} mm in x/y (> 10 m); check the units "
                "(mm expected) and remove stray points",
            )
    return np.ascontiguousarray(arr)


def _ascii_body_error(exc: Exception, label: str, declared: str) -> InputError:
    """The error of an ASCII PLY/PCD body that :func:`read_rows` refused: not text, short
    of what the header ``declared`` ("100000 vertices"), or a corrupt line."""
    if isinstance(exc, UnicodeDecodeError):
        return InputError(label, "corrupt data: the body is not ASCII text")
    if exc.column == -1:
        return InputError(label, f"truncated: declares {declared}, {exc.message}")
    return InputError(label, f"corrupt data at line {exc.line}: {exc.message}")


# -- PLY -------------------------------------------------------------------------------------
def _header_lines(path: Path, label: str, magic: bytes | None, end: bytes | None):
    """(lines, header bytes) of a PLY/PCD header, checking line length and header size.

    The header ends after the line ``end`` (PLY's ``end_header``) or, with ``end=None``,
    after the first line starting with ``DATA`` (PCD).
    """
    try:
        with open(path, "rb") as fh:
            head = fh.read(MAX_HEADER_BYTES + 1)
    except OSError as exc:
        raise InputError(label, f"cannot read: {exc}") from None
    if magic is not None and not head.startswith(magic):
        raise InputError(
            label,
            f"not a {magic.strip().decode().upper()} file: it does not "
            f"start with {magic.strip().decode()!r}",
        )
    lines = []
    pos = 0
    while True:
        nl = head.find(b"\n", pos)
        stop = nl if nl >= 0 else len(head)
        if stop - pos > MAX_HEADER_LINE_CHARS:
            length = f"{stop - pos}{'' if nl >= 0 else ' or more'}"
            raise InputError(
                label,
                f"header line {len(lines) + 1} is longer than "
                f"{MAX_HEADER_LINE_CHARS} characters ({length}); refused before "
                "any reader sees it",
            )
        if nl < 0:
            what = "end_header" if end is not None else "DATA line"
            raise InputError(
                label,
                f"no {what} in the first {MAX_HEADER_BYTES} bytes: "
                "the header is missing, cut off or too large",
            )
        try:
            line = head[pos:nl].decode("ascii").rstrip("\r")
        except UnicodeDecodeError:
            raise InputError(label, f"header line {len(lines) + 1} is not ASCII text") from None
        lines.append(line)
        pos = nl + 1
        if (end is not None and line.strip() == end.decode()) or (
            end is None and line.lstrip().upper().startswith("DATA")
        ):
            return lines, pos


def _ply_header(path: Path, label: str):
    """Parse and check a PLY header: (format, elements, header bytes).

    ``elements`` is a list of ``(name, count, properties)``; a property is
    ``(name, dtype)`` or ``(name, (count dtype, item dtype))`` for a list.
    """
    lines, size = _header_lines(path, label, b"ply", b"end_header")
    fmt = None
    elements: list[tuple[str, int, list]] = []
    for i, line in enumerate(lines[1:-1], start=2):
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if any(len(w) > MAX_HEADER_WORD_CHARS for w in words):
            raise InputError(
                label, f"header line {i} has a word longer than {MAX_HEADER_WORD_CHARS} characters"
            )
        key = words[0]
        if key == "format":
            if len(words) != 3 or words[1] not in (
                "ascii",
                "binary_little_endian",
                "binary_big_endian",
            ):
                raise InputError(label, f"header line {i}: unknown format {line.strip()!r}")
            fmt = words[1]
        elif key == "element":
            if len(words) != 3 or not words[2].isdigit() or len(words[2]) > 12:
                raise InputError(
                    label,
                    f"header line {i}: expected 'element NAME COUNT', got {line.strip()[:80]!r}",
                )
            elements.append((words[1], int(words[2]), []))
        elif key == "property":
            if not elements:
                raise InputError(label, f"header line {i}: a property before any element")
            props = elements[-1][2]
            if len(props) >= MAX_COLUMNS:
                raise InputError(label, f"header line {i}: more than {MAX_COLUMNS} properties")
            if (
                len(words) == 5
                and words[1] == "list"
                and words[2] in _PLY_TYPES
                and words[3] in _PLY_TYPES
            ):
                props.append((words[4], (_PLY_TYPES[words[2]], _PLY_TYPES[words[3]])))
            elif len(words) == 3 and words[1] in _PLY_TYPES:
                props.append((words[2], _PLY_TYPES[words[1]]))
            else:
                raise InputError(label, f"header line {i}: bad property {line.strip()[:80]!r}")
        else:
            raise InputError(label, f"header line {i}: unknown keyword {key[:40]!r}")
    if fmt is None:
        raise InputError(label, "the header has no 'format' line")
    return fmt, elements, size


def _element_bytes(props, endian: str) -> tuple[int, int]:
    """(fixed bytes per item, bytes of the list counts): the least an item takes."""
    fixed = lists = 0
    for _, t in props:
        if isinstance(t, tuple):
            lists += np.dtype(t[0]).itemsize
        else:
            fixed += np.dtype(t).itemsize
    return fixed, lists


def _vertex_element(elements, label):
    for k, (name, count, props) in enumerate(elements):
        if name == "vertex":
            names = [p[0] for p in props]
            missing = [c for c in "xyz" if c not in names]
            if missing:
                raise InputError(label, f"the vertex element has no {', '.join(missing)} property")
            if any(isinstance(t, tuple) for n, t in props if n in "xyz"):
                raise InputError(label, "x, y, z must be scalar properties, not lists")
            if count > MAX_POINTS:
                raise InputError(
                    label, f"declares {count} vertices, at most {MAX_POINTS} are accepted"
                )
            return k
    raise InputError(label, "the header declares no 'vertex' element")


def check_ply(path: str | os.PathLike, label: str | None = None) -> dict:
    """Check a PLY file's header and, for binary files, its length, before any reader.

    Parameters
    ----------
    path : path-like
        The ``.ply`` file.
    label : str, optional
        Name used in errors (default: the path as given).

    Returns
    -------
    dict
        ``format``, ``elements`` (name, count, properties), ``header_bytes``,
        ``vertex`` (index of the vertex element).

    Raises
    ------
    InputError
        A header line over :data:`MAX_HEADER_LINE_CHARS` characters, a header over
        :data:`MAX_HEADER_BYTES`, an unknown keyword or type, no vertex element with x, y, z,
        more than :data:`MAX_POINTS` vertices, or (binary) a body shorter than the declared
        elements need: ``"declares 100000 vertices, holds 60000"``.
    """
    p = Path(path)
    label = str(path) if label is None else label
    fmt, elements, size = _ply_header(p, label)
    vertex = _vertex_element(elements, label)
    info = {"format": fmt, "elements": elements, "header_bytes": size, "vertex": vertex}
    if fmt == "ascii":
        return info
    endian = "<" if fmt == "binary_little_endian" else ">"
    body = p.stat().st_size - size
    need = 0  # least bytes the elements before the current one take
    for name, count, props in elements:
        fixed, lists = _element_bytes(props, endian)
        per = fixed + lists
        if per and need + count * per > body:
            holds = max(0, body - need) // per
            plural = "vertices" if name == "vertex" else f"{name} elements"
            raise InputError(
                label,
                f"truncated: declares {count} {plural}, holds "
                f"{'at most ' if lists else ''}{holds} ({body} bytes after "
                f"the header, {'at least ' if lists else ''}{need + count * per} needed)",
            )
        need += count * per
    return info


def _ply_dtype(props, endian: str) -> np.dtype:
    return np.dtype([(f"p{i}", endian + t) for i, (_, t) in enumerate(props)])


def _read_ply(path: Path, label: str) -> np.ndarray:
    info = check_ply(path, label)
    fmt, elements, k = info["format"], info["elements"], info["vertex"]
    _, count, props = elements[k]
    names = [n for n, _ in props]
    cols = [names.index(c) for c in "xyz"]
    before = elements[:k]
    lists_before = any(isinstance(t, tuple) for _, _, ps in before for _, t in ps)
    if any(isinstance(t, tuple) for _, t in props) or (lists_before and fmt != "ascii"):
        # variable-length items inside the vertices, or (binary) before them: numpy cannot
        # find the values; Open3D reads it, now that header and length are checked
        return _read_with_open3d(path, label)
    if fmt == "ascii":
        skip = sum(c for _, c, _ in before)
        try:
            with open_data_file(path, label, info["header_bytes"]) as fh:
                first = _count_header_lines(path, info["header_bytes"]) + 1
                for _ in range(skip):  # items of earlier elements, one line each
                    text = read_line(fh)
                    if text is not None and len(text) > MAX_LINE_CHARS:
                        raise RowProblem(first, None, f"is longer than {MAX_LINE_CHARS} characters")
                    first += 1
                data = read_rows(fh, first_line=first, ncols=len(props), count=count, blank="error")
        except (UnicodeDecodeError, RowProblem) as exc:
            raise _ascii_body_error(exc, label, f"{count} vertices") from None
        return data[:, cols]
    endian = "<" if fmt == "binary_little_endian" else ">"
    offset = info["header_bytes"] + sum(c * _ply_dtype(ps, endian).itemsize for _, c, ps in before)
    dtype = _ply_dtype(props, endian)
    try:
        data = np.fromfile(path, dtype=dtype, count=count, offset=offset)
    except (OSError, ValueError) as exc:
        raise InputError(label, f"cannot read the vertex data: {exc}") from None
    if data.shape[0] != count:  # check_ply saw the length; the file changed since
        raise InputError(label, f"truncated: declares {count} vertices, holds {data.shape[0]}")
    out = np.empty((count, 3))
    for j, c in enumerate(cols):
        out[:, j] = data[f"p{c}"]
    return out


def _count_header_lines(path: Path, size: int) -> int:
    with open(path, "rb") as fh:
        return fh.read(size).count(b"\n")


# -- PCD -------------------------------------------------------------------------------------
_PCD_TYPES = {
    ("F", 4): "f4",
    ("F", 8): "f8",
    ("I", 1): "i1",
    ("I", 2): "i2",
    ("I", 4): "i4",
    ("I", 8): "i8",
    ("U", 1): "u1",
    ("U", 2): "u2",
    ("U", 4): "u4",
    ("U", 8): "u8",
}


def check_pcd(path: str | os.PathLike, label: str | None = None) -> dict:
    """Check a PCD file's header and, for binary data, its length (see :func:`check_ply`).

    Returns
    -------
    dict
        ``fields`` (name, dtype, count), ``points``, ``data`` (ascii, binary,
        binary_compressed), ``header_bytes``, ``header_lines``.
    """
    p = Path(path)
    label = str(path) if label is None else label
    lines, size = _header_lines(p, label, None, None)
    head: dict[str, list[str]] = {}
    for line in lines:
        words = line.split()
        if not words or words[0].startswith("#"):
            continue
        head[words[0].upper()] = words[1:]
    for key in ("FIELDS", "POINTS", "DATA"):
        if key not in head:
            raise InputError(label, f"the PCD header has no {key} line")
    names = head["FIELDS"]
    n = len(names)
    if not 1 <= n <= MAX_COLUMNS:
        raise InputError(label, f"the PCD header declares {n} fields (1..{MAX_COLUMNS})")
    sizes = head.get("SIZE", ["4"] * n)
    types = head.get("TYPE", ["F"] * n)
    counts = head.get("COUNT", ["1"] * n)
    if not (len(sizes) == len(types) == len(counts) == n):
        raise InputError(label, "FIELDS, SIZE, TYPE and COUNT have different lengths")
    fields = []
    for name, s, t, c in zip(names, sizes, types, counts):
        if (
            not (s.isdigit() and c.isdigit())
            or (t.upper(), int(s)) not in _PCD_TYPES
            or not 1 <= int(c) <= MAX_COLUMNS
        ):
            raise InputError(
                label, f"field {name[:40]!r}: unsupported SIZE {s[:8]}, TYPE {t[:8]}, COUNT {c[:8]}"
            )
        fields.append((name, _PCD_TYPES[(t.upper(), int(s))], int(c)))
    missing = [c for c in "xyz" if c not in names]
    if missing:
        raise InputError(label, f"the PCD has no {', '.join(missing)} field")
    if len(head["POINTS"]) != 1 or not head["POINTS"][0].isdigit() or len(head["POINTS"][0]) > 12:
        raise InputError(label, "POINTS must be a count")
    points = int(head["POINTS"][0])
    if points > MAX_POINTS:
        raise InputError(label, f"declares {points} points, at most {MAX_POINTS} are accepted")
    data = (head["DATA"] or [""])[0].lower()
    if data not in ("ascii", "binary", "binary_compressed"):
        raise InputError(label, f"unknown DATA {data[:40]!r}")
    body = p.stat().st_size - size
    record = sum(np.dtype(t).itemsize * c for _, t, c in fields)
    if data == "binary" and points * record > body:
        raise InputError(
            label,
            f"truncated: declares {points} points, holds {body // record} "
            f"({body} bytes after the header, {points * record} needed)",
        )
    if data == "binary_compressed":
        with open(p, "rb") as fh:
            fh.seek(size)
            sizes8 = fh.read(8)
        if len(sizes8) < 8:
            raise InputError(label, "truncated: the compressed data has no size header")
        packed, unpacked = np.frombuffer(sizes8, "<u4")
        if int(unpacked) != points * record or int(packed) > body - 8:
            raise InputError(
                label,
                f"truncated or corrupt: declares {points} points "
                f"({points * record} bytes), the compressed block says "
                f"{int(unpacked)} bytes from {int(packed)} of {body - 8} present",
            )
    return {
        "fields": fields,
        "points": points,
        "data": data,
        "header_bytes": size,
        "header_lines": len(lines),
    }


def _read_pcd(path: Path, label: str) -> np.ndarray:
    info = check_pcd(path, label)
    fields, points = info["fields"], info["points"]
    # value index of x, y, z within a record (a field of COUNT c takes c values)
    starts, at = {}, 0
    for name, _, c in fields:
        starts[name] = at
        at += c
    if info["data"] == "ascii":
        try:
            with open_data_file(path, label, info["header_bytes"]) as fh:
                data = read_rows(
                    fh, first_line=info["header_lines"] + 1, ncols=at, count=points, blank="error"
                )
        except (UnicodeDecodeError, RowProblem) as exc:
            raise _ascii_body_error(exc, label, f"{points} points") from None
        return data[:, [starts[c] for c in "xyz"]]
    if info["data"] == "binary":
        dtype = np.dtype(
            [
                (f"f{i}", "<" + t, (c,)) if c > 1 else (f"f{i}", "<" + t)
                for i, (_, t, c) in enumerate(fields)
            ]
        )
        data = np.fromfile(path, dtype=dtype, count=points, offset=info["header_bytes"])
        if data.shape[0] != points:
            raise InputError(label, f"truncated: declares {points} points, holds {data.shape[0]}")
        names = [n for n, _, _ in fields]
        cols = []
        for c in "xyz":
            col = data[f"f{names.index(c)}"]
            cols.append((col[:, 0] if col.ndim == 2 else col).astype(np.float64))
        return np.column_stack(cols)
    return _read_with_open3d(path, label)  # LZF-compressed: header and sizes checked


# -- the other formats -----------------------------------------------------------------------
def _read_with_open3d(path: Path, label: str | None = None) -> np.ndarray:
    import open3d as o3d

    label = str(path) if label is None else label
    # Open3D reports a failed read as a warning and an empty cloud, not an exception.
    cloud = o3d.io.read_point_cloud(
        str(path), remove_nan_points=False, remove_infinite_points=False
    )
    pts = np.asarray(cloud.points, dtype=np.float64)
    if pts.shape[0] == 0:
        if path.suffix.lower() == ".ply":
            mesh = o3d.io.read_triangle_mesh(str(path))
            pts = np.asarray(mesh.vertices, dtype=np.float64)
        if pts.shape[0] == 0:
            raise InputError(label, "unreadable or empty: Open3D found no points in the file")
    return pts


def _read_xyz_family(path: Path, label: str) -> np.ndarray:
    """XYZ / XYZN / XYZRGB (x y z [...] per line) and PTS (a count line, then x y z [...])."""
    suffix = path.suffix.lower()
    count = None
    first = 1
    try:
        with open_data_file(path, label) as fh:
            if suffix == ".pts":
                head = (read_line(fh) or "").strip()
                first = 2
                if not head.isdigit() or len(head) > 12:
                    raise InputError(
                        label,
                        "corrupt data at line 1: a PTS file starts with "
                        f"its point count, got {head[:40]!r}",
                    )
                count = int(head)
                if count > MAX_POINTS:
                    raise InputError(
                        label, f"declares {count} points, at most {MAX_POINTS} are accepted"
                    )
            # comment and trailing blank lines are allowed, so the count is checked after
            data = read_rows(
                fh, first_line=first, blank="trailing", comment="#", max_rows=MAX_POINTS
            )
            if count is not None:
                if data.shape[0] < count:
                    raise InputError(
                        label, f"truncated: declares {count} points, holds only {data.shape[0]}"
                    )
                data = data[:count]
    except UnicodeDecodeError:
        raise InputError(label, "not a text file (not UTF-8)") from None
    except RowProblem as exc:
        if exc.column == -1:
            raise InputError(label, f"truncated: declares {count} points, {exc.message}") from None
        raise InputError(label, f"corrupt data at line {exc.line}: {exc.message}") from None
    if data.shape[0] == 0:
        raise InputError(label, "unreadable or empty: the file has no points")
    if data.shape[1] < 3:
        raise InputError(label, f"needs at least 3 values (x y z) per line, got {data.shape[1]}")
    return data[:, :3]


def _read_csv(path: Path, label: str) -> np.ndarray:
    """x, y, z of a CSV scan through the one table reader: columns named x, y, z (any case,
    any order), else the first three; the header is optional, ';' or ',' separated, '#'
    comment and blank lines are skipped; NaN/inf are left to :func:`check_points`."""
    table = read_table(
        path,
        label=label,
        increasing=None,
        min_rows=0,
        finite=False,
        delimiter="auto",
        header=None,
        comment="#",
        blank="skip",
    )
    if table.n_rows == 0:
        raise InputError(label, "the CSV file has a header but no points")
    columns = ["x", "y", "z"] if table.has("x", "y", "z") else table.header[:3]
    if len(columns) < 3:
        raise InputError(
            label, f"needs at least 3 values (x, y, z) per row, got {len(table.header)}"
        )
    return table.numbers(columns)


def _read_npy(path: Path, label: str | None = None) -> np.ndarray:
    label = str(path) if label is None else label
    try:
        data = np.load(path, allow_pickle=False, mmap_mode="r")
    except (OSError, ValueError) as exc:
        raise InputError(label, f"not a readable .npy array: {exc}") from None
    if data.ndim != 2 or data.shape[1] < 3:
        raise InputError(label, f"must hold an (N, >=3) array, got shape {data.shape}")
    if not np.issubdtype(data.dtype, np.number):
        raise InputError(label, f"must hold numbers, got dtype {data.dtype}")
    if data.shape[0] > MAX_POINTS:
        raise InputError(label, f"holds {data.shape[0]} points, at most {MAX_POINTS} are accepted")
    return np.array(data[:, :3])


def _precheck_enabled() -> bool:
    # Only for the tests of the service's reader sandbox, which must see a real crash of
    # Open3D's own reader: never set it in production.
    return os.environ.get("LFD_UNSAFE_OPEN3D_PLY") != "1"


def read_scan(
    path: str | os.PathLike, units: str = "mm", *, allow_nonfinite: bool = False
) -> np.ndarray:
    """Read a scan file as an ``(N, 3)`` array of x, y, z in mm.

    Parameters
    ----------
    path : str or path-like
        A ``.ply`` or ``.pcd`` (ASCII or binary), ``.xyz``, ``.xyzn``, ``.xyzrgb`` (x y z
        first on each line), ``.pts`` (a count line, then points), ``.csv`` (columns
        ``x, y, z`` by header, else the first three) or ``.npy`` file; ``.e57``,
        ``.las``, ``.laz`` with the optional readers (:mod:`lfd_deburr.metrology.formats`).
    units : str
        Unit of the coordinates in the file; only ``"mm"`` is accepted.
    allow_nonfinite : bool
        Hand back NaN/inf points instead of refusing the file (the report pipeline drops
        and counts them after the ROI crop).

    Returns
    -------
    numpy.ndarray, shape (N, 3), float64
        Coordinates in mm.

    Raises
    ------
    InputError
        Missing, unreadable, truncated ("declares N vertices, holds M"), corrupt ("corrupt
        data at line L") or empty file; a header line or data line over the limits; more
        than :data:`MAX_POINTS` points; NaN/inf coordinates; extents that look like metres
        (< 0.5 mm wide) or absurd (> 10 m); a unit other than mm.
    """
    check_units(units)
    p = Path(path)
    label = str(path)
    if not p.is_file():
        raise InputError(label, "no such file")
    suffix = p.suffix.lower()
    if suffix == ".ply":
        pts = _read_ply(p, label) if _precheck_enabled() else _read_with_open3d(p, label)
    elif suffix == ".pcd":
        pts = _read_pcd(p, label)
    elif suffix in (".xyz", ".xyzn", ".xyzrgb", ".pts"):
        pts = _read_xyz_family(p, label)
    elif suffix == ".csv":
        pts = _read_csv(p, label)
    elif suffix == ".npy":
        pts = _read_npy(p, label)
    elif suffix in formats.SUFFIXES:
        pts = formats.read_points(p)
    else:
        raise InputError(
            label, f"unsupported scan format {suffix!r}; use one of {', '.join(SUPPORTED_SUFFIXES)}"
        )
    return check_points(pts, label, allow_nonfinite=allow_nonfinite)


def write_scan(path: str | os.PathLike, points) -> Path:
    """Write ``points`` (N, 3) in mm to ``path`` (format from the suffix, as in :func:`read_scan`).

    Parameters
    ----------
    path : str or path-like
        Destination; ``.csv`` and ``.npy`` are written by numpy, the rest by Open3D.
    points : array_like, shape (N, 3)
        x, y, z in mm.
    """
    pts = check_points(points, "points", check_extent=False)
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".csv":
        np.savetxt(p, pts, delimiter=",", header="x,y,z", comments="", fmt="%.9g")
    elif suffix == ".npy":
        np.save(p, pts, allow_pickle=False)
    elif suffix in OPEN3D_SUFFIXES:
        import open3d as o3d

        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        if not o3d.io.write_point_cloud(str(p), cloud):
            raise InputError(str(p), "Open3D could not write the file")
    else:
        raise InputError(str(p), f"unsupported scan format {suffix!r}")
    return p
