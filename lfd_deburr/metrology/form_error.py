"""Form error of a scan against a reference surface (docs/design.md §4.7, thesis 6.1.1, 7.1–7.2).

Frame (docs/design.md §3): y is the scanning (feed) direction, z the outward normal, x = y × z the
direction across the cut. Units: mm and deg.

- Per point: e_i = z_i − z_ref(x_i, y_i) (mm), from the :mod:`reference` object.
- Linear error: MEAN, STD (population, eq. 7.1) and RMS (eq. 7.2) of e_i.
- Angular error: a line e = a·x + b is fitted to each scan line across the scanning
  direction (Fig. 6.4); its angle is atan(a) − desired angle (deg; positive when the
  surface rises toward +x). For the reference z = z_ref this is the fit z = a·x + b of docs/design.md §4.7.
  MEAN / STD / RMS are taken over the lines.
- Angular error along the feed: a line e = a·y + b is fitted to each column of points
  along the scanning direction (the scanner's own columns when its points repeat at the
  same x, else x bins); its angle atan(a) is positive when the surface rises toward +y
  (the same rule as across, docs/design.md §3: from +y toward +z). MEAN / STD / RMS over columns.
- Extremes of e: signed max and min, and the percentiles P0.1, P1, P99, P99.9 (linear
  interpolation between order statistics, numpy's default and CloudCompare's).
- Profiles on y bins: δ(y) = mean of e in the bin, θ(y) = angle of the bin's line fit.
- Flatness: peak-to-valley of e about its least-squares plane, and the minimum-zone width
  (the narrowest pair of parallel planes holding every e_i, a linear programme); both are
  measured along z. Sa, Sq: mean absolute and RMS height about the least-squares plane.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lfd_deburr._validation import finite_float, positive_float, positive_int
from lfd_deburr.errors import InputError
from lfd_deburr.metrology.io import check_points
from lfd_deburr.metrology.preprocess import unit_vector
from lfd_deburr.metrology.reference import PlaneReference, Reference, fit_plane_lstsq

#: Points whose y values differ by more than this (mm) start a new scan line.
SCAN_LINE_GAP_MM = 1e-3
#: Most y bins a profile may have (guards against a bin width given in metres).
MAX_BINS = 1_000_000
#: Percentiles of e reported beside its signed max and min (%), with their JSON keys.
PERCENTILES = ((0.1, "p0_1"), (1.0, "p1"), (99.0, "p99"), (99.9, "p99_9"))
#: The thesis's reference floor, "almost flat surface" (Table 7.1): STD in mm and deg.
ALMOST_FLAT_FLOOR = {"linear_std_mm": 0.0096, "angular_std_deg": 0.0172}


@dataclass(frozen=True)
class ErrorStats:
    """MEAN, population STD (eq. 7.1) and RMS (eq. 7.2) of a set of errors.

    Attributes
    ----------
    mean, std, rms : float
        In the unit of the errors (mm for linear, deg for angular).
    n : int
        Number of errors (points or lines).
    """

    mean: float
    std: float
    rms: float
    n: int

    def to_dict(self) -> dict:
        return {"mean": self.mean, "std": self.std, "rms": self.rms, "n": self.n}


def error_stats(errors) -> ErrorStats:
    """MEAN, STD = sqrt(Σ(e_i − μ)²/n) (7.1) and RMS = sqrt(Σ e_i²/n) (7.2) of ``errors``.

    Parameters
    ----------
    errors : array_like, shape (n,)
        Errors in any unit; n >= 1.

    Returns
    -------
    ErrorStats
        So that RMS² = MEAN² + STD² (up to rounding).
    """
    e = np.asarray(errors, dtype=np.float64).ravel()
    if e.size == 0:
        raise InputError("errors", "no errors to summarise")
    mean = float(e.mean())
    std = float(np.sqrt(np.mean((e - mean) ** 2)))
    rms = float(np.sqrt(np.mean(e * e)))
    return ErrorStats(mean=mean, std=std, rms=rms, n=int(e.size))


@dataclass(frozen=True)
class Profile:
    """δ(y) and θ(y) on y bins of equal width (bins with too few points are left out).

    Attributes
    ----------
    y : numpy.ndarray, shape (B,)
        Bin centres along the scanning direction (mm), increasing.
    delta : numpy.ndarray, shape (B,)
        Mean error e in the bin (mm); > 0 is material left above the desired surface.
    theta : numpy.ndarray, shape (B,)
        Angle of the bin's line fit across x minus the desired angle (deg); > 0 when the
        surface rises toward +x, i.e. atan(dz/dx).
    count : numpy.ndarray of int, shape (B,)
        Points in the bin.
    bin_width : float
        Bin width (mm); bin k spans [origin + k·w, origin + (k+1)·w).
    bin_origin : float
        y (mm) of a bin edge; equal origins and widths give aligned bins across scans.
    """

    y: np.ndarray
    delta: np.ndarray
    theta: np.ndarray
    count: np.ndarray
    bin_width: float
    bin_origin: float

    def to_dict(self) -> dict:
        return {
            "y": self.y.tolist(),
            "delta": self.delta.tolist(),
            "theta": self.theta.tolist(),
            "count": self.count.tolist(),
            "bin_width": self.bin_width,
            "bin_origin": self.bin_origin,
        }


@dataclass(frozen=True)
class Flatness:
    """Flatness of the scanned surface (mm, measured along z).

    Attributes
    ----------
    least_squares : float
        Peak-to-valley of e about its least-squares plane.
    minimum_zone : float
        Width of the narrowest zone between two parallel planes holding every point;
        never more than ``least_squares``. NaN when not computed.
    filtered : float
        Minimum-zone width of the filtered surface: e about its least-squares plane,
        averaged over square cells of side ``cutoff`` (:func:`filtered_flatness`), so
        roughness shorter than the cut-off does not count as form. NaN when not computed.
    cutoff : float or None
        Cell side of ``filtered`` (mm).
    """

    least_squares: float
    minimum_zone: float
    filtered: float = float("nan")
    cutoff: float | None = None

    def to_dict(self) -> dict:
        mz = None if np.isnan(self.minimum_zone) else self.minimum_zone
        ft = None if np.isnan(self.filtered) else self.filtered
        return {
            "least_squares": self.least_squares,
            "minimum_zone": mz,
            "filtered": ft,
            "filter_cutoff": self.cutoff,
        }


@dataclass(frozen=True)
class FormError:
    """Every form-error metric of one scan (mm, deg).

    Attributes
    ----------
    linear : ErrorStats
        MEAN/STD/RMS of the per-point errors e_i (mm).
    angular : ErrorStats
        MEAN/STD/RMS of the scan-line angles minus the desired angle (deg).
    profile : Profile
        δ(y) and θ(y) on y bins.
    flatness : Flatness
        Least-squares and minimum-zone flatness (mm).
    sa, sq : float
        Areal mean absolute and RMS height about the least-squares plane (mm).
    line_y, line_angle : numpy.ndarray, shape (L,)
        Mean y (mm) and angle error (deg) of each scan line used for ``angular``.
    line_mode : str
        ``"scan-lines"`` when the cloud came as distinct lines, else ``"bins"``.
    desired_angle : float
        Desired angle across x (deg), subtracted from the line angles.
    angular_along : ErrorStats or None
        MEAN/STD/RMS of the column angles along the feed, atan(de/dy) (deg, tilt about x;
        positive when the surface rises toward +y); None when no column spans y.
    extremes : dict
        ``max``, ``min`` (signed) and ``p0_1``, ``p1``, ``p99``, ``p99_9`` of e (mm).
    column_x, column_angle : numpy.ndarray, shape (C,)
        Mean x (mm) and angle along the feed (deg) of each column used for ``angular_along``.
    column_mode : str
        ``"scan-columns"`` when the points repeat at the same x values, else ``"bins"``.
    x, y, e : numpy.ndarray, shape (N,)
        Process-frame x, y (mm) and error e (mm) per point; not in :meth:`to_dict`.
    """

    linear: ErrorStats
    angular: ErrorStats
    profile: Profile
    flatness: Flatness
    sa: float
    sq: float
    line_y: np.ndarray
    line_angle: np.ndarray
    line_mode: str
    desired_angle: float
    angular_along: ErrorStats | None = None
    extremes: dict = field(default_factory=dict)
    column_x: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)
    column_angle: np.ndarray = field(default_factory=lambda: np.empty(0), repr=False)
    column_mode: str = ""
    x: np.ndarray | None = field(default=None, repr=False)
    y: np.ndarray | None = field(default=None, repr=False)
    e: np.ndarray | None = field(default=None, repr=False)

    @property
    def n_points(self) -> int:
        """Points the metrics are over (0 when the per-point arrays were not kept)."""
        return 0 if self.e is None else int(self.e.size)

    def to_dict(self, include_profile: bool = True) -> dict:
        """JSON-ready metrics (mm, deg); per-point arrays are left out."""
        out = {
            "units": {"length": "mm", "angle": "deg"},
            "n_points": self.n_points,
            "linear": {**self.linear.to_dict(), **self.extremes},
            "angular": self.angular.to_dict(),
            "angular_along": (
                self.angular_along.to_dict()
                if self.angular_along is not None
                else {"mean": None, "std": None, "rms": None, "n": 0}
            ),
            "flatness": self.flatness.to_dict(),
            "sa": self.sa,
            "sq": self.sq,
            "desired_angle": self.desired_angle,
            "line_mode": self.line_mode,
            "n_lines": int(self.line_angle.size),
            "column_mode": self.column_mode,
            "n_columns": int(self.column_angle.size),
        }
        if include_profile:
            out["profile"] = self.profile.to_dict()
        return out


@dataclass(frozen=True)
class LineFits:
    """Least-squares lines e = slope·(x − mean_x) + mean_e, one per group of points."""

    count: np.ndarray
    mean_x: np.ndarray
    mean_y: np.ndarray
    mean_e: np.ndarray
    slope: np.ndarray
    valid: np.ndarray

    @property
    def angle_deg(self) -> np.ndarray:
        """atan(slope) in deg: positive when e rises toward +x (docs/design.md §3)."""
        return np.degrees(np.arctan(self.slope))


def fit_lines(group, n_groups: int, x, y, e, min_points: int = 3) -> LineFits:
    """Fit a line e = a·x + b to the points of each group, vectorised with ``np.bincount``.

    Parameters
    ----------
    group : numpy.ndarray of int, shape (N,)
        Group index 0..n_groups-1 of each point.
    n_groups : int
        Number of groups.
    x, y, e : numpy.ndarray, shape (N,)
        Across coordinate (mm), along coordinate (mm) and error (mm).
    min_points : int
        Groups with fewer points, or no spread in x, are marked invalid.

    Returns
    -------
    LineFits
        Arrays of shape (n_groups,); slope and means are NaN for empty groups.
    """
    count = np.bincount(group, minlength=n_groups).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_x = np.bincount(group, x, n_groups) / count
        mean_y = np.bincount(group, y, n_groups) / count
        mean_e = np.bincount(group, e, n_groups) / count
        # Centre within each group before the sums of squares: keeps precision for lines
        # far from x = 0 (a one-pass Σx² − (Σx)²/n would cancel catastrophically).
        dx = x - mean_x[group]
        sxx = np.bincount(group, dx * dx, n_groups)
        sxe = np.bincount(group, dx * (e - mean_e[group]), n_groups)
        slope = sxe / sxx
    spread = np.sqrt(sxx / np.maximum(count, 1.0))
    valid = (count >= min_points) & (spread > 1e-9)
    slope = np.where(valid, slope, np.nan)
    return LineFits(count.astype(np.int64), mean_x, mean_y, mean_e, slope, valid)


def scan_line_ids(y: np.ndarray) -> tuple[np.ndarray, int] | None:
    """Group points into the scanner's lines when the cloud came as distinct lines.

    A cloud is taken to be line-structured when sorting y and cutting at gaps larger than
    ``SCAN_LINE_GAP_MM`` gives at least two groups, each narrower than a quarter of the
    smallest gap between groups (so a dense unstructured cloud is never cut by chance).

    Parameters
    ----------
    y : numpy.ndarray, shape (N,)
        Along coordinate (mm).

    Returns
    -------
    (ids, n_lines) or None
        Line index (N,) of each point in order of increasing y, or None when unstructured.
    """
    order = np.argsort(y, kind="stable")
    ys = y[order]
    gaps = np.diff(ys)
    cut = gaps > SCAN_LINE_GAP_MM
    n_lines = int(cut.sum()) + 1
    if n_lines < 2 or n_lines > ys.size // 2:
        return None
    starts = np.concatenate([[0], np.flatnonzero(cut) + 1])
    ends = np.concatenate([starts[1:], [ys.size]]) - 1
    widest_line = float((ys[ends] - ys[starts]).max())
    smallest_gap = float(gaps[cut].min())
    if widest_line > 0.25 * smallest_gap:
        return None
    ids_sorted = np.cumsum(np.concatenate([[False], cut])).astype(np.int64)
    ids = np.empty_like(ids_sorted)
    ids[order] = ids_sorted
    return ids, n_lines


def bin_ids(y: np.ndarray, width: float, origin: float) -> tuple[np.ndarray, int, int]:
    """Bin index of each y for bins [origin + k·width, origin + (k+1)·width).

    Returns
    -------
    (ids, n_bins, k_first)
        ids (N,) counted from the first occupied bin, the number of bins spanned, and the
        absolute index k of the first one.
    """
    k = np.floor((y - origin) / width).astype(np.int64)
    k_first = int(k.min())
    n_bins = int(k.max()) - k_first + 1
    if n_bins > MAX_BINS:
        raise InputError(
            "bin_width", f"{width} mm gives {n_bins} bins over the scan (max {MAX_BINS})"
        )
    return k - k_first, n_bins, k_first


def minimum_zone_flatness(x, y, r, max_rounds: int = 50, batch: int = 256) -> float:
    """Minimum-zone flatness (mm) of heights ``r`` over (x, y): min over planes of PV.

    Solves ``min t s.t. |r_i − (a·x_i + b·y_i + c)| ≤ t`` with HiGHS (``linprog``) on an
    active set: start from the most extreme points, add the worst violators, repeat until
    no point lies outside the zone. The answer is the exact optimum over all points.

    Parameters
    ----------
    x, y, r : numpy.ndarray, shape (N,)
        Coordinates and heights in mm (best given about a least-squares plane).

    Returns
    -------
    float
        Zone width 2t (mm), measured along z.
    """
    from scipy.optimize import linprog  # SciPy loads only when a minimum zone is asked for

    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    r = np.asarray(r, dtype=np.float64)
    n = r.size
    if n <= 3:
        return 0.0
    # Centre and scale x, y so the LP is well conditioned whatever the part's size.
    sx = max(float(np.ptp(x)), 1e-12)
    sy = max(float(np.ptp(y)), 1e-12)
    u = (x - x.mean()) / sx
    v = (y - y.mean()) / sy
    k = min(batch, n)
    active = np.unique(np.concatenate([np.argpartition(r, -k)[-k:], np.argpartition(r, k - 1)[:k]]))
    for _ in range(max_rounds):
        ua, va, ra = u[active], v[active], r[active]
        ones = np.ones_like(ua)
        # Variables (a, b, c, t); rows: r − plane ≤ t and plane − r ≤ t.
        A = np.vstack(
            [
                np.column_stack([-ua, -va, -ones, -ones]),
                np.column_stack([ua, va, ones, -ones]),
            ]
        )
        rhs = np.concatenate([-ra, ra])
        res = linprog(
            c=[0.0, 0.0, 0.0, 1.0],
            A_ub=A,
            b_ub=rhs,
            bounds=[(None, None), (None, None), (None, None), (0.0, None)],
            method="highs",
        )
        if not res.success:  # pragma: no cover - HiGHS solves every bounded instance
            return float("nan")
        a, b, c, t = res.x
        d = r - (a * u + b * v + c)
        tol = 1e-12 + 1e-9 * max(abs(t), 1e-12)
        over = np.flatnonzero(np.abs(d) > t + tol)
        if over.size == 0:
            return float(2.0 * t)
        worst = over[np.argsort(-np.abs(d[over]))[:k]]
        active = np.union1d(active, worst)
    return float(np.ptp(r - (a * u + b * v + c)))


#: Default cell side of the filtered flatness (mm): longer than grinding roughness
#: (grit marks, scanner noise; tens of µm) and shorter than the form a tolerance is about.
FLATNESS_CUTOFF = 1.0


def filtered_flatness(x, y, r, cutoff: float = FLATNESS_CUTOFF, min_points: int = 3) -> float:
    """Minimum-zone flatness (mm) of the surface low-pass filtered at ``cutoff``.

    The heights are averaged over cells of side about ``cutoff`` in x–y (the extent
    along x and along y cut into whole cells, each 0.5–1.5 cut-offs long; a box
    filter: roughness of wavelength below the cut-off averages out, the noise of a cell
    mean falls as 1/sqrt(points)); the minimum zone (:func:`minimum_zone_flatness`) is
    then taken over the cells' centroids and means. Cells with fewer than ``min_points``
    points are left out.

    Parameters
    ----------
    x, y, r : numpy.ndarray, shape (N,)
        Coordinates and heights in mm (best given about a least-squares plane).
    cutoff : float
        Cell side (mm), > 0.
    min_points : int
        Fewest points of a cell that counts.

    Returns
    -------
    float
        Zone width (mm); that of every point when no cell has ``min_points``.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    r = np.asarray(r, dtype=np.float64)
    cutoff = positive_float(cutoff, "flatness_cutoff")

    def index(c):
        # whole cells over the extent, each of side within 0.67–2x the cut-off: no sliver
        # of a few points at the far edge
        span = float(np.ptp(c))
        n = max(1, int(round(span / cutoff)))
        return np.minimum(((c - c.min()) / max(span, 1e-12) * n).astype(np.int64), n - 1), n

    ix, _ = index(x)
    iy, ny = index(y)
    _, cell = np.unique(ix * ny + iy, return_inverse=True)
    count = np.bincount(cell)
    keep = count >= min_points
    if not keep.any():
        return minimum_zone_flatness(x, y, r)
    mean = lambda v: (np.bincount(cell, v) / count)[keep]  # noqa: E731
    return minimum_zone_flatness(mean(x), mean(y), mean(r))


