"""``--realtime``: SCHED_FIFO, a CPU, locked memory and a 0 µs PM QoS request while the
pass runs, all undone after it (in a child process, so this one keeps its scheduling)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import json, os, sys
from lfd_deburr.cell.bridge import enter_realtime

def state():
    status = dict(l.split(":", 1) for l in open("/proc/self/status") if ":" in l)
    fds = []
    for fd in os.listdir("/proc/self/fd"):
        try:
            fds.append(os.readlink(f"/proc/self/fd/{fd}"))
        except FileNotFoundError:  # the listing's own descriptor, closed by now
            pass
    return {
        "fifo": os.sched_getscheduler(0) == os.SCHED_FIFO,
        "priority": os.sched_getparam(0).sched_priority,
        "cpus": sorted(os.sched_getaffinity(0)),
        "locked_kb": int(status["VmLck"].split()[0]),
        "qos_open": sys.argv[1] in fds,
    }

before = state()
restore, note = enter_realtime(cpu=0, qos_path=sys.argv[1])
during = state()
restore()
print(json.dumps({"before": before, "during": during, "after": state(), "note": note}))
"""


def _run(qos_path: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", CHILD, qos_path],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    return json.loads(out.stdout)


@pytest.mark.skipif(not Path("/dev/cpu_dma_latency").exists(), reason="no PM QoS device")
def test_realtime_applies_everything_and_undoes_it():
    got = _run("/dev/cpu_dma_latency")
    before, during, after = got["before"], got["during"], got["after"]
    if os.geteuid() != 0:  # an ordinary user: each refusal is named for the operator
        assert "SCHED_FIFO not permitted" in got["note"]
        return
    assert got["note"] == ""
    assert during["fifo"] and during["priority"] == 40 and during["cpus"] == [0]
    assert during["locked_kb"] > 1000  # the interpreter's whole resident set
    assert during["qos_open"]
    assert after == before and not after["fifo"] and after["locked_kb"] == 0


def test_a_missing_qos_device_is_a_note_not_a_failure(tmp_path):
    got = _run(str(tmp_path / "no-such-device"))
    assert "no PM QoS request" in got["note"]
    assert got["after"] == got["before"]
