"""The bridge against a controller and a sensor of our own (tests/hostile_cell.py), on a
plant the project has never seen, with the faults of issue 27: Unicode numbers, IPOC
jumps / reversals / wrong steps / resyncs, RDT error status, sequence and saturation,
start-up refusals, a relative controller against an absolute bridge, late answers as the
robot sees them, and hypothesis into the serve path.

Each pass runs the real :class:`Bridge` (in a thread, or the CLI as a subprocess) over
loopback UDP at 4 ms. Names of counters and flags are those of /work/issue27-plan.md.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import escape, quoteattr

import numpy as np
import pytest
from cell_support import (
    LOOPBACK,
    bridge_command,
    start_bridge,
    stop,
    with_send_elements,
    write_cell,
)
from hostile_cell import (
    COUNTS_PER_FORCE,
    DT,
    INT32_MAX,
    INT32_MIN,
    PLANT_SEED,
    CellRun,
    Fault,
    FlatPart,
    HostileKuka,
    HostileNetFT,
    draw_plant,
    parse_sen,
    rob_packet,
)

from lfd_deburr.cell import wire
from lfd_deburr.cell.bridge import Bridge, BridgeConfig, PassLog
from lfd_deburr.cell.rsi import RsiForceMap, parse_rsi_config, read_rsi_config
from lfd_deburr.control import load_policy

PLANT = draw_plant()
N = 700  # cycles of a pass: 2.8 s, the force ramps 10 → 25 N (uncorrected)
J = 280  # the cycle a fault starts at
SENSOR_ERROR = 256  # Flag.SENSOR_ERROR (issue 27 plan)
JOIN_S = 30.0  # a 10× slower machine still ends a 0.3 s controller timeout in time


# --- the model: learned from demonstrations on this plant --------------------------------
def _model(path: Path, calibration_hash: str) -> Path:
    from lfd_deburr.control import build_artifact
    from lfd_deburr.force_models import RBFForceModel

    rng = np.random.default_rng(PLANT_SEED + 1)
    fn = rng.uniform(3.0, 40.0, 300)
    measured = fn / PLANT.k_robot + rng.normal(0.0, 0.002, 300)  # laser-scanned deflection
    deflection = RBFForceModel().fit(fn[:, None], measured)
    art = build_artifact(
        deflection,
        tau_z=0.05,
        training={"calibration": {"hash": calibration_hash, "cell_name": "hostile"}},
    )
    path.write_text(json.dumps(art), encoding="utf-8")
    return path


def _frame(files):
    from lfd_app.cell import _cell_file, _frame

    return _frame(_cell_file(files["cell"]), files["profile"])


def _rows(folder: Path) -> dict:
    """The pass log by column name (the lead adds columns: never by position)."""
    with open(folder / "pass.csv", encoding="ascii") as f:
        header = f.readline().strip().split(",")
        data = np.loadtxt(f, delimiter=",", ndmin=2)
    if data.size == 0:
        data = np.zeros((0, len(header)))
    return {name: data[:, i] for i, name in enumerate(header)}


@dataclass
class Pass:
    run: CellRun
    summary: dict
    rows: dict
    error: BaseException | None
    bridge: Bridge


def _machine(
    folder: Path,
    policy: str = "dmp-l",
    plan=None,
    pre=(),
    ctrl_relative: bool = False,
    ft_robot: bool = False,
    n: int = N,
    compiled=None,
) -> Pass:
    folder.mkdir(parents=True, exist_ok=True)
    files = write_cell(folder, yaw_deg=PLANT.yaw_deg, controller_timeout_s=0.3)
    rsi = read_rsi_config(files["rsi_config"])
    rsi_force = None
    if ft_robot:  # the force wired to the controller's analog input AnIn.a1 (N)
        xml = with_send_elements(files["rsi_config"].read_bytes(), ("AnIn.a1", "DOUBLE"))
        rsi = parse_rsi_config(xml)
        rsi_force = RsiForceMap("AnIn.a1")
    sensor = HostileNetFT()
    if hasattr(plan, "sensor"):  # a plan that reads the sensor's counter
        plan.sensor = sensor
    config = BridgeConfig(
        "rsi",
        (LOOPBACK, 0),
        None if ft_robot else sensor.address,
        dt=DT,
        frame=_frame(files),
        counts_per_force=COUNTS_PER_FORCE,
        rsi=rsi,
        rsi_force=rsi_force,
        log_dir=folder / "log",
        controller_timeout_s=0.3,
        start_timeout_s=JOIN_S,
        compiled=compiled,
    )
    profile = files["profile"]
    model = None
    if policy != "none":
        model = str(_model(folder / "model.json", profile.content_hash()))
    pol = load_policy(model, policy, dt=DT, tool_offset=(profile.d_x, profile.d_z))
    bridge = Bridge(config, pol)
    summary: dict = {}
    errors: list = []

    def serve():
        try:
            summary.update(bridge.run())
        except BaseException as exc:  # noqa: BLE001 - the test reports it
            errors.append(exc)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    ctl = HostileKuka(
        bridge.address,
        sensor,
        FlatPart(PLANT, n),
        relative=ctrl_relative,
        force_element='<AnIn a1="{:.4f}"/>' if ft_robot else None,
    )
    try:
        if not ft_robot:
            assert sensor.wait_for_request(JOIN_S, thread.is_alive) or errors, "no RDT request"
        run = ctl.run(n, plan, pre, alive=thread.is_alive)
        thread.join(JOIN_S)
        assert not thread.is_alive(), "the bridge did not end the pass"
    finally:
        ctl.close()
        sensor.close()
        bridge.close()
    rows = _rows(config.log_dir) if (config.log_dir / "pass.csv").exists() else {}
    return Pass(run, summary, rows, errors[0] if errors else None, bridge)


def _alive(p: Pass) -> None:
    assert p.error is None, f"bridge thread died with {type(p.error).__name__}: {p.error}"


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The fault-free DMP-L pass on this plant."""
    p = _machine(tmp_path_factory.mktemp("reference"))
    _alive(p)
    return p


