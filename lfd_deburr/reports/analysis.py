"""One scan through the whole pipeline, in the order fixed by docs/design.md §4.7.

read and validate → crop to the ROI → drop non-finite points (counted, reported; refused
with ``strict``) → statistical outlier removal → voxel down-sample → reference (given, or
fitted on the points that survive the steps before) → metrics → tolerances.

:func:`analyse_scan` is what each worker of a batch report runs; :func:`analyse_points`
runs the same pipeline on an array. Settings come as an :class:`AnalysisConfig` (plain
data, so it crosses process boundaries and JSON alike) and the result is a small
:class:`ScanSummary` (metrics, profiles, a coarse deviation map, a histogram and the
per-point deviation PLY as bytes) rather than the full cloud.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field
from dataclasses import fields as dataclass_fields
from pathlib import Path

import numpy as np

from lfd_deburr._validation import finite_array, finite_float, positive_float, positive_int
from lfd_deburr.errors import InputError
from lfd_deburr.metrology import (
    RegionOfInterest,
    build_reference,
    check_points,
    check_units,
    form_error,
    read_scan,
    remove_statistical_outliers,
    validate_reference_spec,
    voxel_down_sample,
)
from lfd_deburr.metrology.deviations import deviation_ply_bytes
from lfd_deburr.metrology.form_error import FLATNESS_CUTOFF

#: Cells of the residual height map along its longer side.
HEIGHT_MAP_CELLS = 240
#: Bins of the per-scan error histogram.
HISTOGRAM_BINS = 80

#: Tolerances a report can check: key -> (what is compared with the limit, unit).
TOLERANCES = {
    "mean": ("|MEAN| of the linear error e (mean material left or over-cut)", "mm"),
    "max_abs": ("largest |e| (max of |signed max|, |signed min|)", "mm"),
    "flatness": ("flatness by the report's flatness method (see FLATNESS_METHODS)", "mm"),
    "angle_across": ("|MEAN| of the angle across the feed", "deg"),
    "angle_along": ("|MEAN| of the angle along the feed", "deg"),
}

#: Flatness methods a ``flatness`` tolerance can be checked against: key -> meaning.
FLATNESS_METHODS = {
    "filtered": "minimum zone of the surface averaged over square cells of side "
    "flatness_cutoff (roughness below the cut-off averages out)",
    "minimum_zone": "minimum zone of every raw point (roughness and noise count as form)",
    "least_squares": "peak-to-valley of every raw point about the least-squares plane",
}


def validate_tolerances(tolerances) -> dict | None:
    """Check ``{key: limit}`` (keys of :data:`TOLERANCES`, limits > 0 in mm/deg)."""
    if tolerances is None:
        return None
    if not isinstance(tolerances, dict):
        raise InputError("tolerances", "must be a mapping of tolerance name to limit")
    out = {}
    for key, limit in tolerances.items():
        if key not in TOLERANCES:
            raise InputError(
                "tolerances", f"unknown tolerance {key!r}; use {', '.join(TOLERANCES)}"
            )
        out[key] = positive_float(limit, f"tolerances.{key}")
    return out or None


def tolerance_value(key: str, metrics: dict) -> float | None:
    """The measured quantity that tolerance ``key`` limits, from :meth:`FormError.to_dict`
    (with the report's ``flatness.method``): |value| of a signed mean, else the value."""
    from lfd_deburr.reports.spc import BATCH_METRICS, metric_value

    for m in BATCH_METRICS:
        if m.tolerance == key:
            value = metric_value(metrics, m.key)
            return None if value is None else (abs(value) if m.two_sided else value)
    raise KeyError(key)


def check_tolerances(metrics: dict, tolerances: dict | None) -> dict | None:
    """PASS/FAIL of every tolerance and overall.

    Returns
    -------
    dict or None
        ``{"checks": {key: {"value", "limit", "unit", "pass"}}, "pass": bool}``; a value
        that cannot be measured (None) fails. None when no tolerance is given.
    """
    if not tolerances:
        return None
    checks = {}
    for key, limit in tolerances.items():
        value = tolerance_value(key, metrics)
        ok = value is not None and value <= limit
        checks[key] = {"value": value, "limit": limit, "unit": TOLERANCES[key][1], "pass": ok}
    return {"checks": checks, "pass": all(c["pass"] for c in checks.values())}


@dataclass(frozen=True)
class AnalysisConfig:
    """Settings of the per-scan pipeline (mm, deg).

    Attributes
    ----------
    reference : dict
        See :func:`validate_reference_spec`; the plane z = 0 by default. A fitted plane
        (``{"type": "fit"}``) is fitted on the points left after ROI, non-finite and
        outlier removal and down-sampling.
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
    column_width : float, optional
        Width of the x bins used as columns for the angle along the feed; the scanner's
        columns by default when its points repeat at the same x, else ``bin_width``.
    desired_angle : float
        Desired surface angle across the feed (deg).
    minimum_zone : bool
        Compute the minimum-zone flatness of the raw points.
    flatness_method : str
        What a ``flatness`` tolerance is checked against, a key of
        :data:`FLATNESS_METHODS`: ``"filtered"`` (default: the minimum zone of the surface
        averaged over cells of side ``flatness_cutoff``, so roughness does not fail a good
        part), ``"minimum_zone"`` or ``"least_squares"`` (raw points).
    flatness_cutoff : float
        Cell side of the filtered flatness (mm), 1 mm by default.
    units : str
        Units of the scan files; only ``"mm"``.
    strict : bool
        Refuse a scan holding NaN/inf points instead of dropping them (the default drops
        and counts them, with a warning).
    tolerances : dict, optional
        Limits (mm, deg) by name, see :data:`TOLERANCES`; each scan gets PASS/FAIL per
        limit and overall.
    export_deviations : bool
        Write the per-point deviation PLY of each scan into the report.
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
    column_width: float | None = None
    desired_angle: float = 0.0
    minimum_zone: bool = True
    flatness_method: str = "filtered"
    flatness_cutoff: float = FLATNESS_CUTOFF
    units: str = "mm"
    strict: bool = False
    tolerances: dict | None = None
    export_deviations: bool = True

    def validated(self) -> AnalysisConfig:
        """A copy with every field checked and normalised; raises :class:`InputError`."""
        corners = None
        if self.corners is not None:
            RegionOfInterest.from_corners(self.corners, self.scan_direction, self.z_margin)
            corners = finite_array(self.corners, "corners", ndim=2).tolist()
        if self.flatness_method not in FLATNESS_METHODS:
            raise InputError(
                "flatness_method",
                f"must be one of {', '.join(FLATNESS_METHODS)}, got {self.flatness_method!r}",
            )
        minimum_zone = bool(self.minimum_zone)
        if self.flatness_method == "minimum_zone" and not minimum_zone:
            raise InputError(
                "flatness_method",
                "'minimum_zone' needs the minimum-zone flatness computed (minimum_zone on)",
            )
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
            voxel_size=None
            if self.voxel_size is None
            else positive_float(self.voxel_size, "voxel_size"),
            bin_width=positive_float(self.bin_width, "bin_width"),
            bin_origin=finite_float(self.bin_origin, "bin_origin"),
            line_width=None
            if self.line_width is None
            else positive_float(self.line_width, "line_width"),
            column_width=None
            if self.column_width is None
            else positive_float(self.column_width, "column_width"),
            desired_angle=finite_float(self.desired_angle, "desired_angle"),
            minimum_zone=minimum_zone,
            flatness_method=self.flatness_method,
            flatness_cutoff=positive_float(self.flatness_cutoff, "flatness_cutoff"),
            units=check_units(self.units),
            strict=bool(self.strict),
            tolerances=validate_tolerances(self.tolerances),
            export_deviations=bool(self.export_deviations),
        )

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class ScanSummary:
    """What a report keeps of one analysed scan (small; crosses process boundaries).

    Attributes
    ----------
    label : str
        Process label.
    source : str
        What the scan is, for a reader: the file's own name, or a dataset's name and id;
        never a temporary path.
    sha256 : str
        SHA-256 of the scan file ("" for an array).
    n_points_read, n_points_used : int
        Points in the file and after every pipeline step.
    counts : dict
        Points at each step: ``read``, ``non_finite`` (dropped), ``outside_roi``,
        ``outliers`` (removed), ``merged_by_voxel``, ``used``.
    warnings : list of str
        Things the reader should know (e.g. non-finite points dropped).
    metrics : dict
        :meth:`FormError.to_dict` (mm, deg), profile included.
    tolerance : dict or None
        :func:`check_tolerances` of the metrics.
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
    deviation_ply : bytes or None
        The per-point deviation PLY (see :mod:`lfd_deburr.metrology.deviations`).
    removal_map : tuple or None
        (grid, extent) of the material removed since the before scan (mm), when one was
        given; its statistics are ``metrics["material_removed"]``.
    """

    label: str
    source: str
    sha256: str
    n_points_read: int
    n_points_used: int
    counts: dict
    warnings: list
    metrics: dict
    tolerance: dict | None
    reference: dict
    roi: dict | None
    height_map: np.ndarray
    height_map_extent: tuple
    histogram_counts: np.ndarray
    histogram_edges: np.ndarray
    deviation_ply: bytes | None = field(default=None, repr=False)
    removal_map: tuple | None = field(default=None, repr=False)
    before_source: str | None = None

    def to_dict(self) -> dict:
        """JSON-ready record (the height map, histogram and PLY are left to the files)."""
        return {
            "label": self.label,
            "source": self.source,
            "before_source": self.before_source,
            "sha256": self.sha256,
            "n_points_read": self.n_points_read,
            "n_points_used": self.n_points_used,
            "counts": self.counts,
            "warnings": self.warnings,
            "tolerance": self.tolerance,
            "reference": self.reference,
            "roi": self.roi,
            "metrics": self.metrics,
        }


_SUMMARY_ARRAYS = ("height_map", "histogram_counts", "histogram_edges")


def summary_to_bytes(summary: ScanSummary, tag: str = "") -> bytes:
    """A :class:`ScanSummary` as ``.npz`` bytes (arrays as arrays, the rest as JSON; no
    pickle), for a scan analysed on one machine and reported on another. ``tag`` (e.g. a
    job id) is stored along and ignored when read: equal summaries of two jobs then make
    two different content-addressed blobs, each removable on its own."""
    import io

    meta = {
        f.name: getattr(summary, f.name)
        for f in dataclass_fields(summary)
        if f.name not in _SUMMARY_ARRAYS and f.name not in ("deviation_ply", "removal_map")
    }
    arrays = {name: np.asarray(getattr(summary, name)) for name in _SUMMARY_ARRAYS}
    if summary.removal_map is not None:
        arrays["removal_grid"] = np.asarray(summary.removal_map[0])
        meta["removal_extent"] = list(summary.removal_map[1])
    if summary.deviation_ply is not None:
        arrays["deviation_ply"] = np.frombuffer(summary.deviation_ply, dtype=np.uint8)
    meta["height_map_extent"] = list(summary.height_map_extent)
    arrays["meta"] = np.frombuffer(json.dumps(meta, allow_nan=True).encode(), dtype=np.uint8)
    arrays["tag"] = np.frombuffer(tag.encode(), dtype=np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def summary_from_bytes(data: bytes) -> ScanSummary:
    """The :class:`ScanSummary` :func:`summary_to_bytes` wrote."""
    import io

    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        meta = json.loads(bytes(z["meta"]).decode())
        arrays = {name: z[name] for name in _SUMMARY_ARRAYS}
        grid = z["removal_grid"] if "removal_grid" in z.files else None
        ply = bytes(z["deviation_ply"]) if "deviation_ply" in z.files else None
    extent = meta.pop("removal_extent", None)
    meta["height_map_extent"] = tuple(meta["height_map_extent"])
    removal = (grid, tuple(extent)) if grid is not None else None
    return ScanSummary(**meta, **arrays, deviation_ply=ply, removal_map=removal)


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


def prepare_points(points, config: AnalysisConfig, field: str = "points"):
    """Crop → drop non-finite → outliers → voxel, in that order (docs/design.md §4.7).

    Parameters
    ----------
    points : array_like, shape (N, 3)
        Scan in mm; may hold NaN/inf rows.
    config : AnalysisConfig
        Already :meth:`~AnalysisConfig.validated`.
    field : str
        Name in errors (the scan's name).

    Returns
    -------
    points : numpy.ndarray, shape (M, 3)
        The surviving points, in input order (voxel centroids after down-sampling).
    roi : RegionOfInterest or None
    counts : dict
        Points read, dropped as non-finite, outside the ROI, removed as outliers, merged
        by the voxel grid, and used.
    warnings : list of str
    """
    try:
        pts = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(field, "must be an array of numbers with shape (N, 3)") from None
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(field, f"must have shape (N, 3), got {pts.shape}")
    n_read = int(pts.shape[0])
    finite = np.isfinite(pts).all(axis=1)
    n_bad = int(n_read - finite.sum())
    warnings = []
    if n_bad:
        first = int(np.argmin(finite))
        if config.strict:
            raise InputError(
                field,
                f"{n_bad} of {n_read} point(s) have NaN/inf coordinates (first: point "
                f"{first}); strict mode refuses such a scan",
            )
        warnings.append(
            f"{n_bad} of {n_read} point(s) had NaN/inf coordinates and were dropped "
            f"(first: point {first})"
        )
    if not finite.any():
        raise InputError(field, f"all {n_read} point(s) have NaN/inf coordinates")
    # Units and plausibility on the finite points (a NaN row says nothing about units).
    check_points(pts[finite] if n_bad else pts, field)
    roi = None
    keep = finite
    if config.corners is not None:
        roi = RegionOfInterest.from_corners(config.corners, config.scan_direction, config.z_margin)
        inside = roi.contains(np.where(finite[:, None], pts, 0.0) if n_bad else pts)
        keep = finite & inside
        if not keep.any():
            raise InputError(
                field,
                "no scan point lies inside the ROI given by the corners; check that corners "
                "and scan are in the same frame and both in mm",
            )
    # A non-finite point cannot be placed in or out of the ROI: it is counted once, as
    # non-finite, and the crop counts only the finite points it leaves out.
    n_outside = int(finite.sum() - keep.sum())
    if n_bad or n_outside:
        pts = pts[keep]
    n_outliers = 0
    if config.outlier_neighbours is not None:
        before = pts.shape[0]
        pts = remove_statistical_outliers(pts, config.outlier_neighbours, config.outlier_std_ratio)
        n_outliers = before - int(pts.shape[0])
    n_merged = 0
    if config.voxel_size is not None:
        before = pts.shape[0]
        pts = voxel_down_sample(pts, config.voxel_size)
        n_merged = before - int(pts.shape[0])
    counts = {
        "read": n_read,
        "non_finite": n_bad,
        "outside_roi": n_outside,
        "outliers": n_outliers,
        "merged_by_voxel": n_merged,
        "used": int(pts.shape[0]),
    }
    return pts, roi, counts, warnings


def analyse_points(
    points, label: str, config: AnalysisConfig, *, source: str = "points", sha256: str = ""
) -> ScanSummary:
    """Run an array through the pipeline (see the module docstring for the order).

    Parameters
    ----------
    points : array_like, shape (N, 3)
        x, y, z in mm (NaN/inf rows are dropped, or refused with ``config.strict``).
    label : str
        Process label.
    config : AnalysisConfig
        Already :meth:`~AnalysisConfig.validated`.
    source : str
        Name shown for the scan and used in errors.
    sha256 : str
        Digest of the file the points came from, if any.

    Returns
    -------
    ScanSummary
    """
    pts, roi, counts, warnings = prepare_points(points, config, source)
    scan_direction = (
        roi.along.tolist() if roi is not None else (config.scan_direction or [0.0, 1.0, 0.0])
    )
    try:
        # The reference comes after the clean-up: a plane fitted to stock outside the ROI,
        # spatter or outliers would tilt and shift every metric.
        reference = build_reference(config.reference, pts)
        fe = form_error(
            pts,
            reference,
            scan_direction=scan_direction,
            bin_width=config.bin_width,
            bin_origin=config.bin_origin,
            line_width=config.line_width,
            column_width=config.column_width,
            desired_angle=config.desired_angle,
            minimum_zone=config.minimum_zone,
            flatness_cutoff=config.flatness_cutoff,
        )
    except InputError as exc:
        steps = (
            f" ({counts['used']} of {counts['read']} points left after the ROI, non-finite, "
            "outlier and voxel steps)"
            if counts["used"] != counts["read"]
            else ""
        )
        raise InputError(source, f"{exc.field}: {exc.message}{steps}") from None
    grid, extent = residual_height_map(fe.x, fe.y, fe.e)
    lo, hi = np.percentile(fe.e, [0.05, 99.95])
    if hi <= lo:
        lo, hi = lo - 1e-3, hi + 1e-3
    counts_h, edges = np.histogram(np.clip(fe.e, lo, hi), bins=HISTOGRAM_BINS, range=(lo, hi))
    metrics = fe.to_dict()
    # which flatness a tolerance reads (and the batch statistics show)
    metrics["flatness"]["method"] = config.flatness_method
    ply = deviation_ply_bytes(pts, fe.e, f"{label}: {source}") if config.export_deviations else None
    return ScanSummary(
        label=label,
        source=source,
        sha256=sha256,
        n_points_read=counts["read"],
        n_points_used=fe.n_points,
        counts=counts,
        warnings=warnings,
        metrics=metrics,
        tolerance=check_tolerances(metrics, config.tolerances),
        reference=reference.to_dict(),
        roi=None if roi is None else roi.to_dict(),
        height_map=grid,
        height_map_extent=extent,
        histogram_counts=counts_h,
        histogram_edges=edges,
        deviation_ply=ply,
    )


def read_points(path, units: str = "mm") -> np.ndarray:
    """Read a scan for the pipeline (:func:`~lfd_deburr.metrology.read_scan`), NaN/inf
    points kept: they are dropped and counted after the ROI crop."""
    return read_scan(path, units=units, allow_nonfinite=True)


def analyse_scan(
    path,
    label: str,
    config: AnalysisConfig,
    source: str | None = None,
    before=None,
    before_source: str | None = None,
) -> ScanSummary:
    """Run one scan file through the pipeline.

    Parameters
    ----------
    path : str or path-like
        Scan file (see :func:`lfd_deburr.metrology.read_scan`), x, y, z in mm.
    label : str
        Process label (a column of the comparison table).
    config : AnalysisConfig
        Already :meth:`~AnalysisConfig.validated`.
    source : str, optional
        What to call the scan in the report (e.g. a dataset's name and id); the file's own
        name by default.
    before : str or path-like, optional
        A scan of the same part before the pass: the report then holds the material
        removed (:func:`lfd_deburr.metrology.compare.material_removed`), both scans cleaned
        by the same ROI, non-finite, outlier and voxel steps.
    before_source : str, optional
        What to call the before scan (default: its file name).

    Returns
    -------
    ScanSummary

    Raises
    ------
    InputError
        Unreadable file, implausible units, no point in the ROI, too few points, ...
    """
    p = Path(path)
    name = source or display_name(p)
    points = _read_named(p, config.units, name, named=source is not None)
    summary = analyse_points(points, label, config, source=name, sha256=_sha256(p))
    if before is not None:
        add_material_removed(summary, points, before, config, before_source)
    return summary


def _read_named(path: Path, units: str, name: str, named: bool) -> np.ndarray:
    """:func:`read_points`, its errors naming the scan as the user knows it (``name`` when
    the caller gave one, else the reader's own file label), not by a temp path."""
    try:
        return read_points(path, units=units)
    except InputError as exc:
        raise InputError(name if named else exc.field, exc.message) from None


def display_name(path: Path) -> str:
    """The file's own name; ``folder/scan.ply`` for a dataset's generic ``scan.*`` file."""
    p = Path(path)
    return f"{p.parent.name}/{p.name}" if p.stem == "scan" and p.parent.name else p.name


def add_material_removed(
    summary: ScanSummary,
    after_points,
    before,
    config: AnalysisConfig,
    before_source: str | None = None,
) -> None:
    """Put the material removed since scan ``before`` (a path) into ``summary``."""
    from lfd_deburr.metrology.compare import material_removed

    bp = Path(before)
    bname = before_source or display_name(bp)
    before_raw = _read_named(bp, config.units, bname, named=before_source is not None)
    before_pts, _, _, before_warn = prepare_points(before_raw, config, bname)
    after_pts, _, _, _ = prepare_points(after_points, config, summary.source)
    try:
        mr = material_removed(before_pts, after_pts)
    except InputError as exc:
        raise InputError(f"{bname} -> {summary.source}", f"{exc.field}: {exc.message}") from None
    summary.metrics["material_removed"] = mr.to_dict()
    summary.removal_map = residual_height_map(mr.x, mr.y, mr.removed)
    summary.before_source = bname
    summary.warnings.extend(f"before scan {bname}: {w}" for w in before_warn)
    if mr.n_unmatched:
        summary.warnings.append(
            f"{mr.n_unmatched} point(s) have no point of the before scan {bname} within "
            f"{mr.max_distance:g} mm and are left out of the material removed"
        )


def analyse_scan_safely(
    path: str,
    label: str,
    config: AnalysisConfig,
    source: str | None = None,
    before=None,
    before_source: str | None = None,
):
    """:func:`analyse_scan` for a worker process: an InputError comes back as data.

    ``InputError`` takes two constructor arguments, so it does not survive the trip back
    from a worker process as an exception; the pair (field, message) does.

    Returns
    -------
    ("ok", ScanSummary) or ("error", (field, message))
    """
    try:
        return "ok", analyse_scan(path, label, config, source, before, before_source)
    except InputError as exc:
        return "error", (exc.field, exc.message)
    except MemoryError:  # its message is empty: say what happened
        return "error", (
            source or Path(path).name,
            "could not be processed: reading it needs more memory than this process may "
            "use (a header claiming more data than the file holds?)",
        )
    except (OSError, RuntimeError) as exc:  # e.g. Open3D failing on a file
        return "error", (source or Path(path).name, f"could not be processed: {exc}")
