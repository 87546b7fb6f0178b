"""Helpers for the service tests: a real uvicorn server on a free loopback port.

:class:`ThreadServer` runs ``uvicorn.Server`` in a thread of the test process (cheap to
start: the app's imports are already loaded); :class:`ProcessServer` runs
``lfd-deburr serve`` as a subprocess (for SIGKILL and restart tests). Both wait for
``GET /v1/ready``. :func:`database_urls` gives SQLite and, when it answers, the
PostgreSQL on 127.0.0.1:5432 in a fresh schema that :func:`drop_schema` removes.
"""

from __future__ import annotations

import io
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
import zipfile
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "data" / "samples"
PG_BASE = "postgresql+psycopg://postgres@127.0.0.1:5432/test"
ADMIN_KEY = "lfd_test_admin_" + secrets.token_hex(8)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def postgres_available() -> bool:
    try:
        with socket.create_connection(("127.0.0.1", 5432), timeout=1):
            return True
    except OSError:
        return False


def new_pg_schema() -> tuple[str, str]:
    """(url, schema): a fresh schema on the test PostgreSQL, as the url's search_path."""
    import psycopg

    schema = "lfd_test_" + secrets.token_hex(6)
    with psycopg.connect(
        "host=127.0.0.1 port=5432 user=postgres dbname=test", autocommit=True
    ) as c:
        c.execute(f"CREATE SCHEMA {schema}")
    return f"{PG_BASE}?options=-csearch_path%3D{schema}", schema


def drop_schema(schema: str) -> None:
    import psycopg

    with psycopg.connect(
        "host=127.0.0.1 port=5432 user=postgres dbname=test", autocommit=True
    ) as c:
        c.execute(f"DROP SCHEMA IF EXISTS {schema} CASCADE")


#: the size of the ``small_disk`` fixture's filesystem (tests/conftest.py)
TMPFS_BYTES = 4 * 1024 * 1024


