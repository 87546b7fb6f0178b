"""Learning across passes through a live server (docs/design.md §10), SQLite and PostgreSQL:
session logs with y, a scan → a derived deflection dataset with provenance, iterate's
feedforward learnt from it and required y, refine's parent chain."""

from __future__ import annotations

import csv
import hashlib
import io
import json

import httpx
import numpy as np
import pytest
from service_support import SAMPLES, auth, make_key, serve_for_module, wait_job, zip_dataset

from lfd_deburr.metrology import write_scan
from lfd_deburr.sim import learning_cell, run_pass
from lfd_deburr.sim.profiles import make_profile
from service.client import ApiError, Client, RemotePathPolicy

#: a short, fast pass: 6 mm at 2 mm/s, 4 ms cycles (≈ 1,800 cycles)
CELL = learning_cell(feed=2.0)
PROFILE = make_profile("straight", depth=0.45, length=6.0)


@pytest.fixture(scope="module", params=["sqlite", "postgres"])
def server(request, tmp_path_factory):
    yield from serve_for_module(request.param, tmp_path_factory, "learning")


@pytest.fixture(scope="module")
def model_id(server):
    with httpx.Client(base_url=server.base, headers=auth(), timeout=60) as client:
        r = client.post(
            "/v1/datasets",
            files={"bundle": ("ramp.zip", zip_dataset(SAMPLES / "ramp-450", "ramp-450"))},
        )
        assert r.status_code == 201, r.text
        r = client.post(
            "/v1/models",
            json={"name": "ramp", "dataset_ids": [r.json()["id"]], "config": {"estimator": "rbf"}},
        )
        assert r.status_code == 202, r.text
        doc = wait_job(client, f"/v1/models/{r.json()['id']}")
        assert doc["status"] == "ready", doc
        return doc["id"]


def _pass(server, model_id, tmp_path, learning=None, seed=3, cell=None):
    """One simulated pass over a WebSocket session that sends y; (session id, scan file)."""
    with Client(server.base, _admin()) as client:
        body = {"model_id": model_id, "policy": "dmp-al", "dt": CELL.dt}
        if learning:
            body["learning"] = learning
        if cell:
            body["cell"] = cell
        session = client.open_session(**body)
        policy = RemotePathPolicy(client, session)
        try:
            result = run_pass(PROFILE, policy, CELL, seed=seed)
        finally:
            policy.close()
            summary = client.close_session(session["id"])
    assert summary["cycles"] == len(result.log.t)
    scan = write_scan(tmp_path / f"scan-{session['id']}.csv", result.scan.points)
    return session, result, scan


def _admin():
    from service_support import ADMIN_KEY

    return ADMIN_KEY


def test_log_has_every_cycle_with_y_readable_while_open(server, model_id):
    with Client(server.base, _admin()) as client:
        s = client.open_session(model_id=model_id, policy="dmp-al", dt=0.004)
        answers = [client.step(s["id"], i, 0.004 * i, 20.0, 7.0, y=0.1 * i) for i in range(1, 6)]
        live = list(csv.DictReader(io.StringIO(client.session_log(s["id"]))))
        assert [int(r["counter"]) for r in live] == [1, 2, 3, 4, 5]
        assert [float(r["y"]) for r in live] == pytest.approx([0.1 * i for i in range(1, 6)])
        assert [float(r["dz"]) for r in live] == pytest.approx([a["dz"] for a in answers])
        # a bad y is refused by name and changes nothing
        r = client.http.post(
            f"/v1/sessions/{s['id']}/step", json={"seq": 6, "t": 0.024, "fn": 1.0, "y": "3"}
        )
        assert r.status_code == 422 and r.json()["field"] == "y", r.text
        summary = client.close_session(s["id"])
        assert summary["log"] == {"rows": 5, "dropped": 0}
        stored = client.session_log(s["id"])
    assert list(csv.DictReader(io.StringIO(stored))) == live
    assert stored.splitlines()[0] == "counter,t,y,fn,ft,dz,dv,dx,flags,answer_us"


