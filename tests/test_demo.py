"""The main job, ``lfd-deburr demo``: a short run through the real service.

The command starts the service in a child process on a loopback port, uploads the
calibration runs over HTTP, trains through the API, machines one workpiece with every
process — DMP-L and DMP-AL asking the service for each cycle's correction over a
WebSocket, SGP and the baselines in-process through the same policy objects — uploads the
parts and runs the batch report through the API. The page shows the tables, the δ(y)/θ(y)
overlays and a chart of the reductions.
"""

import base64
import html
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from service_support import ADMIN_KEY, ThreadServer

LFD = str(Path(sys.executable).with_name("lfd-deburr"))


def test_help_lists_the_commands():
    out = subprocess.run([LFD, "--help"], capture_output=True, text=True, check=True).stdout
    for command in ("demo", "simulate", "report", "calibrate", "train", "inspect", "serve", "keys"):
        assert command in out


def test_short_demo_through_the_service_shows_the_method_works(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run(
        [LFD, "demo", "--workpiece", "ramped-450", "--length", "12", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    doc = json.loads((out / "demo.json").read_text())
    rows = {r["label"]: r for r in doc["rows"]}
    assert list(rows) == ["SGP", "DMP-L", "DMP-AL", "PID", "ADRC", "Switching", "Admittance"]
    assert all(p["cycles"] > 2500 for p in doc["passes"])
    # The product's policies ran over the service: every cycle of the pass was answered by
    # it. The comparison processes ran in-process, and say so.
    where = {p["label"]: p["where"] for p in doc["passes"]}
    assert where == {
        "SGP": "in-process",
        "DMP-L": "service",
        "DMP-AL": "service",
        "PID": "in-process",
        "ADRC": "in-process",
        "Switching": "in-process",
        "Admittance": "in-process",
    }
    for p in doc["passes"]:
        if p["where"] == "service":
            assert p["cycles"] == p["log_cycles"] and p["server_step_us"]["samples"] > 0
        else:
            assert p["server_step_us"] is None
    assert set(doc["machine_s"]) == {"service", "in-process"}
    assert any("in-process" in stage for stage in doc["timings_s"])
    lin = lambda label, stat="mean": abs(rows[label]["ours"]["linear"][stat])  # noqa: E731
    ang = lambda label: abs(rows[label]["ours"]["angular"]["mean"])  # noqa: E731
    # The method's claims (docs/design.md §8), measured by the service's batch report.
    assert lin("DMP-L") <= 0.2 * lin("SGP")
    assert ang("DMP-AL") <= 0.4 * ang("DMP-L")
    for baseline in ("PID", "ADRC", "Switching", "Admittance"):
        assert lin("DMP-L", "rms") < lin(baseline, "rms"), baseline
    # The reduction columns say the same, and the thesis's figures sit beside ours.
    assert rows["DMP-L"]["vs_sgp"]["linear_mean_pct"] >= 80
    assert rows["SGP"]["thesis"]["linear"]["mean"] == 0.0256  # Table 7.3
    page = (out / "index.html").read_text()
    assert "ramped-450" in page and "[0.0256]" in page and "reports/ramped-450.html" in page
    # Each table row says where its process ran; the notes say why the baselines are local.
    for label, ran in where.items():
        row = re.search(rf"<tr><td class='l'>{label}</td><td class='[^']*'>([^<]*)</td>", page)
        assert row and row.group(1) == ran, label
    assert "ran in-process (marked so in the tables)" in page
    # The figures beside the tables: the overlay of SGP, DMP-L and DMP-AL, the reductions.
    images = dict(
        re.findall(
            r"<img id='([^']+)' alt='[^']*' "
            r"src='data:image/png;base64,([^']+)'>",
            page,
        )
    )
    assert set(images) == {"reductions", "overlay-ramped-450"}
    for data in images.values():
        assert base64.b64decode(data).startswith(b"\x89PNG\r\n\x1a\n")
    assert "alt='ramped-450: delta and theta of SGP, DMP-L, DMP-AL'" in page
    # The force-holding baselines' setpoint: the calibration's cutting stiffness × the part's
    # nominal depth, stated on the page and the console, and what the passes ran with.
    k_c = doc["model"]["metrics"]["loop_gain"]["k_c_n_per_mm"]
    assert doc["baseline_setpoints_n"] == {"ramped-450": pytest.approx(k_c * 0.45)}
    for p in doc["passes"]:
        held = p["process"] in ("pid", "adrc", "admittance")
        assert p["params"] == (
            {"force_ref": doc["baseline_setpoints_n"]["ramped-450"]} if held else {}
        )
    rule = doc["baseline_setpoint_rule"]
    assert "F_ref = k_c · h0" in rule and f"{k_c:.1f} N/mm" in rule
    assert html.escape(rule) in page and rule.split(":")[0] in " ".join(proc.stdout.split())
    report = (out / "reports" / "ramped-450.html").read_text()
    assert "<table" in report and "data:image/png;base64," in report
    assert (out / "reports" / "ramped-450.csv").read_text().startswith("group,statistic")


def test_bad_arguments_exit_2():
    for args in (["--seed", "abc"], ["--process", "dmp-xl"], ["--length", "-1"]):
        proc = subprocess.run([LFD, "demo", *args], capture_output=True, text=True)
        assert proc.returncode == 2, args
        assert "Traceback" not in proc.stderr


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = ThreadServer(tmp_path_factory.mktemp("demo-equal"), job_warm_up=False).start()
    yield srv
    srv.stop()


def test_the_baselines_setpoint_is_the_calibrations_k_c_times_the_nominal_depth():
    """The demo's one rule for PID, ADRC and admittance: F_ref = k_c · h0, k_c from the
    model's training (its calibration runs), h0 the workpiece's nominal depth."""
    from lfd_deburr.sim.experiment import baseline_params, baseline_setpoints, setpoint_note
    from service.demo import DemoError, model_k_c

    names = ["straight-450", "sinusoidal-400", "straight-300"]
    for k_c in (50.0, 61.0):
        model = {"metrics": {"loop_gain": {"k_c_n_per_mm": k_c}}}
        got = baseline_setpoints(model_k_c(model), names)
        assert got == pytest.approx(
            {"straight-450": k_c * 0.45, "sinusoidal-400": k_c * 0.40, "straight-300": k_c * 0.30}
        )
        note = setpoint_note(k_c, got, 20.0)
        assert f"k_c = {k_c:.1f} N/mm" in note
        assert f"straight-300 (h0 = 300 µm): {k_c * 0.3:.2f} N" in note
        assert baseline_params("pid", got["straight-300"]) == {"force_ref": got["straight-300"]}
    # switching's limit is a damage limit, the DMP policies and SGP take no force
    assert baseline_params("switching", 15.0) == baseline_params("dmp-l", 15.0) == {}
    with pytest.raises(DemoError, match="no cutting stiffness"):
        model_k_c({"metrics": {"loop_gain": {"k_c_n_per_mm": None}}})


@pytest.mark.parametrize(
    "process, params",
    [
        ("none", {}),
        ("pid", {}),
        ("pid", {"force_ref": 18.5}),
        ("adrc", {"force_ref": 18.5}),
        ("switching", {}),
        ("admittance", {"force_ref": 18.5}),
    ],
)
def test_in_process_baselines_leave_the_same_part_as_the_service(server, tmp_path, process, params):
    """What the page says of the in-process baselines: the same policy and settings as a
    service session of that name (the demo's setpoint included), so the same part to the
    last bit, only sooner."""
    from lfd_deburr.sim import SimConfig
    from service.demo import _machine

    runs = {
        over: _machine(
            server.base,
            ADMIN_KEY,
            None,
            "ramped-450",
            process,
            3,
            3.0,
            SimConfig(),
            tmp_path / str(over),
            over_service=over,
            params=params,
        )
        for over in (True, False)
    }
    remote, local = runs[True], runs[False]
    assert (remote["where"], local["where"]) == ("service", "in-process")
    assert remote["cycles"] == remote["log_cycles"] == local["cycles"] > 1000
    assert local["local_metrics"] == remote["local_metrics"]
    assert local["mean_fn"] == remote["mean_fn"] and local["flags"] == remote["flags"]
    assert local["params"] == remote["params"] == params


def test_demo_port_and_data_dir(tmp_path):
    # --port: the demo's service listens there; --data-dir: its data stay after the run.
    from service_support import free_port

    port = free_port()
    data_dir = tmp_path / "service-data"
    proc = subprocess.run(
        [
            LFD,
            "demo",
            "--workpiece",
            "ramped-450",
            "--process",
            "none",
            "--length",
            "4",
            "--out",
            str(tmp_path / "demo"),
            "--port",
            str(port),
            "--data-dir",
            str(data_dir),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert f"service on http://127.0.0.1:{port} " in proc.stdout
    import sqlite3

    with sqlite3.connect(data_dir / "lfd.sqlite3") as db:
        assert db.execute("SELECT count(*) FROM models WHERE status = 'ready'").fetchone() == (1,)
        assert db.execute("SELECT count(*) FROM reports").fetchone() == (1,)
    for bad in (["--port", "0"], ["--port", "70000"]):
        proc = subprocess.run([LFD, "demo", *bad], capture_output=True, text=True)
        assert proc.returncode == 2 and "Traceback" not in proc.stderr, bad


def test_a_service_that_does_not_start_in_time_is_one_line(tmp_path):
    # the start timeout is a setting (--start-timeout, LFD_DEMO_START_TIMEOUT): 10 ms is
    # shorter than any service's start, and the demo says so in one line, no traceback
    out = tmp_path / "demo"
    cmd = [LFD, "demo", "--workpiece", "ramped-450", "--length", "4", "--out", str(out)]
    env = {**os.environ, "LFD_DEMO_START_TIMEOUT": "0.01"}
    for args, environ in (([*cmd, "--start-timeout", "0.01"], None), (cmd, env)):
        proc = subprocess.run(args, capture_output=True, text=True, timeout=300, env=environ)
        assert proc.returncode == 1, proc.stdout[-2000:] + proc.stderr[-2000:]
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
        assert lines[0].startswith("error: the demo's service did not answer within 0.01 s")
        assert "--start-timeout" in lines[0]
    help_text = subprocess.run([LFD, "demo", "--help"], capture_output=True, text=True).stdout
    assert "LFD_DEMO_START_TIMEOUT" in help_text and "LFD_DEMO_JOB_TIMEOUT" in help_text
