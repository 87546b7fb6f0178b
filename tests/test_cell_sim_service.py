"""``lfd-deburr cell-sim --service URL``: the simulated learning cell's passes through a real
server's documented API (docs/design.md §10): a model trained on simulated calibration runs,
each pass an ``iterate`` session whose steps send y and whose scan is posted after it."""

from __future__ import annotations

import csv
import io
import json
import re
import subprocess
import sys

import httpx
import pytest
from service_support import ADMIN_KEY, ROOT, auth, make_key, serve_for_module
from typer.testing import CliRunner

from lfd_app.cli import app

#: a short part at 2 mm/s (≈ 1,000 cycles a pass): the recipe's flow, not its figures
ARGS = ["--passes", "2", "--length", "6", "--param", "feed=2.0"]
LINE = re.compile(
    r"^pass (\d)/2 \(k_c \+([\d.]+) %\): RMS ([\d.]+) mm, floor ([\d.]+) mm, RMS/floor "
    r"([\d.]+), angle [+-][\d.]+ deg, beyond range (\d+)% \[(ss_\w+), u\(y\) v(\d) -> v(\d)\]$"
)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    yield from serve_for_module("sqlite", tmp_path_factory, "cellsim")


def test_passes_run_as_iterate_sessions_through_the_api(server, tmp_path):
    key = make_key(server.base, "engineer", server.data_dir, None)  # as the recipe says
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "lfd_app", "cell-sim", "--service", server.base, *ARGS]
        + ["--out", str(out), "--seed", "1"],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
        env={"PATH": "/usr/bin:/bin", "LFD_KEY": key},  # the key from the environment
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    lines = [LINE.match(s) for s in proc.stdout.splitlines()]
    assert len(lines) == 2 and all(lines), proc.stdout
    doc = json.loads((out / "passes.json").read_text())
    rows = doc["passes"]
    assert [r["pass"] for r in rows] == [1, 2]
    assert doc["cell"]["wear_per_pass"] == 0.03 and doc["cell"]["stiffness_variation"] == 0.15
    for m, r in zip(lines, rows):
        # what is printed is what passes.json keeps, and the versions chain pass to pass
        assert m.group(7) == r["session_id"]
        assert float(m.group(3)) == pytest.approx(r["linear_rms"], abs=5e-5)
        assert float(m.group(4)) == pytest.approx(r["floor_rms"], abs=5e-5)
        assert float(m.group(5)) == pytest.approx(r["linear_rms"] / r["floor_rms"], abs=5e-3)
        assert int(m.group(8)) == r["pass"] - 1 and int(m.group(9)) == r["pass"]
        share = r["beyond_range_share"]
        assert int(m.group(6)) == round(100 * share["share"])
        assert (f"warning: pass {r['pass']}: {share['warning']}" in proc.stderr) == (
            share["share"] > 0.1
        )
    assert float(lines[1].group(2)) == pytest.approx(3.0)  # k_c worn 3 % by pass 2
    assert (out / "scan-1.csv").is_file() and (out / "scan-2.csv").is_file()
    model_id = rows[0]["model_id"]
    with httpx.Client(base_url=server.base, headers=auth(ADMIN_KEY), timeout=60) as client:
        model = client.get(f"/v1/models/{model_id}").json()
        assert model["status"] == "ready" and model["name"] == "cell-sim"
        ff = client.get(f"/v1/models/{model_id}/feedforward").json()
        # both scans updated the cell's u(y) and its tilt, one history entry each
        assert ff["version"] == 2 and ff["v"] is not None
        assert [h["session_id"] for h in ff["history"]] == [r["session_id"] for r in rows]
        for r in rows:
            text = client.get(f"/v1/sessions/{r['session_id']}/log").text
            log = list(csv.DictReader(io.StringIO(text)))
            assert log and all(row["y"] != "" for row in log)  # every step sent y
            ds = client.get(f"/v1/datasets/{r['dataset_id']}").json()
            assert ds["kind"] == "deflection"


runner = CliRunner()


@pytest.mark.parametrize(
    "args, field",
    [
        (["--passes", "3"], "--passes"),  # a --service option without --service
        (["--service", "http://127.0.0.1:9", "--key", "k", "--bridge", "1.2.3.4:5"], "--bridge"),
        (["--service", "http://127.0.0.1:9"], "--key"),
        (["--service", "127.0.0.1:9", "--key", "k"], "--service"),
        (
            ["--service", "http://127.0.0.1:9", "--key", "k", "--param", "wear_per_pass=1"],
            "--param:wear_per_pass",
        ),
        (["--service", "http://127.0.0.1:9", "--key", "k", "--wear", "-1"], "--wear"),
        (["--service", "http://127.0.0.1:9", "--key", "k", "--param", "feed=0"], "feed"),
        (["--service", "http://127.0.0.1:9", "--key", "k", "--cell-name", "a/b"], "--cell-name"),
        (["--service", "http://127.0.0.1:9", "--key", "k", "--out", "TMP/a-file"], "--out"),
    ],
)
def test_bad_arguments_are_refused_by_name(args, field, monkeypatch, tmp_path):
    monkeypatch.delenv("LFD_KEY", raising=False)
    (tmp_path / "a-file").write_text("")
    args = [a.replace("TMP", str(tmp_path)) for a in args]
    result = runner.invoke(app, ["cell-sim", *args])
    assert result.exit_code == 2, result.output
    assert field in result.stderr and "Traceback" not in result.stderr


def test_an_unreachable_service_is_one_line(tmp_path):
    result = runner.invoke(
        app, ["cell-sim", "--service", "http://127.0.0.1:9", "--key", "k", "--length", "2"]
    )
    assert result.exit_code == 1
    assert result.stderr.startswith("error: --service: cannot reach http://127.0.0.1:9")
