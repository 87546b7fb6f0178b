"""The bridge with learning across passes (docs/design.md §10): with ``path_feed`` its pass
log has the path coordinate y, in the service's session-log format, and a policy with a
feedforward u(y) is stepped at it, inside the same limits."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from cell_support import LOOPBACK, read_log, write_cell

from lfd_deburr.cell.bridge import Bridge, BridgeConfig
from lfd_deburr.cell.rsi import read_rsi_config
from lfd_deburr.cell.sim import FakeCell
from lfd_deburr.control import Flag, NullPolicy
from lfd_deburr.datasets import read_dataset
from lfd_deburr.errors import InputError
from lfd_deburr.learning import Feedforward, IteratePolicy
from lfd_deburr.learning.passlog import PASS_LOG_COLUMNS
from lfd_deburr.sim.config import SimConfig
from lfd_deburr.sim.profiles import make_profile


def test_bridge_logs_y_and_adds_the_feedforward(tmp_path):
    (tmp_path / "cell").mkdir()
    files = write_cell(tmp_path / "cell")
    sim = SimConfig(lead_in=0.1)
    cell = FakeCell("rsi", (LOOPBACK, 0), answer_timeout=0.5, realtime=False)
    config = BridgeConfig(
        "rsi",
        (LOOPBACK, 0),
        cell.ft_address,
        rsi=read_rsi_config(files["rsi_config"]),
        log_dir=tmp_path / "log",
        controller_timeout_s=0.3,
        path_feed=sim.feed,
        path_start=-sim.lead_in,
    )
    u = np.linspace(-0.02, -0.01, 11)  # mm, over y = 0 .. 1 mm
    policy = IteratePolicy(NullPolicy(sim.dt), Feedforward(0.0, 0.1, u))
    bridge = Bridge(config, policy)
    cell.bridge = bridge.address
    thread = threading.Thread(target=bridge.run, daemon=True)
    thread.start()
    try:
        cell.wait_for_bridge()
        cell.run(make_profile("straight", length=0.5), sim, scan=False)
        thread.join(10)
    finally:
        bridge.close()
        cell.close()
    manifest, rows = read_log(tmp_path / "log")
    assert manifest["columns"] == [*PASS_LOG_COLUMNS, "wire_us"]  # y included; the wait
    col = {c: rows[:, i] for i, c in enumerate(PASS_LOG_COLUMNS)}
    np.testing.assert_allclose(col["y"], -0.1 + 0.5 * col["t"], atol=1e-6)
    # the answer is u at the cycle's y once the rate limit (2 mm/s × 4 ms) lets it
    settled = col["t"] > 0.05
    want = np.interp(col["y"], np.linspace(0.0, 1.0, 11), u)
    np.testing.assert_allclose(col["dz"][settled], want[settled], atol=2e-6)
    assert np.abs(np.diff(col["dz"])).max() <= 2.0 * sim.dt + 1e-9
    with read_dataset(tmp_path / "log") as ds:
        assert "y" in ds.log and ds.kind == "pass-log"


def test_a_feedforward_policy_needs_the_path_feed(tmp_path):
    config = BridgeConfig("egm", (LOOPBACK, 0), None, log_dir=tmp_path / "log")
    policy = IteratePolicy(NullPolicy(0.004), Feedforward.zeros(0.0, 1.0))
    with pytest.raises(InputError) as err:
        Bridge(config, policy)
    assert err.value.field == "path_feed"


def _artifact(fn_lo: float, fn_hi: float) -> dict:
    """A DMP-L artifact fitted to the simulator's deflection law (K_z 290) on forces
    ``fn_lo`` .. ``fn_hi`` (N): its training force range."""
    from lfd_deburr.control import build_artifact
    from lfd_deburr.force_models import RBFForceModel

    rng = np.random.default_rng(0)
    fn = rng.uniform(fn_lo, fn_hi, 200)
    model = RBFForceModel().fit(fn[:, None], fn / 290.0 + rng.normal(0, 0.002, 200))
    return build_artifact(model, tau_z=0.05)


def _bridge_pass(tmp_path, name, policy, beyond_range):
    """One short pass (straight, ≈ 21 N on the part) through an in-process bridge; its
    summary and log."""
    (tmp_path / f"cell-{name}").mkdir()
    files = write_cell(tmp_path / f"cell-{name}")
    sim = SimConfig(lead_in=0.02)
    cell = FakeCell("rsi", (LOOPBACK, 0), answer_timeout=0.5, realtime=False)
    config = BridgeConfig(
        "rsi",
        (LOOPBACK, 0),
        cell.ft_address,
        rsi=read_rsi_config(files["rsi_config"]),
        log_dir=tmp_path / f"log-{name}",
        controller_timeout_s=0.3,
        beyond_range=beyond_range,
    )
    bridge = Bridge(config, policy)
    cell.bridge = bridge.address
    done = {}
    thread = threading.Thread(target=lambda: done.update(bridge.run()), daemon=True)
    thread.start()
    try:
        cell.wait_for_bridge()
        cell.run(make_profile("straight", length=0.5), sim, scan=False)
        thread.join(10)
    finally:
        bridge.close()
        cell.close()
    manifest, rows = read_log(tmp_path / f"log-{name}")
    flags = rows[:, manifest["columns"].index("flags")].astype(np.int64)
    return done, manifest, flags


def test_the_pass_log_reports_the_share_beyond_the_force_range(tmp_path):
    """The bridge's summary and its log's manifest give the share of the logged cycles
    flagged ``extrapolating`` and the session summary's warning above 10 %; a model that
    covers the part's force gets no warning, a policy without a model no share."""
    from lfd_deburr.control import load_policy

    seen = {}
    for name, (lo, hi) in {"short": (3.0, 12.0), "covering": (0.0, 30.0)}.items():
        policy = load_policy(_artifact(lo, hi), "dmp-l", dt=0.004)
        summary, manifest, flags = _bridge_pass(tmp_path, name, policy, "slope")
        share = summary["beyond_range_share"]
        assert manifest["meta"]["beyond_range_share"] == share
        flagged = int(((flags & int(Flag.EXTRAPOLATING)) != 0).sum())
        assert flagged > 0  # the entry onto the part is below either range
        assert share["cycles"] == flagged and share["rule"] == "slope"
        assert share["share"] == pytest.approx(flagged / flags.size)
        seen[name] = share
    assert seen["short"]["share"] > 0.5  # the part's ≈ 21 N is above 12 N
    assert "above the model's training force range" in seen["short"]["warning"]
    assert "bounded slope" in seen["short"]["warning"]
    assert seen["covering"]["share"] <= 0.1 and seen["covering"]["warning"] is None
    summary, manifest, _ = _bridge_pass(tmp_path, "none", NullPolicy(0.004), None)
    assert "beyond_range_share" not in summary and "beyond_range_share" not in manifest["meta"]
