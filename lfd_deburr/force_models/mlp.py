"""``mlp``: a one-hidden-layer perceptron force model (the two-layer network of thesis ch. 5).

Fitted with scikit-learn's :class:`~sklearn.neural_network.MLPRegressor` (L-BFGS, L2 penalty
``alpha``) on standardised targets; the learned weights are then kept as plain arrays and
evaluated by :func:`_forward`, so a model decoded from JSON predicts exactly what the fitted
one did without reconstructing scikit-learn internals.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
from sklearn.exceptions import ConvergenceWarning
from sklearn.neural_network import MLPRegressor

from lfd_deburr._validation import positive_int
from lfd_deburr.errors import InputError
from lfd_deburr.force_models.base import ForceModel

__all__ = ["MLPForceModel"]

_ACTIVATIONS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "tanh": np.tanh,
    "relu": lambda a: np.maximum(a, 0.0),
    "logistic": lambda a: 1.0 / (1.0 + np.exp(-a)),
}


def _forward(
    Xs: np.ndarray, weights: list[np.ndarray], biases: list[np.ndarray], activation: str
) -> np.ndarray:
    """Hidden layers with ``activation``, linear output; returns (n,)."""
    act = _ACTIVATIONS[activation]
    a = Xs
    for W, b in zip(weights[:-1], biases[:-1]):
        a = act(a @ W + b)
    out: np.ndarray = (a @ weights[-1] + biases[-1]).ravel()
    return out


class MLPForceModel(ForceModel):
    """``mlp``: one hidden layer of ``n_hidden`` units.

    Parameters
    ----------
    n_hidden : int
        Hidden units, ≥ 1.
    alpha : float
        L2 penalty (scikit-learn's ``alpha``) on standardised targets.
    activation : {"tanh", "relu", "logistic"}
        Hidden-layer activation.
    random_state : int
        Seed of the weight initialisation (the fit is deterministic for a seed).
    force_limit : float
        The cell's force limit L (N): the scale of the forces.
    anchors : bool
        Enforce f(0) = 0 (thesis §7.1): a pseudo sample in the fit, exact in predict.
    """

    kind = "mlp"

    def __init__(
        self,
        n_hidden: int = 10,
        alpha: float = 1e-3,
        activation: str = "tanh",
        random_state: int = 0,
        force_limit: float = 40.0,
        anchors: bool = True,
    ) -> None:
        self.n_hidden = n_hidden
        self.alpha = alpha
        self.activation = activation
        self.random_state = random_state
        self.force_limit = force_limit
        self.anchors = anchors

    def _fit_raw(self, Xs: np.ndarray, y: np.ndarray) -> None:
        if self.activation not in _ACTIVATIONS:
            raise InputError(
                "activation", f"must be one of {sorted(_ACTIVATIONS)}, got {self.activation!r}"
            )
        self.y_mean_ = float(y.mean())
        self.y_scale_ = float(y.std()) or 1.0
        net = MLPRegressor(
            hidden_layer_sizes=(positive_int(self.n_hidden, "n_hidden"),),
            activation=self.activation,
            solver="lbfgs",
            alpha=float(self.alpha),
            max_iter=2000,
            random_state=self.random_state,
        )
        with warnings.catch_warnings():
            # L-BFGS stopping at max_iter on noisy data is expected, not an error.
            warnings.simplefilter("ignore", ConvergenceWarning)
            net.fit(Xs, (y - self.y_mean_) / self.y_scale_)
        self.weights_ = [np.asarray(W, dtype=float) for W in net.coefs_]
        self.biases_ = [np.asarray(b, dtype=float) for b in net.intercepts_]

    def _predict_raw(self, Xs: np.ndarray) -> np.ndarray:
        return (
            _forward(Xs, self.weights_, self.biases_, self.activation) * self.y_scale_
            + self.y_mean_
        )

    def _state(self) -> dict[str, Any]:
        return {
            **super()._state(),
            "y_mean": self.y_mean_,
            "y_scale": self.y_scale_,
            "weights": [W.tolist() for W in self.weights_],
            "biases": [b.tolist() for b in self.biases_],
        }

    def _load_state(self, state: dict[str, Any]) -> None:
        super()._load_state(state)
        self.y_mean_ = float(state["y_mean"])
        self.y_scale_ = float(state["y_scale"])
        self.weights_ = [np.asarray(W, dtype=float) for W in state["weights"]]
        self.biases_ = [np.asarray(b, dtype=float) for b in state["biases"]]
