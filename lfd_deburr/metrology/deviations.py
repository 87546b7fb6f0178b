"""Per-point deviations as a PLY point cloud with a scalar field (CloudCompare-readable).

The file is binary little-endian PLY 1.0 with one ``vertex`` element: ``double x, y, z``
(mm, the scan's own frame), ``float deviation`` (mm, e = z − z_ref, docs/design.md §4.7) and the
same values again as ``float scalar_deviation``. CloudCompare (2.11, also with ``-SILENT``)
loads a ``scalar_<name>`` property as the scalar field ``<name>`` without asking, while a
plain extra property only appears after its import dialog; other readers find ``deviation``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from lfd_deburr.errors import InputError

#: The vertex record of a deviation PLY (little-endian, no padding).
DEVIATION_DTYPE = np.dtype(
    [("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("deviation", "<f4"), ("scalar_deviation", "<f4")]
)


def deviation_ply_bytes(points, deviation, comment: str = "") -> bytes:
    """The PLY file holding ``points`` (N, 3) mm with the scalar field ``deviation`` (N,) mm.

    Parameters
    ----------
    points : array_like, shape (N, 3)
        Coordinates in mm.
    deviation : array_like, shape (N,)
        Signed deviation e in mm (> 0: material above the reference).
    comment : str
        One line for the header (e.g. the scan's name); control characters are removed.

    Returns
    -------
    bytes
    """
    pts = np.asarray(points, dtype=np.float64)
    dev = np.asarray(deviation, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or dev.shape != (pts.shape[0],):
        raise InputError(
            "deviation", f"needs points (N, 3) and deviations (N,), got {pts.shape} and {dev.shape}"
        )
    record = np.empty(pts.shape[0], dtype=DEVIATION_DTYPE)
    record["x"], record["y"], record["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    record["deviation"] = dev
    record["scalar_deviation"] = record["deviation"]
    safe = "".join(c for c in comment if c.isprintable())[:200]
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        "comment lfd-deburr per-point deviation e = z - z_ref, mm\n"
        + (f"comment {safe}\n" if safe else "")
        + f"element vertex {pts.shape[0]}\n"
        "property double x\nproperty double y\nproperty double z\n"
        "property float deviation\nproperty float scalar_deviation\nend_header\n"
    )
    return header.encode("ascii", errors="replace") + record.tobytes()


def write_deviation_ply(path: str | os.PathLike, points, deviation, comment: str = "") -> Path:
    """Write :func:`deviation_ply_bytes` to ``path``; returns the path."""
    p = Path(path)
    p.write_bytes(deviation_ply_bytes(points, deviation, comment))
    return p
