"""Force/scan alignment: training pairs (Fn, Ft) → (δ, θ) from deflection datasets (thesis 6.1).

Per dataset:

1. δ(y), θ(y) come from the scan through the metrology pipeline
   (:func:`lfd_deburr.metrology.form_error`, docs/design.md §4.7): the mean error and the angle of
   the line fit across x in y bins of width ``bin_width`` with edges at multiples of it.
2. Fn(y), Ft(y) are the force log resampled onto the *same* bins as bin means (each force
   sample counts in the bin its y falls in), so force and deflection average over the same
   stretch of the pass (thesis 6.1: "matching data of F and δ for equal y values").
3. If the log has the correction that was in force (columns ``dz``, ``dv``), it is added
   back: the surface is left at ``dz + δ`` and tilted by ``dv + θ`` (docs/design.md §3), so
   δ = e − dz and θ = θ_measured − dv. A run machined without compensation has dz = dv = 0.
4. Entry and exit transients are trimmed by this rule: the *contact span* runs from the
   first to the last force sample with Fn ≥ ``contact_fn``; a bin is kept only when it lies
   wholly inside the contact span shrunk by ``trim_mm`` at each end, every force sample in
   it is in contact, and it has at least ``min_force_samples`` force samples. This drops the
   bins where the tool is plunging in or running out (partly engaged, the scan bin
   straddling machined and unmachined material) and any stretch where the tool left the
   surface.

Pairs from several datasets are pooled with the dataset as the group label, so model
selection can score on unseen runs (grouped cross-validation).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lfd_deburr._validation import nonnegative_float, positive_float, positive_int
from lfd_deburr.errors import InputError

__all__ = ["RunPairs", "TrainingPairs", "align_dataset", "pool_pairs", "TRIM_RULE"]

TRIM_RULE = (
    "keep y bins lying wholly inside [first, last] force sample with Fn >= "
    "contact_fn, shrunk by trim_mm at each end, with every force sample in the bin "
    "in contact and at least min_force_samples samples"
)


@dataclass(frozen=True)
class RunPairs:
    """The aligned pairs of one dataset and its force log (for the τ replay).

    Attributes
    ----------
    dataset_id, name : str
        Group label and dataset name.
    y : numpy.ndarray, shape (B,)
        Centres of the kept bins (mm), increasing.
    fn, ft : numpy.ndarray, shape (B,)
        Bin-mean normal and tangential force (N).
    delta : numpy.ndarray, shape (B,)
        Deflection δ (mm) in the bin, correction added back.
    theta : numpy.ndarray, shape (B,)
        Angular deviation θ (deg) in the bin, correction added back.
    count : numpy.ndarray of int, shape (B,)
        Force samples in each bin.
    bin_width : float
        Bin width (mm).
    t, log_y, log_fn, log_ft : numpy.ndarray, shape (n,)
        The whole force log: time (s), position (mm), forces (N).
    contact_span : tuple[float, float]
        y (mm) of the first and last force sample in contact.
    n_bins_scanned : int
        Bins with scan points before trimming.
    """

    dataset_id: str
    name: str
    y: np.ndarray
    fn: np.ndarray
    ft: np.ndarray
    delta: np.ndarray
    theta: np.ndarray
    count: np.ndarray
    bin_width: float
    t: np.ndarray = field(repr=False)
    log_y: np.ndarray = field(repr=False)
    log_fn: np.ndarray = field(repr=False)
    log_ft: np.ndarray = field(repr=False)
    contact_span: tuple[float, float] = (0.0, 0.0)
    n_bins_scanned: int = 0

    @property
    def n_pairs(self) -> int:
        return int(self.y.size)

    def summary(self) -> dict:
        """JSON-ready facts: pairs kept, spans (mm), force range (N)."""
        return {
            "dataset": self.dataset_id,
            "name": self.name,
            "n_pairs": self.n_pairs,
            "n_bins_scanned": self.n_bins_scanned,
            "y_kept_mm": [float(self.y[0]), float(self.y[-1])],
            "contact_span_mm": [float(v) for v in self.contact_span],
            "fn_range_n": [float(self.fn.min()), float(self.fn.max())],
            "n_force_samples": int(self.t.size),
        }


@dataclass(frozen=True)
class TrainingPairs:
    """Pairs pooled over datasets.

    Attributes
    ----------
    runs : list[RunPairs]
    fn, ft, delta, theta : numpy.ndarray, shape (P,)
        Concatenated over ``runs`` (N, N, mm, deg).
    group : numpy.ndarray of int, shape (P,)
        Index into ``runs`` of each pair.
    """

    runs: list[RunPairs]
    fn: np.ndarray
    ft: np.ndarray
    delta: np.ndarray
    theta: np.ndarray
    group: np.ndarray

    def X(self, inputs: str = "fn") -> np.ndarray:
        """Force inputs, shape (P, 1) [Fn] or (P, 2) [Fn, Ft] (N)."""
        if inputs == "fn":
            return self.fn[:, None]
        if inputs == "fn_ft":
            return np.column_stack([self.fn, self.ft])
        raise InputError("inputs", f"must be 'fn' or 'fn_ft', got {inputs!r}")


def _bin_means(k: np.ndarray, values: list[np.ndarray], keys: np.ndarray):
    """Means of each value over the samples with bin index ``k``, for the bins ``keys``."""
    k0 = int(min(k.min(), keys.min()))
    idx = k - k0
    size = int(max(k.max(), keys.max()) - k0 + 1)
    count = np.bincount(idx, minlength=size)
    sel = keys - k0
    out = []
    with np.errstate(invalid="ignore", divide="ignore"):
        for v in values:
            out.append((np.bincount(idx, v, size) / count)[sel])
    return count[sel], out


def align_dataset(
    dataset,
    bin_width: float = 0.5,
    trim_mm: float = 1.0,
    contact_fn: float = 1.0,
    min_force_samples: int = 1,
    dataset_id: str | None = None,
) -> RunPairs:
    """Training pairs of one ``deflection`` dataset (see the module docstring for the rule).

    Parameters
    ----------
    dataset : Dataset
        From :func:`lfd_deburr.datasets.read_dataset`, kind ``deflection``.
    bin_width : float
        y bin width (mm) of δ(y), θ(y) and of the force resampling.
    trim_mm : float
        Margin (mm) trimmed inside each end of the contact span.
    contact_fn : float
        Normal force (N) from which the tool counts as in contact.
    min_force_samples : int
        Fewest force samples a bin needs.
    dataset_id : str, optional
        Group label; ``dataset.id`` by default.

    Returns
    -------
    RunPairs

    Raises
    ------
    InputError
        Not a deflection dataset, no contact, or no bin left after trimming.
    """
    from lfd_deburr.metrology import crop_to_corners, form_error

    if dataset.kind != "deflection":
        raise InputError(
            "kind",
            f"dataset {dataset.name!r} is a {dataset.kind!r} dataset; "
            "training needs 'deflection' datasets (forces + scan)",
        )
    width = positive_float(bin_width, "bin_width")
    trim = nonnegative_float(trim_mm, "trim_mm")
    contact = positive_float(contact_fn, "contact_fn")
    min_samples = positive_int(min_force_samples, "min_force_samples")
    m = dataset.manifest
    label = dataset_id or dataset.id
    forces = dataset.forces
    points = dataset.scan_points
    if m.roi is not None:
        points, _ = crop_to_corners(points, np.asarray(m.roi), scan_direction=m.scan_direction)
    fe = form_error(
        points,
        dataset.reference(),
        scan_direction=m.scan_direction,
        normal=m.normal,
        bin_width=width,
        bin_origin=0.0,
        minimum_zone=False,
    )
    prof = fe.profile

    log_y, fn, ft = forces["y"], forces["fn"], forces["ft"]
    in_contact = fn >= contact
    if not in_contact.any():
        raise InputError(
            f"{m.forces}:fn",
            f"never reaches the contact force {contact} N "
            f"(max {fn.max():.4g} N): no machining in this run",
        )
    y_first, y_last = float(log_y[in_contact].min()), float(log_y[in_contact].max())

    # bin k spans [k w, (k+1) w): the profile's centres are (k + 1/2) w (bin_origin = 0)
    keys = np.rint(prof.y / width - 0.5).astype(np.int64)
    k_log = np.floor(log_y / width).astype(np.int64)
    extra = [forces[c] for c in ("dz", "dv") if c in forces]
    count, means = _bin_means(k_log, [fn, ft, (~in_contact).astype(float), *extra], keys)
    fn_b, ft_b, off_b = means[:3]
    dz_b = means[3] if "dz" in forces else 0.0
    dv_b = means[3 + ("dz" in forces)] if "dv" in forces else 0.0
    lo_edge, hi_edge = keys * width, (keys + 1) * width
    keep = (
        (count >= min_samples)
        & (lo_edge >= y_first + trim)
        & (hi_edge <= y_last - trim)
        & (off_b == 0.0)
    )
    if not keep.any():
        raise InputError(
            f"{m.forces}:y",
            f"dataset {dataset.name!r}: no y bin of {width} mm "
            f"left inside the contact span {y_first:.4g}..{y_last:.4g} mm after "
            f"trimming {trim} mm at each end; check that the force log's y and "
            "the scan's y are the same coordinate",
        )
    delta = prof.delta - dz_b
    theta = prof.theta - dv_b
    return RunPairs(
        dataset_id=label,
        name=dataset.name,
        y=prof.y[keep],
        fn=fn_b[keep],
        ft=ft_b[keep],
        delta=delta[keep],
        theta=theta[keep],
        count=count[keep],
        bin_width=width,
        t=forces["t"],
        log_y=log_y,
        log_fn=fn,
        log_ft=ft,
        contact_span=(y_first, y_last),
        n_bins_scanned=int(prof.y.size),
    )


def pool_pairs(runs: list[RunPairs], repeats: list[int] | None = None) -> TrainingPairs:
    """Concatenate the pairs of several runs, with the run index as group label.

    ``repeats`` (one int >= 1 per run) counts a run's pairs that many times: the weight of
    newer passes in a refit (:func:`lfd_deburr.learning.pass_weights`)."""
    if not runs:
        raise InputError("datasets", "no dataset to train on")
    if repeats is None:
        repeats = [1] * len(runs)
    if len(repeats) != len(runs) or any(int(r) < 1 for r in repeats):
        raise InputError("weights", f"needs one integer >= 1 per dataset ({len(runs)})")

    def cat(attr):
        return np.concatenate([np.tile(getattr(r, attr), int(k)) for r, k in zip(runs, repeats)])

    return TrainingPairs(
        runs=list(runs),
        fn=cat("fn"),
        ft=cat("ft"),
        delta=cat("delta"),
        theta=cat("theta"),
        group=np.concatenate(
            [np.full(r.n_pairs * int(k), i) for i, (r, k) in enumerate(zip(runs, repeats))]
        ),
    )
