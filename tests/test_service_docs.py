"""The service's documentation: offline /docs and /redoc, a complete OpenAPI document, the
WebSocket stream's AsyncAPI contract checked against a live session's real messages, and
the one definition of the step message."""

from __future__ import annotations

import json
import shutil
import subprocess

import httpx
import jsonschema
import pytest
from service_support import ADMIN_KEY, ThreadServer, auth
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from service.schemas import StepIn
from service.sessions import StepError, parse_step

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    srv = ThreadServer(tmp_path_factory.mktemp("docs"), job_warm_up=False).start()
    try:
        yield srv
    finally:
        srv.stop()


def _chromium(tmp_path, *args, url):
    # The network is off for the browser: every name but loopback fails to resolve, and
    # anything that still tries goes to a proxy that is not there (loopback bypasses it).
    flags = [
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
        "--proxy-server=http://127.0.0.1:9",
        f"--user-data-dir={tmp_path / 'profile'}",
        "--virtual-time-budget=15000",
        "--run-all-compositor-stages-before-draw",
    ]
    return subprocess.run(
        [CHROMIUM, *flags, *args, url], capture_output=True, text=True, timeout=120
    )


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is installed by scripts/setup.sh --test")
def test_docs_render_the_operations_with_the_network_off(server, tmp_path):
    page = httpx.get(f"{server.base}/docs").text
    assert "cdn" not in page and "/docs-assets/swagger-ui-bundle.js" in page
    dom = _chromium(tmp_path, "--dump-dom", url=f"{server.base}/docs").stdout
    # Swagger UI ran (its script came from the service) and drew the operations.
    assert 'class="swagger-ui' in dom and "opblock-summary" in dom, dom[-2000:]
    assert "Open a session (correction or skill policy)" in dom
    assert 'data-path="/v1/sessions/{session_id}/step"' in dom
    assert "authorize" in dom  # the bearer scheme's Authorize button
    shot = tmp_path / "docs.png"
    _chromium(
        tmp_path, "--window-size=1200,1600", f"--screenshot={shot}", url=f"{server.base}/docs"
    )
    import matplotlib.image

    pixels = matplotlib.image.imread(shot)[..., :3]
    assert pixels.shape[0] >= 1600 and pixels.std() > 0.05  # not a blank page
    # ReDoc too (no web fonts: they would come from the internet).
    page = httpx.get(f"{server.base}/redoc").text
    assert "fonts.googleapis" not in page and "/docs-assets/redoc.standalone.js" in page
    dom = _chromium(tmp_path, "--dump-dom", url=f"{server.base}/redoc").stdout
    assert "Open a session (correction or skill policy)" in dom, dom[-2000:]


def test_docs_assets_are_served_by_the_service(server):
    for name in ("swagger-ui-bundle.js", "swagger-ui.css", "redoc.standalone.js"):
        r = httpx.get(f"{server.base}/docs-assets/{name}")
        assert r.status_code == 200 and len(r.content) > 50_000, name


@pytest.fixture(scope="module")
def openapi(server):
    return httpx.get(f"{server.base}/openapi.json").json()


def test_openapi_declares_the_bearer_scheme(openapi):
    scheme = openapi["components"]["securitySchemes"]["bearer"]
    assert scheme == {**scheme, "type": "http", "scheme": "bearer"}
    assert openapi["security"] == [{"bearer": []}]
    assert openapi["paths"]["/v1/health"]["get"]["security"] == []
    assert "security" not in openapi["paths"]["/v1/models"]["post"]  # the global one applies


def _props(openapi, name):
    return openapi["components"]["schemas"][name]["properties"]


def test_training_settings_are_typed_and_complete(openapi):
    from lfd_deburr.skills.skill import SkillConfig
    from lfd_deburr.training.fitting import TrainConfig
    from service.routers.models import check_config

    comp = _props(openapi, "TrainConfigIn")
    skill = _props(openapi, "SkillConfigIn")
    # every setting the 202 answer echoes (the trainer's full config) is documented
    assert set(check_config({})) == set(comp) == set(TrainConfig.model_fields)
    assert set(skill) == set(SkillConfig.model_fields)
    for props in (comp, skill):
        for name, prop in props.items():
            assert prop.get("description"), name
    assert (
        comp["force_limit"]["exclusiveMinimum"] == 0 and "(N)" in comp["force_limit"]["description"]
    )
    assert "(s)" in comp["tau_min"]["description"]
    config = _props(openapi, "ModelIn")["config"]
    assert {r["$ref"].rsplit("/", 1)[1] for r in config["anyOf"]} == {
        "TrainConfigIn",
        "SkillConfigIn",
    }