def _dz(p: Pass) -> np.ndarray:
    return np.asarray(p.run.dz)  # the correction the controller had in force (process z)


# --- machining figures --------------------------------------------------------------------
def test_fault_free_dmp_l_pass_leaves_the_mean_error_90_percent_below_uncorrected(
    tmp_path, reference
):
    none = _machine(tmp_path / "none", policy="none")
    _alive(none)
    for p in (none, reference):
        assert p.run.garbage == p.run.unexpected == 0
        # every packet served (in time or not: on a busy machine the bridge, which shares
        # this process, answers some late; the controller then holds its correction)
        assert p.summary["cycles"] == len(p.run.answered)
        assert p.summary["malformed"] == 0
    e_none = np.asarray(none.run.surface)
    e_dmp = np.asarray(reference.run.surface)
    figures = {
        "k_robot": PLANT.k_robot,
        "k_cut": PLANT.k_cut,
        "noise": PLANT.noise,
        "yaw_deg": PLANT.yaw_deg,
        "mean_error_none_mm": float(e_none.mean()),
        "mean_error_dmp_l_mm": float(e_dmp.mean()),
        "mean_abs_error_dmp_l_mm": float(np.abs(e_dmp).mean()),
        "reduction_of_the_mean": float(1.0 - abs(e_dmp.mean()) / e_none.mean()),
        "rms_dmp_l_mm": float(np.sqrt((e_dmp**2).mean())),
        "fn_range_dmp_l": (float(min(reference.run.fn)), float(max(reference.run.fn))),
    }
    print("machining figures:", json.dumps(figures))
    assert e_none.mean() > 0.02  # the uncorrected pass leaves material
    assert abs(e_dmp.mean()) <= 0.1 * e_none.mean()
    assert np.abs(e_dmp).mean() <= 0.1 * e_none.mean()


# --- Unicode numbers ----------------------------------------------------------------------
UNICODE_IPOCS = ("1²", "①", "١٢٣٤", "１２３４")  # superscript, circled, Arabic-Indic, full-width


