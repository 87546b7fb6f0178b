"""The main job, ``lfd-deburr demo``: a short run through the real service (issue 7).

The command starts the service in a child process on a loopback port, uploads the
calibration runs over HTTP, trains through the API, machines one workpiece with every
process — each cycle's correction asked of the service over a WebSocket — uploads the
parts and runs the batch report through the API.
"""

import json
import subprocess
import sys
from pathlib import Path

LFD = str(Path(sys.executable).with_name("lfd-deburr"))


def test_help_lists_the_commands():
    out = subprocess.run([LFD, "--help"], capture_output=True, text=True, check=True).stdout
    for command in ("demo", "simulate", "report", "calibrate", "train", "inspect", "serve",
                    "keys"):
        assert command in out


def test_short_demo_through_the_service_shows_the_method_works(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run([LFD, "demo", "--workpiece", "ramped-450", "--length", "12",
                           "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    doc = json.loads((out / "demo.json").read_text())
    rows = {r["label"]: r for r in doc["rows"]}
    assert list(rows) == ["SGP", "DMP-L", "DMP-AL", "PID", "ADRC", "Switching", "Admittance"]
    # Every cycle went over the WebSocket and was answered by the service.
    assert all(p["cycles"] > 2500 for p in doc["passes"])
    lin = lambda label, stat="mean": abs(rows[label]["ours"]["linear"][stat])  # noqa: E731
    ang = lambda label: abs(rows[label]["ours"]["angular"]["mean"])  # noqa: E731
    # The method's claims (DESIGN §8), measured by the service's batch report.
    assert lin("DMP-L") <= 0.2 * lin("SGP")
    assert ang("DMP-AL") <= 0.4 * ang("DMP-L")
    for baseline in ("PID", "ADRC", "Switching", "Admittance"):
        assert lin("DMP-L", "rms") < lin(baseline, "rms"), baseline
    # The reduction columns say the same, and the thesis's figures sit beside ours.
    assert rows["DMP-L"]["vs_sgp"]["linear_mean_pct"] >= 80
    assert rows["SGP"]["thesis"]["linear"]["mean"] == 0.0256  # Table 7.3
    page = (out / "index.html").read_text()
    assert "ramped-450" in page and "[0.0256]" in page and "reports/ramped-450.html" in page
    report = (out / "reports" / "ramped-450.html").read_text()
    assert "<table" in report and "data:image/png;base64," in report
    assert (out / "reports" / "ramped-450.csv").read_text().startswith("group,statistic")


def test_bad_arguments_exit_2():
    for args in (["--seed", "abc"], ["--process", "dmp-xl"], ["--length", "-1"]):
        proc = subprocess.run([LFD, "demo", *args], capture_output=True, text=True)
        assert proc.returncode == 2, args
        assert "Traceback" not in proc.stderr


def test_demo_port_and_data_dir(tmp_path):
    # --port: the demo's service listens there; --data-dir: its data stay after the run.
    from service_support import free_port

    port = free_port()
    data_dir = tmp_path / "service-data"
    proc = subprocess.run([LFD, "demo", "--workpiece", "ramped-450", "--process", "none",
                           "--length", "4", "--out", str(tmp_path / "demo"), "--port", str(port),
                           "--data-dir", str(data_dir)], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert f"service on http://127.0.0.1:{port} " in proc.stdout
    import sqlite3

    with sqlite3.connect(data_dir / "lfd.sqlite3") as db:
        assert db.execute("SELECT count(*) FROM models WHERE status = 'ready'").fetchone() == (1,)
        assert db.execute("SELECT count(*) FROM reports").fetchone() == (1,)
    for bad in (["--port", "0"], ["--port", "70000"]):
        proc = subprocess.run([LFD, "demo", *bad], capture_output=True, text=True)
        assert proc.returncode == 2 and "Traceback" not in proc.stderr, bad
