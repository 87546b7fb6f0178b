"""Cross-validated choice of the force model and its hyper-parameters (docs/design.md §4.5).

With ``groups`` (one label per sample, e.g. the dataset a pair came from) the folds are
grouped, so the score is measured on runs the model has never seen.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from sklearn.model_selection import GridSearchCV, GroupKFold, KFold

from lfd_deburr._validation import positive_int
from lfd_deburr.errors import InputError
from lfd_deburr.force_models.base import ForceModel, check_training_pairs
from lfd_deburr.force_models.codec import FORCE_MODELS

__all__ = ["DEFAULT_GRIDS", "Selection", "select_force_model"]

#: hyper-parameter grids searched per estimator
DEFAULT_GRIDS: dict[str, dict[str, list[Any]]] = {
    "rbf": {"n_basis": [4, 6, 8, 12], "width": [0.5, 1.0, 1.5], "alpha": [1e-4, 1e-2, 1.0]},
    "bayes": {"n_basis": [4, 6, 8, 12], "width": [0.5, 1.0, 1.5]},
    "mlp": {"n_hidden": [5, 10, 20], "alpha": [1e-4, 1e-2, 1.0]},
}


@dataclass
class Selection:
    """Outcome of :func:`select_force_model`.

    Attributes
    ----------
    model : ForceModel
        The best estimator, refitted on all the data.
    kind : str
        Its estimator name.
    params : dict
        Its hyper-parameters.
    cv_rmse : dict[str, float]
        Best cross-validated RMSE (target unit) of each estimator tried.
    n_splits : int
        Folds used.
    grouped : bool
        Whether folds were grouped (scores on unseen groups).
    """

    model: ForceModel
    kind: str
    params: dict[str, Any]
    cv_rmse: dict[str, float] = field(default_factory=dict)
    n_splits: int = 0
    grouped: bool = False


def select_force_model(
    X: ArrayLike,
    y: ArrayLike,
    groups: ArrayLike | None = None,
    estimator: str = "auto",
    force_limit: float = 40.0,
    cv: int = 5,
    grids: dict[str, dict[str, list[Any]]] | None = None,
    random_state: int = 0,
    scoring: Callable[..., float] | None = None,
) -> Selection:
    """Pick the estimator and hyper-parameters with the lowest cross-validated RMSE.

    Parameters
    ----------
    X : array_like, shape (n, 1) or (n, 2)
        Forces Fn (and Ft), N.
    y : array_like, shape (n,)
        Deflection (mm) or deviation (deg).
    groups : array_like, shape (n,), optional
        Group label of each sample (e.g. dataset id): folds never split a group.
    estimator : {"auto", "rbf", "bayes", "mlp"}
        One estimator, or all of them compared.
    force_limit : float
        The cell's force limit (N), passed to every estimator.
    cv : int
        Number of folds (at most the number of groups), ≥ 2.
    grids : dict, optional
        Override :data:`DEFAULT_GRIDS` per estimator.
    random_state : int
        Seed of the fold shuffling and of the MLP initialisation.
    scoring : callable, optional
        ``scoring(estimator, X, y) -> score`` (greater is better, the negated RMSE in the
        target unit), as scikit-learn scorers; the plain negated RMSE by default.

    Returns
    -------
    Selection
    """
    X, y = check_training_pairs(X, y)
    cv = positive_int(cv, "cv", minimum=2)
    kinds = list(FORCE_MODELS) if estimator == "auto" else [estimator]
    if any(k not in FORCE_MODELS for k in kinds):
        raise InputError(
            "estimator", f"must be 'auto' or one of {sorted(FORCE_MODELS)}, got {estimator!r}"
        )
    grids = {**DEFAULT_GRIDS, **(grids or {})}
    if groups is not None:
        groups = np.asarray(groups)
        if groups.shape[0] != X.shape[0]:
            raise InputError("groups", f"has {groups.shape[0]} labels but X has {X.shape[0]} rows")
        n_groups = len(np.unique(groups))
        if n_groups < 2:
            raise InputError("groups", "grouped cross-validation needs at least 2 groups")
        splitter = GroupKFold(n_splits=min(cv, n_groups))
    else:
        if X.shape[0] < 2 * cv:
            raise InputError("X", f"needs at least {2 * cv} samples for {cv}-fold CV")
        splitter = KFold(n_splits=cv, shuffle=True, random_state=random_state)

    best: tuple[str, ForceModel, dict[str, Any]] | None = None
    scores: dict[str, float] = {}
    for kind in kinds:
        base = FORCE_MODELS[kind](force_limit=force_limit)
        if "random_state" in base.get_params():
            base.set_params(random_state=random_state)
        search = GridSearchCV(
            base,
            grids[kind],
            cv=splitter,
            scoring=scoring or "neg_root_mean_squared_error",
            error_score="raise",
        )
        search.fit(X, y, groups=groups)
        scores[kind] = float(-search.best_score_)
        if best is None or scores[kind] < scores[best[0]]:
            best = (kind, search.best_estimator_, search.best_params_)
    assert best is not None  # kinds is never empty
    kind, model, params = best
    return Selection(
        model=model,
        kind=kind,
        params=dict(params),
        cv_rmse=scores,
        n_splits=splitter.get_n_splits(),
        grouped=groups is not None,
    )
