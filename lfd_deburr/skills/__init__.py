"""The human-skill DMP of thesis ch. 5 (docs/design.md §4.6): learn deburring motions from demonstrations.

from lfd_deburr.skills import SkillDMP, train_skill, load_skill
skill = SkillDMP({"n_basis": 60}).fit(demos)          # demos: t, p, dc, fn, ft
t, Y = skill.rollout(goal=25.0, set_depth=0.35)       # Y[:, 0] = D_c, Y[:, 1] = p (mm)
policy = load_skill(train_skill(demos), dt=0.004)
ref = policy.step(t=0.004, fn=14.0, ft=4.9)           # ref.p, ref.dc, ref.p_rate, ref.dc_rate
"""

from lfd_deburr.skills.demonstration import (
    COLUMNS,
    Demonstration,
    as_demonstration,
    read_demonstration,
    write_demonstration,
)
from lfd_deburr.skills.policy import SkillPolicy, SkillReference
from lfd_deburr.skills.skill import NORMAL, SKILL_FORMAT, SYSTEMS, TANGENTIAL, SkillConfig, SkillDMP
from lfd_deburr.skills.training import holdout_metrics, load_skill, select_coupling, train_skill

__all__ = [
    "COLUMNS",
    "Demonstration",
    "NORMAL",
    "SKILL_FORMAT",
    "SYSTEMS",
    "SkillConfig",
    "SkillDMP",
    "SkillPolicy",
    "SkillReference",
    "TANGENTIAL",
    "as_demonstration",
    "holdout_metrics",
    "select_coupling",
    "load_skill",
    "read_demonstration",
    "train_skill",
    "write_demonstration",
]
