"""Basis functions and the regression of their weights (thesis 3.7, 3.10, 5.9–5.14).

- :class:`GaussianBasis`: ``ψ_i(x) = exp(−h_i (x − c_i)²)`` over the discrete phase x, centres
  evenly spaced in *time* (so exponentially in x), widths from the neighbour spacing.
- :class:`VonMisesBasis`: ``ψ_i(φ) = exp(h (cos(φ − c_i) − 1))`` over the rhythmic phase φ.
- :func:`least_squares_weights`: all weights of the normalised mixture at once, by linear
  least squares on the forcing target — what :class:`~lfd_deburr.dmp.DiscreteDMP` and
  :class:`~lfd_deburr.dmp.RhythmicDMP` fit.
- :func:`lwr_weights`: ``w_i = sᵀ Γ_i f / sᵀ Γ_i s`` with ``Γ_i = diag(ψ_i)`` (locally
  weighted regression, thesis 3.12–3.13, 5.14; the human skill of ch. 5 keeps it).

Why least squares: LWR fits each weight as the ψ_i-weighted *average* of ``f / s`` near its
centre, but the forcing term evaluates the *normalised mixture* ``Σ ψ_i w_i / Σ ψ_i``, which
averages those averages again, so every bend of the target is flattened twice. Solving for
the weights of the mixture itself removes that bias. Measured on 1,001-sample, 2-DoF
demonstrations with 20 kernels (``benchmarks/bench_dmp.py``): LWR at its best kernel
settings reached RMSE 1.1e-3 (minimum jerk) and 3.5e-3 (S-curve), least squares 4.7e-4 and
6.0e-4 with the same kernels; no overlap (0.02–0.9) or decay rate α_x (1–8.3) tried
brought LWR there with 20 kernels.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from lfd_deburr._validation import positive_float, positive_int
from lfd_deburr.errors import InputError

__all__ = ["GaussianBasis", "VonMisesBasis", "least_squares_weights", "lwr_weights"]


class GaussianBasis:
    """Gaussian kernels over the phase of a discrete canonical system.

    The rule (centres evenly spaced in time, widths from the neighbour spacing): kernel
    ``i`` of ``n`` sits at the phase the canonical system reaches at normalised time
    ``s_i = i / (n − 1)``, i.e. ``c_i = exp(−α_x s_i)``, so the kernels share the movement's
    *duration* equally although they crowd toward x = 0; its width makes it fall to
    ``overlap`` at the next centre, ``h_i = −ln(overlap) / (c_{i+1} − c_i)²`` (the last
    kernel takes its left neighbour's gap). ``n_basis`` is the only knob a user needs:
    more kernels, finer detail.

    Parameters
    ----------
    n_basis : int
        Number of kernels, ≥ 2.
    alpha_x : float
        Decay rate of the canonical system the kernels live on.
    overlap : float
        Height (0–1) of a kernel at its neighbour's centre; sets the widths
        ``h_i = −ln(overlap) / (c_{i+1} − c_i)²``.
    """

    def __init__(self, n_basis: int, alpha_x: float, overlap: float = 0.5):
        self.n_basis = positive_int(n_basis, "n_basis", minimum=2)
        alpha_x = positive_float(alpha_x, "alpha_x")
        overlap = positive_float(overlap, "overlap")
        if overlap >= 1.0:
            raise InputError("overlap", f"must be in (0, 1), got {overlap}")
        # Even spacing in normalised time s ∈ [0, 1] → x = exp(−α_x s).
        self.centres = np.exp(-alpha_x * np.linspace(0.0, 1.0, self.n_basis))
        gaps = np.abs(np.diff(self.centres))
        gaps = np.append(gaps, gaps[-1])
        self.widths = -math.log(overlap) / gaps**2

    def __call__(self, x: ArrayLike) -> np.ndarray:
        """Activations ψ (…, n_basis) at phase values ``x`` (…)."""
        xs = np.asarray(x, dtype=np.float64)[..., None]
        return np.exp(-self.widths * (xs - self.centres) ** 2)


class VonMisesBasis:
    """Von Mises (periodic Gaussian) kernels over the phase φ (rad) of a rhythmic DMP.

    Parameters
    ----------
    n_basis : int
        Number of kernels, evenly spaced over one period, ≥ 2.
    width : float or None
        Concentration ``h`` (1); default ``2.5 · n_basis`` so neighbours overlap.
    """

    def __init__(self, n_basis: int, width: float | None = None):
        self.n_basis = positive_int(n_basis, "n_basis", minimum=2)
        self.centres = np.linspace(0.0, 2.0 * math.pi, self.n_basis, endpoint=False)
        h = 2.5 * self.n_basis if width is None else positive_float(width, "width")
        self.widths = np.full(self.n_basis, h)

    def __call__(self, phi: ArrayLike) -> np.ndarray:
        """Activations ψ (…, n_basis) at phases ``phi`` (rad) (…)."""
        phis = np.asarray(phi, dtype=np.float64)[..., None]
        return np.exp(self.widths * (np.cos(phis - self.centres) - 1.0))


def lwr_weights(
    psi: np.ndarray, s: np.ndarray, f_target: np.ndarray, ridge: float = 1e-10
) -> np.ndarray:
    """Locally weighted regression of the forcing-term weights (thesis 3.12–3.13, 5.14).

    Parameters
    ----------
    psi : ndarray, shape (T, n_basis)
        Kernel activations at each sample.
    s : ndarray, shape (T,) or (T, n_dims)
        Regressor per sample (``x (g − y0)`` for a discrete DMP, ``r`` for a rhythmic one).
    f_target : ndarray, shape (T, n_dims)
        Forcing term to reproduce.
    ridge : float
        Added to each denominator so a kernel the data never reaches gets weight 0.

    Returns
    -------
    ndarray, shape (n_basis, n_dims)
    """
    if s.ndim == 1:
        s = s[:, None]
    num: np.ndarray = psi.T @ (s * f_target)
    den: np.ndarray = psi.T @ (s * s) + ridge
    out: np.ndarray = num / den
    return out


def least_squares_weights(
    psi: np.ndarray, s: np.ndarray, f_target: np.ndarray, ridge: float = 1e-10
) -> np.ndarray:
    """Weights of the normalised mixture that best reproduce ``f_target`` (least squares).

    Per DoF ``d`` the model is ``f(t) = Σ_i φ_i(t) w_id · s_d(t)`` with the normalised
    activations ``φ_i = ψ_i / Σ_j ψ_j``; the weights minimise
    ``‖Φ_d w_d − f_d‖² + λ ‖w_d‖²`` with ``Φ_d = φ · s_d``. ``λ = ridge · trace(Φ_dᵀ Φ_d) / n``
    is a relative Tikhonov term, far below the data (1e-10 leaves the fit unchanged to the
    digits printed by the benchmark) that only keeps kernels the data barely reaches —
    those near x → 0 where ``s = x (g − y0)`` vanishes — from taking huge weights, and
    gives a DoF with ``s ≡ 0`` (``g = y0``) weights 0.

    Parameters
    ----------
    psi : ndarray, shape (T, n_basis)
        Kernel activations at each sample (not normalised).
    s : ndarray, shape (T,) or (T, n_dims)
        Regressor per sample (``x (g − y0)`` for a discrete DMP, ``r`` for a rhythmic one).
    f_target : ndarray, shape (T, n_dims)
        Forcing term to reproduce.
    ridge : float
        Relative Tikhonov term, ≥ 0.

    Returns
    -------
    ndarray, shape (n_basis, n_dims)
    """
    n_dims = f_target.shape[1]
    if s.ndim == 1:
        s = np.repeat(s[:, None], n_dims, axis=1)
    phi = psi / psi.sum(axis=1, keepdims=True)
    n = phi.shape[1]
    weights = np.zeros((n, n_dims))
    for d in range(n_dims):
        A = phi * s[:, d : d + 1]
        G = A.T @ A
        scale = np.trace(G) / n
        if not scale > 0.0:  # no regressor at all for this DoF: nothing to learn
            continue
        G[np.diag_indices(n)] += ridge * scale
        weights[:, d] = np.linalg.solve(G, A.T @ f_target[:, d])
    return weights
