"""Training: deflection datasets → a model artifact (docs/design.md §4.4–4.5, thesis 6.1–6.2, 7.1).

    from lfd_deburr.training import TrainConfig, train
    artifact = train(["data/samples/ramp-450", "data/samples/straight-450"], TrainConfig())

Stages (each reported to ``progress(stage, fraction)``):

1. ``read``: each dataset read and validated (:func:`~lfd_deburr.datasets.read_dataset`).
2. ``align``: (Fn, Ft) ↔ (δ, θ) pairs per dataset (:mod:`~lfd_deburr.training.alignment`).
3. ``fit deflection`` / ``fit deviation``: f_grind,z and f_grind,v by
   :func:`~lfd_deburr.force_models.select_force_model`, grouped cross-validation with one
   group per dataset (scores on unseen runs); with a single dataset plain k-fold over its
   bins (said so in the metrics: the score is then on held-out stretches of the same run).
4. ``tau replay`` (6.2.1): for each τ of a log-spaced grid a candidate artifact is built and
   loaded into the same :class:`~lfd_deburr.control.DeflectionCompensator` the service runs
   (``CompensationModel(...).policy``); the recorded Fn(t) of every training run is stepped
   through it and its state z0(t) (v(t)) is compared with the measured δ(y(t)) (θ(y(t))),
   δ interpolated from the bins at the log's y(t), over the kept span of each run. The τ
   with the lowest pooled RMSE is kept, separately for τ_z and τ_v; the whole curve goes into
   the metrics. α_z = α_v = 1 (thesis 6.2.1: the steady state is then f_grind itself).

Between 3 and 4, the **loop gain** (:func:`loop_gain`): the correction feeds back into the
force (a deeper tool cuts more, the force rises, δ̂ rises), and the pass converges only while
``k_eff · dδ̂/dFn < 1``, with k_eff = dFn/dh the cutting stiffness seen from the commanded
depth h, ``k_c / (1 + k_c dδ̂/dFn)`` (k_c per mm of engaged depth, estimated from the runs;
the plant's own deflection takes up part of a deeper command), so the gain is
``max k_c δ̂′ / (1 + k_c δ̂′)`` over the training force range. Above
:data:`LOOP_GAIN_WARN` the metrics carry a warning; above :data:`LOOP_GAIN_REFUSE` training
stops with an error on ``config.force`` unless ``force: true``.

docs/design.md §4.4 compares the state z0 (steady state g + f/α = δ̂ with g = 0) with δ; the thesis
writes "(g − z)" for the same comparison, a sign slip under the convention of docs/design.md §3 (δ > 0 is
material left, the correction is dz = −z0). This module follows docs/design.md §4.4.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from lfd_deburr import __version__
from lfd_deburr.errors import InputError, input_error_from
from lfd_deburr.training.alignment import (
    TRIM_RULE,
    RunPairs,
    TrainingPairs,
    align_dataset,
    pool_pairs,
)

__all__ = [
    "TrainConfig",
    "train",
    "replay_rmse",
    "tau_grid",
    "fit_models",
    "FitResult",
    "interpolation_rmse_score",
    "AUTO_ESTIMATORS",
    "MAX_STORED_PAIRS",
    "loop_gain",
    "estimate_cutting_stiffness",
    "LOOP_GAIN_WARN",
    "LOOP_GAIN_REFUSE",
]

#: Estimators compared by ``estimator="auto"``. The MLP is left out of "auto" because its
#: L-BFGS fits take 1–4.5 s each on ~200 pairs (measured on this 2-core machine), so its
#: grid alone takes ~65 s per target against ~1.5 s for rbf + bayes; "all" includes it.
AUTO_ESTIMATORS = ("rbf", "bayes")
ALL_ESTIMATORS = ("rbf", "bayes", "mlp")

#: Training pairs stored in the artifact for ``inspect --plot`` (evenly subsampled beyond).
MAX_STORED_PAIRS = 2000

#: Loop gain k_c·δ̂′/(1 + k_c·δ̂′) above which training warns, and above which it refuses
#: unless ``force``: at 1 the correction's extra cut adds as much deflection as it removes.
#: 0.5 is k_c·δ̂′ = 1, 0.9 is k_c·δ̂′ = 9 (a slope an order too steep, e.g. a unit slip).
LOOP_GAIN_WARN = 0.5
LOOP_GAIN_REFUSE = 0.9
#: Bins at or above this quantile of a run's force estimate its cutting stiffness.
KC_TOP_QUANTILE = 0.9

Progress = Callable[[str, float], None]


class TrainConfig(BaseModel):
    """Training options (units: mm, N, s)."""

    model_config = ConfigDict(extra="forbid")

    estimator: Literal["auto", "all", "rbf", "bayes", "mlp"] = Field(
        "auto",
        description="force model: one estimator, 'auto' (rbf and bayes compared by "
        "cross-validation) or 'all' (rbf, bayes and mlp compared; the MLP's L-BFGS fits "
        "take seconds each, so 'all' is ~20x slower)",
    )
    angular: bool = Field(True, description="also learn f_grind,v (deviation, for DMP-AL)")
    inputs: Literal["fn", "fn_ft"] = Field(
        "fn", description="force inputs: Fn alone (thesis 6.2) or (Fn, Ft)"
    )
    force_limit: float = Field(
        40.0,
        gt=0,
        description="cell force limit L (N): no "
        "correction at or above it; training forces must stay below",
    )
    beyond_range: Literal["hold", "extrapolate", "slope"] = Field(
        "hold",
        description="between the top of the training force range and the force "
        "limit: hold the correction at its value at the top ('hold') or follow the fitted "
        "curve ('extrapolate'); a session may override it",
    )
    check_passes: bool = Field(
        True,
        description="refuse a pass-derived dataset (meta.derived_from) that cannot teach a "
        "force law (force and deflection anticorrelated along it, or the deflection "
        "following y and not the force), and keep back a refine whose predicted next pass "
        "is worse than the parent's (docs/design.md §10)",
    )
    force: bool = Field(
        False,
        description="train even when the loop gain k_c·δ̂′/(1 + k_c·δ̂′) "
        "exceeds 0.9 (the compensated pass may not converge)",
    )
    bin_width: float = Field(0.5, gt=0, le=50, description="y bin width of δ(y), θ(y) (mm)")
    trim_mm: float = Field(1.0, ge=0, description="trimmed inside each end of contact (mm)")
    contact_fn: float = Field(1.0, gt=0, description="force from which the tool is in contact (N)")
    min_force_samples: int = Field(1, ge=1, description="fewest force samples per bin")
    cv_folds: int = Field(
        5,
        ge=2,
        le=20,
        description="cross-validation folds (at most the number of datasets when grouped)",
    )
    # Each τ costs one replay of every log through the compensator (per-sample cost in
    # benchmarks/README.md), the largest stage of a training job; 12 values over 2.7
    # decades (a factor 1.76 between neighbours) keep it short. Below 2.5 control periods
    # (4 ms) τ only follows the force noise.
    tau_min: float = Field(0.01, gt=0, description="smallest τ of the replay grid (s)")
    tau_max: float = Field(5.0, gt=0, description="largest τ of the replay grid (s)")
    tau_count: int = Field(12, ge=2, le=400, description="τ values, log-spaced")
    alpha_z: float = Field(1.0, gt=0, description="gain α_z (1: steady state = δ̂)")
    alpha_v: float = Field(1.0, gt=0, description="gain α_v")
    dt: float | None = Field(
        None,
        gt=0,
        description="nominal control period of the replay "
        "(s); the median step of each force log by default",
    )
    max_pairs: int = Field(
        20_000,
        ge=10,
        description="pairs used for fitting (evenly "
        "subsampled beyond; bins are few, this guards huge bin counts)",
    )
    random_state: int = 0

    @model_validator(mode="after")
    def _grid(self):
        if self.tau_max <= self.tau_min:
            raise ValueError("tau_max must be greater than tau_min")
        return self


def _config(config) -> TrainConfig:
    if config is None:
        return TrainConfig()
    if isinstance(config, TrainConfig):
        return config
    if isinstance(config, dict):
        try:
            return TrainConfig.model_validate(config)
        except ValidationError as exc:
            raise input_error_from(exc, "config") from None
    raise InputError("config", f"must be a TrainConfig or a dict, got {type(config).__name__}")


def tau_grid(config: TrainConfig) -> np.ndarray:
    """The log-spaced τ grid (s), shape (tau_count,)."""
    return np.geomspace(config.tau_min, config.tau_max, config.tau_count)


def interpolation_rmse_score(estimator, X, y) -> float:
    """Negated RMSE of ``estimator`` on the held-out samples inside its training force range.

    A scikit-learn scorer for :func:`~lfd_deburr.force_models.select_force_model`. With a
    dataset per fold, a held-out run may reach forces the other runs never did (a ramp
    beside straight runs); there the model extrapolates, which the compensator flags at run
    time rather than trusts. Scoring those samples would reward the stiffest model on the
    extrapolation instead of the most accurate one where it is used, so they are left out.
    A fold with no held-out sample in range falls back to all its samples.

    Parameters
    ----------
    estimator : ForceModel
        Fitted on the training folds (its ``fn_range_`` is their Fn range, N).
    X : numpy.ndarray, shape (n, 1) or (n, 2)
        Held-out forces (N).
    y : numpy.ndarray, shape (n,)
        Held-out targets (mm or deg).
    """
    X = np.asarray(X, dtype=float)
    y = np.asarray(y, dtype=float)
    lo, hi = estimator.fn_range_
    inside = (X[:, 0] >= lo) & (X[:, 0] <= hi)
    if not inside.any():
        inside = np.ones_like(inside)
    err = estimator.predict(X[inside]) - y[inside]
    return -float(np.sqrt(np.mean(err * err)))


class FitResult:
    """Outcome of :func:`fit_models`: selections for δ and θ and the CV description."""

    def __init__(self, z, v, cv_info: dict):
        self.z, self.v, self.cv_info = z, v, cv_info


def _subsample(n: int, cap: int) -> np.ndarray:
    return np.arange(n) if n <= cap else np.unique(np.linspace(0, n - 1, cap).astype(int))


def fit_models(
    pairs: TrainingPairs,
    config: TrainConfig,
    progress: Progress | None = None,
    timings: dict | None = None,
) -> FitResult:
    """Select and fit f_grind,z (and f_grind,v if ``config.angular``) on pooled pairs.

    Parameters
    ----------
    pairs : TrainingPairs
        Pooled pairs; ``pairs.group`` labels the dataset of each.
    config : TrainConfig

    Returns
    -------
    FitResult
        ``z`` and ``v`` (None unless angular) are :class:`~lfd_deburr.force_models.Selection`.
    """
    from lfd_deburr.force_models import select_force_model

    idx = _subsample(pairs.fn.size, config.max_pairs)
    X = pairs.X(config.inputs)[idx]
    n_groups = len(pairs.runs)
    groups = pairs.group[idx] if n_groups >= 2 else None
    if groups is not None:
        cv_info = {
            "method": "group-kfold",
            "groups": "dataset",
            "n_groups": n_groups,
            "n_splits": min(config.cv_folds, n_groups),
            "scoring": "RMSE on the held-out datasets' pairs inside the fold's "
            "training force range (interpolation_rmse_score)",
            "note": "scores are on datasets left out of the fit",
        }
    else:
        cv_info = {
            "method": "kfold",
            "n_splits": config.cv_folds,
            "note": "single dataset: grouped cross-validation needs 2 or more "
            "datasets, so the folds are shuffled bins of the one run and "
            "the scores are optimistic (not on an unseen run)",
            "scoring": "RMSE",
        }
    if X[:, 0].max() >= config.force_limit:
        raise InputError(
            "config.force_limit",
            f"training forces reach {X[:, 0].max():.4g} N, "
            f"at or above the force limit {config.force_limit} N",
        )

    kinds = (
        AUTO_ESTIMATORS
        if config.estimator == "auto"
        else ALL_ESTIMATORS
        if config.estimator == "all"
        else (config.estimator,)
    )
    cv_info["estimators_compared"] = list(kinds)

    def select(y, stage):
        best = None
        for j, kind in enumerate(kinds):
            if progress:
                progress(stage, j / len(kinds))
            try:
                sel = select_force_model(
                    X,
                    y[idx],
                    groups=groups,
                    estimator=kind,
                    force_limit=config.force_limit,
                    cv=config.cv_folds,
                    random_state=config.random_state,
                    scoring=interpolation_rmse_score if groups is not None else None,
                )
            except InputError as exc:
                raise InputError(f"{stage}:{exc.field}", exc.message) from None
            if best is None:
                best = sel
            else:
                best.cv_rmse.update(sel.cv_rmse)
                if sel.cv_rmse[kind] < best.cv_rmse[best.kind]:
                    sel.cv_rmse = best.cv_rmse
                    best = sel
        if progress:
            progress(stage, 1.0)
        return best

    timings = {} if timings is None else timings
    t0 = time.perf_counter()
    z = select(pairs.delta, "fit deflection")
    timings["fit deflection"] = time.perf_counter() - t0
    v = None
    if config.angular:
        t0 = time.perf_counter()
        v = select(pairs.theta, "fit deviation")
        timings["fit deviation"] = time.perf_counter() - t0
    return FitResult(z, v, cv_info)


def _candidate(fit: FitResult, tau_z: float, tau_v: float, config: TrainConfig) -> dict:
    from lfd_deburr.control.artifact import build_artifact

    return build_artifact(
        fit.z.model,
        tau_z,
        fit.v.model if fit.v else None,
        tau_v,
        alpha_z=config.alpha_z,
        alpha_v=config.alpha_v,
        beyond_range=config.beyond_range,
    )


def estimate_cutting_stiffness(runs: Sequence[RunPairs], loaded: Sequence) -> dict:
    """Cutting stiffness k_c = dFn/dh (N/mm) estimated from the training runs.

    What a cell's deflection dataset holds: the force log, the scan of the machined surface
    and, in the manifest, the set depth D (``process.set_depth_mm``: the excess material
    over the desired surface). The engaged depth in a bin is then ``D − e``, with ``e``
    the machined height over the reference (``e = δ + dz``, the correction in force added
    back), and ``Fn = k_c (D − e)`` (force ∝ removal rate). The set depth is the excess
    where the profile is at its full height, which is where the force peaks, so each run's
    estimate uses only its bins with Fn at or above the run's 90th percentile:
    ``k_c = Σ Fn / Σ (D − e)`` over them. Where the excess there is below D (a ramp's top
    bins lie a little below its end) this under-estimates k_c by a few per cent. The
    stiffest run's value is used (the conservative one for the loop gain); a run without
    a set depth is skipped.

    Returns
    -------
    dict
        ``{"k_c_n_per_mm": float | None, "method": str, "runs": [{"dataset", "k_c_n_per_mm",
        "set_depth_mm", "n_bins"}]}``; ``k_c_n_per_mm`` is None when no run had a set depth.
    """
    per_run = []
    for run, ds in zip(runs, loaded):
        process = getattr(ds.manifest, "process", None)
        depth = getattr(process, "set_depth_mm", None)
        if not depth or run.fn.size == 0:
            per_run.append(
                {
                    "dataset": run.dataset_id,
                    "k_c_n_per_mm": None,
                    "set_depth_mm": depth,
                    "n_bins": 0,
                }
            )
            continue
        dz_bin = np.zeros_like(run.y)
        forces = ds.forces or {}
        if "dz" in forces and forces["dz"].size:
            # bin-mean commanded dz: bins have edges at multiples of the bin width
            w = run.bin_width
            idx = np.floor(np.asarray(forces["y"], float) / w).astype(np.int64)
            want = np.floor(run.y / w).astype(np.int64)
            pos = np.searchsorted(want, idx).clip(0, want.size - 1)
            hit = want[pos] == idx  # samples in a kept bin
            sums = np.bincount(
                pos[hit], weights=np.asarray(forces["dz"], float)[hit], minlength=want.size
            )
            counts = np.bincount(pos[hit], minlength=want.size).astype(float)
            dz_bin = np.divide(sums, counts, out=np.zeros_like(sums), where=counts > 0)
        engaged = depth - (run.delta + dz_bin)
        top = (run.fn >= np.quantile(run.fn, KC_TOP_QUANTILE)) & (engaged > 0.0)
        k_c = float(run.fn[top].sum() / engaged[top].sum()) if top.any() else None
        per_run.append(
            {
                "dataset": run.dataset_id,
                "k_c_n_per_mm": k_c,
                "set_depth_mm": float(depth),
                "n_bins": int(top.sum()),
            }
        )
    values = [r["k_c_n_per_mm"] for r in per_run if r["k_c_n_per_mm"] is not None]
    return {
        "k_c_n_per_mm": max(values) if values else None,
        "method": "per run: sum Fn / sum (set depth - machined height) over the bins "
        f"with Fn >= the run's {KC_TOP_QUANTILE:.0%} quantile; the largest run "
        "value",
        "runs": per_run,
    }


def loop_gain(deflection_table, k_c: float | None) -> dict:
    """Loop gain of the compensated pass, ``max_F k_c δ̂′(F) / (1 + k_c δ̂′(F))``.

    Quasi-static, cycle k cuts ``F_k = k_c (D + δ̂(F_{k−1}) − δ(F_k))`` (the correction is
    last cycle's δ̂; the plant deflects by δ), so ``dF_k/dF_{k−1} = k_c δ̂′ / (1 + k_c δ′)``:
    the plant's own compliance divides the gain. δ′ is estimated by the model's own slope
    δ̂′, which makes the gain ``k_eff δ̂′`` with ``k_eff = dFn/dh = k_c / (1 + k_c δ̂′)`` the
    cutting stiffness seen from the *commanded* depth h, what a correction changes
    (docs/design.md §4.5). It tends to 1 as k_c δ̂′ grows (a slope 1000× too steep from a
    unit slip gives ≈ 1), and is 0.5 where k_c δ̂′ = 1.

    The slope δ̂′ is taken over 0.25 N steps of the table (what the compensator evaluates,
    range rule and monotone envelope included) from 0 to the top of the training range;
    the gain is the largest over those steps.

    Parameters
    ----------
    deflection_table : ForceTable
        The run-time deflection curve δ̂(Fn) (mm).
    k_c : float or None
        Cutting stiffness per mm of *engaged* depth (N/mm,
        :func:`estimate_cutting_stiffness`); None when unknown.

    Returns
    -------
    dict
        ``{"value", "k_c_n_per_mm", "k_eff_n_per_mm", "max_slope_mm_per_n", "at_fn_n",
        "formula", "warn_above", "refuse_above"}``: ``k_c_n_per_mm`` the engaged-depth
        estimate, ``k_eff_n_per_mm`` = k_c / (1 + k_c δ̂′) and ``max_slope_mm_per_n`` = δ̂′
        where the gain peaks (``at_fn_n``, N); ``value`` and ``k_eff_n_per_mm`` are None
        when ``k_c`` is unknown (the slope is then the steepest).
    """
    hi = float(deflection_table.valid_fn_range[1])
    fn = np.linspace(0.0, hi, max(2, int(math.ceil(hi / 0.25)) + 1))
    curve = deflection_table.curve(fn)
    slopes = np.diff(curve) / np.diff(fn)
    # k δ̂′ / (1 + k δ̂′) rises with δ̂′ (for k > 0), so the steepest step is the worst
    j = int(np.argmax(slopes))
    slope = float(slopes[j])
    if k_c is None:
        value = k_eff = None
    else:
        loop = k_c * max(slope, 0.0)
        k_eff = float(k_c / (1.0 + loop))
        value = float(loop / (1.0 + loop))
    return {
        "value": value,
        "k_c_n_per_mm": k_c,
        "k_eff_n_per_mm": k_eff,
        "max_slope_mm_per_n": slope,
        "at_fn_n": float(0.5 * (fn[j] + fn[j + 1])),
        "formula": "max over Fn of k_c*s/(1 + k_c*s), s = d(delta_hat)/dFn; "
        "= k_eff*s with k_eff = k_c/(1 + k_c*s) = dFn/d(commanded depth)",
        "warn_above": LOOP_GAIN_WARN,
        "refuse_above": LOOP_GAIN_REFUSE,
    }


def _check_loop_gain(fit: FitResult, runs, loaded, config: TrainConfig) -> tuple[dict, list]:
    """The loop-gain record for the metrics and warnings; refuses above the bar."""
    from lfd_deburr.force_models.table import ForceTable

    kc = estimate_cutting_stiffness(runs, loaded)
    table = ForceTable(fit.z.model, beyond_range=config.beyond_range)
    gain = loop_gain(table, kc["k_c_n_per_mm"])
    gain["k_c"] = kc
    warnings = []
    value = gain["value"]
    if value is None:
        warnings.append(
            "loop gain unknown: no dataset states process.set_depth_mm, so the "
            "cutting stiffness k_c could not be estimated"
        )
    elif value > LOOP_GAIN_REFUSE and not config.force:
        raise InputError(
            "config.force",
            f"loop gain k_c·δ̂′/(1 + k_c·δ̂′) = {value:.2f} (k_c = "
            f"{gain['k_c_n_per_mm']:.3g} N/mm, dδ̂/dFn up to "
            f"{gain['max_slope_mm_per_n']:.3g} mm/N) is above "
            f"{LOOP_GAIN_REFUSE}: the compensated pass may not converge. Check "
            "the data (set depth, units), or set force: true to train anyway",
        )
    elif value > LOOP_GAIN_WARN:
        warnings.append(
            f"loop gain k_c·δ̂′/(1 + k_c·δ̂′) = {value:.2f} is above {LOOP_GAIN_WARN}: "
            "the compensated pass converges slowly and amplifies force noise"
            + (" (trained with force: true)" if value > LOOP_GAIN_REFUSE else "")
        )
    gain["status"] = (
        "unknown"
        if value is None
        else "forced"
        if value > LOOP_GAIN_REFUSE
        else "warning"
        if value > LOOP_GAIN_WARN
        else "ok"
    )
    return gain, warnings


def _replay_window(run: RunPairs) -> np.ndarray:
    """Log samples compared in the replay: y within the run's kept bins."""
    return (run.log_y >= run.y[0]) & (run.log_y <= run.y[-1])


def replay_rmse(
    artifact: dict, runs: Sequence[RunPairs], dt: float | None = None, angular: bool | None = None
) -> tuple[float, float | None]:
    """Replay each run's recorded force log through the compensator of ``artifact``.

    The policy is built as the service builds it (``CompensationModel(...).policy``,
    limits off) and stepped with ``Measurement(t, fn, ft)`` for every logged sample; its
    state z0 = −dz (mm) and v = −dv (deg) are compared with δ(y(t)), θ(y(t)) interpolated
    from the run's bins, over the samples with y(t) in the kept span.

    Parameters
    ----------
    artifact : dict
        A model artifact (``tau`` of each system set to the candidate).
    runs : sequence of RunPairs
        Aligned runs with their force logs.
    dt : float, optional
        Nominal period of the policy (s); the run's median log step by default.
    angular : bool, optional
        Replay DMP-AL (also θ); default: when the artifact has a deviation model.

    Returns
    -------
    (rmse_z, rmse_v) : (float, float or None)
        Pooled RMSE of z0 − δ (mm) and v − θ (deg).
    """
    from lfd_deburr.control import Limits, Measurement
    from lfd_deburr.control.artifact import CompensationModel

    model = CompensationModel.load(artifact)
    if angular is None:
        angular = model.deviation_table is not None
    limits = Limits.unbounded()  # an offline replay: nothing here reaches a robot
    sq_z = sq_v = 0.0
    n = 0
    for run in runs:
        step_dt = dt or float(np.median(np.diff(run.t)))
        policy = model.policy("dmp-al" if angular else "dmp-l", dt=step_dt, limits=limits)
        window = _replay_window(run)
        last = int(np.flatnonzero(window)[-1]) + 1  # nothing after the window matters
        t, fn, ft = run.t[:last].tolist(), run.log_fn[:last].tolist(), run.log_ft[:last].tolist()
        step = policy.step
        out = list(map(step, map(Measurement._make, zip(t, fn, ft))))
        w = window[:last]
        y = run.log_y[:last][w]
        z0 = -np.fromiter((c.dz for c in out), float, last)[w]
        sq_z += float(np.sum((z0 - np.interp(y, run.y, run.delta)) ** 2))
        if angular:
            v = -np.fromiter((c.dv for c in out), float, last)[w]
            sq_v += float(np.sum((v - np.interp(y, run.y, run.theta)) ** 2))
        n += int(w.sum())
    return math.sqrt(sq_z / n), (math.sqrt(sq_v / n) if angular else None)


def _read(item, i: int):
    from lfd_deburr.datasets import Dataset, read_dataset

    if isinstance(item, Dataset):
        return item
    if isinstance(item, (str, os.PathLike)):
        try:
            return read_dataset(item)
        except InputError as exc:
            raise InputError(
                f"{Path(item).name}:{exc.field}"
                if not exc.field.startswith(Path(item).name)
                else exc.field,
                exc.message,
            ) from None
    raise InputError(f"datasets[{i}]", f"must be a Dataset or a path, got {type(item).__name__}")


def _stored_pairs(pairs: TrainingPairs) -> dict:
    idx = _subsample(pairs.fn.size, MAX_STORED_PAIRS)
    r = lambda a: [round(float(x), 7) for x in a[idx]]  # noqa: E731
    return {
        "units": {"fn": "N", "ft": "N", "delta": "mm", "theta": "deg"},
        "fn": r(pairs.fn),
        "ft": r(pairs.ft),
        "delta": r(pairs.delta),
        "theta": r(pairs.theta),
        "dataset": [int(g) for g in pairs.group[idx]],
    }


def _selection_metrics(sel, pairs_y, X, unit: str) -> dict:
    pred = sel.model.predict(X)
    return {
        "estimator": sel.kind,
        "params": {
            k: (v if isinstance(v, (int, float, str, bool)) else str(v))
            for k, v in sel.params.items()
        },
        f"cv_rmse_{unit}": sel.cv_rmse,
        "n_splits": sel.n_splits,
        "grouped": sel.grouped,
        f"train_rmse_{unit}": float(np.sqrt(np.mean((pred - pairs_y) ** 2))),
    }


def train(
    datasets: Sequence,
    config: TrainConfig | dict | None = None,
    progress: Progress | None = None,
    dataset_ids: Sequence[str] | None = None,
    timings: dict | None = None,
    calibration: dict | None = None,
    weights: Sequence[int] | None = None,
    lineage: dict | None = None,
    parent: dict | None = None,
) -> dict[str, Any]:
    """Train a compensation model artifact from deflection datasets.

    Parameters
    ----------
    datasets : sequence of Dataset or path-like
        One or more ``deflection`` datasets (folders or ``.zip``, read and validated here).
    config : TrainConfig or dict, optional
        Options; defaults of :class:`TrainConfig`.
    progress : callable, optional
        ``progress(stage, fraction)``, fraction in [0, 1] of the whole job, stages ``read``,
        ``align``, ``fit deflection``, ``fit deviation``, ``tau replay``, ``done``.
    dataset_ids : sequence of str, optional
        Ids to record (e.g. the service's); ``Dataset.id`` (sha256[:16]) by default.
    timings : dict, optional
        Filled with seconds per stage (for benchmarks): ``read``, ``align``, ``fit``
        (``fit deflection`` + ``fit deviation``), ``tau``, ``total``.
    calibration : dict, optional
        The cell calibration profile the data came from, recorded in the artifact's
        provenance: ``{"hash": profile.content_hash(), "cell_name": ...}`` (the library
        does not read profiles; ``calibration`` and the service do).
    weights : sequence of int, optional
        Repeats of each dataset's pairs in the fit (>= 1; newest passes highest in a
        refine, :func:`lfd_deburr.learning.pass_weights`); all 1 by default.
    lineage : dict, optional
        A refine's provenance (``parent`` model, ``passes``: the pass-derived datasets,
        ``forgetting``), recorded as ``training.refined_from``.
    parent : dict, optional
        A refine's parent artifact: with ``config.check_passes`` the new model is kept
        back (InputError on ``refine``) unless its predicted next pass is no worse than
        the parent's on held-out blocks of the newest pass (:mod:`lfd_deburr.learning.refine`);
        the figures are in ``metrics.refine_check``.

    Returns
    -------
    dict
        The artifact (JSON-ready, format ``lfd-deburr/model@1``) with provenance
        (datasets, force ranges, config, library version) and metrics (CV scores, the τ
        replay curve, ``loop_gain`` and ``warnings``: a list of texts, e.g. a loop gain
        above 0.5).

    Raises
    ------
    InputError
        Bad config or dataset (field names the file and place), no usable pairs; a loop
        gain above 0.9 without ``force`` (field ``config.force``); a pass-derived dataset
        that cannot teach a force law (``<name>:forces``), a refine kept back (``refine``).
    """
    cfg = _config(config)
    if isinstance(datasets, (str, os.PathLike)) or not len(datasets):
        raise InputError("datasets", "give a non-empty list of deflection datasets")
    if dataset_ids is not None and len(dataset_ids) != len(datasets):
        raise InputError("dataset_ids", f"has {len(dataset_ids)} ids for {len(datasets)} datasets")
    timings = {} if timings is None else timings
    n_ds = len(datasets)

    def report(stage: str, fraction: float) -> None:
        if progress is not None:
            progress(stage, float(min(max(fraction, 0.0), 1.0)))

    # weights of the stages in the job's overall fraction (fits dominate)
    t0 = time.perf_counter()
    loaded, opened = [], []
    try:
        for i, item in enumerate(datasets):
            report("read", 0.1 * i / n_ds)
            loaded.append(_read(item, i))
            if loaded[-1] is not item:
                opened.append(loaded[-1])
        timings["read"] = time.perf_counter() - t0
        return _train_loaded(
            loaded, cfg, report, dataset_ids, timings, t0, calibration, weights, lineage, parent
        )
    finally:
        for ds in opened:  # temporary extractions of zips this call read
            ds.close()


def _train_loaded(
    loaded,
    cfg: TrainConfig,
    report,
    dataset_ids,
    timings: dict,
    t0: float,
    calibration: dict | None = None,
    weights: Sequence[int] | None = None,
    lineage: dict | None = None,
    parent: dict | None = None,
) -> dict[str, Any]:
    """The stages after reading: align, fit f_grind, check the loop gain, choose τ by
    replay, build the artifact; ``timings`` gets each stage's wall time (s)."""
    from lfd_deburr.control.artifact import build_artifact, calibration_ref

    t1 = time.perf_counter()
    runs, pairs = _align_all(loaded, cfg, report, dataset_ids, weights)
    timings["align"] = time.perf_counter() - t1
    passes = [i for i, ds in enumerate(loaded) if (ds.manifest.meta or {}).get("derived_from")]
    refine_check = None
    if cfg.check_passes and passes:
        _check_teachable(runs, loaded, passes)
        if parent is not None:
            refine_check = _check_next_pass(parent, runs, loaded, weights, cfg, passes[-1])

    def fit_progress(stage, frac):
        base = 0.2 if stage == "fit deflection" else 0.5
        report(stage, base + 0.3 * frac)

    t2 = time.perf_counter()
    fit = fit_models(pairs, cfg, fit_progress, timings)
    timings["fit"] = time.perf_counter() - t2
    gain, warnings = _check_loop_gain(fit, runs, loaded, cfg)
    if warnings:  # a short stage (the service keeps 64 characters); the text is in metrics
        report(
            "warning: loop gain unknown"
            if gain["value"] is None
            else f"warning: loop gain {gain['value']:.2f} > {LOOP_GAIN_WARN}",
            0.8,
        )
    t3 = time.perf_counter()
    replay = _tau_replay(fit, runs, cfg, report)
    timings["tau"] = time.perf_counter() - t3
    refs = [
        {"id": run.dataset_id, "sha256": ds.sha256, "name": ds.name}
        for run, ds in zip(runs, loaded)
    ]
    artifact = build_artifact(
        fit.z.model,
        replay["tau_z"],
        fit.v.model if fit.v else None,
        replay.get("tau_v"),
        alpha_z=cfg.alpha_z,
        alpha_v=cfg.alpha_v,
        datasets=refs,
        training=_training_record(cfg, pairs, runs, calibration_ref(calibration), weights, lineage),
        metrics={
            **_metrics(fit, pairs, cfg, replay, gain, warnings),
            **({} if refine_check is None else {"refine_check": refine_check}),
        },
        beyond_range=cfg.beyond_range,
    )
    timings["total"] = time.perf_counter() - t0
    report("done", 1.0)
    return artifact


#: what to do with a pass that cannot teach a force law (the refusal's second half)
_UNTEACHABLE_FIX = (
    "refine cannot learn from it. Learn what varies along the path with learning "
    "'iterate' on the parent model instead, and bring the model's range to the production "
    "force with calibration runs (a ramp) that reach it; config.check_passes = false "
    "trains on it anyway"
)


def _check_teachable(runs, loaded, passes) -> None:
    """InputError naming the first pass-derived dataset whose pairs cannot teach a force
    law (:func:`lfd_deburr.learning.refine.pass_teachability`)."""
    from lfd_deburr.learning.refine import pass_teachability

    for i in passes:
        verdict = pass_teachability(runs[i].fn, runs[i].delta, runs[i].y)
        if verdict["reason"]:
            raise InputError(f"{loaded[i].name}:forces", f"{verdict['reason']}; {_UNTEACHABLE_FIX}")


def _check_next_pass(parent: dict, runs, loaded, weights, cfg: TrainConfig, newest: int):
    """The refine's acceptance test: f_grind,z refitted without every other block of the
    newest pass, against the parent, on those blocks; InputError on ``refine`` when the
    refit's predicted next pass (RMS of δ − δ̂ there, each with its own range rule) is
    worse. Returns the figures (mm) for the metrics."""
    import dataclasses

    from lfd_deburr.control.artifact import CompensationModel
    from lfd_deburr.force_models.table import ForceTable
    from lfd_deburr.learning.refine import held_out_blocks, next_pass_rms

    run = runs[newest]
    held = held_out_blocks(run.y)
    if held.sum() < 2 or (~held).sum() < 2:
        return {"checked": False, "why": "the newest pass has too few bins to hold out"}
    keep = ~held
    part = dataclasses.replace(
        run,
        y=run.y[keep],
        fn=run.fn[keep],
        ft=run.ft[keep],
        delta=run.delta[keep],
        theta=run.theta[keep],
        count=run.count[keep],
    )
    check_runs = [part if i == newest else r for i, r in enumerate(runs)]
    pooled = pool_pairs(check_runs, None if weights is None else [int(w) for w in weights])
    fit = fit_models(pooled, cfg.model_copy(update={"angular": False}))
    refit = ForceTable(fit.z.model, beyond_range=cfg.beyond_range)
    parent_z, _ = CompensationModel.load(parent).tables()
    fn, ft = run.fn[held], run.ft[held]
    ft_in = ft if refit.two_inputs else None
    refit_rms = next_pass_rms(run.delta[held], refit.curve(fn, ft_in))
    parent_rms = next_pass_rms(
        run.delta[held], parent_z.curve(fn, ft if parent_z.two_inputs else None)
    )
    out = {
        "checked": True,
        "held_out_bins": int(held.sum()),
        "pass": loaded[newest].name,
        "refined_rms_mm": refit_rms,
        "parent_rms_mm": parent_rms,
    }
    if refit_rms > parent_rms:
        raise InputError(
            "refine",
            f"kept back: on the held-out half of pass {loaded[newest].name!r} "
            f"({out['held_out_bins']} bins) the refined model's predicted next-pass RMS is "
            f"{refit_rms:.4f} mm against the parent's {parent_rms:.4f} mm; keep the parent "
            "(and learn along the path with learning 'iterate')",
        )
    return out


def _align_all(loaded, cfg: TrainConfig, report, dataset_ids, weights=None):
    """Each dataset's force/scan pairs (progress 0.1–0.2); ``(runs, pooled pairs)``.
    InputError names the dataset, or ``datasets`` when too few pairs are left."""
    runs = []
    for i, ds in enumerate(loaded):
        report("align", 0.1 + 0.1 * i / len(loaded))
        label = dataset_ids[i] if dataset_ids is not None else ds.id
        try:
            runs.append(
                align_dataset(
                    ds,
                    cfg.bin_width,
                    cfg.trim_mm,
                    cfg.contact_fn,
                    cfg.min_force_samples,
                    dataset_id=label,
                )
            )
        except InputError as exc:
            raise InputError(f"{ds.name}:{exc.field}", exc.message) from None
    pairs = pool_pairs(runs, None if weights is None else [int(w) for w in weights])
    if pairs.fn.size < 2 * cfg.cv_folds:
        raise InputError(
            "datasets",
            f"only {pairs.fn.size} training pairs after alignment; "
            f"need at least {2 * cfg.cv_folds} (longer runs or a finer bin_width)",
        )
    return runs, pairs


def _tau_replay(fit, runs, cfg: TrainConfig, report) -> dict[str, Any]:
    """τ_z (and τ_v) of least replay RMSE over :func:`tau_grid` (progress 0.8–0.99): the
    metrics' ``tau_replay`` block (thesis 6.2.1)."""
    taus = tau_grid(cfg)
    rmse_z, rmse_v = [], []
    for j, tau in enumerate(taus):
        report("tau replay", 0.8 + 0.19 * j / len(taus))
        rz, rv = replay_rmse(_candidate(fit, float(tau), float(tau), cfg), runs, dt=cfg.dt)
        rmse_z.append(rz)
        rmse_v.append(rv)
    jz = int(np.argmin(rmse_z))
    replay: dict[str, Any] = {
        "method": "replay of the recorded Fn(t) through the compensator, RMSE of the "
        "state against the measured δ(y(t)), θ(y(t)) (thesis 6.2.1)",
        "tau_s": [float(t) for t in taus],
        "rmse_z_mm": rmse_z,
        "tau_z": float(taus[jz]),
        "rmse_z_at_tau_mm": rmse_z[jz],
        "at_grid_edge_z": jz in (0, len(taus) - 1),
    }
    if cfg.angular:
        jv = int(np.argmin(rmse_v))
        replay["rmse_v_deg"] = rmse_v
        replay["tau_v"] = float(taus[jv])
        replay["rmse_v_at_tau_deg"] = rmse_v[jv]
        replay["at_grid_edge_v"] = jv in (0, len(taus) - 1)
    return replay


def _metrics(fit, pairs, cfg: TrainConfig, replay, gain, warnings) -> dict[str, Any]:
    """The artifact's ``metrics``: cross-validation, selection metrics per model, the τ
    replay, the loop gain and the warnings."""
    X = pairs.X(cfg.inputs)
    metrics: dict[str, Any] = {
        "cv": fit.cv_info,
        "deflection": _selection_metrics(fit.z, pairs.delta, X, "mm"),
        "tau_replay": replay,
        "loop_gain": gain,
        "warnings": warnings,
    }
    if cfg.angular:
        metrics["deviation"] = _selection_metrics(fit.v, pairs.theta, X, "deg")
    return metrics


def _training_record(
    cfg: TrainConfig, pairs, runs, calibration_ref, weights=None, lineage=None
) -> dict[str, Any]:
    """The artifact's ``training``: config, input and value ranges, alignment, the pairs
    kept, library version and the calibration it was trained under."""
    training = {
        "config": cfg.model_dump(mode="json"),
        "inputs": ["fn"] if cfg.inputs == "fn" else ["fn", "ft"],
        "ft_range": [float(pairs.ft.min()), float(pairs.ft.max())],
        "delta_range_mm": [float(pairs.delta.min()), float(pairs.delta.max())],
        "theta_range_deg": [float(pairs.theta.min()), float(pairs.theta.max())],
        "n_pairs": int(pairs.fn.size),
        "alignment": {
            "rule": TRIM_RULE,
            "bin_width_mm": cfg.bin_width,
            "trim_mm": cfg.trim_mm,
            "contact_fn_n": cfg.contact_fn,
            "runs": [r.summary() for r in runs],
        },
        "pairs": _stored_pairs(pairs),
        "library_version": __version__,
        "calibration": calibration_ref,
    }
    if weights is not None:
        training["weights"] = [int(w) for w in weights]
    if lineage is not None:
        training["refined_from"] = dict(lineage)
    return training
