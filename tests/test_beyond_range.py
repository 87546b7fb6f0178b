"""Beyond the training force range: the run-time rule, the force limit, the loop gain."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from lfd_app.cli import app
from lfd_deburr.control import (
    DeflectionCompensator,
    Flag,
    Limits,
    Measurement,
    build_artifact,
    load_policy,
    make_policy,
    read_artifact,
)
from lfd_deburr.errors import InputError
from lfd_deburr.force_models import BayesForceModel, ForceTable, MLPForceModel, RBFForceModel
from lfd_deburr.sim import SimConfig, make_profile, run_pass
from lfd_deburr.sim.dataset import write_deflection_dataset
from lfd_deburr.training.fitting import LOOP_GAIN_REFUSE, loop_gain, train

DT = 0.004
L = 40.0
SMALL = {  # small estimators: fits of a few tens of ms, so hypothesis can vary the data
    "rbf": lambda: RBFForceModel(n_basis=6, width=1.0, alpha=1e-3),
    "rbf-wiggly": lambda: RBFForceModel(n_basis=12, width=0.5, alpha=1e-6),
    "bayes": lambda: BayesForceModel(n_basis=8, width=0.8),
    "mlp": lambda: MLPForceModel(n_hidden=5, alpha=1e-3),
}


def _pairs(seed, n, lo, hi, stiffness, quadratic, wiggle, noise, two_inputs=False):
    rng = np.random.default_rng(seed)
    fn = rng.uniform(lo, hi, n)
    y = fn / stiffness + quadratic * fn**2 + wiggle * np.sin(fn / 2.0) + rng.normal(0, noise, n)
    X = np.c_[fn, 0.35 * fn] if two_inputs else fn[:, None]
    return X, y


def _steady(policy, fn, ft):
    """The correction the law settles to at a constant force (τ ≪ dt: one step is enough)."""
    policy.reset()
    policy.step(Measurement(DT, fn, ft))
    return policy.step(Measurement(2 * DT, fn, ft))


def _forces(hi):
    # dense over [0, L), with the places the rule changes: the range's ends, just below L
    return np.unique(
        np.r_[np.linspace(0.0, L, 401)[:-1], hi - 1e-6, hi, hi + 1e-6, L - 1e-3, L - 1e-9]
    )


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    kind=st.sampled_from(sorted(SMALL)),
    seed=st.integers(0, 10_000),
    n=st.integers(20, 120),
    lo=st.floats(0.2, 10.0),
    span=st.floats(3.0, 29.0),
    stiffness=st.floats(100.0, 800.0),
    quadratic=st.floats(0.0, 5e-5),
    wiggle=st.sampled_from([0.0, 0.002, 0.01]),
    noise=st.floats(0.0, 0.01),
    beyond=st.sampled_from(["hold", "extrapolate", "slope"]),
    two=st.booleans(),
)
def test_correction_never_decreases_as_the_force_rises(
    kind, seed, n, lo, span, stiffness, quadratic, wiggle, noise, beyond, two
):
    hi = min(lo + span, 39.0)
    X, y = _pairs(seed, n, lo, hi, stiffness, quadratic, wiggle, noise, two)
    rng = np.random.default_rng(seed + 1)
    theta = 0.01 * X[:, 0] + 10 * wiggle * np.sin(X[:, 0] / 3.0) + rng.normal(0, 5 * noise, n)
    deflection = SMALL[kind]().fit(X, y)
    deviation = SMALL[kind]().fit(X, theta)
    policy = DeflectionCompensator(
        ForceTable(deflection, beyond_range=beyond),
        DT,
        tau_z=1e-5,
        deviation=ForceTable(deviation, beyond_range=beyond),
        limits=Limits.unbounded(),
    )
    prev_dz = prev_dv = 0.0
    for fn in _forces(deflection.fn_range_[1]):
        c = _steady(policy, float(fn), 0.35 * float(fn) if two else 0.0)
        assert abs(c.dz) >= prev_dz - 1e-12, (fn, c.dz, prev_dz)
        assert abs(c.dv) >= prev_dv - 1e-12, (fn, c.dv, prev_dv)
        prev_dz, prev_dv = abs(c.dz), abs(c.dv)
        assert not c.flags & Flag.FORCE_LIMIT
    # at Fn = 0 no correction (f(0) = 0, exact)
    assert _steady(policy, 0.0, 0.0)[:3] == (0.0, 0.0, 0.0)


@pytest.fixture(scope="module")
def models():
    X, y = _pairs(0, 300, 3.0, 30.0, 290.0, 0.0, 0.0, 0.002)
    theta = 0.01 * X[:, 0] + np.random.default_rng(1).normal(0, 0.005, X.shape[0])
    return RBFForceModel().fit(X, y), RBFForceModel().fit(X, theta)


@settings(
    max_examples=25,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(
    max_dz=st.floats(0.01, 1.0),
    max_rate=st.floats(0.1, 20.0),
    max_dv=st.floats(0.01, 2.0),
    max_dv_rate=st.floats(0.5, 50.0),
    fn_before=st.floats(5.0, 39.9),
    fn_over=st.floats(L, 1e4),
    offset=st.sampled_from([(0.0, 0.0), (30.0, 250.0)]),
)
def test_above_the_limit_the_correction_reaches_zero_at_the_rate_limit(
    models, max_dz, max_rate, max_dv, max_dv_rate, fn_before, fn_over, offset
):
    limits = Limits(max_dz=max_dz, max_rate=max_rate, max_dv=max_dv, max_dv_rate=max_dv_rate)
    policy = DeflectionCompensator(
        ForceTable(models[0]),
        DT,
        tau_z=0.05,
        deviation=ForceTable(models[1]),
        tool_offset=offset,
        limits=limits,
    )
    t = 0.0
    for _ in range(300):  # build up a correction at a force inside [0, L)
        t += DT
        c = policy.step(Measurement(t, fn_before, 0.0))
    assert c.dz != 0.0 and c.dv != 0.0 and not c.flags & Flag.FORCE_LIMIT
    # dz within max_dz / max_rate, the tilt within max_dv / max_dv_rate; with a tool offset
    # the tip's dz, dx terms follow the tilt down, so those two times add up at most
    n_z = math.ceil(max_dz / max_rate / DT + 1e-9) + 1
    n_v = math.ceil(max_dv / max_dv_rate / DT + 1e-9) + 1
    n = max(n_z, n_v) if offset == (0.0, 0.0) else n_z + n_v
    prev = abs(c.dz), abs(c.dv)
    for k in range(1, n + 1):
        t += DT
        c = policy.step(Measurement(t, fn_over, 0.0))
        assert c.flags & Flag.FORCE_LIMIT
        assert abs(c.dv) <= prev[1] + 1e-15  # straight back, never away from zero
        if k >= n_v:
            assert c.dv == 0.0
        if offset == (0.0, 0.0):
            assert abs(c.dz) <= prev[0] + 1e-15
            if k >= n_z:
                assert c.dz == 0.0
        prev = abs(c.dz), abs(c.dv)
    assert (c.dz, c.dv, c.dx) == (0.0, 0.0, 0.0)
    # and with the force back inside the range the correction builds up again
    t += DT
    assert policy.step(Measurement(t, fn_before, 0.0)).dv < 0.0


def test_hold_and_extrapolate(models):
    deflection, deviation = models
    hi = deflection.fn_range_[1]  # ≈ 30 N
    art = build_artifact(deflection, tau_z=1e-5, deviation=deviation, tau_v=1e-5)
    assert art["beyond_range"] == "hold"
    held = load_policy(art, "dmp-al", limits=Limits.unbounded())
    free = load_policy(art, "dmp-al", limits=Limits.unbounded(), beyond_range="extrapolate")
    at_top = _steady(held, hi + 0.5, 0.0)
    # the value held is the model's at the top of the range (to one table cell, 0.01 N)
    assert -at_top.dz == pytest.approx(deflection.predict([[hi]])[0], abs=1e-5)
    assert -at_top.dv == pytest.approx(deviation.predict([[hi]])[0], abs=1e-4)
    for fn in (32.0, 36.0, 39.5):
        c = _steady(held, fn, 0.0)
        assert c.flags & Flag.EXTRAPOLATING and not c.flags & Flag.FORCE_LIMIT
        assert c.dz == pytest.approx(at_top.dz, abs=1e-9)
        assert c.dv == pytest.approx(at_top.dv, abs=1e-9)
        e = _steady(free, fn, 0.0)
        assert e.flags & Flag.EXTRAPOLATING
        # the fitted curve, under the monotone envelope: its highest value up to Fn
        upto = np.linspace(hi, fn, 2001)[:, None]
        assert -e.dz == pytest.approx(deflection.predict(upto).max(), abs=1e-6)
        assert -e.dz > -c.dz + 0.001 and -e.dv > -c.dv + 0.005
    # the artifact's setting is the default, a policy overrides it
    art_x = build_artifact(deflection, tau_z=1e-5, beyond_range="extrapolate")
    assert _steady(
        load_policy(art_x, "dmp-l", limits=Limits.unbounded()), 36.0, 0.0
    ).dz == pytest.approx(_steady(free, 36.0, 0.0).dz)
    held_x = load_policy(art_x, "dmp-l", limits=Limits.unbounded(), beyond_range="hold")
    assert _steady(held_x, 36.0, 0.0).dz == pytest.approx(at_top.dz, abs=1e-9)
    with pytest.raises(InputError, match="beyond_range"):
        load_policy(art, "dmp-l", beyond_range="clip")
    with pytest.raises(InputError, match="beyond_range"):
        make_policy("pid", beyond_range="hold")
    with pytest.raises(InputError, match="beyond_range"):
        build_artifact(deflection, tau_z=0.05, beyond_range="zero")


def test_light_contact_interpolates_to_zero(models):
    table = ForceTable(models[0])
    lo = models[0].fn_range_[0]
    at_lo = table(lo)
    for frac in (0.25, 0.5, 0.75):
        assert table(frac * lo) == pytest.approx(frac * at_lo, rel=1e-3)


def test_artifact_round_trip_and_old_artifacts(models, tmp_path):
    art = build_artifact(models[0], tau_z=0.05, beyond_range="extrapolate")
    path = tmp_path / "model.json"
    path.write_text(json.dumps(art))
    assert read_artifact(path).beyond_range == "extrapolate"
    assert json.loads(json.dumps(read_artifact(path).model_dump(mode="json"))) == art
    old = dict(art)
    del old["beyond_range"]  # written before the field existed
    assert read_artifact(old).beyond_range == "hold"
    c = _steady(load_policy(old, "dmp-l", limits=Limits.unbounded()), 36.0, 0.0)
    assert c.flags & Flag.EXTRAPOLATING
    with pytest.raises(InputError, match="beyond_range"):
        read_artifact({**art, "beyond_range": "zero"})


# -- the loop gain ----------------------------------------------------------------------


def _dataset(root, name, stiffness, profile="straight", depth=0.45, seed=1, k_c=55.0):
    params = {"depth": depth, "length": 16.0}
    if profile == "ramped":
        params["start_depth"] = 0.05
    # linear cells (no backlash), so the gain has a closed form k_c/K_z / (1 + k_c/K_z)
    cfg = SimConfig(stiffness=stiffness, backlash=0.0, k_c=k_c)
    result = run_pass(make_profile(profile, **params), config=cfg, seed=seed)
    return write_deflection_dataset(result, root / name, name, log_every=5)


FAST = {"estimator": "rbf", "angular": False, "tau_count": 3, "cv_folds": 2}


def _gain(k_c, stiffness):
    """The loop gain of a linear cell: k_c δ′ / (1 + k_c δ′) with δ′ = 1/K_z."""
    return (k_c / stiffness) / (1.0 + k_c / stiffness)


# (k_c N/mm, K_z N/mm) per cell. The gain is k_c δ′/(1 + k_c δ′): 0.5 at k_c δ′ = 1 and 0.9
# at 9, so warning needs a cell softer than k_c (25 N/mm: 0.69) and refusal one whose
# deflection takes nearly all the depth (k_c 1100 against 50 N/mm: 0.96)
CELLS = {"default": (55.0, 290.0), "soft": (55.0, 25.0), "very-soft": (1100.0, 50.0)}


@pytest.fixture(scope="module")
def cells(tmp_path_factory):
    root = tmp_path_factory.mktemp("cells")
    return {
        k: [
            _dataset(root, f"{k}-ramp", s, "ramped", 0.5, seed=2, k_c=kc),
            _dataset(root, f"{k}-straight", s, seed=3, k_c=kc),
        ]
        for k, (kc, s) in CELLS.items()
    }


def test_loop_gain_by_hand():
    # a table of δ̂ = Fn / 290 (mm) and k_c = 55 N/mm: δ̂′ = 1/290 mm/N, k_c δ̂′ = 0.190,
    # gain 0.190 / 1.190 = 0.1594, k_eff = 55 / 1.190 = 46.2 N/mm
    fn = np.linspace(0.0, 30.0, 121)
    table = ForceTable(RBFForceModel().fit(fn[:, None], fn / 290.0))
    gain = loop_gain(table, 55.0)
    s = gain["max_slope_mm_per_n"]
    assert s == pytest.approx(1.0 / 290.0, rel=0.05)  # the RBF fit's steepest stretch
    assert gain["value"] == pytest.approx(55.0 * s / (1.0 + 55.0 * s), rel=1e-12)
    assert gain["value"] == pytest.approx(0.1594, rel=0.05)
    assert gain["k_c_n_per_mm"] == 55.0  # the engaged-depth estimate, as given
    assert gain["k_eff_n_per_mm"] == pytest.approx(46.2, rel=0.01)
    assert gain["value"] == pytest.approx(gain["k_eff_n_per_mm"] * s, rel=1e-12)
    # a unit slip (δ in µm read as mm): k_c δ̂′ ≈ 190, the gain ≈ 0.995, above the refusal
    slipped = loop_gain(ForceTable(RBFForceModel().fit(fn[:, None], fn / 0.290)), 55.0)
    assert slipped["value"] > 0.99 > LOOP_GAIN_REFUSE
    assert loop_gain(table, None)["value"] is None


def test_loop_gain_of_the_default_cell(cells):
    art = train(cells["default"], FAST)
    gain = art["metrics"]["loop_gain"]
    # k_c = 55 N/mm, dδ/dFn = 1/290 mm/N: 0.16; the fitted curve's steepest stretch on
    # these short runs is up to ~30 % steeper than the true law (measured: 20 %)
    assert gain["k_c_n_per_mm"] == pytest.approx(55.0, rel=0.1)
    assert 0.9 * _gain(55.0, 290.0) < gain["value"] < _gain(1.3 * 55.0, 290.0)
    assert gain["status"] == "ok" and art["metrics"]["warnings"] == []


def test_loop_gain_warns_then_refuses_unless_forced(cells, tmp_path):
    soft = train(cells["soft"], FAST)  # 2.2 / 3.2 ≈ 0.69
    assert 0.5 < soft["metrics"]["loop_gain"]["value"] < 0.9
    assert soft["metrics"]["loop_gain"]["status"] == "warning"
    assert "loop gain" in soft["metrics"]["warnings"][0]
    stages = []
    with pytest.raises(InputError, match="above 0.9") as err:
        train(cells["very-soft"], FAST, progress=lambda s, f: stages.append(s))
    assert err.value.field == "config.force"
    assert "tau replay" not in stages  # refused before the slow stage
    forced = train(cells["very-soft"], {**FAST, "force": True})
    assert forced["metrics"]["loop_gain"]["value"] > 0.9
    assert forced["metrics"]["loop_gain"]["status"] == "forced"
    assert forced["training"]["config"]["force"] is True
    # the CLI: exit 2 naming config.force; --force trains and prints the warning
    runner = CliRunner()
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({k: v for k, v in FAST.items() if k not in ("estimator", "angular")}))
    out = tmp_path / "m.json"
    args = [
        "train",
        *map(str, cells["very-soft"]),
        "--out",
        str(out),
        "--estimator",
        "rbf",
        "--no-angular",
        "--config",
        str(cfg),
    ]
    r = runner.invoke(app, args)
    assert r.exit_code == 2 and "config.force" in r.stderr and not out.exists()
    r = runner.invoke(app, [*args, "--force", "--beyond-range", "extrapolate"])
    assert r.exit_code == 0, r.stderr
    assert "warning: loop gain" in r.stderr
    assert json.loads(out.read_text())["beyond_range"] == "extrapolate"


def test_inspect_plot_shows_the_rule(cells, tmp_path):
    art = train(cells["default"], FAST)
    path = tmp_path / "m.json"
    path.write_text(json.dumps(art))
    png = tmp_path / "fit.png"
    r = CliRunner().invoke(app, ["inspect", str(path), "--plot", str(png)])
    assert r.exit_code == 0, r.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "loop gain" in r.stdout and "hold" in r.stdout


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    kind=st.sampled_from(sorted(SMALL)),
    seed=st.integers(0, 10_000),
    lo=st.floats(0.2, 10.0),
    span=st.floats(3.0, 25.0),
    stiffness=st.floats(100.0, 800.0),
    quadratic=st.floats(-4e-5, 5e-5),
    wiggle=st.sampled_from([0.0, 0.002, 0.01]),
    noise=st.floats(0.0, 0.01),
    two=st.booleans(),
)
def test_slope_beyond_the_range_is_bounded_by_the_mean_compliance(
    kind, seed, lo, span, stiffness, quadratic, wiggle, noise, two
):
    """'slope': above Fn_max the correction rises at most at |f(Fn_max)| / Fn_max per N
    (never steeper than the mean compliance from 0), so |value(F)| <= M·F / Fn_max with M
    the largest |value| up to Fn_max — bounded for bounded force, whatever the fit does."""
    hi = min(lo + span, 36.0)
    X, y = _pairs(seed, 60, lo, hi, stiffness, quadratic, wiggle, noise, two)
    table = ForceTable(SMALL[kind]().fit(X, y), beyond_range="slope")
    top = table.model.fn_range_[1]
    inside = np.linspace(0.0, top, 201)
    beyond = np.linspace(top, L - 1e-6, 100)
    # per Ft column (the rule is along Fn; a two-input model's Ft held inside its range,
    # M over the columns up to it: the monotone envelope also runs along Ft)
    ft = 0.3 * top if two else 0.0
    m = max(
        np.abs(table.curve(inside, np.full(inside.size, f))).max()
        for f in np.linspace(0.0, ft, 33 if two else 1)
    )
    # The rule works on the model's values at the table's nodes, and the table interpolates
    # between them: at Fn_max it reads a node below (the model) and one above (the slope),
    # so M is the model's largest |value| at the nodes up to the first one at or above
    # Fn_max (and Ft), not only the table's value there — on the 0.16 N (Fn, Ft) grid the
    # two differ by ~1 % where the fit is steep at the top.
    grid = table.grid
    fn_nodes = grid[: np.searchsorted(grid, top) + 1]
    ft_nodes = grid[: np.searchsorted(grid, ft) + 1] if two else np.zeros(1)
    fn_g, ft_g = np.meshgrid(fn_nodes, ft_nodes, indexing="ij")
    nodes = np.c_[fn_g.ravel(), ft_g.ravel()] if two else fn_nodes[:, None]
    m = max(m, float(np.abs(table.model.predict(nodes)).max()))
    values = np.abs(table.curve(beyond, np.full(beyond.size, ft)))
    assert (values <= m * beyond / top * (1 + 1e-9) + 1e-9).all()
    assert (np.diff(values) >= -1e-12).all()  # never turning back


def test_slope_continues_a_linear_cell_and_follows_wear(models):
    """On a linear cell (δ = Fn / 290 N/mm) the bounded slope is the compliance itself: the
    correction above the range is the cell's deflection, where 'hold' stays at the top."""
    deflection, _ = models
    hi = deflection.fn_range_[1]
    art = build_artifact(deflection, tau_z=1e-5)
    slope = load_policy(art, "dmp-l", limits=Limits.unbounded(), beyond_range="slope")
    held = load_policy(art, "dmp-l", limits=Limits.unbounded())
    for fn in (hi + 2.0, 36.0, 39.5):
        c = _steady(slope, fn, 0.0)
        assert c.flags & Flag.EXTRAPOLATING
        assert -c.dz == pytest.approx(fn / 290.0, rel=0.03)
        assert -c.dz > -_steady(held, fn, 0.0).dz + 0.3 * (fn - hi) / 290.0
