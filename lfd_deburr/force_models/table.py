"""Real-time evaluation of a force model: a dense table with linear interpolation.

A scikit-learn ``predict`` costs more than a control cycle's budget (benchmarks/README.md). At load
time the model is sampled on a fine grid over [0, L] (and [0, L] in Ft for a two-input
model) and each cycle interpolates it with plain float arithmetic — no allocation, no numpy
call. :meth:`ForceTable.max_error` measures the interpolation error against ``predict``
between the nodes (well below a micrometre for the default grids).

The table is also where the run-time rule for forces outside the training range lives
(the rule is in the values, so it costs the per-cycle path nothing). Along Fn, with the
training force range [Fn_lo, Fn_max] and the force limit L:

- ``0 <= Fn <= Fn_lo`` (light contact, below the data): the straight line from f(0) = 0 to
  the model's value at Fn_lo;
- ``Fn_lo <= Fn <= Fn_max``: the model;
- ``Fn_max < Fn < L``: ``beyond_range="hold"`` (default) keeps the value at Fn_max,
  ``"extrapolate"`` follows the fitted curve, ``"slope"`` continues the straight line from
  the value at Fn_max with a bounded slope (:func:`bounded_slope`: the model's slope over
  the top quarter of its range, clipped to [0, f(Fn_max)/Fn_max], the mean compliance from
  0 — so the model's gain beyond the range never exceeds one it has inside, which the
  training's loop-gain check accepted); the compensator flags all three ``extrapolating``;
- ``Fn >= L`` (and ``Fn <= 0``): 0 — no correction at the force limit (the compensator
  then asks for zero and the output clamp brings the correction there at the rate limit).

Monotone envelope (``monotone=True``, the default): a deflection or deviation grows with
the force (a compliance does not give way less under more load), but a curve fitted to
noisy data can wiggle, and a wiggle would make the correction *shrink* as the force rises.
So the magnitude is replaced by its running maximum along Fn, with the sign s the model has
at Fn_max: ``s·f ← max_{Fn' <= Fn} max(0, s·f(Fn'))``; for a two-input model the running
maximum is taken over Fn' <= Fn and Ft' <= Ft, so the correction never shrinks along any
path on which both forces rise (Ft = μ Fn in a pass). Where the model already rises (the
usual case) this changes nothing; a fitted dip is filled up to the level before it, and a
wrong-signed stretch near Fn = 0 is set to 0. Linear interpolation between monotone nodes
is monotone, so the per-cycle value is too.
"""

from __future__ import annotations

from array import array
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike

from lfd_deburr.errors import InputError

if TYPE_CHECKING:  # for the annotations only: the estimators import scikit-learn
    from lfd_deburr.force_models.base import ForceModel

__all__ = [
    "BEYOND_RANGE",
    "ForceTable",
    "bounded_slope",
    "check_beyond_range",
    "shape_along_fn",
]

#: What the correction does between the top of the training range and the force limit.
BEYOND_RANGE = ("hold", "extrapolate", "slope")
#: share of the training range (from its top) whose secant is the slope of ``"slope"``
SLOPE_SPAN = 0.25


def check_beyond_range(value: Any, field: str = "beyond_range") -> str:
    """``value`` if it is one of :data:`BEYOND_RANGE`, else :class:`InputError` on ``field``."""
    if value not in BEYOND_RANGE:
        raise InputError(field, f"must be one of {list(BEYOND_RANGE)}, got {value!r}")
    return str(value)


def bounded_slope(at: Callable[[float], np.ndarray], fn_range: tuple[float, float]) -> np.ndarray:
    """The slope of ``beyond_range="slope"`` (model unit per N), per column.

    s_top = (f(Fn_max) − f(Fn_max − a)) / a over the top :data:`SLOPE_SPAN` of the range
    (a = SLOPE_SPAN·(Fn_max − Fn_lo)), clipped in magnitude to [0, |f(Fn_max)| / Fn_max]
    and given the sign of f(Fn_max): never steeper than the mean compliance from Fn = 0,
    never turning back.

    Parameters
    ----------
    at : callable
        ``at(fn) -> ndarray, shape (m,)``: model values at one force (N).
    fn_range : (float, float)
        Training range [Fn_lo, Fn_max] (N).

    Returns
    -------
    ndarray, shape (m,)
    """
    lo, hi = (max(0.0, float(v)) for v in fn_range)
    top = at(hi)
    if hi <= 0.0:
        return np.zeros_like(top)
    span = max(SLOPE_SPAN * (hi - lo), 1e-9)
    local = (top - at(hi - span)) / span
    sign = np.where(top < 0.0, -1.0, 1.0)
    slope: np.ndarray = sign * np.clip(sign * local, 0.0, np.abs(top) / hi)
    return slope


