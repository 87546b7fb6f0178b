"""Shared test settings and fixtures."""

import os
import subprocess

import pytest
from hypothesis import HealthCheck, settings
from service_support import TMPFS_BYTES

# Property tests: enough examples to find edge cases, no per-example deadline (a 2-core CI
# machine under load would make timing flaky), reproducible in CI.
settings.register_profile(
    "default", max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile("ci", parent=settings.get_profile("default"), derandomize=True)
settings.load_profile("ci" if os.environ.get("CI") else "default")

# The job workers' priority is the product's lowest (nice 19 and SCHED_IDLE: a job never
# takes a CPU a session wants). Beside CPU hogs in the same session (one autogroup), that
# priority gets almost no CPU at all, and a test waiting for a fit would wait for the hogs.
# So the suite's servers and workers (in-process, and every `lfd-deburr serve`/`worker` it
# starts) run their jobs at nice 0; test_service_jobs checks the default priority itself.
os.environ.setdefault("LFD_JOB_NICE", "0")
os.environ.setdefault("LFD_JOB_SCHED_IDLE", "0")


@pytest.fixture
def small_disk(tmp_path):
    """A real filesystem of ``TMPFS_BYTES`` (tmpfs; needs root and mount rights)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={TMPFS_BYTES}", "tmpfs", str(mnt)],
        capture_output=True,
        text=True,
    )
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)
