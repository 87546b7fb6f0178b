"""Pre-processing of scans: region of interest from corner points, outliers, down-sampling.

The region of interest (ROI) follows thesis 6.1.1: four points r1..r4 on the corners of
the machined rectangle, the scanning direction (process y, docs/design.md §3) from r4 to r2, so
r4 and r2 are the two ends of one edge along the feed. The ROI is the oriented box whose
in-plane sides run along and across that direction and which just holds the four corners;
its extent along the surface normal is unbounded unless ``z_margin`` is given.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lfd_deburr._validation import finite_array, positive_float, positive_int
from lfd_deburr.errors import InputError
from lfd_deburr.metrology.io import check_points

_PROCESS_Z = np.array([0.0, 0.0, 1.0])


def unit_vector(vector, field: str) -> np.ndarray:
    """``vector`` (3,) scaled to length 1; raise if it is not a finite non-zero 3-vector."""
    v = finite_array(vector, field, ndim=1)
    if v.shape != (3,):
        raise InputError(field, f"must have 3 components, got {v.shape[0]}")
    norm = float(np.linalg.norm(v))
    if norm < 1e-12:
        raise InputError(field, "must not be the zero vector")
    return v / norm


#: Default tolerances of :func:`corner_frame` (relative; see its parameters).
COINCIDENT_TOLERANCE = 1e-6
COLLINEAR_RATIO = 1e-3
OUTWARD_MIN_COS = 1e-3


@dataclass(frozen=True)
class CornerFrame:
    """The process-frame axes of four corner points r1..r4 (:func:`corner_frame`).

    Attributes
    ----------
    centroid : numpy.ndarray, shape (3,)
        Mean of r1..r4 (mm).
    across, along, normal : numpy.ndarray, shape (3,)
        Right-handed unit axes x, y, z (``across = along × normal``): y the scanning
        direction in the corners' plane, z the plane's normal on the outward side.
    residuals : numpy.ndarray, shape (4,)
        Signed distance of r1..r4 from the least-squares plane along ``normal`` (mm).
    """

    centroid: np.ndarray
    across: np.ndarray
    along: np.ndarray
    normal: np.ndarray
    residuals: np.ndarray


def corner_frame(
    points: np.ndarray,
    outward=(0.0, 0.0, 1.0),
    scan_direction=None,
    *,
    coincident_tolerance: float = COINCIDENT_TOLERANCE,
    collinear_ratio: float = COLLINEAR_RATIO,
    outward_min_cos: float = OUTWARD_MIN_COS,
) -> CornerFrame:
    """The process frame's axes from the four points r1..r4 on a surface (thesis 6.1.1).

    z is the normal of the least-squares plane through the points, signed toward
    ``outward``; y is the scanning direction r4 → r2 (or ``scan_direction``) projected into
    that plane; x = y × z (docs/design.md §3). The one frame-from-corners computation of
    the project: :meth:`RegionOfInterest.from_corners` and ``calibration.frame`` use it.

    Parameters
    ----------
    points : numpy.ndarray, shape (4, 3)
        r1, r2, r3, r4 (mm), finite.
    outward : array_like, shape (3,)
        A direction on the outward side of the surface (toward the scanner).
    scan_direction : array_like, shape (3,), optional
        Overrides r4 → r2 as the scanning direction.
    coincident_tolerance : float
        Two points closer than this fraction of the points' extent (at least 1 mm) are one
        point; a scanning direction within this fraction of its length of the normal is
        refused.
    collinear_ratio : float
        Refuse points whose second principal extent is at most this fraction of the first
        (calibration: 1e-3, a 40 mm line with 0.04 mm of scatter gives no usable normal).
    outward_min_cos : float
        Refuse an ``outward`` direction whose cosine with the normal is below this (it
        lies in the plane and cannot tell the sides apart); 0 never refuses.

    Returns
    -------
    CornerFrame

    Raises
    ------
    InputError
        ``"r<j>"`` for a point that coincides with another, ``"corners"`` for collinear
        points, ``"outward"`` for a direction in the plane, ``"r2"`` (or
        ``"scan_direction"``) for a scanning direction along the normal.
    """
    extent = float(np.max(np.linalg.norm(points - points.mean(axis=0), axis=1)))
    tolerance = coincident_tolerance * max(extent, 1.0)
    for i in range(4):
        for j in range(i + 1, 4):
            if np.linalg.norm(points[i] - points[j]) <= tolerance:
                raise InputError(
                    f"r{j + 1}",
                    f"coincides with r{i + 1} ({points[i].tolist()}); the frame needs four "
                    "distinct points spanning a plane",
                )
    centroid = points.mean(axis=0)
    _, singular, vt = np.linalg.svd(points - centroid)
    if singular[1] <= collinear_ratio * singular[0]:
        raise InputError(
            "corners",
            f"r1..r4 are (nearly) collinear: their width across the line is "
            f"{singular[1] / singular[0]:.2g} of their length (< {collinear_ratio:g}), so they "
            "do not span a plane and the surface normal is undefined; measure points on "
            "different edges of the surface",
        )
    normal = _outward_normal(vt[2], outward, outward_min_cos)
    if scan_direction is None:
        along, field = points[1] - points[3], "r2"  # r4 → r2
    else:
        along, field = unit_vector(scan_direction, "scan_direction"), "scan_direction"
    in_plane = along - (along @ normal) * normal
    if np.linalg.norm(in_plane) <= coincident_tolerance * max(np.linalg.norm(along), 1.0):
        raise InputError(
            field,
            "the scanning direction (r4 -> r2) is along the surface normal; it must run "
            "within the surface",
        )
    along = in_plane / np.linalg.norm(in_plane)
    return CornerFrame(
        centroid=centroid,
        across=np.cross(along, normal),
        along=along,
        normal=normal,
        residuals=(points - centroid) @ normal,
    )


def _outward_normal(normal: np.ndarray, outward, min_cos: float) -> np.ndarray:
    """``normal`` signed so that it points toward ``outward``."""
    hint = finite_array(outward, "outward", ndim=1)
    if hint.shape != (3,) or np.linalg.norm(hint) == 0.0:
        raise InputError("outward", f"must be a non-zero 3-vector, got {hint.tolist()}")
    alignment = float(normal @ (hint / np.linalg.norm(hint)))
    if abs(alignment) < min_cos:
        raise InputError(
            "outward",
            f"lies in the workpiece plane (normal {normal.round(6).tolist()}), so it cannot "
            "tell the outward side",
        )
    return -normal if alignment < 0 else normal


@dataclass(frozen=True)
class RegionOfInterest:
    """An oriented box on the machined surface.

    Attributes
    ----------
    origin : numpy.ndarray, shape (3,)
        Corner of the box with the smallest across/along coordinates (mm).
    across, along, normal : numpy.ndarray, shape (3,)
        Right-handed unit axes: process x, y (scanning direction) and z (outward normal),
        with ``across = along × normal``.
    width, length : float
        Extents across and along (mm).
    z_min, z_max : float
        Extent along the normal relative to ``origin`` (mm); ``-inf``/``inf`` when unbounded.
    """

    origin: np.ndarray
    across: np.ndarray
    along: np.ndarray
    normal: np.ndarray
    width: float
    length: float
    z_min: float = -np.inf
    z_max: float = np.inf

    @classmethod
    def from_corners(
        cls,
        corners,
        scan_direction=None,
        z_margin: float | None = None,
        rectangle_tolerance: float = 0.05,
    ) -> RegionOfInterest:
        """Build the ROI from the corner points r1..r4.

        Parameters
        ----------
        corners : array_like, shape (4, 3) or (4, 2)
            r1, r2, r3, r4 in mm (a missing z is 0). r4 → r2 is an edge along the
            scanning direction (thesis 6.1.1).
        scan_direction : array_like, shape (3,), optional
            Overrides r4 → r2 as the scanning direction; projected into the corners' plane.
        z_margin : float, optional
            Keep only points within ± this distance (mm) of the corners' plane.
        rectangle_tolerance : float
            The corners' convex hull must cover at least ``1 - rectangle_tolerance`` of the
            box's area; otherwise r1..r4 are not a rectangle with edge r4 → r2 along the scan.

        Returns
        -------
        RegionOfInterest
        """
        pts = finite_array(corners, "corners", ndim=2)
        if pts.shape == (4, 2):
            pts = np.column_stack([pts, np.zeros(4)])
        if pts.shape != (4, 3):
            raise InputError("corners", f"needs four points r1..r4 as (4, 3), got {pts.shape}")
        # r1..r4 of a ROI are only refused when they span no area (1e-9), and a tilted
        # surface keeps the side facing process +z up (docs/design.md §3)
        frame = corner_frame(
            pts, _PROCESS_Z, scan_direction, collinear_ratio=1e-9, outward_min_cos=0.0
        )
        centre, across, along, normal = frame.centroid, frame.across, frame.along, frame.normal
        local = (pts - centre) @ np.column_stack([across, along])
        lo, hi = local.min(axis=0), local.max(axis=0)
        box_area = float(np.prod(hi - lo))
        hull_area = _convex_area(local)
        if box_area <= 0 or hull_area < (1.0 - rectangle_tolerance) * box_area:
            raise InputError(
                "corners",
                "r1..r4 do not form a rectangle with the edge r4 -> r2 along the scanning "
                f"direction (corners cover {100 * hull_area / max(box_area, 1e-300):.0f} % of "
                "their box); list them so that r4 and r2 are the ends of one edge along the feed",
            )
        origin = centre + lo[0] * across + lo[1] * along
        if z_margin is None:
            z_min, z_max = -np.inf, np.inf
        else:
            m = positive_float(z_margin, "z_margin")
            z_min, z_max = -m, m
        return cls(
            origin=origin,
            across=across,
            along=along,
            normal=normal,
            width=float(hi[0] - lo[0]),
            length=float(hi[1] - lo[1]),
            z_min=z_min,
            z_max=z_max,
        )

    def to_local(self, points) -> np.ndarray:
        """Coordinates (N, 3) of ``points`` in the box frame: (across, along, normal) in mm."""
        pts = np.asarray(points, dtype=np.float64)
        axes = np.column_stack([self.across, self.along, self.normal])
        # einsum, not ``@``: an (N, 3) x (3, 3) matmul goes through a slow BLAS path.
        return np.einsum("ij,jk->ik", pts, axes) - self.origin @ axes

    def contains(self, points) -> np.ndarray:
        """Boolean mask (N,) of the points inside the box (boundary included)."""
        pts = np.asarray(points, dtype=np.float64)
        inside = np.ones(pts.shape[0], dtype=bool)
        limits = (
            (self.across, 0.0, self.width),
            (self.along, 0.0, self.length),
            (self.normal, self.z_min, self.z_max),
        )
        for axis, lo, hi in limits:
            if np.isinf(lo) and np.isinf(hi):
                continue  # unbounded along the normal: skip a pass over the cloud
            coord = pts @ axis - self.origin @ axis
            inside &= (coord >= lo) & (coord <= hi)
        return inside

    def to_dict(self) -> dict:
        """JSON-ready description (mm); infinite z limits become ``None``."""
        return {
            "origin": self.origin.tolist(),
            "across": self.across.tolist(),
            "along": self.along.tolist(),
            "normal": self.normal.tolist(),
            "width": self.width,
            "length": self.length,
            "z_min": None if np.isinf(self.z_min) else self.z_min,
            "z_max": None if np.isinf(self.z_max) else self.z_max,
        }


def _convex_area(xy: np.ndarray) -> float:
    """Area of the convex hull of a few 2-D points (monotone chain + shoelace)."""
    pts = sorted(map(tuple, xy))

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower, upper = [], []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    hull = np.array(lower[:-1] + upper[:-1])
    if len(hull) < 3:
        return 0.0
    x, y = hull[:, 0], hull[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def crop_to_corners(
    points, corners, scan_direction=None, z_margin: float | None = None
) -> tuple[np.ndarray, RegionOfInterest]:
    """Keep the points inside the ROI spanned by the corners r1..r4.

    Parameters
    ----------
    points : array_like, shape (N, 3)
        Scan in mm.
    corners : array_like, shape (4, 3) or (4, 2)
        r1..r4 in mm (see :meth:`RegionOfInterest.from_corners`).
    scan_direction : array_like, shape (3,), optional
        Overrides r4 → r2.
    z_margin : float, optional
        Half-height (mm) of the box about the corners' plane; unbounded by default.

    Returns
    -------
    cropped : numpy.ndarray, shape (M, 3)
        The points inside, in the input frame and order.
    roi : RegionOfInterest

    Raises
    ------
    InputError
        Bad corners, or no point inside the ROI (e.g. corners in metres, scan in mm).
    """
    pts = check_points(points, "points", check_extent=False)
    roi = RegionOfInterest.from_corners(corners, scan_direction, z_margin)
    inside = roi.contains(pts)
    if not inside.any():
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        raise InputError(
            "corners",
            "no scan point lies inside the region of interest (scan spans "
            f"x {lo[0]:.4g}..{hi[0]:.4g}, y {lo[1]:.4g}..{hi[1]:.4g} mm; ROI is "
            f"{roi.width:.4g} x {roi.length:.4g} mm at {np.round(roi.origin, 4).tolist()}); "
            "check that corners and scan are in the same frame and in mm",
        )
    return pts[inside], roi


def remove_statistical_outliers(points, neighbours: int = 20, std_ratio: float = 2.0) -> np.ndarray:
    """Drop points whose mean distance to their neighbours is unusually large (Open3D).

    Parameters
    ----------
    points : array_like, shape (N, 3)
        Scan in mm.
    neighbours : int
        Neighbours used for each point's mean distance.
    std_ratio : float
        A point is an outlier when its mean distance exceeds the cloud's mean by this many
        standard deviations.

    Returns
    -------
    numpy.ndarray, shape (M, 3)
        The inliers, in input order.
    """
    import open3d as o3d

    pts = check_points(points, "points", check_extent=False)
    neighbours = positive_int(neighbours, "outlier_neighbours", minimum=2)
    std_ratio = positive_float(std_ratio, "outlier_std_ratio")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    _, kept = cloud.remove_statistical_outlier(nb_neighbors=neighbours, std_ratio=std_ratio)
    return pts[np.sort(np.asarray(kept, dtype=np.int64))]


def voxel_down_sample(points, voxel_size: float) -> np.ndarray:
    """Replace the points in each cubic voxel of side ``voxel_size`` (mm) by their centroid.

    Parameters
    ----------
    points : array_like, shape (N, 3)
        Scan in mm.
    voxel_size : float
        Voxel edge in mm.

    Returns
    -------
    numpy.ndarray, shape (M, 3), M <= N
    """
    import open3d as o3d

    pts = check_points(points, "points", check_extent=False)
    size = positive_float(voxel_size, "voxel_size")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    return np.asarray(cloud.voxel_down_sample(size).points, dtype=np.float64)
