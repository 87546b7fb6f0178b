"""The compiled cycle (``_cycle.c``) against the Python it transcribes, bit for bit: the
guarded DMP-L / DMP-AL step with its clamp, the frame mapping, the force map, the answer's
bytes (absolute and relative), and a bridge's whole pass — every packet and record, fast
path and fallbacks — compiled against the same pass in Python."""

from __future__ import annotations

import math
import socket
import struct

import numpy as np
import pytest
from cell_support import LOOPBACK
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lfd_deburr.cell import egm, netft, wire
from lfd_deburr.cell.bridge import Bridge, BridgeConfig, PassLog
from lfd_deburr.cell.cycle import HOLD, RELEASE, STEP, PassState, compiled_cycle
from lfd_deburr.cell.frames import CorrectionFrame, WrenchToForces, rotation_zyx
from lfd_deburr.cell.rsi import SIM_RSI_CONFIG, SenEncoder, format_rob, parse_rsi_config
from lfd_deburr.control import DeflectionCompensator, Limits
from lfd_deburr.force_models import BayesForceModel, ForceTable, RBFForceModel

pytestmark = pytest.mark.skipif(not wire.COMPILED, reason="the compiled module is not built")
# (test_cell_wire.test_the_compiled_module_is_built fails a checkout where it should be)

DT = 0.004
KORR = tuple(f"RKorr.{a}" for a in "XYZABC")
SEN = SenEncoder("ImFree", [("RKorr", [(a, "DOUBLE", f"RKorr.{a}") for a in "XYZABC"])], {}, KORR)


@pytest.fixture(scope="module")
def tables():
    """Deflection and deviation tables: one force input; (Fn, Ft); with a predictive std."""
    rng = np.random.default_rng(4)
    fn = rng.uniform(3.0, 30.0, 300)
    ft = 0.35 * fn + rng.normal(0, 0.5, 300)
    z = fn / 290.0 + rng.normal(0, 0.002, 300)
    v = 0.01 * fn + rng.normal(0, 0.005, 300)
    one = (
        ForceTable(RBFForceModel().fit(fn[:, None], z)),
        ForceTable(RBFForceModel().fit(fn[:, None], v)),
    )
    X = np.c_[fn, ft]
    two = (ForceTable(RBFForceModel().fit(X, z)), ForceTable(RBFForceModel().fit(X, v)))
    bayes_model = BayesForceModel().fit(fn[:20, None] * 0.5, z[:20])  # sparse: std varies
    bayes = (ForceTable(bayes_model), ForceTable(RBFForceModel().fit(fn[:, None], v)))
    return {"one": one, "two": two, "bayes": bayes}


def bits(c) -> bytes:
    """A correction's exact bits (so -0.0 and 0.0 differ) and flags."""
    return struct.pack("<3dq", c[0], c[1], c[2], int(c[3]))


limits_st = st.one_of(
    st.just(Limits()),
    st.builds(
        Limits,
        max_dz=st.floats(0.01, 10.0),
        max_rate=st.floats(0.01, 100.0),
        max_dv=st.floats(0.01, 10.0),
        max_dv_rate=st.floats(0.01, 100.0),
        max_gap_cycles=st.integers(1, 20),
    ),
    st.just(Limits.unbounded()),
)
force_st = st.one_of(
    st.floats(-5.0, 60.0),  # below 0, in range, beyond it, past the 40 N force limit
    st.sampled_from([math.nan, math.inf, -math.inf, 0.0, 40.0, 39.999999]),
)
# a cycle: (mode, time step in nominal periods (0 and < 0: stale; > max_gap: a gap), fn, ft)
event_st = st.tuples(
    st.sampled_from([STEP] * 6 + [HOLD, RELEASE]),
    st.sampled_from([1.0, 1.0, 1.0, 0.5, 2.0, 0.0, -1.0, 30.0, 1e3]),
    force_st,
    force_st,
)
policy_st = st.fixed_dictionaries(
    {
        "kind": st.sampled_from(["one", "two", "bayes"]),
        "angular": st.booleans(),
        "tau_z": st.floats(0.005, 1.0),
        "alpha_z": st.floats(0.2, 5.0),
        "tau_v": st.floats(0.005, 1.0),
        "alpha_v": st.floats(0.2, 5.0),
        "tool_offset": st.one_of(
            st.just((0.0, 0.0)), st.tuples(st.floats(-300, 300), st.floats(-300, 300))
        ),
        "limits": limits_st,
    }
)