def test_iterate_without_y_is_refused_by_name(server, model_id):
    with Client(server.base, _admin()) as client:
        s = client.open_session(model_id=model_id, policy="dmp-al", dt=0.004, learning="iterate")
        assert s["learning"] == "iterate" and s["feedforward_version"] == 0
        r = client.http.post(
            f"/v1/sessions/{s['id']}/step", json={"seq": 1, "t": 0.004, "fn": 20.0}
        )
        assert r.status_code == 422, r.text
        problem = r.json()
        assert problem["field"] == "y" and "iterate" in problem["detail"]
        with client.stream(s["id"]) as stream:
            stream.ws.send(json.dumps({"seq": 1, "t": 0.004, "fn": 20.0}))
            msg = json.loads(stream.ws.recv(timeout=10))
            assert msg["type"] == "error" and msg["field"] == "y"
            # with y the same session answers
            assert stream.step(1, 0.004, 20.0, 7.0, y=0.0)["seq"] == 1
        r = client.http.post("/v1/sessions", json={"policy": "pid", "learning": "iterate"})
        assert r.status_code == 422 and r.json()["field"] == "learning"
        client.close_session(s["id"])


def test_scan_builds_a_deflection_dataset_with_provenance(server, model_id, tmp_path):
    session, result, scan = _pass(server, model_id, tmp_path)
    with Client(server.base, _admin()) as client:
        out = client.attach_scan(session["id"], scan)
        ds = out["dataset"]
        assert ds["kind"] == "deflection" and out["feedforward"] is None
        derived = client.get(f"/v1/datasets/{ds['id']}")["summary"]["derived_from"]
        assert derived["session_id"] == session["id"] and derived["model_id"] == model_id
        assert derived["scan_sha256"] == hashlib.sha256(scan.read_bytes()).hexdigest()
        # a mesh reference (a file the upload does not hold) is refused by name
        r = client.http.post(
            f"/v1/sessions/{session['id']}/scan",
            files={"scan": ("s.csv", scan.read_bytes())},
            data={"reference": json.dumps({"type": "mesh", "path": "/etc/passwd"})},
        )
        assert r.status_code == 422 and r.json()["field"] == "reference", r.text
        # a scan for a session still open is refused
        s = client.open_session(model_id=model_id, policy="dmp-al", dt=0.004)
        r = client.http.post(
            f"/v1/sessions/{s['id']}/scan", files={"scan": ("s.csv", scan.read_bytes())}
        )
        assert r.status_code == 409 and r.json()["field"] == "session_id"
        client.close_session(s["id"])
        # a corrupt scan is refused by the validating subprocess, naming the file
        bad = tmp_path / "bad.csv"
        bad.write_text("x,y,z\n1,2\n")
        r = client.http.post(
            f"/v1/sessions/{session['id']}/scan", files={"scan": ("bad.csv", bad.read_bytes())}
        )
        assert r.status_code == 422 and r.json()["field"].startswith("scan"), r.text
    server.state["pass"] = (session["id"], ds["id"])


def test_a_scan_that_crashes_its_reader_costs_only_the_subprocess(
    server, model_id, tmp_path, monkeypatch
):
    """Open3D's PLY reader aborts (SIGABRT) on an 1100-character header line; reached with
    the pre-check off, on ``/scan`` it kills only the validating subprocess: 422, and the
    server's open sessions go on being answered."""
    from test_attack_files import long_header_ply

    session, _result, _scan = _pass(server, model_id, tmp_path, learning="iterate", seed=7)
    monkeypatch.setenv("LFD_UNSAFE_OPEN3D_PLY", "1")  # the subprocess inherits it
    with Client(server.base, _admin()) as client:
        live = client.open_session(policy="pid", dt=0.004)
        client.step(live["id"], 1, 0.004, 20.0, 7.0)
        r = client.http.post(
            f"/v1/sessions/{session['id']}/scan", files={"scan": ("s.ply", long_header_ply())}
        )
        assert r.status_code == 422, r.text
        assert "buffer overflow" in r.json()["detail"] or "Line too long" in r.json()["detail"]
        assert client.step(live["id"], 2, 0.008, 20.0, 7.0)["seq"] == 2
        client.close_session(live["id"])


