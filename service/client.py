"""A light client of the lfd-deburr API, for a robot cell's computer.

It needs only ``httpx``, ``websockets`` and ``tenacity`` (no NumPy, SciPy, scikit-learn or
Open3D: importing it takes a few tens of ms), so it can run on the cell's controller PC::

    from service.client import Client

    with Client("http://127.0.0.1:8000", key) as api:
        ds = api.upload_dataset("data/samples/deflection/ramp")
        job = api.train("cell-7", [ds["id"]])
        model = api.wait(f"/v1/models/{job['id']}",
                         on_progress=lambda m: print(m["stage"], m["progress"]))
        session = api.open_session(model_id=model["id"], policy="dmp-al", dt=0.004)
        with api.stream(session["id"]) as stream:
            answer = stream.step(1, 0.004, 24.1, 8.3)   # seq, t (s), fn (N), ft (N)
        api.close_session(session["id"])

:class:`Client` (blocking) and :class:`AsyncClient` (``async``/``await``) wrap the HTTP
resources; :class:`Stream` / :class:`AsyncStream` are a session's WebSocket, one
``step`` per control cycle. Requests are retried with exponential back-off when the
service cannot be reached (connect errors, by httpx's transport) or answers 503 (the
service is starting, or its database is away; by tenacity). Errors are :class:`ApiError`
with the problem+json ``status``, ``field`` and ``detail``.

:class:`RemotePolicy` adapts a stream to the :class:`lfd_deburr.control.Policy`
interface for the simulator (it imports the library, and so NumPy, when it is used).
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
import math
import time
import zipfile
from collections.abc import Callable
from pathlib import Path

import httpx
from tenacity import (
    AsyncRetrying,
    Retrying,
    retry_if_exception_type,
    retry_if_result,
    stop_after_attempt,
    wait_exponential,
    wait_random,
)

__all__ = [
    "ApiError",
    "Client",
    "AsyncClient",
    "Stream",
    "AsyncStream",
    "RemotePolicy",
    "RemotePathPolicy",
    "zip_folder",
    "DONE",
    "FAILED",
]

#: job statuses after which :meth:`Client.wait` stops waiting
DONE = "ready"
FAILED = ("failed", "cancelled")


class ApiError(RuntimeError):
    """A problem+json answer: ``status``, ``field`` and ``detail`` of the service."""

    def __init__(self, status: int, problem: dict):
        self.status = status
        self.problem = problem
        self.field = problem.get("field")
        self.detail = problem.get("detail") or problem.get("title")
        super().__init__(
            f"HTTP {status}: {self.detail}" + (f" (field {self.field})" if self.field else "")
        )


def zip_folder(folder: Path) -> bytes:
    """A dataset folder as the bytes of a ``.zip`` bundle (files at the archive root)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for path in sorted(Path(folder).iterdir()):
            if path.is_file():
                zf.write(path, path.name)
    return buf.getvalue()


def _unavailable(response: httpx.Response) -> bool:
    return response.status_code == 503


def _retry_kwargs(retries: int, backoff: float, max_backoff: float) -> dict:
    # Connect errors are retried by httpx's transport (with its own back-off), a 503 here;
    # when the service stays 503 the last answer is returned (not raised), so the caller
    # sees its problem+json.
    return {
        "retry": retry_if_result(_unavailable),
        "stop": stop_after_attempt(retries + 1),
        "wait": _backoff(backoff, max_backoff),
        "retry_error_callback": _last_outcome,
    }


def _backoff(first: float, longest: float):
    """first, 2·first, 4·first, ... up to longest (s), each plus up to ``first`` of jitter
    (cells restarting together do not all come back at the same instant)."""
    return wait_exponential(multiplier=first, min=first, max=longest) + wait_random(0, first)


def _last_outcome(state):
    return state.outcome.result()  # the last 503 answer


def _answer(response: httpx.Response):
    """The JSON of a successful answer, else :class:`ApiError`."""
    if response.status_code >= 400:
        try:
            problem = response.json()
        except ValueError:
            problem = {"detail": response.text[:200]}
        if not isinstance(problem, dict):
            problem = {"detail": str(problem)[:200]}
        raise ApiError(response.status_code, problem)
    return response.json()


def _text(response: httpx.Response) -> str:
    if response.status_code >= 400:
        _answer(response)
    return response.text


def _dataset_files(folder) -> dict:
    return {"bundle": (f"{Path(folder).name}.zip", zip_folder(Path(folder)), "application/zip")}


