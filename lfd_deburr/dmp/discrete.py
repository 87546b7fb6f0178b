"""Discrete (point-to-point) Dynamic Movement Primitive (thesis 3.1–3.8, 3.12–3.14).

    τ ż = α_z (β_z (g − y) − z) + f(x)        τ ẏ = z        τ ẋ = −α_x x
    f(x) = (Σ ψ_i(x) w_i / Σ ψ_i(x)) · x · (g − y0)

Multi-DoF (3.1.2): one canonical system shared by one transformation system per DoF.

The weights are fitted by least squares on the normalised mixture
(:func:`~lfd_deburr.dmp.basis.least_squares_weights`; why not LWR: see
:mod:`lfd_deburr.dmp.basis`), over the kernels of :class:`~lfd_deburr.dmp.basis.GaussianBasis`.

:meth:`DiscreteDMP.step` is :meth:`DiscreteDMP.step_reference` (the numpy statement of the
equations) specialised at :meth:`~DiscreteDMP.reset` into a closure over plain-float
constants and state cells, because numpy calls on small arrays cost a large part of a
control cycle's budget (figures in benchmarks/README.md);
``test_compiled_step_matches_reference`` holds the two together to 1e-12.

Where the product uses it: the human-skill DMP (:mod:`lfd_deburr.skills.skill`) is one
2-DoF ``DiscreteDMP`` (``[D_c, p]``) stepped with its force term as ``coupling``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from operator import mul
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from lfd_deburr._validation import finite_array, positive_float, positive_int, trajectory
from lfd_deburr.dmp.basis import GaussianBasis, least_squares_weights
from lfd_deburr.dmp.canonical import CanonicalSystem
from lfd_deburr.dmp.transformation import TransformationSystem, integrate
from lfd_deburr.errors import InputError

__all__ = ["DiscreteDMP"]

#: a compiled step: ``(dt, coupling) -> (y, yd)``
StepFn = Callable[[float, Any], tuple[np.ndarray, np.ndarray]]


class DiscreteDMP:
    """A discrete DMP learned from one demonstration.

    Parameters
    ----------
    n_dims : int
        Degrees of freedom.
    n_basis : int
        Gaussian kernels per DoF, centres evenly spaced in time (the one knob a user needs;
        see :class:`~lfd_deburr.dmp.basis.GaussianBasis` for the rule).
    alpha_z : float
        Damping gain of the transformation systems.
    beta_z : float or None
        Stiffness gain; ``alpha_z / 4`` (critically damped) by default.
    alpha_x : float or None
        Canonical decay rate; ``alpha_z / 3`` by default (x(τ) ≈ 2.4e-4).
    overlap : float
        Height of a kernel at its neighbour's centre (0–1); sets the widths. With the
        least-squares fit any value in 0.3–0.8 imitates alike (measured with 20 kernels:
        RMSE within 10 % of each other on minimum-jerk, S-curve and decaying-oscillation
        demonstrations); 0.1 is slightly better on minimum jerk and 50 % worse on the
        oscillation, so the default is the customary 0.5.

    Attributes
    ----------
    weights : ndarray, shape (n_basis, n_dims)
        LWR weights, after :meth:`fit`.
    start, goal : ndarray, shape (n_dims,)
        Demonstrated start y0 and goal g (units of the demonstration).
    tau : float
        Demonstrated duration (s).

    Examples
    --------
    >>> dmp = DiscreteDMP(n_dims=2, n_basis=20).fit(t, Y)          # doctest: +SKIP
    >>> t2, Y2 = dmp.rollout(dt=0.001, goal=[1.0, 0.5])            # doctest: +SKIP
    """

    def __init__(
        self,
        n_dims: int = 1,
        n_basis: int = 20,
        alpha_z: float = 25.0,
        beta_z: float | None = None,
        alpha_x: float | None = None,
        overlap: float = 0.5,
    ) -> None:
        self.n_dims = positive_int(n_dims, "n_dims")
        self.n_basis = positive_int(n_basis, "n_basis", minimum=2)
        self.system = TransformationSystem(alpha_z, beta_z)
        self.canonical = CanonicalSystem(alpha_z / 3.0 if alpha_x is None else alpha_x)
        self.basis = GaussianBasis(self.n_basis, self.canonical.alpha_x, overlap)
        self.weights: np.ndarray | None = None
        self.start: np.ndarray | None = None
        self.goal: np.ndarray | None = None
        self.tau: float | None = None
        # Run-time state (reset() sets it).
        self._y = np.zeros(self.n_dims)
        self._z = np.zeros(self.n_dims)
        self._yd = np.zeros(self.n_dims)
        self._y0 = np.zeros(self.n_dims)
        self._g = np.zeros(self.n_dims)
        self._tau_run = 1.0
        self._step: StepFn | None = None
        self._sync: Callable[[], None] | None = None

    # -- learning ---------------------------------------------------------------------
    def fit(self, t: ArrayLike, Y: ArrayLike) -> DiscreteDMP:
        """Learn the forcing term from a demonstration.

        Parameters
        ----------
        t : array_like, shape (T,)
            Sample times (s), strictly increasing, T ≥ 3.
        Y : array_like, shape (T, n_dims)
            Positions (any length unit; mm in this project).

        Returns
        -------
        self
        """
        times, Ys = trajectory(t, Y, self.n_dims)
        ts: np.ndarray = times - times[0]
        tau = float(ts[-1])
        y0, g = Ys[0].copy(), Ys[-1].copy()
        f_target, _ = self.system.forcing_target(ts, Ys, g, tau)
        x = self.canonical.phase(ts, tau)
        s = x[:, None] * (g - y0)
        self.weights = least_squares_weights(self.basis(x), s, f_target)
        self.start, self.goal, self.tau = y0, g, tau
        self.reset()
        return self

    def _fitted(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """``(weights, start, goal, tau)`` of the fit; InputError before :meth:`fit`."""
        if self.weights is None or self.start is None or self.goal is None or self.tau is None:
            raise InputError("dmp", "is not fitted yet: call fit(t, Y) first")
        return self.weights, self.start, self.goal, self.tau

    def _check_fitted(self) -> None:
        self._fitted()

    def forcing(
        self, x: ArrayLike, start: ArrayLike | None = None, goal: ArrayLike | None = None
    ) -> np.ndarray:
        """Forcing term f(x) (…, n_dims) at phase(s) ``x`` for a start and goal."""
        weights, fit_start, fit_goal, _ = self._fitted()
        y0 = fit_start if start is None else np.asarray(start, float)
        g = fit_goal if goal is None else np.asarray(goal, float)
        xs = np.asarray(x, dtype=np.float64)
        psi = self.basis(xs)
        shape = (g - y0) * xs[..., None]
        out: np.ndarray = (psi @ weights) / psi.sum(axis=-1, keepdims=True) * shape
        return out

    # -- execution --------------------------------------------------------------------
    def reset(
        self,
        start: ArrayLike | None = None,
        goal: ArrayLike | None = None,
        duration: float | None = None,
    ) -> None:
        """Prepare a new execution.

        Parameters
        ----------
        start, goal : array_like, shape (n_dims,), optional
            New start y0 and goal g; the demonstrated ones by default.
        duration : float, optional
            Movement duration τ (s); the demonstrated one by default (temporal scaling).
        """
        _, fit_start, fit_goal, fit_tau = self._fitted()
        self._y0[:] = fit_start if start is None else finite_array(start, "start").reshape(-1)
        self._g[:] = fit_goal if goal is None else finite_array(goal, "goal").reshape(-1)
        self._tau_run = fit_tau if duration is None else positive_float(duration, "duration")
        self._y[:] = self._y0
        self._z[:] = 0.0
        self._yd[:] = 0.0
        self.canonical.reset()
        self._step, self._sync = self._compile()

    def _compile(self) -> tuple[StepFn, Callable[[], None]]:
        """The per-cycle law of :meth:`step_reference` as a closure over plain floats.

        Constants: kernel centres and negated widths, one weight column per DoF, the goal,
        ``(g − y0) / (α_z β_z)`` per DoF, and the transition of the last ``dt`` (a new
        ``dt`` recomputes it through :meth:`TransformationSystem.transition`, cached).
        State cells: the phase and ``y, z`` per DoF, read from the current state, so a
        compile resumes where :meth:`step_reference` left off. Each step writes ``y`` and
        ``ẏ`` into the two arrays it returns and the phase into ``canonical.x``;
        ``sync()`` writes ``z`` back (only :meth:`step_reference` needs it).
        """
        n = self.n_dims
        weights = self._fitted()[0]
        kernels = tuple(zip(self.basis.centres.tolist(), (-self.basis.widths).tolist()))
        columns = tuple(tuple(weights[:, j].tolist()) for j in range(n))
        system, canonical = self.system, self.canonical
        inv_ab = 1.0 / (system.alpha_z * system.beta_z)
        goal = self._g.tolist()
        scale = ((self._g - self._y0) * inv_ab).tolist()
        tau = self._tau_run
        inv_tau = 1.0 / tau
        alpha_x = canonical.alpha_x
        transition = system.transition
        y = self._y.tolist()
        z = self._z.tolist()
        y_out, yd_out = self._y, self._yd
        z_arr = self._z
        dims = tuple(zip(range(n), goal, scale, columns))
        exp, total = math.exp, sum
        x = canonical.x
        cached: list[Any] = [math.nan, 1.0, (1.0, 0.0, 0.0, 1.0)]  # dt, decay, transition

        def step(dt: float, coupling: Any = None) -> tuple[np.ndarray, np.ndarray]:
            nonlocal x
            if dt != cached[0]:
                if not dt > 0.0:  # also NaN
                    raise InputError("dt", f"must be > 0, got {dt}")
                cached[:] = dt, exp(-alpha_x * dt / tau), transition(dt, tau)
            p00, p01, p10, p11 = cached[2]
            psi = [exp(h * (x - c) * (x - c)) for c, h in kernels]
            k = x / total(psi)
            for j, g, a, w in dims:
                eq = g + total(map(mul, psi, w)) * k * a  # y* = g + f / (α_z β_z)
                if coupling is not None:
                    eq += float(coupling[j]) * inv_ab
                e = y[j] - eq
                zj = z[j]
                y[j] = yj = p00 * e + p01 * zj + eq
                z[j] = zj = p10 * e + p11 * zj
                y_out[j] = yj
                yd_out[j] = zj * inv_tau
            x *= cached[1]
            canonical.x = x
            return y_out, yd_out

        def sync() -> None:
            z_arr[:] = z

        return step, sync

    def _forcing_now(self) -> np.ndarray:
        x = self.canonical.x
        psi = np.exp(-self.basis.widths * (x - self.basis.centres) ** 2)
        out: np.ndarray = (psi @ self._fitted()[0]) * (x / psi.sum()) * (self._g - self._y0)
        return out

    def step(self, dt: float, coupling: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """Advance one control cycle (the compiled form of :meth:`step_reference`).

        Parameters
        ----------
        dt : float
            Cycle length (s), > 0.
        coupling : ndarray, shape (n_dims,), optional
            Extra forcing added to f(x) this cycle (e.g. the force term of 3.15).

        Returns
        -------
        y : ndarray, shape (n_dims,)
            Position after the step.
        yd : ndarray, shape (n_dims,)
            Velocity (unit/s).

        Both are the same two arrays every cycle, overwritten by the next step (copy them
        to keep them); no other allocation per step. The weights, start and goal are
        those of the last :meth:`reset` (:meth:`fit` resets): reset after changing them.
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
        """:meth:`step` as numpy equations: the reference the compiled step is held to.

        Same arguments; returns ``y`` (a view of the state) and a new ``yd`` array.
        Interleaving with :meth:`step` is allowed (both continue the same state).
        """
        self._check_fitted()
        sync = self._sync
        if sync is None:
            self._reset_step()
            sync = self._sync
            assert sync is not None  # reset() compiles it
        sync()
        if not dt > 0.0:
            raise InputError("dt", f"must be > 0, got {dt}")
        f = self._forcing_now()
        if coupling is not None:
            f = f + coupling
        tau = self._tau_run
        self.system.step(self._y, self._z, self._g, f, dt, tau)
        self.canonical.step(dt, tau)
        self._yd[:] = self._z / tau
        self._step, self._sync = self._compile()
        return self._y, self._z / tau

    def rollout(
        self,
        dt: float = 0.001,
        start: ArrayLike | None = None,
        goal: ArrayLike | None = None,
        duration: float | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Integrate a whole movement.

        Parameters
        ----------
        dt : float
            Time step (s), > 0.
        start, goal : array_like, shape (n_dims,), optional
            New start and goal; the demonstrated ones by default.
        duration : float, optional
            Duration τ (s); the demonstrated one by default.

        Returns
        -------
        t : ndarray, shape (T,)
            Times (s) from 0 to the duration.
        Y : ndarray, shape (T, n_dims)
            Positions.
        """
        dt = positive_float(dt, "dt")
        self.reset(start, goal, duration)
        return integrate(lambda t, y: self.step(dt)[0], self._y, self._tau_run, dt)
