"""What the plant-floor tests share (MQTT: tests/test_service_mqtt.py,
tests/test_service_mqtt_tls.py; OPC UA: tests/test_service_opcua.py; both:
tests/test_service_plant.py): a real mosquitto on a free port (plain, or TLS with a
password file), a collecting subscriber, a throwaway CA, asyncua's client over
Basic256Sha256, and the REST calls that make a cell's events."""

from __future__ import annotations

import asyncio
import datetime as dt
import getpass
import ipaddress
import json
import signal
import socket
import ssl
import subprocess
import threading
import time
from pathlib import Path

import httpx
from service_support import auth, free_port

MOSQUITTO = Path("/usr/sbin/mosquitto")
MOSQUITTO_PASSWD = Path("/usr/bin/mosquitto_passwd")
#: a deadline a machine ten times slower than this one still meets (s)
DEADLINE_S = 60.0


# -- a throwaway certificate authority -----------------------------------------------------
class Authority:
    """A CA (RSA 2048, one day) that signs server certificates for 127.0.0.1/localhost,
    written as PEM files in ``folder``."""

    def __init__(self, folder: Path, name: str):
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import rsa
        from cryptography.x509.oid import NameOID

        self.folder, self.name = folder, name
        self.key = rsa.generate_private_key(public_exponent=65537, key_size=2048)
        self.subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"{name} test CA")])
        now = dt.datetime.now(dt.UTC)
        self.cert = (
            x509.CertificateBuilder()
            .subject_name(self.subject)
            .issuer_name(self.subject)
            .public_key(self.key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=1))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(
                x509.KeyUsage(
                    digital_signature=True,
                    content_commitment=False,
                    key_encipherment=False,
                    data_encipherment=False,
                    key_agreement=False,
                    key_cert_sign=True,
                    crl_sign=True,
                    encipher_only=False,
                    decipher_only=False,
                ),
                critical=True,
            )
            .sign(self.key, hashes.SHA256())
        )
        self.ca_file = self._write(f"{name}-ca.pem", self.cert)

    def _write(self, filename: str, cert, key=None) -> Path:
        from cryptography.hazmat.primitives import serialization

        path = self.folder / filename
        if key is None:
            path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        else:
            path.write_bytes(
                key.private_bytes(
                    serialization.Encoding.PEM,
                    serialization.PrivateFormat.TraditionalOpenSSL,
                    serialization.NoEncryption(),
                )
            )
            path.chmod(0o600)
        return path

    def server(self, host: str = "127.0.0.1") -> tuple[Path, Path]:
        """A server certificate for ``host`` (and localhost) and its key: (cert, key)."""
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import rsa
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

        key = rsa.generate_private_key(public_exponent=65537, key_size=2048)
        now = dt.datetime.now(dt.UTC)
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, host)]))
            .issuer_name(self.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=1))
            .add_extension(
                x509.SubjectAlternativeName(
                    [x509.IPAddress(ipaddress.ip_address(host)), x509.DNSName("localhost")]
                ),
                critical=False,
            )
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .sign(self.key, hashes.SHA256())
        )
        return (
            self._write(f"{self.name}-server-{host}.pem", cert),
            self._write(f"{self.name}-server-{host}.key", cert, key),
        )


# -- the broker ----------------------------------------------------------------------------
class Broker:
    """``/usr/sbin/mosquitto`` on a free loopback port, persisting to ``folder`` (so the
    retained state and a persistent subscriber's queue survive a restart).

    With ``tls`` ((CA file, server certificate, server key)) its listener speaks TLS only;
    with ``users`` (name → password) it takes only those logins (a password file written
    by ``mosquitto_passwd``), anonymous clients refused.
    """

    def __init__(self, folder: Path, tls=None, users: dict[str, str] | None = None):
        self.folder = folder
        self.port = free_port()
        self.tls = tls
        self.passwd = folder / "passwd" if users is not None else None
        if users is not None:
            self.set_users(users)
        lines = [
            f"listener {self.port} 127.0.0.1",
            f"allow_anonymous {'false' if users is not None else 'true'}",
            "persistence true",
            f"persistence_location {folder}/",
            f"log_dest file {folder}/mosquitto.log",
            # as root it would drop to user mosquitto, who cannot write the test's folder
            f"user {getpass.getuser()}",
        ]
        if self.passwd is not None:
            lines.append(f"password_file {self.passwd}")
        if tls is not None:
            ca, cert, key = tls
            lines += [f"cafile {ca}", f"certfile {cert}", f"keyfile {key}"]
            lines.append("tls_version tlsv1.2")
        self.conf = folder / "mosquitto.conf"
        self.conf.write_text("\n".join(lines) + "\n")
        self.proc: subprocess.Popen | None = None

    def set_users(self, users: dict[str, str]) -> None:
        """Write the password file anew with ``users`` (hashed by ``mosquitto_passwd``);
        a running broker reads it again on :meth:`reload`."""
        assert self.passwd is not None
        self.passwd.write_text("")
        for name, password in users.items():
            subprocess.run(
                [str(MOSQUITTO_PASSWD), "-b", str(self.passwd), name, password],
                check=True,
                capture_output=True,
                timeout=DEADLINE_S,
            )
        self.passwd.chmod(0o600)

    def reload(self) -> None:
        """SIGHUP: mosquitto reads its password file again."""
        assert self.proc is not None
        self.proc.send_signal(signal.SIGHUP)

    def start(self) -> Broker:
        self.proc = subprocess.Popen([str(MOSQUITTO), "-c", str(self.conf)])
        deadline = time.monotonic() + DEADLINE_S
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"mosquitto exited with {self.proc.returncode}")
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=1):
                    return self
            except OSError:
                time.sleep(0.05)
        raise TimeoutError("mosquitto did not listen")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()  # SIGTERM: it saves its persistence file first
            self.proc.wait(timeout=DEADLINE_S)
        self.proc = None

    def log(self) -> str:
        path = self.folder / "mosquitto.log"
        return path.read_text(errors="replace") if path.exists() else ""


