"""The bridge under faults, over loopback UDP: relative vs absolute corrections, a stale F/T
sensor, dropped, malformed and foreign packets, a bridge restart mid-pass, a model trained
for another calibration."""

from __future__ import annotations

import json
import os
import signal
import socket
import threading
import time

import numpy as np
import pytest
from cell_support import (
    LOOPBACK,
    bridge_command,
    free_udp_port,
    read_log,
    start_bridge,
    stop,
    write_cell,
    write_model,
)

from lfd_deburr.cell import netft
from lfd_deburr.cell.bridge import Bridge, BridgeConfig
from lfd_deburr.cell.rsi import format_rob, read_rsi_config
from lfd_deburr.cell.sim import FakeCell
from lfd_deburr.control import Flag, load_policy
from lfd_deburr.sim.config import SimConfig
from lfd_deburr.sim.profiles import make_profile
from lfd_deburr.sim.runner import run_pass

DT = 0.004
MAX_STEP = 2.0 * DT  # the default rate limit, 2 mm/s, per 4 ms answer (mm)
CONFIG = SimConfig(tool_offset_x=40.0, lead_in=0.2)


def _frame(files):
    from lfd_app.cell import _cell_file, _frame

    return _frame(_cell_file(files["cell"]), files["profile"])


@pytest.fixture
def cell_files(tmp_path):
    for name in ("abs", "rel"):
        (tmp_path / name).mkdir()
    return {False: write_cell(tmp_path / "abs"), True: write_cell(tmp_path / "rel", True)}


def _policy(model):
    return load_policy(str(model), "dmp-al", dt=DT, tool_offset=(40.0, 0.0))


def _in_thread_bridge(files, model, protocol, relative, log_dir, cell):
    config = BridgeConfig(
        protocol,
        (LOOPBACK, 0),
        cell.ft_address,
        dt=DT,
        relative=relative,
        frame=_frame(files),
        rsi=read_rsi_config(files["rsi_config"]),
        log_dir=log_dir,
        controller_timeout_s=0.3,
    )
    bridge = Bridge(config, _policy(model))
    cell.bridge = bridge.address
    results = {}
    thread = threading.Thread(target=lambda: results.update(bridge.run()), daemon=True)
    thread.start()
    cell.wait_for_bridge()
    return bridge, thread, results


@pytest.mark.parametrize("protocol", ["rsi", "egm"])
def test_relative_and_absolute_corrections_machine_the_same_part(tmp_path, cell_files, protocol):
    model = write_model(tmp_path / "model.json", None)
    part = make_profile("ramped", length=2.0)
    reference = run_pass(part, _policy(model), CONFIG, seed=1)
    wires = {}
    for relative in (False, True):
        files = cell_files[relative]
        cell = FakeCell(
            protocol,
            (LOOPBACK, 0),
            relative=relative,
            frame=_frame(files),
            answer_timeout=0.5,
            realtime=False,
        )
        bridge, thread, _ = _in_thread_bridge(
            files, model, protocol, relative, tmp_path / f"log-{relative}", cell
        )
        run = cell.run(part, CONFIG, seed=1, scan=False)
        thread.join(10)
        bridge.close()
        cell.close()
        assert (run.missing, run.garbage) == (0, 0)
        assert np.abs(run.result.log.dz - reference.log.dz).max() < 1e-4
        assert np.abs(run.result.log.dv - reference.log.dv).max() < 1e-4
        wires[relative] = np.array(run.wire)[:, 1:]
    # absolute: the full correction on the wire; relative: its per-cycle increments, whose
    # running sum is the absolute one, without drift (the increments are computed from
    # what was sent, at the wire's resolution)
    assert np.abs(wires[False]).max() > 0.05
    assert np.abs(wires[True]).max() <= MAX_STEP * 1.5
    assert np.abs(np.cumsum(wires[True], axis=0) - wires[False]).max() < 1e-5


