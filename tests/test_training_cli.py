"""``lfd-deburr train`` / ``inspect`` on the sample datasets; one-line errors, no partial files."""

from __future__ import annotations

import json
import shutil
import zipfile
from pathlib import Path

import pytest
from typer.testing import CliRunner

from lfd_app.cli import app
from lfd_deburr.control import Measurement, load_policy

SAMPLES = Path(__file__).resolve().parents[1] / "data" / "samples"
runner = CliRunner()


def _run(*args):
    result = runner.invoke(app, [str(a) for a in args])
    return result.exit_code, result.stdout, result.stderr


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cli")
    # the ramp as a zip bundle, the straight run as a folder: both accepted
    bundle = folder / "ramp-450.zip"
    with zipfile.ZipFile(bundle, "w") as zf:
        for p in (SAMPLES / "ramp-450").iterdir():
            zf.write(p, p.name)
    cfg = folder / "cfg.json"
    cfg.write_text(json.dumps({"tau_count": 8}))
    out = folder / "model.json"
    code, stdout, stderr = _run(
        "train", bundle, SAMPLES / "straight-450", "--out", out, "--config", cfg
    )
    assert code == 0, stderr
    assert "deflection" in stdout and "wrote" in stdout and "group-kfold" in stdout
    return out


def test_train_writes_a_loadable_artifact(model_file):
    art = json.loads(model_file.read_text())
    assert art["format"] == "lfd-deburr/model@1"
    assert len(art["metrics"]["tau_replay"]["tau_s"]) == 8
    assert [d["name"] for d in art["training"]["datasets"]] == ["ramp-450", "straight-450"]
    policy = load_policy(model_file, policy="dmp-al", dt=0.004)
    for k in range(500):
        c = policy.step(Measurement(t=0.004 * (k + 1), fn=20.0, ft=7.0))
    assert c.dz == pytest.approx(-20.0 / 290.0, rel=0.1)
    assert not list(model_file.parent.glob(".model.json.*"))  # no temp file left


def test_inspect_prints_and_plots(model_file, tmp_path):
    png = tmp_path / "fit.png"
    code, stdout, stderr = _run("inspect", model_file, "--plot", png)
    assert code == 0, stderr
    assert "τ (s)" in stdout and "ramp-450" in stdout
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    code, stdout, _ = _run("inspect", model_file, "--json")
    assert code == 0
    summary = json.loads(stdout)
    assert "pairs" not in summary["training"] and summary["deflection"]["tau"] > 0


def test_no_angular(tmp_path):
    out = tmp_path / "m.json"
    code, _, stderr = _run(
        "train", SAMPLES / "ramp-450", "--out", out, "--no-angular", "--estimator", "rbf"
    )
    assert code == 0, stderr
    art = json.loads(out.read_text())
    assert art["deviation"] is None and art["metrics"]["cv"]["method"] == "kfold"


def test_calibration_profile_sets_the_force_limit_and_is_recorded(tmp_path):
    from calibration.profile import default_profile, save_profile

    profile = default_profile().updated(cell_name="cell-7", force_limit=45.0)
    path = save_profile(profile, tmp_path / "cell.toml")
    out = tmp_path / "m.json"
    code, _, stderr = _run(
        "train",
        SAMPLES / "ramp-450",
        "--out",
        out,
        "--no-angular",
        "--estimator",
        "rbf",
        "--calibration",
        path,
    )
    assert code == 0, stderr
    art = json.loads(out.read_text())
    assert art["force_limit"] == 45.0
    assert art["training"]["calibration"] == {"hash": profile.content_hash(), "cell_name": "cell-7"}
    # An explicit --force-limit wins over the profile's.
    code, _, stderr = _run(
        "train",
        SAMPLES / "ramp-450",
        "--out",
        out,
        "--no-angular",
        "--estimator",
        "rbf",
        "--calibration",
        path,
        "--force-limit",
        42,
    )
    assert code == 0, stderr
    assert json.loads(out.read_text())["force_limit"] == 42.0
    _one_line_error(
        *_run("train", SAMPLES / "ramp-450", "--out", out, "--calibration", tmp_path / "nope.toml"),
        "nope.toml",
    )


def _one_line_error(code, stdout, stderr, *words):
    assert code == 2
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr
    assert "Traceback" not in stderr + stdout
    for w in words:
        assert w in lines[0]


def test_bad_input_one_line_exit_2_no_file(tmp_path):
    out = tmp_path / "m.json"
    _one_line_error(*_run("train", tmp_path / "missing", "--out", out), "no such dataset")
    broken = tmp_path / "broken"
    shutil.copytree(SAMPLES / "straight-450", broken)
    csv = broken / "forces.csv"
    lines = csv.read_text().splitlines()
    lines[5] = lines[5].replace(lines[5].split(",")[2], "nan", 1)
    csv.write_text("\n".join(lines))
    _one_line_error(
        *_run("train", SAMPLES / "ramp-450", broken, "--out", out), "forces.csv:row 6:fn"
    )
    _one_line_error(
        *_run("train", SAMPLES / "ramp-450", "--out", out, "--estimator", "svm"), "config.estimator"
    )
    _one_line_error(
        *_run(
            "train",
            SAMPLES / "ramp-450",
            "--out",
            tmp_path / "no" / "m.json",
            "--no-angular",
            "--estimator",
            "rbf",
        ),
        "--out",
    )
    assert not out.exists() and not list(tmp_path.glob(".m.json*"))
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    _one_line_error(*_run("inspect", bad), "deflection")
    _one_line_error(*_run("inspect", tmp_path / "nope.json"), "no such file")
