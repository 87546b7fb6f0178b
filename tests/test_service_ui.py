"""The operator page (``/ui``) and its live feed (``/v1/live``) against a real server: the
page in headless Chromium under Playwright (Debian's /usr/bin/chromium, installed by
scripts/setup.sh --test; see tests/test_reports_browser.py), logged in with a key, follows
a simulated pass stepped over HTTP (the cell goes running, the traces get points while it
runs, idle after the close, the pass's RMS in the pass list once its scan is posted) and
a stale sensor's alarm; a wrong key is told so. Plain HTTP: the stream refuses a missing,
wrong or under-privileged key, is limited per key, does not hold the key's share of the
API, and a client that does not read holds one frame, not a queue."""

from __future__ import annotations

import json
import shutil
import socket
import threading
import time

import httpx
import pytest
from service_support import (
    ADMIN_KEY,
    ThreadServer,
    auth,
    make_key,
    register_model,
)

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
#: a deadline a machine ten times slower than this one still meets (s)
DEADLINE_S = 60.0
DEADLINE_MS = DEADLINE_S * 1000
PER_KEY = 2


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    d = tmp_path_factory.mktemp("ui-server")
    srv = ThreadServer(
        d,
        job_warm_up=False,
        pass_tolerance_mm=0.2,
        live_streams_per_key=PER_KEY,
        # one request of a key in service at once: an open stream must not hold it
        api_concurrency=1,
    ).start()
    srv.engineer = make_key(srv.base, "engineer", d, None)
    srv.controller = make_key(srv.base, "controller", d, None)
    yield srv
    srv.stop()


def _calibration(server, cell: str) -> str:
    from calibration.profile import default_profile

    profile = default_profile().model_dump(mode="json")
    profile["cell_name"] = cell
    r = httpx.post(f"{server.base}/v1/calibrations", json=profile, headers=auth(), timeout=30)
    assert r.status_code in (200, 201), r.text
    return r.json()["id"]


# -- plain HTTP -------------------------------------------------------------------------------
def test_the_stream_refuses_a_missing_wrong_or_unprivileged_key(server):
    url = f"{server.base}/v1/live"
    r = httpx.get(url, timeout=30)
    assert r.status_code == 401 and r.json()["field"] == "Authorization"
    assert r.headers["www-authenticate"].startswith("Bearer")
    r = httpx.get(url, headers=auth("lfd_" + "x" * 43), timeout=30)
    assert r.status_code == 401 and "unknown or revoked" in r.json()["detail"]
    r = httpx.get(url, headers=auth(server.controller), timeout=30)
    assert r.status_code == 403 and r.json()["field"] == "Authorization"
    r = httpx.get(f"{server.base}/v1/live/passes", timeout=30)
    assert r.status_code == 401


def _first_frame(lines) -> dict:
    """The first frame read from ``lines`` (a response's ``iter_lines()``, kept by the
    caller: a line iterator let go of closes its connection)."""
    for line in lines:
        if line.startswith("data: "):
            return json.loads(line[6:])
    raise AssertionError("the stream ended without a frame")


def test_streams_are_limited_per_key_and_hold_no_share_of_the_api(server):
    url = f"{server.base}/v1/live"
    key = server.engineer
    with httpx.Client(headers=auth(key), timeout=30) as a, httpx.Client(headers=auth(key)) as b:
        with a.stream("GET", url) as s1, b.stream("GET", url) as s2:
            assert s1.status_code == s2.status_code == 200
            assert s1.headers["content-type"].startswith("text/event-stream")
            lines = s1.iter_lines()
            frame = _first_frame(lines)
            assert frame["type"] == "live" and "default" in [c["cell"] for c in frame["cells"]]
            # the key's limit: one more is refused, naming the header
            r = httpx.get(url, headers=auth(key), timeout=30)
            assert r.status_code == 429 and r.json()["field"] == "Authorization"
            assert f"limit is {PER_KEY}" in r.json()["detail"]
            # another key is not counted against it
            with httpx.stream("GET", url, headers=auth(), timeout=30) as s3:
                assert s3.status_code == 200
            # with api_concurrency 1, a stream holding its key's slot would make this wait
            # for ever; it is answered
            r = httpx.get(f"{server.base}/v1/live/passes", headers=auth(key), timeout=30)
            assert r.status_code == 200, r.text
    # the closed streams are forgotten: the key may open again
    deadline = time.monotonic() + DEADLINE_S
    while server.app.state.lfd.live.streams:
        assert time.monotonic() < deadline, "closed streams still counted"
        time.sleep(0.05)
    with httpx.stream("GET", url, headers=auth(key), timeout=30) as s:
        assert s.status_code == 200