def test_iterate_learns_u_and_the_next_pass_uses_it(server, model_id, tmp_path):
    first, result1, scan1 = _pass(server, model_id, tmp_path, learning="iterate", seed=5)
    with Client(server.base, _admin()) as client:
        out = client.attach_scan(first["id"], scan1, gain=0.5)
        # the scan's answer says how much of the pass ran above the model's force range
        beyond = out["beyond_range_share"]
        flagged = int(((result1.log.flags & 2) != 0).sum())  # Flag.EXTRAPOLATING
        assert beyond["rule"] == "slope" and beyond["cycles"] == flagged
        assert beyond["share"] == pytest.approx(flagged / len(result1.log.t))
        assert (beyond["warning"] is not None) == (beyond["share"] > 0.10)
        ff = out["feedforward"]
        assert ff["model_id"] == model_id and ff["version"] == 1 and ff["gain"] == 0.5
        doc = client.get(f"/v1/models/{model_id}/feedforward")
        assert doc["format"] == "lfd-deburr/feedforward@1" and doc["version"] == 1
        assert doc["history"][-1]["session_id"] == first["id"]
        assert client.get(f"/v1/models/{model_id}")["feedforward_version"] == 1
    second, result2, _ = _pass(server, model_id, tmp_path, learning="iterate", seed=6)
    assert second["feedforward_version"] == 1
    grid = doc["y0"] + doc["dy"] * np.arange(len(doc["u"]))
    assert np.abs(doc["u"]).max() > 1e-4
    # DMP-AL learns the tilt u_v(y) beside u(y), from the scan's line angles
    assert len(doc["v"]) == len(doc["u"]) and np.abs(doc["v"]).max() > 1e-5
    assert out["feedforward"]["v_max_deg"] == pytest.approx(np.abs(doc["v"]).max())
    with Client(server.base, _admin()) as client:
        # the same measurements to a plain and an iterate session: the answers differ by
        # u(y) and u_v(y) interpolated at each step's y (inside the limits); an iterate
        # session's rule above the model's range is 'slope' unless it names one
        plain = client.open_session(
            model_id=model_id, policy="dmp-al", dt=0.004, beyond_range="slope"
        )
        it = client.open_session(model_id=model_id, policy="dmp-al", dt=0.004, learning="iterate")
        assert it["beyond_range"] == "slope"
        ys = np.linspace(-1.0, 7.0, 60)
        for i, y in enumerate(ys, start=1):
            a = client.step(plain["id"], i, 0.004 * i, 22.0, 7.7, y=float(y))
            b = client.step(it["id"], i, 0.004 * i, 22.0, 7.7, y=float(y))
            if i > 10:  # past the rate limit's ramp
                assert b["dz"] - a["dz"] == pytest.approx(np.interp(y, grid, doc["u"]), abs=1e-9)
                assert b["dv"] - a["dv"] == pytest.approx(np.interp(y, grid, doc["v"]), abs=1e-9)
        # tight limits hold for the sum, whatever y does
        tight = client.open_session(
            model_id=model_id,
            policy="dmp-al",
            dt=0.004,
            learning="iterate",
            limits={"max_dz": 0.01, "max_rate": 0.5},
        )
        previous = 0.0
        rng = np.random.default_rng(0)
        for i in range(1, 80):
            y = float(rng.uniform(-5.0, 10.0))
            c = client.step(tight["id"], i, 0.004 * i, float(rng.uniform(0, 45)), 5.0, y=y)
            assert abs(c["dz"]) <= 0.01 + 1e-12
            assert abs(c["dz"] - previous) <= 0.5 * 0.004 + 1e-12
            previous = c["dz"]
        for s in (plain, it, tight):
            client.close_session(s["id"])


