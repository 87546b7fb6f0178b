"""Start-up refusals of the bridge: a cell whose RSI configuration the controller would run
differently from the bridge (ONLYSEND, another PORT), and numbers from outside that only
look like numbers (Unicode digits)."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from lfd_app.cli import app
from lfd_deburr.cell.bridge import BridgeConfig, parse_address
from lfd_deburr.cell.rsi import SIM_RSI_CONFIG, parse_rsi_config
from lfd_deburr.errors import InputError

runner = CliRunner()
LOOPBACK = "127.0.0.1"
#: str.isdigit() and int() accept these; the wire and the command line must not
UNICODE_DIGITS = ["4915²", "٤٩١٥٢", "４９１５２", "49152①", "1²"]


def _rsi(xml: bytes = SIM_RSI_CONFIG, source: str = "RSI_EthernetConfig.xml"):
    return parse_rsi_config(xml, source)


def _config(rsi, port: int = 49152, relative: bool = False) -> BridgeConfig:
    return BridgeConfig("rsi", (LOOPBACK, port), (LOOPBACK, 49152), relative=relative, rsi=rsi)


def test_the_sim_config_on_its_own_port_is_accepted():
    config = _config(_rsi())
    assert config.rsi.port == 49152 and config.rsi.onlysend is False


@pytest.mark.parametrize("value", ["TRUE", "true", "True"])
def test_onlysend_true_is_refused_naming_the_element_and_the_fix(value):
    xml = SIM_RSI_CONFIG.replace(b"<ONLYSEND>FALSE", f"<ONLYSEND>{value}".encode())
    rsi = _rsi(xml)
    assert rsi.onlysend is True
    for relative in (False, True):  # whatever the mode: no answer would ever be read
        holdon = b'HOLDON="0"' if relative else b'HOLDON="1"'
        with pytest.raises(InputError) as err:
            _config(_rsi(xml.replace(b'HOLDON="1"', holdon)), relative=relative)
        assert err.value.field == "RSI_EthernetConfig.xml:ONLYSEND"
        assert "<ONLYSEND>FALSE</ONLYSEND>" in str(err.value)


def test_onlysend_absent_or_false_is_served_and_garbage_is_refused():
    assert _rsi(SIM_RSI_CONFIG.replace(b"<ONLYSEND>FALSE</ONLYSEND>", b"")).onlysend is False
    with pytest.raises(InputError) as err:
        _rsi(SIM_RSI_CONFIG.replace(b"<ONLYSEND>FALSE", b"<ONLYSEND>maybe"))
    assert err.value.field == "RSI_EthernetConfig.xml:ONLYSEND"


def test_a_port_other_than_the_robots_is_refused_naming_both():
    with pytest.raises(InputError) as err:
        _config(_rsi(), port=49153)
    assert err.value.field == "RSI_EthernetConfig.xml:PORT"
    text = str(err.value)
    assert "49152" in text and "49153" in text and "<PORT>49153</PORT>" in text
    # the same configuration on the port it names is served
    _config(_rsi(), port=49152)


@pytest.mark.parametrize("port", [*UNICODE_DIGITS, "0", "65536", "-1", "", "4.9e4", "0x10"])
def test_a_port_that_is_not_an_ascii_number_1_to_65535_is_refused(port):
    xml = SIM_RSI_CONFIG.replace(b"<PORT>49152</PORT>", f"<PORT>{port}</PORT>".encode())
    with pytest.raises(InputError) as err:
        _rsi(xml)
    assert err.value.field == "RSI_EthernetConfig.xml:PORT"


@pytest.mark.parametrize("port", UNICODE_DIGITS)
def test_parse_address_takes_ascii_ports_only(port):
    assert parse_address("rsi://10.0.0.2:49152", "rsi") == ("10.0.0.2", 49152)
    with pytest.raises(InputError) as err:
        parse_address(f"rsi://10.0.0.2:{port}", "rsi", None, "--robot")
    assert err.value.field == "--robot"


def _bridge(*args: str):
    return runner.invoke(app, ["bridge", "--ft", f"netft://{LOOPBACK}:1", *args])


def test_the_command_refuses_a_port_mismatch_before_it_listens(tmp_path):
    config = tmp_path / "RSI_EthernetConfig.xml"
    config.write_bytes(SIM_RSI_CONFIG)
    result = _bridge(
        "--robot", f"rsi://{LOOPBACK}:49153", "--rsi-config", str(config), "--policy", "none"
    )
    assert result.exit_code == 2
    assert result.stderr.startswith("error: RSI_EthernetConfig.xml:PORT")
    assert len(result.stderr.strip().splitlines()) == 1


def test_the_command_refuses_onlysend(tmp_path):
    config = tmp_path / "RSI_EthernetConfig.xml"
    config.write_bytes(SIM_RSI_CONFIG.replace(b"<ONLYSEND>FALSE", b"<ONLYSEND>TRUE"))
    result = _bridge(
        "--robot", f"rsi://{LOOPBACK}:49152", "--rsi-config", str(config), "--policy", "none"
    )
    assert result.exit_code == 2
    assert result.stderr.startswith("error: RSI_EthernetConfig.xml:ONLYSEND")


@pytest.mark.parametrize("digits", UNICODE_DIGITS)
def test_command_line_numbers_from_outside_are_ascii_only(tmp_path, digits):
    result = _bridge("--robot", f"egm://{LOOPBACK}:{digits}", "--policy", "none")
    assert result.exit_code == 2 and "error: --robot" in result.stderr
    result = _bridge(
        "--robot", f"egm://{LOOPBACK}:49152", "--policy", "none", "--limits", f"max_dz={digits}"
    )
    assert result.exit_code == 2 and "error: --limits:max_dz" in result.stderr
    result = runner.invoke(app, ["cell-sim", "--bridge", f"{LOOPBACK}:{digits}"])
    assert result.exit_code == 2 and "error: --bridge" in result.stderr
    result = runner.invoke(app, ["cell-sim", "--ft-listen", f"{LOOPBACK}:{digits}"])
    assert result.exit_code == 2 and "error: --ft-listen" in result.stderr


@pytest.mark.parametrize("law", ["tde-ivf", "nac", "ifbic", "svf", "torque-impedance"])
def test_a_joint_torque_law_is_refused_saying_why(law):
    """[5]'s laws command a joint torque: the bridge, which sends pose corrections, refuses
    them by name and reason before it listens (docs/design.md §5)."""
    result = _bridge("--robot", f"egm://{LOOPBACK}:49152", "--policy", law)
    assert result.exit_code == 2
    line = result.stderr.strip()
    assert len(line.splitlines()) == 1 and line.startswith(f"error: --policy: {law!r}")
    assert "joint-torque law" in line and "use policy 'impedance'" in line
