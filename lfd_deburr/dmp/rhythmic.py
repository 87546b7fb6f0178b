"""Rhythmic (periodic) Dynamic Movement Primitive (thesis 3.9–3.11).

    τ ż = α_z (β_z (g − y) − z) + f(φ, r)     τ ẏ = z     τ φ̇ = 1
    f(φ, r) = (Σ ψ_i w_i / Σ ψ_i) · r,        ψ_i = exp(h_i (cos(φ − c_i) − 1))

``g`` is the anchor (mid-position), ``τ = period / 2π``, ``r`` the amplitude (1 by default).

:meth:`RhythmicDMP.step` is :meth:`RhythmicDMP.step_reference` compiled at
:meth:`~RhythmicDMP.reset` into a closure over plain floats, as for
:class:`~lfd_deburr.dmp.DiscreteDMP`; ``cos(φ − c_i) = cos φ cos c_i + sin φ sin c_i`` makes it
one cosine and one sine per step instead of one per kernel.
``test_rhythmic_compiled_step_matches_reference`` holds the two together.

Where the product uses it: nowhere yet. Deburring passes are point-to-point (the
compensators and the human skill are discrete); the rhythmic DMP is the library form of
thesis 3.9–3.11 for periodic motions (e.g. an oscillating tool path), kept with the same
step guarantees.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from operator import mul
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from lfd_deburr._validation import finite_array, positive_float, positive_int, trajectory
from lfd_deburr.dmp.basis import VonMisesBasis, least_squares_weights
from lfd_deburr.dmp.canonical import PhaseOscillator
from lfd_deburr.dmp.discrete import StepFn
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
        Von Mises kernels per period, evenly spaced in phase (the one knob a user needs).
        Their weights are fitted by least squares on the normalised mixture
        (:func:`~lfd_deburr.dmp.basis.least_squares_weights`): measured on a two-harmonic,
        2-DoF demonstration over three periods, RMSE 3.8e-3 with 20 kernels against 2.3e-2
        for LWR.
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

    def __init__(
        self, n_dims: int = 1, n_basis: int = 25, alpha_z: float = 25.0, beta_z: float | None = None
    ) -> None:
        self.n_dims = positive_int(n_dims, "n_dims")
        self.n_basis = positive_int(n_basis, "n_basis", minimum=2)
        self.system = TransformationSystem(alpha_z, beta_z)
        self.oscillator = PhaseOscillator()
        self.basis = VonMisesBasis(self.n_basis)
        self.weights: np.ndarray | None = None
        self.anchor: np.ndarray | None = None
        self.period: float | None = None
        self._y = np.zeros(self.n_dims)
        self._z = np.zeros(self.n_dims)
        self._g = np.zeros(self.n_dims)
        self._r = 1.0
        self._tau_run = 1.0
        self._y_start: np.ndarray | None = None
        self._z_start: np.ndarray | None = None
        self._yd = np.zeros(self.n_dims)
        self._step: StepFn | None = None
        self._sync: Callable[[], None] | None = None

    @property
    def tau(self) -> float:
        """Time constant τ = period / 2π (s)."""
        return self._fitted()[3] / (2.0 * math.pi)

    def fit(self, t: ArrayLike, Y: ArrayLike, period: float | None = None) -> RhythmicDMP:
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
        times, Ys = trajectory(t, Y, self.n_dims)
        ts: np.ndarray = times - times[0]
        period = float(ts[-1]) if period is None else positive_float(period, "period")
        if period > ts[-1] * (1 + 1e-9):
            raise InputError("period", f"{period} s is longer than the demonstration ({ts[-1]} s)")
        tau = period / (2.0 * math.pi)
        g = 0.5 * (Ys.max(axis=0) + Ys.min(axis=0))
        f_target, Yd = self.system.forcing_target(ts, Ys, g, tau)
        phi = self.oscillator.phase(ts, tau) % (2.0 * math.pi)
        self.weights = least_squares_weights(self.basis(phi), np.ones(ts.shape[0]), f_target)
        self.anchor, self.period = g, period
        self._y_start, self._z_start = Ys[0].copy(), tau * Yd[0]
        self.reset()
        return self

    def _fitted(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, np.ndarray]:
        """``(weights, anchor, y_start, period, z_start)``; InputError before :meth:`fit`."""
        if (
            self.weights is None
            or self.anchor is None
            or self._y_start is None
            or self.period is None
            or self._z_start is None
        ):
            raise InputError("dmp", "is not fitted yet: call fit(t, Y) first")
        return self.weights, self.anchor, self._y_start, self.period, self._z_start

    def _check_fitted(self) -> None:
        self._fitted()

    def reset(
        self,
        start: ArrayLike | None = None,
        anchor: ArrayLike | None = None,
        period: float | None = None,
        amplitude: float = 1.0,
    ) -> None:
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
        _, fit_anchor, y_start, _, z_start = self._fitted()
        self._g[:] = fit_anchor if anchor is None else finite_array(anchor, "anchor").reshape(-1)
        shift = self._g - fit_anchor
        self._y[:] = (y_start + shift) if start is None else finite_array(start, "start")
        self._tau_run = (
            self.tau if period is None else positive_float(period, "period") / (2.0 * math.pi)
        )
        # z = τ ẏ is invariant under temporal scaling: the same z starts a slower cycle.
        self._z[:] = z_start if start is None else 0.0
        self._r = float(amplitude)
        self._yd[:] = self._z / self._tau_run
        self.oscillator.reset(0.0)
        self._step, self._sync = self._compile()

    def _compile(self) -> tuple[StepFn, Callable[[], None]]:
        """The per-cycle law of :meth:`step_reference` as a closure over plain floats.

        Constants: ``cos c_i``, ``sin c_i`` and the concentration per kernel, one weight
        column per DoF scaled by ``r / (α_z β_z)``, the anchor, and the transition of the
        last ``dt``; state cells: the phase and ``y, z`` per DoF, read from the current
        state (so a compile resumes where :meth:`step_reference` left off).
        """
        n = self.n_dims
        system, oscillator = self.system, self.oscillator
        inv_ab = 1.0 / (system.alpha_z * system.beta_z)
        kernels = tuple(
            zip(
                np.cos(self.basis.centres).tolist(),
                np.sin(self.basis.centres).tolist(),
                self.basis.widths.tolist(),
            )
        )
        weights = self._fitted()[0]
        columns = tuple(tuple(weights[:, j].tolist()) for j in range(n))
        r_ab = self._r * inv_ab
        tau = self._tau_run
        inv_tau = 1.0 / tau
        transition = system.transition
        y = self._y.tolist()
        z = self._z.tolist()
        y_out, yd_out, z_arr = self._y, self._yd, self._z
        dims = tuple(zip(range(n), self._g.tolist(), columns))
        exp, cos, sin, total = math.exp, math.cos, math.sin, sum
        two_pi = 2.0 * math.pi
        phi = oscillator.phi
        cached: list[Any] = [math.nan, (1.0, 0.0, 0.0, 1.0)]  # dt, transition

        def step(dt: float, coupling: Any = None) -> tuple[np.ndarray, np.ndarray]:
            nonlocal phi
            if dt != cached[0]:
                if not dt > 0.0:  # also NaN
                    raise InputError("dt", f"must be > 0, got {dt}")
                cached[:] = dt, transition(dt, tau)
            p00, p01, p10, p11 = cached[1]
            cp, sp = cos(phi), sin(phi)
            psi = [exp(h * (cp * cc + sp * sc - 1.0)) for cc, sc, h in kernels]
            k = r_ab / total(psi)
            for j, g, w in dims:
                eq = g + total(map(mul, psi, w)) * k  # y* = g + f / (α_z β_z)
                if coupling is not None:
                    eq += float(coupling[j]) * inv_ab
                e = y[j] - eq
                zj = z[j]
                y[j] = yj = p00 * e + p01 * zj + eq
                z[j] = zj = p10 * e + p11 * zj
                y_out[j] = yj
                yd_out[j] = zj * inv_tau
            phi = (phi + dt / tau) % two_pi
            oscillator.phi = phi
            return y_out, yd_out

        def sync() -> None:
            z_arr[:] = z

        return step, sync

    def step(self, dt: float, coupling: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """Advance one cycle of ``dt`` (s) (the compiled form of :meth:`step_reference`).

        Parameters
        ----------
        dt : float
            Cycle length (s), > 0.
        coupling : sequence of float, shape (n_dims,), optional
            Extra forcing added to f(φ, r) this cycle.

        Returns
        -------
        y, yd : ndarray, shape (n_dims,)
            Position and velocity (unit/s) after the step: the same two arrays every cycle
            (copy them to keep them); no other allocation per step.
        """
        step = self._step
        if step is None:
            self._check_fitted()
            step = self._reset_step()
        return step(dt, coupling)

    def _reset_step(self) -> StepFn:
        """:meth:`reset` with the defaults; the compiled step it makes."""
        self.reset()
        assert self._step is not None  # reset() compiles it
        return self._step

    def step_reference(self, dt: float, coupling: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`step` as numpy equations; returns ``(y, yd)`` (y a view of the state)."""
        weights = self._fitted()[0]
        sync = self._sync
        if sync is None:
            self._reset_step()
            sync = self._sync
            assert sync is not None  # reset() compiles it
        sync()
        if not dt > 0.0:
            raise InputError("dt", f"must be > 0, got {dt}")
        phi = self.oscillator.phi
        psi = np.exp(self.basis.widths * (np.cos(phi - self.basis.centres) - 1.0))
        f = (psi @ weights) * (self._r / psi.sum())
        if coupling is not None:
            f = f + coupling
        tau = self._tau_run
        self.system.step(self._y, self._z, self._g, f, dt, tau)
        self.oscillator.step(dt, tau)
        self._yd[:] = self._z / tau
        self._step, self._sync = self._compile()
        return self._y, self._z / tau

    def rollout(
        self, dt: float = 0.001, duration: float | None = None, **reset_kwargs: Any
    ) -> tuple[np.ndarray, np.ndarray]:
        """Integrate for ``duration`` (s; one period by default); returns ``t`` (T,), ``Y``."""
        dt = positive_float(dt, "dt")
        self.reset(**reset_kwargs)
        duration = (
            2.0 * math.pi * self._tau_run
            if duration is None
            else positive_float(duration, "duration")
        )
        return integrate(lambda t, y: self.step(dt)[0], self._y, duration, dt)