class Subscriber:
    """A paho client collecting every message on ``topic`` (with its retain flag); over
    TLS trusting ``ca_file``, logged in with ``user`` ((name, password))."""

    def __init__(
        self,
        port: int,
        topic: str,
        client_id: str | None = None,
        persistent=False,
        ca_file: Path | None = None,
        user: tuple[str, str] | None = None,
    ):
        import paho.mqtt.client as mqtt

        self.messages: list[tuple[str, dict, bool]] = []
        self.lock = threading.Lock()
        self.subscribed = threading.Event()
        self.client = mqtt.Client(
            mqtt.CallbackAPIVersion.VERSION2,
            client_id=client_id or "",
            clean_session=not persistent,
            protocol=mqtt.MQTTv311,
        )
        self.client.reconnect_delay_set(0.05, 0.5)
        if ca_file is not None:
            self.client.tls_set(ca_certs=str(ca_file), cert_reqs=ssl.CERT_REQUIRED)
        if user is not None:
            self.client.username_pw_set(*user)

        def on_connect(client, _u, _f, reason, _p):
            if not reason.is_failure:
                client.subscribe(topic, qos=1)

        def on_subscribe(_c, _u, _mid, _codes, _p):
            self.subscribed.set()

        def on_message(_c, _u, msg):
            with self.lock:
                self.messages.append((msg.topic, json.loads(msg.payload), bool(msg.retain)))

        self.client.on_connect = on_connect
        self.client.on_subscribe = on_subscribe
        self.client.on_message = on_message
        self.client.connect("127.0.0.1", port, keepalive=5)
        self.client.loop_start()
        assert self.subscribed.wait(DEADLINE_S), "not subscribed"

    def wait(self, predicate, what: str) -> list:
        """The messages once ``predicate(messages)`` holds (within :data:`DEADLINE_S`)."""
        deadline = time.monotonic() + DEADLINE_S
        while time.monotonic() < deadline:
            with self.lock:
                got = list(self.messages)
            if predicate(got):
                return got
            time.sleep(0.02)
        raise AssertionError(f"no {what} within {DEADLINE_S} s; got {got}")

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


def of(messages, kind: str, session_id: str | None = None) -> list[dict]:
    """The payloads of ``kind`` (a topic suffix) among ``messages`` (of ``session_id``)."""
    return [
        m
        for topic, m, _ in messages
        if topic.endswith("/" + kind) and (session_id is None or m.get("session_id") == session_id)
    ]


def once(messages) -> list:
    """``messages`` with each ``event_id`` once (a redelivery repeats an id seen)."""
    firsts: dict[int, tuple] = {}
    for message in messages:
        firsts.setdefault(message[1]["event_id"], message)
    return list(firsts.values())


def wait_until(predicate, what: str):
    """``predicate()``'s value once truthy (within :data:`DEADLINE_S`)."""
    deadline = time.monotonic() + DEADLINE_S
    value = None
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"no {what} within {DEADLINE_S} s (last: {value!r})")


def outbox_rows(database_url: str) -> int:
    """Events waiting in the outbox of the service on ``database_url``."""
    from sqlalchemy import create_engine, func, select

    from service.storage.models import OutboxRow

    engine = create_engine(database_url)
    try:
        with engine.connect() as c:
            return int(c.execute(select(func.count()).select_from(OutboxRow)).scalar_one())
    finally:
        engine.dispose()


