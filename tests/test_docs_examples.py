"""Docs that cannot drift: the routes table of docs/api.md is the service's router table
(paths, methods and roles), and the curl quick start of service/README.md gives, against
a real server on the sample data, the very numbers it prints."""

from __future__ import annotations

import json
import re
from pathlib import Path

import httpx
import pytest
from service_support import SAMPLES, ThreadServer, auth, wait_job, zip_dataset

ROOT = Path(__file__).resolve().parents[1]
ROLES = {"admin", "engineer", "controller", "cell"}
#: routes of the documentation pages themselves (docs/api.md says where they are)
DOC_PAGES = {"/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc", "/docs-assets"}


def _norm(path: str) -> str:
    return re.sub(r"\{[^}]+\}", "{}", path.split("?")[0])


def documented_routes() -> dict:
    """``{(METHOD, path): role cell}`` of the Routes table of docs/api.md."""
    text = (ROOT / "docs" / "api.md").read_text()
    table = text.split("## Routes\n", 1)[1].split("\n\n| method")[1].split("\n\n")[0]
    out = {}
    for line in table.splitlines()[2:]:
        cells = [c.strip() for c in line.strip("|").split(" | ")]
        method = path = None
        for item in re.findall(r"`([^`]+)`", cells[0]):
            if item.startswith("."):  # `.html`: the previous path with another suffix
                path = re.sub(r"\.\w+$", item, path)
            else:
                method, path = item.split(" ", 1)
            out[(method, _norm(path))] = cells[1]
    return out


def _roles_of(route) -> set | None:
    """The roles ``service.auth.require`` admits on ``route`` (None: it does not use it)."""
    stack = list(route.dependant.dependencies)
    while stack:
        dep = stack.pop()
        call = dep.call
        if getattr(call, "__qualname__", "") == "require.<locals>.dependency":
            (allowed,) = [
                c.cell_contents for c in call.__closure__ if isinstance(c.cell_contents, frozenset)
            ]
            return set(allowed)
        stack.extend(dep.dependencies)
    return None


def app_routes(app) -> dict:
    """``{(METHOD, path): roles or None}`` of every route the app answers."""
    out = {}
    stack = list(app.routes)
    while stack:
        r = stack.pop()
        inner = getattr(r, "original_router", None)
        if inner is not None:
            stack.extend(inner.routes)
            continue
        path = getattr(r, "path", None)
        if path is None or path in DOC_PAGES:
            continue
        methods = getattr(r, "methods", None)
        if methods is None:  # a WebSocket route
            out[("WS", _norm(path))] = None
            continue
        roles = _roles_of(r) if hasattr(r, "dependant") else None
        for m in methods - {"HEAD"}:
            out[(m, _norm(path))] = roles
    return out


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    from service.app import create_app
    from service.settings import Settings

    d = tmp_path_factory.mktemp("routes")
    return create_app(Settings(data_dir=d, admin_key="x" * 24, job_warm_up=False))


def test_the_routes_table_is_the_router_table(app):
    documented = documented_routes()
    built = app_routes(app)
    assert sorted(set(built) - set(documented)) == [], "built but not in docs/api.md"
    assert sorted(set(documented) - set(built)) == [], "in docs/api.md but not built"
    for route, cell in documented.items():
        words = {w.strip() for w in cell.split(",")}
        if not words <= ROLES:  # "none", "the session's key": no role check to compare
            continue
        assert built[route] is not None, route
        assert built[route] - {"admin"} == words - {"admin"} or built[route] == words, (
            route,
            cell,
            built[route],
        )


def test_no_stale_not_built_list():
    for doc in ("docs/api.md", "docs/design.md"):
        assert "Not built:" not in (ROOT / doc).read_text(), doc


# -- the curl quick start of service/README.md --------------------------------------------
README_CURL = (
    (ROOT / "service" / "README.md")
    .read_text()
    .split("## Quick start with curl", 1)[1]
    .split("\n## ", 1)[0]
)


def _readme_steps() -> list[dict]:
    """The answers of the three documented steps."""
    section = README_CURL
    return [json.loads(m) for m in re.findall(r'^\s+(\{"seq":\d+,"dz".*\})$', section, re.M)]


def _readme_requests() -> tuple[dict, dict, list[dict]]:
    section = README_CURL
    bodies = [json.loads(b) for b in re.findall(r"-d '(\{.*?\})'", section)]
    model = next(b for b in bodies if "dataset_ids" in b)
    session = next(b for b in bodies if "policy" in b)
    steps = [b for b in bodies if "seq" in b and isinstance(b.get("fn"), float)]
    return model, session, steps


