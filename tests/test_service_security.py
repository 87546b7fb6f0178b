"""Service security and crash safety: keys and roles, session ownership, hostile zips,
upload limits, and a SIGKILL in the middle of an upload (no partial blob, store intact)."""

from __future__ import annotations

import io
import threading
import time
import zipfile

import httpx
import pytest
from service_support import (
    SAMPLES,
    ProcessServer,
    ThreadServer,
    auth,
    make_key,
    zip_dataset,
)

LIMIT = 1024 * 1024


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = ThreadServer(tmp_path_factory.mktemp("lfd-sec"), max_upload_bytes=LIMIT).start()
    srv.engineer = make_key(srv.base, "engineer", srv.data_dir, None)
    srv.controller = make_key(srv.base, "controller", srv.data_dir, None)
    srv.controller2 = make_key(srv.base, "controller", srv.data_dir, None)
    yield srv
    srv.stop()


def _stored(server):
    """(blob names, dataset ids, scratch entries): what an upload may have left behind."""
    blobs = server.app.state.lfd.blobs
    from service.storage.models import DatasetRow

    with server.app.state.lfd.db() as db:
        ids = sorted(r.id for r in db.query(DatasetRow))
    leftovers = sorted(p.name for p in blobs.root.glob(".tmp-*"))
    scratch = sorted(p.name for p in server.app.state.lfd.settings.scratch_dir.iterdir())
    return blobs.names(), ids, leftovers, scratch


@pytest.mark.parametrize(
    "method, path",
    [
        ("GET", "/v1/datasets"),
        ("POST", "/v1/datasets"),
        ("GET", "/v1/models"),
        ("POST", "/v1/models"),
        ("POST", "/v1/sessions"),
        ("POST", "/v1/reports"),
        ("GET", "/v1/calibrations"),
        ("POST", "/v1/sessions/ss_x/step"),
        ("DELETE", "/v1/sessions/ss_x"),
    ],
)
def test_no_key_is_401(server, method, path):
    r = httpx.request(method, server.base + path, json={})
    assert r.status_code == 401
    assert r.headers["content-type"].startswith("application/problem+json")
    assert r.json()["status"] == 401
    r = httpx.request(method, server.base + path, json={}, headers=auth("lfd_not_a_key"))
    assert r.status_code == 401


def test_controller_may_only_drive_sessions(server):
    files = {"bundle": ("r.zip", zip_dataset(SAMPLES / "ramp-450"))}
    r = httpx.post(server.base + "/v1/datasets", files=files, headers=auth(server.controller))
    assert r.status_code == 403 and r.json()["field"] == "Authorization"
    for path in ("/v1/datasets", "/v1/models"):
        assert httpx.get(server.base + path, headers=auth(server.controller)).status_code == 403
    r = httpx.post(
        server.base + "/v1/reports",
        json={"scans": [{"dataset_id": "x", "label": "a"}]},
        headers=auth(server.controller),
    )
    assert r.status_code == 403
    r = httpx.post(
        server.base + "/v1/sessions", json={"policy": "none"}, headers=auth(server.controller)
    )
    assert r.status_code == 201
    r = httpx.post(
        server.base + "/v1/datasets", files=files, headers=auth(server.engineer), timeout=60
    )
    assert r.status_code in (200, 201), r.text


def test_a_key_cannot_touch_another_keys_session(server):
    a, b = auth(server.controller), auth(server.controller2)
    sid = httpx.post(server.base + "/v1/sessions", json={"policy": "none"}, headers=a).json()["id"]
    step = {"seq": 1, "t": 0.004, "fn": 10.0, "ft": 1.0}
    r = httpx.post(f"{server.base}/v1/sessions/{sid}/step", json=step, headers=b)
    assert r.status_code == 404
    assert httpx.delete(f"{server.base}/v1/sessions/{sid}", headers=b).status_code == 404
    assert httpx.get(f"{server.base}/v1/sessions/{sid}", headers=b).status_code == 404
    # the owner's session was not advanced by the refused step
    assert (
        httpx.post(f"{server.base}/v1/sessions/{sid}/step", json=step, headers=a).status_code == 200
    )
    summary = httpx.delete(f"{server.base}/v1/sessions/{sid}", headers=a).json()
    assert summary["cycles"] == 1