def test_stale_ft_holds_then_ramps_to_zero_at_the_rate_limit(tmp_path, cell_files):
    model = write_model(tmp_path / "model.json", None)
    files = cell_files[False]
    cell = FakeCell("rsi", (LOOPBACK, 0), frame=_frame(files), answer_timeout=0.5)
    pause = range(500, 650)  # 0.6 s without F/T samples (hold after 12 ms, ramp after 0.1 s)

    def on_cycle(k, c):
        c.pause_ft = k + 1 in pause

    bridge, thread, summary = _in_thread_bridge(files, model, "rsi", False, tmp_path / "log", cell)
    run = cell.run(
        make_profile("straight", length=1.5), CONFIG, seed=2, scan=False, on_cycle=on_cycle
    )
    thread.join(10)
    bridge.close()
    cell.close()
    _, rows = read_log(tmp_path / "log")
    dz, flags = rows[:, 4], rows[:, 7].astype(int)
    stale = (flags & int(Flag.STALE)) != 0
    assert summary["stale"] == stale.sum() > 100 and summary["ramped"] > 50
    first = int(np.argmax(stale))
    assert 500 <= first <= 520  # after ft_hold_s = 12 ms of silence (3 cycles + jitter)
    assert abs(dz[first - 1]) > 0.05  # compensating when the sensor went quiet
    assert dz[first] == pytest.approx(dz[first - 1])  # held, not jumped
    ramp = np.abs(np.diff(dz[first : pause.stop - 5]))
    assert ramp.max() <= MAX_STEP + 1e-6  # back toward zero no faster than the rate limit
    assert dz[pause.stop - 5] == 0.0  # and reached it
    assert not stale[-50:].any()  # samples again: the policy runs again
    assert (run.garbage, run.missing) == (0, 0)