def _train_body(name, dataset_ids, config, kind, calibration_id) -> dict:
    body = {"name": name, "kind": kind, "dataset_ids": list(dataset_ids), "config": config or {}}
    if calibration_id is not None:
        body["calibration_id"] = calibration_id
    return body


def _report_body(scans, title, reference, tolerances, baseline=None, analysis=None) -> dict:
    body = {
        "scans": list(scans),
        "title": title,
        "reference": reference or {"type": "plane", "z": 0.0},
    }
    if tolerances is not None:
        body["tolerances"] = tolerances
    if baseline is not None:
        body["baseline"] = baseline
    if analysis is not None:
        body["analysis"] = analysis
    return body


def _finished(path: str, body: dict) -> bool:
    status = body.get("status")
    if status == DONE:
        return True
    if status in FAILED:
        raise ApiError(
            409, {"detail": f"{path} {status}: {body.get('error')}", "status": 409, "job": body}
        )
    return False


def _ws_url(base_url: str, session_id: str) -> str:
    return base_url.replace("http", "ws", 1) + f"/v1/sessions/{session_id}/stream"


def _step_message(seq: int, t: float, fn: float, ft: float, y: float | None = None) -> str:
    t, fn, ft = float(t), float(fn), float(ft)
    if not (math.isfinite(t) and math.isfinite(fn) and math.isfinite(ft)):
        # JSON has no inf/NaN: a controller sending one has a fault worth stopping on
        raise ValueError(f"seq {seq}: t, fn and ft must be finite, got {t}, {fn}, {ft}")
    text = f'{{"seq":{int(seq)},"t":{float(t)!r},"fn":{float(fn)!r},"ft":{float(ft)!r}'
    if y is None:
        return text + "}"
    y = float(y)
    if not math.isfinite(y):
        raise ValueError(f"seq {seq}: y must be finite, got {y}")
    return text + f',"y":{y!r}}}'


def _step_answer(seq: int, text) -> dict:
    answer = json.loads(text)
    if answer.get("type") == "error":
        raise ApiError(answer.get("status", 422), answer)
    if answer.get("seq") != seq:
        raise RuntimeError(f"expected the answer to seq {seq}, got {answer}")
    return answer


