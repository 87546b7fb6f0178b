"""Dynamic Movement Primitives: canonical systems, bases, discrete / rhythmic / force-coupled.

    from lfd_deburr.dmp import DiscreteDMP, RhythmicDMP
    dmp = DiscreteDMP(n_dims=2, n_basis=20).fit(t, Y)          # t (T,) s, Y (T, 2)
    t2, Y2 = dmp.rollout(dt=0.001, goal=[1.0, 2.0])
    dmp.reset(); y, yd = dmp.step(0.001)                        # one control cycle

Weights are fitted by least squares on the normalised kernel mixture; ``step`` is compiled
at ``reset`` into a closure over plain floats (``step_reference`` is the numpy form).
"""

from lfd_deburr.dmp.basis import GaussianBasis, VonMisesBasis, least_squares_weights, lwr_weights
from lfd_deburr.dmp.canonical import CanonicalSystem, PhaseOscillator
from lfd_deburr.dmp.discrete import DiscreteDMP
from lfd_deburr.dmp.force_coupled import ForceCoupledDMP
from lfd_deburr.dmp.rhythmic import RhythmicDMP
from lfd_deburr.dmp.transformation import TransformationSystem, integrate

__all__ = [
    "CanonicalSystem",
    "DiscreteDMP",
    "ForceCoupledDMP",
    "GaussianBasis",
    "PhaseOscillator",
    "RhythmicDMP",
    "TransformationSystem",
    "VonMisesBasis",
    "integrate",
    "least_squares_weights",
    "lwr_weights",
]
