"""The bridge's compiled wire work (``lfd_deburr/cell/_wire.c``) against what it stands for:
the RSI recogniser against expat (``rsi.parse_rob``), the renderer against
``rsi.SenEncoder``, and the datagram reader against its Python twin on real loopback
sockets."""

from __future__ import annotations

import math
import socket
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lfd_deburr.cell import netft, wire
from lfd_deburr.cell.rsi import (
    SIM_RSI_CONFIG,
    RsiError,
    SenEncoder,
    format_rob,
    parse_rob,
    parse_rsi_config,
)

KORR = tuple(f"RKorr.{a}" for a in "XYZABC")


def test_the_compiled_module_is_built():
    # the install (scripts/setup.sh → pip install -e .) compiles it; the bridge's answer
    # time depends on it, so a checkout where it is missing must fail here, not run slowly
    assert wire.COMPILED, "lfd_deburr.cell._wire is not built: run scripts/setup.sh"
    assert wire.scan_rob is not wire._scan_rob_unbuilt
    assert wire.render is not wire._render_python


def test_pure_python_switch_forces_every_twin():
    """``LFD_PURE_PYTHON=1`` (the switch the Python path is measured and tested with):
    the built module is left unused, so every read, recogniser, renderer and the pass's
    state are the Python twins; without it the same install uses the compiled ones."""
    import os
    import subprocess
    import sys

    probe = (
        "import socket; from lfd_deburr.cell import wire; "
        "s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); "
        "print(wire.COMPILED, wire.Cycle is None, wire.scan_rob is wire._scan_rob_unbuilt, "
        "wire.render is wire._render_python, wire.Datagrams(s).compiled)"
    )

    def run(**env):
        out = subprocess.run(
            [sys.executable, "-c", probe],
            env={**os.environ, **env},
            capture_output=True,
            text=True,
            check=True,
            timeout=120,
        )
        return out.stdout.split()

    assert run(LFD_PURE_PYTHON="1") == ["False", "True", "True", "True", "False"]
    assert run(LFD_PURE_PYTHON="0") == ["True", "False", "False", "False", "True"]


# -- the RSI recogniser ---------------------------------------------------------------------

NAMES = st.sampled_from(["RIst", "RSol", "AIPos", "Delay", "DiL", "AnIn", "Tech.C1", "a_b-c"])
ATTR = st.sampled_from(["X", "Y", "Z", "A1", "a1", "D", "o_1"])
VALUE = st.one_of(
    st.floats(allow_nan=False, allow_infinity=False, width=32).map(lambda v: f"{v:.6f}"),
    st.text(alphabet="0123456789.-+eE abc", max_size=12),
)
WS = st.sampled_from(["", " ", "\n", "\t", "  \n "])


@st.composite
def rob_packets(draw) -> bytes:
    """Canonical and near-canonical controller packets (always ASCII, always well-formed)."""
    parts = [draw(WS), '<Rob Type="KUKA"', draw(WS), ">"]
    for _ in range(draw(st.integers(0, 6))):
        name = draw(NAMES)
        parts.append(draw(WS))
        if draw(st.booleans()):
            attrs = draw(st.dictionaries(ATTR, VALUE, max_size=4))
            quote = draw(st.sampled_from(['"', "'"]))
            inner = "".join(f" {k}{draw(WS)}={draw(WS)}{quote}{v}{quote}" for k, v in attrs.items())
            parts.append(f"<{name}{inner}{draw(WS)}/>")
        else:
            parts.append(f"<{name}>{draw(VALUE)}</{name}{draw(WS)}>")
    ipoc = draw(st.one_of(st.integers(0, 10**7), st.integers(0, 2**64 - 1)))
    parts.append(f"{draw(WS)}<IPOC>{draw(WS)}{ipoc}{draw(WS)}</IPOC>{draw(WS)}</Rob>{draw(WS)}")
    return "".join(parts).encode("ascii")


def _general(data: bytes, tags: tuple):
    """What the general parser makes of a packet, in scan_rob's terms (None: an error)."""
    try:
        packet = parse_rob(data)
    except RsiError:
        return None
    if not tags:
        return packet.ipoc
    try:
        return packet.ipoc, tuple(packet.text(t) for t in tags)
    except KeyError:
        return None


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(rob_packets())
def test_canonical_packets_are_recognised_as_expat_reads_them(data):
    general = _general(data, ())
    assert general is not None  # the strategy makes well-formed packets
    assert wire.scan_rob(data) == general