class Client:
    """Blocking HTTP client of one service.

    Parameters
    ----------
    base_url : str
        E.g. ``http://127.0.0.1:8000``.
    key : str
        API key (sent as ``Authorization: Bearer``).
    timeout : float
        Per-request timeout (s).
    retries : int
        Extra attempts of a request the service did not take: a connect error or a 503.
    backoff, max_backoff : float
        First and longest wait between attempts (s); doubling, with jitter.
    """

    def __init__(
        self,
        base_url: str,
        key: str,
        timeout: float = 60.0,
        retries: int = 5,
        backoff: float = 0.2,
        max_backoff: float = 5.0,
    ):
        self.base_url = base_url.rstrip("/")
        self.key = key
        self.timeout = timeout
        self.http = httpx.Client(
            base_url=self.base_url,
            timeout=timeout,
            headers={"Authorization": f"Bearer {key}"},
            transport=httpx.HTTPTransport(retries=retries),
        )
        self._retrying = Retrying(**_retry_kwargs(retries, backoff, max_backoff))

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def request(self, method: str, path: str, **kwargs) -> httpx.Response:
        """One request, retried while the service is unreachable or answers 503."""
        return self._retrying(self.http.request, method, path, **kwargs)

    def get(self, path: str, **params):
        """``GET path`` (JSON)."""
        return _answer(self.request("GET", path, params=params or None))

    def health(self) -> dict:
        """``GET /v1/health`` (a 503 ``degraded`` answer is returned, not raised)."""
        response = self.request("GET", "/v1/health")
        return response.json() if response.status_code in (200, 503) else _answer(response)

    def upload_dataset(self, folder) -> dict:
        """Upload a dataset folder as a zip bundle; ``{id, kind, sha256, summary}``."""
        return _answer(self.request("POST", "/v1/datasets", files=_dataset_files(folder)))

    def train(
        self,
        name: str,
        dataset_ids: list[str],
        config: dict | None = None,
        kind: str = "compensation",
        calibration_id: str | None = None,
    ) -> dict:
        """Start a training job; the 202 answer ``{id, status, config, ...}``."""
        return _answer(
            self.request(
                "POST",
                "/v1/models",
                json=_train_body(name, dataset_ids, config, kind, calibration_id),
            )
        )

    def wait(
        self,
        path: str,
        timeout: float = 600.0,
        on_progress: Callable[[dict], None] | None = None,
        interval: float = 0.25,
        on_status: Callable[[dict], None] | None = None,
    ) -> dict:
        """Poll ``GET path`` (a model or a report) until its job is ``ready``.

        Parameters
        ----------
        path : str
            E.g. ``/v1/models/md_...``.
        timeout : float
            Give up after this long (s): :class:`TimeoutError`.
        on_progress : callable, optional
            Called with every answer (``status``, ``stage``, ``progress`` 0–1, ...).
        interval : float
            Time between polls (s).
        on_status : callable, optional
            Older name of ``on_progress``.

        Raises
        ------
        ApiError
            The job ``failed`` or was ``cancelled`` (status 409, ``problem["job"]`` the
            answer), or the request was refused.
        """
        callback = on_progress or on_status
        deadline = time.monotonic() + timeout
        while True:
            body = self.get(path)
            if callback is not None:
                callback(body)
            if _finished(path, body):
                return body
            if time.monotonic() > deadline:
                raise TimeoutError(f"{path} still {body.get('status')} after {timeout} s")
            time.sleep(interval)

    def artifact(self, model_id: str) -> dict:
        """The model's JSON artifact."""
        return self.get(f"/v1/models/{model_id}/artifact")

    def upload_calibration(self, profile: dict) -> dict:
        """Store a calibration profile (a dict as in ``default.toml``); ``{id, ...}``."""
        return _answer(self.request("POST", "/v1/calibrations", json=profile))

    def open_session(self, **body) -> dict:
        """``POST /v1/sessions`` with ``model_id``, ``policy``, ``dt``, ... ; ``{id, ...}``."""
        return _answer(self.request("POST", "/v1/sessions", json=body))

    def step(
        self,
        session_id: str,
        seq: int,
        t: float,
        fn: float,
        ft: float = 0.0,
        y: float | None = None,
    ) -> dict:
        """One cycle over HTTP (t in s, forces in N, optional path coordinate y in mm);
        ``{seq, dz, dv, dx, flags}``. For a 1 kHz loop use :meth:`stream`."""
        return _answer(
            self.http.post(
                f"/v1/sessions/{session_id}/step",
                content=_step_message(seq, t, fn, ft, y),
                headers={"Content-Type": "application/json"},
            )
        )

    def session_log(self, session_id: str) -> str:
        """``GET /v1/sessions/{id}/log``: the pass-log CSV text."""
        return self.get_text(f"/v1/sessions/{session_id}/log")

    def attach_scan(self, session_id: str, scan, **fields) -> dict:
        """``POST /v1/sessions/{id}/scan`` with the scan file ``scan`` (path) and optional
        ``gain``, ``smooth_mm``, ``name``; ``{session_id, dataset, feedforward}``."""
        from pathlib import Path

        path = Path(scan)
        with open(path, "rb") as fh:
            return _answer(
                self.request(
                    "POST",
                    f"/v1/sessions/{session_id}/scan",
                    files={"scan": (path.name, fh.read())},
                    data={k: str(v) for k, v in fields.items()},
                )
            )

    def refine(
        self,
        model_id: str,
        session_ids: list[str],
        forgetting: float | None = None,
        name: str | None = None,
    ) -> dict:
        """``POST /v1/models/{id}/refine``: the new model's job (poll with :meth:`wait`)."""
        body: dict = {"session_ids": list(session_ids)}
        if forgetting is not None:
            body["forgetting"] = forgetting
        if name is not None:
            body["name"] = name
        return _answer(self.request("POST", f"/v1/models/{model_id}/refine", json=body))

    def stream(self, session_id: str, open_timeout: float = 10.0) -> Stream:
        """The session's WebSocket (see :class:`Stream`)."""
        return Stream(self.base_url, self.key, session_id, open_timeout=open_timeout)

    def close_session(self, session_id: str) -> dict:
        """Close a session; its summary (cycles, flags, latency)."""
        return _answer(self.request("DELETE", f"/v1/sessions/{session_id}"))

    def report(
        self,
        scans: list[dict],
        title: str = "",
        reference: dict | None = None,
        tolerances: dict | None = None,
        baseline: str | None = None,
        analysis: dict | None = None,
    ) -> dict:
        """Start a report job on uploaded scans ``[{dataset_id, label}]``; ``{id, status}``.
        ``baseline``: the label the reductions are against; ``analysis``: crop, outliers,
        voxel, flatness (docs/api.md, "Reports")."""
        body = _report_body(scans, title, reference, tolerances, baseline, analysis)
        return _answer(self.request("POST", "/v1/reports", json=body))

    def get_text(self, path: str) -> str:
        """A non-JSON resource (``/v1/reports/{id}.html``, ``.csv``)."""
        return _text(self.request("GET", path))