def test_a_client_that_does_not_read_holds_no_queue(server):
    hub = server.app.state.lfd.live
    # an earlier test's stream may still be closing (a loaded machine): this one is the new one
    before = set(hub.streams)
    sock = socket.create_connection(("127.0.0.1", server.port), timeout=30)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    try:
        sock.sendall(
            f"GET /v1/live HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {ADMIN_KEY}\r\n\r\n".encode()
        )
        deadline = time.monotonic() + DEADLINE_S
        while not set(hub.streams) - before:
            assert time.monotonic() < deadline, "the stream did not open"
            time.sleep(0.02)
        (stalled,) = set(hub.streams) - before
        body = {"policy": "pid", "dt": 0.004, "calibration_id": _calibration(server, "cell-slow")}
        with httpx.Client(base_url=server.base, headers=auth(), timeout=30) as c:
            sid = c.post("/v1/sessions", json=body).json()["id"]
            built = hub.frames
            seq = 0
            # frames are built while it runs (each look sees a new cycle) and not read
            while hub.frames < built + 20:
                assert time.monotonic() < deadline, "no frames built"
                seq += 1
                r = c.post(
                    f"/v1/sessions/{sid}/step", json={"seq": seq, "t": 0.004 * seq, "fn": 20.0}
                )
                assert r.status_code == 200
                time.sleep(0.005)
            assert stalled in hub.streams
            # what waits for it is the newest frame, if any: never an older one, nor a list
            assert stalled.frame is None or stalled.frame is hub._last
            assert c.delete(f"/v1/sessions/{sid}").status_code == 200
    finally:
        sock.close()
    deadline = time.monotonic() + DEADLINE_S
    while stalled in hub.streams:
        assert time.monotonic() < deadline, "the stream of a client gone was kept"
        time.sleep(0.05)


# -- the page in Chromium ------------------------------------------------------------------
@pytest.fixture(scope="module")
def browser():
    if CHROMIUM is None:
        pytest.skip("chromium is installed by scripts/setup.sh --test")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox", "--disable-gpu"])
        try:
            yield b
        finally:
            b.close()


def _login(browser, server, key: str):
    page = browser.new_page(viewport={"width": 1300, "height": 1000})
    page.goto(f"{server.base}/ui")
    page.fill("#key", key)
    page.click("#login button[type=submit]")
    return page


def test_a_wrong_key_is_told_so(browser, server):
    page = _login(browser, server, "lfd_" + "w" * 43)
    try:
        page.wait_for_selector("#login-error", state="visible", timeout=DEADLINE_MS)
        assert "Wrong key" in page.inner_text("#login-error")
        assert page.is_hidden("#main-view")
        assert page.evaluate("() => sessionStorage.length") == 0  # a refused key is not kept
        page.fill("#key", server.controller)  # a key whose role may not read the cells
        page.click("#login button[type=submit]")
        page.wait_for_function(
            "() => document.getElementById('login-error').textContent.includes('may not')",
            timeout=DEADLINE_MS,
        )
        assert page.is_hidden("#main-view")
    finally:
        page.close()


class HttpPathPolicy:
    """The simulator's policy interface over the session's HTTP step route (a cycle a
    request), paced so that the pass lasts a few of the page's frames."""

    def __init__(self, base: str, key: str, session: dict, pause_s: float = 0.002):
        from lfd_deburr.control import Correction, Flag

        self._correction, self._flags = Correction, {f.name.lower(): f for f in Flag if f}
        self.name, self.dt = session["policy"], float(session["dt"])
        self._url = f"/v1/sessions/{session['id']}/step"
        self._client = httpx.Client(base_url=base, headers=auth(key), timeout=30)
        self._seq = 0
        self._pause = pause_s

    def reset(self) -> None:
        pass

    def step(self, m):
        return self.step_at(m, None)

    def step_at(self, m, y):
        from lfd_deburr.control import Flag

        self._seq += 1
        body = {"seq": self._seq, "t": float(m.t), "fn": float(m.fn), "ft": float(m.ft)}
        if y is not None:
            body["y"] = float(y)
        r = self._client.post(self._url, json=body)
        r.raise_for_status()
        a = r.json()
        flags = Flag.NONE
        for name in a["flags"]:
            flags |= self._flags[name]
        time.sleep(self._pause)
        return self._correction(a["dz"], a["dv"], a["dx"], flags)

    def close(self) -> None:
        self._client.close()


#: every change of the cell cards, with the trace's points then: [cell, state, points]
_RECORDER = """() => {
  window.__seen = [];
  const look = () => {
    const pts = +document.getElementById('trace-force-fig').dataset.points;
    for (const c of document.querySelectorAll('#cells .cell'))
      window.__seen.push([c.dataset.cell, c.dataset.state, pts]);
  };
  new MutationObserver(look).observe(document.getElementById('cells'),
                                     {childList: true, subtree: true});
}"""


def _state_is(cell: str, state: str) -> str:
    return (
        f"() => {{ const c = document.querySelector('#cells .cell[data-cell=\"{cell}\"]');"
        f" return c !== null && c.dataset.state === '{state}'; }}"
    )


