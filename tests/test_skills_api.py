"""Skill DMP: bad demonstrations, JSON round trip, determinism, policy guards, dataset files."""

import json
import math

import numpy as np
import pytest

from lfd_deburr.control import Flag, make_policy
from lfd_deburr.control.base import GuardedStep
from lfd_deburr.errors import InputError
from lfd_deburr.sim.demonstrator import demonstration_set
from lfd_deburr.skills import (
    Demonstration,
    SkillDMP,
    SkillPolicy,
    SkillReference,
    load_skill,
    read_demonstration,
    train_skill,
    write_demonstration,
)

CONFIG = {"n_hidden": 4, "mlp_alpha": 1.0, "n_samples": 200}


@pytest.fixture(scope="module")
def demos():
    return demonstration_set(3, seed=5)


@pytest.fixture(scope="module")
def skill(demos):
    return SkillDMP(CONFIG).fit(demos)


def _demo(**changes):
    t = np.linspace(0.0, 10.0, 100)
    cols = {
        "t": t,
        "p": t.copy(),
        "dc": np.full(100, 0.3),
        "fn": np.full(100, 10.0),
        "ft": np.full(100, 3.5),
        "name": "bad",
    }
    cols.update(changes)
    return Demonstration(**cols)


@pytest.mark.parametrize(
    "changes, field",
    [
        (
            {
                "t": np.linspace(0, 1, 5),
                "p": np.arange(5.0),
                "dc": np.zeros(5),
                "fn": np.ones(5),
                "ft": np.ones(5),
            },
            "bad.t",
        ),
        ({"t": np.r_[np.linspace(0, 5, 50), np.linspace(4, 9, 50)]}, "bad.t[50]"),
        ({"p": np.full(100, 3.0)}, "bad.p"),
        ({"fn": None}, "bad.fn"),
        ({"ft": np.r_[np.ones(10), np.nan, np.ones(89)]}, "bad.ft[10]"),
        ({"dc": np.ones(99)}, "bad.dc"),
    ],
)
def test_bad_demonstrations_raise_naming_demo_and_field(changes, field):
    with pytest.raises(InputError) as err:
        SkillDMP(CONFIG).fit([_demo(**changes)])
    assert err.value.field == field


def test_json_round_trip_gives_identical_predictions(skill, demos):
    text = json.dumps(skill.to_dict())
    again = SkillDMP.from_dict(json.loads(text))
    d = demos[0]
    a, b = skill.policy(0.004), again.policy(0.004)
    for k in range(1, 3000):
        t = k * 0.004
        fn, ft = float(np.interp(t, d.t, d.fn)), float(np.interp(t, d.t, d.ft))
        assert a.step(t, fn, ft) == b.step(t, fn, ft)
    np.testing.assert_array_equal(skill.reproduce(d), again.reproduce(d))


def test_a_decoupled_system_has_no_force_term_and_survives_json(skill, demos):
    data = skill.to_dict()
    assert data["coupled_systems"] == [True, True]
    decoupled = SkillDMP.from_dict({**data, "coupled_systems": [False, True]})
    term = decoupled.force_term(15.0, 5.0)
    assert term[0] == 0.0 and term[1] == skill.force_term(15.0, 5.0)[1] != 0.0
    again = SkillDMP.from_dict(json.loads(json.dumps(decoupled.to_dict())))
    assert again.coupled_systems == [False, True]
    for bad in ([True], [1, 0], "yes"):
        with pytest.raises(InputError, match="coupled_systems"):
            SkillDMP.from_dict({**data, "coupled_systems": bad})


def test_fit_is_deterministic_for_a_seed(demos):
    assert SkillDMP(CONFIG).fit(demos).to_dict() == SkillDMP(CONFIG).fit(demos).to_dict()
    again = demonstration_set(3, seed=5)
    np.testing.assert_array_equal(again[1].p, demos[1].p)
    np.testing.assert_array_equal(again[1].fn, demos[1].fn)


def test_policy_matches_skill_step(skill, demos):
    """The compiled closure against SkillDMP.step (DiscreteDMP.step + the force term)."""
    d = demos[0]
    policy = skill.policy(0.01, duration=d.duration)
    skill.reset(duration=d.duration)
    worst = 0.0
    for k in range(1, int(1.3 * d.duration / 0.01)):
        t = k * 0.01
        fn, ft = float(np.interp(t, d.t, d.fn)), float(np.interp(t, d.t, d.ft))
        y, yd = skill.step(0.01, fn, ft)
        ref = policy.step(t, fn, ft)
        worst = max(worst, abs(y[0] - ref.dc), abs(y[1] - ref.p), abs(yd[1] - ref.p_rate))
    assert worst < 1e-3  # tabulation error only (mm, mm/s)


