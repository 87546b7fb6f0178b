"""A whole simulated part machined through the bridge over loopback UDP, at 4 ms.

The fake controller drives the simulated plant at a 4 ms cycle of wall-clock time and the
fake Net F/T sensor streams its force; `lfd-deburr bridge` (a separate process, as on a
cell PC) runs DMP-AL in-process and answers each packet. The scanned part must equal the
in-process run of the same plant, policy and seed (lfd_deburr.sim.run_pass) on every
form-error metric.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from cell_support import (
    LOOPBACK,
    AtLawTimes,
    bridge_command,
    free_udp_port,
    law_times,
    read_log,
    start_bridge,
    stop,
    write_cell,
    write_model,
)

from lfd_deburr.cell.sim import FakeCell
from lfd_deburr.control import Flag, load_policy
from lfd_deburr.sim.config import SimConfig
from lfd_deburr.sim.profiles import make_profile
from lfd_deburr.sim.runner import run_pass
from lfd_deburr.sim.scanner import plane_form_error

SEED = 5
LENGTH = 8.0  # mm: (8 + 1 mm lead-in) / 0.5 mm/s = 18 s, 4501 cycles of 4 ms
METRICS = ("linear_mean", "linear_std", "linear_rms", "angle_mean", "angle_std", "angle_rms")


def _frame(files):
    from lfd_app.cell import _cell_file, _frame

    return _frame(_cell_file(files["cell"]), files["profile"])


@pytest.mark.parametrize("protocol", ["rsi", "egm"])
def test_whole_part_through_the_bridge_equals_the_in_process_run(tmp_path, protocol):
    # a shared test machine can stall a process for a good part of a second: the bridge
    # waits 2 s before it calls the pass over, the fake controller 1 s for an answer
    files = write_cell(tmp_path, controller_timeout_s=2.0)
    model = write_model(tmp_path / "model.json", files["profile"].content_hash())
    config = SimConfig(tool_offset_x=40.0)
    part = make_profile("ramped", length=LENGTH)

    cell = FakeCell(
        protocol,
        (LOOPBACK, free_udp_port()),
        (LOOPBACK, 0),
        frame=_frame(files),
        answer_timeout=1.0,
    )  # lateness is the benchmark's to measure
    log_dir = tmp_path / "log"
    proc = start_bridge(
        bridge_command(protocol, cell.bridge[1], cell.ft_address[1], files, model, log_dir)
    )
    try:
        cell.wait_for_bridge(timeout=60)
        run = cell.run(part, config, seed=SEED)
        out, err = proc.communicate(timeout=30)
    finally:
        stop(proc)
        cell.close()
    assert proc.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    n = len(run.result.log)

    # every packet answered, each answer echoing its IPOC / seqno, nothing unparseable
    assert (run.answers + run.missing, run.garbage) == (n, 0)
    assert run.echo_mismatch <= run.missing <= n // 500  # at most a stall or two (held)
    manifest, rows = read_log(log_dir)
    assert manifest["kind"] == "pass-log" and manifest["meta"]["status"] == "closed"
    assert summary["cycles"] == manifest["meta"]["cycles"] == n
    assert rows[:, 0].astype(np.int64).tolist() == run.counters  # IPOC / seqno as sent
    assert summary["malformed"] == summary["foreign"] == 0
    # the share of the logged cycles beyond the model's force range, with the model's rule,
    # and the session summary's warning on stderr above 10 %
    beyond = summary["beyond_range_share"]
    flags = rows[:, manifest["columns"].index("flags")].astype(np.int64)
    assert beyond == manifest["meta"]["beyond_range_share"] and beyond["rule"] == "hold"
    assert beyond["cycles"] == int(((flags & int(Flag.EXTRAPOLATING)) != 0).sum())
    assert (f"warning: {beyond['warning']}" in err) == (beyond["share"] > 0.1)

    policy = load_policy(str(model), "dmp-al", dt=config.dt, tool_offset=(40.0, 0.0))
    # at the law's times the bridge used (k·dt while the fake controller keeps its cycle;
    # on a loaded machine it may not: cell_support.AtLawTimes)
    reference = run_pass(part, AtLawTimes(policy, law_times(log_dir)), config, seed=SEED)
    # the bridge's corrections are the in-process policy's: the wire's 1e-6 mm / 1e-6 N
    # resolution, fed back through the plant, leaves differences far below 0.1 µm
    # a held cycle (an answer the controller missed, or a sample the bridge judged stale
    # because the fake controller stalled between sending it and its packet) shifts the
    # pass slightly
    held = run.missing + summary["stale"]
    assert held <= n // 500
    tolerance = 1e-4 if held == 0 else 1e-3
    assert np.abs(run.result.log.dz - reference.log.dz).max() < tolerance
    assert np.abs(run.result.log.dv - reference.log.dv).max() < tolerance
    assert np.abs(reference.log.dv).max() > 0.1  # DMP-AL really tilted the tool
    got, want = plane_form_error(run.result.scan), plane_form_error(reference.scan)
    for name in METRICS:
        assert got[name] == pytest.approx(want[name], rel=0.02), name
    # the answer time (the bridge's receive → send, logged in answer_us) is a figure of
    # benchmarks/bench_bridge.py, not of a test: it depends on the machine's load
    assert np.all(rows[:, manifest["columns"].index("answer_us")] > 0)
