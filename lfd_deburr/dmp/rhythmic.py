"""Rhythmic (periodic) Dynamic Movement Primitive (thesis 3.9–3.11).

    τ ż = α_z (β_z (g − y) − z) + f(φ, r)     τ ẏ = z     τ φ̇ = 1
    f(φ, r) = (Σ ψ_i w_i / Σ ψ_i) · r,        ψ_i = exp(h_i (cos(φ − c_i) − 1))

``g`` is the anchor (mid-position), ``τ = period / 2π``, ``r`` the amplitude (1 by default).
"""

from __future__ import annotations

import math

import numpy as np

from lfd_deburr._validation import finite_array, positive_float, positive_int, trajectory
from lfd_deburr.dmp.basis import VonMisesBasis, lwr_weights
from lfd_deburr.dmp.canonical import PhaseOscillator
from lfd_deburr.dmp.transformation import TransformationSystem, integrate
from lfd_deburr.errors import InputError

__all__ = ["RhythmicDMP"]


class RhythmicDMP:
    """A periodic DMP learned from a demonstration of one or more periods.

    Parameters
    ----------
    n_dims : int
        Degrees of freedom.
    n_basis : int
        Von Mises kernels per period.
    alpha_z, beta_z : float
        Gains of the transformation systems (``beta_z = alpha_z / 4`` by default).

    Attributes
    ----------
    weights : ndarray, shape (n_basis, n_dims)
    anchor : ndarray, shape (n_dims,)
        Mid-position g of the oscillation.
    period : float
        Period (s); ``tau = period / 2π``.
    """

    def __init__(self, n_dims: int = 1, n_basis: int = 25, alpha_z: float = 25.0,
                 beta_z: float | None = None):
        self.n_dims = positive_int(n_dims, "n_dims")
        self.n_basis = positive_int(n_basis, "n_basis", minimum=2)
        self.system = TransformationSystem(alpha_z, beta_z)
        self.oscillator = PhaseOscillator()
        self.basis = VonMisesBasis(self.n_basis)
        self.weights = None
        self.anchor = None
        self.period = None
        self._y = np.zeros(self.n_dims)
        self._z = np.zeros(self.n_dims)
        self._g = np.zeros(self.n_dims)
        self._r = 1.0
        self._tau_run = 1.0
        self._y_start = None
        self._z_start = None

    @property
    def tau(self) -> float:
        """Time constant τ = period / 2π (s)."""
        return self.period / (2.0 * math.pi)

    def fit(self, t, Y, period: float | None = None) -> "RhythmicDMP":
        """Learn one period of the forcing term.

        Parameters
        ----------
        t : array_like, shape (T,)
            Sample times (s), strictly increasing.
        Y : array_like, shape (T, n_dims)
            Positions.
        period : float, optional
            Period (s); the whole demonstration is taken as one period by default.
            With several periods recorded, all of them are averaged by the regression.

        Returns
        -------
        self
        """
        t, Y = trajectory(t, Y, self.n_dims)
        t = t - t[0]
        period = float(t[-1]) if period is None else positive_float(period, "period")
        if period > t[-1] * (1 + 1e-9):
            raise InputError("period", f"{period} s is longer than the demonstration ({t[-1]} s)")
        tau = period / (2.0 * math.pi)
        g = 0.5 * (Y.max(axis=0) + Y.min(axis=0))
        f_target, Yd = self.system.forcing_target(t, Y, g, tau)
        phi = self.oscillator.phase(t, tau) % (2.0 * math.pi)
        self.weights = lwr_weights(self.basis(phi), np.ones(t.shape[0]), f_target)
        self.anchor, self.period = g, period
        self._y_start, self._z_start = Y[0].copy(), tau * Yd[0]
        self.reset()
        return self

    def _check_fitted(self):
        if self.weights is None:
            raise InputError("dmp", "is not fitted yet: call fit(t, Y) first")

    def reset(self, start=None, anchor=None, period=None, amplitude: float = 1.0) -> None:
        """Prepare a new execution from the demonstrated state at phase 0.

        Parameters
        ----------
        start : array_like, shape (n_dims,), optional
            Initial position; the demonstrated one by default (then the motion starts on
            the learned limit cycle, with the demonstrated velocity).
        anchor : array_like, shape (n_dims,), optional
            New mid-position g.
        period : float, optional
            New period (s).
        amplitude : float
            r of 3.11; scales the forcing term.
        """
        self._check_fitted()
        self._g[:] = self.anchor if anchor is None else finite_array(anchor, "anchor").reshape(-1)
        shift = self._g - self.anchor
        self._y[:] = (self._y_start + shift) if start is None else finite_array(start, "start")
        self._tau_run = self.tau if period is None else positive_float(period, "period") / (
            2.0 * math.pi)
        # z = τ ẏ is invariant under temporal scaling: the same z starts a slower cycle.
        self._z[:] = self._z_start if start is None else 0.0
        self._r = float(amplitude)
        self.oscillator.reset(0.0)

    def step(self, dt: float, coupling=None):
        """Advance one cycle of ``dt`` (s); returns ``(y, yd)`` (n_dims,) (views: copy them)."""
        if not dt > 0.0:
            raise InputError("dt", f"must be > 0, got {dt}")
        phi = self.oscillator.phi
        psi = np.exp(self.basis.widths * (np.cos(phi - self.basis.centres) - 1.0))
        f = (psi @ self.weights) * (self._r / psi.sum())
        if coupling is not None:
            f = f + coupling
        tau = self._tau_run
        self.system.step(self._y, self._z, self._g, f, dt, tau)
        self.oscillator.step(dt, tau)
        return self._y, self._z / tau

    def rollout(self, dt: float = 0.001, duration: float | None = None, **reset_kwargs):
        """Integrate for ``duration`` (s; one period by default); returns ``t`` (T,), ``Y``."""
        dt = positive_float(dt, "dt")
        self.reset(**reset_kwargs)
        duration = 2.0 * math.pi * self._tau_run if duration is None else positive_float(
            duration, "duration")
        return integrate(lambda t, y: self.step(dt)[0], self._y, duration, dt)
