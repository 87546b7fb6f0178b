"""Every resource can be listed, cancelled and removed; keys revoked at once; reports do
not wait behind a training job; TOML calibrations; estimator 'all'.

Against a live uvicorn, once on SQLite and once on the PostgreSQL at 127.0.0.1:5432.
"""

from __future__ import annotations

import os
import time

import httpx
import pytest
from service_support import ADMIN_KEY, SAMPLES, auth, serve_for_module, zip_dataset
from typer.testing import CliRunner
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

DT = 0.004


@pytest.fixture(
    scope="module", params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)]
)
def server(request, tmp_path_factory):
    yield from serve_for_module(request.param, tmp_path_factory, "res")


@pytest.fixture(scope="module")
def client(server):
    with httpx.Client(base_url=server.base, headers=auth(), timeout=60) as c:
        yield c


def _key(server, role: str, name: str) -> tuple[str, str]:
    """(key text, key id) of a new key in the server's database."""
    from service.auth import create_key

    with server.app.state.lfd.db() as db:
        key, row = create_key(db, role, name)
    return key, row.id


def _datasets(server, client) -> tuple[str, str]:
    if "ramp" not in server.state:
        ids = []
        for name in ("ramp-450", "straight-450"):
            r = client.post(
                "/v1/datasets", files={"bundle": (f"{name}.zip", zip_dataset(SAMPLES / name))}
            )
            assert r.status_code in (200, 201), r.text
            ids.append(r.json()["id"])
        server.state["ramp"], server.state["straight"] = ids
    return server.state["ramp"], server.state["straight"]


