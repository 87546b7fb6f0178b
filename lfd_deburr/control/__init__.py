"""Control policies: DMP-L/DMP-AL compensators and baselines behind one interface.

from lfd_deburr.control import Measurement, load_policy
policy = load_policy("model.json", policy="dmp-al", dt=0.004)
c = policy.step(Measurement(t=0.004, fn=20.0, ft=7.0))    # c.dz, c.dv, c.dx, c.flags

The model artifact (:mod:`~lfd_deburr.control.artifact`) lives here, beside the policies it
makes; training writes it and imports it from here.
"""

from lfd_deburr.control.artifact import (
    ARTIFACT_FORMAT,
    CompensationModel,
    ModelArtifact,
    build_artifact,
    read_artifact,
)
from lfd_deburr.control.base import Correction, Flag, Measurement, NullPolicy, Policy, flag_names
from lfd_deburr.control.compensator import DeflectionCompensator, first_order_step, tip_compensation
from lfd_deburr.control.factory import load_policy, make_policy, policy_names
from lfd_deburr.control.limits import DEFAULT_LIMITS, Limits, OutputClamp

__all__ = [
    "ARTIFACT_FORMAT",
    "CompensationModel",
    "ModelArtifact",
    "build_artifact",
    "read_artifact",
    "Correction",
    "DEFAULT_LIMITS",
    "DeflectionCompensator",
    "OutputClamp",
    "Flag",
    "Limits",
    "Measurement",
    "NullPolicy",
    "Policy",
    "flag_names",
    "load_policy",
    "make_policy",
    "policy_names",
    "first_order_step",
    "tip_compensation",
]
