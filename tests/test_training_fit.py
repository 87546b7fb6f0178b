"""Training on simulator data: accuracy against the true deflection, τ by replay, round trip."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from lfd_deburr.control import Limits, Measurement, load_policy
from lfd_deburr.control.artifact import CompensationModel
from lfd_deburr.datasets import read_dataset
from lfd_deburr.errors import InputError
from lfd_deburr.sim import SimConfig, make_profile, run_pass
from lfd_deburr.sim.dataset import write_deflection_dataset
from lfd_deburr.sim.plant import DeflectionLaw
from lfd_deburr.training.alignment import align_dataset
from lfd_deburr.training.fitting import TrainConfig, replay_rmse, train

# Short passes (20 mm): a calibration ramp to 0.6 mm and two straight runs for training,
# a sinusoidal run held out. log_every=5 keeps 50 Hz logs (0.01 mm along y).
RUNS = {
    "ramp": ("ramped", {"depth": 0.60, "start_depth": 0.0, "length": 20.0}, 11),
    "straight-30": ("straight", {"depth": 0.30, "length": 20.0}, 12),
    "straight-45": ("straight", {"depth": 0.45, "length": 20.0}, 13),
    "sinusoidal": ("sinusoidal", {"depth": 0.40, "length": 20.0, "period": 10.0}, 14),
}
TRAIN = ("ramp", "straight-30", "straight-45")
#: The simulator's default deflection law (what the runs were machined with).
LAW = DeflectionLaw.from_config(SimConfig())


@pytest.fixture(scope="session")
def sim_runs(tmp_path_factory):
    """name -> (PassResult, dataset folder)."""
    root = tmp_path_factory.mktemp("sim-datasets")
    out = {}
    for name, (profile, params, seed) in RUNS.items():
        result = run_pass(make_profile(profile, **params), seed=seed)
        out[name] = (result, write_deflection_dataset(result, root / name, name, log_every=5))
    return out


@pytest.fixture(scope="session")
def trained(sim_runs):
    stages = []
    artifact = train(
        [sim_runs[n][1] for n in TRAIN], TrainConfig(), progress=lambda s, f: stages.append((s, f))
    )
    return artifact, stages


@pytest.fixture(scope="session")
def train_runs(sim_runs):
    return [align_dataset(read_dataset(sim_runs[n][1])) for n in TRAIN]


def test_deflection_accurate_on_held_out_run(sim_runs, trained):
    artifact, _ = trained
    model = CompensationModel.load(artifact)
    lo, hi = artifact["training"]["fn_range"]
    assert lo < 5.0 and hi > 25.0  # the ramp covers the range
    log = sim_runs["sinusoidal"][0].log
    inside = (log.fn_true >= lo) & (log.fn_true <= hi) & (log.y >= 0)
    assert inside.sum() > 1000
    fn = log.fn_true[inside]
    err = np.abs(model.deflection_model.predict(fn[:, None]) - log.deflection[inside])
    # The default cell's backlash crosses 0.049 mm within a few newtons of F_b = 16.7 N,
    # a step the smooth model rounds off (measured: up to 0.010 mm just below it, where
    # δ itself is ~0.013 mm). So: within 0.015 mm (~20 % of the largest δ) everywhere, and
    # within 10 % above the step, where δ is large (the training range's top; the held-out
    # run, 10–18.4 N, ends on the step)
    assert err.max() < 0.015, err.max()
    # and over the whole training force range, against the simulator's law
    grid = np.linspace(lo, hi, 200)
    truth = LAW.deflection(grid)
    err = np.abs(model.deflection_model.predict(grid[:, None]) - truth)
    above = grid > LAW.backlash_force + 3.0 * LAW.backlash_width
    assert above.sum() > 50
    assert np.max(err[above] / truth[above]) < 0.10
    assert err.max() < 0.015, err.max()


def test_deviation_tracks_true_deviation(sim_runs, trained):
    artifact, _ = trained
    model = CompensationModel.load(artifact)
    lo, hi = artifact["training"]["fn_range"]
    grid = np.linspace(max(lo, 8.0), hi, 100)
    truth = 0.01 * grid  # c_θ = 0.01 deg/N
    err = np.abs(model.deviation_model.predict(grid[:, None]) - truth)
    assert np.max(err / truth) < 0.20


def test_provenance_and_metrics(sim_runs, trained):
    artifact, stages = trained
    ids = [read_dataset(sim_runs[n][1]) for n in TRAIN]
    refs = artifact["training"]["datasets"]
    assert [r["sha256"] for r in refs] == [d.sha256 for d in ids]
    assert [r["id"] for r in refs] == [d.sha256[:16] for d in ids]
    m = artifact["metrics"]
    assert m["cv"]["method"] == "group-kfold" and m["deflection"]["grouped"]
    assert set(m["deflection"]["cv_rmse_mm"]) == {"rbf", "bayes"}
    assert len(m["tau_replay"]["tau_s"]) == len(m["tau_replay"]["rmse_z_mm"]) == 12
    assert artifact["deflection"]["tau"] == m["tau_replay"]["tau_z"]
    assert artifact["deviation"]["tau"] == m["tau_replay"]["tau_v"]
    assert artifact["training"]["library_version"] == artifact["library_version"]
    assert len(artifact["training"]["pairs"]["fn"]) == artifact["training"]["n_pairs"]
    json.dumps(artifact, allow_nan=False)
    fractions = [f for _, f in stages]
    assert fractions == sorted(fractions) and stages[-1] == ("done", 1.0)
    assert {s for s, _ in stages} >= {
        "read",
        "align",
        "fit deflection",
        "fit deviation",
        "tau replay",
    }


def _with_tau(artifact: dict, tau_z: float, tau_v: float) -> dict:
    a = json.loads(json.dumps(artifact))
    a["deflection"]["tau"] = tau_z
    a["deviation"]["tau"] = tau_v
    return a


def test_selected_tau_beats_ten_times_larger_and_smaller(trained, train_runs):
    artifact, _ = trained
    tz, tv = artifact["deflection"]["tau"], artifact["deviation"]["tau"]
    assert not artifact["metrics"]["tau_replay"]["at_grid_edge_z"]
    best_z, best_v = replay_rmse(artifact, train_runs)
    assert best_z == pytest.approx(artifact["metrics"]["tau_replay"]["rmse_z_at_tau_mm"])
    for factor in (10.0, 0.1):
        rz, rv = replay_rmse(_with_tau(artifact, tz * factor, tv * factor), train_runs)
        assert rz > best_z, (factor, rz, best_z)
        assert rv > best_v, (factor, rv, best_v)


def test_round_trip_file_policy_bit_for_bit(tmp_path, sim_runs, trained):
    artifact, _ = trained
    path = tmp_path / "model.json"
    path.write_text(json.dumps(artifact))
    log = sim_runs["sinusoidal"][0].log
    for name in ("dmp-l", "dmp-al"):
        limits = Limits(max_dz=0.5, max_rate=5.0)
        from_file = load_policy(path, policy=name, dt=0.004, tool_offset=(1.0, 30.0), limits=limits)
        in_memory = CompensationModel(CompensationModel.load(artifact).artifact).policy(
            name, dt=0.004, tool_offset=(1.0, 30.0), limits=limits
        )
        a = [from_file.step(Measurement(t, fn, ft)) for t, fn, ft in zip(log.t, log.fn, log.ft)]
        b = [in_memory.step(Measurement(t, fn, ft)) for t, fn, ft in zip(log.t, log.fn, log.ft)]
        assert a == b  # float equality of every dz, dv, dx and the flags
        assert any(c.dz < -0.03 for c in a)


def test_alignment_trim_rule_and_pairs(sim_runs):
    ds = read_dataset(sim_runs["straight-45"][1])
    run = align_dataset(ds, bin_width=0.5, trim_mm=1.0)
    lo, hi = run.contact_span
    assert np.all(run.y - 0.25 >= lo + 1.0 - 1e-9) and np.all(run.y + 0.25 <= hi - 1.0 + 1e-9)
    assert run.n_pairs >= 30
    np.testing.assert_allclose(run.delta, LAW.deflection(run.fn), atol=0.002)
    wider = align_dataset(ds, bin_width=0.5, trim_mm=3.0)
    assert wider.n_pairs == run.n_pairs - 8  # 2 mm more at each end: 4 bins each
    with pytest.raises(InputError, match="contact"):
        align_dataset(ds, contact_fn=1000.0)


def test_single_dataset_falls_back_to_kfold(sim_runs):
    artifact = train([sim_runs["ramp"][1]], {"estimator": "rbf", "angular": False, "tau_count": 4})
    cv = artifact["metrics"]["cv"]
    assert cv["method"] == "kfold" and "single dataset" in cv["note"]
    assert artifact["deviation"] is None
    assert not artifact["metrics"]["deflection"]["grouped"]


def test_bad_inputs(sim_runs, tmp_path):
    with pytest.raises(InputError) as info:
        train([sim_runs["ramp"][1]], {"estimator": "svm"})
    assert info.value.field == "config.estimator"
    with pytest.raises(InputError) as info:
        train([sim_runs["ramp"][1]], {"tau_min": 1.0, "tau_max": 0.1})
    assert info.value.field.startswith("config")
    with pytest.raises(InputError, match="force limit"):
        train([sim_runs["ramp"][1]], {"force_limit": 20.0, "angular": False})
    with pytest.raises(InputError):
        train([], None)
    scan_only = tmp_path / "scan"
    scan_only.mkdir()
    (scan_only / "s.ply").write_bytes((Path(sim_runs["ramp"][1]) / "scan.ply").read_bytes())
    (scan_only / "manifest.json").write_text(
        json.dumps(
            {
                "format": "lfd-deburr/dataset@1",
                "kind": "scan",
                "name": "s",
                "scan": "s.ply",
                "units": {"length": "mm", "angle": "deg", "force": "N", "time": "s"},
            }
        )
    )
    with pytest.raises(InputError, match="deflection"):
        train([scan_only])


def test_replay_uses_compensator_first_order_law(trained, train_runs):
    """At τ → tiny the state equals f_grind(Fn) each sample: RMSE is then the model's."""
    artifact, _ = trained
    run = train_runs[0]
    rz, _ = replay_rmse(_with_tau(artifact, 1e-6, 1e-6), [run])
    model = CompensationModel.load(artifact).deflection_table
    window = (run.log_y >= run.y[0]) & (run.log_y <= run.y[-1])
    pred = np.array([model.evaluate(f, 0.0) for f in run.log_fn[window]])
    direct = math.sqrt(np.mean((pred - np.interp(run.log_y[window], run.y, run.delta)) ** 2))
    assert rz == pytest.approx(direct, rel=1e-9)
