"""One scan through the whole pipeline: read, reference, ROI, clean-up, form error.

:func:`analyse_scan` is what each worker of a batch report runs. Its settings come as an
:class:`AnalysisConfig` (plain data, so it crosses process boundaries and JSON alike) and
its result is a small :class:`ScanSummary` (metrics, profiles, a coarse residual height
map and a histogram) rather than the full cloud.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from lfd_deburr._validation import finite_array, finite_float, positive_float, positive_int
from lfd_deburr.errors import InputError
from lfd_deburr.metrology import (
    RegionOfInterest,
    build_reference,
    check_units,
    form_error,
    read_scan,
    remove_statistical_outliers,
    validate_reference_spec,
    voxel_down_sample,
)

#: Cells of the residual height map along its longer side.
HEIGHT_MAP_CELLS = 240
#: Bins of the per-scan error histogram.
HISTOGRAM_BINS = 80


@dataclass(frozen=True)
class AnalysisConfig:
    """Settings of the per-scan pipeline (mm, deg).

    Attributes
    ----------
    reference : dict
        See :func:`validate_reference_spec`; the plane z = 0 by default.
    corners : list of 4 [x, y, z], optional
        ROI corners r1..r4 (thesis 6.1.1); the whole scan when omitted.
    scan_direction : [x, y, z], optional
        Scanning direction; r4 → r2 with corners, else +y.
    z_margin : float, optional
        Half-height (mm) of the ROI box about the corners' plane.
    outlier_neighbours, outlier_std_ratio : int, float, optional
        Statistical outlier removal (off when ``outlier_neighbours`` is None).
    voxel_size : float, optional
        Voxel down-sampling edge (mm); off when None.
    bin_width, bin_origin : float
        y bins of δ(y), θ(y) (mm).
    line_width : float, optional
        Width of the y bins used as lines for the angular error; scanner lines by default.
    desired_angle : float
        Desired surface angle (deg).
    minimum_zone : bool
        Compute the minimum-zone flatness.
    units : str
        Units of the scan files; only ``"mm"``.
    """

    reference: dict = field(default_factory=lambda: {"type": "plane", "z": 0.0})
    corners: list | None = None
    scan_direction: list | None = None
    z_margin: float | None = None
    outlier_neighbours: int | None = None
    outlier_std_ratio: float = 2.0
    voxel_size: float | None = None
    bin_width: float = 0.5
    bin_origin: float = 0.0
    line_width: float | None = None
    desired_angle: float = 0.0
    minimum_zone: bool = True
    units: str = "mm"

    def validated(self) -> "AnalysisConfig":
        """A copy with every field checked and normalised; raises :class:`InputError`."""
        corners = None
        if self.corners is not None:
            RegionOfInterest.from_corners(self.corners, self.scan_direction, self.z_margin)
            corners = finite_array(self.corners, "corners", ndim=2).tolist()
        direction = None
        if self.scan_direction is not None:
            d = finite_array(self.scan_direction, "scan_direction", ndim=1)
            if d.shape != (3,) or not np.linalg.norm(d) > 0:
                raise InputError("scan_direction", "must be a non-zero 3-vector")
            direction = d.tolist()
        return AnalysisConfig(
            reference=validate_reference_spec(self.reference),
            corners=corners,
            scan_direction=direction,
            z_margin=None if self.z_margin is None else positive_float(self.z_margin, "z_margin"),
            outlier_neighbours=None
            if self.outlier_neighbours is None
            else positive_int(self.outlier_neighbours, "outlier_neighbours", minimum=2),
            outlier_std_ratio=positive_float(self.outlier_std_ratio, "outlier_std_ratio"),
            voxel_size=None if self.voxel_size is None else positive_float(self.voxel_size, "voxel_size"),
            bin_width=positive_float(self.bin_width, "bin_width"),
            bin_origin=finite_float(self.bin_origin, "bin_origin"),
            line_width=None if self.line_width is None else positive_float(self.line_width, "line_width"),
            desired_angle=finite_float(self.desired_angle, "desired_angle"),
            minimum_zone=bool(self.minimum_zone),
            units=check_units(self.units),
        )

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class ScanSummary:
    """What a report keeps of one analysed scan (small; crosses process boundaries).

    Attributes
    ----------
    label, path, sha256 : str
        Process label, scan file and its SHA-256.
    n_points_read, n_points_used : int
        Points in the file and after ROI / outlier removal / down-sampling.
    metrics : dict
        :meth:`FormError.to_dict` (mm, deg), profile included.
    reference : dict
        The reference actually used (fitted coefficients for ``fit``).
    roi : dict or None
        The ROI box.
    height_map : numpy.ndarray, shape (ny, nx)
        Mean e per cell (mm), NaN where empty; rows along x, columns along y.
    height_map_extent : tuple of 4 float
        (y_min, y_max, x_min, x_max) of the map in mm.
    histogram_counts : numpy.ndarray, shape (HISTOGRAM_BINS,)
    histogram_edges : numpy.ndarray, shape (HISTOGRAM_BINS + 1,)
        Error histogram (mm) between the 0.05th and 99.95th percentiles.
    """

    label: str
    path: str
    sha256: str
    n_points_read: int
    n_points_used: int
    metrics: dict
    reference: dict
    roi: dict | None
    height_map: np.ndarray
    height_map_extent: tuple
    histogram_counts: np.ndarray
    histogram_edges: np.ndarray

    def to_dict(self) -> dict:
        """JSON-ready record (the height map and histogram are left to the plots)."""
        return {
            "label": self.label,
            "path": self.path,
            "sha256": self.sha256,
            "n_points_read": self.n_points_read,
            "n_points_used": self.n_points_used,
            "reference": self.reference,
            "roi": self.roi,
            "metrics": self.metrics,
        }


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def residual_height_map(x, y, e, cells: int = HEIGHT_MAP_CELLS, max_empty: float = 0.05):
    """Mean error per (x, y) cell: a coarse image of the residual surface.

    The grid is coarsened (halving the cell count) until at most ``max_empty`` of the cells
    inside the scan are empty, so the scanner's line spacing does not show as stripes.

    Parameters
    ----------
    x, y, e : numpy.ndarray, shape (N,)
        Across, along (mm) and error (mm).
    cells : int
        Most cells along the longer side; the shorter side gets square cells (at least 2).
    max_empty : float
        Largest tolerated fraction of empty cells.

    Returns
    -------
    grid : numpy.ndarray, shape (nx, ny)
        Mean e per cell (mm), NaN where no point fell.
    extent : tuple
        (y_min, y_max, x_min, x_max) in mm.
    """
    x0, x1, y0, y1 = float(x.min()), float(x.max()), float(y.min()), float(y.max())
    wx, wy = max(x1 - x0, 1e-9), max(y1 - y0, 1e-9)
    while True:
        cell = max(wx, wy) / cells
        nx = int(min(cells, max(2, math.ceil(wx / cell))))
        ny = int(min(cells, max(2, math.ceil(wy / cell))))
        ix = np.minimum(((x - x0) / wx * nx).astype(np.int64), nx - 1)
        iy = np.minimum(((y - y0) / wy * ny).astype(np.int64), ny - 1)
        flat = ix * ny + iy
        count = np.bincount(flat, minlength=nx * ny)
        if (count == 0).mean() <= max_empty or cells <= 8:
            break
        cells //= 2
    total = np.bincount(flat, e, minlength=nx * ny)
    with np.errstate(invalid="ignore", divide="ignore"):
        grid = np.where(count > 0, total / count, np.nan).reshape(nx, ny)
    return grid, (y0, y1, x0, x1)


def analyse_scan(path, label: str, config: AnalysisConfig) -> ScanSummary:
    """Run one scan file through the pipeline.

    Parameters
    ----------
    path : str or path-like
        Scan file (see :func:`lfd_deburr.metrology.read_scan`), x, y, z in mm.
    label : str
        Process label (a column of the comparison table).
    config : AnalysisConfig
        Already :meth:`~AnalysisConfig.validated`.

    Returns
    -------
    ScanSummary

    Raises
    ------
    InputError
        Unreadable file, implausible units, no point in the ROI, too few points, ...
    """
    p = Path(path)
    points = read_scan(p, units=config.units)
    n_read = int(points.shape[0])
    reference = build_reference(config.reference, points)
    roi = None
    scan_direction = config.scan_direction or [0.0, 1.0, 0.0]
    if config.corners is not None:
        roi = RegionOfInterest.from_corners(config.corners, config.scan_direction, config.z_margin)
        inside = roi.contains(points)
        if not inside.any():
            raise InputError(
                str(p),
                "no scan point lies inside the ROI given by the corners; check that corners "
                "and scan are in the same frame and both in mm",
            )
        points = points[inside]
        scan_direction = roi.along.tolist()
    if config.outlier_neighbours is not None:
        points = remove_statistical_outliers(
            points, config.outlier_neighbours, config.outlier_std_ratio
        )
    if config.voxel_size is not None:
        points = voxel_down_sample(points, config.voxel_size)
    try:
        fe = form_error(
            points,
            reference,
            scan_direction=scan_direction,
            bin_width=config.bin_width,
            bin_origin=config.bin_origin,
            line_width=config.line_width,
            desired_angle=config.desired_angle,
            minimum_zone=config.minimum_zone,
        )
    except InputError as exc:
        raise InputError(str(p), f"{exc.field}: {exc.message}") from None
    grid, extent = residual_height_map(fe.x, fe.y, fe.e)
    lo, hi = np.percentile(fe.e, [0.05, 99.95])
    if hi <= lo:
        lo, hi = lo - 1e-3, hi + 1e-3
    counts, edges = np.histogram(np.clip(fe.e, lo, hi), bins=HISTOGRAM_BINS, range=(lo, hi))
    return ScanSummary(
        label=label,
        path=str(p),
        sha256=_sha256(p),
        n_points_read=n_read,
        n_points_used=fe.n_points,
        metrics=fe.to_dict(),
        reference=reference.to_dict(),
        roi=None if roi is None else roi.to_dict(),
        height_map=grid,
        height_map_extent=extent,
        histogram_counts=counts,
        histogram_edges=edges,
    )


def analyse_scan_safely(path: str, label: str, config: AnalysisConfig):
    """:func:`analyse_scan` for a worker process: an InputError comes back as data.

    ``InputError`` takes two constructor arguments, so it does not survive the trip back
    from a worker process as an exception; the pair (field, message) does.

    Returns
    -------
    ("ok", ScanSummary) or ("error", (field, message))
    """
    try:
        return "ok", analyse_scan(path, label, config)
    except InputError as exc:
        return "error", (exc.field, exc.message)
    except (OSError, RuntimeError, MemoryError) as exc:  # e.g. Open3D failing on a file
        return "error", (str(path), f"could not be processed: {exc}")