def test_policy_never_raises_on_bad_measurements(skill):
    policy = skill.policy(0.004)
    first = policy.step(0.004, 12.0, 4.0)
    for bad in (
        (0.008, math.nan, 4.0),
        (0.008, 12.0, math.inf),
        (math.nan, 1.0, 1.0),
        (0.008, "x", 1.0),
    ):
        ref = policy.step(*bad)
        assert ref.flags == Flag.INVALID_INPUT and ref.p == first.p and ref.dc == first.dc
    assert policy.step(0.004, 12.0, 4.0).flags == Flag.STALE
    assert policy.step(0.008, 1e3, 4.0).flags & Flag.EXTRAPOLATING
    gap = policy.step(0.028, 12.0, 4.0)  # a gap is integrated over the elapsed time
    assert gap.flags in (Flag.NONE, Flag.EXTRAPOLATING)
    assert gap.phase == pytest.approx(0.028 / policy.duration)  # 0.004 + 0.004 + 0.020 s
    # ... up to limits.max_gap_cycles periods; a longer one is clipped and flagged
    long_gap = policy.step(1.0, 12.0, 4.0)
    assert long_gap.flags & Flag.GAP
    max_gap = policy.limits.max_gap_cycles * 0.004
    assert long_gap.phase == pytest.approx((0.028 + max_gap) / policy.duration)


def test_dataset_round_trip_and_train_load(tmp_path, demos):
    folders = [write_demonstration(d, tmp_path / d.name) for d in demos]
    back = read_demonstration(folders[0])
    np.testing.assert_allclose(back.p, demos[0].p, atol=1e-6)
    assert json.loads((folders[0] / "manifest.json").read_text())["kind"] == "demonstration"
    stages = []
    artifact = train_skill(
        folders,
        {**CONFIG, "evaluate": False},
        progress=lambda stage, f: stages.append((stage, f)),
        calibration={"hash": "sha256:abc", "cell_name": "cell-7"},
    )
    assert [s for s, _ in stages] == ["fit", "select coupling", "done"]
    assert [f for _, f in stages] == sorted(f for _, f in stages) and stages[-1][1] == 1.0
    assert artifact["training"]["calibration"] == {"hash": "sha256:abc", "cell_name": "cell-7"}
    assert (
        artifact["metrics"]["coupling_selection"]["coupled_systems"] == artifact["coupled_systems"]
    )
    policy = load_skill(json.loads(json.dumps(artifact)), dt=0.004)
    ref = policy.step(0.004, 10.0, 3.5)
    assert math.isfinite(ref.p) and ref.flags == Flag.NONE


def test_cross_validated_network(demos):
    artifact = train_skill(
        demos, {"n_samples": 100, "cv_hidden": [4], "cv_alpha": [0.1, 10.0], "evaluate": False}
    )
    sel = artifact["metrics"]["selection"]
    assert sel["tangential"]["alpha"] in (0.1, 10.0) and sel["tangential"]["grouped"]
    assert sel["normal"]["cv_rmse"] > 0


def test_holdout_metrics_leave_one_demo_out(demos):
    from lfd_deburr.skills import holdout_metrics
    from lfd_deburr.skills.skill import config_from

    hold = holdout_metrics(demos, config_from({**CONFIG, "n_samples": 100}))
    assert hold["folds"] == 3 and hold["tangential"]["dmp"] > 0
    assert len(hold["normal"]["per_fold"]["coupled"]) == 3


def test_bad_config_and_artifact_name_the_field():
    with pytest.raises(InputError) as err:
        SkillDMP({"n_basis": 1})
    assert err.value.field == "config.n_basis"
    with pytest.raises(InputError) as err:
        SkillDMP.from_dict({"format": "nope"})
    assert err.value.field == "skill.format"


def test_written_dataset_passes_the_dataset_schema(tmp_path, demos):
    from lfd_deburr.datasets import read_dataset

    folder = write_demonstration(demos[0], tmp_path / "d")
    dataset = read_dataset(folder)
    assert dataset.manifest.kind == "demonstration"
    back = SkillDMP(CONFIG).fit([dataset, demos[1]])  # a loaded Dataset is accepted too
    assert back.demos[0]["name"] == demos[0].name


class _FailingSkillPolicy(SkillPolicy):
    """The real skill policy with a law that fails at high force: it raises above 40 N and
    returns a non-finite reference above 50 N (a model gone wrong)."""

    def _compile(self, y0, g, tau):
        law, read = super()._compile(y0, g, tau)

        def failing(elapsed, fn, ft):
            if fn > 50.0:
                return SkillReference(math.nan, 0.0, 0.0, 0.0, Flag.NONE, 0.0)
            if fn > 40.0:
                raise ZeroDivisionError("model blew up")
            return law(elapsed, fn, ft)

        return failing, read


def test_skill_and_correction_policies_share_one_guarded_step(skill):
    """A failing law is answered with the previous reference and model_error (plus gap when
    the gap was clipped), never an exception; hold() repeats it flagged stale."""
    policy = _FailingSkillPolicy(skill, 0.004)
    assert isinstance(policy, GuardedStep) and isinstance(make_policy("none", 0.004), GuardedStep)
    good = policy.step(0.004, 12.0, 4.0)
    for k, fn in enumerate((45.0, 55.0)):
        boom = policy.step(0.008 + 0.004 * k, fn, 4.0)
        assert boom.flags == Flag.MODEL_ERROR
        assert boom[:4] == good[:4] and boom.phase == good.phase
    assert policy.step(1.0, 45.0, 4.0).flags == Flag.MODEL_ERROR | Flag.GAP
    held = policy.hold()
    assert held[:4] == good[:4] and held.flags == Flag.STALE
    after = policy.step(1.004, 12.0, 4.0)
    assert not after.flags & Flag.MODEL_ERROR and after.phase > good.phase