# -- REST: what makes a cell's events ------------------------------------------------------
def calibration(base: str, cell: str) -> str:
    """A calibration profile of cell ``cell`` (the default profile's numbers)."""
    from calibration.profile import default_profile

    profile = default_profile().model_dump(mode="json")
    profile["cell_name"] = cell
    with httpx.Client(base_url=base, headers=auth(), timeout=30) as c:
        r = c.post("/v1/calibrations", json=profile)
        assert r.status_code in (200, 201), r.text
        return r.json()["id"]


def open_session(base: str, cell: str, key: str | None = None, **body) -> dict:
    """A ``pid`` session on cell ``cell`` (4 ms), opened with ``key`` (the admin's)."""
    headers = auth(key) if key else auth()
    with httpx.Client(base_url=base, headers=headers, timeout=30) as c:
        r = c.post(
            "/v1/sessions",
            json={"policy": "pid", "dt": 0.004, "calibration_id": calibration(base, cell), **body},
        )
        assert r.status_code == 201, r.text
        return r.json()


def steps(base: str, session_id: str, seqs, key: str | None = None) -> list[dict]:
    """Steps ``seqs`` of a session (t = 4 ms × seq; an older seq is answered stale)."""
    headers = auth(key) if key else auth()
    with httpx.Client(base_url=base, headers=headers, timeout=30) as c:
        out = []
        for seq in seqs:
            r = c.post(
                f"/v1/sessions/{session_id}/step",
                json={"seq": seq, "t": 0.004 * seq, "fn": 20.0, "ft": 5.0},
            )
            assert r.status_code == 200, r.text
            out.append(r.json())
        return out


def close_session(base: str, session_id: str) -> dict:
    with httpx.Client(base_url=base, headers=auth(), timeout=30) as c:
        r = c.delete(f"/v1/sessions/{session_id}")
        assert r.status_code == 200, r.text
        return r.json()


# -- OPC UA --------------------------------------------------------------------------------
def make_client_cert(folder: Path) -> tuple[str, Path, Path]:
    """A self-signed client application certificate (what an MES brings): (uri, cert, key)."""
    from asyncua.crypto.cert_gen import setup_self_signed_certificate
    from cryptography.x509.oid import ExtendedKeyUsageOID

    uri = "urn:test:mes"
    cert, key = folder / "mes-cert.der", folder / "mes-key.pem"
    asyncio.run(
        setup_self_signed_certificate(
            key, cert, uri, "localhost", [ExtendedKeyUsageOID.CLIENT_AUTH], {"commonName": "mes"}
        )
    )
    return uri, cert, key


def opc_client(url: str, client_cert, password: str | None, user: str = "key"):
    """An asyncua client of ``url`` logging in as ``user``/``password`` (None: anonymous)."""
    from asyncua import Client

    uri, _cert, _key = client_cert
    client = Client(url, timeout=DEADLINE_S)
    client.application_uri = uri
    if password is not None:
        client.set_user(user)
        client.set_password(password)
    return client


async def secure(client, client_cert) -> None:
    """Basic256Sha256 SignAndEncrypt with the client's certificate."""
    from asyncua import ua
    from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256

    _uri, cert, key = client_cert
    await client.set_security(
        SecurityPolicyBasic256Sha256,
        certificate=str(cert),
        private_key=str(key),
        mode=ua.MessageSecurityMode.SignAndEncrypt,
    )


class Cell:
    """Reads of one cell's variables over a connected asyncua client."""

    def __init__(self, client, ns: int, cell: str):
        self.client, self.ns, self.cell = client, ns, cell

    def _node(self, path: str = ""):
        from asyncua import ua

        from service.opcua import node_id

        return self.client.get_node(ua.NodeId(node_id(self.cell, path), self.ns))

    async def read(self, path: str):
        return await self._node(path).read_value()

    async def wait(self, path: str, predicate, what: str):
        """The value of ``path`` once ``predicate(value)`` holds (the node may not exist
        until the server's next refresh)."""
        from asyncua import ua

        deadline = time.monotonic() + DEADLINE_S
        value = None
        while time.monotonic() < deadline:
            try:
                value = await self.read(path)
            except ua.UaStatusCodeError:  # BadNodeIdUnknown: the cell is not shown yet
                value = None
            else:
                if predicate(value):
                    return value
            await asyncio.sleep(0.05)
        raise AssertionError(f"no {what} within {DEADLINE_S} s; {path} = {value!r}")

    async def close_session(self):
        from asyncua import ua

        from service.opcua import node_id

        method = ua.NodeId(node_id(self.cell, "CloseSession"), self.ns)
        return await self._node().call_method(method)