def _process_frame(scan_direction, normal) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    along = unit_vector(scan_direction, "scan_direction")
    up = unit_vector(normal, "normal")
    up = up - (up @ along) * along
    if np.linalg.norm(up) < 1e-9:
        raise InputError("scan_direction", "is parallel to the surface normal")
    up = up / np.linalg.norm(up)
    across = np.cross(along, up)
    return across, along, up


def form_error(
    points,
    reference: Reference | None = None,
    *,
    scan_direction=(0.0, 1.0, 0.0),
    normal=(0.0, 0.0, 1.0),
    bin_width: float = 0.5,
    bin_origin: float = 0.0,
    line_width: float | None = None,
    column_width: float | None = None,
    desired_angle: float = 0.0,
    min_points_per_line: int = 3,
    minimum_zone: bool = True,
    flatness_cutoff: float | None = FLATNESS_CUTOFF,
) -> FormError:
    """All form-error metrics of a scan against a reference (docs/design.md §4.7).

    Parameters
    ----------
    points : array_like, shape (N, 3)
        Scan in mm, in the frame of ``reference`` (the process frame, docs/design.md §3).
    reference : Reference, optional
        Desired surface; the plane z = 0 by default.
    scan_direction : array_like, shape (3,)
        Process y: the scanning (feed) direction, e.g. r2 − r4 of thesis 6.1.1.
    normal : array_like, shape (3,)
        Process z (outward normal); made orthogonal to ``scan_direction``. x = y × z.
    bin_width : float
        Width (mm) of the y bins of δ(y), θ(y).
    bin_origin : float
        y (mm) of one bin edge, so bins of several scans line up.
    line_width : float, optional
        Width (mm) of the y bins used as lines for the angular error. By default the
        scanner's own lines when the cloud came as distinct lines across x, else
        ``bin_width``.
    column_width : float, optional
        Width (mm) of the x bins used as columns for the angle along the feed. By default
        the scanner's own columns when its points repeat at the same x values, else
        ``bin_width``.
    desired_angle : float
        Desired surface angle across x relative to the reference (deg).
    min_points_per_line : int
        Lines and bins with fewer points are left out of the angular error and profiles.
    minimum_zone : bool
        Also compute the minimum-zone flatness of the raw points (a linear programme).
    flatness_cutoff : float or None
        Cell side (mm) of the filtered flatness (:func:`filtered_flatness`); not computed
        when None.

    Returns
    -------
    FormError

    Raises
    ------
    InputError
        Bad arguments; fewer than 3 points, or points that are coincident or collinear
        (no area to measure); no line with enough points to fit.
    """
    pts = check_points(points, "points", check_extent=False)
    ref = PlaneReference() if reference is None else reference
    if not isinstance(ref, Reference):
        raise InputError("reference", "must be a PlaneReference or MeshReference")
    width = positive_float(bin_width, "bin_width")
    origin = finite_float(bin_origin, "bin_origin")
    desired = finite_float(desired_angle, "desired_angle")
    min_pts = positive_int(min_points_per_line, "min_points_per_line", minimum=2)
    across, along, _ = _process_frame(scan_direction, normal)

    check_geometry(pts @ across, pts @ along)
    pts = ref.register(pts)
    e = np.ascontiguousarray(ref.residuals(pts), dtype=np.float64)
    x = pts @ across
    y = pts @ along
    linear = error_stats(e)
    extremes = error_extremes(e)

    line_y, line_angle, line_mode = _angles_across(x, y, e, line_width, width, origin, min_pts)
    line_angle = line_angle - desired
    column_x, column_angle, column_mode = _angles_along(x, y, e, column_width, width, min_pts)
    angular_along = error_stats(column_angle) if column_angle.size else None
    profile = _profile(x, y, e, width, origin, desired, min_pts)
    cutoff = None if flatness_cutoff is None else positive_float(flatness_cutoff, "flatness_cutoff")
    flatness, sa, sq = _areal(x, y, e, minimum_zone, cutoff)
    return FormError(
        linear=linear,
        angular=error_stats(line_angle),
        profile=profile,
        flatness=flatness,
        sa=sa,
        sq=sq,
        line_y=line_y,
        line_angle=line_angle,
        line_mode=line_mode,
        desired_angle=desired,
        angular_along=angular_along,
        extremes=extremes,
        column_x=column_x,
        column_angle=column_angle,
        column_mode=column_mode,
        x=x,
        y=y,
        e=e,
    )


