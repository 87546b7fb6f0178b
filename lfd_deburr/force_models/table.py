"""Real-time evaluation of a force model: a dense table with linear interpolation.

A scikit-learn ``predict`` costs tens of microseconds; a control cycle has a few. At load
time the model is sampled on a fine grid over [0, L] (and [0, L] in Ft for a two-input
model) and each cycle interpolates it with plain float arithmetic — no allocation, no numpy
call. :meth:`ForceTable.max_error` measures the interpolation error against ``predict``
between the nodes (well below a micrometre for the default grids).
"""

from __future__ import annotations

from array import array

import numpy as np

from lfd_deburr.force_models.base import ForceModel

__all__ = ["ForceTable"]


class ForceTable:
    """A force model tabulated for the per-cycle path.

    Parameters
    ----------
    model : ForceModel
        A fitted force model (any estimator).
    nodes : int or None
        Grid points per force axis; 4097 for Fn alone, 257 per axis for (Fn, Ft).

    Attributes
    ----------
    force_limit : float
        L (N): outside [0, L] in Fn the value is 0 (the model's anchors).
    two_inputs : bool
        The model takes (Fn, Ft).
    valid_fn_range : tuple[float, float]
        Fn range (N) the model was trained on (anchors included).
    std_threshold : float
        Predictive std (model unit) above which a value is flagged uncertain: 3× the std
        over the training samples; inf when the model has no predictive std.
    """

    def __init__(self, model: ForceModel, nodes: int | None = None):
        self.model = model
        self.force_limit = float(model.force_limit)
        self.two_inputs = model.n_features_in_ == 2
        self.valid_fn_range = model.valid_fn_range
        ft_hi = model.ft_range_[1] if self.two_inputs else 0.0
        self.valid_ft_hi = ft_hi
        n = nodes or (257 if self.two_inputs else 4097)
        self._n = n
        self._scale = (n - 1) / self.force_limit  # nodes per N
        grid = np.linspace(0.0, self.force_limit, n)
        if self.two_inputs:
            fn, ft = np.meshgrid(grid, grid, indexing="ij")
            X = np.c_[fn.ravel(), ft.ravel()]
        else:
            X = grid[:, None]
        has_std = hasattr(model, "sigma_")
        if has_std:
            values, std = model.predict(X, return_std=True)
            # A query whose predictive std exceeds 3× the std where the data were is a guess
            # (a gap in the training forces, or beyond them).
            self.std_threshold = 3.0 * model.training_std_
            self._std = array("d", std)
        else:
            values = model.predict(X)
            self.std_threshold = float("inf")
            self._std = None
        self._values = array("d", values)
        self.evaluate = self._make_evaluator()

    def _make_evaluator(self):
        """A closure ``(fn, ft) -> value``: locals instead of attribute look-ups (~3× faster)."""
        v, n, scale = self._values, self._n, self._scale
        n1 = n - 1
        if not self.two_inputs:
            def evaluate(fn: float, ft: float = 0.0) -> float:
                u = fn * scale
                if u <= 0.0 or u >= n1:
                    return 0.0
                i = int(u)
                lo = v[i]
                return lo + (v[i + 1] - lo) * (u - i)
            return evaluate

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
        """Model value at (Fn, Ft) in N, by (bi)linear interpolation; 0 outside (0, L)."""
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
        """Largest |table − predict| (model unit) at random forces inside the grid.

        Fn is drawn between the first and the last grid cell: a two-input model steps to 0
        at Fn = 0 and Fn = L for Ft ≠ 0 (the hard anchor), which the table spreads over one
        cell (L / (nodes − 1) N) by design.
        """
        rng = np.random.default_rng(seed)
        cell = self.force_limit / (self._n - 1)
        X = rng.uniform(0.0, self.force_limit, size=(n_samples, 2 if self.two_inputs else 1))
        X[:, 0] = rng.uniform(cell, self.force_limit - cell, n_samples)
        exact = self.model.predict(X)
        approx = np.array([self(*row) for row in X])
        return float(np.abs(exact - approx).max())
