"""Reading laser scans into ``(N, 3)`` float64 arrays of x, y, z in mm (DESIGN §3).

Open3D reads PLY, PCD, XYZ, XYZN and PTS; numpy reads CSV and NPY (never with pickle).
Every failure is an :class:`~lfd_deburr.errors.InputError` naming the file.
"""

from __future__ import annotations

import csv
import io as _io
import os
from pathlib import Path

import numpy as np

from lfd_deburr.errors import InputError

OPEN3D_SUFFIXES = (".ply", ".pcd", ".xyz", ".xyzn", ".xyzrgb", ".pts")
NUMPY_SUFFIXES = (".csv", ".npy")
SUPPORTED_SUFFIXES = OPEN3D_SUFFIXES + NUMPY_SUFFIXES

#: A scan narrower than this (mm, largest in-plane extent) is taken to be in metres.
MIN_PLAUSIBLE_EXTENT_MM = 0.5
#: A scan wider than this (mm) is taken to be in µm or to hold stray points.
MAX_PLAUSIBLE_EXTENT_MM = 10_000.0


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


def check_points(points, field: str = "points", *, check_extent: bool = True) -> np.ndarray:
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
    if not finite.all():
        i = int(np.argmin(finite))
        raise InputError(
            field,
            f"{int((~finite).sum())} point(s) have NaN/inf coordinates (first: point {i} = "
            f"{arr[i].tolist()})",
        )
    if check_extent:
        extent = float(np.ptp(arr[:, :2], axis=0).max()) if arr.shape[0] > 1 else 0.0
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


def _read_with_open3d(path: Path) -> np.ndarray:
    import open3d as o3d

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
            raise InputError(
                str(path), "unreadable or empty: Open3D found no points in the file"
            )
    return pts


def _read_csv(path: Path) -> np.ndarray:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(str(path), f"cannot read the CSV file: {exc}") from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise InputError(str(path), "the CSV file has no points")
    dialect_delim = ";" if lines[0].count(";") > lines[0].count(",") else ","
    first = next(csv.reader([lines[0]], delimiter=dialect_delim))
    columns = [0, 1, 2]
    body = lines
    try:
        [float(v) for v in first]
    except ValueError:
        # A header row: take the columns named x, y, z (any case), else the first three.
        names = [c.strip().lower() for c in first]
        if all(k in names for k in ("x", "y", "z")):
            columns = [names.index(k) for k in ("x", "y", "z")]
        body = lines[1:]
    if not body:
        raise InputError(str(path), "the CSV file has a header but no points")
    try:
        data = np.loadtxt(
            _io.StringIO("\n".join(body)), delimiter=dialect_delim, usecols=columns, ndmin=2
        )
    except (ValueError, IndexError) as exc:
        raise InputError(str(path), f"cannot parse x, y, z columns: {exc}") from None
    return data


def _read_npy(path: Path) -> np.ndarray:
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise InputError(str(path), f"not a readable .npy array: {exc}") from None
    if data.ndim != 2 or data.shape[1] < 3:
        raise InputError(str(path), f"must hold an (N, >=3) array, got shape {data.shape}")
    if not np.issubdtype(data.dtype, np.number):
        raise InputError(str(path), f"must hold numbers, got dtype {data.dtype}")
    return data[:, :3]


def read_scan(path: str | os.PathLike, units: str = "mm") -> np.ndarray:
    """Read a scan file as an ``(N, 3)`` array of x, y, z in mm.

    Parameters
    ----------
    path : str or path-like
        A ``.ply``, ``.pcd``, ``.xyz``, ``.xyzn``, ``.xyzrgb``, ``.pts`` (Open3D), ``.csv``
        (columns ``x, y, z`` by header, else the first three) or ``.npy`` file.
    units : str
        Unit of the coordinates in the file; only ``"mm"`` is accepted.

    Returns
    -------
    numpy.ndarray, shape (N, 3), float64
        Coordinates in mm.

    Raises
    ------
    InputError
        Missing, unreadable or empty file; NaN/inf coordinates; extents that look like
        metres (< 0.5 mm wide) or absurd (> 10 m); a unit other than mm.
    """
    check_units(units)
    p = Path(path)
    if not p.is_file():
        raise InputError(str(p), "no such file")
    suffix = p.suffix.lower()
    if suffix in OPEN3D_SUFFIXES:
        pts = _read_with_open3d(p)
    elif suffix == ".csv":
        pts = _read_csv(p)
    elif suffix == ".npy":
        pts = _read_npy(p)
    else:
        raise InputError(
            str(p), f"unsupported scan format {suffix!r}; use one of {', '.join(SUPPORTED_SUFFIXES)}"
        )
    return check_points(pts, str(p))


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
