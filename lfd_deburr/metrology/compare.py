"""Before/after comparison of two scans of one part: the material a pass removed.

For each point i of the *after* scan, the *before* surface's height at (x_i, y_i) comes from
its k nearest before points in x–y (a least-squares plane through them, CloudCompare's
"local model" of cloud-to-cloud distances; inverse-distance weighting where those points
are collinear, as on one scan line). Removed material r_i = z_before(x_i, y_i) − z_i (mm,
> 0 where the pass cut; measured along z, the outward normal of docs/design.md §3). After points
with no before point within ``max_distance`` in x–y are left out and counted.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lfd_deburr._validation import positive_float, positive_int
from lfd_deburr.errors import InputError
from lfd_deburr.metrology.form_error import ErrorStats, error_extremes, error_stats
from lfd_deburr.metrology.io import check_points


@dataclass(frozen=True)
class MaterialRemoved:
    """Material removed between two scans (mm).

    Attributes
    ----------
    stats : ErrorStats
        MEAN, STD, RMS of r over the matched after points.
    extremes : dict
        Signed ``max``, ``min`` and percentiles ``p0_1`` … ``p99_9`` of r.
    n_matched, n_unmatched : int
        After points with / without a before point within ``max_distance``.
    x, y, removed : numpy.ndarray, shape (n_matched,)
        Positions (mm) and removed depth r (mm) of the matched after points.
    matched : numpy.ndarray of bool, shape (N_after,)
        Which after points were matched.
    """

    stats: ErrorStats
    extremes: dict
    n_matched: int
    n_unmatched: int
    max_distance: float
    neighbours: int
    x: np.ndarray = field(repr=False)
    y: np.ndarray = field(repr=False)
    removed: np.ndarray = field(repr=False)
    matched: np.ndarray = field(repr=False)

    def to_dict(self) -> dict:
        """JSON-ready statistics (mm); per-point arrays left out."""
        return {
            **self.stats.to_dict(),
            **self.extremes,
            "n_matched": self.n_matched,
            "n_unmatched": self.n_unmatched,
            "max_distance": self.max_distance,
            "neighbours": self.neighbours,
        }


def before_height(before: np.ndarray, x, y, neighbours: int = 8, max_distance: float = 0.5):
    """Height (mm) of the ``before`` cloud at each (x, y), NaN where it has no point near.

    Parameters
    ----------
    before : numpy.ndarray, shape (M, 3)
        Before scan in mm, same frame as the query points.
    x, y : numpy.ndarray, shape (N,)
        Query positions (mm).
    neighbours : int
        Before points used per query point.
    max_distance : float
        Largest x–y distance (mm) from a query point to its nearest before point.

    Returns
    -------
    numpy.ndarray, shape (N,)
    """
    from scipy.spatial import cKDTree  # SciPy only when a comparison is asked for

    k = min(neighbours, before.shape[0])
    tree = cKDTree(before[:, :2])
    q_all = np.column_stack([x, y])
    out = np.empty(q_all.shape[0])
    # Chunks bound the (chunk, k, 3) work arrays to a few tens of MB for any cloud size.
    for start in range(0, q_all.shape[0], 100_000):
        out[start : start + 100_000] = _local_heights(
            tree, before, q_all[start : start + 100_000], k, max_distance
        )
    return out


def _local_heights(tree, before, q, k, max_distance):
    dist, idx = tree.query(q, k=k, workers=-1)
    if k == 1:
        dist, idx = dist[:, None], idx[:, None]
    near = dist[:, 0] <= max_distance
    nb = before[idx]  # (N, k, 3)
    # Local plane z = a·dx + b·dy + c about the query point: c is the height there.
    dx = nb[..., 0] - q[:, None, 0]
    dy = nb[..., 1] - q[:, None, 1]
    z = nb[..., 2]
    ones = np.ones_like(dx)
    A = np.stack([dx, dy, ones], axis=-1)  # (N, k, 3)
    ata = np.einsum("nki,nkj->nij", A, A)
    atz = np.einsum("nki,nk->ni", A, z)
    det = np.linalg.det(ata)
    scale = np.einsum("nii->n", ata) ** 3
    solvable = np.abs(det) > 1e-9 * np.maximum(scale, 1e-300)
    height = np.full(q.shape[0], np.nan)
    if solvable.any():
        sol = np.linalg.solve(ata[solvable], atz[solvable][..., None])[..., 0]
        height[solvable] = sol[:, 2]
    # Collinear neighbourhoods (one scan line): inverse-distance weighting instead.
    rest = ~solvable
    if rest.any():
        w = 1.0 / np.maximum(dist[rest], 1e-9) ** 2
        height[rest] = (w * z[rest]).sum(axis=1) / w.sum(axis=1)
    height[~near] = np.nan
    return height


def material_removed(
    before, after, *, neighbours: int = 8, max_distance: float = 0.5
) -> MaterialRemoved:
    """Material removed from ``before`` to ``after`` (both (N, 3) in mm, one frame).

    Parameters
    ----------
    before, after : array_like, shape (M, 3) and (N, 3)
        The scans before and after the pass (mm), already cleaned and in the same frame.
    neighbours : int
        Before points per local plane (at least 3).
    max_distance : float
        An after point farther than this (mm, in x–y) from every before point is left out.

    Returns
    -------
    MaterialRemoved

    Raises
    ------
    InputError
        Bad clouds or settings; no after point near any before point.
    """
    b = check_points(before, "before", check_extent=False)
    a = check_points(after, "after", check_extent=False)
    k = positive_int(neighbours, "neighbours", minimum=3)
    md = positive_float(max_distance, "max_distance")
    if b.shape[0] < 3:
        raise InputError("before", f"needs at least 3 points, got {b.shape[0]}")
    h = before_height(b, a[:, 0], a[:, 1], k, md)
    matched = np.isfinite(h)
    n = int(matched.sum())
    if n == 0:
        raise InputError(
            "after",
            f"no point of the after scan lies within {md:g} mm (in x-y) of the before scan; "
            "are both scans of the same part, in the same frame and in mm?",
        )
    r = h[matched] - a[matched, 2]
    return MaterialRemoved(
        stats=error_stats(r),
        extremes=error_extremes(r),
        n_matched=n,
        n_unmatched=int(a.shape[0] - n),
        max_distance=md,
        neighbours=k,
        x=a[matched, 0],
        y=a[matched, 1],
        removed=r,
        matched=matched,
    )
