"""Schemathesis against ``/openapi.json`` of a live server: malformed JSON, wrong types,
missing fields, huge numbers, NaN... every endpoint must answer 4xx, never 5xx.

Bounded: a few examples per operation and a time budget (``--max-time``).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from service_support import ADMIN_KEY, ThreadServer

ST = Path(sys.executable).with_name("st")


@pytest.mark.skipif(
    not ST.exists() and shutil.which("st") is None,
    reason="schemathesis is not installed (dev extra)",
)
def test_schemathesis_finds_no_server_error(tmp_path):
    srv = ThreadServer(tmp_path / "data").start()
    try:
        st = str(ST) if ST.exists() else shutil.which("st")
        proc = subprocess.run(
            [
                st,
                "run",
                f"{srv.base}/openapi.json",
                "--checks",
                "not_a_server_error",
                "--max-examples",
                "15",
                "--max-time",
                "30",
                "--request-timeout",
                "10",
                "--generation-deterministic",
                "--header",
                f"Authorization: Bearer {ADMIN_KEY}",
                "--workers",
                "1",
            ],
            capture_output=True,
            text=True,
            timeout=150,
            cwd=tmp_path,
        )
    finally:
        srv.stop()
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-6000:]
    assert "passed" in out and "failed" not in out.split("SUMMARY")[-1].lower(), out[-3000:]