def make_policy(tables, p) -> DeflectionCompensator:
    z, v = tables[p["kind"]]
    return DeflectionCompensator(
        z,
        DT,
        tau_z=p["tau_z"],
        alpha_z=p["alpha_z"],
        deviation=v,
        tau_v=p["tau_v"],
        alpha_v=p["alpha_v"],
        tool_offset=p["tool_offset"],
        limits=p["limits"],
        angular=p["angular"],
    )


def twin(policy, frame=None, relative=False, forces=None, cpf=1e6, fd=-1):
    return compiled_cycle(
        policy,
        frame or CorrectionFrame(),
        forces or WrenchToForces(),
        cpf,
        (SEN.parts, SEN.order),
        relative,
        fd,
        0.012,
        0.1,
    )


@settings(
    max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(p=policy_st, events=st.lists(event_st, min_size=1, max_size=120))
def test_the_compiled_step_hold_and_release_are_the_policys_bit_for_bit(tables, p, events):
    policy = make_policy(tables, p)
    cycle = twin(policy)
    assert cycle is not None
    policy.reset()
    cycle.reset()
    t = 0.0
    for mode, step, fn, ft in events:
        t += step * DT
        if mode == HOLD:
            want, got = policy.hold(), cycle.hold()
        elif mode == RELEASE:
            want, got = policy.release(), cycle.release()
        else:
            want, got = policy.step_values(t, fn, ft), cycle.step(t, fn, ft)
        assert bits(got) == bits(want), (mode, t, fn, ft, want, got)
        assert cycle.correction == got
    assert struct.pack("<2d", *cycle.state) == struct.pack("<2d", *policy.state)


def test_a_non_number_is_invalid_input_as_in_python(tables):
    p = {"kind": "two", "angular": True, "tau_z": 0.05, "alpha_z": 1.0, "tau_v": 0.08}
    policy = make_policy(
        tables, {**p, "alpha_v": 1.0, "tool_offset": (40.0, 0.0), "limits": Limits()}
    )
    cycle = twin(policy)
    policy.step_values(0.0, 20.0, 5.0)
    cycle.step(0.0, 20.0, 5.0)
    assert bits(cycle.step(DT, "x", 1.0)) == bits(policy.step_values(DT, "x", 1.0))
    assert int(cycle.step(DT, None, 1.0)[3]) == 16  # invalid_input


rotation_st = st.tuples(st.floats(-180, 180), st.floats(-89, 89), st.floats(-180, 180))


@settings(max_examples=300, deadline=None)
@given(
    abc=rotation_st,
    tcp=st.sampled_from(["origin", "tip"]),
    offset=st.tuples(st.floats(-500, 500), st.floats(-500, 500)),
    c=st.tuples(st.floats(-1.0, 1.0), st.floats(-10.0, 10.0), st.floats(-1.0, 1.0)),
)
def test_the_compiled_frame_mapping_is_to_frame_bit_for_bit(tables, abc, tcp, offset, c):
    frame = CorrectionFrame(rotation_zyx(*abc), tcp, offset)
    policy = DeflectionCompensator(tables["one"][0], DT, 0.05, deviation=tables["one"][1])
    cycle = twin(policy, frame=frame)
    want = frame.to_frame(*c)
    assert struct.pack("<6d", *cycle.to_frame(*c)) == struct.pack("<6d", *want)


@settings(max_examples=200, deadline=None)
@given(
    abc=rotation_st,
    bias=st.tuples(*[st.floats(-50, 50)] * 6),
    mass=st.floats(0.0, 20.0),
    counts=st.tuples(*[st.integers(-(2**31), 2**31 - 1)] * 3),
    cpf=st.sampled_from([1e6, 1e5, 816.0, 1.0]),
)
def test_the_compiled_force_map_is_of_counts_bit_for_bit(tables, abc, bias, mass, counts, cpf):
    forces = WrenchToForces(rotation_zyx(*abc), bias, mass, (1.0, 2.0, 80.0))
    policy = DeflectionCompensator(tables["one"][0], DT, 0.05, deviation=tables["one"][1])
    cycle = twin(policy, forces=forces, cpf=cpf)
    want = forces.of_counts(cpf)(*counts)
    assert struct.pack("<2d", *cycle.forces(*counts)) == struct.pack("<2d", *want)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    p=policy_st,
    events=st.lists(event_st, min_size=1, max_size=80),
    relative=st.booleans(),
    abc=rotation_st,
    tcp=st.sampled_from(["origin", "tip"]),
)
def test_the_compiled_answer_is_pass_states_byte_for_byte(tables, p, events, relative, abc, tcp):
    frame = CorrectionFrame(rotation_zyx(*abc), tcp, (40.0, -120.0))
    python = PassState(
        make_policy(tables, p),
        frame.to_frame,
        lambda counter, _packet, out: SEN(counter, out),
        relative,
        {"tilt_dropped": 0},
    )
    cycle = twin(make_policy(tables, p), frame=frame, relative=relative)
    python.reset()
    cycle.reset()
    t, counter = 0.0, 7_000_000
    for mode, step, fn, ft in events:
        t += step * DT
        counter += 4
        assert cycle.answer(mode, counter, None, t, fn, ft) == python.answer(
            mode, counter, None, t, fn, ft
        )
        assert bits(cycle.correction) == bits(python.correction)