def _unicode_plan(kinds: tuple):
    """Every 40 cycles from cycle 100 one hostile packet in place of the cycle's own."""
    faults = []
    for text in UNICODE_IPOCS:
        if "ipoc" in kinds:
            faults.append(Fault(ipoc_text=text))
    if "rist" in kinds:
        faults += [
            Fault(rist_text={"X": "８５０.０"}),
            Fault(rist_text={"Z": "٤١٠٫٠"}),
            Fault(rist_text={"Y": "1²"}),
        ]
    schedule = {100 + 40 * i: f for i, f in enumerate(faults)}
    return schedule


@pytest.mark.parametrize("where", ["before-first-packet", "ipoc-during-pass", "rist-during-pass"])
def test_unicode_numbers_are_malformed_never_a_crash(tmp_path, where):
    pre = ()
    schedule = {}
    if where == "before-first-packet":
        pre = tuple(
            rob_packet(t, dict.fromkeys("XYZABC", "0.0"), dict.fromkeys("XYZABC", "0.0"))
            for t in UNICODE_IPOCS
        )
    else:
        schedule = _unicode_plan(("ipoc",) if where.startswith("ipoc") else ("rist",))
    p = _machine(tmp_path, plan=schedule.get, pre=pre)
    _alive(p)
    assert len(p.run.ipoc) == N  # the controller ran the whole pass
    assert p.run.unexpected == 0
    if where == "rist-during-pass":
        # the bridge reads no number from RIst: such a packet is a cycle like any other
        # (answering it keeps the robot going; the IPOC and the force are what it uses)
        assert p.run.hostile_answered == len(schedule) and p.summary["malformed"] == 0
        assert p.summary["cycles"] == N
    else:
        hostile = len(pre) + len(schedule)
        good = len(p.run.ipoc) - len(schedule)
        assert p.run.hostile_answered == 0  # a packet without an ASCII IPOC is never answered
        assert p.summary["malformed"] == hostile
        assert p.summary["cycles"] == good  # the pass went on: every good packet served


def test_unicode_numbers_in_force_elements_are_malformed_force(tmp_path):
    """A packet whose force element is not an ASCII number is answered (the IPOC is good)
    with the last force aged by the watchdog, and counted ``ft_malformed``."""
    texts = ("１２.５", "١٢٫٥", "12.5²", "⑫")
    schedule = {100 + 40 * i: Fault(force_text=t) for i, t in enumerate(texts)}
    p = _machine(tmp_path, plan=schedule.get, ft_robot=True)
    _alive(p)
    assert p.run.unexpected == 0 and p.run.hostile_answered == len(texts)
    assert p.summary["ft_malformed"] == len(texts) and p.summary["malformed"] == 0
    assert p.summary["cycles"] == N
    fn = p.rows["fn"]
    for k in schedule:  # the malformed force was not taken: the row repeats the last one
        assert fn[k] == fn[k - 1]


# --- IPOC as data ---------------------------------------------------------------------------
IPOC_FAULTS = {
    "jump": (Fault(ipoc_offset=10**9), {"counter_jump": 1, "counter_resync": 0}),
    "reversal": (Fault(ipoc_offset=-40), {"counter_old": 1}),  # one IPOC 10 cycles old
    "wrong-step": (Fault(ipoc_offset=-1), {"counter_wrong": 1}),  # +3 instead of +4
    "resync": (
        Fault(ipoc_offset=4_000_000, resync=True),
        {"counter_jump": 1, "counter_resync": 1},
    ),
}
IPOC_COUNTERS = ("counter_jump", "counter_old", "counter_wrong", "counter_resync")