def _zip(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, data in members.items():
            zf.writestr(zipfile.ZipInfo(name), data)
    return buf.getvalue()


@pytest.mark.parametrize("member", ["../evil.txt", "/etc/evil.txt", "a/../../evil.txt"])
def test_zip_path_traversal_is_refused(server, member):
    folder = SAMPLES / "ramp-450"
    before = _stored(server)
    body = _zip({"manifest.json": (folder / "manifest.json").read_bytes(), member: b"owned"})
    r = httpx.post(
        server.base + "/v1/datasets",
        files={"bundle": ("evil.zip", body)},
        headers=auth(server.engineer),
        timeout=60,
    )
    assert r.status_code == 422, r.text
    assert member in r.json()["field"] and r.json()["field"].startswith("evil.zip")
    assert _stored(server) == before
    assert (
        not (server.data_dir / "evil.txt").exists()
        and not (server.data_dir.parent / "evil.txt").exists()
    )


def test_multipart_file_name_traversal_is_refused(server):
    folder = SAMPLES / "ramp-450"
    r = httpx.post(
        server.base + "/v1/datasets",
        data={"manifest": (folder / "manifest.json").read_text()},
        files=[("files", ("../forces.csv", (folder / "forces.csv").read_bytes()))],
        headers=auth(server.engineer),
        timeout=60,
    )
    assert r.status_code == 422 and r.json()["field"] == "files"


def test_upload_over_the_limit_is_413_and_stores_nothing(server):
    before = _stored(server)
    big = b"x" * (LIMIT + 10)
    r = httpx.post(
        server.base + "/v1/datasets",
        files={"bundle": ("big.zip", big)},
        headers=auth(server.engineer),
        timeout=60,
    )
    assert r.status_code == 413 and r.json()["status"] == 413
    assert _stored(server) == before

    def chunked():  # no Content-Length: the limit is enforced while streaming
        yield b'--B\r\nContent-Disposition: form-data; name="bundle"; filename="b.zip"\r\n\r\n'
        for _ in range(40):
            yield b"y" * 65536
        yield b"\r\n--B--\r\n"

    headers = {**auth(server.engineer), "Content-Type": "multipart/form-data; boundary=B"}
    r = httpx.post(server.base + "/v1/datasets", content=chunked(), headers=headers, timeout=60)
    assert r.status_code == 413
    assert _stored(server) == before


def test_malformed_uploads_are_4xx(server):
    h = auth(server.engineer)
    assert httpx.post(server.base + "/v1/datasets", json={"a": 1}, headers=h).status_code == 415
    r = httpx.post(
        server.base + "/v1/datasets", files={"bundle": ("x.zip", b"not a zip")}, headers=h
    )
    assert r.status_code == 422 and r.json()["field"].startswith("x.zip")
    r = httpx.post(
        server.base + "/v1/datasets", data={"other": "1"}, headers=h, files={"nothing": ("a", b"b")}
    )
    assert r.status_code == 422
    headers = {**h, "Content-Type": "multipart/form-data; boundary=B"}
    r = httpx.post(server.base + "/v1/datasets", content=b"--B\r\ngarbage", headers=headers)
    assert 400 <= r.status_code < 500


def test_sigkill_during_upload_leaves_no_partial_blob(tmp_path):
    data_dir = tmp_path / "data"
    srv = ProcessServer(data_dir).start()
    try:
        with httpx.Client(base_url=srv.base, headers=auth(), timeout=60) as c:
            r = c.post(
                "/v1/datasets", files={"bundle": ("r.zip", zip_dataset(SAMPLES / "ramp-450"))}
            )
            assert r.status_code == 201, r.text
            kept = r.json()
        sent = threading.Event()

        def slow_body():
            yield b'--B\r\nContent-Disposition: form-data; name="bundle"; filename="s.zip"\r\n\r\n'
            for i in range(400):
                yield b"z" * 65536
                if i == 10:
                    sent.set()
                time.sleep(0.02)
            yield b"\r\n--B--\r\n"

        def upload():
            try:
                httpx.post(
                    srv.base + "/v1/datasets",
                    content=slow_body(),
                    timeout=60,
                    headers={**auth(), "Content-Type": "multipart/form-data; boundary=B"},
                )
            except httpx.HTTPError:
                pass

        t = threading.Thread(target=upload, daemon=True)
        t.start()
        assert sent.wait(30)
        time.sleep(0.3)
        srv.kill()
        t.join(timeout=30)
    finally:
        srv.kill()
        srv.log.close()
    from service.storage.blobs import BlobStore

    blobs = BlobStore(data_dir / "blobs")
    for name in blobs.names():  # every blob under a real name is whole
        assert blobs.verify(name), name
    # restart on the same directory: everything kept, the dead upload and job cleaned up
    srv2 = ThreadServer(data_dir).start()
    try:
        with httpx.Client(base_url=srv2.base, headers=auth(), timeout=60) as c:
            datasets = c.get("/v1/datasets").json()["datasets"]
            assert [d["id"] for d in datasets] == [kept["id"]]
            assert datasets[0]["sha256"] == kept["sha256"]
        assert list(blobs.root.glob(".tmp-*")) == []
        assert list((data_dir / "tmp").iterdir()) == []
        for name in blobs.names():
            assert blobs.verify(name)
    finally:
        srv2.stop()


def test_restart_fails_a_job_the_dead_server_left_running(tmp_path):
    from service.jobs import RESTART_REASON
    from service.settings import Settings
    from service.storage import make_engine, make_sessionmaker, migrate
    from service.storage.models import ModelRow

    data_dir = tmp_path / "data"
    data_dir.mkdir()
    engine = make_engine(Settings(data_dir=data_dir).url)
    migrate(engine)
    with make_sessionmaker(engine)() as db:  # what a server killed mid-training leaves
        db.add(
            ModelRow(
                id="md_dead",
                name="m",
                dataset_ids=["x"],
                config={},
                status="running",
                stage="fit deflection",
                progress=0.4,
                metrics={},
            )
        )
        db.commit()
    engine.dispose()
    # one attempt allowed: the restart ends it (with more, it would run again)
    srv = ThreadServer(data_dir, job_max_attempts=1).start()
    try:
        doc = httpx.get(f"{srv.base}/v1/models/md_dead", headers=auth()).json()
        assert doc["status"] == "failed" and doc["error"] == RESTART_REASON
    finally:
        srv.stop()