def _angles_across(x, y, e, line_width, width: float, origin: float, min_pts: int):
    """The angular error's lines across x (Fig. 6.4): ``(mean y (mm), angle (deg) of the
    line fit of e over x, mode)`` per line with enough points; InputError when none has."""
    group, n_lines, mode = _groups(y, line_width, "line_width", width, origin, "lines")
    lines = fit_lines(group, n_lines, x, y, e, min_pts)
    if not lines.valid.any():
        raise InputError(
            "line_width",
            f"no scan line has {min_pts} or more points spread across x; "
            "give a wider line_width or a denser scan",
        )
    return lines.mean_y[lines.valid], lines.angle_deg[lines.valid], mode


def _angles_along(x, y, e, column_width, width: float, min_pts: int):
    """The angle along the feed: the same fit on columns of points along y (tilt about
    x); ``(mean x (mm), angle (deg), mode)`` per column with enough points."""
    group, n_columns, mode = _groups(
        x, column_width, "column_width", width, float(x.min()), "columns"
    )
    # fit_lines regresses e on its 4th argument: pass y there, x as the group's position.
    columns = fit_lines(group, n_columns, y, x, e, min_pts)
    return columns.mean_y[columns.valid], columns.angle_deg[columns.valid], mode


def _groups(coord, width_arg, field: str, width: float, origin: float, kind: str):
    """Group points into lines (or columns) along ``coord`` (mm): the scanner's own when
    ``width_arg`` is None and the points came as distinct lines, else bins of
    ``width_arg`` (``width`` by default) from ``origin``. ``(group id per point, number
    of groups, mode)``, mode ``"scan-lines"``/``"scan-columns"`` or ``"bins"``."""
    structured = scan_line_ids(coord) if width_arg is None else None
    if structured is not None:
        group, n = structured
        return group, n, f"scan-{kind}"
    w = width if width_arg is None else positive_float(width_arg, field)
    group, n, _ = bin_ids(coord, w, origin)
    return group, n, "bins"