@pytest.mark.parametrize("kind", list(IPOC_FAULTS))
def test_ipoc_faults_are_counted_and_never_freeze_the_correction(tmp_path, reference, kind):
    fault, want = IPOC_FAULTS[kind]
    p = _machine(tmp_path, plan={J: fault}.get)
    _alive(p)
    assert p.run.garbage == 0
    t = p.rows["t"]
    assert (np.diff(t) >= 0).all(), "the pass log's t runs backwards"
    if kind in ("reversal", "wrong-step"):  # answered with a hold, never logged as a cycle
        # (a reversal repeats an IPOC logged 10 cycles before: it is there once, not twice)
        logged = p.rows["counter"].astype(np.int64).tolist().count(p.run.ipoc[J])
        assert logged == (1 if kind == "reversal" else 0)
        assert np.all(np.diff(p.rows["counter"]) > 0)
    # not frozen: the force keeps rising after the fault and dz follows it
    after = slice(J + 25, N - 1)
    moved = _dz(p)[after.stop] - _dz(p)[after.start]
    moved_ref = _dz(reference)[after.stop] - _dz(reference)[after.start]
    assert abs(moved_ref) > 0.02
    assert abs(moved) >= 0.5 * abs(moved_ref), f"frozen: dz moved {moved:.4f} mm, {moved_ref:.4f}"
    assert p.summary["stale"] <= 5
    counters = {name: p.summary.get(name) for name in IPOC_COUNTERS}
    assert counters == {**dict.fromkeys(IPOC_COUNTERS, 0), **want}


# --- RDT status ------------------------------------------------------------------------------
WINDOW = range(J, J + 50)  # 200 ms of invalid records
#: repeated-sequence: cycles of repeats with the true force before those claiming 32 N
REPEAT_LEAD = 3
FAULT_FORCE = 32.0  # N: what the invalid records claim (inside the model's range)


RDT_FAULTS = (
    "status-0x80000FFF",
    "status-0x80010000",
    "repeated-sequence",
    "backwards-sequence",
    "rail-min",
    "rail-max",
)


class RdtPlan:
    """The invalid records of one kind over :data:`WINDOW`. The sequence faults are taken
    against the sensor's counter when the window starts (the last good record's
    rdt_sequence): repeated = that one again and again; backwards = from 1000 behind it,
    each still older than it. After the window the sensor's own counter goes on (ahead)."""

    def __init__(self, kind: str):
        self.kind = kind
        self.sensor: HostileNetFT | None = None
        self.base: int | None = None

    def __call__(self, k: int) -> Fault | None:
        if k not in WINDOW:
            return None
        kind = self.kind
        if kind.startswith("status"):
            return Fault(force=FAULT_FORCE, status=int(kind.split("-")[1], 16))
        if kind == "rail-min":
            return Fault(fz_counts=INT32_MIN)
        if kind == "rail-max":
            return Fault(fz_counts=INT32_MAX)
        if self.base is None:
            self.base = self.sensor.rdt_sequence
        if kind == "repeated-sequence":
            # The bridge reads the newest record each cycle: on a loaded machine the last
            # good record (sequence base) can still be queued behind the first repeat, which
            # is then the first record of that sequence the bridge sees, valid as far as it
            # can tell. So the first repeats carry the true force: what is refused here is a
            # repeat of a record the bridge has had.
            force = None if k < J + REPEAT_LEAD else FAULT_FORCE
            return Fault(force=force, rdt_sequence=self.base)
        return Fault(force=FAULT_FORCE, rdt_sequence=self.base - 1000 + (k - J))