def test_report_reference_and_calibration_body_are_typed(openapi):
    ref = _props(openapi, "ReportIn")["reference"]
    assert {r["$ref"].rsplit("/", 1)[1] for r in ref["anyOf"]} == {
        "PlaneReferenceIn",
        "FitReferenceIn",
    }
    for name in ("PlaneReferenceIn", "FitReferenceIn"):
        for field, prop in _props(openapi, name).items():
            assert prop.get("description"), (name, field)
    assert "(mm)" in _props(openapi, "PlaneReferenceIn")["z"]["description"]
    body = openapi["paths"]["/v1/calibrations"]["post"]["requestBody"]["content"]
    assert body["application/json"]["schema"] == {"$ref": "#/components/schemas/CalibrationProfile"}
    assert "force_limit" in _props(openapi, "CalibrationProfile")


def test_typed_reference_is_checked_with_the_field_named(server):
    with httpx.Client(base_url=server.base, headers=auth(), timeout=30) as c:
        for reference, field in (
            ({"type": "plane", "z": "0"}, "reference.z"),
            ({"type": "fit", "threshold": -1.0}, "reference.threshold"),
            ({"type": "cone"}, "reference.type"),
            ({"type": "plane", "z": 0.0, "d": 1.0}, "reference.d"),
        ):
            r = c.post(
                "/v1/reports",
                json={"scans": [{"dataset_id": "ds_x", "label": "A"}], "reference": reference},
            )
            assert r.status_code == 422 and r.json()["field"] == field, r.text


# -- the step message: one definition -----------------------------------------------------
STEP_CASES = [
    {"seq": 1, "t": 0.0, "fn": 1.0, "ft": 2.0},
    {"seq": 1, "t": 0, "fn": 1},
    {"seq": 1, "t": 0.0, "fn": 1.0, "type": "step"},
    {"seq": 1, "t": 0.0, "fn": 1.0, "type": "auth"},
    {"seq": 1, "t": 0.0, "fn": 1.0, "extra": 1},
    {"seq": 1, "t": 0.0},
    {"seq": -1, "t": 0.0, "fn": 1.0},
    {"seq": 2**63, "t": 0.0, "fn": 1.0},
    {"seq": 1.0, "t": 0.0, "fn": 1.0},
    {"seq": True, "t": 0.0, "fn": 1.0},
    {"t": 0.0, "fn": 1.0},
    {"seq": 1, "t": "0", "fn": 1.0},
    {"seq": 1, "t": 0.0, "fn": None},
    {"seq": 1, "t": 0.0, "fn": True},
    {"seq": 1, "t": 0.0, "ft": 1.0},
    {"seq": 1, "t": 0.0, "wrench": [0.0] * 6, "orientation": [0.0, 0.0, -1.0]},
    {
        "seq": 1,
        "t": 0.0,
        "wrench": [0.0] * 6,
        "orientation": [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]],
    },
    {"seq": 1, "t": 0.0, "wrench": [0.0] * 6, "orientation": [[1.0, 0, 0], 0.0, 1.0]},
    {"seq": 1, "t": 0.0, "wrench": [0.0] * 6, "orientation": [0.0, 1.0]},
    {"seq": 1, "t": 0.0, "wrench": [0.0] * 5, "orientation": [0.0, 0.0, 1.0]},
    {"seq": 1, "t": 0.0, "wrench": [0.0] * 6},
    {"seq": 1, "t": 0.0, "wrench": [0.0] * 6, "orientation": [0.0, 0.0, 1.0], "ft": 1.0},
    {"seq": 1, "t": 0.0, "fn": 1.0, "wrench": [0.0] * 6, "orientation": [0.0, 0.0, 1.0]},
    {"seq": 1, "t": 0.0, "fn": 1.0, "orientation": [0.0, 0.0, 1.0]},
    {"seq": 1, "t": 0.0, "wrench": [0.0, "x", 0, 0, 0, 0], "orientation": [0.0, 0.0, 1.0]},
    [1, 2],
    "step",
]


@pytest.mark.parametrize("message", STEP_CASES, ids=lambda m: json.dumps(m)[:60])
def test_parser_and_documented_schema_agree(message):
    text = json.dumps(message)
    try:
        parse_step(text)
        parsed = True
    except StepError:
        parsed = False
    try:
        StepIn.model_validate_json(text)
        documented = True
    except ValueError:
        documented = False
    assert parsed == documented, (message, parsed, documented)


def test_parser_takes_exactly_the_documented_fields():
    from service import sessions

    assert sessions._ALLOWED == set(StepIn.model_fields)


