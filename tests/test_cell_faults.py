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


def _in_thread_bridge(files, model, protocol, relative, log_dir, cell, compiled=None):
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
        compiled=compiled,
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
    wires, times, sent = {}, {}, {}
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
        log_dir = tmp_path / f"log-{relative}"
        bridge, thread, _ = _in_thread_bridge(files, model, protocol, relative, log_dir, cell)
        run = cell.run(part, CONFIG, seed=1, scan=False)
        thread.join(10)
        bridge.close()
        cell.close()
        assert (run.missing, run.garbage) == (0, 0)
        # every cycle stepped: one log row per cycle, the law's times increasing
        times[relative] = law_times(log_dir)
        assert len(times[relative]) == len(run.result.log) and np.all(np.diff(times[relative]) > 0)
        reference = run_pass(part, AtLawTimes(_policy(model), times[relative]), CONFIG, seed=1)
        assert np.abs(run.result.log.dz - reference.log.dz).max() < 1e-4
        assert np.abs(run.result.log.dv - reference.log.dv).max() < 1e-4
        wires[relative] = np.array(run.wire)[:, 1:]
        # the correction the bridge computed each cycle, in the controller's frame
        manifest, rows = read_log(log_dir)
        cols = [manifest["columns"].index(c) for c in ("dz", "dv", "dx")]
        sent[relative] = np.array([_frame(files).to_frame(*r) for r in rows[:, cols]])
    # absolute: the full correction on the wire; relative: its per-cycle increments, whose
    # running sum is the absolute one, without drift (the increments are computed from
    # what was sent, at the wire's resolution)
    assert np.abs(wires[False]).max() > 0.05
    assert np.abs(wires[True]).max() <= MAX_STEP * 1.5
    assert np.abs(wires[False] - sent[False]).max() < 1e-5
    assert np.abs(np.cumsum(wires[True], axis=0) - sent[True]).max() < 1e-5
    if np.array_equal(times[False], times[True]):  # the same law times: the same wire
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
    # held once ft_hold_s (12 ms) of silence has passed: never before the silence, and within
    # it (how many cycles 12 ms is depends on the machine's pacing, not on the bridge)
    assert pause.start <= first < pause.stop - 50
    assert abs(dz[first - 1]) > 0.05  # compensating when the sensor went quiet
    assert dz[first] == pytest.approx(dz[first - 1])  # held, not jumped
    ramp = np.abs(np.diff(dz[first : pause.stop - 5]))
    assert ramp.max() <= MAX_STEP + 1e-6  # back toward zero no faster than the rate limit
    assert dz[pause.stop - 5] == 0.0  # and reached it
    assert not stale[-50:].any()  # samples again: the policy runs again
    assert (run.garbage, run.missing) == (0, 0)


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "python"])
def test_dropped_malformed_and_foreign_packets(tmp_path, cell_files, compiled):
    model = write_model(tmp_path / "model.json", None)
    files = cell_files[False]
    cell = FakeCell("rsi", (LOOPBACK, 0), frame=_frame(files), answer_timeout=0.05, realtime=False)
    cell.drop_every = 40
    intruder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    intruder.bind((LOOPBACK, 0))
    intruder.settimeout(0.0)
    junk = [
        b"<Rob><IPOC>1",
        '<Rob Type="KUKA"><IPOC>1²</IPOC></Rob>'.encode(),  # int() and isdigit() take these
        '<Rob Type="KUKA"><IPOC>①</IPOC></Rob>'.encode(),
        b"\x00" * 50,
        b"<!DOCTYPE x []><Rob><IPOC>1</IPOC></Rob>",
        b"<Sen Type='x'><IPOC>5</IPOC></Sen>",
    ]
    bridge, thread, summary = _in_thread_bridge(
        files, model, "rsi", False, tmp_path / "log", cell, compiled
    )
    assert bridge.compiled is compiled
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
    # compiled: every well-formed packet took the fast recogniser, junk went to expat
    assert summary["general_parser"] == (0 if compiled else run.answers)
    # compiled: the common cycle was served from receive to send without Python
    fast = summary["compiled_cycles"]
    assert fast > 0.9 * run.answers if compiled else fast == 0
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
    # the fresh bridge served the rest of the pass: every answer the controller applied
    # after the restart is in its log (and those that came too late for it; how many
    # depends on how long the bridge took to start on this machine)
    after = sum(1 for w in run.wire if w[0] > 700)
    assert manifest2["meta"]["status"] == "closed" and after > 0
    assert len(rows2) >= after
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
    times = law_times(tmp_path / "log")
    reference = run_pass(part, AtLawTimes(_policy(model), times), CONFIG, seed=6)
    assert (run.missing, run.garbage) == (0, 0) and bridge.counters["stale"] == 0
    assert np.abs(run.result.log.dz - reference.log.dz).max() < 1e-6  # doubles on the wire
    assert np.abs(reference.log.dz).max() > 0.05