def test_the_page_follows_a_pass_and_its_result(browser, server, tmp_path):
    from lfd_deburr.metrology import write_scan
    from lfd_deburr.sim import learning_cell, run_pass
    from lfd_deburr.sim.profiles import make_profile
    from service.client import Client

    cell = "cell-ui"
    calibration_id = _calibration(server, cell)  # a known cell: idle before any session
    model_id = register_model(server, "mdl_ui_pass")
    page = _login(browser, server, server.engineer)
    try:
        page.wait_for_selector("#main-view", state="visible", timeout=DEADLINE_MS)
        assert page.evaluate("() => sessionStorage.length") == 1
        page.wait_for_function(_state_is(cell, "idle"), timeout=DEADLINE_MS)
        page.evaluate(_RECORDER)
        sim_cell = learning_cell(feed=2.0)
        with Client(server.base, ADMIN_KEY) as client:
            session = client.open_session(
                model_id=model_id, policy="dmp-al", dt=sim_cell.dt, calibration_id=calibration_id
            )
            policy = HttpPathPolicy(server.base, ADMIN_KEY, session)
            out: dict = {}

            def drive():
                try:
                    out["result"] = run_pass(
                        make_profile("straight", depth=0.45, length=6.0), policy, sim_cell, seed=3
                    )
                except BaseException as exc:  # told in the main thread
                    out["error"] = exc

            runner = threading.Thread(target=drive, daemon=True)
            runner.start()
            # while it runs: the cell is running and the trace gains points
            page.wait_for_function(_state_is(cell, "running"), timeout=DEADLINE_MS)
            page.wait_for_function(
                "() => +document.getElementById('trace-force-fig').dataset.points >= 3",
                timeout=DEADLINE_MS,
            )
            assert session["id"] in page.inner_text("#trace-session")
            runner.join(DEADLINE_S * 3)
            assert not runner.is_alive() and "error" not in out, out.get("error")
            policy.close()
            summary = client.close_session(session["id"])
            page.wait_for_function(_state_is(cell, "idle"), timeout=DEADLINE_MS)
            seen = [(state, n) for c, state, n in page.evaluate("() => window.__seen") if c == cell]
            running = [n for state, n in seen if state == "running"]
            # several frames while it ran, the trace growing through them, then idle
            assert len(set(running)) >= 3 and running == sorted(running), seen
            assert seen[-1][0] == "idle"
            assert max(running) <= summary["cycles"]
            # the pass's result: its scan posted, its RMS in the list and on the plot
            result = out["result"]
            scan = write_scan(tmp_path / "scan.csv", result.scan.points)
            client.attach_scan(session["id"], scan)
        doc = httpx.get(
            f"{server.base}/v1/live/passes", headers=auth(server.engineer), timeout=30
        ).json()
        (ours,) = [p for p in doc["passes"] if p["session_id"] == session["id"]]
        rms = ours["result"]["rms_mm"]
        assert ours["cell"] == cell and ours["result"]["points"] > 0 and rms > 0
        row = f"#passes tr[data-session='{session['id']}']"
        page.wait_for_selector(row, timeout=DEADLINE_MS)
        assert f"{rms:.4f}" in page.inner_text(row)
        assert ours["result"]["verdict"] in page.inner_text(row)
        assert page.locator("#pass-plot circle.pass-point").count() >= 1
    finally:
        page.close()


def test_an_alarm_appears_when_the_sensor_goes_stale(browser, server):
    cell = "cell-ui-stale"
    calibration_id = _calibration(server, cell)
    page = _login(browser, server, server.engineer)
    try:
        page.wait_for_function(_state_is(cell, "idle"), timeout=DEADLINE_MS)
        page.evaluate(_RECORDER)
        with httpx.Client(base_url=server.base, headers=auth(), timeout=30) as c:
            body = {"policy": "pid", "dt": 0.004, "calibration_id": calibration_id}
            sid = c.post("/v1/sessions", json=body).json()["id"]
            for seq in range(1, 11):
                c.post(f"/v1/sessions/{sid}/step", json={"seq": seq, "t": 0.004 * seq, "fn": 20.0})
            page.wait_for_function(_state_is(cell, "running"), timeout=DEADLINE_MS)
            # the sensor's samples stop advancing: older seqs, answered flagged stale
            for seq in (5, 6, 7):
                a = c.post(f"/v1/sessions/{sid}/step", json={"seq": seq, "t": 0.02, "fn": 20.0})
                assert "stale" in a.json()["flags"]
            alarm = f"#alarms li[data-cell='{cell}'][data-alarm='stale'][data-state='raised']"
            page.wait_for_selector(alarm, timeout=DEADLINE_MS)
            assert sid in page.inner_text(alarm)
            assert c.delete(f"/v1/sessions/{sid}").status_code == 200
        page.wait_for_function(_state_is(cell, "idle"), timeout=DEADLINE_MS)
        states = [s for c_, s, _ in page.evaluate("() => window.__seen") if c_ == cell]
        assert "holding" in states  # the stale alarm holds the cell (service.events' rule)
        page.wait_for_selector(
            f"#alarms li[data-cell='{cell}'][data-alarm='stale'][data-state='cleared']",
            timeout=DEADLINE_MS,
        )
    finally:
        page.close()
