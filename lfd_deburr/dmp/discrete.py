"""Discrete (point-to-point) Dynamic Movement Primitive (thesis 3.1–3.8, 3.12–3.14).

    τ ż = α_z (β_z (g − y) − z) + f(x)        τ ẏ = z        τ ẋ = −α_x x
    f(x) = (Σ ψ_i(x) w_i / Σ ψ_i(x)) · x · (g − y0)

Multi-DoF (3.1.2): one canonical system shared by one transformation system per DoF.
"""

from __future__ import annotations

import numpy as np

from lfd_deburr._validation import finite_array, positive_float, positive_int, trajectory
from lfd_deburr.dmp.basis import GaussianBasis, lwr_weights
from lfd_deburr.dmp.canonical import CanonicalSystem
from lfd_deburr.dmp.transformation import TransformationSystem, integrate
from lfd_deburr.errors import InputError

__all__ = ["DiscreteDMP"]


class DiscreteDMP:
    """A discrete DMP learned from one demonstration.

    Parameters
    ----------
    n_dims : int
        Degrees of freedom.
    n_basis : int
        Gaussian kernels per DoF.
    alpha_z : float
        Damping gain of the transformation systems.
    beta_z : float or None
        Stiffness gain; ``alpha_z / 4`` (critically damped) by default.
    alpha_x : float or None
        Canonical decay rate; ``alpha_z / 3`` by default (x(τ) ≈ 2.4e-4).
    overlap : float
        Height of a kernel at its neighbour's centre (0–1). LWR fits one constant per
        kernel, so narrow kernels (0.1) reproduce a demonstration more closely than the
        customary 0.5 (measured: RMSE 1–1.5 % of the range against 3.5–5.5 % with 20 kernels).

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

    def __init__(self, n_dims: int = 1, n_basis: int = 20, alpha_z: float = 25.0,
                 beta_z: float | None = None, alpha_x: float | None = None,
                 overlap: float = 0.1):
        self.n_dims = positive_int(n_dims, "n_dims")
        self.n_basis = positive_int(n_basis, "n_basis", minimum=2)
        self.system = TransformationSystem(alpha_z, beta_z)
        self.canonical = CanonicalSystem(alpha_z / 3.0 if alpha_x is None else alpha_x)
        self.basis = GaussianBasis(self.n_basis, self.canonical.alpha_x, overlap)
        self.weights: np.ndarray | None = None
        self.start = self.goal = None
        self.tau = None
        # Run-time state (reset() sets it).
        self._y = np.zeros(self.n_dims)
        self._z = np.zeros(self.n_dims)
        self._y0 = np.zeros(self.n_dims)
        self._g = np.zeros(self.n_dims)
        self._tau_run = 1.0

    # -- learning ---------------------------------------------------------------------
    def fit(self, t, Y) -> "DiscreteDMP":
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
        t, Y = trajectory(t, Y, self.n_dims)
        t = t - t[0]
        tau = float(t[-1])
        y0, g = Y[0].copy(), Y[-1].copy()
        f_target, _ = self.system.forcing_target(t, Y, g, tau)
        x = self.canonical.phase(t, tau)
        s = x[:, None] * (g - y0)
        self.weights = lwr_weights(self.basis(x), s, f_target)
        self.start, self.goal, self.tau = y0, g, tau
        self.reset()
        return self

    def _check_fitted(self) -> None:
        if self.weights is None:
            raise InputError("dmp", "is not fitted yet: call fit(t, Y) first")

    def forcing(self, x, start=None, goal=None) -> np.ndarray:
        """Forcing term f(x) (…, n_dims) at phase(s) ``x`` for a start and goal."""
        self._check_fitted()
        y0 = self.start if start is None else np.asarray(start, float)
        g = self.goal if goal is None else np.asarray(goal, float)
        x = np.asarray(x, dtype=float)
        psi = self.basis(x)
        shape = (g - y0) * x[..., None]
        return (psi @ self.weights) / psi.sum(axis=-1, keepdims=True) * shape

    # -- execution --------------------------------------------------------------------
    def reset(self, start=None, goal=None, duration=None) -> None:
        """Prepare a new execution.

        Parameters
        ----------
        start, goal : array_like, shape (n_dims,), optional
            New start y0 and goal g; the demonstrated ones by default.
        duration : float, optional
            Movement duration τ (s); the demonstrated one by default (temporal scaling).
        """
        self._check_fitted()
        self._y0[:] = self.start if start is None else finite_array(start, "start").reshape(-1)
        self._g[:] = self.goal if goal is None else finite_array(goal, "goal").reshape(-1)
        self._tau_run = self.tau if duration is None else positive_float(duration, "duration")
        self._y[:] = self._y0
        self._z[:] = 0.0
        self.canonical.reset()

    def _forcing_now(self) -> np.ndarray:
        x = self.canonical.x
        psi = np.exp(-self.basis.widths * (x - self.basis.centres) ** 2)
        return (psi @ self.weights) * (x / psi.sum()) * (self._g - self._y0)

    def step(self, dt: float, coupling=None):
        """Advance one control cycle.

        Parameters
        ----------
        dt : float
            Cycle length (s), > 0.
        coupling : ndarray, shape (n_dims,), optional
            Extra forcing added to f(x) this cycle (e.g. the force term of 3.15).

        Returns
        -------
        y : ndarray, shape (n_dims,)
            Position after the step (a view of the internal state: copy to keep it).
        yd : ndarray, shape (n_dims,)
            Velocity (unit/s).
        """
        if not dt > 0.0:
            raise InputError("dt", f"must be > 0, got {dt}")
        f = self._forcing_now()
        if coupling is not None:
            f = f + coupling
        tau = self._tau_run
        self.system.step(self._y, self._z, self._g, f, dt, tau)
        self.canonical.step(dt, tau)
        return self._y, self._z / tau

    def rollout(self, dt: float = 0.001, start=None, goal=None, duration=None):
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
