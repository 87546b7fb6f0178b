"""Cell bridge codecs: RSI XML and configuration, EGM protobuf, Net F/T RDT, frames."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lfd_deburr.cell import egm, netft, rsi
from lfd_deburr.cell.frames import CorrectionFrame, WrenchToForces, euler_zyx, rotation_zyx
from lfd_deburr.errors import InputError

# -- RSI packets --------------------------------------------------------------------------


def test_rob_round_trip_and_sen_answer():
    data = rsi.format_rob(
        1234568,
        {"RIst": {"X": 1.5, "Y": -2.0, "Z": 3.25, "A": 0.0, "B": 0.0, "C": 0.0}, "Delay": {"D": 0}},
    )
    packet = rsi.parse_rob(data)
    assert packet.ipoc == 1234568 and packet.type == "KUKA"
    assert packet.value("RIst.Z") == 3.25
    config = rsi.parse_rsi_config(rsi.SIM_RSI_CONFIG)
    values = {e.tag: 0 for e in config.receive} | {"DEF_EStr": 'a<b&"c"', "RKorr.Z": -0.0123}
    answer = rsi.format_sen(config.sentype, packet.ipoc, values, config.layout())
    tag, attrs, kids = rsi.parse_xml(answer)
    assert tag == "Sen" and attrs == {"Type": "LfdDeburr"}
    children = {k[0]: k for k in kids}
    assert children["IPOC"][2] == "1234568"
    assert children["RKorr"][1]["Z"] == "-0.012300"
    assert children["EStr"][2] == 'a<b&"c"'  # escaped on the wire, the same text back
    assert list(children) == ["EStr", "RKorr", "DiO", "IPOC"]  # the configuration's order


KORR = tuple(f"RKorr.{a}" for a in "XYZABC")
finite_or_not = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=60, deadline=None)
@given(
    korr=st.lists(finite_or_not, min_size=6, max_size=6),
    ipoc=st.integers(0, 2**64 - 1),
    text=st.text(max_size=12),
    dio=st.integers(-(2**31), 2**31 - 1),
)
def test_compiled_sen_encoder_writes_format_sens_bytes(korr, ipoc, text, dio):
    config = rsi.parse_rsi_config(rsi.SIM_RSI_CONFIG)
    values = {e.tag: 0 for e in config.receive} | {"DEF_EStr": text + "{0}", "DiO": dio}
    encoder = rsi.SenEncoder(config.sentype, config.layout(), values, KORR)
    want = rsi.format_sen(config.sentype, ipoc, values | dict(zip(KORR, korr)), config.layout())
    assert encoder(ipoc, korr) == want


def test_parse_rob_equals_the_general_parser():
    data = (
        b'<Rob Type="KUKA"><RIst X="1.5" Y="-2" /><Txt>  a &amp; b </Txt>'
        b"<Deep><In>9</In>x</Deep><IPOC>42</IPOC></Rob>"
    )
    packet = rsi.parse_rob(data)
    tag, attrs, kids = rsi.parse_xml(data, max_depth=3)
    assert (packet.type, packet.ipoc) == (attrs["Type"], 42)
    assert packet.elements == {k[0]: (k[1], k[2]) for k in kids}


BILLION_LAUGHS = (
    b'<?xml version="1.0"?><!DOCTYPE Rob [<!ENTITY a "aaaaaaaaaa">'
    b'<!ENTITY b "&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;">]><Rob><IPOC>1</IPOC>'
    b"<X>&b;</X></Rob>"
)
EXTERNAL = (
    b'<?xml version="1.0"?><!DOCTYPE Rob [<!ENTITY x SYSTEM "file:///etc/passwd">]>'
    b"<Rob><IPOC>1</IPOC><X>&x;</X></Rob>"
)


@pytest.mark.parametrize(
    "data",
    [
        b"",
        b"<Rob><IPOC>12</IPOC>",  # truncated
        b"<Rob Type='KUKA'><IPOC>12</IPOC></Rob",  # truncated in the last tag
        b"\x00\xff\x10garbage",
        b'<Sen Type="x"><IPOC>1</IPOC></Sen>',  # a foreign (answer) packet
        b"<Rob><RIst X='1'/></Rob>",  # no IPOC
        b"<Rob><IPOC>-3</IPOC></Rob>",
        b"<Rob><IPOC>1e3</IPOC></Rob>",
        b"<Rob><IPOC>99999999999999999999999</IPOC></Rob>",
        BILLION_LAUGHS,
        EXTERNAL,
        b"<?xml-stylesheet href='x'?><Rob><IPOC>1</IPOC></Rob>",
        b"<Rob><a><b><c><d>1</d></c></b></a><IPOC>1</IPOC></Rob>",  # nested too deep
        b"<Rob><IPOC>1</IPOC></Rob>" + b" " * rsi.MAX_PACKET,  # oversize
        b"<Rob><IPOC>&undefined;</IPOC></Rob>",
    ],
)
def test_malformed_or_foreign_rob_is_refused(data):
    with pytest.raises(rsi.RsiError):
        rsi.parse_rob(data)


# -- RSI configuration --------------------------------------------------------------------


def _config(receive: str, sentype: str = "ImFree") -> bytes:
    return (
        f"<ROOT><CONFIG><IP_NUMBER>127.0.0.1</IP_NUMBER><PORT>49152</PORT>"
        f"<SENTYPE>{sentype}</SENTYPE></CONFIG><SEND><ELEMENTS>"
        f'<ELEMENT TAG="DEF_RIst" TYPE="DOUBLE" INDX="INTERNAL" /></ELEMENTS></SEND>'
        f"<RECEIVE><ELEMENTS>{receive}</ELEMENTS></RECEIVE></ROOT>"
    ).encode()


def _korr(holdon: str = "1", axes="XYZABC", type_="DOUBLE") -> str:
    return "".join(
        f'<ELEMENT TAG="RKorr.{a}" TYPE="{type_}" INDX="{i}" HOLDON="{holdon}" />'
        for i, a in enumerate(axes, 1)
    )


def test_sim_config_is_served():
    config = rsi.parse_rsi_config(rsi.SIM_RSI_CONFIG)
    assert config.sentype == "LfdDeburr" and config.port == 49152
    assert set(config.correction_elements()) == set("XYZABC")
    config.check(relative=False)


def test_config_without_correction_element_is_refused():
    config = rsi.parse_rsi_config(_config('<ELEMENT TAG="DiO" TYPE="LONG" INDX="7" />'), "c.xml")
    with pytest.raises(InputError, match="no correction element") as err:
        config.check(relative=False)
    assert err.value.field == "c.xml:RECEIVE"


def test_unknown_type_is_refused_naming_the_element():
    with pytest.raises(InputError, match="unknown TYPE 'FLOAT'") as err:
        rsi.parse_rsi_config(
            _config(_korr() + '<ELEMENT TAG="Foo" TYPE="FLOAT" INDX="8" />'), "c.xml"
        )
    assert err.value.field == "c.xml:Foo"


def test_absolute_with_holdon_0_is_refused_with_the_reason():
    config = rsi.parse_rsi_config(_config(_korr("0")), "c.xml")
    with pytest.raises(InputError, match="jumps back") as err:
        config.check(relative=False)
    assert err.value.field == "c.xml:RKorr.X"
    config.check(relative=True)  # relative corrections: a late packet adds nothing


def test_relative_with_holdon_1_is_refused():
    config = rsi.parse_rsi_config(_config(_korr("1")), "c.xml")
    with pytest.raises(InputError, match="increment again"):
        config.check(relative=True)


def test_missing_axis_the_frame_needs_is_refused():
    config = rsi.parse_rsi_config(_config(_korr("1", axes="XYZ")), "c.xml")
    config.check(relative=False, needed_axes=("X", "Z"))  # a frame that needs no rotation
    needed = CorrectionFrame().needed_axes()  # dv needs a rotation: B
    with pytest.raises(InputError, match="missing") as err:
        config.check(relative=False, needed_axes=needed)
    assert err.value.field == "c.xml:RKorr.B"


def test_config_doctype_and_missing_parts_are_refused():
    with pytest.raises(InputError, match="DTD"):
        rsi.parse_rsi_config(b"<!DOCTYPE ROOT []>" + _config(_korr()))
    with pytest.raises(InputError, match="SENTYPE"):
        rsi.parse_rsi_config(_config(_korr(), sentype=""))
    with pytest.raises(InputError, match="RECEIVE"):
        rsi.parse_rsi_config(b"<ROOT><CONFIG><SENTYPE>x</SENTYPE></CONFIG></ROOT>")
    with pytest.raises(InputError, match="HOLDON"):
        rsi.parse_rsi_config(_config(_korr("2")))


# -- RSI force elements (--ft robot) ------------------------------------------------------


def _send_config(*elements) -> rsi.RsiConfig:
    from cell_support import with_send_elements

    return rsi.parse_rsi_config(with_send_elements(rsi.SIM_RSI_CONFIG, *elements), "c.xml")


def test_force_map_reads_the_controllers_elements():
    fmap = rsi.RsiForceMap.from_mapping(
        {
            "fn": "AnIn.a1",
            "ft": "ForceT",
            "fn_counts_per_n": 409.6,
            "fn_offset": 100.0,
            "ft_counts_per_n": -50,
        }
    )
    config = _send_config(("AnIn.a1", "DOUBLE"), ("ForceT", "LONG"))
    fmap.check(config)
    # the fake controller writes the elements, the bridge reads them back
    data = rsi.format_rob(7, {"RIst": {"X": 0.0}, **fmap.elements(21.5, 3.0)})
    assert b'<AnIn a1="8906.400000" />' in data and b"<ForceT>-150.000000</ForceT>" in data
    assert fmap.read(rsi.parse_rob(data)) == pytest.approx((21.5, 3.0))
    # a raw value: (counts − offset) / counts per N
    packet = rsi.parse_rob(b'<Rob><AnIn a1="509.6" /><ForceT>-100</ForceT><IPOC>1</IPOC></Rob>')
    assert fmap.read(packet) == pytest.approx((1.0, 2.0))
    # only fn: ft reads 0
    only = rsi.RsiForceMap("AnIn.a1")
    assert only.read(packet) == (509.6, 0.0)


@pytest.mark.parametrize(
    "packet",
    [
        b"<Rob><IPOC>1</IPOC></Rob>",  # the element is missing
        b'<Rob><AnIn a2="1" /><IPOC>1</IPOC></Rob>',  # the attribute is missing
        b'<Rob><AnIn a1="x" /><IPOC>1</IPOC></Rob>',  # not a number
        b'<Rob><AnIn a1="nan" /><IPOC>1</IPOC></Rob>',  # not finite
    ],
)
def test_force_map_refuses_a_packet_without_a_usable_force(packet):
    with pytest.raises(rsi.RsiError):
        rsi.RsiForceMap("AnIn.a1").read(rsi.parse_rob(packet))


def test_force_element_the_controller_does_not_send_is_refused_naming_it():
    config = _send_config(("AnIn.a1", "DOUBLE"))
    with pytest.raises(InputError, match="does not send") as err:
        rsi.RsiForceMap("AnIn.a1", "AnIn.a2").check(config)
    assert err.value.field == "c.xml:AnIn.a2"
    with pytest.raises(InputError, match="not a number") as err:
        rsi.RsiForceMap("Name").check(_send_config(("Name", "STRING")))
    assert err.value.field == "c.xml:Name"
    # RSI would write AnIn.1 as an attribute named "1": no XML packet can carry it
    with pytest.raises(InputError, match="not an XML name") as err:
        rsi.RsiForceMap("AnIn.1").check(_send_config(("AnIn.1", "DOUBLE")))
    assert err.value.field == "c.xml:AnIn.1"


@pytest.mark.parametrize(
    ("table", "key"),
    [
        ({}, "fn"),
        ({"fn": ""}, "fn"),
        ({"fn": "A.b", "fn_counts_per_n": 0}, "fn_counts_per_n"),
        ({"fn": "A.b", "ft_offset": "x"}, "ft_offset"),
        ({"fn": "A.b", "fn_offset": float("inf")}, "fn_offset"),
        ({"fn": "A.b", "scale": 1}, "scale"),
    ],
)
def test_force_map_table_errors_name_the_key(table, key):
    with pytest.raises(InputError) as err:
        rsi.RsiForceMap.from_mapping(table, "cell.toml:rsi.force")
    assert err.value.field == f"cell.toml:rsi.force.{key}"


# -- EGM --------------------------------------------------------------------------------------


def test_egm_robot_round_trip_and_abb_field_numbers():
    data = egm.encode_robot(7, 28, pos=(1.0, 2.0, 3.0), force=(1, 2, 3, 4, 5, 6))
    msg = egm.parse_robot(data)
    assert (msg.header.seqno, msg.header.tm, msg.header.mtype) == (7, 28, 2)
    assert list(msg.measuredForce.force) == [1, 2, 3, 4, 5, 6]
    # EgmRobot.header is field 1 (length-delimited: 0x0a); EgmHeader: seqno 1 (0x08),
    # tm 2 (0x10), mtype 3 (0x18) = DATA (2)
    assert data.startswith(bytes([0x0A, 6, 0x08, 7, 0x10, 28, 0x18, 2]))
    assert bytes([0x4A]) in data  # measuredForce is field 9


# Every field the bridge declares: (message, field) -> (number, type, label), as in ABB's
# egm.proto "sensor interface V1.1" (ros-industrial/abb_libegm, proto/egm.proto).
_D, _U32, _U64, _BOOL, _ENUM, _MSG = "double", "uint32", "uint64", "bool", "enum", "message"
ABB_FIELDS = {
    "EgmHeader": {"seqno": (1, _U32, "opt"), "tm": (2, _U32, "opt"), "mtype": (3, _ENUM, "opt")},
    "EgmCartesian": {"x": (1, _D, "req"), "y": (2, _D, "req"), "z": (3, _D, "req")},
    "EgmQuaternion": {
        "u0": (1, _D, "req"),
        "u1": (2, _D, "req"),
        "u2": (3, _D, "req"),
        "u3": (4, _D, "req"),
    },
    "EgmEuler": {"x": (1, _D, "req"), "y": (2, _D, "req"), "z": (3, _D, "req")},
    "EgmClock": {"sec": (1, _U64, "req"), "usec": (2, _U64, "req")},
    "EgmPose": {"pos": (1, _MSG, "opt"), "orient": (2, _MSG, "opt"), "euler": (3, _MSG, "opt")},
    "EgmJoints": {"joints": (1, _D, "rep")},
    "EgmPlanned": {
        "joints": (1, _MSG, "opt"),
        "cartesian": (2, _MSG, "opt"),
        "externalJoints": (3, _MSG, "opt"),
        "time": (4, _MSG, "opt"),
    },
    "EgmPathCorr": {"pos": (1, _MSG, "req"), "age": (2, _U32, "req")},
    "EgmFeedBack": {
        "joints": (1, _MSG, "opt"),
        "cartesian": (2, _MSG, "opt"),
        "externalJoints": (3, _MSG, "opt"),
        "time": (4, _MSG, "opt"),
    },
    "EgmMotorState": {"state": (1, _ENUM, "req")},
    "EgmMCIState": {"state": (1, _ENUM, "req")},
    "EgmMeasuredForce": {"force": (1, _D, "rep")},
    "EgmRobot": {
        "header": (1, _MSG, "opt"),
        "feedBack": (2, _MSG, "opt"),
        "planned": (3, _MSG, "opt"),
        "motorState": (4, _MSG, "opt"),
        "mciState": (5, _MSG, "opt"),
        "mciConvergenceMet": (6, _BOOL, "opt"),
        "measuredForce": (9, _MSG, "opt"),
    },
    "EgmSensor": {"header": (1, _MSG, "opt"), "planned": (2, _MSG, "opt")},
    "EgmSensorPathCorr": {"header": (1, _MSG, "opt"), "pathCorr": (2, _MSG, "opt")},
}
ABB_ENUMS = {
    "MessageType": {
        "MSGTYPE_UNDEFINED": 0,
        "MSGTYPE_COMMAND": 1,
        "MSGTYPE_DATA": 2,
        "MSGTYPE_CORRECTION": 3,
        "MSGTYPE_PATH_CORRECTION": 4,
    },
    "MotorStateType": {"MOTORS_UNDEFINED": 0, "MOTORS_ON": 1, "MOTORS_OFF": 2},
    "MCIStateType": {"MCI_UNDEFINED": 0, "MCI_ERROR": 1, "MCI_STOPPED": 2, "MCI_RUNNING": 3},
}


def test_egm_field_numbers_and_types_are_abbs():
    from google.protobuf.descriptor import FieldDescriptor as F

    types = {
        F.TYPE_DOUBLE: _D,
        F.TYPE_UINT32: _U32,
        F.TYPE_UINT64: _U64,
        F.TYPE_BOOL: _BOOL,
        F.TYPE_ENUM: _ENUM,
        F.TYPE_MESSAGE: _MSG,
    }
    file = egm.pb.DESCRIPTOR
    assert file.package == "abb.egm"  # the full names ABB's tools expect
    assert set(file.message_types_by_name) == set(ABB_FIELDS)
    enums = {}
    for name, fields in ABB_FIELDS.items():
        message = file.message_types_by_name[name]
        declared = {}
        for f in message.fields:
            label = "rep" if f.is_repeated else ("req" if f.is_required else "opt")
            declared[f.name] = (f.number, types[f.type], label)
        assert declared == fields, name
        for enum in message.enum_types:
            enums[enum.name] = {v.name: v.number for v in enum.values}
    assert enums == ABB_ENUMS
    # the nested message types too (a pose where ABB has a pose, ...)
    robot = file.message_types_by_name["EgmRobot"]
    assert robot.fields_by_name["measuredForce"].message_type.name == "EgmMeasuredForce"
    assert (
        file.message_types_by_name["EgmPathCorr"].fields_by_name["pos"].message_type.name
        == "EgmCartesian"
    )


def test_egm_measured_force_is_field_1_of_its_message():
    # ABB: EgmMeasuredForce { repeated double force = 1; } — packed or not, a controller's
    # bytes parse into the six values
    raw = b"".join(struct.pack("<Bd", 0x09, v) for v in (1.0, 2.0, 3.0, 4.0, 5.0, 6.0))
    header = bytes([0x0A, 6, 0x08, 7, 0x10, 28, 0x18, 2])
    data = header + bytes([0x4A, len(raw)]) + raw  # EgmRobot.measuredForce (9), unpacked
    assert list(egm.parse_robot(data).measuredForce.force) == [1, 2, 3, 4, 5, 6]
    packed = struct.pack("<6d", 1, 2, 3, 4, 5, 6)
    data = header + bytes([0x4A, len(packed) + 2, 0x0A, len(packed)]) + packed
    assert list(egm.parse_robot(data).measuredForce.force) == [1, 2, 3, 4, 5, 6]


def test_egm_sensor_wire_layout():
    data = egm.encode_sensor(7, 28, (0.5, 0.0, -0.25), (0.0, -0.3, 0.0))
    msg = egm.parse_sensor(data)
    c = msg.planned.cartesian
    assert (msg.header.seqno, msg.header.mtype) == (7, 3)
    assert (c.pos.x, c.pos.z, c.euler.y) == (0.5, -0.25, -0.3)
    # EgmSensor: header field 1, planned field 2 (0x12); EgmPlanned.cartesian field 2 (0x12);
    # EgmPose.pos field 1 (0x0a) of 27 bytes: three doubles x 1, y 2, z 3 (0x09, 0x11, 0x19)
    header = bytes([0x0A, 6, 0x08, 7, 0x10, 28, 0x18, 3])
    assert data.startswith(header)
    rest = data[len(header) :]
    assert rest[0] == 0x12 and rest[2] == 0x12 and rest[4] == 0x0A and rest[5] == 27
    assert rest[6] == 0x09 and struct.unpack("<d", rest[7:15])[0] == 0.5


def test_egm_path_correction_round_trip_and_wire_layout():
    data = egm.encode_path_correction(7, 28, (0.5, -1.0, 0.25), 3.7)
    msg = egm.parse_path_correction(data)
    assert (msg.header.seqno, msg.header.tm, msg.header.mtype) == (7, 28, 4)
    p = msg.pathCorr
    assert (p.pos.x, p.pos.y, p.pos.z, p.age) == (0.5, -1.0, 0.25, 3)
    # EgmSensorPathCorr: header 1, pathCorr 2 (0x12); EgmPathCorr: pos 1 (0x0a, 27 bytes:
    # x 0x09, y 0x11, z 0x19), age 2 (varint: 0x10)
    header = bytes([0x0A, 6, 0x08, 7, 0x10, 28, 0x18, 4])
    assert data.startswith(header)
    rest = data[len(header) :]
    assert (rest[0], rest[2], rest[3], rest[4]) == (0x12, 0x0A, 27, 0x09)
    assert struct.unpack("<d", rest[5:13])[0] == 0.5
    assert rest[31:] == bytes([0x10, 3])
    # the pose answer is not a path correction, nor the other way round
    with pytest.raises(egm.EgmError):
        egm.parse_path_correction(egm.encode_sensor(7, 28, (0, 0, 0), (0, 0, 0)))
    with pytest.raises(egm.EgmError):
        egm.parse_sensor(data)
    # ages: none yet (infinite) is the oldest the field holds; negative and NaN clamp
    age = egm.parse_path_correction
    assert age(egm.encode_path_correction(1, 2, (0, 0, 0), math.inf)).pathCorr.age == 2**32 - 1
    assert age(egm.encode_path_correction(1, 2, (0, 0, 0), -5)).pathCorr.age == 0
    assert age(egm.encode_path_correction(1, 2, (math.nan, 0, 0), 1)).pathCorr.pos.x == 0.0


@pytest.mark.parametrize(
    "data",
    [
        b"",  # parses as an empty message: no header
        egm.encode_robot(7, 28)[:-3],  # truncated
        b"\xff\xff\xff\xff\xff",
        egm.encode_sensor(1, 2, (0, 0, 0), (0, 0, 0)),  # a sensor message: mtype CORRECTION
        b"<Rob><IPOC>1</IPOC></Rob>",  # an RSI packet on the EGM port
        bytes([0x0A, 2, 0x10, 5]),  # a header without seqno
    ],
)
def test_malformed_or_foreign_egm_is_refused(data):
    with pytest.raises(egm.EgmError):
        egm.parse_robot(data)


def test_egm_non_finite_never_reaches_the_wire():
    msg = egm.parse_sensor(egm.encode_sensor(1, 2, (math.nan, math.inf, 1.0), (0, 0, 0)))
    assert (msg.planned.cartesian.pos.x, msg.planned.cartesian.pos.y) == (0.0, 0.0)


# -- Net F/T RDT ---------------------------------------------------------------------------


def test_rdt_request_bytes():
    assert netft.encode_request(netft.CMD_START) == bytes.fromhex("1234000200000000")
    assert netft.encode_request(netft.CMD_BIAS, 0) == bytes.fromhex("1234004200000000")
    assert netft.decode_request(bytes.fromhex("1234000000000005")) == (netft.CMD_STOP, 5)


def test_rdt_record_round_trip_and_scale():
    data = netft.encode_record(10, 20, 0, (1_000_000, -2_500_000, 21_000_000, 1, 2, 3))
    assert len(data) == 36 and data[:4] == b"\x00\x00\x00\x0a"
    rec = netft.decode_record(data)
    assert (rec.rdt_sequence, rec.ft_sequence, rec.status) == (10, 20, 0)
    assert rec.wrench(1e6, 1e6)[:3] == (1.0, -2.5, 21.0)
    saturated = netft.decode_record(netft.encode_record(0, 0, 0, (1e12, -1e12, 0, 0, 0, 0)))
    assert saturated.counts[:2] == (2**31 - 1, -(2**31))


@pytest.mark.parametrize("data", [b"", b"\x12\x34\x00\x02", bytes(35), bytes(37), bytes(8)])
def test_malformed_rdt_is_refused(data):
    with pytest.raises(netft.RdtError):
        netft.decode_record(data)
    if len(data) != 8 or data[:2] != b"\x12\x34":
        with pytest.raises(netft.RdtError):
            netft.decode_request(data)


# -- frames ---------------------------------------------------------------------------------


def test_known_tilt_and_offset_give_the_expected_rkorr():
    # tool tip 40 mm across the cut from the rotation origin; the controller's TCP is the
    # tip; tilt +0.5 deg (from +x toward +z: a rotation of -0.5 deg about +y)
    frame = CorrectionFrame(tcp="tip", tool_offset=(40.0, 0.0))
    x, y, z, a, b, c = frame.to_frame(-0.1, 0.5, 0.0)
    s = math.sin(math.radians(0.5))
    assert b == pytest.approx(-0.5) and a == pytest.approx(0.0) and c == pytest.approx(0.0)
    # the rotation about the origin lifts the tip by 40 sin(0.5°) and pulls it in x
    assert z == pytest.approx(-0.1 + 40.0 * s)
    assert x == pytest.approx(-40.0 * (1 - math.cos(math.radians(0.5))))
    assert y == 0.0
    # the TCP at the origin: the correction as it is
    assert CorrectionFrame().to_frame(-0.1, 0.5, 0.02)[:3] == pytest.approx((0.02, 0.0, -0.1))
    # DMP-AL's own dx keeps the tip in place: then the tip moves only by dz
    from lfd_deburr.control.compensator import tip_compensation

    keep_x, keep_z = tip_compensation(0.5, 40.0, 0.0)
    x, _, z, *_ = frame.to_frame(-0.1 + keep_z, 0.5, keep_x)
    assert (x, z) == pytest.approx((0.0, -0.1))


def test_base_frame_rotated_workpiece():
    # the workpiece's feed y runs along base -x, its normal along base +z
    # (to_workpiece maps base points into the process frame)
    r_bp = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # process→base
    t = np.eye(4)
    t[:3, :3] = r_bp.T
    frame = CorrectionFrame.base_from_workpiece(t)
    x, y, z, a, b, c = frame.to_frame(-0.2, 0.3, 0.05)
    assert (x, y, z) == pytest.approx((0.0, 0.05, -0.2))  # process x is base +y
    # the tilt is about process +y = base -x: a rotation of +0.3 deg about base x
    assert (a, b, c) == pytest.approx((0.0, 0.0, 0.3))
    assert frame.from_frame(x, y, z, a, b, c) == pytest.approx((-0.2, 0.3, 0.05))
    assert set(frame.needed_axes()) == {"Y", "Z", "C"}  # nothing moves along base x


def test_euler_round_trip_and_frame_inverse():
    r = rotation_zyx(10.0, -20.0, 30.0)
    assert euler_zyx(r) == pytest.approx((10.0, -20.0, 30.0))
    tilted = CorrectionFrame(rotation_zyx(15.0, 5.0, -7.0), tcp="tip", tool_offset=(35, 12))
    for dz, dv, dx in [(0.0, 0.0, 0.0), (-0.1, 0.3, 0.01), (0.2, -1.5, -0.3)]:
        assert tilted.from_frame(*tilted.to_frame(dz, dv, dx)) == pytest.approx((dz, dv, dx))


def test_wrench_to_forces_equals_the_calibration_package():
    from calibration.ft import process_forces_from_raw
    from calibration.profile import default_profile

    rot = rotation_zyx(0.0, 0.0, 180.0)  # sensor mounted upside down
    profile = default_profile().updated(
        ft_sensor={
            "rotation_to_process": rot.tolist(),
            "bias": [0.5, -0.2, 1.0, 0.01, 0.0, -0.02],
            "tool_mass": 1.2,
            "tool_com": [0.0, 3.0, 40.0],
        }
    )
    down = (0.0, 0.0, 1.0)  # gravity in the (upside-down) sensor frame
    convert = WrenchToForces(rot, profile.ft_sensor.bias, 1.2, (0.0, 3.0, 40.0), down)
    wrench = np.array([1.0, 7.0, -30.0, 0.1, 0.2, 0.3])
    assert convert(wrench.tolist()) == pytest.approx(process_forces_from_raw(wrench, down, profile))


def test_fast_to_frame_equals_the_matrix_pose():
    frames = [
        CorrectionFrame(),
        CorrectionFrame(rotation_zyx(15.0, 5.0, -7.0), "tip", (35, 12)),
        CorrectionFrame(rotation_zyx(-120.0, 40.0, 170.0), "origin", (0, 0)),
    ]
    for frame in frames:
        for dz, dv, dx in [(0.0, 0.0, 0.0), (-0.1, 0.3, 0.01), (0.2, -1.5, -0.3)]:
            rot, t = frame.pose(dz, dv, dx)
            assert frame.to_frame(dz, dv, dx) == pytest.approx((*t, *euler_zyx(rot)), abs=1e-12)