class AsyncClient:
    """The :class:`Client` for ``asyncio``: the same methods, awaited.

    Parameters are those of :class:`Client`.
    """

    def __init__(
        self,
        base_url: str,
        key: str,
        timeout: float = 60.0,
        retries: int = 5,
        backoff: float = 0.2,
        max_backoff: float = 5.0,
    ):
        self.base_url = base_url.rstrip("/")
        self.key = key
        self.http = httpx.AsyncClient(
            base_url=self.base_url,
            timeout=timeout,
            headers={"Authorization": f"Bearer {key}"},
            transport=httpx.AsyncHTTPTransport(retries=retries),
        )
        self._retry = _retry_kwargs(retries, backoff, max_backoff)

    async def aclose(self) -> None:
        await self.http.aclose()

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

    async def request(self, method: str, path: str, **kwargs) -> httpx.Response:
        """One request, retried while the service is unreachable or answers 503."""
        return await AsyncRetrying(**self._retry)(self.http.request, method, path, **kwargs)

    async def get(self, path: str, **params):
        return _answer(await self.request("GET", path, params=params or None))

    async def health(self) -> dict:
        response = await self.request("GET", "/v1/health")
        return response.json() if response.status_code in (200, 503) else _answer(response)

    async def upload_dataset(self, folder) -> dict:
        return _answer(await self.request("POST", "/v1/datasets", files=_dataset_files(folder)))

    async def train(
        self,
        name: str,
        dataset_ids: list[str],
        config: dict | None = None,
        kind: str = "compensation",
        calibration_id: str | None = None,
    ) -> dict:
        return _answer(
            await self.request(
                "POST",
                "/v1/models",
                json=_train_body(name, dataset_ids, config, kind, calibration_id),
            )
        )

    async def wait(
        self,
        path: str,
        timeout: float = 600.0,
        on_progress: Callable[[dict], None] | None = None,
        interval: float = 0.25,
    ) -> dict:
        """As :meth:`Client.wait`."""
        deadline = time.monotonic() + timeout
        while True:
            body = await self.get(path)
            if on_progress is not None:
                on_progress(body)
            if _finished(path, body):
                return body
            if time.monotonic() > deadline:
                raise TimeoutError(f"{path} still {body.get('status')} after {timeout} s")
            await asyncio.sleep(interval)

    async def artifact(self, model_id: str) -> dict:
        return await self.get(f"/v1/models/{model_id}/artifact")

    async def upload_calibration(self, profile: dict) -> dict:
        return _answer(await self.request("POST", "/v1/calibrations", json=profile))

    async def open_session(self, **body) -> dict:
        return _answer(await self.request("POST", "/v1/sessions", json=body))

    async def step(self, session_id: str, seq: int, t: float, fn: float, ft: float = 0.0) -> dict:
        return _answer(
            await self.http.post(
                f"/v1/sessions/{session_id}/step",
                content=_step_message(seq, t, fn, ft),
                headers={"Content-Type": "application/json"},
            )
        )

    def stream(self, session_id: str, open_timeout: float = 10.0) -> AsyncStream:
        """The session's WebSocket: ``async with client.stream(id) as s: await s.step(...)``."""
        return AsyncStream(self.base_url, self.key, session_id, open_timeout=open_timeout)

    async def close_session(self, session_id: str) -> dict:
        return _answer(await self.request("DELETE", f"/v1/sessions/{session_id}"))

    async def report(
        self,
        scans: list[dict],
        title: str = "",
        reference: dict | None = None,
        tolerances: dict | None = None,
        baseline: str | None = None,
        analysis: dict | None = None,
    ) -> dict:
        body = _report_body(scans, title, reference, tolerances, baseline, analysis)
        return _answer(await self.request("POST", "/v1/reports", json=body))

    async def get_text(self, path: str) -> str:
        return _text(await self.request("GET", path))