def shape_along_fn(
    values: np.ndarray,
    fn: np.ndarray,
    fn_range: tuple[float, float],
    force_limit: float,
    beyond_range: str = "hold",
    monotone: bool = True,
) -> np.ndarray:
    """Apply the run-time rule (module docstring) to model values on an Fn grid.

    Parameters
    ----------
    values : ndarray, shape (n,) or (n, m)
        Model values at the increasing forces ``fn`` (axis 0; columns: Ft values).
    fn : ndarray, shape (n,)
        Normal forces (N), increasing, from 0 to at most L.
    fn_range : (float, float)
        Training range [Fn_lo, Fn_max] (N) of the data (not counting the f(0) anchor).
    force_limit : float
        L (N).
    beyond_range : {"hold", "extrapolate", "slope"}
    monotone : bool
        Apply the monotone envelope.

    Returns
    -------
    ndarray, same shape as ``values``
    """
    check_beyond_range(beyond_range)
    out = np.array(values, dtype=float, copy=True)
    col = out if out.ndim == 2 else out[:, None]
    lo, hi = (max(0.0, float(v)) for v in fn_range)

    def at(f0: float) -> np.ndarray:  # model values at force f0, per column (interpolated)
        return np.array([np.interp(f0, fn, col[:, j]) for j in range(col.shape[1])])

    top = at(hi)
    if lo > 0.0:
        edge = at(lo)
        below = fn < lo
        col[below] = fn[below, None] / lo * edge
    if beyond_range == "hold":
        col[fn > hi] = top
    elif beyond_range == "slope":
        above = fn > hi
        col[above] = top + (fn[above, None] - hi) * bounded_slope(at, (lo, hi))
    if monotone:
        # one sign for the whole table: that of the value at the top of the range
        sign = -1.0 if top.mean() < 0.0 else 1.0
        env = np.maximum.accumulate(np.maximum(sign * col, 0.0), axis=0)
        if col.shape[1] > 1:  # (Fn, Ft): also along Ft, so any path on which both rise
            env = np.maximum.accumulate(env, axis=1)
        col[:] = sign * env
    # f(0) = 0. A node at L keeps its value: it only shapes the interpolation just below
    # L (so the last cell does not dip); at L itself the evaluator answers 0.
    col[(fn <= 0.0) | (fn > force_limit)] = 0.0
    return out