def _pass_in_thread(config, policy, cell, part, seed):
    bridge = Bridge(config, policy)
    cell.bridge = bridge.address
    thread = threading.Thread(target=bridge.run, daemon=True)
    thread.start()
    try:
        run = cell.run(part, CONFIG, seed=seed, scan=False)
        thread.join(10)
    finally:
        bridge.close()
        cell.close()
    return bridge, run


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "python"])
def test_rsi_with_the_force_in_the_controllers_packet(tmp_path, cell_files, compiled):
    # the sensor's analog outputs wired to the controller: fn in AnIn.a1, ft in AnIn.a2,
    # 409.6 counts per N around an offset; no Net F/T stream at all
    from cell_support import with_send_elements

    from lfd_deburr.cell.rsi import RsiForceMap, parse_rsi_config

    files = cell_files[False]
    model = write_model(tmp_path / "model.json", None)
    part = make_profile("ramped", length=1.5)
    xml = with_send_elements(
        files["rsi_config"].read_bytes(), ("AnIn.a1", "DOUBLE"), ("AnIn.a2", "DOUBLE")
    )
    fmap = RsiForceMap("AnIn.a1", "AnIn.a2", 409.6, 409.6, 2048.0, 2048.0)
    cell = FakeCell(
        "rsi",
        (LOOPBACK, 0),
        frame=_frame(files),
        answer_timeout=0.5,
        realtime=False,
        ft_in_robot=True,
        rsi_force=fmap,
    )
    config = BridgeConfig(
        "rsi",
        (LOOPBACK, 0),
        None,
        dt=DT,
        frame=_frame(files),
        rsi=parse_rsi_config(xml),
        rsi_force=fmap,
        log_dir=tmp_path / "log",
        controller_timeout_s=0.3,
        compiled=compiled,
    )
    bridge, run = _pass_in_thread(config, _policy(model), cell, part, 6)
    assert cell.ft_requests == 0  # nothing asked a Net F/T sensor to stream
    assert bridge.counters["general_parser"] == (0 if compiled else bridge.counters["cycles"])
    times = law_times(tmp_path / "log")
    reference = run_pass(part, AtLawTimes(_policy(model), times), CONFIG, seed=6)
    assert (run.missing, run.garbage) == (0, 0)
    assert bridge.counters["stale"] == bridge.counters["ft_malformed"] == 0
    # the force went through the packet's 1e-6 count resolution: the same pass
    assert np.abs(run.result.log.dz - reference.log.dz).max() < 1e-4
    assert np.abs(run.result.log.dv - reference.log.dv).max() < 1e-4
    assert np.abs(reference.log.dz).max() > 0.05
    _, rows = read_log(tmp_path / "log")
    assert np.abs(rows[:, 2] - run.result.log.fn).max() < 1e-3  # the logged fn is the sent one