class Stream:
    """A session's WebSocket (``/v1/sessions/{id}/stream``), one :meth:`step` a cycle.

    Each answer's ``seq`` is checked against the message's, so a lost or reordered answer
    is an error; an ``error`` message is raised as :class:`ApiError` (the stream stays
    usable). Connecting is retried like the HTTP requests (the service restarting).
    """

    def __init__(
        self,
        base_url: str,
        key: str,
        session_id: str,
        open_timeout: float = 10.0,
        recv_timeout: float = 10.0,
        retries: int = 5,
    ):
        from websockets.sync.client import connect

        self.session_id = session_id
        self.recv_timeout = recv_timeout
        url = _ws_url(base_url, session_id)
        self._stack = contextlib.ExitStack()
        self.ws = self._stack.enter_context(
            Retrying(
                retry=retry_if_exception_type(OSError),
                stop=stop_after_attempt(retries + 1),
                wait=_backoff(0.2, 5.0),
                reraise=True,
            )(
                connect,
                url,
                additional_headers={"Authorization": f"Bearer {key}"},
                compression=None,
                open_timeout=open_timeout,
            )
        )

    def step(self, seq: int, t: float, fn: float, ft: float = 0.0, y: float | None = None) -> dict:
        """Send one cycle's measurement (t in s, forces in N, optional y in mm); the answer
        (a dict)."""
        self.ws.send(_step_message(seq, t, fn, ft, y))
        return _step_answer(seq, self.ws.recv(timeout=self.recv_timeout))

    def close(self) -> None:
        self._stack.close()

    def __enter__(self) -> Stream:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class AsyncStream:
    """:class:`Stream` for ``asyncio`` (``async with``; ``await stream.step(...)``)."""

    def __init__(
        self,
        base_url: str,
        key: str,
        session_id: str,
        open_timeout: float = 10.0,
        recv_timeout: float = 10.0,
        retries: int = 5,
    ):
        self.session_id = session_id
        self._url = _ws_url(base_url, session_id)
        self._key = key
        self._open_timeout = open_timeout
        self._retries = retries
        self.recv_timeout = recv_timeout
        self.ws = None

    async def __aenter__(self) -> AsyncStream:
        from websockets.asyncio.client import connect

        async def open_stream():
            return await connect(
                self._url,
                compression=None,
                open_timeout=self._open_timeout,
                additional_headers={"Authorization": f"Bearer {self._key}"},
            )

        self.ws = await AsyncRetrying(
            retry=retry_if_exception_type(OSError),
            stop=stop_after_attempt(self._retries + 1),
            wait=_backoff(0.2, 5.0),
            reraise=True,
        )(open_stream)
        return self

    async def step(self, seq: int, t: float, fn: float, ft: float = 0.0) -> dict:
        await self.ws.send(_step_message(seq, t, fn, ft))
        text = await asyncio.wait_for(self.ws.recv(), self.recv_timeout)
        return _step_answer(seq, text)

    async def aclose(self) -> None:
        if self.ws is not None:
            await self.ws.close()

    async def __aexit__(self, *exc) -> None:
        await self.aclose()


class RemotePolicy:
    """A correction session driven over its stream, with the interface of
    :class:`lfd_deburr.control.Policy` (``name``, ``dt``, ``reset``, ``step``), so the
    simulator runs it like a local policy. Uses the library (NumPy) for its types.

    Parameters
    ----------
    client : Client
        Where the service is, and the key.
    session : dict
        The answer of :meth:`Client.open_session`.
    """

    def __init__(self, client: Client, session: dict):
        from lfd_deburr.control import Correction, Flag

        self._correction = Correction
        self._flags = {f.name.lower(): f for f in Flag if f}
        self._none = Flag.NONE
        self.name = session["policy"]
        self.dt = float(session["dt"])
        self.session_id = session["id"]
        self._stream = Stream(client.base_url, client.key, self.session_id)
        self._seq = 0

    def reset(self) -> None:
        """A session starts fresh; nothing to do (a new pass opens a new session)."""

    def step(self, m):
        """Send this cycle's measurement (t in s, Fn/Ft in N); the service's correction."""
        self._seq += 1
        answer = self._stream.step(self._seq, m.t, m.fn, m.ft)
        flags = self._none
        for name in answer["flags"]:
            flags |= self._flags[name]
        return self._correction(answer["dz"], answer["dv"], answer["dx"], flags)

    def close(self) -> None:
        self._stream.close()


class RemotePathPolicy(RemotePolicy):
    """:class:`RemotePolicy` that also sends each measurement's path coordinate ``y``
    (mm): the simulator calls :meth:`step_at`. For sessions that log y for learning
    across passes or use learning ``iterate`` (docs/design.md §10)."""

    def step_at(self, m, y: float):
        """This cycle's measurement and where along the path it was taken (mm)."""
        self._seq += 1
        answer = self._stream.step(self._seq, m.t, m.fn, m.ft, y)
        flags = self._none
        for name in answer["flags"]:
            flags |= self._flags[name]
        return self._correction(answer["dz"], answer["dv"], answer["dx"], flags)
