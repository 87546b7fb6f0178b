"""Basis functions and locally weighted regression (thesis 3.7, 3.10, 5.9–5.14).

- :class:`GaussianBasis`: ``ψ_i(x) = exp(−h_i (x − c_i)²)`` over the discrete phase x, centres
  evenly spaced in *time* (so exponentially in x), widths from the neighbour spacing.
- :class:`VonMisesBasis`: ``ψ_i(φ) = exp(h (cos(φ − c_i) − 1))`` over the rhythmic phase φ.
- :func:`lwr_weights`: ``w_i = sᵀ Γ_i f / sᵀ Γ_i s`` with ``Γ_i = diag(ψ_i)``.
"""

from __future__ import annotations

import math

import numpy as np

from lfd_deburr._validation import positive_float, positive_int
from lfd_deburr.errors import InputError

__all__ = ["GaussianBasis", "VonMisesBasis", "lwr_weights"]


class GaussianBasis:
    """Gaussian kernels over the phase of a discrete canonical system.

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

    def __call__(self, x) -> np.ndarray:
        """Activations ψ (…, n_basis) at phase values ``x`` (…)."""
        x = np.asarray(x, dtype=float)[..., None]
        return np.exp(-self.widths * (x - self.centres) ** 2)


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

    def __call__(self, phi) -> np.ndarray:
        """Activations ψ (…, n_basis) at phases ``phi`` (rad) (…)."""
        phi = np.asarray(phi, dtype=float)[..., None]
        return np.exp(self.widths * (np.cos(phi - self.centres) - 1.0))


def lwr_weights(psi: np.ndarray, s: np.ndarray, f_target: np.ndarray, ridge: float = 1e-10):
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
    num = psi.T @ (s * f_target)
    den = psi.T @ (s * s) + ridge
    return num / den
