"""The spring–damper transformation system shared by discrete and rhythmic DMPs.

    τ ż = α_z (β_z (g − y) − z) + f          τ ẏ = z                    (thesis 3.1–3.2)

One system per degree of freedom; all DoFs share α_z, β_z and τ. The step integrates the
linear system *exactly* with the forcing term held over the step (zero-order hold), through
the matrix exponential of the 2×2 system matrix, so it is stable for any time step.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.linalg import expm

from lfd_deburr._validation import positive_float

__all__ = ["TransformationSystem", "integrate"]


class TransformationSystem:
    """Second-order attractor toward ``g`` driven by a forcing term.

    Parameters
    ----------
    alpha_z : float
        Damping gain (1), > 0.
    beta_z : float or None
        Stiffness gain (1), > 0; ``alpha_z / 4`` (critically damped) by default.
    """

    def __init__(self, alpha_z: float = 25.0, beta_z: float | None = None):
        self.alpha_z = positive_float(alpha_z, "alpha_z")
        self.beta_z = self.alpha_z / 4.0 if beta_z is None else positive_float(beta_z, "beta_z")
        self._key: tuple[float, float] | None = None
        self._phi = (1.0, 0.0, 0.0, 1.0)

    def forcing_target(
        self, t: np.ndarray, Y: np.ndarray, g: np.ndarray, tau: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Forcing term that makes the system follow ``Y`` (thesis 3.14, corrected).

        ``f_target = τ² ÿ − α_z (β_z (g − y) − τ ẏ)``.

        Parameters
        ----------
        t : ndarray, shape (T,)
            Sample times (s), increasing.
        Y : ndarray, shape (T, n_dims)
            Demonstrated positions (any length unit).
        g : ndarray, shape (n_dims,)
            Goal (discrete) or anchor (rhythmic).
        tau : float
            Time constant (s).

        Returns
        -------
        f_target : ndarray, shape (T, n_dims)
        Yd : ndarray, shape (T, n_dims)
            Demonstrated velocity (unit/s), second-order accurate.
        """
        Yd = np.gradient(Y, t, axis=0, edge_order=2)
        Ydd = np.gradient(Yd, t, axis=0, edge_order=2)
        f = tau**2 * Ydd - self.alpha_z * (self.beta_z * (g - Y) - tau * Yd)
        return f, Yd

    def transition(self, dt: float, tau: float) -> tuple[float, float, float, float]:
        """Exact state transition of the unforced system over one step (zero-order hold).

        With the forcing term held, the deviation from equilibrium ``e = y − y*`` (``y* = g
        + f / (α_z β_z)``) and ``z`` evolve as ``[e, z](t + dt) = P [e, z](t)`` with ``P =
        expm(A dt)``, ``A = [[0, 1/τ], [−α_z β_z / τ, −α_z / τ]]`` (thesis 3.1–3.2).
        :meth:`step` applies it to arrays; the compiled DMP and skill closures apply it to
        scalars, so all share this one matrix exponential.

        Parameters
        ----------
        dt : float
            Step (s).
        tau : float
            Time constant τ (s).

        Returns
        -------
        (p00, p01, p10, p11) : tuple of float
            ``P`` row by row (dimensionless: ``e`` and ``z`` share the position unit).
            The last ``(dt, τ)`` is cached: a loop at a fixed step computes ``expm`` once.
        """
        key = (dt, tau)
        if key != self._key:
            a, b = self.alpha_z, self.beta_z
            A = np.array([[0.0, 1.0 / tau], [-a * b / tau, -a / tau]])
            P = expm(A * dt)
            self._phi = (float(P[0, 0]), float(P[0, 1]), float(P[1, 0]), float(P[1, 1]))
            self._key = key
        return self._phi

    def step(
        self, y: np.ndarray, z: np.ndarray, g: np.ndarray, f: np.ndarray, dt: float, tau: float
    ) -> None:
        """Advance ``y`` and ``z`` (n_dims,) in place by ``dt`` (s) with forcing ``f`` held.

        With f constant the equilibrium is ``y* = g + f / (α_z β_z)``; the deviation
        ``e = y − y*`` and ``z`` evolve by the exact transition matrix.
        """
        p00, p01, p10, p11 = self.transition(dt, tau)
        y_eq = g + f / (self.alpha_z * self.beta_z)
        e = y - y_eq
        e_new = p00 * e + p01 * z
        z *= p11
        z += p10 * e
        np.add(e_new, y_eq, out=y)


def integrate(
    advance: Callable[[float, np.ndarray], np.ndarray],
    y_first: np.ndarray,
    duration: float,
    dt: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Run ``advance(t, y) -> y_next`` from ``y_first`` for ``duration`` (s) in steps ``dt``.

    Returns
    -------
    t : ndarray, shape (T,)
        Times (s) from 0, T = round(duration / dt) + 1.
    Y : ndarray, shape (T, n_dims)
        ``Y[0] = y_first``, then each step's output.
    """
    n = int(round(duration / dt))
    t = np.arange(n + 1) * dt
    Y = np.empty((n + 1, y_first.shape[0]))
    Y[0] = y_first
    for k in range(1, n + 1):
        Y[k] = advance(t[k - 1], Y[k - 1])
    return t, Y
