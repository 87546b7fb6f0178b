"""What every f_grind estimator shares: input checks, the anchor f(0) = 0, the range.

A force model maps grinding forces to a deflection (mm) or a deviation (deg):
``X`` has one column (Fn, N) or two (Fn, Ft, N). Subclasses fit a raw function ``h`` on
forces scaled by the force limit L; this base then enforces the anchor of thesis §7.1
*exactly*:

    f(Fn, Ft) = h(Fn, Ft) − h(0, 0),     f = 0 for Fn ≤ 0

so no force means no deflection. The anchor also enters the fit as pseudo samples (as in
the thesis). The thesis's second anchor, f = 0 at the force limit, is *not* fitted: it
bends the curve down between the highest trained force and L, so the correction would
shrink as the force grows. What happens beyond the training range (hold the edge value or
extrapolate, and no correction at or above L) is a run-time rule, applied by
:class:`~lfd_deburr.force_models.table.ForceTable`; :meth:`ForceModel.predict` is the
fitted curve itself.
"""

from __future__ import annotations

from typing import Any, Self, cast

import numpy as np
from numpy.typing import ArrayLike
from sklearn.base import BaseEstimator, RegressorMixin
from sklearn.utils.validation import check_is_fitted

from lfd_deburr._validation import finite_array
from lfd_deburr.errors import InputError, OutOfRangeError

__all__ = ["ForceModel", "check_forces", "check_training_pairs"]

FEATURE_NAMES = ("fn", "ft")
#: a force range (lo, hi) in N
Range = tuple[float, float]


def check_forces(X: ArrayLike, n_features: int | None = None) -> np.ndarray:
    """``X`` as a float array (n, 1 | 2) of forces (N); raise naming the bad row/column."""
    A = finite_array(X, "X")
    if A.ndim == 1:
        A = A[:, None]
    if A.ndim != 2 or A.shape[1] not in (1, 2):
        raise InputError("X", f"must have shape (n, 1) [Fn] or (n, 2) [Fn, Ft], got {A.shape}")
    if n_features is not None and A.shape[1] != n_features:
        raise InputError("X", f"has {A.shape[1]} columns; the model was fitted on {n_features}")
    return A


