"""The bridge and the service: a model artifact fetched once (sha256 checked, cached), the
pass log uploaded when the pass ends, and the counters as Prometheus text.

Network work happens before the pass starts and after it ends, never inside the control
loop; the metrics endpoint answers from a thread of its own and is off unless asked for.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import tempfile
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

from lfd_deburr.errors import InputError

__all__ = ["fetch_artifact", "upload_pass_log", "serve_metrics", "MAX_ARTIFACT_BYTES"]

#: Largest artifact accepted from the service (bytes).
MAX_ARTIFACT_BYTES = 64 * 1024 * 1024
_ID = re.compile(r"^[A-Za-z0-9_-]{1,100}$")


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _write_atomic(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
        os.replace(tmp, path)
    except OSError:
        Path(tmp).unlink(missing_ok=True)
        raise


def fetch_artifact(
    base_url: str, model_id: str, key: str, cache_dir: Path, timeout: float = 30.0
) -> tuple[Path, str, bool]:
    """The artifact of a ready model: from the cache if it holds it intact, else from the
    service (``GET /v1/models/{id}/artifact``), its sha256 checked against the service's
    ETag, then cached (written atomically).

    Returns
    -------
    (path, sha256, fetched)
        The cached file, its sha256 (hex), and whether it came over the network.

    Raises
    ------
    InputError
        A bad model id, the service unreachable or refusing, the model not ready, a body
        larger than :data:`MAX_ARTIFACT_BYTES`, or a sha256 that does not match.
    """
    if not _ID.match(model_id):
        raise InputError("--model-id", f"not a model id: {model_id!r}")
    cache_dir = Path(cache_dir)
    cached, recorded = cache_dir / f"{model_id}.json", cache_dir / f"{model_id}.sha256"
    if cached.is_file() and recorded.is_file():
        data = cached.read_bytes()
        sha = recorded.read_text().strip()
        if _sha256(data) == sha:
            return cached, sha, False
    import httpx

    headers = {"Authorization": f"Bearer {key}"}
    base = base_url.rstrip("/")
    try:
        with httpx.Client(timeout=timeout, headers=headers) as client:
            doc = client.get(f"{base}/v1/models/{model_id}")
            if doc.status_code != 200:
                raise InputError(
                    "--model-id", f"the service answered {doc.status_code}: {doc.text[:300]}"
                )
            status = doc.json().get("status")
            if status != "ready":
                raise InputError("--model-id", f"model {model_id} is {status}, not ready")
            with client.stream("GET", f"{base}/v1/models/{model_id}/artifact") as r:
                if r.status_code != 200:
                    raise InputError(
                        "--model-id", f"the artifact: the service answered {r.status_code}"
                    )
                chunks, size = [], 0
                for chunk in r.iter_bytes():
                    size += len(chunk)
                    if size > MAX_ARTIFACT_BYTES:
                        raise InputError(
                            "--model-id", f"artifact larger than {MAX_ARTIFACT_BYTES} bytes"
                        )
                    chunks.append(chunk)
                etag = r.headers.get("ETag", "").strip('"')
    except httpx.HTTPError as exc:
        raise InputError("--service", f"cannot reach {base_url}: {exc}") from None
    data = b"".join(chunks)
    sha = _sha256(data)
    if not etag:
        raise InputError("--service", "the artifact came without its sha256 (ETag)")
    if sha != etag:
        raise InputError(
            "--service", f"artifact sha256 {sha} does not match the service's {etag}: refused"
        )
    cache_dir.mkdir(parents=True, exist_ok=True)
    _write_atomic(cached, data)
    _write_atomic(recorded, (sha + "\n").encode())
    return cached, sha, True


def upload_pass_log(base_url: str, key: str, folder: Path, timeout: float = 60.0) -> dict:
    """``POST /v1/datasets`` with the log's manifest and ``pass.csv``; the service's JSON
    answer, or ``InputError`` naming the service's refusal."""
    import httpx

    folder = Path(folder)
    manifest = (folder / "manifest.json").read_text(encoding="utf-8")
    log = json.loads(manifest)["log"]
    try:
        r = httpx.post(
            f"{base_url.rstrip('/')}/v1/datasets",
            headers={"Authorization": f"Bearer {key}"},
            data={"manifest": manifest},
            files=[("files", (log, (folder / log).read_bytes(), "text/csv"))],
            timeout=timeout,
        )
    except httpx.HTTPError as exc:
        raise InputError("--service", f"cannot upload the pass log: {exc}") from None
    if r.status_code not in (200, 201):
        raise InputError("--service", f"the pass log was refused ({r.status_code}): {r.text[:300]}")
    return r.json()


def serve_metrics(counters: dict, host: str, port: int) -> ThreadingHTTPServer:
    """Serve ``GET /metrics`` (Prometheus text) from a daemon thread; returns the server
    (``server.server_address``, ``server.shutdown()``)."""

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802 - the http.server name
            if self.path != "/metrics":
                self.send_error(404)
                return
            lines = []
            for name, value in list(counters.items()):
                if isinstance(value, (int, float)) and name != "flags":
                    kind = "gauge" if name == "last_fn" else "counter"
                    metric = f"lfd_bridge_{name}" + ("_newtons" if name == "last_fn" else "_total")
                    lines.append(f"# TYPE {metric} {kind}\n{metric} {float(value):g}")
            body = ("\n".join(lines) + "\n").encode()
            self.send_response(200)
            self.send_header("Content-Type", "text/plain; version=0.0.4")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):  # no access log on the cell PC's terminal
            pass

    server = ThreadingHTTPServer((host, port), Handler)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server