def wait_health(
    base: str,
    timeout: float = 300.0,
    proc: subprocess.Popen | None = None,
    thread: threading.Thread | None = None,
) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}")
        if thread is not None and not thread.is_alive():
            raise RuntimeError("the server's thread ended before it was ready (its log above)")
        try:
            # the readiness an orchestrator uses (``lfd-deburr serve`` listens before it)
            if httpx.get(f"{base}/v1/ready", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise TimeoutError(f"{base} did not become healthy in {timeout} s")


def wait_warm(base: str, timeout: float = 300.0) -> dict:
    """Wait until ``/v1/ready`` lists nothing under ``warming`` (the job workers have done
    their imports and set their priority and CPUs); its body."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            r = httpx.get(f"{base}/v1/ready", timeout=5)
            if r.status_code == 200 and not r.json().get("warming"):
                return r.json()
        except httpx.HTTPError:
            pass
        if time.monotonic() > deadline:
            raise TimeoutError(f"{base} still warming after {timeout} s")
        time.sleep(0.1)


class ThreadServer:
    """uvicorn serving :func:`service.app.create_app` in a thread of this process."""

    def __init__(self, data_dir: Path, database_url: str | None = None, **settings):
        self.data_dir = Path(data_dir)
        self.database_url = database_url
        self.settings_kw = settings
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.ws_base = f"ws://127.0.0.1:{self.port}"
        self.thread = None
        self.server = None

    def start(self) -> ThreadServer:
        import uvicorn

        from service.app import create_app
        from service.edge import server_config
        from service.settings import Settings

        # the tests' servers run their jobs in their own pools unless told otherwise
        kw = {
            "job_backend": "local",
            # as the suite's subprocesses (conftest): jobs at nice 0, not under SCHED_IDLE
            "job_nice": int(os.environ.get("LFD_JOB_NICE", "19")),
            "job_sched_idle": os.environ.get("LFD_JOB_SCHED_IDLE", "1") not in ("0", "false"),
            **self.settings_kw,
        }
        settings = Settings(
            data_dir=self.data_dir,
            database_url=self.database_url,
            admin_key=ADMIN_KEY,
            **kw,
        )
        self.app = create_app(settings)
        config = server_config(
            self.app,
            settings,
            host="127.0.0.1",
            port=self.port,
            log_level="warning",
            timeout_graceful_shutdown=2,
        )
        self.server = uvicorn.Server(config)
        server = self.server
        # open live streams (/v1/live) end once the server is told to stop, as under serve
        self.app.state.lfd.live.exiting = lambda: server.should_exit
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()
        wait_health(self.base, thread=self.thread)
        return self

    def stop(self) -> None:
        if self.server is not None:
            self.server.should_exit = True
            self.thread.join(timeout=30)
            self.server = None


class ProcessServer:
    """``lfd-deburr serve`` in a subprocess."""

    def __init__(
        self, data_dir: Path, database_url: str | None = None, extra_args=(), env=None, port=None
    ):
        self.data_dir = Path(data_dir)
        self.database_url = database_url
        self.extra_args = list(extra_args)
        self.env = {"LFD_JOB_BACKEND": "local", **(env or {})}
        self.port = port or free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.proc = None

    def start(self) -> ProcessServer:
        env = dict(os.environ, LFD_ADMIN_KEY=ADMIN_KEY, **self.env)
        env.pop("LFD_DATABASE_URL", None)
        if self.database_url:
            env["LFD_DATABASE_URL"] = self.database_url
        self.log = open(self.data_dir.parent / f"server-{self.port}.log", "ab")
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-c",
                "from lfd_app.cli import main; main()",
                "serve",
                "--host",
                "127.0.0.1",
                "--port",
                str(self.port),
                "--data-dir",
                str(self.data_dir),
                "--log-level",
                "warning",
                *self.extra_args,
            ],
            env=env,
            cwd=ROOT,
            stdout=self.log,
            stderr=subprocess.STDOUT,
        )
        wait_health(self.base, proc=self.proc)
        return self

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(timeout=30)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.kill()
        self.log.close()


def auth(key: str = ADMIN_KEY) -> dict:
    return {"Authorization": f"Bearer {key}"}


def zip_dataset(folder: Path, arc_prefix: str | None = None) -> bytes:
    """A dataset folder as zip bytes (members under ``arc_prefix/`` or at the top)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for p in sorted(folder.iterdir()):
            name = f"{arc_prefix}/{p.name}" if arc_prefix else p.name
            zf.write(p, name)
    return buf.getvalue()


def make_key(base: str, role: str, data_dir: Path, database_url: str | None) -> str:
    """A new key of ``role`` in the server's database (like ``lfd-deburr keys create``)."""
    from service.auth import create_key
    from service.settings import Settings
    from service.storage import make_engine, make_sessionmaker

    url = Settings(data_dir=data_dir, database_url=database_url).url
    engine = make_engine(url)
    with make_sessionmaker(engine)() as db:
        key, _ = create_key(db, role, f"test {role}")
    engine.dispose()
    return key


def wait_job(client: httpx.Client, path: str, timeout: float = 180.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        doc = client.get(path).json()
        if doc["status"] in ("ready", "failed", "cancelled"):
            return doc
        time.sleep(0.25)
    raise TimeoutError(f"{path} still {doc['status']} after {timeout} s")


def serve_for_module(database: str, tmp_path_factory, prefix: str, **settings):
    """Generator body of a module-scoped fixture: a live server on SQLite or on a fresh
    PostgreSQL schema (dropped afterwards, name in ``srv.schema``), with ``settings``
    (:class:`service.settings.Settings` fields); yields the started :class:`ThreadServer`."""
    import pytest

    url = schema = None
    if database == "postgres":
        if not postgres_available():
            pytest.skip("no PostgreSQL on 127.0.0.1:5432")
        url, schema = new_pg_schema()
    srv = ThreadServer(tmp_path_factory.mktemp(f"{prefix}-{database}"), url, **settings).start()
    srv.state = {}
    srv.schema = schema
    try:
        yield srv
    finally:
        srv.stop()
        if schema:
            drop_schema(schema)


def register_model(srv: ThreadServer | ProcessServer, model_id: str) -> str:
    """A ready compensation model ``model_id`` in ``srv``'s own store (a thread server's,
    or a process server's data directory and database) (what a finished
    training job leaves: the JSON artifact as a blob and a ``ready`` row), fitted in a few
    ms to a linear δ(fn) and θ(fn) with noise."""
    import json

    import numpy as np

    from lfd_deburr.control import build_artifact
    from lfd_deburr.force_models import RBFForceModel
    from service.storage.models import ModelRow

    rng = np.random.default_rng(0)
    fn = rng.uniform(3.0, 30.0, 300)
    deflection = RBFForceModel().fit(fn[:, None], fn / 290.0 + rng.normal(0, 0.002, 300))
    deviation = RBFForceModel().fit(fn[:, None], 0.01 * fn + rng.normal(0, 0.005, 300))
    artifact = build_artifact(deflection, tau_z=0.05, deviation=deviation, tau_v=0.08)
    if isinstance(srv, ThreadServer):
        state = srv.app.state.lfd
        blobs, db_of, engine = state.blobs, state.db, None
    else:  # a ProcessServer's store: its data directory and database
        from service.settings import Settings
        from service.storage import make_engine, make_sessionmaker
        from service.storage.blobs import open_blob_store

        settings = Settings(data_dir=srv.data_dir, database_url=srv.database_url)
        blobs, engine = open_blob_store(settings), make_engine(settings.url)
        db_of = make_sessionmaker(engine)
    sha = blobs.put_bytes(json.dumps(artifact, sort_keys=True).encode())
    with db_of() as db:
        db.add(
            ModelRow(
                id=model_id,
                name=model_id,
                dataset_ids=[],
                config={},
                status="ready",
                artifact_sha256=sha,
                progress=1.0,
            )
        )
        db.commit()
    if engine is not None:
        engine.dispose()
    return model_id