def _profile(x, y, e, width: float, origin: float, desired: float, min_pts: int) -> Profile:
    """δ(y), θ(y) on aligned bins of ``width`` from ``origin`` (mm): the line fit of the
    angular error, grouped by bin; bins with fewer than ``min_pts`` points left out."""
    group, n_bins, k_first = bin_ids(y, width, origin)
    bins = fit_lines(group, n_bins, x, y, e, min_pts)
    keep = bins.valid
    return Profile(
        y=origin + (k_first + np.flatnonzero(keep) + 0.5) * width,
        delta=bins.mean_e[keep],
        theta=bins.angle_deg[keep] - desired,
        count=bins.count[keep],
        bin_width=width,
        bin_origin=origin,
    )


def _areal(
    x, y, e, minimum_zone: bool, cutoff: float | None = None
) -> tuple[Flatness, float, float]:
    """Flatness (least squares and, when asked, minimum zone and filtered) and Sa, Sq (mm)
    of ``e`` about its least-squares plane over (x, y) (about its mean when there is no
    area)."""
    if x.size >= 3 and np.ptp(x) > 0 and np.ptp(y) > 0:
        a, b, c = fit_plane_lstsq(np.column_stack([x, y, e]))
        r = e - (a * x + b * y + c)
    else:
        r = e - e.mean()
    flat_mz = minimum_zone_flatness(x, y, r) if minimum_zone else float("nan")
    flat_f = float("nan") if cutoff is None else filtered_flatness(x, y, r, cutoff)
    flatness = Flatness(
        least_squares=float(np.ptp(r)), minimum_zone=flat_mz, filtered=flat_f, cutoff=cutoff
    )
    return flatness, float(np.mean(np.abs(r))), float(np.sqrt(np.mean(r * r)))


