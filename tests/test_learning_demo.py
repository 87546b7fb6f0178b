"""``lfd-deburr demo --passes N``: one part machined N times through the service on the
learning cell, refine after the first pass, iterate after; the page plots error vs pass."""

import json
import subprocess
import sys


def test_passes_demo_through_the_service(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "lfd_app",
            "demo",
            "--passes",
            "3",
            "--length",
            "12",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    doc = json.loads((out / "demo.json").read_text())
    rows = doc["passes"]
    assert [r["pass"] for r in rows] == [1, 2, 3]
    # pass 2 is better than pass 1: by the refine on pass 1 (calibration short of the
    # production force) or, when the safe refine refused that pass, by the parent's u(y)
    assert rows[1]["linear_rms"] < rows[0]["linear_rms"]
    if doc["refine"] == "accepted":
        assert rows[1]["model_id"] != rows[0]["model_id"]
        # pass 3 ran the refined model with the u(y) its pass 2 taught it
        assert rows[2]["feedforward_version"] == 1
    else:
        assert "refine cannot learn from it" in doc["refine"] or "kept back" in doc["refine"]
        assert rows[1]["model_id"] == rows[0]["model_id"]
        assert [r["feedforward_version"] for r in rows] == [0, 1, 2]
    assert rows[2]["model_id"] == rows[1]["model_id"]
    page = (out / "index.html").read_text()
    assert "id='passes'" in page and "data:image/png;base64," in page
    assert "refine after pass 1, then iterate" in page
