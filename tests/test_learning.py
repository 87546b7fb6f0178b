"""Learning across passes in the library (docs/design.md §10): δ = e − dz recovered from a
pass, the derived dataset's provenance, the feedforward update and its limits, the pass
log, and the learning cell."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lfd_deburr.control import Limits, Measurement, NullPolicy
from lfd_deburr.datasets import read_dataset
from lfd_deburr.errors import InputError
from lfd_deburr.learning import (
    Feedforward,
    IteratePolicy,
    SessionLog,
    pass_weights,
    update_feedforward,
    write_pass_dataset,
)
from lfd_deburr.learning.passlog import read_pass_log
from lfd_deburr.sim import SimConfig, learning_cell
from lfd_deburr.sim.plant import DeflectionLaw, Plant
from lfd_deburr.sim.profiles import make_profile
from lfd_deburr.training.alignment import align_dataset

BIN = 0.5


def _synthetic_pass(tmp_path, answered=True):
    """A pass over y ∈ [0, 10] mm: per 0.5 mm bin a correction in force (dz, dv) and a
    deflection (δ, θ); the scan is exactly the surface they leave, z = dz + δ tilted by
    dv + θ, no noise. Returns (folder, δ per bin, θ per bin)."""
    rng = np.random.default_rng(4)
    n_bins = 20
    dz_bin = rng.uniform(-0.12, -0.05, n_bins)
    dv_bin = rng.uniform(-0.3, -0.1, n_bins)
    delta_bin = rng.uniform(0.04, 0.09, n_bins)
    theta_bin = rng.uniform(0.1, 0.3, n_bins)
    # the force log: 50 cycles per bin, none on a bin edge
    y = (np.arange(n_bins * 50) + 0.5) * (BIN / 50)
    k = np.floor(y / BIN).astype(int)
    in_force_dz, in_force_dv = dz_bin[k], dv_bin[k]
    log = {
        "t": np.arange(y.size) * 0.004,
        "y": y,
        "fn": 20.0 + delta_bin[k] * 100,
        "ft": np.full(y.size, 7.0),
    }
    if answered:
        # a pass log holds each row's answer, in force one row later
        for c, v in (("dz", in_force_dz), ("dv", in_force_dv), ("dx", np.zeros(y.size))):
            log[c] = np.append(v[1:], v[-1])
    else:
        log.update(dz=in_force_dz, dv=in_force_dv, dx=np.zeros(y.size))
    # the scan: lines every 0.1 mm (inside bins), 41 points across 8 mm
    line_y = (np.arange(n_bins * 5) + 0.5) * (BIN / 5)
    kl = np.floor(line_y / BIN).astype(int)
    x = np.linspace(-4, 4, 41)
    X, Y = np.meshgrid(x, line_y)
    slope = np.tan(np.radians(dv_bin[kl] + theta_bin[kl]))[:, None]
    Z = (dz_bin[kl] + delta_bin[kl])[:, None] + slope * X
    scan = tmp_path / "scan.csv"
    np.savetxt(
        scan,
        np.column_stack([X.ravel(), Y.ravel(), Z.ravel()]),
        delimiter=",",
        header="x,y,z",
        comments="",
        fmt="%.12f",
    )
    provenance = {"session_id": "ss_test", "model_id": "md_test", "scan_sha256": "ab" * 32}
    folder = write_pass_dataset(
        tmp_path / "pass", log, scan, "synthetic pass", provenance, answered=answered
    )
    return folder, delta_bin, theta_bin, provenance


@pytest.mark.parametrize("answered", [True, False])
def test_delta_is_e_minus_dz_exactly(tmp_path, answered):
    folder, delta_bin, theta_bin, _ = _synthetic_pass(tmp_path, answered)
    with read_dataset(folder) as ds:
        run = align_dataset(ds, bin_width=BIN, trim_mm=1.0)
    kept = np.rint(run.y / BIN - 0.5).astype(int)
    assert kept.size >= 14
    np.testing.assert_allclose(run.delta, delta_bin[kept], atol=1e-9)
    np.testing.assert_allclose(run.theta, theta_bin[kept], atol=1e-7)


def test_derived_dataset_records_its_provenance(tmp_path):
    folder, _, _, provenance = _synthetic_pass(tmp_path)
    with read_dataset(folder) as ds:
        assert ds.kind == "deflection"
        assert ds.manifest.meta["derived_from"] == provenance
        assert ds.summary()["derived_from"] == provenance
        assert ds.summary()["force_columns"][:7] == ["t", "y", "fn", "ft", "dz", "dv", "dx"]


def test_pass_log_without_y_cannot_be_a_dataset(tmp_path):
    with pytest.raises(InputError) as err:
        write_pass_dataset(tmp_path / "p", {"t": [0.0], "fn": [1.0]}, tmp_path / "s.csv", "p", {})
    assert err.value.field == "y"


@settings(max_examples=60, deadline=None)
@given(
    u=st.lists(st.floats(-1.0, 1.0), min_size=2, max_size=40),
    steps=st.lists(
        st.tuples(st.floats(0.0, 45.0), st.floats(-5.0, 50.0)), min_size=1, max_size=120
    ),
    max_dz=st.floats(0.01, 0.5),
    max_rate=st.floats(0.1, 5.0),
)
def test_feedforward_stays_inside_the_limits_and_rate(u, steps, max_dz, max_rate):
    dt = 0.004
    limits = Limits(max_dz=max_dz, max_rate=max_rate)
    ff = Feedforward(0.0, 1.0, np.asarray(u))
    policy = IteratePolicy(NullPolicy(dt, limits), ff)
    previous = 0.0
    for i, (fn, y) in enumerate(steps):
        c = policy.step_at(Measurement((i + 1) * dt, fn, 0.0), y)
        assert abs(c.dz) <= max_dz + 1e-12
        assert abs(c.dz - previous) <= max_rate * dt + 1e-12
        previous = c.dz
    # inside the limits the answer is the law's (none here) plus u(y), exactly
    wide = IteratePolicy(NullPolicy(dt, Limits(max_dz=1.0, max_rate=100.0)), ff)
    for i in range(4):
        c = wide.step_at(Measurement((i + 1) * dt, 1.0, 0.0), 0.0)
    assert c.dz == u[0]


def test_update_contracts_the_error_by_one_minus_gain():
    y = np.linspace(0.25, 39.75, 80)
    e0 = 0.02 * np.sin(2 * np.pi * y / 40)  # what the plant leaves with u = 0
    ff = None
    errors = []
    for _ in range(4):
        u = 0.0 if ff is None else ff.value(y)
        e = e0 + 1.0 * u  # a position offset added to dz: g = 1
        errors.append(np.sqrt(np.mean(e * e)))
        ff = update_feedforward(ff, y, e, gain=0.5, smooth_mm=0.1)
    ratios = np.array(errors[1:]) / np.array(errors[:-1])
    np.testing.assert_allclose(ratios, 0.5, rtol=1e-6)
    assert ff.version == 4 and len(ff.history) == 4


def test_feedforward_round_trip_and_refusals():
    ff = update_feedforward(None, [0.0, 1.0, 2.0], [0.01, 0.02, -0.01], source={"pass": 1})
    back = Feedforward.from_dict(ff.to_dict())
    np.testing.assert_allclose(back.u, ff.u, atol=1e-9)
    assert back.version == 1 and back.history[0]["pass"] == 1
    u_at = back.evaluator()
    for y in (-1.0, 0.0, 0.3, 1.7, 5.0):
        assert u_at(y) == pytest.approx(float(back.value(y)), abs=1e-12)
    bad = ff.to_dict() | {"u": [0.0, math.inf]}
    with pytest.raises(InputError) as err:
        Feedforward.from_dict(bad)
    assert err.value.field == "u"
    with pytest.raises(InputError) as err:
        update_feedforward(None, [0.0, 1.0], [0.0, 0.0], gain=1.5)
    assert err.value.field == "gain"


def test_pass_weights_newest_highest():
    assert pass_weights(2, 3) == [1, 1, 2, 3, 4]
    w = pass_weights(1, 2, forgetting=0.5)
    assert w == [1, 2, 4]
    with pytest.raises(InputError):
        pass_weights(1, 1, forgetting=0.0)


def test_session_log_is_bounded_and_reads_back(tmp_path):
    log = SessionLog(3)
    for i in range(5):
        log.write(i, 0.004 * i, 0.5 * i, 20.0, 7.0, -0.05, -0.1, 0.0, 4, 1500)
    assert log.n == 3 and log.dropped == 2
    path = tmp_path / "pass.csv"
    path.write_bytes(log.csv())
    back = read_pass_log(path)
    np.testing.assert_array_equal(back["counter"], [0, 1, 2])
    np.testing.assert_allclose(back["y"], [0.0, 0.5, 1.0])
    np.testing.assert_allclose(back["answer_us"], [1.5, 1.5, 1.5])
    no_y = SessionLog(2)
    no_y.write(1, 0.004, math.nan, 20.0, 7.0, 0.0, 0.0, 0.0, 0, 1000)
    assert no_y.csv().splitlines()[0] == b"counter,t,fn,ft,dz,dv,dx,flags,answer_us"


def test_learning_cell_is_not_the_default_and_varies_along_y():
    assert not SimConfig().pose_dependent
    cell = learning_cell()
    assert cell.pose_dependent and cell.for_pass(2).k_c == pytest.approx(55.0 * 1.03**2)
    y = np.linspace(0.0, 40.0, 401)
    robot_only = learning_cell(fixture_stiffness=0.0).stiffness_at(y)
    assert robot_only.max() == pytest.approx(290 * 1.15, rel=1e-3)
    assert robot_only.min() == pytest.approx(290 * 0.85, rel=1e-3)
    # the plant deflects by the law at the tool's y; the default cell's law everywhere
    plant = Plant(cell, make_profile("straight", depth=0.45, length=40.0))
    for yy in (5.0, 20.0, 35.0):
        st_ = plant.cycle(0.0, 0.45, 0.0, 0.0, 0.0, y=yy)
        assert st_.deflection == pytest.approx(DeflectionLaw.at(cell, yy).deflection(st_.fn))
    assert Plant(SimConfig(), plant.profile).law_at(20.0) == DeflectionLaw()


def test_cli_refine_names_parent_and_pass(tmp_path):
    import hashlib
    import json

    from typer.testing import CliRunner

    from lfd_app.cli import app

    samples = Path(__file__).resolve().parents[1] / "data" / "samples"
    runner = CliRunner()
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"tau_count": 4}))
    parent = tmp_path / "parent.json"
    ramp = samples / "ramp-450"
    r = runner.invoke(
        app, ["train", str(ramp), "-o", str(parent), "--estimator", "rbf", "--config", str(cfg)]
    )
    assert r.exit_code == 0, r.stderr
    folder, _, _, _ = _synthetic_pass(tmp_path)
    child = tmp_path / "child.json"
    args = ["train", str(ramp), "--refine", str(parent), "--pass", str(folder), "-o", str(child)]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.stderr
    doc = json.loads(child.read_text())
    lineage = doc["training"]["refined_from"]
    assert lineage["parent"] == hashlib.sha256(parent.read_bytes()).hexdigest()
    with read_dataset(folder) as ds:
        assert lineage["passes"] == [ds.sha256]
    assert doc["training"]["weights"] == [1, 2]
    assert doc["training"]["config"]["tau_count"] == 4  # the parent's settings
    assert len(doc["training"]["datasets"]) == 2
    # a dataset the parent was not trained on is refused by name
    r = runner.invoke(
        app,
        [
            "train",
            str(samples / "straight-450"),
            "--refine",
            str(parent),
            "--pass",
            str(folder),
            "-o",
            str(tmp_path / "x.json"),
        ],
    )
    assert r.exit_code == 2 and "straight-450" in r.stderr


def test_tilt_feedforward_learns_the_angle_and_round_trips():
    """u_v ← Q[u_v − L·θ_e] beside u: a constant angle error is halved per pass for L = 0.5
    (the angle in force is the sum, as for depth), the artifact keeps it, a feedforward
    written without it reads as u_v = 0, and a bad u_v is refused naming ``v``."""
    y = np.arange(0.25, 40.0, 0.5)
    ff = None
    theta = np.full(y.size, 0.08)
    for _ in range(4):
        ff = update_feedforward(ff, y, np.zeros(y.size), tilt=theta)
        theta = 0.08 + ff.tilt(y)  # the next pass's angle: the plant's plus u_v
    assert np.abs(theta).max() == pytest.approx(0.08 * 0.5**4, rel=1e-6)
    back = Feedforward.from_dict(ff.to_dict())
    assert np.allclose(back.v, ff.v) and back.version == 4
    plain = ff.to_dict()
    del plain["v"]
    assert Feedforward.from_dict(plain).v is None
    assert (Feedforward.from_dict(plain).tilt(y) == 0.0).all()
    for bad in ([0.0] * 3, [float("nan")] * y.size, [5.0] * y.size, "x"):
        with pytest.raises(InputError) as info:
            Feedforward.from_dict({**ff.to_dict(), "v": bad})
        assert info.value.field == "v"
    # the update carries u_v over when a pass gives no angle
    assert np.allclose(update_feedforward(ff, y, np.zeros(y.size)).v, ff.v)


def test_iterate_adds_the_tilt_for_dmp_al_only_and_through_the_clamp():
    """DMP-AL's dv gets u_v(y) (DMP-L's does not), and the one clamp bounds the sum."""
    from lfd_deburr.control import build_artifact, load_policy
    from lfd_deburr.force_models import RBFForceModel

    rng = np.random.default_rng(3)
    fn = rng.uniform(2.0, 30.0, 200)[:, None]
    art = build_artifact(
        RBFForceModel().fit(fn, fn[:, 0] / 290.0),
        tau_z=1e-5,
        deviation=RBFForceModel().fit(fn, 0.004 * fn[:, 0]),
        tau_v=1e-5,
    )
    ff = Feedforward(0.0, 0.5, np.full(21, -0.02), version=1, v=np.full(21, -0.05))
    limits = Limits(max_dv=0.1, max_dv_rate=50.0, max_dz=1.0, max_rate=100.0)
    for f, cap in ((5.0, False), (20.0, True)):  # dv + u_v inside, then beyond max_dv
        base = load_policy(art, "dmp-al", limits=limits)
        wrapped = IteratePolicy(load_policy(art, "dmp-al", limits=limits), ff)
        assert wrapped.tilt
        for k in (1, 2):
            m = Measurement(0.004 * k, f, 0.0)
            plain, c = base.step(m), wrapped.step_at(m, 3.0)
        assert c.dz == pytest.approx(plain.dz - 0.02)
        assert c.dv == pytest.approx(max(plain.dv - 0.05, -0.1) if cap else plain.dv - 0.05)
        assert (plain.dv - 0.05 < -0.1) == cap
    dmp_l = IteratePolicy(load_policy(art, "dmp-l", limits=limits), ff)
    assert not dmp_l.tilt
    assert dmp_l.step_at(Measurement(0.004, 5.0, 0.0), 3.0).dv == 0.0
