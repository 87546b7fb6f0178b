"""Skill DMP on synthetic demonstrations: held-out reproduction, new goals, reaction to force."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lfd_deburr.sim.demonstrator import bumpy_stock, demonstration_set, execute_skill
from lfd_deburr.skills import SkillDMP, select_coupling

# The network's hyper-parameters fixed at what grouped CV picks on these demonstrations, so
# the module fits once in a few seconds (the CV path is tested in test_skills_api.py).
CONFIG = {"n_hidden": 8, "mlp_alpha": 1.0}


@pytest.fixture(scope="module")
def skill():
    demos = demonstration_set(8, seed=1)
    skill = SkillDMP(CONFIG).fit(demos)
    # Which systems keep their force term is decided on the training demonstrations only.
    skill.selection_metrics = select_coupling(skill, demos)
    return skill


@pytest.fixture(scope="module")
def held_out():
    return demonstration_set(4, seed=2)


def test_heldout_reproduction_tangential_better_normal_within_tolerance(skill, held_out):
    mse = {"normal": {"dmp": [], "coupled": []}, "tangential": {"dmp": [], "coupled": []}}
    for demo in held_out:
        m = skill.reproduction_mse(demo)
        for system in mse:
            for model in ("dmp", "coupled"):
                mse[system][model].append(m[system][model])
    t_dmp, t_cpl = np.mean(mse["tangential"]["dmp"]), np.mean(mse["tangential"]["coupled"])
    n_dmp, n_cpl = np.mean(mse["normal"]["dmp"]), np.mean(mse["normal"]["coupled"])
    print(
        f"\nheld-out MSE (mm²)  tangential {t_dmp:.4f} -> {t_cpl:.4f} ({t_cpl / t_dmp - 1:+.0%})"
        f"  [thesis 0.4154 -> 0.2783, -33%]\n"
        f"                    normal     {n_dmp:.6f} -> {n_cpl:.6f}  [thesis 0.0532 -> 0.0512]"
    )
    assert skill.coupled_systems[1]  # the force term earns its place in the feed
    assert t_cpl < 0.9 * t_dmp  # at least 10 % lower on held-out demonstrations
    assert n_cpl <= n_dmp * (1 + 1e-9)  # and no worse in depth


def test_skill_reacts_to_the_force_it_meets(skill):
    """Closed loop on a stock with burrs: feeling the force, the skill slows and the peak
    force falls; the phase-only DMP ploughs through."""
    stock = bumpy_stock(0.3, 20.0, seed=77)
    peak = {}
    for coupled in (False, True):
        out = execute_skill(skill.policy(0.004, coupled=coupled), stock, seed=3)
        peak[coupled] = out["fn"].max()
        assert abs(out["p"][-1] - skill.dmp.goal[1]) < 0.3  # at 1.2 τ, still converging
    assert peak[True] < 0.9 * peak[False]


def test_high_force_slows_the_feed(skill):
    # the force the expert expects at D_c^set = 0.30 mm on the default cell, 15.6 N
    # (k_c (0.3 mm − δ)), and 19 % above it (was 13.9 and 16.5 N on the linear 290 N/mm cell)
    p = {}
    for fn in (15.6, 18.5):
        policy = skill.policy(0.01)
        for k in range(1, 2001):
            ref = policy.step(k * 0.01, fn, 0.35 * fn)
        p[fn] = ref.p
    assert p[18.5] < p[15.6] - 0.3


@settings(max_examples=15)
@given(goal=st.floats(8.0, 40.0), set_depth=st.floats(0.15, 0.5), fn=st.floats(0.0, 20.0))
def test_new_goals_reached_without_overshoot(skill, goal, set_depth, fn):
    """Bound: overshoot beyond g ≤ 0.5 % of the travel + 0.1 mm; beyond D_c^set ≤ 0.1 mm;
    at s = 2 (twice the duration) within 1 % of the travel of g and 5 µm of D_c^set."""
    policy = skill.policy(0.02, goal=goal, set_depth=set_depth)
    travel = goal - policy.position
    refs = [policy.step(k * 0.02, fn, 0.35 * fn) for k in range(1, int(2 * policy.duration / 0.02))]
    p = np.array([r.p for r in refs])
    dc = np.array([r.dc for r in refs])
    assert p.max() - goal <= 0.005 * travel + 0.1
    assert dc.max() - set_depth <= 0.1
    assert abs(p[-1] - goal) <= 0.01 * travel
    assert abs(dc[-1] - set_depth) <= 0.005