def test_rsi_force_element_missing_from_packets_holds_then_ramps(tmp_path, cell_files):
    # a controller that stops sending the force element: the bridge answers every packet,
    # counts the packets without a force, and its watchdog holds, then ramps to zero
    from cell_support import with_send_elements

    from lfd_deburr.cell.rsi import RsiForceMap, parse_rsi_config

    files = cell_files[False]
    model = write_model(tmp_path / "model.json", None)
    fmap = RsiForceMap("AnIn.a1")
    xml = with_send_elements(files["rsi_config"].read_bytes(), ("AnIn.a1", "DOUBLE"))
    cell = FakeCell(
        "rsi",
        (LOOPBACK, 0),
        frame=_frame(files),
        answer_timeout=0.5,
        ft_in_robot=True,
        rsi_force=RsiForceMap("AnIn.a1"),
    )  # paced at 4 ms: the force's age is wall-clock time
    lost = {"from": 150}

    def on_cycle(k, fake):  # from cycle 150 on, the packet carries another element
        if k + 1 >= lost["from"]:
            fake.rsi_force = RsiForceMap("AnIn.zz")

    config = BridgeConfig(
        "rsi",
        (LOOPBACK, 0),
        None,
        dt=DT,
        frame=_frame(files),
        rsi=parse_rsi_config(xml),
        rsi_force=fmap,
        log_dir=tmp_path / "log",
        controller_timeout_s=0.3,
        ft_ramp_s=0.2,
    )
    bridge = Bridge(config, _policy(model))
    cell.bridge = bridge.address
    thread = threading.Thread(target=bridge.run, daemon=True)
    thread.start()
    try:
        run = cell.run(
            make_profile("ramped", length=0.5), CONFIG, seed=6, scan=False, on_cycle=on_cycle
        )
        thread.join(10)
    finally:
        bridge.close()
        cell.close()
    n = len(run.result.log)
    assert (run.missing, run.garbage) == (0, 0)  # every packet answered, none with garbage
    assert bridge.counters["ft_malformed"] == n - lost["from"]
    _, rows = read_log(tmp_path / "log")
    stale = (rows[:, 7].astype(int) & int(Flag.STALE)) != 0
    # stale once the last force is older than ft_hold_s (3 cycles; a stalled host may
    # stretch that a little), and from then on
    assert not stale[: lost["from"]].any() and stale[lost["from"] + 10 :].all()
    assert bridge.counters["ramped"] > 0
    dz = np.abs(np.diff(run.result.log.dz[lost["from"] :]))
    # held, then ramped at the rate limit; the controller sees the wire's values (1e-6 mm each)
    assert dz.max() <= MAX_STEP + 1e-6


def test_rsi_config_without_the_force_element_is_refused_at_start_up(tmp_path, cell_files):
    files = cell_files[False]
    files["cell"].write_text(
        files["cell"].read_text() + '[rsi.force]\nfn = "AnIn.a1"\nfn_counts_per_n = 409.6\n'
    )
    cmd = bridge_command("rsi", free_udp_port(), None, files, None, tmp_path / "log", "none")
    _, err = start_bridge(cmd).communicate(timeout=60)
    assert "AnIn.a1" in err and "does not send" in err
    assert not (tmp_path / "log").exists()


def test_egm_path_correction_answers_machine_the_part(tmp_path, cell_files):
    # position only: DMP-L (no tilt) through EgmSensorPathCorr equals the in-process pass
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
        egm_answer="path",
    )
    config = BridgeConfig(
        "egm",
        (LOOPBACK, 0),
        None,
        dt=DT,
        frame=_frame(files),
        egm_answer="path",
        log_dir=tmp_path / "log",
        controller_timeout_s=0.3,
    )

    def dmp_l():
        return load_policy(str(model), "dmp-l", dt=DT, tool_offset=(40.0, 0.0))

    bridge, run = _pass_in_thread(config, dmp_l(), cell, part, 6)
    reference = run_pass(part, AtLawTimes(dmp_l(), law_times(tmp_path / "log")), CONFIG, seed=6)
    assert (run.missing, run.garbage, run.echo_mismatch) == (0, 0, 0)
    assert bridge.counters["tilt_dropped"] == 0
    assert np.abs(run.result.log.dz - reference.log.dz).max() < 1e-6
    assert np.abs(reference.log.dz).max() > 0.05
    assert all(row[4:] == (0.0, 0.0, 0.0) for row in run.wire)  # no orientation on the wire


def test_egm_path_correction_with_dmp_al_is_refused(tmp_path, cell_files):
    files = cell_files[False]
    files["cell"].write_text(files["cell"].read_text() + 'egm_answer = "path"\n')
    model = write_model(tmp_path / "model.json", None)
    cmd = bridge_command("egm", free_udp_port(), None, files, model, tmp_path / "log")
    proc = start_bridge(cmd)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2 and "--policy" in err and "no orientation" in err