def test_an_error_names_the_seq_it_refuses_whenever_readable():
    for message, seq in (
        ({"seq": 7, "t": 0.0, "fn": 1.0, "bogus": 1}, 7),
        ({"seq": 7, "t": "x", "fn": 1.0}, 7),
        ({"seq": 7, "t": 0.0, "fn": 1.0, "type": "nope"}, 7),
        ({"seq": -7, "t": 0.0, "fn": 1.0}, -7),
        ({"seq": "7", "t": 0.0, "fn": 1.0}, None),
        ({"t": 0.0, "fn": 1.0, "bogus": 1}, None),
    ):
        with pytest.raises(StepError) as err:
            parse_step(json.dumps(message))
        assert err.value.seq == seq, message


# -- the stream's contract ----------------------------------------------------------------
def _validator(document: dict, message: str):
    payload = document["components"]["messages"][message]["payload"]
    return jsonschema.Draft202012Validator({**payload, "components": document["components"]})


def test_asyncapi_document_validates_a_live_sessions_messages(server):
    doc = httpx.get(f"{server.base}/v1/asyncapi.json").json()
    assert doc["asyncapi"] == "3.0.0"
    channel = doc["channels"]["stream"]
    assert channel["address"] == "/v1/sessions/{session_id}/stream"
    assert set(channel["x-close-codes"]) >= {"1008", "4404", "4409"}
    # every reference in the document resolves
    text = json.dumps(doc)
    for ref in {part.split('"')[0] for part in text.split('"$ref": "#/')[1:]}:
        node = doc
        for key in ref.split("/"):
            node = node[key]
    for name in ("auth", "step", "authOk", "correction", "skillReference", "error"):
        jsonschema.Draft202012Validator.check_schema(doc["components"]["messages"][name]["payload"])
    step_in, auth_in = _validator(doc, "step"), _validator(doc, "auth")
    correction, auth_ok, error = (
        _validator(doc, "correction"),
        _validator(doc, "authOk"),
        _validator(doc, "error"),
    )

    with httpx.Client(base_url=server.base, headers=auth(), timeout=30) as c:
        session = c.post("/v1/sessions", json={"policy": "pid", "dt": 0.004}).json()
    url = f"{server.ws_base}/v1/sessions/{session['id']}/stream"
    received = []
    with connect(url, open_timeout=10) as ws:  # authenticated by message
        sent = {"type": "auth", "key": ADMIN_KEY}
        auth_in.validate(sent)
        ws.send(json.dumps(sent))
        answer = json.loads(ws.recv(timeout=10))
        auth_ok.validate(answer)
        for seq in range(1, 21):
            sent = {"seq": seq, "t": seq * 0.004, "fn": 20.0 + seq * 0.1, "ft": 5.0}
            step_in.validate(sent)
            ws.send(json.dumps(sent))
            answer = json.loads(ws.recv(timeout=10))
            correction.validate(answer)
            received.append(answer)
        for bad in ('{"seq": 21, "t": 0.1, "fn": "x"}', "not json", '{"seq": 22, "t": 1.0}'):
            with pytest.raises(jsonschema.ValidationError):
                step_in.validate(json.loads(bad) if bad.startswith("{") else bad)
            ws.send(bad)
            answer = json.loads(ws.recv(timeout=10))
            error.validate(answer)
            assert answer["status"] == 422 and answer["title"] == "Unprocessable Content"
            received.append(answer)
        assert [a["seq"] for a in received[-3:]] == [21, None, 22]
        # a second driver is refused with 4409, after an error message
        with connect(url, additional_headers=auth(), open_timeout=10) as second:
            answer = json.loads(second.recv(timeout=10))
            error.validate(answer)
            assert answer["status"] == 409
            with pytest.raises(ConnectionClosed):
                second.recv(timeout=10)
            assert second.close_code == 4409
        # closing the session closes the stream with 4404 at its next message
        with httpx.Client(base_url=server.base, headers=auth(), timeout=30) as c:
            assert c.delete(f"/v1/sessions/{session['id']}").status_code == 200
        ws.send(json.dumps({"seq": 30, "t": 0.2, "fn": 1.0}))
        answer = json.loads(ws.recv(timeout=10))
        error.validate(answer)
        assert answer["status"] == 404 and answer["seq"] == 30
        with pytest.raises(ConnectionClosed):
            ws.recv(timeout=10)
        assert ws.close_code == 4404
    # an unknown key: an error message, then 1008
    with connect(
        url, additional_headers={"Authorization": "Bearer lfd_nope"}, open_timeout=10
    ) as ws:
        answer = json.loads(ws.recv(timeout=10))
        error.validate(answer)
        assert answer["status"] == 401 and answer["title"] == "Unauthorized"
        with pytest.raises(ConnectionClosed):
            ws.recv(timeout=10)
        assert ws.close_code == 1008