def test_dropped_malformed_and_foreign_packets(tmp_path, cell_files):
    model = write_model(tmp_path / "model.json", None)
    files = cell_files[False]
    cell = FakeCell("rsi", (LOOPBACK, 0), frame=_frame(files), answer_timeout=0.05, realtime=False)
    cell.drop_every = 40
    intruder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    intruder.bind((LOOPBACK, 0))
    intruder.settimeout(0.0)
    junk = [
        b"<Rob><IPOC>1",
        b"\x00" * 50,
        b"<!DOCTYPE x []><Rob><IPOC>1</IPOC></Rob>",
        b"<Sen Type='x'><IPOC>5</IPOC></Sen>",
    ]
    bridge, thread, summary = _in_thread_bridge(files, model, "rsi", False, tmp_path / "log", cell)
    ft_port = bridge.ft_sock.getsockname()

    def on_cycle(k, c):
        if k % 50 == 10:  # malformed packets from the controller's own address
            c.ctrl.sendto(junk[(k // 50) % len(junk)], c.bridge)
        if k % 50 == 30:  # a well-formed packet from another address, and a huge force
            intruder.sendto(format_rob(10**9 + k, {}), c.bridge)
            intruder.sendto(netft.encode_record(0, 0, 0, (0, 0, 5e8, 0, 0, 0)), ft_port)

    intruder.sendto(b"<Rob>junk", cell.bridge)  # junk first does not become the controller
    time.sleep(0.05)
    run = cell.run(
        make_profile("ramped", length=1.0), CONFIG, seed=3, scan=False, on_cycle=on_cycle
    )
    thread.join(10)
    bridge.close()
    cell.close()
    n = len(run.result.log)
    dropped = n // 40
    _, rows = read_log(tmp_path / "log")
    assert run.missing == dropped and run.answers == n - dropped
    assert (run.garbage, run.echo_mismatch) == (0, 0)  # every answer parsed and matched
    assert len(rows) == n - dropped
    assert (np.diff(rows[:, 0]) == 8).sum() == dropped  # the lost IPOCs are gaps in the log
    assert summary["malformed"] == n // 50 + (n % 50 > 10) + 1
    assert summary["foreign"] >= 2 * (n // 50)
    with pytest.raises(BlockingIOError):
        intruder.recv(100)  # never answered
    intruder.close()
    assert (rows[:, 7].astype(int) & int(Flag.FORCE_LIMIT)).sum() == 0  # the 500 N was ignored
    assert np.abs(np.diff(rows[:, 4])).max() <= 2 * MAX_STEP + 1e-9  # a gap: two steps


def test_bridge_restart_mid_pass_never_sends_garbage(tmp_path, cell_files):
    files = cell_files[True]  # relative corrections: a silent bridge adds nothing
    model = write_model(tmp_path / "model.json", files["profile"].content_hash())
    port = free_udp_port()
    cell = FakeCell("rsi", (LOOPBACK, port), frame=_frame(files), relative=True)
    logs = [tmp_path / "log-1", tmp_path / "log-2"]
    procs = [start_bridge(bridge_command("rsi", port, cell.ft_address[1], files, model, logs[0]))]
    killed_at = []

    def on_cycle(k, c):
        if k == 700:  # 2.8 s into the pass: kill -9, start a fresh bridge on the same port
            os.kill(procs[0].pid, signal.SIGKILL)
            killed_at.append(k)
            procs.append(
                start_bridge(bridge_command("rsi", port, c.ft_address[1], files, model, logs[1]))
            )

    try:
        cell.wait_for_bridge(timeout=60)
        run = cell.run(
            make_profile("straight", length=6.0), CONFIG, seed=4, scan=False, on_cycle=on_cycle
        )
        procs[1].communicate(timeout=30)
    finally:
        for p in procs:
            stop(p)
        cell.close()
    assert killed_at == [700]
    assert run.garbage == 0  # whatever arrived parsed and carried finite numbers
    assert run.missing > 0  # the outage: no answers, so no correction added
    manifest, rows = read_log(logs[0])  # the killed bridge's log reads up to its last flush
    assert manifest["meta"]["status"] == "open" and 600 <= len(rows) <= 701
    manifest2, rows2 = read_log(logs[1])
    assert manifest2["meta"]["status"] == "closed" and len(rows2) > 300
    # what the controller applied moves no faster than the rate limit, outage or not
    dz = run.result.log.dz
    assert np.abs(np.diff(dz)).max() <= MAX_STEP * 1.01
    assert np.abs(run.result.log.dv).max() < 2.0  # within the tilt limit


def test_calibration_mismatch_is_refused_unless_accepted(tmp_path, cell_files):
    files = cell_files[False]
    model = write_model(tmp_path / "model.json", "sha256:" + "0" * 64)
    cmd = bridge_command("rsi", free_udp_port(), free_udp_port(), files, model, tmp_path / "log")
    proc = start_bridge(cmd)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert "calibration" in err and "--accept-calibration-mismatch" in err
    assert not (tmp_path / "log").exists()  # nothing started
    files["cell"].write_text(files["cell"].read_text() + "start_timeout_s = 0.3\n")
    proc = start_bridge(cmd + ["--accept-calibration-mismatch"])
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert "warning" in err and json.loads(out.splitlines()[-1])["end"] == "no controller packet"


def test_unsafe_rsi_config_is_refused_at_start_up(tmp_path, cell_files):
    files = cell_files[False]
    files["rsi_config"].write_bytes(
        files["rsi_config"].read_bytes().replace(b'HOLDON="1"', b'HOLDON="0"')
    )
    proc = start_bridge(
        bridge_command(
            "rsi", free_udp_port(), free_udp_port(), files, None, tmp_path / "log", "none"
        )
    )
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert "RKorr.X" in err and "jumps back" in err


def test_egm_with_the_force_in_the_controllers_message(tmp_path, cell_files):
    files = cell_files[False]
    model = write_model(tmp_path / "model.json", None)
    part = make_profile("ramped", length=1.5)
    cell = FakeCell(
        "egm",
        (LOOPBACK, 0),
        frame=_frame(files),
        answer_timeout=0.5,
        realtime=False,
        ft_in_robot=True,
    )
    config = BridgeConfig(
        "egm",
        (LOOPBACK, 0),
        None,
        dt=DT,
        frame=_frame(files),
        log_dir=tmp_path / "log",
        controller_timeout_s=0.3,
    )
    bridge = Bridge(config, _policy(model))
    cell.bridge = bridge.address
    thread = threading.Thread(target=bridge.run, daemon=True)
    thread.start()
    run = cell.run(part, CONFIG, seed=6, scan=False)
    thread.join(10)
    bridge.close()
    cell.close()
    reference = run_pass(part, _policy(model), CONFIG, seed=6)
    assert (run.missing, run.garbage) == (0, 0) and bridge.counters["stale"] == 0
    assert np.abs(run.result.log.dz - reference.log.dz).max() < 1e-6  # doubles on the wire
    assert np.abs(reference.log.dz).max() > 0.05
