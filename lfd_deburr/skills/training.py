"""Entry points for the service: train a skill artifact from demonstrations, load a policy.

    artifact = train_skill(["data/samples/demo-1", ...], {"n_basis": 60})   # JSON-ready dict
    policy = load_skill(artifact, dt=0.004)                                  # SkillPolicy
    ref = policy.step(t, fn, ft)                                             # ref.p, ref.dc, ...

The artifact is the skill's JSON (``lfd-deburr/skill@1``, :meth:`SkillDMP.to_dict`) plus
provenance (``training``: demonstrations, sample counts, force range) and ``metrics``:
leave-one-demonstration-out reproduction MSE (mm²) of the phase-only DMP and of the
force-coupled skill per system — the numbers the thesis reports in §5.3.
"""

from __future__ import annotations

import datetime as _dt
from typing import Any

import numpy as np

from lfd_deburr.control.artifact import calibration_ref
from lfd_deburr.errors import InputError
from lfd_deburr.skills.demonstration import as_demonstration
from lfd_deburr.skills.policy import SkillPolicy
from lfd_deburr.skills.skill import SYSTEMS, SkillDMP, config_from

__all__ = ["train_skill", "load_skill", "holdout_metrics", "select_coupling"]


def holdout_metrics(demos, config) -> dict[str, Any]:
    """Leave-one-demonstration-out reproduction MSE (mm²), phase-only vs force-coupled.

    The network's hyper-parameters are those chosen on all demonstrations (refitting the
    cross-validation per fold would cost n× more for little change).

    Parameters
    ----------
    demos : list of Demonstration
        Validated, at least 2.
    config : SkillConfig
        With ``n_hidden`` and ``mlp_alpha`` fixed.

    Returns
    -------
    dict
        ``{"normal": {"dmp", "coupled", "change"}, "tangential": {...}, "folds": n}``;
        ``change`` is the relative change of the mean MSE (negative = the force term helps).
    """
    per: dict[str, dict[str, list[float]]] = {n: {"dmp": [], "coupled": []} for n in SYSTEMS}
    for k, held in enumerate(demos):
        rest = demos[:k] + demos[k + 1 :]
        skill = SkillDMP(config).fit(rest)
        mse = skill.reproduction_mse(held)
        for name in SYSTEMS:
            for label in ("dmp", "coupled"):
                per[name][label].append(mse[name][label])
    out: dict[str, Any] = {"folds": len(demos), "unit": "mm^2"}
    for name in SYSTEMS:
        dmp, coupled = float(np.mean(per[name]["dmp"])), float(np.mean(per[name]["coupled"]))
        out[name] = {
            "dmp": dmp,
            "coupled": coupled,
            "change": (coupled - dmp) / dmp if dmp > 0 else 0.0,
            "per_fold": {key: [float(v) for v in vals] for key, vals in per[name].items()},
        }
    return out


def _fixed(config, skill: SkillDMP):
    """The config with the network's hyper-parameters fixed at what ``skill`` chose."""
    return config.model_copy(
        update={
            "n_hidden": config.n_hidden or skill.selection["tangential"]["n_hidden"],
            "mlp_alpha": config.mlp_alpha or skill.selection["tangential"]["alpha"],
        }
    )


def select_coupling(skill: SkillDMP, demos) -> dict[str, Any]:
    """Keep each system's force term only where it improves reproduction on unseen demos.

    Leave-one-demonstration-out over ``demos`` (the ones ``skill`` was fitted on): a
    system stays force-coupled when its mean held-out MSE with f^Deb is lower than without.
    In the thesis the force term helps both systems; on data where the force follows the
    motion instead of causing it (a deeper cut raises the force), the network learns the
    wrong direction of cause, and this keeps it from making the skill worse.

    Returns
    -------
    dict
        :func:`holdout_metrics` of the selection, plus ``coupled_systems``.
    """
    demos = [as_demonstration(d, i) for i, d in enumerate(demos)]
    if len(demos) < 3:
        raise InputError("demos", "selecting the coupling needs at least 3 demonstrations")
    metrics = holdout_metrics(demos, _fixed(skill.config, skill))
    skill.coupled_systems = [metrics[name]["coupled"] < metrics[name]["dmp"] for name in SYSTEMS]
    skill._table = None
    skill.reset()
    return {**metrics, "coupled_systems": list(skill.coupled_systems)}


