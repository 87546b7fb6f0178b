"""A calibration profile drives the simulated cell (one set of numbers end to end)."""

import subprocess
import sys
from pathlib import Path

import numpy as np

from calibration.profile import default_profile, save_profile
from calibration.sim import sim_config_from_profile
from lfd_deburr.sim import SimConfig, run_pass, straight

LFD = str(Path(sys.executable).with_name("lfd-deburr"))


def cell_profile():
    return default_profile().updated(
        tool_offset={"dx": 4.0, "dz": 120.0}, scanner={"line_spacing": 0.5}
    )


def test_profile_sets_the_cell_geometry():
    base = SimConfig(stiffness=250.0)
    cfg = sim_config_from_profile(cell_profile(), base)
    assert (cfg.tool_offset_x, cfg.tool_offset_z, cfg.scan_line_spacing) == (4.0, 120.0, 0.5)
    assert cfg.stiffness == 250.0  # everything else kept


def truth_model(cfg):
    """Deflection/deviation models fitted on a short ramp run's true tool deflection."""
    from lfd_deburr.control import CompensationModel, build_artifact
    from lfd_deburr.force_models import RBFForceModel
    from lfd_deburr.sim import ramped

    log = run_pass(ramped(0.6, length=15.0), None, cfg, seed=1, scan=False).log
    on = log.fn > 1.0
    X = log.fn[on, None]
    return CompensationModel.load(
        build_artifact(
            RBFForceModel().fit(X, log.deflection[on]),
            0.02,
            RBFForceModel().fit(X, log.deviation[on]),
            0.02,
        )
    )


def test_offset_from_the_profile_matters_in_the_loop():
    # A 120 mm lever: DMP-AL's tilt moves the tool tip unless the session knows the offset.
    # With the profile's offset the surface comes out flat; with a wrong (zero) offset the
    # tilt lifts the tip and the error is visible.
    cfg = sim_config_from_profile(cell_profile(), SimConfig())
    model = truth_model(cfg)
    profile = cell_profile()

    def mean_error(offset):
        policy = model.policy("dmp-al", cfg.dt, tool_offset=offset)
        res = run_pass(straight(0.45, length=10.0), policy, cfg, seed=0)
        return float(res.scan.points[res.scan.points[:, 1] > 2.0, 2].mean())

    right = mean_error((profile.d_x, profile.d_z))
    wrong = mean_error((0.0, 0.0))
    assert abs(right) < 0.01
    assert abs(wrong) > 3 * abs(right) and abs(wrong) > 0.01


def test_simulate_cli_takes_a_profile(tmp_path):
    profile = save_profile(cell_profile(), tmp_path / "cell.toml")
    out = tmp_path / "run"
    proc = subprocess.run(
        [
            LFD,
            "simulate",
            "--profile",
            "straight",
            "--length",
            "5",
            "--calibration",
            str(profile),
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    import json

    manifest = json.loads((out / "manifest.json").read_text())
    sim = manifest["simulator"]
    params = sim.get("config", sim)
    assert params["tool_offset_z"] == 120.0 and params["scan_line_spacing"] == 0.5
    bad = subprocess.run(
        [
            LFD,
            "simulate",
            "--calibration",
            str(tmp_path / "nope.toml"),
            "--out",
            str(tmp_path / "x"),
        ],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert not np.any([p.name == "x" for p in tmp_path.iterdir()])