def _wait(client, path: str, statuses, timeout: float = 120.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        doc = client.get(path).json()
        if doc["status"] in statuses:
            return doc
        assert time.monotonic() < deadline, doc
        time.sleep(0.05)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as fh:  # a zombie is gone for our purpose
        return fh.read().rsplit(")", 1)[1].split()[0] != "Z"


def _all_pages(client, path: str, key: str, **params) -> list[dict]:
    out, cursor = [], None
    while True:
        q = dict(params, limit=1, **({"cursor": cursor} if cursor else {}))
        r = client.get(path, params=q)
        assert r.status_code == 200, r.text
        doc = r.json()
        assert len(doc[key]) <= 1
        out += doc[key]
        cursor = doc["next_cursor"]
        if cursor is None:
            return out


def _mlp(client, ramp: str) -> str:
    r = client.post(
        "/v1/models", json={"name": "slow", "dataset_ids": [ramp], "config": {"estimator": "mlp"}}
    )
    assert r.status_code == 202, r.text
    return r.json()["id"]


def test_every_list_pages_and_filters(server, client):
    ramp, straight = _datasets(server, client)
    for i in range(3):
        r = client.post(
            "/v1/calibrations", json={"cell_name": f"cell-{i % 2}", "force_limit": 40.0 + i}
        )
        assert r.status_code == 201, r.text
    # paging one row at a time gives every row once, newest first, as the full list does
    for path, key in (("/v1/datasets", "datasets"), ("/v1/calibrations", "calibrations")):
        full = client.get(path).json()[key]
        paged = _all_pages(client, path, key)
        assert [d["id"] for d in paged] == [d["id"] for d in full] and len(full) >= 2
        assert [d["created"] for d in paged] == sorted((d["created"] for d in paged), reverse=True)
    assert {d["id"] for d in _all_pages(client, "/v1/datasets", "datasets", kind="deflection")} == {
        ramp,
        straight,
    }
    assert _all_pages(client, "/v1/datasets", "datasets", kind="scan") == []
    assert {
        c["cell_name"]
        for c in _all_pages(client, "/v1/calibrations", "calibrations", cell_name="cell-1")
    } == {"cell-1"}
    bad = client.get("/v1/models", params={"cursor": "not-a-cursor"})
    assert bad.status_code == 422 and bad.json()["field"] == "cursor"
    assert client.get("/v1/reports", params={"status": "done"}).status_code == 422
    assert client.get("/v1/models", params={"limit": 0}).status_code == 422

    # sessions: a controller sees its own, an admin every one; open and closed
    ka, _ = _key(server, "controller", "cell A")
    kb, _ = _key(server, "controller", "cell B")
    opened = {}
    for key in (ka, ka, kb):
        r = httpx.post(
            f"{server.base}/v1/sessions", headers=auth(key), json={"policy": "none", "dt": DT}
        )
        assert r.status_code == 201, r.text
        opened.setdefault(key, []).append(r.json()["id"])
    sid = opened[ka][0]
    httpx.post(
        f"{server.base}/v1/sessions/{sid}/step",
        headers=auth(ka),
        json={"seq": 1, "t": 0.0, "fn": 5.0, "ft": 1.0},
    )
    assert httpx.delete(f"{server.base}/v1/sessions/{sid}", headers=auth(ka)).status_code == 200
    with httpx.Client(base_url=server.base, headers=auth(ka)) as ca:
        mine = _all_pages(ca, "/v1/sessions", "sessions")
        assert {s["id"] for s in mine} == set(opened[ka])
        closed = _all_pages(ca, "/v1/sessions", "sessions", status="closed")
        assert [s["id"] for s in closed] == [sid] and closed[0]["summary"]["cycles"] == 1
        live = _all_pages(ca, "/v1/sessions", "sessions", status="open")
        assert [s["id"] for s in live] == [opened[ka][1]] and live[0]["summary"]["status"] == "open"
    everyone = {s["id"] for s in _all_pages(client, "/v1/sessions", "sessions")}
    assert set(opened[ka]) | set(opened[kb]) <= everyone
    for key, ids in opened.items():
        for s in ids[1:] if key == ka else ids:
            httpx.delete(f"{server.base}/v1/sessions/{s}", headers=auth(key))


def test_cancel_running_and_queued_training(server, client):
    ramp, _ = _datasets(server, client)
    jobs = server.app.state.lfd.jobs
    running = _mlp(client, ramp)
    _wait(client, f"/v1/models/{running}", ("running",))
    queued = _mlp(client, ramp)  # one training worker: this one waits
    time.sleep(0.3)
    assert client.get(f"/v1/models/{queued}").json()["status"] == "queued"
    r = client.post(f"/v1/models/{queued}/cancel")
    assert r.status_code == 200 and r.json()["status"] == "cancelled", r.text

    worker = jobs.worker_pids("train")[0]
    t0 = time.monotonic()
    r = client.post(f"/v1/models/{running}/cancel")
    assert r.status_code == 200 and r.json()["status"] == "cancelled", r.text
    while _alive(worker):  # the cancel stops the worker (how fast: benchmarks, not here)
        assert time.monotonic() - t0 < 60.0, "the fit's worker still runs 60 s after the cancel"
        time.sleep(0.02)
    scratch = server.app.state.lfd.settings.scratch_dir
    assert not list(scratch.glob(f"models-{running}-*")), "scratch left behind"
    for mid in (running, queued):
        doc = client.get(f"/v1/models/{mid}").json()
        assert doc["status"] == "cancelled" and doc["metrics"] == {}
        assert client.get(f"/v1/models/{mid}/artifact").status_code == 409
        assert client.post(f"/v1/models/{mid}/cancel").status_code == 409  # ended already
    assert {
        m["id"] for m in client.get("/v1/models", params={"status": "cancelled"}).json()["models"]
    } >= {running, queued}
    # the pool was replaced: the next job runs to the end
    r = client.post(
        "/v1/models", json={"name": "after", "dataset_ids": [ramp], "config": {"estimator": "rbf"}}
    )
    doc = _wait(client, f"/v1/models/{r.json()['id']}", ("ready", "failed"))
    assert doc["status"] == "ready", doc
    server.state["rbf"] = doc["id"]
    assert client.get(f"/v1/models/{running}").json()["status"] == "cancelled"


def test_report_starts_while_mlp_trains_and_can_be_cancelled(server, client):
    ramp, straight = _datasets(server, client)
    fit = _mlp(client, ramp)
    _wait(client, f"/v1/models/{fit}", ("running",))
    body = {
        "scans": [{"dataset_id": straight, "label": "SGP"}, {"dataset_id": ramp, "label": "ramp"}]
    }
    rid = client.post("/v1/reports", json=body).json()["id"]
    # the report's own worker takes it while the fit still runs: it does not queue behind it
    _wait(client, f"/v1/reports/{rid}", ("running", "ready"), timeout=120.0)
    assert client.get(f"/v1/models/{fit}").json()["status"] == "running"  # not behind it
    assert _wait(client, f"/v1/reports/{rid}", ("ready", "failed"))["status"] == "ready"
    server.state["report"] = rid
    # cancel a running report: its worker stops, no files are stored
    other = client.post("/v1/reports", json=body).json()["id"]
    _wait(client, f"/v1/reports/{other}", ("running",), timeout=5.0)
    worker = server.app.state.lfd.jobs.worker_pids("report")[0]
    t0 = time.monotonic()
    assert client.post(f"/v1/reports/{other}/cancel").json()["status"] == "cancelled"
    while _alive(worker):
        assert time.monotonic() - t0 < 60.0, "the report's worker still runs 60 s after the cancel"
        time.sleep(0.02)
    assert client.get(f"/v1/reports/{other}.json").status_code == 409
    client.post(f"/v1/models/{fit}/cancel")  # if it is still running: not needed further
    listed = client.get("/v1/reports", params={"status": "ready"}).json()["reports"]
    assert rid in {x["id"] for x in listed} and other not in {x["id"] for x in listed}


def test_delete_model_refused_while_a_session_uses_it_and_report_delete(server, client):
    ramp, _ = _datasets(server, client)
    mid = server.state.get("rbf")
    if mid is None:
        r = client.post(
            "/v1/models", json={"name": "d", "dataset_ids": [ramp], "config": {"estimator": "rbf"}}
        )
        mid = _wait(client, f"/v1/models/{r.json()['id']}", ("ready",))["id"]
    row_sha = _model_sha(server, mid)
    blobs = server.app.state.lfd.blobs
    assert blobs.exists(row_sha)
    sid = client.post("/v1/sessions", json={"model_id": mid, "policy": "dmp-l", "dt": DT}).json()[
        "id"
    ]
    r = client.delete(f"/v1/models/{mid}")
    assert r.status_code == 409 and sid in r.json()["detail"], r.text
    client.delete(f"/v1/sessions/{sid}")
    assert client.delete(f"/v1/models/{mid}").status_code == 204
    assert client.get(f"/v1/models/{mid}").status_code == 404
    assert not blobs.exists(row_sha)
    assert (
        client.post("/v1/sessions", json={"model_id": mid, "policy": "dmp-l", "dt": DT}).status_code
        == 404
    )
    rid = server.state.get("report")
    if rid:
        shas = _report_shas(server, rid)
        assert client.delete(f"/v1/reports/{rid}").status_code == 204
        assert client.get(f"/v1/reports/{rid}").status_code == 404
        assert not any(blobs.exists(s) for s in shas)


def _model_sha(server, mid):
    from service.storage.models import ModelRow

    with server.app.state.lfd.db() as db:
        return db.get(ModelRow, mid).artifact_sha256


def _report_shas(server, rid):
    from service.storage.models import ReportRow

    with server.app.state.lfd.db() as db:
        row = db.get(ReportRow, rid)
        return [row.json_sha256, row.csv_sha256, row.html_sha256]


def _stream(server, key):
    sid = httpx.post(
        f"{server.base}/v1/sessions", headers=auth(key), json={"policy": "none", "dt": DT}
    ).json()["id"]
    ws = connect(
        f"{server.ws_base}/v1/sessions/{sid}/stream", additional_headers=auth(key), open_timeout=10
    )
    ws.send('{"seq": 1, "t": 0.0, "fn": 5.0, "ft": 1.0}')
    assert '"dz"' in ws.recv(timeout=5)
    return sid, ws


def test_revoked_key_is_refused_at_once_also_on_an_open_stream(server, client):
    key, key_id = _key(server, "controller", "cell R")
    sid, ws = _stream(server, key)
    r = client.delete(f"/v1/keys/{key_id}")
    assert r.status_code == 200 and r.json()["revoked"] is True, r.text
    # closed at once, without waiting for the next message
    assert '"status": 401' in ws.recv(timeout=2)
    with pytest.raises(ConnectionClosed):
        ws.recv(timeout=2)
    assert ws.close_code == 1008
    gone = client.get("/v1/sessions", params={"status": "revoked"}).json()["sessions"]
    assert sid in {x["id"] for x in gone}
    step = httpx.post(
        f"{server.base}/v1/sessions/{sid}/step",
        headers=auth(key),
        json={"seq": 3, "t": 0.008, "fn": 5.0, "ft": 1.0},
    )
    assert step.status_code == 401
    assert httpx.get(f"{server.base}/v1/sessions", headers=auth(key)).status_code == 401

    # revoked by the CLI (another process writing the database): read within key_refresh_s
    from service.cli import keys_app

    key2, key2_id = _key(server, "controller", "cell S")
    sid2, ws2 = _stream(server, key2)
    env = {"LFD_DATABASE_URL": server.app.state.lfd.settings.url}
    runner = CliRunner()
    data = ["--data-dir", str(server.data_dir)]
    out = runner.invoke(keys_app, ["revoke", key2_id, *data], env=env)
    assert out.exit_code == 0, out.output
    # it lands within key_refresh_s (1 s) on a quiet machine: here, with a deadline a slow
    # one meets, the stream answers 401 and closes (how fast it lands: not asserted)
    deadline, seq, refused = time.monotonic() + 60.0, 2, False
    while not refused and time.monotonic() < deadline:  # steps go on until it lands
        ws2.send(f'{{"seq": {seq}, "t": {seq * DT}, "fn": 5.0, "ft": 1.0}}')
        answer = ws2.recv(timeout=60)
        refused = '"status": 401' in answer
        seq += 1
        time.sleep(0.05)
    assert refused, "a CLI revocation did not reach the stream within 60 s"
    with pytest.raises(ConnectionClosed):
        ws2.recv(timeout=5)
    assert ws2.close_code == 1008
    gone = client.get("/v1/sessions", params={"status": "revoked"}).json()["sessions"]
    assert sid2 in {x["id"] for x in gone}
    listing = runner.invoke(keys_app, ["list", *data], env=env)
    assert listing.exit_code == 0, listing.output
    line = next(x for x in listing.output.splitlines() if x.startswith(key2_id))
    role, state, name, created, last_used = line.split("\t")[1:]
    assert (role, state, name) == ("controller", "revoked", "cell S")
    assert created.startswith("20") and last_used.startswith("20")  # it opened a session
    keys = {k["id"]: k for k in client.get("/v1/keys").json()["keys"]}
    assert keys[key_id]["revoked"] and keys[key_id]["last_used"]
    assert client.delete(f"/v1/keys/{keys_me(server)}").status_code == 409


def keys_me(server) -> str:
    from sqlalchemy import select

    from service.auth import hash_key
    from service.storage.models import ApiKey

    with server.app.state.lfd.db() as db:
        return db.scalar(select(ApiKey.id).where(ApiKey.key_hash == hash_key(ADMIN_KEY)))


def test_calibration_toml_upload(server, client, tmp_path):
    from calibration.profile import profile_from_dict, save_profile

    profile = profile_from_dict({"cell_name": "toml-cell", "force_limit": 38.0})
    path = save_profile(profile, tmp_path / "cell.toml")
    r = client.post(
        "/v1/calibrations", content=path.read_bytes(), headers={"Content-Type": "application/toml"}
    )
    assert r.status_code == 201, r.text
    assert r.json()["content_hash"] == profile.content_hash()
    same = client.post("/v1/calibrations", json=profile.model_dump(mode="json"))
    assert same.status_code == 200 and same.json()["id"] == r.json()["id"]
    bad = client.post(
        "/v1/calibrations",
        content=b"cell_name = [unclosed",
        headers={"Content-Type": "application/toml"},
    )
    assert bad.status_code == 422 and "TOML" in bad.json()["detail"]
    wrong = client.post(
        "/v1/calibrations",
        content=b"schema_version = 1\nforce_limit = -3\n",
        headers={"Content-Type": "application/toml"},
    )
    assert wrong.status_code == 422 and "force_limit" in wrong.json()["field"], wrong.text


def test_estimator_all_is_offered(server, client):
    ramp, _ = _datasets(server, client)
    r = client.post(
        "/v1/models", json={"name": "all", "dataset_ids": [ramp], "config": {"estimator": "all"}}
    )
    assert r.status_code == 202, r.text
    assert r.json()["config"]["estimator"] == "all"
    mid = r.json()["id"]
    _wait(client, f"/v1/models/{mid}", ("running",))  # the library takes it
    assert client.post(f"/v1/models/{mid}/cancel").json()["status"] == "cancelled"


def test_a_job_finishing_as_it_is_cancelled_ends_one_way(server, client):
    """The cancel and the worker's last write are both conditional UPDATEs: whichever
    lands second changes nothing (rows written here as a worker would have them)."""
    from service.jobs import update_job
    from service.storage.models import ModelRow

    state = server.app.state.lfd
    ramp, _ = _datasets(server, client)
    with state.db() as db:
        for mid in ("md_race_cancel", "md_race_ready"):
            db.add(
                ModelRow(
                    id=mid,
                    name="race",
                    dataset_ids=[ramp],
                    config={},
                    status="running",
                    stage="fitting",
                    progress=0.5,
                    metrics={},
                )
            )
        db.commit()
    # cancel first: the worker's 'ready' finds the row no longer running
    assert client.post("/v1/models/md_race_cancel/cancel").json()["status"] == "cancelled"
    assert not update_job(
        state.settings.url, ModelRow, "md_race_cancel", status="ready", artifact_sha256="0" * 64
    )
    doc = client.get("/v1/models/md_race_cancel").json()
    assert doc["status"] == "cancelled"
    assert client.get("/v1/models/md_race_cancel/artifact").status_code == 409
    # ready first: the cancel is refused and the model stays ready
    assert update_job(state.settings.url, ModelRow, "md_race_ready", status="ready")
    r = client.post("/v1/models/md_race_ready/cancel")
    assert r.status_code == 409 and "ready" in r.json()["detail"]
    assert client.get("/v1/models/md_race_ready").json()["status"] == "ready"
    for mid in ("md_race_cancel", "md_race_ready"):
        with state.db() as db:
            db.delete(db.get(ModelRow, mid))
            db.commit()
