"""f_grind estimators: force (N) → deflection (mm) or deviation (deg) (docs/design.md §4.5).

from lfd_deburr.force_models import RBFForceModel, select_force_model
model = RBFForceModel(force_limit=40.0).fit(X, delta)     # X (n, 1) Fn or (n, 2) Fn, Ft
choice = select_force_model(X, delta, groups=dataset_ids)  # grouped CV over rbf/bayes/mlp
"""

from lfd_deburr.force_models.base import ForceModel, check_forces
from lfd_deburr.force_models.codec import FORCE_MODELS, model_from_dict, model_to_dict
from lfd_deburr.force_models.mlp import MLPForceModel
from lfd_deburr.force_models.rbf import BayesForceModel, RBFForceModel, rbf_features
from lfd_deburr.force_models.selection import DEFAULT_GRIDS, Selection, select_force_model
from lfd_deburr.force_models.table import ForceTable

__all__ = [
    "BayesForceModel",
    "DEFAULT_GRIDS",
    "FORCE_MODELS",
    "ForceModel",
    "ForceTable",
    "MLPForceModel",
    "RBFForceModel",
    "Selection",
    "check_forces",
    "model_from_dict",
    "model_to_dict",
    "rbf_features",
    "select_force_model",
]