def test_only_a_plain_compensator_gets_a_compiled_twin(tables):
    from lfd_deburr.control import make_policy as by_name

    plain = DeflectionCompensator(tables["one"][0], DT, 0.05, deviation=tables["one"][1])
    assert twin(plain) is not None

    class Tweaked(DeflectionCompensator):  # a subclass may change the law: no twin
        pass

    assert twin(Tweaked(tables["one"][0], DT, 0.05, deviation=tables["one"][1])) is None
    assert twin(by_name("none", dt=DT)) is None


def test_bad_construction_is_refused_with_the_part_named(tables):
    values, n, scale, _ = tables["one"][0].tabulated()
    law = DeflectionCompensator(tables["one"][0], DT, 0.05, angular=False).law_constants()
    assert law["std_threshold"] == math.inf and law["angular"] == 0.0
    good = {
        "guard": (DT, DT),
        "law": law,
        "table_z": (values, n, scale, None, False),
        "table_v": None,
        "clamp": (1.0,) * 4,
        "frame": (0.0,) * 12,
        "forces": (0.0,) * 10,
        "parts": (b"", b""),
        "order": (),
        "relative": False,
        "fd": -1,
        "watchdog": (0.1, 0.2),
        "counting": (4, DT, 25, 1 / 256),
    }
    assert wire.Cycle(**good) is not None
    missing = {k: v for k, v in law.items() if k != "decay_z"}
    for bad, why in (
        ((0.0,) * 17, "a dict of named numbers"),  # positional: refused
        (missing, "no 'decay_z'"),
        ({**law, "gain": 1.0}, "a law parameter it does not know"),
        ({**law, "dt": 2 * DT}, "dt is not the guard's"),
    ):
        with pytest.raises((TypeError, ValueError), match=why):
            wire.Cycle(**{**good, "law": bad})
    for name, bad in (
        ("table_z", (values, n, scale, None, True)),  # one input's nodes as a 2-D table
        ("table_z", (values, n + 1, scale, None, False)),
        ("clamp", (1.0, math.nan, 1.0, 1.0)),
        ("guard", (DT, DT / 2)),
        ("order", (7,)),
        ("counting", (0, DT, 25, 1 / 256)),  # a counter that never advances
        ("counting", (4, 0.0, 25, 1 / 256)),
    ):
        with pytest.raises(ValueError, match=name if name != "order" else "frame value"):
            wire.Cycle(
                **{**good, name: bad, **({"parts": (b"", b"", b"")} if name == "order" else {})}
            )
    cycle = wire.Cycle(**good)
    with pytest.raises(TypeError, match="built once"):
        cycle.__init__(**good)


