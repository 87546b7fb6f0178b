"""Safe refine (docs/design.md §10): a pass that cannot teach a force law is refused with
what to do, a refined model whose predicted next pass is worse than its parent's is kept
back, and one that is not is accepted."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lfd_deburr.errors import InputError
from lfd_deburr.learning.refine import held_out_blocks, next_pass_rms, pass_teachability
from lfd_deburr.learning.series import SHORT_CALIBRATION, calibrate, run_series
from lfd_deburr.sim import learning_cell
from lfd_deburr.sim.profiles import make_profile
from lfd_deburr.training.alignment import RunPairs
from lfd_deburr.training.fitting import TrainConfig, _check_next_pass, train

Y = np.arange(0.25, 40.0, 0.5)


def test_an_anticorrelated_pass_is_refused():
    # softer where y is near 10 mm: less force, more deflection (the learning cell's case)
    k = 290.0 * (1 + 0.15 * np.sin(2 * np.pi * Y / 40.0))
    fn = 25.0 * k / 290.0
    verdict = pass_teachability(fn, fn / k + 0.02 * (290.0 / k - 1), Y)
    assert verdict["r"] < -0.3 and "anticorrelated" in verdict["reason"]


def test_a_deflection_that_follows_y_and_not_the_force_is_refused():
    rng = np.random.default_rng(0)
    fn = 25.0 + rng.normal(0, 0.3, Y.size)
    delta = 0.085 + 0.01 * np.sin(2 * np.pi * Y / 40.0)
    verdict = pass_teachability(fn, delta, Y)
    assert verdict["r2_pose"] > 0.9 and verdict["r2_force"] < 0.25
    assert "follows the position y" in verdict["reason"]


@settings(max_examples=50, deadline=None)
@given(
    stiffness=st.floats(100.0, 2000.0),
    lo=st.floats(0.5, 20.0),
    span=st.floats(2.0, 20.0),
    noise=st.floats(0.0, 0.2),
    seed=st.integers(0, 1000),
)
def test_a_force_law_is_never_refused(stiffness, lo, span, noise, seed):
    """A ramp (force rising along the part, δ = Fn / K plus noise within ±noise of its
    spread) teaches a force law whatever the stiffness."""
    rng = np.random.default_rng(seed)
    fn = lo + span * (Y - Y[0]) / np.ptp(Y)
    delta = fn / stiffness
    delta = delta + rng.normal(0, noise * np.ptp(delta), Y.size)
    assert pass_teachability(fn, delta, Y)["reason"] is None


def test_held_out_blocks_alternate():
    mask = held_out_blocks(Y, 4.0)
    assert not mask[Y < 4.0].any() and mask[(Y > 4.0) & (Y < 8.0)].all()
    assert mask.sum() == pytest.approx(Y.size / 2, abs=8)
    assert next_pass_rms([0.1, 0.2], [0.1, 0.1]) == pytest.approx(0.1 / np.sqrt(2))


def _run(name, fn, delta, y=Y):
    n = fn.size
    return RunPairs(
        dataset_id=name,
        name=name,
        y=y,
        fn=fn,
        ft=0.35 * fn,
        delta=delta,
        theta=0.004 * fn,
        count=np.full(n, 10),
        bin_width=0.5,
        t=np.arange(n) * 0.004,
        log_y=y,
        log_fn=fn,
        log_ft=0.35 * fn,
    )


class _Named:
    def __init__(self, name):
        self.name = name


def test_a_refine_that_would_machine_worse_is_kept_back(tmp_path):
    """A pass whose deflection alternates with y in 4 mm blocks at one force: fitted on
    half the blocks the refit predicts the level of those, which is wrong on the other
    half, where the parent (trained on calibration data of the true law) is right; the
    same pass without the alternation is accepted."""
    cell = learning_cell(stiffness_variation=0.0, fixture_stiffness=0.0, wear_per_pass=0.0)
    calibration = calibrate(cell, SHORT_CALIBRATION, tmp_path, 40.0)
    cfg = TrainConfig(estimator="rbf", tau_count=6)
    parent = train(calibration, cfg)
    from lfd_deburr.training.fitting import _align_all

    cal_runs, _ = _align_all(calibration, cfg, lambda *a: None, None)
    rng = np.random.default_rng(1)
    fn = 17.0 + rng.normal(0, 0.2, Y.size)
    true = fn / 290.0
    block = np.where(np.floor(Y / 4.0) % 2 == 0, 0.02, -0.02)
    for delta, kept_back in ((true + block, True), (true + rng.normal(0, 0.001, Y.size), False)):
        runs = [*cal_runs, _run("pass 1", fn, delta)]
        loaded = [*calibration, _Named("pass 1")]
        if kept_back:
            with pytest.raises(InputError) as info:
                _check_next_pass(parent, runs, loaded, [1, 1, 2], cfg, len(runs) - 1)
            assert info.value.field == "refine" and "kept back" in info.value.message
            assert "pass 1" in info.value.message and "parent's" in info.value.message
        else:
            out = _check_next_pass(parent, runs, loaded, [1, 1, 2], cfg, len(runs) - 1)
            assert out["checked"] and out["refined_rms_mm"] <= out["parent_rms_mm"]


def test_refine_on_the_learning_cell_is_refused_and_accepted_without_pose(tmp_path):
    """On the learning cell (stiffness ±15 % along y) pass 1 cannot teach a force law: the
    refine is refused naming the pass and saying to iterate, and the next pass runs the
    parent; on the same cell without the pose dependence the refine is accepted and pass
    2 is better than pass 1 (the pass's pairs extend the range of a calibration that
    stopped short of the production force)."""
    part = make_profile("straight", depth=0.45, length=40.0)
    train_cfg = {"estimator": "rbf", "tau_count": 6}
    posed = learning_cell()
    cal = calibrate(posed, SHORT_CALIBRATION, Path(tmp_path) / "a", 40.0)
    rows = run_series("refine", posed, cal, 2, part, Path(tmp_path) / "ra", train_cfg)
    assert rows[0]["refine"].startswith("pass 1:forces: force and deflection are anticorrelated")
    assert "learning 'iterate'" in rows[0]["refine"]
    flat = learning_cell(stiffness_variation=0.0, fixture_stiffness=0.0)
    cal = calibrate(flat, SHORT_CALIBRATION, Path(tmp_path) / "b", 40.0)
    rows = run_series("refine", flat, cal, 2, part, Path(tmp_path) / "rb", train_cfg)
    assert rows[0]["refine"] == "accepted"
    assert rows[1]["linear_rms"] < 0.7 * rows[0]["linear_rms"], rows
