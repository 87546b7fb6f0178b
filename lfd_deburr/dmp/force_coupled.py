"""Force-coupled discrete DMP (thesis 3.15–3.16).

    τ ż = α_z (β_z (g − y) − z) + f(x) + f_grind(Fn, Ft)

``f_grind`` maps the measured grinding forces to an extra forcing term per DoF: a callable
``(fn, ft) -> array (n_dims,)``, a fitted force model (any estimator with ``predict``), or a
sequence with one callable / estimator / ``None`` per DoF.

:meth:`ForceCoupledDMP.step` evaluates the force term as a list of plain floats (one call
per DoF, no array) and hands it to the compiled :meth:`DiscreteDMP.step
<lfd_deburr.dmp.DiscreteDMP.step>` as its coupling; :meth:`ForceCoupledDMP.step_reference`
is the numpy statement (``grind_term`` + :meth:`DiscreteDMP.step_reference`), and
``test_force_coupled_compiled_step_matches_reference`` holds the two together.

Where the product uses it: nowhere on the control path. The deflection compensators that
run on the cell (:mod:`lfd_deburr.control.compensator`, DMP-L/DMP-AL) are the *first-order*
systems of thesis 3.19/6.4–6.9, not this second-order DMP, and the human skill couples its
forces through :class:`~lfd_deburr.dmp.DiscreteDMP`'s ``coupling`` with its own gated term
(:mod:`lfd_deburr.skills.skill`). ``ForceCoupledDMP`` is the library form of 3.15–3.16 for
users who learn a motion *and* its force reaction per DoF.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from lfd_deburr._validation import finite_float, positive_float
from lfd_deburr.dmp.discrete import DiscreteDMP
from lfd_deburr.dmp.transformation import integrate
from lfd_deburr.errors import InputError

__all__ = ["ForceCoupledDMP"]


def _as_scalar_term(term: Any, dof: int) -> Callable[[float, float], float]:
    """One DoF's coupling as ``(fn, ft) -> float``."""
    if term is None:
        return lambda fn, ft: 0.0
    if hasattr(term, "predict"):
        n_features = getattr(term, "n_features_in_", 1)

        def from_estimator(
            fn: float, ft: float, _m: Any = term, _two: bool = n_features == 2
        ) -> float:
            X = np.array([[fn, ft]]) if _two else np.array([[fn]])
            return float(np.ravel(_m.predict(X))[0])

        return from_estimator
    if callable(term):
        return lambda fn, ft: float(term(fn, ft))
    raise InputError(
        f"f_grind[{dof}]", f"must be a callable, an estimator or None, got {type(term).__name__}"
    )


class ForceCoupledDMP(DiscreteDMP):
    """A :class:`DiscreteDMP` whose transformation systems also feel the grinding force.

    Parameters
    ----------
    f_grind : callable, estimator or sequence
        The force term (3.16): ``(fn, ft) -> (n_dims,)`` (N in, forcing units out), one
        estimator with ``predict`` for a single DoF, or one entry per DoF.
    **dmp_params
        Passed to :class:`DiscreteDMP` (``n_dims``, ``n_basis``, ``alpha_z``, ...).
    """

    def __init__(self, f_grind: Any, **dmp_params: Any) -> None:
        super().__init__(**dmp_params)
        self._grind_list: Callable[[float, float], list[float]]
        if isinstance(f_grind, Sequence) and not isinstance(f_grind, (str, bytes)):
            if len(f_grind) != self.n_dims:
                raise InputError("f_grind", f"has {len(f_grind)} entries for n_dims={self.n_dims}")
            terms = [_as_scalar_term(term, i) for i, term in enumerate(f_grind)]
            self._grind_list = lambda fn, ft: [term(fn, ft) for term in terms]
        elif hasattr(f_grind, "predict"):
            if self.n_dims != 1:
                raise InputError(
                    "f_grind",
                    f"one estimator couples one DoF; pass a sequence of {self.n_dims} entries",
                )
            term = _as_scalar_term(f_grind, 0)
            self._grind_list = lambda fn, ft: [term(fn, ft)]
        elif callable(f_grind):

            def vector(fn: float, ft: float) -> np.ndarray:
                out = np.asarray(f_grind(fn, ft), dtype=float).reshape(-1)
                if out.shape != (self.n_dims,):
                    raise InputError(
                        "f_grind", f"returned shape {out.shape}, expected ({self.n_dims},)"
                    )
                return out

            self._grind_list = lambda fn, ft: vector(fn, ft).tolist()
        else:
            raise InputError(
                "f_grind",
                f"must be a callable, an estimator or a sequence, got {type(f_grind).__name__}",
            )

    def grind_term(self, fn: float, ft: float = 0.0) -> np.ndarray:
        """f_grind(Fn, Ft) (n_dims,) for forces in N; InputError names a non-finite force."""
        fn = finite_float(fn, "fn")
        ft = finite_float(ft, "ft")
        return np.array(self._grind_list(fn, ft), dtype=float)

    # The measured forces come before ``coupling``: not the parent's signature, by design.
    def step(  # type: ignore[override]
        self, dt: float, fn: float = 0.0, ft: float = 0.0, coupling: Any = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Advance one control cycle of ``dt`` (s) with the measured forces (N).

        Parameters
        ----------
        dt : float
            Cycle length (s), > 0.
        fn, ft : float
            Normal and tangential force (N), finite.
        coupling : sequence of float, shape (n_dims,), optional
            Extra forcing added to the force term.

        Returns
        -------
        y, yd : ndarray, shape (n_dims,)
            Position and velocity after the step (the same two arrays every cycle: copy
            them to keep them).
        """
        try:  # x − x is 0.0 for a finite number, NaN for NaN/±inf
            bad = (fn - fn) + (ft - ft) != 0.0
        except TypeError:
            bad = True
        if bad:
            finite_float(fn, "fn")  # raises, naming the force
            finite_float(ft, "ft")
        term = self._grind_list(fn, ft)
        if coupling is not None:
            term = [a + float(b) for a, b in zip(term, coupling)]
        step = self._step
        if step is None:
            self._check_fitted()
            step = self._reset_step()
        return step(dt, term)

    def step_reference(  # type: ignore[override]  # forces first, as in step()
        self, dt: float, fn: float = 0.0, ft: float = 0.0, coupling: Any = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`step` as numpy equations (the reference the compiled path is held to)."""
        term = self.grind_term(fn, ft)
        if coupling is not None:
            term = term + coupling
        return DiscreteDMP.step_reference(self, dt, coupling=term)

    def rollout(
        self,
        dt: float = 0.001,
        start: ArrayLike | None = None,
        goal: ArrayLike | None = None,
        duration: float | None = None,
        forces: Callable[[float, np.ndarray], tuple[float, float]] | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Integrate a whole movement under a force signal.

        Parameters
        ----------
        dt : float
            Time step (s).
        start, goal, duration
            As for :meth:`DiscreteDMP.rollout`.
        forces : callable, optional
            ``forces(t, y) -> (fn, ft)`` in N, called each step with the time (s) and the
            current position; no force by default.

        Returns
        -------
        t : ndarray (T,), Y : ndarray (T, n_dims)
        """
        dt = positive_float(dt, "dt")
        self.reset(start, goal, duration)
        if forces is None:
            return integrate(lambda t, y: self.step(dt)[0], self._y, self._tau_run, dt)
        return integrate(lambda t, y: self.step(dt, *forces(t, y))[0], self._y, self._tau_run, dt)