@pytest.mark.parametrize("kind", RDT_FAULTS)
def test_invalid_rdt_records_are_not_force(tmp_path, reference, kind):
    p = _machine(tmp_path, plan=RdtPlan(kind))
    _alive(p)
    n_bad = len(WINDOW)
    dz = _dz(p)
    counter = p.rows["counter"].astype(np.int64)
    flags = p.rows["flags"].astype(np.int64)
    ipoc = np.asarray(p.run.ipoc, dtype=np.int64)
    fault_ipocs = ipoc[WINDOW.start + 1 : WINDOW.stop]
    in_fault = np.isin(counter, fault_ipocs)
    # the law never took an invalid record's force: every row of the fault has the last
    # valid force, not the 32 N the records claim. (Not dz itself: held force still lets the
    # first-order correction settle, and on a loaded machine the silence of valid records
    # outlasts ft_hold_s, so dz may ramp toward 0 as a stale sensor's does.)
    fn = p.rows["fn"].astype(float)
    assert np.all(np.abs(fn[in_fault] - FAULT_FORCE) > 1.0), fn[in_fault]
    before = dz[J]  # the correction when the first invalid record came
    inside = dz[J + 1 : WINDOW.stop + 2]
    assert np.all(np.abs(inside) <= abs(before) + 0.02), (
        f"dz followed the invalid records: {inside.min():.4f}..{inside.max():.4f} mm, "
        f"before {before:.4f} mm"
    )
    # the pass log flags every cycle of the fault (after the first) as sensor_error
    flagged = (flags & SENSOR_ERROR) != 0
    assert in_fault.sum() >= len(fault_ipocs) - 3
    assert flagged[in_fault].mean() >= 0.9, "rows of the fault lack flag sensor_error"
    # before the fault, flags only as a lag: a bridge running behind a loaded machine
    # answers an older packet with the newest record, which may already be one of the
    # fault's, so the rows just before it may be flagged, but only as one unbroken run up
    # to the fault (never a flag on its own) and shorter than the fault itself
    before_fault = flagged[counter < ipoc[J]]
    if before_fault.any():
        first = int(np.argmax(before_fault))
        assert before_fault[first:].all(), "a flag before the fault that is not its lag"
        assert before_fault.size - first < n_bad, "flags far ahead of the fault"
    assert not flagged[np.isin(counter, ipoc[WINDOW.stop + 30 :])].any()
    # recovered: the correction follows the force again
    ref = _dz(reference)
    assert abs(dz[-1] - ref[-1]) <= 0.1 * abs(ref[-1]), (dz[-1], ref[-1])
    # counted per record the bridge took as the newest: two bad records queued between two
    # packets (a busy machine) count once, the older one is never looked at
    assert 0.5 * n_bad <= p.summary.get("sensor_error", -1) <= n_bad + 2


# --- start-up refusals ----------------------------------------------------------------------
@pytest.mark.parametrize("element", ["ONLYSEND", "PORT"])
def test_unsafe_rsi_config_is_refused_at_start_up(tmp_path, element):
    files = write_cell(tmp_path, yaw_deg=PLANT.yaw_deg, extra="start_timeout_s = 0.5\n")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((LOOPBACK, 0))
    port = sock.getsockname()[1]
    sock.close()
    xml = files["rsi_config"].read_bytes()
    if element == "ONLYSEND":  # the port right, the controller not waiting for answers
        xml = xml.replace(b"<PORT>49152</PORT>", f"<PORT>{port}</PORT>".encode())
        xml = xml.replace(b"<ONLYSEND>FALSE</ONLYSEND>", b"<ONLYSEND>TRUE</ONLYSEND>")
    else:  # the controller sends to 49152, the bridge would listen on another port
        assert port != 49152
    ft_port = port + 1 if port < 65535 else port - 1
    cmd = bridge_command("rsi", port, ft_port, files, None, tmp_path / "log", "none")
    # (bridge_command writes --robot's port into the configuration: the fault goes after it)
    files["rsi_config"].write_bytes(xml)
    proc = start_bridge(cmd)
    out, err = proc.communicate(timeout=120)
    lines = [line for line in err.splitlines() if line.strip()]
    assert proc.returncode == 2, f"exit {proc.returncode}: {err[-300:]}"
    assert "Traceback" not in err
    assert len(lines) == 1 and lines[0].startswith("error: ") and element in lines[0], lines
    assert not (tmp_path / "log").exists()


