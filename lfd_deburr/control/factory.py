"""Policies by name: the one place that maps ``"dmp-al"``, ``"none"``, ... to objects."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from lfd_deburr.control.artifact import CompensationModel
from lfd_deburr.control.base import NullPolicy, Policy
from lfd_deburr.control.baselines import BASELINES
from lfd_deburr.control.limits import Limits
from lfd_deburr.errors import InputError

__all__ = [
    "MODEL_POLICIES",
    "TORQUE_ONLY",
    "policy_names",
    "refused_reason",
    "make_policy",
    "load_policy",
]

#: policies that run a trained compensation model
MODEL_POLICIES = ("dmp-l", "dmp-al")
#: Source [5]'s joint-torque laws: named so that a session or the bridge asking for one is
#: told why it cannot have it (:func:`refused_reason`), not that the name is unknown.
TORQUE_ONLY = ("tde-ivf", "nac", "ifbic", "svf", "torque-impedance")


def refused_reason(name: str) -> str | None:
    """Why a policy name is refused although the library has a law of that name, or None.

    [5]'s laws compute a joint's actuator torque from the torque applied one sample ago, the
    joint's measured velocity and acceleration (time-delay estimation, ideal velocity
    feedback, eqs. 21, 37–39). A session's and the bridge's cycle carries only
    ``(t, Fn, Ft)`` and answers a pose correction to a position-controlled robot whose joint
    servo closes the torque loop inside the controller: there is no torque to command and
    no applied torque or joint acceleration to estimate from. What is left of each law as a
    pose correction is its target impedance alone, the same for all five, which is policy
    ``impedance`` (docs/design.md §5).
    """
    if name not in TORQUE_ONLY:
        return None
    return (
        f"{name!r} is a joint-torque law of [5] (Jin et al., time-delay estimation with "
        "ideal velocity feedback; docs/design.md §5): it commands an actuator torque "
        "from the torque applied last sample and the joint's measured velocity and "
        "acceleration, which the correction cycle of a session or the bridge (t, Fn, Ft) "
        "does not carry and a position-controlled robot does not take; as a pose "
        "correction it is its target impedance alone, the same for all of tde-ivf, nac, "
        "ifbic, svf and torque-impedance: use policy 'impedance'"
    )


def _baselines() -> dict[str, type[Policy]]:
    """Policies that need no model: the standard process and the force-control baselines."""
    from lfd_deburr.control.force_control import FORCE_CONTROL

    return {"none": NullPolicy, **BASELINES, **FORCE_CONTROL}


def policy_names() -> list[str]:
    """Every policy name :func:`make_policy` accepts."""
    return [*MODEL_POLICIES, *_baselines()]


def make_policy(
    name: str,
    dt: float = 0.004,
    model: CompensationModel | None = None,
    tool_offset: tuple[float, float] = (0.0, 0.0),
    limits: Limits | None = None,
    beyond_range: str | None = None,
    **params: Any,
) -> Policy:
    """Build a policy by name.

    Parameters
    ----------
    name : str
        ``"dmp-l"``, ``"dmp-al"`` (need ``model``) or a baseline (``"none"``, ...).
    dt : float
        Control period (s).
    model : CompensationModel, optional
        The trained model, for the DMP policies.
    tool_offset : (float, float)
        Tool-tip offset (d_x, d_z) in mm, for DMP-AL.
    limits : Limits, optional
        Bounds of the corrections sent (every policy; the library defaults when None).
    beyond_range : {"hold", "extrapolate", "slope"}, optional
        For the DMP policies: what the correction does between the top of the model's
        training force range and the force limit; the model's own setting when None.
    **params
        Gains of a baseline.
    """
    if name in MODEL_POLICIES:
        if model is None:
            raise InputError("model", f"policy {name!r} needs a trained model")
        if params:
            raise InputError("params", f"policy {name!r} takes no parameters {sorted(params)}")
        return model.policy(
            name, dt=dt, tool_offset=tool_offset, limits=limits, beyond_range=beyond_range
        )
    if beyond_range is not None:
        raise InputError(
            "beyond_range", f"applies to the model policies {list(MODEL_POLICIES)}, not {name!r}"
        )
    baselines = _baselines()
    refused = refused_reason(name)
    if refused is not None:
        raise InputError("policy", refused)
    if name not in baselines:
        raise InputError("policy", f"unknown policy {name!r}; choose one of {policy_names()}")
    if "limits" in params:
        raise InputError("params", "give limits as the 'limits' argument, not a parameter")
    try:
        return baselines[name](dt=dt, limits=limits, **params)
    except TypeError as exc:
        raise InputError("params", f"bad parameters for {name!r}: {exc}") from None


def load_policy(
    source: str | Path | dict[str, Any],
    policy: str = "dmp-al",
    dt: float = 0.004,
    tool_offset: tuple[float, float] = (0.0, 0.0),
    limits: Limits | None = None,
    beyond_range: str | None = None,
) -> Policy:
    """Load a model artifact (path or dict) and make one policy from it.

    ``beyond_range`` (``"hold"``, ``"extrapolate"``) overrides the artifact's rule between
    the top of the training force range and the force limit (see :func:`make_policy`).

    Examples
    --------
    >>> policy = load_policy("model.json", policy="dmp-al", dt=0.004)   # doctest: +SKIP
    >>> c = policy.step(Measurement(t=0.004, fn=20.0, ft=7.0))           # doctest: +SKIP
    """
    if policy not in MODEL_POLICIES:
        return make_policy(policy, dt=dt, limits=limits, beyond_range=beyond_range)
    return make_policy(
        policy,
        dt=dt,
        model=CompensationModel.load(source),
        tool_offset=tool_offset,
        limits=limits,
        beyond_range=beyond_range,
    )