def error_extremes(e) -> dict:
    """Signed max and min of ``e`` and its percentiles P0.1, P1, P99, P99.9 (same unit).

    Percentiles interpolate linearly between order statistics (numpy's default).
    """
    e = np.asarray(e, dtype=np.float64)
    values = np.percentile(e, [q for q, _ in PERCENTILES])
    out = {"max": float(e.max()), "min": float(e.min())}
    out.update({key: float(v) for (_, key), v in zip(PERCENTILES, values)})
    return out


def check_geometry(x, y, field: str = "points") -> None:
    """Raise unless the points (x, y in mm, process frame) span an area.

    Form error needs a surface: at least 3 points, not all on one line in x–y. A message
    about the geometry beats one about a setting that cannot fix it.
    """
    n = int(np.size(x))
    if n < 3:
        raise InputError(
            field,
            f"{n} point(s) cannot describe a surface; form error needs at least 3 points "
            "spread over an area",
        )
    dx, dy = x - x.mean(), y - y.mean()
    sxx, syy, sxy = float(dx @ dx) / n, float(dy @ dy) / n, float(dx @ dy) / n
    spread = sxx + syy
    # Smaller eigenvalue of the 2x2 covariance: the variance across the best-fit line.
    minor = 0.5 * (spread - np.sqrt(max((sxx - syy) ** 2 + 4.0 * sxy * sxy, 0.0)))
    if spread <= 1e-24:
        raise InputError(field, f"all {n} points coincide in x-y; they span no surface")
    if minor <= 1e-12 * spread:
        raise InputError(
            field,
            f"all {n} points lie on one straight line in x-y (collinear), so they span no "
            "surface: no angle across or along the feed and no flatness can be measured; "
            "scan an area, with several points per scan line",
        )