@settings(max_examples=300, deadline=None)
@given(
    rob_packets(),
    st.lists(st.sampled_from(["AnIn.a1", "DiL", "RIst.X", "Delay.D"]), min_size=1, max_size=3),
)
def test_captured_texts_are_the_general_parsers(data, tags):
    tags = tuple(tags)
    got = wire.scan_rob(data, tags)
    # None only where the general parser finds a tag missing (or, never here, an error)
    assert got == _general(data, tags) or (got is None and _general(data, tags) is None)


MUTATIONS = st.one_of(
    st.tuples(st.just("insert"), st.integers(0, 400), st.binary(min_size=1, max_size=4)),
    st.tuples(st.just("delete"), st.integers(0, 400), st.integers(1, 8)),
    st.tuples(st.just("replace"), st.integers(0, 400), st.binary(min_size=1, max_size=1)),
)


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(rob_packets(), st.lists(MUTATIONS, min_size=1, max_size=3))
def test_a_mutated_packet_is_never_accepted_where_expat_refuses_it(data, mutations):
    for kind, at, arg in mutations:
        at = min(at, len(data))
        if kind == "insert":
            data = data[:at] + arg + data[at:]
        elif kind == "delete":
            data = data[:at] + data[at + arg :]
        else:
            data = data[:at] + arg + data[at + 1 :]
    got = wire.scan_rob(data)
    if got is not None:  # recognised: exactly what expat reads
        assert got == _general(data, ())


@pytest.mark.parametrize(
    "data",
    [
        b"<Rob><IPOC>1",
        b"\x00" * 50,
        b'<!DOCTYPE x [<!ENTITY a "1">]><Rob><IPOC>&a;</IPOC></Rob>',
        b"<Sen Type='x'><IPOC>5</IPOC></Sen>",
        b"<Rob><IPOC>18446744073709551616</IPOC></Rob>",  # 2**64
        b"<Rob><IPOC>-1</IPOC></Rob>",
        b"<Rob><IPOC></IPOC></Rob>",
        b"<Rob><IPOC>1</IPOC></Rob><Rob/>",
        b'<Rob><RIst X="1" X="2"/><IPOC>1</IPOC></Rob>',
        b'<Rob><RIst X="1"Y="2"/><IPOC>1</IPOC></Rob>',
        b"<Rob><A><B>1</B></A><IPOC>1</IPOC></Rob>",  # a grandchild: expat's call
        b"<Rob><IPOC>1</IPOC></Bob>",
        b"<Rob><!-- c --><IPOC>1</IPOC></Rob>",
        b"<?xml version='1.0'?><Rob><IPOC>7</IPOC></Rob>",
        "<Rob><DiL>é</DiL><IPOC>7</IPOC></Rob>".encode(),
        b"<Rob>\r\n<IPOC>7</IPOC></Rob>",
        b"<Rob><IPOC>7</IPOC></Rob>" + b" " * 9000,  # over MAX_PACKET
    ],
)
def test_what_the_recogniser_leaves_to_the_general_parser(data):
    assert wire.scan_rob(data) is None
    assert wire.scan_rob(data, ("DiL",)) is None


def test_the_recogniser_refuses_bad_arguments_cleanly():
    with pytest.raises(TypeError):
        wire.scan_rob("not bytes")
    with pytest.raises(TypeError):
        wire.scan_rob(b"<Rob/>", ["a list"])
    with pytest.raises(ValueError):
        wire.scan_rob(b"<Rob/>", ("a",) * 9)
    assert wire.scan_rob(memoryview(format_rob(5, {}))) == 5  # any buffer


# -- the RSI answer ---------------------------------------------------------------------------

CONFIG = parse_rsi_config(SIM_RSI_CONFIG)
NUMBERS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 5e-7, -5e-7, 1e300, -1e-300, 2.5e-6, 0.0000125]),
)


@settings(max_examples=500, deadline=None)
@given(st.lists(NUMBERS, min_size=6, max_size=6), st.integers(0, 2**64 - 1))
def test_rendered_answer_is_the_encoders_byte_for_byte(values, ipoc):
    values = tuple(values)
    values_of = {e.tag: ("" if e.type == "STRING" else 0) for e in CONFIG.receive}
    dynamic = tuple(t for t in KORR if t in values_of)
    sen = SenEncoder(CONFIG.sentype, CONFIG.layout(), values_of, dynamic)
    index = [KORR.index(t) for t in dynamic]
    order = tuple(index[j] for j in sen.order)
    expected = sen(ipoc, [values[i] for i in index])
    assert wire.render(sen.parts, values, order, ipoc) == expected
    assert wire._render_python(sen.parts, values, order, ipoc) == expected
    assert b"nan" not in expected and b"inf" not in expected