def check_training_pairs(X: ArrayLike, y: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Forces ``X`` (n, 1 | 2) in N and targets ``y`` (n,), checked to match row for row."""
    A = check_forces(X)
    b = finite_array(y, "y", ndim=1)
    if b.shape[0] != A.shape[0]:
        raise InputError("y", f"has {b.shape[0]} values but X has {A.shape[0]} rows")
    return A, b


class ForceModel(RegressorMixin, BaseEstimator):
    """Base class of the f_grind estimators (see module docstring).

    Subclasses define ``__init__`` (parameters only, scikit-learn style), ``_fit_raw``,
    ``_predict_raw`` and the JSON state hooks ``_state`` / ``_load_state``.
    """

    kind = "base"
    # fitted attributes (scikit-learn's trailing underscore), set by fit() or a load
    n_features_in_: int
    fn_range_: tuple[float, float]
    ft_range_: tuple[float, float] | None
    ft_ratio_: float
    anchor_value_: float

    # -- fitting ------------------------------------------------------------------------
    def fit(self, X: ArrayLike, y: ArrayLike) -> Self:
        """Fit on forces ``X`` (n, 1 | 2) in N and targets ``y`` (n,) in mm or deg.

        Returns
        -------
        self
        """
        X, y = check_training_pairs(X, y)
        if X.shape[0] < 3:
            raise InputError("X", f"needs at least 3 samples, got {X.shape[0]}")
        limit = float(self.force_limit)
        if not limit > 0:
            raise InputError("force_limit", f"must be > 0 N, got {limit}")
        if X[:, 0].max() >= limit:
            raise InputError(
                "X",
                f"training forces reach the force limit {limit} N "
                f"(max Fn = {X[:, 0].max():.3g} N): raise force_limit",
            )
        self.n_features_in_ = X.shape[1]
        self.fn_range_ = (float(X[:, 0].min()), float(X[:, 0].max()))
        self.ft_range_ = (float(X[:, 1].min()), float(X[:, 1].max())) if X.shape[1] == 2 else None
        self.ft_ratio_ = self._ft_ratio(X)
        if self.anchors:
            X, y = self._with_anchors(X, y)
        self._fit_raw(X / limit, y)
        self._set_anchor_values()
        return self

    def _set_anchor_values(self) -> None:
        """Raw h at zero force, subtracted by :meth:`predict` (derived, not stored)."""
        self.anchor_value_ = float(self._predict_raw(np.zeros((1, self.n_features_in_)))[0])

    @staticmethod
    def _ft_ratio(X: np.ndarray) -> float:
        """Median Ft/Fn of the samples in contact (the path Ft = r Fn of plots and tables)."""
        if X.shape[1] == 1:
            return 0.0
        contact = X[:, 0] > 1e-6 * max(1.0, X[:, 0].max())
        return float(np.median(X[contact, 1] / X[contact, 0])) if contact.any() else 0.0

    def _with_anchors(self, X: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Append pseudo samples f(0) = 0 (thesis §7.1), ~2 % of n."""
        k = max(1, int(round(0.02 * X.shape[0])))
        return np.vstack([X, np.zeros((k, X.shape[1]))]), np.concatenate([y, np.zeros(k)])

    # -- prediction ---------------------------------------------------------------------
    def predict(
        self, X: ArrayLike, return_std: bool = False, strict: bool = False
    ) -> Any:  # ndarray, or (ndarray, ndarray) with return_std
        """Predicted deflection (mm) or deviation (deg) for forces ``X`` (n, 1 | 2) in N.

        The fitted curve, also beyond the training range (the run-time rule for forces
        there is :class:`~lfd_deburr.force_models.table.ForceTable`'s).

        Parameters
        ----------
        X : array_like, shape (n, 1) or (n, 2)
            Fn (and Ft), N.
        return_std : bool
            Also return the predictive standard deviation (``bayes`` only).
        strict : bool
            Raise :class:`OutOfRangeError` for a force outside the training range instead
            of extrapolating (see :meth:`extrapolating`).

        Returns
        -------
        y : ndarray, shape (n,)
        std : ndarray, shape (n,), only with ``return_std``
        """
        check_is_fitted(self, "fn_range_")
        X = check_forces(X, self.n_features_in_)
        if strict:
            out = self.extrapolating(X)
            if out.any():
                i = int(np.argmax(out))
                lo, hi = self.valid_fn_range
                raise OutOfRangeError(
                    f"X[{i}, 0]",
                    f"Fn = {X[i, 0]:.4g} N is outside the training range [{lo:.4g}, {hi:.4g}] N",
                )
        limit = float(self.force_limit)
        Xs = X / limit
        f = self._predict_raw(Xs)
        if self.anchors:
            f -= self.anchor_value_
            f[Xs[:, 0] <= 0.0] = 0.0
        if return_std:
            return f, self._predict_std(Xs)
        return f

    def _predict_std(self, Xs: np.ndarray) -> np.ndarray:
        raise InputError("return_std", f"the {self.kind!r} model has no predictive std")

    @property
    def valid_fn_range(self) -> tuple[float, float]:
        """Fn range (N) the model knows: the data's, down to 0 when anchored at f(0) = 0."""
        lo, hi = self.fn_range_
        return (min(0.0, lo) if self.anchors else lo), hi

    def extrapolating(self, X: ArrayLike) -> np.ndarray:
        """Boolean mask (n,): the force lies outside the training range."""
        check_is_fitted(self, "fn_range_")
        A = check_forces(X, self.n_features_in_)
        lo, hi = self.valid_fn_range
        out: np.ndarray = (A[:, 0] < lo) | (A[:, 0] > hi)
        if self.ft_range_ is not None:
            out |= (A[:, 1] < min(0.0, self.ft_range_[0])) | (A[:, 1] > self.ft_range_[1])
        return out

    # -- hooks ---------------------------------------------------------------------------
    def _fit_raw(self, Xs: np.ndarray, y: np.ndarray) -> None:  # pragma: no cover - abstract
        raise TypeError(f"{type(self).__name__} must implement _fit_raw")

    def _predict_raw(self, Xs: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise TypeError(f"{type(self).__name__} must implement _predict_raw")

    def _state(self) -> dict[str, Any]:
        """Fitted attributes as JSON-ready values (see :mod:`lfd_deburr.force_models.codec`)."""
        return {
            "n_features_in": self.n_features_in_,
            "fn_range": list(self.fn_range_),
            "ft_range": None if self.ft_range_ is None else list(self.ft_range_),
            "ft_ratio": self.ft_ratio_,
        }

    def _load_state(self, state: dict[str, Any]) -> None:
        self.n_features_in_ = int(state["n_features_in"])
        # as _state() wrote them: two floats each
        self.fn_range_ = cast(Range, tuple(float(v) for v in state["fn_range"]))
        self.ft_range_ = (
            None
            if state["ft_range"] is None
            else cast(Range, tuple(float(v) for v in state["ft_range"]))
        )
        self.ft_ratio_ = float(state["ft_ratio"])

    def _finish_load(self) -> None:
        """Recompute derived attributes once the subclass state is loaded."""
        self._set_anchor_values()
