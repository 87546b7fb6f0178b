"""The main job: ``lfd-deburr demo`` runs from the installed command and the method works."""

import json
import subprocess
import sys
from pathlib import Path

LFD = str(Path(sys.executable).with_name("lfd-deburr"))


def test_help_lists_the_commands():
    out = subprocess.run([LFD, "--help"], capture_output=True, text=True, check=True).stdout
    for command in ("demo", "simulate", "report", "calibrate"):
        assert command in out


def test_demo_closes_the_loop(tmp_path):
    proc = subprocess.run([LFD, "demo", "--out", str(tmp_path)], capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    figures = json.loads((tmp_path / "demo.json").read_text())
    sgp, dmp_l, dmp_al = figures["none"], figures["dmp-l"], figures["dmp-al"]
    # Thesis Table 7.2 magnitudes for the standard process, and the method's claims.
    assert 0.05 < sgp["linear_mean"] < 0.09
    assert abs(dmp_l["linear_mean"]) < 0.2 * sgp["linear_mean"]
    assert abs(dmp_al["angle_mean"]) < 0.4 * abs(dmp_l["angle_mean"])
    assert dmp_al["mean_fn"] > sgp["mean_fn"]  # compensation cuts deeper: more force


def test_bad_arguments_exit_2():
    proc = subprocess.run([LFD, "demo", "--seed", "abc"], capture_output=True, text=True)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