# --- a relative controller, an absolute bridge ----------------------------------------------
def test_relative_controller_against_absolute_bridge_ends_the_pass(tmp_path):
    p = _machine(tmp_path, ctrl_relative=True)
    _alive(p)
    overcut = -min(0.0, float(np.min(p.run.surface)))
    print(f"mode mismatch: over-cut {overcut:.3f} mm, end {p.summary.get('end')!r}")
    end = p.summary["end"]
    assert end.startswith("mode mismatch") and "#RELATIVE" in end, end
    # the controller integrated every answer until the watch ended the pass: the over-cut is
    # what those answers added up to (0.91-1.14 mm seen: more when a loaded machine's
    # bridge answers later in the part's force ramp), and the watch decided within a few
    # hundred answered cycles (about 60 seen), not after the pass had run on
    sent = float(np.abs(p.rows["dz"].astype(float)).sum())
    assert overcut <= sent + 0.01, (overcut, sent)
    assert len(p.rows["dz"]) <= 250, "the mode mismatch was decided late"
    assert p.summary.get("mode_mismatch") == 1


# --- late answers as the robot sees them -----------------------------------------------------
def test_late_answers_agree_with_the_robots_count(tmp_path):
    files = write_cell(tmp_path, yaw_deg=PLANT.yaw_deg, controller_timeout_s=0.5)
    model = _model(tmp_path / "model.json", files["profile"].content_hash())
    sensor = HostileNetFT()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind((LOOPBACK, 0))
    port = sock.getsockname()[1]
    sock.close()
    xml = files["rsi_config"].read_bytes().replace(b"49152", str(port).encode())
    files["rsi_config"].write_bytes(xml)
    cmd = bridge_command("rsi", port, sensor.address[1], files, model, tmp_path / "log", "dmp-l")
    proc = start_bridge(cmd)
    stops = []

    def freeze():  # the bridge's host stalls it for 30 ms
        os.kill(proc.pid, signal.SIGSTOP)
        time.sleep(0.03)
        os.kill(proc.pid, signal.SIGCONT)

    def plan(k):
        if k in (150, 250, 350, 450, 550):
            th = threading.Thread(target=freeze)
            th.start()
            stops.append(th)
        return None

    try:
        assert sensor.wait_for_request(120, lambda: proc.poll() is None), "no RDT request"
        ctl = HostileKuka((LOOPBACK, port), sensor, FlatPart(PLANT, N))
        run = ctl.run(N, plan, alive=lambda: proc.poll() is None)
        ctl.close()
        for th in stops:
            th.join()
        out, err = proc.communicate(timeout=60)
    finally:
        stop(proc)
        sensor.close()
    assert proc.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    robot = run.late_as_robot()
    print(
        f"late as the robot saw them: {robot}; bridge late_answers "
        f"{summary.get('late_answers')}, lost_answers {summary.get('lost_answers')}"
    )
    assert robot >= 5  # each stall made at least one answer late
    late, lost = summary["late_answers"], summary["lost_answers"]
    assert late + lost >= robot - 2
    assert lost <= robot + 2


# --- hypothesis into the serve path -----------------------------------------------------------
def _serve_path(tmp_path: Path, compiled: bool):
    files = write_cell(tmp_path, yaw_deg=PLANT.yaw_deg)
    sensor = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sensor.bind((LOOPBACK, 0))
    ctrl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ctrl.bind((LOOPBACK, 0))
    ctrl.setblocking(False)
    config = BridgeConfig(
        "rsi",
        (LOOPBACK, 0),
        sensor.getsockname(),
        dt=DT,
        frame=_frame(files),
        rsi=read_rsi_config(files["rsi_config"]),
        log_dir=tmp_path / "log",
        compiled=compiled,
    )
    profile = files["profile"]
    pol = load_policy(None, "none", dt=DT, tool_offset=(profile.d_x, profile.d_z))
    bridge = Bridge(config, pol)
    bridge.log = PassLog(config.log_dir, {}, 25)
    bridge._state.reset()
    serve, fast, after_fast = bridge._compile_serve()
    key = wire.address_key(ctrl.getsockname())
    no_ft = (None, -math.inf, 0, 0, 0)

    def feed(data: bytes) -> None:
        got = (data, key, time.monotonic(), *no_ft)
        if fast is not None and (row := fast(got)) is not None:
            after_fast(row)
        else:
            serve(got, time.perf_counter_ns())

    return bridge, feed, (sensor, ctrl)


