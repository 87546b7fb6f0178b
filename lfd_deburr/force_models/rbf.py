"""Normalised Gaussian RBF force models (thesis 3.16): ``rbf`` (ridge) and ``bayes``.

    f_grind(F) = Σ ψ_i(F) w_i / Σ ψ_i(F),    ψ_i(F) = exp(−|F/L − c_i|² / (2 σ²))

Centres ``c_i`` are evenly spaced on [0, 1] of the force scaled by the force limit L (a grid
over (Fn, Ft) for two inputs), ``σ = width · spacing``. ``rbf`` fits the weights by ridge
regression; ``bayes`` by :class:`~sklearn.linear_model.BayesianRidge`, which maximises the
evidence for its regularisation (the analogue of the Bayesian-regularised network of
thesis ch. 5) and gives a predictive standard deviation.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from sklearn.linear_model import BayesianRidge, Ridge

from lfd_deburr._validation import positive_float, positive_int
from lfd_deburr.force_models.base import ForceModel

__all__ = ["RBFForceModel", "BayesForceModel", "rbf_features"]


def rbf_features(Xs: np.ndarray, n_basis: int, width: float) -> np.ndarray:
    """Normalised Gaussian RBF activations.

    Parameters
    ----------
    Xs : ndarray, shape (n, 1) or (n, 2)
        Forces scaled by the force limit (1).
    n_basis : int
        Centres per input axis.
    width : float
        Kernel σ in units of the centre spacing.

    Returns
    -------
    ndarray, shape (n, n_basis ** n_inputs)
        Rows sum to 1.
    """
    centres = np.linspace(0.0, 1.0, n_basis)
    sigma = width / (n_basis - 1)
    # Log-activations per axis, combined as a tensor product for two inputs.
    log_psi = -((Xs[:, 0, None] - centres) ** 2) / (2.0 * sigma**2)
    if Xs.shape[1] == 2:
        log_ft = -((Xs[:, 1, None] - centres) ** 2) / (2.0 * sigma**2)
        log_psi = (log_psi[:, :, None] + log_ft[:, None, :]).reshape(Xs.shape[0], -1)
    # Subtract the row max before exp so far-away forces do not underflow to 0/0.
    log_psi -= log_psi.max(axis=1, keepdims=True)
    psi = np.exp(log_psi)
    out: np.ndarray = psi / psi.sum(axis=1, keepdims=True)
    return out


class RBFForceModel(ForceModel):
    """``rbf``: normalised Gaussian RBF over Fn (or Fn, Ft), ridge-regressed weights.

    Parameters
    ----------
    n_basis : int
        Centres per force axis, ≥ 2.
    width : float
        Kernel σ in units of the centre spacing, > 0.
    alpha : float
        Ridge penalty on the weights of the standardised target (1), ≥ 0; it shrinks the
        curve toward the mean of the data.
    force_limit : float
        The cell's force limit L (N): the scale of the forces (no correction at or above
        it, a run-time rule of :class:`~lfd_deburr.force_models.table.ForceTable`).
    anchors : bool
        Enforce f(0) = 0 (thesis §7.1): a pseudo sample in the fit, exact in predict.
    """

    kind = "rbf"

    def __init__(
        self,
        n_basis: int = 8,
        width: float = 1.0,
        alpha: float = 1e-3,
        force_limit: float = 40.0,
        anchors: bool = True,
    ) -> None:
        self.n_basis = n_basis
        self.width = width
        self.alpha = alpha
        self.force_limit = force_limit
        self.anchors = anchors

    def _features(self, Xs: np.ndarray) -> np.ndarray:
        return rbf_features(
            Xs, positive_int(self.n_basis, "n_basis", 2), positive_float(self.width, "width")
        )

    def _fit_raw(self, Xs: np.ndarray, y: np.ndarray) -> None:
        # Ridge on standardised targets, so alpha means the same for mm and deg. The
        # features sum to 1, so un-standardising is exact: coef = w · scale + mean.
        mean, scale = float(y.mean()), float(y.std()) or 1.0
        ridge = Ridge(alpha=float(self.alpha), fit_intercept=False)
        ridge.fit(self._features(Xs), (y - mean) / scale)
        self.coef_ = ridge.coef_.astype(float) * scale + mean

    def _predict_raw(self, Xs: np.ndarray) -> np.ndarray:
        out: np.ndarray = self._features(Xs) @ self.coef_
        return out

    def _state(self) -> dict[str, Any]:
        return {**super()._state(), "coef": self.coef_.tolist()}

    def _load_state(self, state: dict[str, Any]) -> None:
        super()._load_state(state)
        self.coef_ = np.asarray(state["coef"], dtype=float)


class BayesForceModel(RBFForceModel):
    """``bayes``: the RBF features of ``rbf`` with evidence-maximised Bayesian ridge.

    Parameters
    ----------
    n_basis, width, force_limit, anchors
        As for :class:`RBFForceModel`.

    Attributes
    ----------
    coef_ : ndarray (n_features,)
        Posterior mean of the weights.
    sigma_ : ndarray (n_features, n_features)
        Posterior covariance of the weights.
    noise_precision_ : float
        Estimated precision of the noise (1 / mm² or 1 / deg²).
    training_std_ : float
        95th percentile of the predictive std over the training samples (target unit).
    """

    kind = "bayes"

    def __init__(
        self, n_basis: int = 8, width: float = 1.0, force_limit: float = 40.0, anchors: bool = True
    ) -> None:
        self.n_basis = n_basis
        self.width = width
        self.force_limit = force_limit
        self.anchors = anchors

    def _fit_raw(self, Xs: np.ndarray, y: np.ndarray) -> None:
        br = BayesianRidge(fit_intercept=False, max_iter=1000)
        br.fit(self._features(Xs), y)
        self.coef_ = br.coef_.astype(float)
        self.sigma_ = br.sigma_.astype(float)
        self.noise_precision_ = float(br.alpha_)
        # Predictive std where the data are: the yardstick of "uncertain" elsewhere.
        self.training_std_ = float(np.quantile(self._predict_std(Xs), 0.95))

    def _predict_std(self, Xs: np.ndarray) -> np.ndarray:
        phi = self._features(Xs)
        var = np.einsum("ij,jk,ik->i", phi, self.sigma_, phi) + 1.0 / self.noise_precision_
        out: np.ndarray = np.sqrt(var)
        return out

    def _state(self) -> dict[str, Any]:
        return {
            **super()._state(),
            "sigma": self.sigma_.tolist(),
            "noise_precision": self.noise_precision_,
            "training_std": self.training_std_,
        }

    def _load_state(self, state: dict[str, Any]) -> None:
        super()._load_state(state)
        self.sigma_ = np.asarray(state["sigma"], dtype=float)
        self.noise_precision_ = float(state["noise_precision"])
        self.training_std_ = float(state["training_std"])
