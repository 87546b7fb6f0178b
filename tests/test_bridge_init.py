"""``lfd-deburr bridge init``: the files it writes are what the bridge accepts unchanged, in
the mode asked for (HOLDON, ``relative``, ``RSI_ON(#…)`` agree), and a pass runs on them."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from cell_support import LOOPBACK, AtLawTimes, free_udp_port, law_times, write_model
from typer.testing import CliRunner

from lfd_app.cell import _cell_file, _forces, _frame, _profile
from lfd_app.cli import app
from lfd_deburr.cell.bridge import Bridge, BridgeConfig
from lfd_deburr.cell.rsi import read_rsi_config
from lfd_deburr.cell.sim import FakeCell
from lfd_deburr.control import load_policy
from lfd_deburr.sim.config import SimConfig
from lfd_deburr.sim.profiles import make_profile
from lfd_deburr.sim.runner import run_pass

runner = CliRunner()
DT = 0.004
CONFIG = SimConfig(lead_in=0.2)


def _init(out, *args: str):
    return runner.invoke(app, ["bridge", "init", "--out", str(out), *args])


def _pass(files: dict, protocol: str, port: int, model, tmp_path, relative: bool):
    """One short pass of the simulated cell against a bridge built from the files alone."""
    cell_cfg = _cell_file(files["cell.toml"])
    profile = _profile(None)
    frame = _frame(cell_cfg, profile)
    b = cell_cfg["bridge"]
    assert b["relative"] is relative
    cell = FakeCell(
        protocol,
        (LOOPBACK, port),
        relative=b["relative"],
        frame=frame,
        answer_timeout=0.5,
        realtime=False,
    )
    config = BridgeConfig(
        protocol,
        (LOOPBACK, port),
        cell.ft_address,
        dt=DT,
        relative=b["relative"],
        frame=frame,
        forces=_forces(cell_cfg, profile),
        rsi=read_rsi_config(files["RSI_EthernetConfig.xml"]) if protocol == "rsi" else None,
        rsi_values=cell_cfg["rsi"].get("values", {}),
        log_dir=tmp_path / f"log-{protocol}-{relative}",
        controller_timeout_s=0.3,
    )
    policy = load_policy(str(model), "dmp-al", dt=DT, tool_offset=(profile.d_x, profile.d_z))
    bridge = Bridge(config, policy)
    results: dict = {}
    thread = threading.Thread(target=lambda: results.update(bridge.run()), daemon=True)
    thread.start()
    try:
        cell.wait_for_bridge()
        part = make_profile("ramped", length=1.0)
        run = cell.run(part, CONFIG, seed=3, scan=False)
        thread.join(10)
    finally:
        bridge.close()
        cell.close()
    # at the law's times the bridge used (cell_support.AtLawTimes: k·dt on a quiet machine;
    # on a loaded one the measured controller period moves them)
    reference = run_pass(
        part,
        AtLawTimes(
            load_policy(str(model), "dmp-al", dt=DT, tool_offset=(profile.d_x, profile.d_z)),
            law_times(config.log_dir),
        ),
        CONFIG,
        seed=3,
        scan=False,
    )
    return run, results, reference


@pytest.mark.parametrize(
    ("robot", "relative"), [("kuka-rsi", False), ("kuka-rsi", True), ("abb-egm", False)]
)
def test_the_bridge_accepts_what_init_writes_and_runs_a_pass_on_it(tmp_path, robot, relative):
    port = free_udp_port()
    out = tmp_path / "cell"
    mode = "--relative" if relative else "--absolute"
    result = _init(out, "--robot", robot, "--port", str(port), mode)
    assert result.exit_code == 0, result.output
    files = {p.name: p for p in out.iterdir()}
    protocol = "rsi" if robot == "kuka-rsi" else "egm"
    if protocol == "rsi":
        assert set(files) == {"RSI_EthernetConfig.xml", "cell.toml", "lfd_correction.src"}
        rsi = read_rsi_config(files["RSI_EthernetConfig.xml"])
        assert rsi.port == port and rsi.onlysend is False and rsi.ip == "127.0.0.1"
        holdon = {e.holdon for e in rsi.correction_elements().values()}
        assert holdon == {0 if relative else 1}
        assert set(rsi.correction_elements()) == set("XYZABC")
        krl = files["lfd_correction.src"].read_text()
        for call in ("RSI_CREATE(", "RSI_MOVECORR()", "RSI_OFF()"):
            assert call in krl
        assert f"RSI_ON(#{'RELATIVE' if relative else 'ABSOLUTE'})" in krl
        assert f"RSI_ON(#{'ABSOLUTE' if relative else 'RELATIVE'})" not in krl
    else:
        assert set(files) == {"cell.toml", "egm_settings.txt", "lfd_correction.mod"}
        rapid = files["lfd_correction.mod"].read_text()
        for call in ("EGMGetId", "EGMSetupUC", "EGMActPose", "EGMRunPose", "EGMReset"):
            assert call in rapid
        assert str(port) in files["egm_settings.txt"].read_text()

    model = write_model(tmp_path / "model.json", None)
    run, summary, reference = _pass(files, protocol, port, model, tmp_path, relative)
    n = len(run.result.log)
    assert summary["cycles"] == n and (run.missing, run.garbage) == (0, 0)
    assert summary["malformed"] == summary["foreign"] == 0
    # the controller in the mode the files set up machines the in-process pass
    assert np.abs(reference.log.dz).max() > 0.02
    assert np.abs(run.result.log.dz - reference.log.dz).max() < 1e-4
    assert np.abs(run.result.log.dv - reference.log.dv).max() < 1e-4


def test_every_cell_file_key_is_in_the_written_file_with_its_default(tmp_path):
    from lfd_app.bridge_init import CELL_FILE_KEYS

    for robot in ("kuka-rsi", "abb-egm"):
        out = tmp_path / robot
        assert _init(out, "--robot", robot).exit_code == 0
        text = (out / "cell.toml").read_text()
        for table, keys in CELL_FILE_KEYS.items():
            if table.startswith("rsi") and robot == "abb-egm":
                continue
            for key, (unit, default, _) in keys.items():
                if key == "egm_answer" and robot == "kuka-rsi":
                    continue
                if key == "ipoc_step" and robot == "abb-egm":
                    continue
                assert f"{key} ({unit}; " in text, (robot, key)
                if default:
                    assert f"default {default}" in text, (robot, key)


def test_init_refuses_to_overwrite_unless_forced(tmp_path):
    assert _init(tmp_path, "--robot", "kuka-rsi").exit_code == 0
    xml = tmp_path / "RSI_EthernetConfig.xml"
    xml.write_text("mine")
    result = _init(tmp_path, "--robot", "kuka-rsi", "--relative")
    assert result.exit_code == 2 and result.stderr.startswith("error: --out:")
    assert "--force" in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert xml.read_text() == "mine"
    assert _init(tmp_path, "--robot", "kuka-rsi", "--relative", "--force").exit_code == 0
    assert 'HOLDON="0"' in xml.read_text()


@pytest.mark.parametrize(
    ("args", "field"),
    [
        (["--robot", "fanuc"], "--robot"),
        (["--robot", "abb-egm", "--relative"], "--relative"),
        (["--robot", "kuka-rsi", "--port", "4915²"], "--port"),
        (["--robot", "kuka-rsi", "--port", "0"], "--port"),
        (["--robot", "kuka-rsi", "--host", 'a"><x'], "--host"),
    ],
)
def test_init_refuses_bad_input_in_one_line(tmp_path, args, field):
    result = _init(tmp_path / "out", *args)
    assert result.exit_code == 2
    assert result.stderr.startswith(f"error: {field}:")
    assert not (tmp_path / "out").exists()


def test_bridge_without_a_subcommand_is_the_bridge_as_before(tmp_path):
    result = runner.invoke(app, ["bridge"])
    assert result.exit_code == 2 and "error: --robot: missing" in result.stderr
    result = runner.invoke(app, ["bridge", "--robot", "rsi://127.0.0.1:1"])
    assert result.exit_code == 2 and "error: --ft: missing" in result.stderr
    result = runner.invoke(
        app, ["bridge", "--robot", "rsi://127.0.0.1:1", "--ft", "robot", "--policy", "none"]
    )
    assert result.exit_code == 2 and "error: --rsi-config" in result.stderr
    # the bridge's options belong to the bridge, init's to init
    result = runner.invoke(
        app, ["bridge", "--dt", "0.012", "init", "--robot", "kuka-rsi", "--out", str(tmp_path)]
    )
    assert result.exit_code == 2 and result.stderr.startswith("error: --dt:")


def test_docs_cell_md_lists_every_key_the_cell_file_accepts():
    import re
    from pathlib import Path

    from lfd_app.bridge_init import CELL_FILE_KEYS
    from lfd_app.cell import _BRIDGE_KEYS, _FORCE_RANGE_KEYS
    from lfd_deburr.cell.rsi import _FORCE_KEYS

    # the one description of the keys is what the cell file reads
    assert set(CELL_FILE_KEYS["bridge"]) == _BRIDGE_KEYS
    assert set(CELL_FILE_KEYS["rsi.force"]) == set(_FORCE_KEYS) | set(_FORCE_RANGE_KEYS)
    docs = Path(__file__).resolve().parents[1] / "docs"
    text = (docs / "cell.md").read_text(encoding="utf-8")
    rows = re.findall(r"^\| `\[([a-z.]+)\]` \| `?([A-Za-z_ ]+?)`? \|", text, re.MULTILINE)
    listed = {table: {k for t, k in rows if t == table} for table in CELL_FILE_KEYS}
    assert listed["bridge"] == set(CELL_FILE_KEYS["bridge"])
    assert listed["rsi.force"] == set(CELL_FILE_KEYS["rsi.force"])
    assert "| `[rsi.values]` | any RECEIVE `TAG` |" in text  # the free-form table
    # linked from the README and the docs index; the figure is there
    root = docs.parent
    assert "docs/cell.md" in (root / "README.md").read_text(encoding="utf-8")
    assert "(cell.md)" in (docs / "README.md").read_text(encoding="utf-8")
    assert (docs / "cell-frames.svg").is_file() and "cell-frames.svg" in text
    for heading in ("## Timing: late and lost answers", "## Faults and what the bridge does"):
        assert heading in text
