"""Canonical systems: the phase variable that drives every transformation system.

Discrete (thesis 3.6): ``τ ẋ = −α_x x``, ``x(0) = 1``, so ``x(t) = exp(−α_x t / τ)``.
Rhythmic (3.9): ``τ φ̇ = 1``, so ``φ(t) = φ0 + t / τ`` (rad).

Both are integrated exactly, so any time step is stable.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from lfd_deburr._validation import positive_float

__all__ = ["CanonicalSystem", "PhaseOscillator"]


class CanonicalSystem:
    """Exponentially decaying phase ``x`` of a discrete DMP.

    Parameters
    ----------
    alpha_x : float
        Decay rate (1), > 0. ``x(τ) = exp(−α_x)`` at the end of the movement.
    """

    def __init__(self, alpha_x: float = 25.0 / 3.0):
        self.alpha_x = positive_float(alpha_x, "alpha_x")
        self.x = 1.0

    def phase(self, t: ArrayLike, tau: float) -> np.ndarray:
        """Phase at times ``t`` (s) for duration ``tau`` (s); shape of ``t``."""
        return np.exp(-self.alpha_x * np.asarray(t, dtype=np.float64) / tau)

    def time_of_phase(self, x: ArrayLike, tau: float) -> np.ndarray:
        """Inverse of :meth:`phase`: time (s) at which the phase equals ``x`` (0 < x ≤ 1)."""
        return -np.log(np.asarray(x, dtype=np.float64)) * tau / self.alpha_x

    def reset(self) -> None:
        """Start a new movement: ``x = 1``."""
        self.x = 1.0

    def step(self, dt: float, tau: float) -> float:
        """Advance ``dt`` (s) exactly and return the new phase."""
        self.x *= math.exp(-self.alpha_x * dt / tau)
        return self.x


class PhaseOscillator:
    """Phase ``φ`` (rad) of a rhythmic DMP, ``τ φ̇ = 1``; one period is ``2π τ`` seconds."""

    def __init__(self) -> None:
        self.phi = 0.0

    @staticmethod
    def phase(t: ArrayLike, tau: float) -> np.ndarray:
        """Phase (rad) at times ``t`` (s) for ``tau = period / 2π`` (s)."""
        return np.asarray(t, dtype=float) / tau

    def reset(self, phi0: float = 0.0) -> None:
        """Start at phase ``phi0`` (rad)."""
        self.phi = float(phi0)

    def step(self, dt: float, tau: float) -> float:
        """Advance ``dt`` (s) and return the new phase (rad, wrapped to [0, 2π))."""
        self.phi = (self.phi + dt / tau) % (2.0 * math.pi)
        return self.phi