# ----------------------------------------------------------- a whole pass, both ways


def _bridge(tmp_path, tables, name, compiled, relative, controller, protocol="rsi"):
    z, v = tables["two"]
    policy = DeflectionCompensator(z, DT, 0.05, deviation=v, tool_offset=(40.0, 0.0))
    config = BridgeConfig(
        protocol,
        (LOOPBACK, 0),
        controller["ft"],
        dt=DT,
        relative=relative,
        frame=CorrectionFrame(rotation_zyx(10.0, -5.0, 180.0), "tip", (40.0, 0.0)),
        forces=WrenchToForces(rotation_zyx(0.0, 0.0, 30.0), (1.0, -2.0, 3.0, 0, 0, 0), 1.5),
        rsi=None
        if protocol == "egm"
        else parse_rsi_config(
            SIM_RSI_CONFIG.replace(b'HOLDON="1"', b'HOLDON="0"') if relative else SIM_RSI_CONFIG
        ),
        log_dir=tmp_path / name,
        compiled=compiled,
    )
    bridge = Bridge(config, policy)
    bridge.log = PassLog(config.log_dir, {}, flush_every=1)
    bridge._state.reset()
    return bridge


def _script(seed: int, ctrl_key: int, other_key: int, protocol: str = "rsi") -> list[tuple]:
    """One pass's reads as the bridge's reader returns them: packets every 4 ms with a
    record before each, and the faults — no record for a while (hold, release), repeated
    and skipped IPOCs, junk, packets from another address, foreign and short records;
    counters that jump far ahead once, run backwards once or step wrong, a controller that
    restarts its counter; records with a status bit, a repeated sequence or a saturated
    count."""
    rng = np.random.default_rng(seed)
    got, ipoc, now, last_record = [], 1_000_000, 100.0, None
    for k in range(700):
        now += DT
        ipoc += 4
        if rng.random() < 0.03:
            ipoc += 4 * int(rng.integers(1, 4))  # lost packets
        if k == 520:
            ipoc += 40_000_000  # the controller's counter restarts elsewhere: a resync
        sent_ipoc = ipoc
        if k % 113 == 50:
            sent_ipoc = ipoc + 4 * 10**9  # one packet far ahead
        elif k % 131 == 70:
            sent_ipoc = ipoc - 40  # one packet from the past
        elif k % 151 == 90 and protocol == "rsi":
            sent_ipoc = ipoc - 1  # not a multiple of the step
        fn = 20.0 + 8.0 * math.sin(k / 40.0) + rng.normal(0, 0.5)
        counts = (rng.normal(0, 2e6), fn * 1e6 + rng.normal(0, 1e5), -fn * 1e6)
        quiet = 200 <= k < 260 or 400 <= k < 403  # the sensor pauses: hold, then release
        sequence, status = k + 1, 0
        if k % 71 == 33:
            status = 0x80000FFF
        elif k % 83 == 41:
            sequence = k  # the last record's sequence again
        elif k % 101 == 60:
            counts = (counts[0], -(2**31), counts[2])  # a saturated gauge
        record = None if quiet else netft.encode_record(sequence, k, status, (*counts, 0, 0, 0))
        if record is not None:
            last_record = record
        foreign = 1 if k % 97 == 5 else 0
        wrong = 1 if k % 89 == 7 else 0
        if protocol == "rsi":
            data = format_rob(sent_ipoc, {"RIst": {"X": 1.0, "Y": 2.0}})
            junk, odd = (
                b"<Rob><IPOC>1\xc2\xb2</IPOC></Rob>",
                data.replace(b"<Rob", b"<!-- c --><Rob"),
            )
        else:  # seqno counts packets, tm the controller's ms clock (wrapping past 2**32)
            seqno = (sent_ipoc // 4) % 2**32
            data = egm.encode_robot(seqno, (ipoc - 1_000_000 + 2**32 - 1400) % 2**32)
            junk = b"\xff\xff\x01"
            odd = data + data[: data[1] + 2]  # the header twice: merged by the runtime
        source = ctrl_key
        if k % 50 == 20:
            data = junk  # from the controller
        elif k % 50 == 30:
            source = other_key  # a well-formed packet from elsewhere
        elif k % 50 == 40:
            data = odd  # well-formed, not canonical
        arrival = now + rng.uniform(0, 2e-4)
        ft_arrival = arrival - rng.uniform(1e-5, 1e-3) if record else -math.inf
        got.append(
            (data, source, arrival, record, ft_arrival, int(record is not None), foreign, wrong)
        )
        if k % 61 == 9:  # the controller repeats a packet
            got.append((data, source, arrival + 1e-4, None, -math.inf, 0, 0, 0))
    assert last_record is not None
    return got


@pytest.mark.parametrize(
    "protocol, relative",
    [("rsi", False), ("rsi", True), ("egm", False), ("egm", True)],
    ids=["rsi-absolute", "rsi-relative", "egm-absolute", "egm-relative"],
)
def test_a_pass_served_compiled_is_the_pass_served_in_python(tmp_path, tables, protocol, relative):
    ctrl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ctrl.bind((LOOPBACK, 0))
    sensor = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sensor.bind((LOOPBACK, 0))
    peers = {"ft": sensor.getsockname()}
    ctrl_key = wire.address_key(ctrl.getsockname())
    script = _script(5, ctrl_key, ctrl_key + 1, protocol)
    results = {}
    for compiled in (True, False):
        bridge = _bridge(tmp_path, tables, f"log-{compiled}", compiled, relative, peers, protocol)
        serve, fast, after_fast = bridge._compile_serve()
        assert (fast is not None) is compiled
        answers = []
        ctrl.setblocking(False)
        for got in script:
            row = fast(got) if fast is not None else None
            if row is None:
                serve(got, 0)
            else:
                after_fast(row)
            try:  # a loopback datagram is queued by the time sendto returns
                answers.append(ctrl.recv(4096))
            except BlockingIOError:
                answers.append(None)
        bridge.log.close({})
        log = (bridge.config.log_dir / "pass.csv").read_text().splitlines()
        # the answer and wire times are the columns that may differ
        results[compiled] = (
            answers,
            [line.rsplit(",", 2)[0] for line in log],
            dict(bridge.counters),
        )
        bridge.close()
    ctrl.close()
    sensor.close()
    (answers_c, log_c, counters_c), (answers_p, log_p, counters_p) = results[True], results[False]
    assert answers_c == answers_p
    assert sum(a is not None for a in answers_c) > 600
    assert log_c == log_p
    fast_cycles = counters_c.pop("compiled_cycles")
    assert counters_p.pop("compiled_cycles") == 0
    assert fast_cycles > 0.8 * counters_c["cycles"]  # the common cycle took the fast path
    for key in ("late_answers", "slow_work", "last_fn", "general_parser"):
        counters_c.pop(key), counters_p.pop(key)
    assert counters_c == counters_p
    assert counters_c["stale"] > 40 and counters_c["ramped"] > 0
    assert counters_c["repeated"] > 5 and counters_c["foreign"] > 10
    assert counters_c["malformed"] > 10 and counters_c["ft_malformed"] > 5
    assert counters_c["counter_jump"] >= 5 and counters_c["counter_old"] >= 4
    assert counters_c["counter_resync"] >= 1 and counters_c["sensor_error"] >= 15
    if protocol == "rsi":
        assert counters_c["counter_wrong"] >= 4
    # every held packet is answered but not a cycle; the log's time never runs backwards
    t = np.array([float(line.split(",")[1]) for line in log_c[1:]])
    assert len(t) == counters_c["cycles"] and np.all(np.diff(t) > 0)
    flags = np.array([int(line.split(",")[-1]) for line in log_c[1:]])
    assert np.count_nonzero(flags & 256) >= 15  # sensor_error while the records are bad


def test_serve_next_reads_and_answers_the_common_cycle_in_one_call(tmp_path, tables):
    ctrl = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ctrl.bind((LOOPBACK, 0))
    ctrl.settimeout(1.0)
    sensor = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sensor.bind((LOOPBACK, 0))
    bridge = _bridge(tmp_path, tables, "log", True, False, {"ft": sensor.getsockname()})
    serve, fast, after_fast = bridge._compile_serve()
    st_ = bridge._state
    ft_fd, ft_key = bridge.ft_sock.fileno(), wire.address_key(sensor.getsockname())
    assert st_.serve_next(0.01, ft_fd, ft_key) is None  # nothing came: a timeout
    ft_port = bridge.ft_sock.getsockname()
    for k, ipoc in enumerate((500, 504, 504, 508)):
        record = netft.encode_record(k + 1, k + 1, 0, (1e5, 2.2e7, -2.2e7, 0, 0, 0))
        sensor.sendto(record, ft_port)
        ctrl.sendto(format_rob(ipoc, {}), bridge.address)
        row, got = st_.serve_next(1.0, ft_fd, ft_key)
        if k in (0, 2):  # the first packet names the controller; a repeat: Python decides
            assert row is None and got[0] == format_rob(ipoc, {})
            assert got[1] == wire.address_key(ctrl.getsockname()) and got[3] == record
            serve(got, 0)
        else:  # the common cycle: answered before the call returned, the packet handed on
            assert got == format_rob(ipoc, {}) and row[0] == ipoc and row[5] == 1
            assert row[6] > 0.0 and row[7] >= row[6] and row[8] in (0, 1)
            after_fast(row, got)
        assert ctrl.recv(4096) == st_.last_answer
    assert bridge.counters["compiled_cycles"] == 2 and bridge.counters["repeated"] == 1
    bridge.log.close({})
    bridge.close()
    ctrl.close()
    sensor.close()


# ------------------------------------------------------------------------ EGM, compiled


def _robot_messages():
    """EgmRobot messages as controllers send them: any of the declared fields, values of
    every size, and undeclared fields (a newer controller's)."""
    pb = egm.pb
    u32 = st.integers(0, 2**32 - 1)
    double = st.floats(allow_nan=True, allow_infinity=True)

    @st.composite
    def build(draw):
        m = pb.EgmRobot()
        m.header.seqno = draw(u32)  # parse_robot demands a header with seqno
        if draw(st.booleans()):
            m.header.tm = draw(u32)
        m.header.mtype = draw(st.sampled_from([2, 2, 2, 0, 1, 3]))
        for part in (m.feedBack, m.planned):
            if draw(st.booleans()):
                part.cartesian.pos.x, part.cartesian.pos.y, part.cartesian.pos.z = (
                    draw(double) for _ in "xyz"
                )
            if draw(st.booleans()):
                q = part.cartesian.orient
                q.u0, q.u1, q.u2, q.u3 = (draw(double) for _ in "0123")
            if draw(st.booleans()):
                part.joints.joints.extend(draw(st.lists(double, max_size=7)))
            if draw(st.booleans()):
                part.time.sec, part.time.usec = draw(u32), draw(u32)
        if draw(st.booleans()):
            m.motorState.state = draw(st.sampled_from([0, 1, 2]))
        if draw(st.booleans()):
            m.mciState.state = draw(st.sampled_from([0, 1, 2, 3]))
        if draw(st.booleans()):
            m.mciConvergenceMet = draw(st.booleans())
        if draw(st.booleans()):
            m.measuredForce.force.extend(draw(st.lists(double, max_size=6)))
        data = m.SerializeToString()
        # undeclared fields (10: varint, 11: fixed64, 12: bytes, 13: fixed32)
        extra = draw(
            st.lists(
                st.sampled_from(
                    [b"\x50\x05", b"\x59" + b"\x01" * 8, b"\x62\x02ab", b"\x6d" + b"\x02" * 4]
                ),
                max_size=3,
            )
        )
        return data + b"".join(extra)

    return build()


def _runtime(data):
    try:
        msg = egm.parse_robot(data)
    except egm.EgmError:
        return None
    return msg.header.seqno, msg.header.tm


@settings(max_examples=400, deadline=None)
@given(data=_robot_messages())
def test_the_egm_recogniser_agrees_with_the_runtime_on_controller_messages(data):
    got = wire.scan_egm(data)
    want = _runtime(data)
    if want is not None and egm.parse_robot(data).header.mtype == 2:
        assert got == want  # every well-formed DATA message is recognised, same values
    else:
        assert got is None


@settings(max_examples=1500, deadline=None)
@given(
    data=_robot_messages(),
    cuts=st.lists(
        st.tuples(st.integers(0, 400), st.integers(0, 255), st.integers(0, 2)),
        min_size=1,
        max_size=4,
    ),
)
def test_the_egm_recogniser_never_accepts_what_the_runtime_refuses(data, cuts):
    b = bytearray(data)
    for at, value, how in cuts:  # overwrite, insert, or cut a byte
        at = at % (len(b) + 1)
        if how == 0 and at < len(b):
            b[at] = value
        elif how == 1:
            b.insert(at, value)
        else:
            del b[at : at + 1]
    got = wire.scan_egm(bytes(b))
    if got is not None:
        assert got == _runtime(bytes(b))  # accepted: the runtime gives the same header


def test_the_fake_controllers_egm_messages_are_recognised():
    for k in (0, 1, 2**31, 2**32 - 1):
        data = egm.encode_robot(k, k ^ 0x5A5A, (1.0, -2.0, 3.5), force=(1.0, 2.0, 30.0, 0, 0, 0))
        assert wire.scan_egm(data) == (k, k ^ 0x5A5A)
    for bad in (b"", b"\x0a\x02\x08\x01", egm.encode_robot(1, 2)[:-3], b"\x0b\x0c"):
        assert wire.scan_egm(bad) is None  # no mtype DATA; truncated; a group


@settings(max_examples=300, deadline=None)
@given(
    seqno=st.integers(0, 2**40),
    tm=st.integers(0, 2**40),
    values=st.tuples(*[st.floats(allow_nan=True, allow_infinity=True)] * 6),
)
def test_the_compiled_egm_answer_is_encode_sensors_bytes(seqno, tm, values):
    pos, eul = values[:3], values[3:]
    assert wire.render_egm(seqno, tm, *pos, *eul) == egm.encode_sensor(seqno, tm, pos, eul)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(p=policy_st, events=st.lists(event_st, min_size=1, max_size=60), relative=st.booleans())
def test_the_compiled_egm_answer_is_pass_states(tables, p, events, relative):
    frame = CorrectionFrame(rotation_zyx(5.0, 10.0, 170.0), "tip", (40.0, -120.0))
    python = PassState(
        make_policy(tables, p),
        frame.to_frame,
        lambda c, packet, out: egm.encode_sensor(
            c, packet.header.tm, out[:3], (out[5], out[4], out[3])
        ),
        relative,
        {"tilt_dropped": 0},
    )
    cycle = compiled_cycle(
        make_policy(tables, p),
        frame,
        WrenchToForces(),
        1e6,
        None,  # EGM
        relative,
        -1,
        0.012,
        0.1,
    )
    python.reset()
    cycle.reset()
    t = 0.0
    for k, (mode, step, fn, ft) in enumerate(events):
        t += step * DT
        packet = egm.parse_robot(egm.encode_robot(k + 1, (k * 4 + 2**32 - 8) % 2**32))
        assert cycle.answer(mode, k + 1, packet, t, fn, ft) == python.answer(
            mode, k + 1, packet, t, fn, ft
        )
