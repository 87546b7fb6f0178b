"""A small client of the lfd-deburr API (DESIGN §7), as a robot cell would use it.

:class:`Client` wraps the HTTP resources (datasets, models, sessions, reports) with httpx;
:class:`RemotePolicy` is the robot controller's side of a correction session: it has the
``reset()`` / ``step(Measurement) -> Correction`` interface of
:class:`lfd_deburr.control.Policy`, and each ``step`` is one WebSocket round trip to the
service. The simulator drives it exactly like an in-process policy.
"""

from __future__ import annotations

import io
import json
import time
import zipfile
from pathlib import Path

import httpx
from websockets.sync.client import connect

from lfd_deburr.control import Correction, Flag, Measurement

__all__ = ["ApiError", "Client", "RemotePolicy", "zip_folder"]

_FLAG_BY_NAME = {f.name.lower(): f for f in Flag if f}


class ApiError(RuntimeError):
    """A problem+json answer: ``status``, ``field`` and ``detail`` of the service."""

    def __init__(self, status: int, problem: dict):
        self.status = status
        self.problem = problem
        field = problem.get("field")
        super().__init__(f"HTTP {status}: {problem.get('detail') or problem.get('title')}"
                         + (f" (field {field})" if field else ""))


def zip_folder(folder: Path) -> bytes:
    """A dataset folder as the bytes of a ``.zip`` bundle (files at the archive root)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for path in sorted(Path(folder).iterdir()):
            if path.is_file():
                zf.write(path, path.name)
    return buf.getvalue()


class Client:
    """HTTP client of one service.

    Parameters
    ----------
    base_url : str
        E.g. ``http://127.0.0.1:8000``.
    key : str
        API key (sent as ``Authorization: Bearer``).
    timeout : float
        Per-request timeout (s).
    """

    def __init__(self, base_url: str, key: str, timeout: float = 60.0):
        self.base_url = base_url.rstrip("/")
        self.key = key
        self.http = httpx.Client(base_url=self.base_url, timeout=timeout,
                                 headers={"Authorization": f"Bearer {key}"})

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _json(self, response: httpx.Response):
        if response.status_code >= 400:
            try:
                problem = response.json()
            except ValueError:
                problem = {"detail": response.text[:200]}
            raise ApiError(response.status_code, problem)
        return response.json()

    def upload_dataset(self, folder: Path) -> dict:
        """Upload a dataset folder as a zip bundle; ``{id, kind, sha256, summary}``."""
        files = {"bundle": (f"{Path(folder).name}.zip", zip_folder(folder), "application/zip")}
        return self._json(self.http.post("/v1/datasets", files=files))

    def train(self, name: str, dataset_ids: list[str], config: dict | None = None) -> dict:
        """Start a training job; ``{id, status}``."""
        body = {"name": name, "dataset_ids": dataset_ids, "config": config or {}}
        return self._json(self.http.post("/v1/models", json=body))

    def wait(self, path: str, timeout: float = 600.0, on_status=None) -> dict:
        """Poll ``GET path`` until its status is ``ready`` (returned) or ``failed`` (raised)."""
        deadline = time.monotonic() + timeout
        while True:
            body = self._json(self.http.get(path))
            if on_status is not None:
                on_status(body)
            if body["status"] == "ready":
                return body
            if body["status"] == "failed":
                raise ApiError(500, {"detail": f"{path} failed: {body.get('error')}"})
            if time.monotonic() > deadline:
                raise TimeoutError(f"{path} not ready after {timeout} s")
            time.sleep(0.2)

    def artifact(self, model_id: str) -> dict:
        """The model's JSON artifact."""
        return self._json(self.http.get(f"/v1/models/{model_id}/artifact"))

    def open_session(self, **body) -> dict:
        """``POST /v1/sessions`` with ``model_id``, ``policy``, ``dt``, ... ; ``{id, ...}``."""
        return self._json(self.http.post("/v1/sessions", json=body))

    def close_session(self, session_id: str) -> dict:
        """Close a session; its summary (cycles, flags, latency)."""
        return self._json(self.http.delete(f"/v1/sessions/{session_id}"))

    def report(self, scans: list[dict], title: str = "",
               reference: dict | None = None) -> dict:
        """Start a report job on uploaded scans ``[{dataset_id, label}]``; ``{id, status}``."""
        body = {"scans": scans, "title": title,
                "reference": reference or {"type": "plane", "z": 0.0}}
        return self._json(self.http.post("/v1/reports", json=body))

    def get_text(self, path: str) -> str:
        """A non-JSON resource (``/v1/reports/{id}.html``, ``.csv``)."""
        response = self.http.get(path)
        if response.status_code >= 400:
            raise ApiError(response.status_code, {"detail": response.text[:200]})
        return response.text


class RemotePolicy:
    """A correction session driven over ``WS /v1/sessions/{id}/stream``, one cycle a message.

    Has the interface of :class:`lfd_deburr.control.Policy` (``name``, ``dt``, ``reset``,
    ``step``), so the simulator runs it like a local policy. Messages carry an increasing
    ``seq``; the answer's ``seq`` is checked, so a lost or reordered answer is an error.

    Parameters
    ----------
    client : Client
        Where the service is, and the key.
    session : dict
        The answer of :meth:`Client.open_session`.
    """

    def __init__(self, client: Client, session: dict):
        self.name = session["policy"]
        self.dt = float(session["dt"])
        self.session_id = session["id"]
        url = client.base_url.replace("http", "ws", 1) + f"/v1/sessions/{self.session_id}/stream"
        self._ws = connect(url, additional_headers={"Authorization": f"Bearer {client.key}"},
                           compression=None, open_timeout=10)
        self._seq = 0

    def reset(self) -> None:
        """A session starts fresh; nothing to do (a new pass opens a new session)."""

    def step(self, m: Measurement) -> Correction:
        """Send this cycle's measurement (t in s, Fn/Ft in N); the service's correction."""
        self._seq += 1
        self._ws.send(f'{{"seq":{self._seq},"t":{float(m.t)!r},"fn":{float(m.fn)!r},'
                      f'"ft":{float(m.ft)!r}}}')
        answer = json.loads(self._ws.recv(timeout=10))
        if answer.get("seq") != self._seq:
            raise RuntimeError(f"session {self.session_id}: expected seq {self._seq}, "
                               f"got {answer}")
        flags = Flag.NONE
        for name in answer["flags"]:
            flags |= _FLAG_BY_NAME[name]
        return Correction(answer["dz"], answer["dv"], answer["dx"], flags)

    def close(self) -> None:
        self._ws.close()
