"""Reference surfaces: the desired surface that form error is measured from (docs/design.md §4.7).

Every reference maps scan points (N, 3) in mm to per-point errors e_i in mm, positive where
material is left above the desired surface (docs/design.md §3: z points out of the material).

- :class:`PlaneReference` — a given plane ``z = a·x + b·y + c`` (``z = z_ref`` by default),
  from a normal and a point, or fitted (least squares or RANSAC) to a region of a scan;
  e_i = z_i − z_ref(x_i, y_i).
- :class:`MeshReference` — a CAD mesh (STL/PLY); e_i is the signed distance to the mesh from
  Open3D's ``RaycastingScene``, optionally after ICP registration of the scan to the mesh.
"""

from __future__ import annotations

import os
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lfd_deburr._validation import finite_array, finite_float, positive_float, positive_int
from lfd_deburr.errors import InputError
from lfd_deburr.metrology.io import check_ply, check_points
from lfd_deburr.metrology.preprocess import RegionOfInterest, unit_vector


class Reference(ABC):
    """Interface of a reference surface."""

    kind = "reference"

    def register(self, points: np.ndarray) -> np.ndarray:
        """Points (N, 3) moved into the reference's frame; unchanged unless overridden."""
        return points

    @abstractmethod
    def residuals(self, points: np.ndarray) -> np.ndarray:
        """Per-point error e (N,) in mm of ``points`` (N, 3) in mm."""

    @abstractmethod
    def to_dict(self) -> dict:
        """JSON-ready description."""