class ForceTable:
    """A force model tabulated for the per-cycle path, with the run-time range rule.

    Parameters
    ----------
    model : ForceModel
        A fitted force model (any estimator).
    nodes : int or None
        Grid points per force axis; 4097 for Fn alone, 257 per axis for (Fn, Ft).
    beyond_range : {"hold", "extrapolate", "slope"}
        Between the top of the training range and the force limit: keep the value at the
        top (``"hold"``), follow the fitted curve (``"extrapolate"``) or continue at a
        bounded slope (``"slope"``, :func:`bounded_slope`).
    monotone : bool
        Apply the monotone envelope (module docstring).

    Attributes
    ----------
    force_limit : float
        L (N): at or above it in Fn, and at Fn <= 0, the value is 0.
    two_inputs : bool
        The model takes (Fn, Ft).
    valid_fn_range : tuple[float, float]
        Fn range (N) the model was trained on (the f(0) anchor included).
    beyond_range : str
        The rule in the values.
    std_threshold : float
        Predictive std (model unit) above which a value is flagged uncertain: 3× the std
        over the training samples; inf when the model has no predictive std.
    """

    def __init__(
        self,
        model: ForceModel,
        nodes: int | None = None,
        beyond_range: str = "hold",
        monotone: bool = True,
    ) -> None:
        self.model = model
        self.force_limit = float(model.force_limit)
        self.two_inputs = model.n_features_in_ == 2
        self.valid_fn_range = model.valid_fn_range
        self.beyond_range = check_beyond_range(beyond_range)
        self.monotone = bool(monotone)
        ft_hi = model.ft_range_[1] if model.ft_range_ is not None and self.two_inputs else 0.0
        self.valid_ft_hi = ft_hi
        n = nodes or (257 if self.two_inputs else 4097)
        self._n = n
        self._scale = (n - 1) / self.force_limit  # nodes per N
        grid = np.linspace(0.0, self.force_limit, n)
        self.grid = grid
        if self.two_inputs:
            fn, ft = np.meshgrid(grid, grid, indexing="ij")
            X = np.c_[fn.ravel(), ft.ravel()]
        else:
            X = grid[:, None]
        has_std = hasattr(model, "sigma_")
        if has_std:
            raw, std = model.predict(X, return_std=True)
            # A query whose predictive std exceeds 3× the std where the data were is a guess
            # (a gap in the training forces, or beyond them).
            self.std_threshold = 3.0 * model.training_std_
            self._std: array[float] | None = array("d", std)
        else:
            raw = model.predict(X)
            self.std_threshold = float("inf")
            self._std = None
        shape = (n, n) if self.two_inputs else (n,)
        raw = raw.reshape(shape)
        # the range rule without the envelope: what max_error compares against
        self._ruled = shape_along_fn(
            raw, grid, model.fn_range_, self.force_limit, self.beyond_range, monotone=False
        )
        values = shape_along_fn(
            raw, grid, model.fn_range_, self.force_limit, self.beyond_range, self.monotone
        )
        self._values: array[float] = array("d", values.ravel())
        self.evaluate = self._make_evaluator()

    def curve(self, fn: ArrayLike, ft: ArrayLike | None = None) -> np.ndarray:
        """Table values (what the compensator uses) at the forces ``fn`` (N), vectorised
        over a loop of :meth:`evaluate`; ``ft`` defaults to 0, or to r·Fn (the data's median
        Ft/Fn) for a two-input model."""
        fns = np.atleast_1d(np.asarray(fn, dtype=float))
        if ft is None:
            ft = self.model.ft_ratio_ * fns if self.two_inputs else np.zeros_like(fns)
        fts = np.broadcast_to(np.asarray(ft, dtype=float), fns.shape)
        return np.array([self.evaluate(a, b) for a, b in zip(fns.tolist(), fts.tolist())])

    def tabulated(self) -> tuple[array[float], int, float, array[float] | None]:
        """The table as :meth:`evaluate` and :meth:`std` read it: ``(values, n, scale,
        std)`` — the node values (``n`` of them, or ``n × n`` row-major by Fn then Ft, in
        the model's unit), the nodes per axis, the nodes per N (1/N), and the predictive std
        per node (None for a model without one). What a compiled twin of the evaluator
        (:mod:`lfd_deburr.cell.cycle`) reads; not to be modified."""
        return self._values, self._n, self._scale, self._std

    def _make_evaluator(self) -> Callable[[float, float], float]:
        """A closure ``(fn, ft) -> value``: locals instead of attribute look-ups (~3× faster)."""
        v, n, scale = self._values, self._n, self._scale
        n1 = n - 1
        if not self.two_inputs:

            def evaluate_1(fn: float, ft: float = 0.0) -> float:
                u = fn * scale
                if u <= 0.0 or u >= n1:
                    return 0.0
                i = int(u)
                lo = v[i]
                return lo + (v[i + 1] - lo) * (u - i)

            return evaluate_1

        w_max = n1 - 1e-9

        def evaluate(fn: float, ft: float = 0.0) -> float:
            u = fn * scale
            if u <= 0.0 or u >= n1:
                return 0.0
            w = ft * scale
            w = 0.0 if w <= 0.0 else (w_max if w >= n1 else w)
            i = int(u)
            j = int(w)
            a = u - i
            b = w - j
            k = i * n + j
            top = v[k] + (v[k + 1] - v[k]) * b
            k += n
            bottom = v[k] + (v[k + 1] - v[k]) * b
            return top + (bottom - top) * a

        return evaluate

    def __call__(self, fn: float, ft: float = 0.0) -> float:
        """Value at (Fn, Ft) in N, by (bi)linear interpolation; 0 outside (0, L)."""
        return self.evaluate(fn, ft)

    def std(self, fn: float, ft: float = 0.0) -> float:
        """Predictive std at (Fn, Ft) (nearest node below); 0 for models without one."""
        if self._std is None:
            return 0.0
        u = min(max(fn * self._scale, 0.0), self._n - 1)
        if not self.two_inputs:
            return self._std[int(u)]
        w = min(max(ft * self._scale, 0.0), self._n - 1)
        return self._std[int(u) * self._n + int(w)]

    def max_error(self, n_samples: int = 2000, seed: int = 0) -> float:
        """Largest |table − predict| (model unit) at random forces in the training range.

        Fn is drawn inside the training range (away from its edges by one grid cell, where
        the range rule starts) and only where the monotone envelope leaves the cell's nodes
        as the model had them: the error of the interpolation, not of the rule.
        """
        rng = np.random.default_rng(seed)
        cell = self.force_limit / (self._n - 1)
        lo, hi = self.model.fn_range_
        lo, hi = max(lo, 0.0) + cell, min(hi, self.force_limit) - cell
        X = rng.uniform(0.0, self.force_limit, size=(n_samples, 2 if self.two_inputs else 1))
        X[:, 0] = rng.uniform(lo, hi, n_samples)
        ruled = np.asarray(self._ruled).ravel()
        values = np.asarray(self._values)
        same = ruled == values
        i = (X[:, 0] * self._scale).astype(int)
        if self.two_inputs:
            j = np.minimum((X[:, 1] * self._scale).astype(int), self._n - 2)
            k = i * self._n + j
            keep = same[k] & same[k + 1] & same[k + self._n] & same[k + self._n + 1]
        else:
            keep = same[i] & same[i + 1]
        X = X[keep]
        if not X.size:
            return 0.0
        exact = self.model.predict(X)
        approx = np.array([self(*row) for row in X])
        return float(np.abs(exact - approx).max())