def _near_ties(k: int, ulps: int) -> float:
    """A number within a few ulps of k + 0.5 millionths (where rounding is decided)."""
    v = (k + 0.5) / 1e6
    for _ in range(abs(ulps)):
        v = math.nextafter(v, math.inf if ulps > 0 else -math.inf)
    return v


@settings(max_examples=3000, deadline=None)
@given(
    st.one_of(
        st.floats(-1000.0, 1000.0),
        st.floats(-2e-6, 2e-6),
        st.builds(_near_ties, st.integers(-(10**9), 10**9), st.integers(-3, 3)),
        st.floats(-1e12, 1e12),
    )
)
def test_each_number_is_written_as_python_formats_it(v):
    parts = (b"", b"|", b"")
    assert wire.render(parts, (v,), (0,), 0) == f"{v:.6f}|0".encode()


def test_render_orders_and_escapes_as_the_template_says():
    # a configuration listing the correction out of X..C order, and a STRING to escape
    layout = [
        ("Tech", [("", "STRING", "Tech")]),
        ("RKorr", [("Z", "DOUBLE", "RKorr.Z"), ("X", "DOUBLE", "RKorr.X")]),
    ]
    sen = SenEncoder(
        'a"b', layout, {"Tech": "<&>", "RKorr.Z": 0, "RKorr.X": 0}, ("RKorr.X", "RKorr.Z")
    )
    assert sen.order == (1, 0)
    got = wire.render(sen.parts, (1.0, 2.0), sen.order, 42)
    assert got == sen(42, [1.0, 2.0])
    assert (
        got
        == b'<Sen Type="a&quot;b"><Tech>&lt;&amp;&gt;</Tech><RKorr Z="2.000000" X="1.000000" /><IPOC>42</IPOC></Sen>'
    )


def test_render_refuses_bad_arguments_cleanly():
    parts = (b"<a>", b"</a><IPOC>", b"</IPOC>")
    with pytest.raises(ValueError):
        wire.render(parts, (1.0,), (0, 0), 1)  # parts do not fit the order
    with pytest.raises(IndexError):
        wire.render(parts, (1.0,), (3,), 1)
    with pytest.raises(OverflowError):
        wire.render(parts, (1.0,), (0,), -1)
    with pytest.raises(TypeError):
        wire.render(parts, ("x",), (0,), 1)
    with pytest.raises(TypeError):
        wire.render(list(parts), (1.0,), (0,), 1)
    assert wire.render(parts, (1.0,), (0,), 7) == b"<a>1.000000</a><IPOC>7</IPOC>"


# -- datagrams ---------------------------------------------------------------------------------


def _udp(stamped: bool = True) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    if stamped:
        s.setsockopt(socket.SOL_SOCKET, wire.SO_TIMESTAMPNS, 1)
        # Linux turns arrival stamping on through deferred work when the first socket asks
        # for it; a datagram arriving before that is stamped when read instead
        time.sleep(0.05)
    return s


def test_address_keys_round_trip():
    for addr in [("127.0.0.1", 1), ("10.1.2.3", 65535), ("0.0.0.0", 0)]:
        assert wire.key_address(wire.address_key(addr)) == addr


