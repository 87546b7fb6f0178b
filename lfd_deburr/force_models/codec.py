"""JSON codec of the force models: parameters and fitted arrays as plain JSON values.

No pickle: a model is ``{"format", "kind", "params", "state"}`` and decoding builds it
from those values only, so a model file from an upload can never run code. Floats survive
a JSON round trip exactly (Python writes the shortest repr that reads back the same).
"""

from __future__ import annotations

from typing import Any

from lfd_deburr.errors import InputError
from lfd_deburr.force_models.base import ForceModel
from lfd_deburr.force_models.mlp import MLPForceModel
from lfd_deburr.force_models.rbf import BayesForceModel, RBFForceModel

__all__ = ["FORCE_MODELS", "FORMAT", "model_to_dict", "model_from_dict"]

FORMAT = "lfd-deburr/force-model@1"

#: estimator name → class; the names are those of docs/design.md §4.5 and the API's ``estimator``.
FORCE_MODELS: dict[str, type[ForceModel]] = {
    "rbf": RBFForceModel,
    "bayes": BayesForceModel,
    "mlp": MLPForceModel,
}


def model_to_dict(model: ForceModel) -> dict[str, Any]:
    """Encode a fitted force model as a JSON-ready dict."""
    if not hasattr(model, "fn_range_"):
        raise InputError("model", "is not fitted: fit it before encoding")
    return {
        "format": FORMAT,
        "kind": model.kind,
        "params": model.get_params(),
        "state": model._state(),
    }


def model_from_dict(data: dict[str, Any]) -> ForceModel:
    """Decode :func:`model_to_dict` output; raise :class:`InputError` naming a bad field."""
    if not isinstance(data, dict):
        raise InputError("model", "must be a JSON object")
    if data.get("format") != FORMAT:
        raise InputError("model.format", f"must be {FORMAT!r}, got {data.get('format')!r}")
    kind = data.get("kind")
    if kind not in FORCE_MODELS:
        raise InputError("model.kind", f"must be one of {sorted(FORCE_MODELS)}, got {kind!r}")
    cls = FORCE_MODELS[kind]
    params = data.get("params")
    if not isinstance(params, dict):
        raise InputError("model.params", "must be an object")
    allowed = set(cls().get_params())
    unknown = set(params) - allowed
    if unknown:
        raise InputError("model.params", f"unknown parameter(s) {sorted(unknown)} for {kind!r}")
    model = cls(**params)
    try:
        model._load_state(data["state"])
        model._finish_load()
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError("model.state", f"is incomplete or malformed ({exc})") from None
    return model