def _xml_packets():
    """RSI-like packets: a root, elements of RSI's vocabulary with random attributes and
    texts (Unicode digits and numeric characters weighted in), and most often an IPOC."""
    from hypothesis import strategies as st

    numeric_chars = st.one_of(
        st.characters(categories=["Nd", "No", "Nl"]),
        st.sampled_from("0123456789²³¹⁰⁴①⑫٠١٢٣٤٥٦٧٨٩０１２３４５６７８９٫.-+eE"),
    )
    unicode_numbers = st.text(alphabet=numeric_chars, min_size=1, max_size=8)
    numbers = st.one_of(
        st.integers(-(10**25), 10**25).map(str),
        st.floats(allow_nan=True, allow_infinity=True).map(repr),
        unicode_numbers,
        unicode_numbers,
        st.text(max_size=10),
    )
    ipoc = st.one_of(st.integers(0, 2**70).map(str), unicode_numbers, unicode_numbers)
    tags = st.sampled_from(["RIst", "RSol", "Delay", "AnIn", "DiO", "IPOC", "Rob", "RKorr"])
    attrs = st.dictionaries(st.sampled_from([*"XYZABCD", "a1", "Type"]), numbers, max_size=4)
    element = st.tuples(tags, attrs, numbers, st.booleans())

    def render(parts):
        root, root_type, children, last_ipoc, raw = parts
        body = []
        for tag, a, text, escaped in children:
            if escaped:
                at = "".join(f" {k}={quoteattr(v)}" for k, v in a.items())
                body.append(f"<{tag}{at}>{escape(text)}</{tag}>")
            else:
                at = "".join(f' {k}="{v}"' for k, v in a.items())
                body.append(f"<{tag}{at}>{text}</{tag}>")
        if last_ipoc is not None:
            body.append(f"<IPOC>{escape(last_ipoc)}</IPOC>")
        xml = f"<{root} Type={quoteattr(root_type)}>{''.join(body)}</{root}>"
        return xml.encode("utf-8", "surrogatepass") + raw

    return st.tuples(
        st.sampled_from(["Rob", "Rob", "Rob", "Sen", "rob"]),
        st.sampled_from(["KUKA", "", "ÄÖ", "x\u00a0"]),
        st.lists(element, max_size=5),
        st.one_of(st.none(), ipoc, ipoc, ipoc),
        st.sampled_from([b"", b"", b"", b"\x00", b"<"]),
    ).map(render)


@pytest.mark.parametrize("compiled", [False, True], ids=["python", "compiled"])
def test_hypothesis_nothing_raises_out_of_serve(tmp_path, compiled):
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    if compiled and not wire.COMPILED:
        pytest.fail("the compiled wire module is not built (scripts/setup.sh)")
    bridge, feed, socks = _serve_path(tmp_path, compiled)
    ipoc = [5000]
    ok = dict.fromkeys("XYZABC", "0.0")

    def good() -> None:
        ipoc[0] += 4
        feed(rob_packet(str(ipoc[0]), ok, ok))

    good()  # names the controller
    packets = st.one_of(
        st.binary(max_size=400),
        st.binary(max_size=60).map(lambda b: b'<Rob Type="KUKA"><IPOC>' + b),
        _xml_packets(),
    )

    @settings(
        max_examples=400,
        deadline=None,
        database=None,
        derandomize=True,
        suppress_health_check=list(HealthCheck),
    )
    @given(st.lists(packets, min_size=1, max_size=4))
    def never_raises(batch):
        for data in batch:
            feed(data)
        good()

    try:
        never_raises()
        # still serving: a packet from the controller is answered, its IPOC echoed
        ctrl = socks[1]
        while True:
            try:
                ctrl.recv(65536)
            except BlockingIOError:
                break
        good()
        ctrl.settimeout(5.0)
        assert parse_sen(ctrl.recv(65536))[0] == ipoc[0]
    finally:
        bridge.log.close({})
        bridge.close()
        for s in socks:
            s.close()