@pytest.mark.parametrize("stamped", [True, False], ids=["stamped", "unstamped"])
@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "python"])
def test_recv_reads_one_datagram_with_its_arrival(compiled, stamped):
    receiver, sender = _udp(stamped), _udp(False)
    reader = wire.Datagrams(receiver, compiled)
    try:
        assert reader.stamped is stamped
        t0 = time.monotonic()
        assert reader.recv(0.02) is None  # timeout
        assert time.monotonic() - t0 >= 0.015
        before = time.monotonic()
        sender.sendto(b"one", receiver.getsockname())
        sender.sendto(b"two", receiver.getsockname())
        time.sleep(0.02)
        data, key, arrived = reader.recv(1.0)
        assert (data, wire.key_address(key)) == (b"one", sender.getsockname())
        # the kernel's stamp: when it came, not when it was read 20 ms later
        assert before <= arrived <= time.monotonic()
        if stamped:
            assert arrived < time.monotonic() - 0.015
        assert reader.recv(0.5)[0] == b"two"
    finally:
        receiver.close()
        sender.close()


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "python"])
def test_drain_keeps_the_newest_record_and_counts_the_rest(compiled):
    receiver, sensor, intruder = _udp(), _udp(False), _udp(False)
    reader = wire.Datagrams(receiver, compiled)
    key = wire.address_key(sensor.getsockname())
    try:
        assert reader.drain_newest(key, netft.RECORD_SIZE) == (None, -math.inf, 0, 0, 0)
        before = time.monotonic()
        for k in range(5):
            sensor.sendto(netft.encode_record(k, k, 0, (0, 0, k, 0, 0, 0)), receiver.getsockname())
        sensor.sendto(b"short", receiver.getsockname())
        intruder.sendto(netft.encode_record(9, 9, 0, (0, 0, 99, 0, 0, 0)), receiver.getsockname())
        time.sleep(0.02)
        newest, arrived, n_ok, n_foreign, n_wrong = reader.drain_newest(key, netft.RECORD_SIZE)
        assert (n_ok, n_foreign, n_wrong) == (5, 1, 1)
        assert netft.decode_force_counts(newest) == (0, 0, 4)  # the last of the sensor's
        assert before <= arrived < time.monotonic() - 0.015
        assert reader.drain_newest(key, netft.RECORD_SIZE)[2] == 0  # drained
    finally:
        for s in (receiver, sensor, intruder):
            s.close()


def test_compiled_reads_refuse_bad_arguments_cleanly():
    s = _udp()
    try:
        from lfd_deburr.cell import _wire

        with pytest.raises(ValueError):
            _wire.recv_cycle(-1, 0.0, 100, -1, 0, 36)
        with pytest.raises(ValueError):
            _wire.recv_cycle(s.fileno(), 0.0, 0, -1, 0, 36)
        with pytest.raises(ValueError):
            _wire.recv_cycle(s.fileno(), 0.0, 100, 2**40, 0, 36)
        with pytest.raises(ValueError):
            _wire.drain_newest(s.fileno(), 0, 5000)
        closed = _udp()
        fd = closed.fileno()
        closed.close()
        # a closed descriptor is an OSError (EBADF), not a crash
        with pytest.raises(OSError):
            _wire.recv_cycle(fd, 0.01, 100, -1, 0, 36)
        assert _wire.drain_newest(fd, 0, 36)[2] == 0  # nothing to read from it
    finally:
        s.close()


@pytest.mark.parametrize("with_ft", [True, False], ids=["netft", "no-sensor"])
def test_one_cycles_reads_are_the_same_compiled_and_in_python(with_ft):
    robot, ft, controller, sensor = _udp(), _udp(), _udp(False), _udp(False)
    key = wire.address_key(sensor.getsockname())
    readers = {
        compiled: wire.cycle_reader(
            wire.Datagrams(robot, compiled),
            wire.Datagrams(ft, compiled) if with_ft else None,
            key,
            netft.RECORD_SIZE,
        )
        for compiled in (True, False)
    }
    try:
        got = {}
        for compiled, read in readers.items():
            assert read(0.01) is None  # no controller packet: nothing drained either
            for k in range(3):
                sensor.sendto(netft.encode_record(k, k, 0, (k, 0, 0, 0, 0, 0)), ft.getsockname())
            sensor.sendto(b"x" * 10, ft.getsockname())
            controller.sendto(b"<Rob/>", robot.getsockname())
            time.sleep(0.02)
            got[compiled] = read(1.0)
            assert got[compiled][2] < time.monotonic() - 0.015  # the packet's own stamp
            if with_ft:
                assert got[compiled][4] < time.monotonic() - 0.015
        for g in got.values():
            assert g[0] == b"<Rob/>" and wire.key_address(g[1]) == controller.getsockname()
        same = [(g[0], g[1], g[3], g[5], g[6], g[7]) for g in got.values()]
        assert same[0] == same[1]
        expected = (netft.encode_record(2, 2, 0, (2, 0, 0, 0, 0, 0)), 3, 0, 1)
        assert same[0][2:] == (expected if with_ft else (None, 0, 0, 0))
    finally:
        for s in (robot, ft, controller, sensor):
            s.close()
