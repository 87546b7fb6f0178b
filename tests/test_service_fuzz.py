"""Schemathesis against ``/openapi.json`` of a live server: every operation, with valid data
(the schema's) and invalid data (malformed JSON, wrong types, missing fields, huge numbers,
NaN...), must answer as documented and never 5xx.

Every operation is reached: the run is authenticated with the admin key, and the fixtures
below create a dataset, a model (with a feedforward), a session, a report, a calibration
and a key through the API (the key in the database, as ``lfd-deburr keys create`` does),
whose ids resolve the path parameters; a ``DELETE`` gets a resource of its own so the
others stay. The verdict is schemathesis's exit status and its JUnit report, never words in
its output: its JUnit report names every operation of the schema with no failure, and
``warnings.fail-on`` fails the run for an operation that answered only 401/403.

The schemas say what validation accepts (bounds, patterns, enums, a model's ``config`` by
its ``kind``, a bundle *or* a manifest, unique ``session_ids``, the tolerance names), so
valid generated data is accepted; what a schema cannot say the hooks
(``tests/fuzz_hooks.py``) put into a share of the bodies, leaving the rest as generated:
ids that name stored resources (``dataset_ids``, ``session_ids``, ``model_id``,
``scans[].dataset_id``), real files (a sample bundle for ``POST /v1/datasets``, the pass's
scan for ``POST …/scan``, on a session without learning so it may be attached again) and a
report's ``baseline`` among its labels. The run fails for an operation that answered only
401/403 (``missing_auth``), only 404 (``missing_test_data``) or refused every valid case
of a phase (``validation_mismatch``). Every status an answer has is documented
(``status_code_conformance``). ``LFD_FUZZ_LOG=path`` logs every answer (see the hooks).

Bounded: a few examples per operation; a few real uploads per phase.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import httpx
import pytest
from service_support import (
    ADMIN_KEY,
    SAMPLES,
    ThreadServer,
    auth,
    register_model,
    wait_job,
    zip_dataset,
)

ST = Path(sys.executable).with_name("st")
#: examples per operation and phase; the whole run stays within a few minutes on 2 cores
EXAMPLES = 8


def _toml(value) -> str:
    return json.dumps(value)  # a JSON string or number is a TOML one


def _path_parameters(operations, ids: dict, own: dict) -> dict:
    """``{(method, path): {name: value}}`` for each operation with path parameters: the
    shared ids, or a resource of its own for each ``(method, path)`` in ``own``."""
    out = {}
    for method, path in sorted(operations):
        names = [n for n in ids if "{" + n + "}" in path]
        if names:
            out[method, path] = {n: own.get((method, path), {}).get(n, ids[n]) for n in names}
    return out


def _config(path_parameters: dict) -> str:
    """schemathesis.toml: the warnings that fail the run, and each operation's path
    parameters (:func:`_path_parameters`)."""
    lines = [
        "[warnings]",
        # an operation that answered only 401/403 (not authenticated), only 404 (missing
        # test data) or refused all its valid data ("schema constraints don't match API
        # validation") fails the run (see the module doc)
        'fail-on = ["missing_auth", "missing_test_data", "validation_mismatch"]',
    ]
    for (method, path), params in path_parameters.items():
        lines += [
            "",
            "[[operations]]",
            f"include-path = {_toml(path)}",
            f"include-method = {_toml(method)}",
            "parameters = { " + ", ".join(f"{k} = {_toml(v)}" for k, v in params.items()) + " }",
        ]
    return "\n".join(lines) + "\n"


def _scanned_pass(srv, model_id: str, tmp_path: Path, learning: str | None) -> tuple[str, Path]:
    """A closed session that sent y, with its scan attached (the session gets a derived
    dataset; with ``learning="iterate"`` the model a feedforward u(y)): its id and the scan
    file."""
    from lfd_deburr.metrology import write_scan
    from lfd_deburr.sim import learning_cell, run_pass
    from lfd_deburr.sim.profiles import make_profile
    from service.client import Client, RemotePathPolicy

    cell = learning_cell(feed=2.0)
    with Client(srv.base, ADMIN_KEY) as client:
        opts = {"learning": learning} if learning else {}
        session = client.open_session(model_id=model_id, policy="dmp-al", dt=cell.dt, **opts)
        policy = RemotePathPolicy(client, session)
        try:
            result = run_pass(
                make_profile("straight", depth=0.45, length=4.0), policy, cell, seed=3
            )
        finally:
            policy.close()
            client.close_session(session["id"])
        scan = write_scan(tmp_path / f"scan-{learning}.csv", result.scan.points)
        out = client.attach_scan(session["id"], scan)
    assert (out["feedforward"] is not None) == (learning == "iterate"), out
    return session["id"], scan


def _resources(srv, tmp_path: Path) -> tuple[dict, dict]:
    """(ids every operation uses, {(method, path): ids of its own})."""
    from service.auth import create_key

    with httpx.Client(base_url=srv.base, headers=auth(), timeout=120) as c:

        def upload(name):
            r = c.post(
                "/v1/datasets", files={"bundle": (f"{name}.zip", zip_dataset(SAMPLES / name))}
            )
            assert r.status_code == 201, r.text
            return r.json()["id"]

        dataset, dataset_gone = upload("ramp-450"), upload("straight-450")
        demos = [upload("demo-1"), upload("demo-2")]
        # ready models in the server's store as a finished training job leaves them (a
        # training job is test_service_api's; here it would only cost minutes under load)
        model = register_model(srv, "md_fuzz")
        model_gone = register_model(srv, "md_fuzz_delete_me")
        scanned, _ = _scanned_pass(srv, model, tmp_path, "iterate")
        # no learning: its scan may be attached again and again (an iterate session's
        # second scan is a 409, its feedforward moved on)
        rescanned, scan_file = _scanned_pass(srv, model, tmp_path, None)
        bundle = tmp_path / "bundle.zip"
        bundle.write_bytes(zip_dataset(SAMPLES / "ramp-450"))  # stored already: a 200

        def open_session():
            r = c.post("/v1/sessions", json={"model_id": model, "policy": "dmp-al", "dt": 0.004})
            assert r.status_code == 201, r.text
            return r.json()["id"]

        session, session_gone = open_session(), open_session()

        def report():
            r = c.post("/v1/reports", json={"scans": [{"dataset_id": dataset, "label": "a"}]})
            assert r.status_code == 202, r.text
            doc = wait_job(c, f"/v1/reports/{r.json()['id']}", timeout=900)
            assert doc["status"] == "ready", doc
            return doc["id"]

        report_id, report_gone = report(), report()
        r = c.post("/v1/calibrations", json={"cell_name": "fuzz-cell", "force_limit": 45.0})
        assert r.status_code in (200, 201), r.text
        calibration = r.json()["id"]
    with srv.app.state.lfd.db() as db:
        _, key_row = create_key(db, "engineer", "fuzz: to be revoked")
        key_id = key_row.id
    ids = {
        "dataset_id": dataset,
        "model_id": model,
        "session_id": session,
        "report_id": report_id,
        "calibration_id": calibration,
        "key_id": key_id,
    }
    # ids inside bodies, for the hooks (tests/fuzz_hooks.py)
    ids["in_bodies"] = {
        "datasets": [dataset],
        "skill_datasets": demos,
        "scanned_sessions": [scanned],
        "model": model,
        "calibration": calibration,
        # real contents for a share of the valid bodies of the uploads
        "files": {"bundle": str(bundle), "scan": str(scan_file)},
    }
    own = {
        ("DELETE", "/v1/datasets/{dataset_id}"): {"dataset_id": dataset_gone},
        ("DELETE", "/v1/models/{model_id}"): {"model_id": model_gone},
        ("DELETE", "/v1/sessions/{session_id}"): {"session_id": session_gone},
        ("DELETE", "/v1/reports/{report_id}"): {"report_id": report_gone},
        # a closed session that sent y, without learning: its scan may be attached again
        ("POST", "/v1/sessions/{session_id}/scan"): {"session_id": rescanned},
    }
    return ids, own


@pytest.mark.timeout(1800)  # the fixtures train a model and build two reports first
@pytest.mark.skipif(
    not ST.exists() and shutil.which("st") is None,
    reason="schemathesis is not installed (dev extra)",
)
def test_schemathesis_reaches_every_operation_and_finds_no_server_error(tmp_path):
    srv = ThreadServer(tmp_path / "data").start()
    try:
        ids, own = _resources(srv, tmp_path)
        in_bodies = ids.pop("in_bodies")
        spec = httpx.get(f"{srv.base}/openapi.json").json()
        operations = {(m.upper(), p) for p, ops in spec["paths"].items() for m in ops}
        config = tmp_path / "schemathesis.toml"
        path_parameters = _path_parameters(operations, ids, own)
        config.write_text(_config(path_parameters))
        # the hooks set them again (see tests/fuzz_hooks.py)
        in_bodies["paths"] = {f"{m} {p}": v for (m, p), v in path_parameters.items()}
        junit = tmp_path / "junit.xml"
        st = str(ST) if ST.exists() else shutil.which("st")
        proc = subprocess.run(
            [
                st,
                "--config-file",
                str(config),
                "run",
                f"{srv.base}/openapi.json",
                "--checks",
                # no 5xx; every answer's status documented, its body as its schema says
                "not_a_server_error,status_code_conformance,response_schema_conformance",
                "--phases",
                "examples,coverage,fuzzing",
                "--mode",
                "all",
                "--max-examples",
                str(EXAMPLES),
                "--request-timeout",
                "60",
                "--generation-deterministic",
                "--header",
                f"Authorization: Bearer {ADMIN_KEY}",
                "--workers",
                "1",
                "--report",
                "junit",
                "--report-junit-path",
                str(junit),
            ],
            capture_output=True,
            text=True,
            timeout=900,
            cwd=tmp_path,
            env=dict(
                os.environ,
                SCHEMATHESIS_HOOKS="fuzz_hooks",
                PYTHONPATH=str(Path(__file__).parent),
                LFD_FUZZ_IDS=json.dumps(in_bodies),
            ),
        )
    finally:
        srv.stop()
    out = proc.stdout + proc.stderr
    (tmp_path / "st.out").write_text(out)
    assert junit.exists(), out[-6000:]
    cases = ET.parse(junit).getroot().iter("testcase")
    verdicts = {}
    for case in cases:
        bad = [e for e in case if e.tag in ("failure", "error", "skipped")]
        verdicts[case.get("name")] = [
            (e.tag, (e.get("message") or e.text or "")[:300]) for e in bad
        ]
    failing = {name: v for name, v in verdicts.items() if v}
    assert not failing, json.dumps(failing, indent=1)[:6000]
    # every operation of the schema was tested
    tested = {tuple(name.split(" ", 1)) for name in verdicts}
    assert operations <= tested, sorted(operations - tested)
    assert proc.returncode == 0, out[-6000:]