def test_the_curl_quick_start_gives_the_numbers_it_prints(tmp_path):
    want = _readme_steps()
    model_body, session_body, steps = _readme_requests()
    assert len(want) == len(steps) == 3
    srv = ThreadServer(tmp_path / "qs", job_warm_up=False).start()
    try:
        with httpx.Client(base_url=srv.base, headers=auth(), timeout=120) as c:
            r = c.post(
                "/v1/datasets",
                files={"bundle": ("ramp-450.zip", zip_dataset(SAMPLES / "ramp-450"))},
            )
            assert r.status_code == 201, r.text
            dataset = r.json()
            model_body = model_body | {"dataset_ids": [dataset["id"]]}
            r = c.post("/v1/models", json=model_body)
            assert r.status_code == 202, r.text
            model = wait_job(c, f"/v1/models/{r.json()['id']}", timeout=900)
            assert model["status"] == "ready", model
            loop_gain = model["metrics"]["loop_gain"]["value"]
            r = c.post("/v1/sessions", json=session_body | {"model_id": model["id"]})
            assert r.status_code == 201, r.text
            sid = r.json()["id"]
            got = [c.post(f"/v1/sessions/{sid}/step", json=s).json() for s in steps]
            c.delete(f"/v1/sessions/{sid}")
    finally:
        srv.stop()
    # content-addressed: the printed dataset id is this sample's
    assert f'{{"id":"{dataset["id"]}","kind":"deflection","name":"ramp-450"' in README_CURL
    assert (
        f'"fn_range_n":{json.dumps(dataset["summary"]["fn_range_n"], separators=(",", ":"))}'
        in (README_CURL.replace("\n     ", ""))
    )
    printed_gain = float(re.search(r'"loop_gain":([-\d.e]+)\}', README_CURL).group(1))
    assert loop_gain == pytest.approx(printed_gain, rel=1e-9)
    # the same model from the same sample data answers as printed (to the last digits the
    # float formatting shows; BLAS sums may differ in the last bits between machines)
    for g, w in zip(got, want):
        assert g["seq"] == w["seq"] and g["flags"] == w["flags"]
        for k in ("dz", "dv", "dx"):
            assert g[k] == pytest.approx(w[k], rel=1e-9, abs=1e-12), (k, g, w)


# -- the AsyncAPI document says what the stream accepts ------------------------------------
def _allows_null(prop: dict) -> bool:
    return prop.get("type") == "null" or any(o.get("type") == "null" for o in prop.get("anyOf", []))


def test_asyncapi_optional_fields_are_absent_never_null():
    """The step message's optional fields may be left out but not sent as null (the parser
    refuses null), so no schema may offer `"default": null` on a field that cannot be
    null; and the parser does refuse each of them as null."""
    from service.asyncapi import asyncapi_document
    from service.sessions import StepError, parse_step_full

    doc = asyncapi_document("test")
    for name, schema in doc["components"]["schemas"].items():
        for field, prop in schema.get("properties", {}).items():
            if prop.get("default", 0) is None:
                assert _allows_null(prop), (name, field, prop)
    step = doc["components"]["schemas"]["StepIn"]
    optional = set(step["properties"]) - set(step.get("required", []))
    assert {"fn", "ft", "wrench", "orientation", "y"} <= optional
    for field in sorted(optional - {"type"}):
        with pytest.raises(StepError):
            parse_step_full(json.dumps({"seq": 1, "t": 0.004, "fn": 1.0} | {field: None}))


# -- the Python quick start of service/README.md ------------------------------------------
README_PY = (ROOT / "service" / "README.md").read_text().split("## Quick start in Python", 1)[1]


def _answer_of(line: str) -> dict:
    import ast

    return ast.literal_eval(line.split(" ", 1)[1].strip())


def test_the_python_quick_start_prints_what_it_says(tmp_path):
    """The quick start's code, run as a script against a real server: the lines of its
    documented output that do not depend on timing (the dataset, the last answer of the
    1000-cycle stream, the cycle count, the async answer) are what it prints."""
    import os
    import subprocess
    import sys

    code = README_PY.split("```python\n", 1)[1].split("```", 1)[0]
    after = README_PY.split("python quickstart.py`", 1)[1].split("\n\n", 1)[1]
    printed = after.split("\n\n", 1)[0]  # the indented block after that sentence
    want = {line.split()[0]: line.strip() for line in printed.splitlines() if line.strip()}
    script = tmp_path / "quickstart.py"
    script.write_text(code)
    srv = ThreadServer(tmp_path / "qs", job_warm_up=False).start()
    try:
        env = dict(os.environ, LFD_URL=srv.base, LFD_KEY=auth()["Authorization"].split()[1])
        run = subprocess.run(
            [sys.executable, str(script)],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            timeout=900,
        )
    finally:
        srv.stop()
    assert run.returncode == 0, run.stderr[-2000:]
    got = {line.split()[0]: line.strip() for line in run.stdout.splitlines() if line.strip()}
    assert got["dataset"] == want["dataset"]
    assert got["cycles"].split(" latency")[0] == want["cycles"].split(" latency")[0]
    for key in ("last", "async"):
        g, w = (
            _answer_of(got[key].removeprefix("last ")),
            _answer_of(want[key].removeprefix("last ")),
        )
        assert g["seq"] == w["seq"] and g["flags"] == w["flags"], (g, w)
        for k in ("dz", "dv", "dx"):
            assert g[k] == pytest.approx(w[k], rel=1e-9, abs=1e-12), (key, k, g, w)


def test_the_documented_report_body_is_what_the_service_takes():
    """docs/api.md's `POST /v1/reports` example is a body the request schema accepts, and
    it sets what the text says it does."""
    from service.schemas import ReportIn

    text = (ROOT / "docs" / "api.md").read_text().split("## Reports\n", 1)[1]
    example = text.split("):\n\n", 1)[1].split("\n\n", 1)[0]
    body = ReportIn.model_validate(json.loads(example))
    fields = body.analysis.config_fields()
    assert body.baseline == "part-01" and fields["flatness_method"] == "filtered"
    assert fields["outlier_neighbours"] == 20 and fields["voxel_size"] == 0.05
    assert len(fields["corners"]) == 4
