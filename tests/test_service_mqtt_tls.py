"""The plant-floor events over TLS with a broker login (service/events.py, docs/deploy.md):
a real mosquitto on a free port that takes TLS only (a certificate of the test's own CA)
and only the users of its password file. With the right CA and credentials the service
publishes; with a wrong password or a CA that did not sign the broker's certificate it
says so (log and ``GET /v1/health``), keeps every event in the outbox, and delivers them
in order once the broker accepts it or the service is started with the right settings; a
plain ``mqtt://`` URL to the TLS listener, and a certificate naming another address, are
said as such."""

from __future__ import annotations

import logging

import httpx
import pytest
from plant_support import (
    MOSQUITTO,
    MOSQUITTO_PASSWD,
    Authority,
    Broker,
    Subscriber,
    close_session,
    once,
    open_session,
    outbox_rows,
    steps,
    wait_until,
)
from service_support import ThreadServer

SITE = "tls-site"
USER, PASSWORD = "lfd-cell", "s3cret-of-the-cell"
MES = ("mes", "mes-password")

pytestmark = pytest.mark.skipif(
    not (MOSQUITTO.exists() and MOSQUITTO_PASSWD.exists()),
    reason="mosquitto (and mosquitto_passwd) are installed by scripts/setup.sh --test",
)


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    folder = tmp_path_factory.mktemp("pki")
    return Authority(folder, "plant"), Authority(folder, "rogue")


@pytest.fixture(scope="module")
def broker(pki, tmp_path_factory):
    plant, _rogue = pki
    cert, key = plant.server("127.0.0.1")
    b = Broker(
        tmp_path_factory.mktemp("mosquitto-tls"),
        tls=(plant.ca_file, cert, key),
        users={USER: PASSWORD, MES[0]: MES[1]},
    ).start()
    yield b
    b.stop()


@pytest.fixture
def mes(broker, pki):
    """The plant's subscriber: over TLS, logged in."""
    sub = Subscriber(broker.port, f"lfd/{SITE}/#", ca_file=pki[0].ca_file, user=MES)
    yield sub
    sub.close()


def _server(folder, broker, **mqtt) -> ThreadServer:
    return ThreadServer(
        folder,
        mqtt_url=f"mqtts://127.0.0.1:{broker.port}",
        mqtt_site=SITE,
        job_warm_up=False,
        **mqtt,
    ).start()


def _mqtt_health(server) -> dict:
    r = httpx.get(f"{server.base}/v1/health", timeout=30)
    assert r.status_code == 200, r.text  # a broker away is not the service degraded
    return r.json()["mqtt"]


def _a_session(server, cell: str) -> str:
    """A short session on ``cell``: opened, running, closed, idle (4 events)."""
    session = open_session(server.base, cell)
    steps(server.base, session["id"], range(1, 6))
    close_session(server.base, session["id"])
    return session["id"]


def _of_cell(messages, cell: str) -> list:
    """The messages of ``cell`` (event ids are each server's: other cells' retained states
    may carry the same ids)."""
    return [m for m in messages if m[0].startswith(f"lfd/{SITE}/{cell}/")]


def _url(server) -> str:
    return server.app.state.lfd.settings.url


def test_publishes_over_tls_with_its_credentials(broker, pki, mes, tmp_path):
    plant, _ = pki
    server = _server(
        tmp_path / "srv",
        broker,
        mqtt_username=USER,
        mqtt_password=PASSWORD,
        mqtt_ca_file=str(plant.ca_file),
    )
    try:
        sid = _a_session(server, "cell-tls")
        got = mes.wait(lambda ms: len(_of_cell(ms, "cell-tls")) == 4, "the session's events")
        ours = [m for _, m, _ in _of_cell(got, "cell-tls")]
        assert [m["type"] for m in ours] == ["session/opened", "state", "session/closed", "state"]
        assert [m["state"] for m in ours if m["type"] == "state"] == ["running", "idle"]
        assert ours[0]["session_id"] == sid and ours[0]["site"] == SITE
        health = wait_until(lambda: _mqtt_health(server)["connected"] or None, "connected")
        assert health is True
        status = _mqtt_health(server)
        assert status["reason"] is None and status["published"] >= 4
        assert outbox_rows(_url(server)) == 0
    finally:
        server.stop()


