"""Workpiece process frame from the four points r1..r4 on the workpiece's edges (6.1.1).

The thesis measures four points r1..r4 on the edges of the rectangular surface; the scanner
moves along r4 → r2 and the scan lines' end points come from r1 and r3. The process frame
(docs/design.md §3) built here:

* **z** (outward normal): the normal of the least-squares plane through r1..r4, signed so
  that it points toward ``outward`` (default +z of the measuring frame: the side the
  scanner looks from, away from the table);
* **y** (feed, scanning direction): r2 − r4 projected into that plane, normalised;
* **x** = y × z, completing a right-handed frame (x × y = z);
* **origin**: on the plane, chosen by ``origin`` (default ``"scan_start"``: y = 0 at r4,
  x = 0 on the line through the four points' centroid parallel to y, z = 0 on the plane,
  so the force log's y measured from the start of the feed matches the scan's).

The transform T (4×4) maps measuring-frame points into the process frame,
``p_process = Rᵀ (p − o)`` with R = [x y z] as columns; it is what the profile stores as
``scanner.to_workpiece``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lfd_deburr._validation import finite_array
from lfd_deburr.errors import InputError
from lfd_deburr.metrology.preprocess import corner_frame

__all__ = [
    "WorkpieceFrame",
    "workpiece_frame",
    "apply_transform",
    "rigid_transform",
    "ORIGIN_RULES",
]

ORIGIN_RULES = ("scan_start", "centroid", "r4")


@dataclass(frozen=True)
class WorkpieceFrame:
    """Result of :func:`workpiece_frame`.

    Attributes
    ----------
    origin : ndarray, shape (3,)
        Process-frame origin in the measuring frame (mm).
    rotation : ndarray, shape (3, 3)
        Columns are the process axes x, y, z in the measuring frame (orthonormal, det +1).
    transform : ndarray, shape (4, 4)
        Measuring frame → process frame: ``[p_process; 1] = transform · [p; 1]`` (mm).
    planarity_residuals : ndarray, shape (4,)
        Signed distance of r1..r4 from the fitted plane along z (mm).
    planarity_rms : float
        RMS of those distances (mm).
    corners_process : ndarray, shape (4, 3)
        r1..r4 in the process frame (mm).
    """

    origin: np.ndarray
    rotation: np.ndarray
    transform: np.ndarray
    planarity_residuals: np.ndarray
    planarity_rms: float
    corners_process: np.ndarray


def rigid_transform(rotation, origin) -> np.ndarray:
    """The 4×4 transform that maps points into a frame with axes ``rotation`` at ``origin``.

    Parameters
    ----------
    rotation : array_like, shape (3, 3)
        The frame's axes as columns, in the measuring frame.
    origin : array_like, shape (3,)
        The frame's origin in the measuring frame (mm).

    Returns
    -------
    ndarray, shape (4, 4)
        ``[[Rᵀ, −Rᵀ o], [0, 0, 0, 1]]``.
    """
    r = np.asarray(rotation, dtype=float)
    o = np.asarray(origin, dtype=float)
    out = np.eye(4)
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ o
    return out


def apply_transform(transform, points) -> np.ndarray:
    """Map points through a 4×4 rigid transform.

    Parameters
    ----------
    transform : array_like, shape (4, 4)
        E.g. ``WorkpieceFrame.transform`` or ``profile.scanner_transform()`` (mm).
    points : array_like, shape (N, 3) or (3,)
        Points (mm).

    Returns
    -------
    ndarray, shape (N, 3) or (3,)
        ``R p + t`` (mm).

    Raises
    ------
    InputError
        Wrong shapes or NaN/inf.
    """
    t = finite_array(transform, "transform")
    if t.shape != (4, 4):
        raise InputError("transform", f"must be 4×4, got {t.shape}")
    p = finite_array(points, "points")
    if p.shape[-1:] != (3,) or p.ndim not in (1, 2):
        raise InputError("points", f"must have shape (N, 3) or (3,), got {p.shape}")
    return p @ t[:3, :3].T + t[:3, 3]


def workpiece_frame(
    corners,
    outward=(0.0, 0.0, 1.0),
    origin: str = "scan_start",  # checked by name below (ORIGIN_RULES)
) -> WorkpieceFrame:
    """The process frame of a workpiece from its four points r1..r4 (thesis 6.1.1).

    Parameters
    ----------
    corners : array_like, shape (4, 3)
        r1, r2, r3, r4 in this order, measuring (scanner/robot) frame (mm).
    outward : array_like, shape (3,)
        A direction on the outward side of the surface (toward the scanner); the normal z
        is signed so that z · outward > 0.
    origin : {"scan_start", "centroid", "r4"}
        ``"scan_start"``: r4's position along y, the centroid's along x, on the plane.
        ``"centroid"``: the four points' centroid, on the plane. ``"r4"``: r4 projected
        onto the plane.

    Returns
    -------
    WorkpieceFrame

    Raises
    ------
    InputError
        Wrong shape, NaN/inf, coincident or collinear points, r2 − r4 along the normal,
        an ``outward`` direction in the plane, or an unknown ``origin`` rule.
    """
    points = finite_array(corners, "corners")
    if points.shape != (4, 3):
        raise InputError(
            "corners", f"must be the 4 points r1..r4 as a (4, 3) array; got shape {points.shape}"
        )
    if origin not in ORIGIN_RULES:
        raise InputError("origin", f"must be one of {', '.join(ORIGIN_RULES)}; got {origin!r}")
    axes = corner_frame(points, outward)  # the default tolerances (see corner_frame)
    centroid, x_axis, y_axis, z_axis = axes.centroid, axes.across, axes.along, axes.normal
    rotation = np.column_stack([x_axis, y_axis, z_axis])

    if origin == "centroid":
        frame_origin = centroid
    elif origin == "r4":
        frame_origin = points[3] - ((points[3] - centroid) @ z_axis) * z_axis
    else:
        frame_origin = centroid + ((points[3] - centroid) @ y_axis) * y_axis

    transform = rigid_transform(rotation, frame_origin)
    corners_process = apply_transform(transform, points)
    residuals = axes.residuals
    return WorkpieceFrame(
        origin=frame_origin,
        rotation=rotation,
        transform=transform,
        planarity_residuals=residuals,
        planarity_rms=float(np.sqrt(np.mean(residuals**2))),
        corners_process=corners_process,
    )
