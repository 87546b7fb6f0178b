"""Process simulator: a synthetic non-stiff grinding cell calibrated to the thesis (docs/design.md §5).

    from lfd_deburr.sim import SimConfig, run_pass, straight, plane_form_error
    result = run_pass(straight(0.45), policy=None, config=SimConfig(), seed=0)
    result.log.fn, result.log.y           # force log (N, mm), one entry per control cycle
    plane_form_error(result.scan)         # mean/std/rms of e = z and of the line angles

The dynamic cell (:mod:`lfd_deburr.sim.dynamic`) adds inertia for the force-control
transients: ``DynamicCell(DynamicCellConfig()).run(policy, 2.0, profile=straight(0.45))``.
"""

from lfd_deburr.sim.config import SimConfig, cutting_stiffness, learning_cell
from lfd_deburr.sim.dynamic import (
    DynamicCell,
    DynamicCellConfig,
    FrictionJoint,
    FrictionJointConfig,
    force_metrics,
)
from lfd_deburr.sim.oracle import IdealCompensator
from lfd_deburr.sim.plant import DeflectionLaw, Plant, SimulationError, machined_height
from lfd_deburr.sim.profiles import (
    PROFILES,
    Profile,
    large_upsets,
    make_profile,
    ramped,
    random_burrs,
    scallops,
    sinusoidal,
    straight,
    trapezoidal,
)
from lfd_deburr.sim.runner import FORCE_COLUMNS, ForceLog, PassResult, run_pass
from lfd_deburr.sim.scanner import Scan, plane_form_error, scan_surface

__all__ = [
    "DynamicCell",
    "DynamicCellConfig",
    "FrictionJoint",
    "FrictionJointConfig",
    "force_metrics",
    "FORCE_COLUMNS",
    "PROFILES",
    "DeflectionLaw",
    "ForceLog",
    "IdealCompensator",
    "PassResult",
    "Plant",
    "Profile",
    "Scan",
    "SimConfig",
    "learning_cell",
    "SimulationError",
    "cutting_stiffness",
    "large_upsets",
    "machined_height",
    "make_profile",
    "plane_form_error",
    "ramped",
    "random_burrs",
    "run_pass",
    "scallops",
    "scan_surface",
    "sinusoidal",
    "straight",
    "trapezoidal",
]
