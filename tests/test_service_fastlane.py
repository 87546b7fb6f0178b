"""The HTTP step fast lane answers exactly as the step route does.

Two real servers: one with :class:`service.fastlane.StepFastLane` (the default), one with
``step_fast_lane=False`` (every step through FastAPI's route). The same requests go to
both, on sessions opened alike; status, headers (all but ``date``) and body bytes must be
equal. The lane's own count shows it answered the successes itself, so the comparison is
between the two paths, not the route with itself.
"""

from __future__ import annotations

import csv
import json

import httpx
import pytest
from service_support import SAMPLES, auth, make_key, register_model, serve_for_module

from service.fastlane import StepFastLane, route_of
from service.routers import sessions

DT = 0.004


@pytest.fixture(scope="module")
def lane(tmp_path_factory):
    yield from serve_for_module("sqlite", tmp_path_factory, "lane", job_warm_up=False)


@pytest.fixture(scope="module")
def route(tmp_path_factory):
    yield from serve_for_module(
        "sqlite", tmp_path_factory, "route", job_warm_up=False, step_fast_lane=False
    )


def _lane_of(srv) -> StepFastLane | None:
    layer = srv.app.middleware_stack  # built by the first request (the health check)
    while layer is not None and not isinstance(layer, StepFastLane):
        layer = getattr(layer, "app", None)
    return layer


def _forces(n: int) -> list[tuple[float, float]]:
    with open(SAMPLES / "ramp-450" / "forces.csv") as fh:
        rows = [(float(r["fn"]), float(r["ft"])) for r in csv.DictReader(fh)]
    return [rows[(i * 7) % len(rows)] for i in range(n)]


def _bodies() -> list[bytes]:
    """Step bodies: plain cycles, over the force limit, a repeat, a stale one, a gap, a
    wrench, and refused ones (each refusal leaves the session as it was)."""
    out = []
    seq = 0
    for i, (fn, ft) in enumerate(_forces(60)):
        seq += 4 if i == 40 else 1  # a gap of 3 cycles
        fn = 45.0 if i == 20 else fn  # over the 40 N limit
        out.append(json.dumps({"seq": seq, "t": round(seq * DT, 6), "fn": fn, "ft": ft}))
        if i == 10:
            out.append(out[-1])  # a repeat: answered from cache
            out.append(json.dumps({"seq": seq - 3, "t": (seq - 3) * DT, "fn": fn}))  # stale
    seq += 1
    out.append(json.dumps({"seq": seq, "t": seq * DT, "wrench": [1.0, 2.0, -20.0, 0.1, 0.2, 0.3]}))
    out += [
        '{"seq": 1000, "t": 4.0, "fn": "x"}',  # 422 naming fn
        '{"seq": 1000, "t": 4.0}',  # no force
        "not json",
        '{"seq": 1000, "t": 1e12, "fn": 1.0}',  # the clock far ahead
        "",
    ]
    return [b.encode() for b in out]


def _exchange(srv, controller: str, body: dict, other: str):
    """Open a session on ``srv``, send every step body, and a few requests the lane hands
    on; the answers with the session id replaced by ``{id}``."""
    out = []
    with httpx.Client(base_url=srv.base, timeout=30) as c:
        r = c.post("/v1/sessions", json=body, headers=auth(controller))
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        url = f"/v1/sessions/{sid}/step"
        plain = {"content-type": "application/json"}
        requests = [(url, b, {**plain, **auth(controller)}) for b in _bodies()]
        one = _bodies()[0]
        requests += [
            (url, one, plain),  # no key: 401
            (url, one, {**plain, **auth(other)}),  # another key's session: 404
            (url, one, {**plain, "authorization": "Bearer nobody"}),  # unknown key: 401
            ("/v1/sessions/ss_nosuchsession0000000000/step", one, {**plain, **auth(controller)}),
        ]
        for path, content, headers in requests:
            r = c.post(path, content=content, headers=headers)
            raw = [(k, v) for k, v in r.headers.raw if k.lower() != b"date"]
            out.append((r.status_code, raw, r.content.replace(sid.encode(), b"{id}")))
        c.delete(f"/v1/sessions/{sid}", headers=auth(controller))
    return out


@pytest.mark.parametrize(
    "body",
    [
        {"policy": "dmp-al", "model_id": "md_lane"},
        {"policy": "dmp-l", "model_id": "md_lane", "limits": {"max_dz": 0.05}},
        {"policy": "pid"},
        {"policy": "admittance"},
    ],
    ids=lambda b: b["policy"],
)
def test_the_lane_answers_byte_for_byte_as_the_route(lane, route, body):
    answers = {}
    lane_answered = None
    for srv in (lane, route):
        if not hasattr(srv, "controller"):
            srv.controller = make_key(srv.base, "controller", srv.data_dir, None)
            srv.other = make_key(srv.base, "controller", srv.data_dir, None)
            register_model(srv, "md_lane")
        before = _lane_of(srv).answered if srv is lane else 0
        answers[srv] = _exchange(srv, srv.controller, {"dt": DT, **body}, srv.other)
        if srv is lane:
            lane_answered = _lane_of(srv).answered - before
    assert _lane_of(route) is None  # every step of this one went through the route
    got, want = answers[lane], answers[route]
    assert len(got) == len(want)
    for i, (a, b) in enumerate(zip(got, want)):
        assert a == b, f"request {i}: lane {a} != route {b}"
    statuses = [status for status, _, _ in want]
    assert statuses.count(200) == lane_answered > 50  # the lane answered every success
    assert {401, 404, 422} <= set(statuses)
    assert any(b'"dz":' in body and b'"dz":0.0,' not in body for _, _, body in want)


def test_the_lane_takes_its_path_and_method_from_the_route():
    step = route_of(sessions.router, sessions.step)
    assert step.path == "/v1/sessions/{session_id}/step" and step.methods == {"POST"}
    lane = StepFastLane(app=None, route=step)
    assert lane._path is step.path_regex
    assert lane._path.match("/v1/sessions/ss_1/step")["session_id"] == "ss_1"
    for other in ("/v1/sessions/ss_1/step/", "/v1/sessions//step", "/v1/sessions/a/b/step"):
        assert lane._path.match(other) is None
    with pytest.raises(LookupError):
        route_of(sessions.router, test_the_lane_takes_its_path_and_method_from_the_route)