def test_summary_warns_when_a_pass_runs_beyond_the_force_range(server, model_id):
    """Steps above the model's training force range (below the force limit) are counted in
    the summary's ``beyond_range_share``, with a warning above 10 %; inside it, none."""
    with Client(server.base, _admin()) as client:
        pairs = client.artifact(model_id)["training"]["pairs"]["fn"]
        lo, hi = min(pairs), max(pairs)
        for fn, share in ((0.5 * (lo + hi), 0.0), (0.5 * (hi + 40.0), 1.0)):
            s = client.open_session(model_id=model_id, policy="dmp-al", dt=0.004)
            assert s["beyond_range"] == "hold"  # not iterating: the model's own rule
            for i in range(1, 11):
                client.step(s["id"], i, 0.004 * i, fn, 0.35 * fn, y=0.1 * i)
            beyond = client.close_session(s["id"])["beyond_range_share"]
            assert beyond["share"] == share and beyond["rule"] == "hold"
            assert beyond["cycles"] == 10 * share
            if share:
                assert "above the model's training force range" in beyond["warning"]
            else:
                assert beyond["warning"] is None


def test_two_cells_on_one_feedforward_never_lose_an_update(server, model_id, tmp_path):
    """Two iterate passes ran with the same u(y) version; the first scan updates it, the
    second is refused naming the current version (its cell runs the next pass with it),
    and a scan posted twice is refused the second time: every update kept is one a pass
    was run with, none silently replaced."""
    a, _, scan_a = _pass(server, model_id, tmp_path, learning="iterate", seed=11)
    b, _, scan_b = _pass(server, model_id, tmp_path, learning="iterate", seed=12)
    assert a["feedforward_version"] == b["feedforward_version"]
    ran_with = a["feedforward_version"] or 0
    with Client(server.base, _admin()) as client:
        out = client.attach_scan(a["id"], scan_a)
        assert out["feedforward"]["version"] == ran_with + 1
        with pytest.raises(ApiError) as refused:
            client.attach_scan(b["id"], scan_b)
        assert refused.value.status == 409 and f"version {ran_with + 1}" in refused.value.detail
        with pytest.raises(ApiError) as again:
            client.attach_scan(a["id"], scan_a)
        assert again.value.status == 409
        doc = client.get(f"/v1/models/{model_id}/feedforward")
        assert doc["version"] == ran_with + 1 and doc["history"][-1]["session_id"] == a["id"]
        assert client.get(f"/v1/models/{model_id}")["feedforward_version"] == ran_with + 1


def test_two_cells_on_one_model_keep_two_histories(server, model_id, tmp_path):
    """u(y) belongs to a cell: two cells iterate on one model and post their scans at the
    same time; each updates its own cell's feedforward (both 201, each version 1, each
    history naming its own session), the default cell is untouched, the next pass of each
    cell reads its own, and a scan posted twice is refused naming its cell's version."""
    from concurrent.futures import ThreadPoolExecutor

    a, _, scan_a = _pass(server, model_id, tmp_path, learning="iterate", seed=21, cell="cell-a")
    b, _, scan_b = _pass(server, model_id, tmp_path, learning="iterate", seed=22, cell="cell-b")
    assert (a["cell"], b["cell"]) == ("cell-a", "cell-b")
    assert a["feedforward_version"] == b["feedforward_version"] == 0
    with Client(server.base, _admin()) as client:
        before = client.get(f"/v1/models/{model_id}")["feedforward_version"]

        def post(args):
            with Client(server.base, _admin()) as c:
                return c.attach_scan(*args)

        with ThreadPoolExecutor(2) as pool:
            out_a, out_b = pool.map(post, [(a["id"], scan_a), (b["id"], scan_b)])
        assert (out_a["feedforward"]["cell"], out_a["feedforward"]["version"]) == ("cell-a", 1)
        assert (out_b["feedforward"]["cell"], out_b["feedforward"]["version"]) == ("cell-b", 1)
        doc_a = client.get(f"/v1/models/{model_id}/feedforward?cell=cell-a")
        doc_b = client.get(f"/v1/models/{model_id}/feedforward?cell=cell-b")
        assert [h["session_id"] for h in doc_a["history"]] == [a["id"]]
        assert [h["session_id"] for h in doc_b["history"]] == [b["id"]]
        assert doc_a["u"] != doc_b["u"]  # two passes, two noise seeds: two updates kept
        assert client.get(f"/v1/models/{model_id}")["feedforward_version"] == before
        with pytest.raises(ApiError) as again:
            client.attach_scan(a["id"], scan_a)
        assert again.value.status == 409 and "cell 'cell-a' is at version 1" in again.value.detail
        assert client.get(f"/v1/models/{model_id}/feedforward?cell=cell-a") == doc_a
        for cell in ("cell-a", "cell-b"):
            s = client.open_session(
                model_id=model_id, policy="dmp-al", dt=0.004, learning="iterate", cell=cell
            )
            assert s["feedforward_version"] == 1 and s["cell"] == cell
            client.close_session(s["id"])
        r = client.http.get(f"/v1/models/{model_id}/feedforward", params={"cell": "cell-z"})
        assert r.status_code == 404 and r.json()["field"] == "cell"
        r = client.http.post(
            "/v1/sessions",
            json={"model_id": model_id, "policy": "dmp-al", "dt": 0.004, "cell": "cell-a"},
        )
        assert r.status_code == 422 and r.json()["field"] == "cell"