def fit_plane_lstsq(points) -> tuple[float, float, float]:
    """Least-squares plane ``z = a·x + b·y + c`` through ``points`` (N, 3) in mm.

    Solved on coordinates centred at the centroid so a cloud far from the origin keeps its
    precision.

    Returns
    -------
    (a, b, c) : tuple of float
        Slopes dz/dx, dz/dy (mm/mm) and intercept c (mm).
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.shape[0] < 3:
        raise InputError("points", f"a plane needs at least 3 points, got {pts.shape[0]}")
    mean = pts.mean(axis=0)
    d = pts - mean
    # Normal equations of the centred problem: a 2x2 solve, far cheaper than lstsq on N rows.
    sxx, syy, sxy = d[:, 0] @ d[:, 0], d[:, 1] @ d[:, 1], d[:, 0] @ d[:, 1]
    sxz, syz = d[:, 0] @ d[:, 2], d[:, 1] @ d[:, 2]
    det = sxx * syy - sxy * sxy
    if det <= 1e-12 * max(sxx * syy, 1e-300):
        raise InputError("points", "the points are collinear in x/y; no plane z = a·x + b·y + c")
    a = (sxz * syy - syz * sxy) / det
    b = (syz * sxx - sxz * sxy) / det
    c = mean[2] - a * mean[0] - b * mean[1]
    return float(a), float(b), float(c)


def _select_region(points: np.ndarray, region) -> np.ndarray:
    """The points in ``region``: a RegionOfInterest, a bool mask (N,), or (x0, x1, y0, y1) mm."""
    if region is None:
        return points
    if isinstance(region, RegionOfInterest):
        mask = region.contains(points)
    else:
        arr = np.asarray(region)
        if arr.dtype == bool:
            if arr.shape != (points.shape[0],):
                raise InputError("region", f"mask must have shape ({points.shape[0]},)")
            mask = arr
        elif arr.shape == (4,):
            x0, x1, y0, y1 = (finite_float(v, "region") for v in arr)
            if x1 <= x0 or y1 <= y0:
                raise InputError("region", "must be (x_min, x_max, y_min, y_max) with min < max")
            mask = (
                (points[:, 0] >= x0)
                & (points[:, 0] <= x1)
                & (points[:, 1] >= y0)
                & (points[:, 1] <= y1)
            )
        else:
            raise InputError(
                "region", "must be a RegionOfInterest, a boolean mask or (x0, x1, y0, y1)"
            )
    selected = points[mask]
    if selected.shape[0] < 3:
        raise InputError(
            "region", f"holds {selected.shape[0]} scan point(s); a plane fit needs at least 3"
        )
    return selected


@dataclass(frozen=True)
class PlaneReference(Reference):
    """The plane ``z = a·x + b·y + c`` (mm); the default is ``z = 0``.

    Attributes
    ----------
    a, b : float
        Slopes dz/dx and dz/dy (mm/mm).
    c : float
        Height at x = y = 0 (mm).
    source : str
        How the plane was obtained (``"given"``, ``"lsq"``, ``"ransac"``).
    """

    a: float = 0.0
    b: float = 0.0
    c: float = 0.0
    source: str = "given"
    kind = "plane"

    def __post_init__(self):
        for name in ("a", "b", "c"):
            finite_float(getattr(self, name), name)

    @classmethod
    def at_height(cls, z_ref: float = 0.0) -> PlaneReference:
        """The horizontal plane ``z = z_ref`` (mm)."""
        return cls(0.0, 0.0, finite_float(z_ref, "z_ref"))

    @classmethod
    def from_normal(cls, normal, point) -> PlaneReference:
        """The plane through ``point`` (3,) mm with normal ``normal`` (3,).

        The plane must not be vertical (the error is measured along z, docs/design.md §4.7).
        """
        n = unit_vector(normal, "normal")
        p = np.asarray(point, dtype=float)
        if p.shape != (3,) or not np.isfinite(p).all():
            raise InputError("point", "must be a finite 3-vector (mm)")
        if abs(n[2]) < 1e-6:
            raise InputError("normal", "the plane is vertical; form error is measured along z")
        a, b = -n[0] / n[2], -n[1] / n[2]
        return cls(float(a), float(b), float(p[2] - a * p[0] - b * p[1]))

    @classmethod
    def fit(
        cls,
        points,
        method: str = "lsq",
        region=None,
        ransac_threshold: float = 0.02,
        ransac_iterations: int = 1000,
        seed: int = 0,
    ) -> PlaneReference:
        """Fit the plane to the points of a reference region of a scan.

        Parameters
        ----------
        points : array_like, shape (N, 3)
            Scan in mm.
        method : {"lsq", "ransac"}
            Least squares on z, or Open3D's RANSAC ``segment_plane`` (robust to burrs and
            chips) followed by a least-squares refit on its inliers.
        region : RegionOfInterest or bool mask (N,) or (x0, x1, y0, y1), optional
            The reference region (e.g. an unmachined strip); the whole cloud by default.
        ransac_threshold : float
            RANSAC inlier distance (mm).
        ransac_iterations : int
            RANSAC iterations.
        seed : int
            Random seed for RANSAC (results are reproducible).

        Returns
        -------
        PlaneReference
        """
        pts = _select_region(check_points(points, "points", check_extent=False), region)
        if method == "lsq":
            return cls(*fit_plane_lstsq(pts), source="lsq")
        if method != "ransac":
            raise InputError("method", f"must be 'lsq' or 'ransac', got {method!r}")
        import open3d as o3d

        threshold = positive_float(ransac_threshold, "ransac_threshold")
        iterations = positive_int(ransac_iterations, "ransac_iterations")
        o3d.utility.random.seed(int(seed))
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        _, inliers = cloud.segment_plane(threshold, 3, iterations)
        inliers = np.asarray(inliers, dtype=np.int64)
        if inliers.size < 3:
            raise InputError("region", "RANSAC found no plane; raise ransac_threshold")
        return cls(*fit_plane_lstsq(pts[inliers]), source="ransac")

    def height(self, x, y) -> np.ndarray:
        """z_ref(x, y) in mm for arrays ``x``, ``y`` (mm) of equal shape."""
        return self.a * np.asarray(x) + self.b * np.asarray(y) + self.c

    def residuals(self, points) -> np.ndarray:
        """e_i = z_i − z_ref(x_i, y_i) (N,) in mm for ``points`` (N, 3) in mm."""
        pts = np.asarray(points, dtype=np.float64)
        return pts[:, 2] - self.height(pts[:, 0], pts[:, 1])

    def to_dict(self) -> dict:
        return {"type": "plane", "a": self.a, "b": self.b, "c": self.c, "source": self.source}


class MeshReference(Reference):
    """A CAD mesh as reference; e_i is the signed distance (mm) to the nearest triangle.

    The sign comes from the nearest triangle's normal (positive on the side it points to),
    so open surface patches work as well as closed solids; for a closed mesh with outward
    normals it agrees with Open3D's ``compute_signed_distance`` (positive outside the
    material, negative inside).

    Parameters
    ----------
    mesh : str, path-like or open3d.geometry.TriangleMesh
        STL or PLY file, or a mesh, in mm.
    icp : bool
        Register the scan to the mesh with point-to-plane ICP before measuring. ICP also
        removes real tilt and offset errors: use it to correct fixturing, not for Table 7.x.
    icp_max_distance : float
        ICP correspondence distance (mm).
    icp_method : {"point-to-point", "point-to-plane"}
        Point-to-point (default) stays put along a flat face, where point-to-plane ICP is
        unconstrained and may slide the scan off the part; point-to-plane converges faster
        on curved parts.
    flip_normals : bool
        Use when the mesh's triangles face into the material.
    """

    kind = "mesh"

    def __init__(
        self,
        mesh,
        icp: bool = False,
        icp_max_distance: float = 1.0,
        flip_normals: bool = False,
        icp_method: str = "point-to-point",
    ):
        import open3d as o3d

        if isinstance(mesh, (str, os.PathLike)):
            path = Path(mesh)
            if not path.is_file():
                raise InputError(str(path), "no such mesh file")
            if path.suffix.lower() not in (".stl", ".ply", ".obj", ".off"):
                raise InputError(str(path), "mesh must be .stl, .ply, .obj or .off")
            if path.suffix.lower() == ".ply":
                # Open3D's PLY reader aborts the process on a long header line and pads a
                # short body: the header and length are checked first
                check_ply(path, str(path))
            legacy = o3d.io.read_triangle_mesh(str(path))
            self.source = str(path)
        elif isinstance(mesh, o3d.geometry.TriangleMesh):
            legacy = o3d.geometry.TriangleMesh(mesh)
            self.source = "<mesh>"
        else:
            raise InputError("mesh", "must be a file path or an open3d TriangleMesh")
        vertices = np.asarray(legacy.vertices, dtype=np.float64)
        if len(legacy.triangles) == 0 or vertices.shape[0] < 3:
            raise InputError(self.source, "the mesh has no triangles")
        if not np.isfinite(vertices).all():
            raise InputError(self.source, "the mesh has NaN/inf vertices")
        self.icp = bool(icp)
        self.icp_max_distance = positive_float(icp_max_distance, "icp_max_distance")
        self.flip_normals = bool(flip_normals)
        if icp_method not in ("point-to-point", "point-to-plane"):
            raise InputError(
                "icp_method", f"must be 'point-to-point' or 'point-to-plane', got {icp_method!r}"
            )
        self.icp_method = icp_method
        # RaycastingScene works in float32: centre the mesh so µm survive at large coordinates.
        self._centre = vertices.mean(axis=0)
        centred = o3d.geometry.TriangleMesh(legacy)
        centred.translate(-self._centre)
        centred.compute_triangle_normals()
        centred.compute_vertex_normals()  # ICP's point-to-plane target samples need normals
        self._legacy = centred
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(centred))
        self.last_transform = np.eye(4)

    def register(self, points) -> np.ndarray:
        """With ``icp=True``, the points (N, 3) in mm moved onto the mesh by ICP (``icp_method``)."""
        if not self.icp:
            return points
        import open3d as o3d

        pts = np.asarray(points, dtype=np.float64) - self._centre
        n_samples = int(min(max(20 * len(self._legacy.triangles), 20_000), 200_000))
        target = self._legacy.sample_points_uniformly(number_of_points=n_samples)
        target.normals = o3d.utility.Vector3dVector(
            np.asarray(target.normals) * (-1.0 if self.flip_normals else 1.0)
        )
        source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        reg = o3d.pipelines.registration
        estimation = (
            reg.TransformationEstimationPointToPlane()
            if self.icp_method == "point-to-plane"
            else reg.TransformationEstimationPointToPoint()
        )
        result = reg.registration_icp(
            source,
            target,
            self.icp_max_distance,
            np.eye(4),
            estimation,
            reg.ICPConvergenceCriteria(max_iteration=100),
        )
        if result.fitness == 0.0:
            raise InputError(
                "icp_max_distance",
                "ICP found no correspondences; the scan is too far from the mesh",
            )
        T = np.asarray(result.transformation)
        self.last_transform = T
        return pts @ T[:3, :3].T + T[:3, 3] + self._centre

    def residuals(self, points) -> np.ndarray:
        """Signed distance (N,) in mm from each point (N, 3) to the mesh."""
        import open3d as o3d

        local = np.asarray(points, dtype=np.float64) - self._centre
        query = o3d.core.Tensor(local.astype(np.float32))
        hit = self._scene.compute_closest_points(query)
        closest = hit["points"].numpy().astype(np.float64)
        normals = hit["primitive_normals"].numpy().astype(np.float64)
        offset = local - closest
        distance = np.linalg.norm(offset, axis=1)
        side = np.einsum("ij,ij->i", offset, normals)
        sign = np.where(side >= 0.0, 1.0, -1.0)
        if self.flip_normals:
            sign = -sign
        return sign * distance

    def to_dict(self) -> dict:
        return {
            "type": "mesh",
            "path": self.source,
            "icp": self.icp,
            "icp_max_distance": self.icp_max_distance,
            "icp_method": self.icp_method,
            "flip_normals": self.flip_normals,
            "icp_transform": self.last_transform.tolist(),
        }


def _spec_number(spec: dict, key: str, default=None):
    if key not in spec or spec[key] is None:
        return default
    return finite_float(spec[key], f"reference.{key}")


def validate_reference_spec(spec, base_dir=None) -> dict:
    """Check a reference description (as in a dataset manifest, docs/design.md §7) and normalise it.

    Parameters
    ----------
    spec : dict
        ``{"type": "plane", "z": 0.0}`` or ``{"type": "plane", "a", "b", "c"}`` (plane
        z = a·x + b·y + c, mm); ``{"type": "fit", "method": "lsq" | "ransac",
        "region": [x0, x1, y0, y1] (mm, optional), "threshold": mm}``;
        ``{"type": "mesh", "path": "part.stl", "icp": false, "icp_max_distance": 1.0}``.
    base_dir : path-like, optional
        Directory that a relative mesh path is relative to (e.g. the dataset's folder).

    Returns
    -------
    dict
        Normalised spec (planes as a, b, c; absolute mesh path); validating it again
        returns it unchanged.
    """
    if not isinstance(spec, dict) or "type" not in spec:
        raise InputError("reference", "must be an object with a 'type' (plane, fit or mesh)")
    kind = spec["type"]
    if kind == "plane":
        allowed = {"type", "z", "a", "b", "c"}
        if "z" in spec and any(k in spec for k in ("a", "b", "c")):
            raise InputError("reference", "give either z or a, b, c for a plane, not both")
        out = {
            "type": "plane",
            "a": _spec_number(spec, "a", 0.0),
            "b": _spec_number(spec, "b", 0.0),
            "c": _spec_number(spec, "c", _spec_number(spec, "z", 0.0)),
        }
    elif kind == "fit":
        allowed = {"type", "method", "region", "threshold"}
        method = spec.get("method", "lsq")
        if method not in ("lsq", "ransac"):
            raise InputError("reference.method", f"must be 'lsq' or 'ransac', got {method!r}")
        region = spec.get("region")
        if region is not None:
            region = finite_array(region, "reference.region", ndim=1)
            if region.shape != (4,) or region[1] <= region[0] or region[3] <= region[2]:
                raise InputError(
                    "reference.region", "must be [x_min, x_max, y_min, y_max] in mm, min < max"
                )
            region = region.tolist()
        threshold = spec.get("threshold", 0.02)
        out = {
            "type": "fit",
            "method": method,
            "region": region,
            "threshold": positive_float(threshold, "reference.threshold"),
        }
    elif kind == "mesh":
        allowed = {"type", "path", "icp", "icp_max_distance", "icp_method", "flip_normals"}
        path = spec.get("path")
        resolved = Path(str(path)) if path else None
        if resolved is not None and base_dir is not None and not resolved.is_absolute():
            resolved = Path(base_dir) / resolved
        if resolved is None or not resolved.is_file():
            raise InputError("reference.path", f"mesh file not found: {path!r}")
        out = {
            "type": "mesh",
            "path": str(resolved.resolve()),
            "icp": bool(spec.get("icp", False)),
            "icp_max_distance": positive_float(
                spec.get("icp_max_distance", 1.0), "reference.icp_max_distance"
            ),
            "icp_method": str(spec.get("icp_method", "point-to-point")),
            "flip_normals": bool(spec.get("flip_normals", False)),
        }
    else:
        raise InputError("reference.type", f"must be 'plane', 'fit' or 'mesh', got {kind!r}")
    unknown = set(spec) - allowed
    if unknown:
        raise InputError("reference", f"unknown key(s) for type {kind!r}: {sorted(unknown)}")
    return out


def build_reference(spec: dict, points=None, base_dir=None) -> Reference:
    """The :class:`Reference` described by ``spec`` (see :func:`validate_reference_spec`).

    Parameters
    ----------
    spec : dict
        Reference description, validated here.
    points : array_like, shape (N, 3), optional
        The scan (mm); needed by ``{"type": "fit"}``, which fits its plane to it.
    base_dir : path-like, optional
        Directory a relative mesh path is relative to.

    Returns
    -------
    PlaneReference or MeshReference
    """
    spec = validate_reference_spec(spec, base_dir)
    if spec["type"] == "fit" and points is None:
        raise InputError("reference", "a fitted plane needs the scan's points")
    if spec["type"] == "plane":
        return PlaneReference(spec["a"], spec["b"], spec["c"])
    if spec["type"] == "fit":
        return PlaneReference.fit(
            points, spec["method"], region=spec["region"], ransac_threshold=spec["threshold"]
        )
    return MeshReference(
        spec["path"],
        icp=spec["icp"],
        icp_max_distance=spec["icp_max_distance"],
        icp_method=spec["icp_method"],
        flip_normals=spec["flip_normals"],
    )