def test_error_answers_are_the_same_over_http_and_websocket(server):
    with httpx.Client(base_url=server.base, headers=auth(), timeout=30) as c:
        session = c.post("/v1/sessions", json={"policy": "none", "dt": 0.004}).json()
        bad = '{"seq": 5, "t": 0.01, "fn": 1.0, "torque": 3}'
        http_answer = c.post(
            f"/v1/sessions/{session['id']}/step",
            content=bad,
            headers={"Content-Type": "application/json"},
        )
        assert http_answer.status_code == 422
        problem = http_answer.json()
        with connect(
            f"{server.ws_base}/v1/sessions/{session['id']}/stream",
            additional_headers=auth(),
            open_timeout=10,
        ) as ws:
            ws.send(bad)
            ws_answer = json.loads(ws.recv(timeout=10))
        c.delete(f"/v1/sessions/{session['id']}")
    assert ws_answer["type"] == "error"
    for key in ("status", "title", "detail", "field", "seq"):
        assert ws_answer[key] == problem[key], key
    assert problem["seq"] == 5 and problem["field"] == "torque"


def test_asyncapi_document_validates_a_skill_sessions_answers(server):
    from service_support import SAMPLES, wait_job, zip_dataset

    doc = httpx.get(f"{server.base}/v1/asyncapi.json").json()
    skill_reference, correction = _validator(doc, "skillReference"), _validator(doc, "correction")
    with httpx.Client(base_url=server.base, headers=auth(), timeout=60) as c:
        demos = []
        for name in ("demo-1", "demo-2", "demo-3"):
            r = c.post(
                "/v1/datasets",
                files={"bundle": (f"{name}.zip", zip_dataset(SAMPLES / name), "application/zip")},
            )
            assert r.status_code in (200, 201), r.text
            demos.append(r.json()["id"])
        job = c.post(
            "/v1/models",
            json={
                "name": "skill",
                "kind": "skill",
                "dataset_ids": demos,
                "config": {"n_hidden": 8, "mlp_alpha": 0.1, "evaluate": False},
            },
        ).json()
        assert wait_job(c, f"/v1/models/{job['id']}")["status"] == "ready"
        session = c.post(
            "/v1/sessions",
            json={
                "model_id": job["id"],
                "policy": "skill",
                "dt": 0.004,
                "goal": 15.0,
                "set_depth": 0.25,
                "duration": 30.0,
            },
        ).json()
    with connect(
        f"{server.ws_base}/v1/sessions/{session['id']}/stream",
        additional_headers=auth(),
        open_timeout=10,
    ) as ws:
        for seq in range(1, 11):
            ws.send(json.dumps({"seq": seq, "t": seq * 0.004, "fn": 10.0, "ft": 3.0}))
            answer = json.loads(ws.recv(timeout=10))
            skill_reference.validate(answer)
            with pytest.raises(jsonschema.ValidationError):  # the two answers are told apart
                correction.validate(answer)


def test_body_schemas_say_what_validation_accepts(openapi):
    """The rules the routes check beyond single fields are in the schemas (so generated
    valid data is accepted: tests/test_service_fuzz.py fails on validation_mismatch)."""
    schemas = openapi["components"]["schemas"]
    # a model's config is the settings of its kind
    by_kind = {
        alt["properties"]["kind"]["const"]: alt["properties"]["config"]["$ref"]
        for alt in schemas["ModelIn"]["anyOf"]
    }
    assert by_kind == {
        "compensation": "#/components/schemas/TrainConfigIn",
        "skill": "#/components/schemas/SkillConfigIn",
    }
    assert schemas["RefineIn"]["properties"]["session_ids"]["uniqueItems"] is True
    tolerances = schemas["ReportIn"]["properties"]["tolerances"]["anyOf"][0]
    assert set(tolerances["propertyNames"]["enum"]) == {
        "mean",
        "max_abs",
        "flatness",
        "angle_across",
        "angle_along",
    }
    upload = openapi["paths"]["/v1/datasets"]["post"]
    assert "200" in upload["responses"]  # the same content stored already
    form = upload["requestBody"]["content"]["multipart/form-data"]["schema"]
    assert form["additionalProperties"] is False
    assert [alt["required"] for alt in form["oneOf"]] == [["bundle"], ["manifest"]]
    scan = openapi["paths"]["/v1/sessions/{session_id}/scan"]["post"]["requestBody"]
    gain = scan["content"]["multipart/form-data"]["schema"]["properties"]["gain"]
    assert (gain["exclusiveMinimum"], gain["maximum"]) == (0, 1)