def train_skill(
    datasets_or_demos, config=None, dataset_refs=(), progress=None, calibration: dict | None = None
) -> dict[str, Any]:
    """Fit a skill on demonstrations and return its JSON artifact.

    Parameters
    ----------
    datasets_or_demos : sequence
        Demonstrations: :class:`~lfd_deburr.skills.Demonstration` objects, mappings of the
        columns ``t, p, dc, fn, ft``, or demonstration dataset folders.
    config : dict or SkillConfig, optional
        Hyper-parameters (:class:`~lfd_deburr.skills.SkillConfig`); an unknown or invalid
        key raises :class:`InputError` naming ``config.<key>``.
    dataset_refs : sequence of dict, optional
        Provenance (``{"id", "sha256", "name"}`` per dataset) recorded in ``training``.
    progress : callable, optional
        ``progress(stage, fraction)``: stages ``fit``, ``select coupling``, ``hold-out``,
        ``done``, fraction of the whole job in [0, 1].
    calibration : dict, optional
        ``{"hash", "cell_name"}`` of the cell's calibration profile, recorded in
        ``training`` (see :func:`lfd_deburr.control.artifact.calibration_ref`).

    Returns
    -------
    dict
        JSON-ready: the skill (``format`` ``lfd-deburr/skill@1``), ``created``,
        ``training`` and ``metrics``.
    """

    def report(stage: str, fraction: float) -> None:
        if progress is not None:
            progress(stage, fraction)

    config = config_from(config)
    demos = [as_demonstration(d, i) for i, d in enumerate(datasets_or_demos)]
    if not demos:
        raise InputError("datasets", "needs at least one demonstration")
    report("fit", 0.05)
    skill = SkillDMP(config).fit(demos)
    metrics: dict[str, Any] = {"selection": skill.selection}
    if config.select_coupling and len(demos) >= 3:
        report("select coupling", 0.4)
        metrics["coupling_selection"] = select_coupling(skill, demos)
    artifact = skill.to_dict()
    artifact["created"] = _dt.datetime.now(_dt.UTC).isoformat()
    artifact["training"] = {
        "demonstrations": [
            {"name": d.name, "samples": int(d.t.size), "duration_s": d.duration} for d in demos
        ],
        "datasets": [dict(r) for r in dataset_refs],
        "fn_range": list(skill.fn_range),
        "ft_range": list(skill.ft_range),
        "calibration": calibration_ref(calibration),
    }
    if config.evaluate and len(demos) >= 2:
        report("hold-out", 0.7)
        metrics["holdout"] = metrics.get("coupling_selection") or holdout_metrics(
            demos, _fixed(config, skill)
        )
    artifact["metrics"] = metrics
    report("done", 1.0)
    return artifact


def load_skill(artifact: dict[str, Any], dt: float = 0.004, **targets) -> SkillPolicy:
    """A :class:`SkillPolicy` from a :func:`train_skill` artifact (or ``SkillDMP.to_dict``).

    Parameters
    ----------
    artifact : dict
        The JSON artifact; validated (:class:`InputError` names a bad field).
    dt : float
        Control period (s).
    **targets
        ``start``, ``goal``, ``depth_start``, ``set_depth`` (mm), ``duration`` (s),
        ``coupled``; see :class:`SkillPolicy`.
    """
    return SkillPolicy(SkillDMP.from_dict(artifact), dt, **targets)
