"""The ideal compensator: a policy that knows the plant's true deflection law.

It is the upper bound a learned compensator (DMP-L/DMP-AL) can reach in the simulator:
from the measured normal force it commands ``dz = −δ(Fn)`` and ``dv = −θ(Fn)`` with the
plant's own :class:`~lfd_deburr.sim.plant.DeflectionLaw`, with no lag and no model error.
In a pose-dependent cell (:meth:`SimConfig.stiffness_at`) it is told the feed position of
each measurement (:meth:`IdealCompensator.step_at`) and uses the law there.
It still acts one cycle late (the measured force of cycle k shapes cycle k+1) and sees the
sensor's noise, like any policy.
"""

from __future__ import annotations

from lfd_deburr.control.base import Correction, Policy
from lfd_deburr.sim.config import SimConfig
from lfd_deburr.sim.plant import DeflectionLaw

__all__ = ["IdealCompensator"]


class IdealCompensator(Policy):
    """Cancel the true deflection and angular deviation of the measured force.

    Parameters
    ----------
    law : DeflectionLaw or SimConfig
        The plant's deflection law (or the config it is built from).
    dt : float
        Control period (s).
    angular : bool
        Also cancel the angular deviation (like DMP-AL); False cancels δ only (DMP-L).
    """

    name = "ideal"

    def __init__(self, law: DeflectionLaw | SimConfig, dt: float = 0.004, angular: bool = True):
        super().__init__(dt)
        self.config = law if isinstance(law, SimConfig) else None
        self.law = DeflectionLaw.from_config(law) if isinstance(law, SimConfig) else law
        self._law_now = self.law
        self.angular = bool(angular)

    def step_at(self, m, y: float) -> Correction:
        """:meth:`step` with the deflection law at feed position ``y`` (mm)."""
        if self.config is not None and self.config.pose_dependent:
            self._law_now = DeflectionLaw.at(self.config, y)
        return self.step(m)

    def _step(self, elapsed: float, fn: float, ft: float) -> Correction:
        fn = max(fn, 0.0)  # noise around zero force must not lift the tool
        law = self._law_now
        dv = -law.deviation(fn) if self.angular else 0.0
        return Correction(dz=-law.deflection(fn), dv=dv)