def test_a_refused_login_keeps_the_events_until_the_broker_takes_it(
    broker, pki, mes, tmp_path, caplog
):
    plant, _ = pki
    caplog.set_level(logging.WARNING, logger="service.events")
    server = _server(
        tmp_path / "srv",
        broker,
        mqtt_username=USER,
        mqtt_password="not-the-password",
        mqtt_ca_file=str(plant.ca_file),
    )
    try:
        first = _a_session(server, "cell-login")
        second = _a_session(server, "cell-login")
        status = wait_until(lambda: _mqtt_health(server)["reason"], "a reason in health")
        assert "refused the login" in status and f"LFD_MQTT_USERNAME={USER!r}" in status
        assert "LFD_MQTT_PASSWORD" in status
        assert _mqtt_health(server)["connected"] is False
        # every event waits: opened, running, closed, idle of each session
        assert outbox_rows(_url(server)) == 8
        assert not [m for t, m, _ in mes.messages if "/cell-login/" in t]
        # said once, not at every retry
        refusals = [r for r in caplog.records if "refused the login" in r.getMessage()]
        assert len(refusals) == 1, [r.getMessage() for r in refusals]
        assert "events wait in the outbox" in refusals[0].getMessage()
        # the broker's users change (this password is now the cell's): the service's own
        # retries get in and deliver every event, in order
        broker.set_users({USER: "not-the-password", MES[0]: MES[1]})
        broker.reload()
        got = mes.wait(lambda ms: len(once(_of_cell(ms, "cell-login"))) == 8, "the 8 events")
        ours = [m for _, m, _ in once(_of_cell(got, "cell-login"))]
        assert [(m["type"], m.get("session_id")) for m in ours if m["type"] != "state"] == [
            ("session/opened", first),
            ("session/closed", first),
            ("session/opened", second),
            ("session/closed", second),
        ]
        ids = [m["event_id"] for m in ours]
        assert ids == sorted(ids), ids
        wait_until(lambda: outbox_rows(_url(server)) == 0, "an empty outbox")
        status = _mqtt_health(server)
        assert status["connected"] is True and status["reason"] is None
        assert any("reached again" in r.getMessage() for r in caplog.records)
    finally:
        server.stop()
        broker.set_users({USER: PASSWORD, MES[0]: MES[1]})
        broker.reload()


def test_an_untrusted_broker_certificate_keeps_the_events_for_the_next_start(
    broker, pki, mes, tmp_path
):
    plant, rogue = pki
    folder = tmp_path / "srv"
    wrong = _server(
        folder,
        broker,
        mqtt_username=USER,
        mqtt_password=PASSWORD,
        mqtt_ca_file=str(rogue.ca_file),  # did not sign the broker's certificate
    )
    try:
        sid = _a_session(wrong, "cell-ca")
        status = wait_until(lambda: _mqtt_health(wrong)["reason"], "a reason in health")
        assert "not trusted by LFD_MQTT_CA_FILE" in status and str(rogue.ca_file) in status
        assert "certificate" in status
        assert outbox_rows(_url(wrong)) == 4
        url = _url(wrong)
    finally:
        wrong.stop()
    assert outbox_rows(url) == 4  # kept across the stop: nothing was sent, nothing lost
    assert not [m for t, m, _ in mes.messages if "/cell-ca/" in t]
    right = _server(
        folder,
        broker,
        mqtt_username=USER,
        mqtt_password=PASSWORD,
        mqtt_ca_file=str(plant.ca_file),
    )
    try:
        got = mes.wait(lambda ms: len(once(_of_cell(ms, "cell-ca"))) == 4, "the kept events")
        ours = [m for _, m, _ in once(_of_cell(got, "cell-ca"))]
        assert [m["type"] for m in ours] == ["session/opened", "state", "session/closed", "state"]
        assert all(m["session_id"] == sid for m in ours if m["type"].startswith("session/"))
        wait_until(lambda: outbox_rows(url) == 0, "an empty outbox")
    finally:
        right.stop()


def test_a_plain_url_to_a_tls_broker_and_a_certificate_of_another_host_are_named(
    broker, pki, tmp_path
):
    plant, _ = pki
    plain = ThreadServer(
        tmp_path / "plain",
        mqtt_url=f"mqtt://127.0.0.1:{broker.port}",  # the listener speaks TLS only
        mqtt_site=SITE,
        mqtt_username=USER,
        mqtt_password=PASSWORD,
        job_warm_up=False,
    ).start()
    try:
        _a_session(plain, "cell-plain")
        reason = wait_until(lambda: _mqtt_health(plain)["reason"], "a reason in health")
        assert "no CONNACK" in reason and "mqtts://" in reason
        assert outbox_rows(_url(plain)) == 4
    finally:
        plain.stop()
    # a broker whose certificate (of the right CA) names another address
    cert, key = plant.server("127.0.0.2")
    (tmp_path / "other-broker").mkdir()
    other = Broker(
        tmp_path / "other-broker", tls=(plant.ca_file, cert, key), users={USER: PASSWORD}
    ).start()
    server = None
    try:
        server = _server(
            tmp_path / "srv",
            other,
            mqtt_username=USER,
            mqtt_password=PASSWORD,
            mqtt_ca_file=str(plant.ca_file),
        )
        _a_session(server, "cell-host")
        reason = wait_until(lambda: _mqtt_health(server)["reason"], "a reason in health")
        assert "does not name '127.0.0.1'" in reason, reason
        assert outbox_rows(_url(server)) == 4
    finally:
        if server is not None:
            server.stop()
        other.stop()