def test_refine_names_parent_and_passes(server, model_id, tmp_path):
    session_id, dataset_id = server.state["pass"]
    with Client(server.base, _admin()) as client:
        parent = client.get(f"/v1/models/{model_id}")
        job = client.refine(model_id, [session_id], forgetting=0.5)
        assert job["lineage"]["parent"] == model_id
        child = client.wait(f"/v1/models/{job['id']}")
        assert child["status"] == "ready", child
        assert child["lineage"]["passes"] == [dataset_id]
        assert child["lineage"]["sessions"] == [session_id]
        assert child["dataset_ids"] == [*parent["dataset_ids"], dataset_id]
        artifact = client.artifact(child["id"])
        refined = artifact["training"]["refined_from"]
        assert refined["parent"] == model_id and refined["passes"] == [dataset_id]
        assert artifact["training"]["weights"] == child["lineage"]["weights"]
        # the chain: a refine of the refined model names it, and keeps the earlier pass
        second, _, scan = _pass(server, child["id"], tmp_path, seed=9)
        derived = client.attach_scan(second["id"], scan)["dataset"]["id"]
        grandchild = client.wait(f"/v1/models/{client.refine(child['id'], [second['id']])['id']}")
        assert grandchild["status"] == "ready", grandchild
        assert grandchild["lineage"]["parent"] == child["id"]
        assert grandchild["lineage"]["passes"] == [dataset_id, derived]
        # a session without a scan cannot be refined on
        s = client.open_session(model_id=model_id, policy="dmp-al", dt=0.004)
        client.close_session(s["id"])
        r = client.http.post(f"/v1/models/{model_id}/refine", json={"session_ids": [s["id"]]})
        assert r.status_code == 422 and r.json()["field"] == "session_ids.0"


def test_controller_key_sees_only_its_own_logs(server, model_id):
    other = make_key(server.base, "controller", server.data_dir, server.database_url)
    with Client(server.base, _admin()) as client:
        s = client.open_session(model_id=model_id, policy="dmp-al", dt=0.004)
        client.close_session(s["id"])
    r = httpx.get(f"{server.base}/v1/sessions/{s['id']}/log", headers=auth(other))
    assert r.status_code == 404


@pytest.fixture(scope="module")
def short_log_server(tmp_path_factory):
    yield from serve_for_module("sqlite", tmp_path_factory, "short-log", session_log_rows=3)


def test_a_log_keeps_its_first_rows_and_counts_the_rest(short_log_server):
    """Beyond ``session_log_rows`` the steps are still answered; the log keeps the first
    rows, and the summary counts what it did not keep."""
    with Client(short_log_server.base, _admin()) as client:
        s = client.open_session(policy="pid", dt=0.004)
        answers = [client.step(s["id"], i, 0.004 * i, 20.0, 7.0, y=0.1 * i) for i in range(1, 8)]
        assert len(answers) == 7 and all(a["seq"] == i for i, a in enumerate(answers, start=1))
        summary = client.close_session(s["id"])
        assert summary["log"] == {"rows": 3, "dropped": 4}
        rows = list(csv.DictReader(io.StringIO(client.session_log(s["id"]))))
    assert [int(r["counter"]) for r in rows] == [1, 2, 3]
