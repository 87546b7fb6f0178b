"""Untrusted files cannot take the server down: each attack file (generated here) is
uploaded to a live uvicorn, SQLite and PostgreSQL, and must get a 422 naming the problem,
store nothing, and leave a correction session opened before the attack answering.

Also: a reader that really crashes (Open3D's PLY reader on an 1100-character header line,
reached with the pre-check switched off) costs only the validating subprocess; a zip bomb
leaves the server process's peak RSS under 500 MB; the CLI refuses a truncated scan.
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import threading
import time
import zipfile
from pathlib import Path

import httpx
import numpy as np
import pytest
from service_support import (
    ROOT,
    SAMPLES,
    ProcessServer,
    auth,
    make_key,
    serve_for_module,
    zip_dataset,
)

UNITS = {"length": "mm", "angle": "deg", "force": "N", "time": "s"}
SCAN_MANIFEST = {
    "format": "lfd-deburr/dataset@1",
    "kind": "scan",
    "name": "attack",
    "units": UNITS,
    "scan": "scan.ply",
}


# -- attack files ------------------------------------------------------------------------------
def _points(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(0, 8, n), rng.uniform(0, 40, n), rng.normal(0, 0.01, n)])


def _ply_header(fmt: str, n: int, comment: str = "") -> bytes:
    extra = f"comment {comment}\n" if comment else ""
    return (
        f"ply\nformat {fmt} 1.0\n{extra}element vertex {n}\nproperty double x\n"
        "property double y\nproperty double z\nend_header\n"
    ).encode()


def long_header_ply() -> bytes:
    """A valid binary PLY but for one 1100-character header line (Open3D aborts on it)."""
    return _ply_header("binary_little_endian", 1000, "A" * 1092) + _points(1000).tobytes()


def truncated_ply(declared: int = 100_000, holds: int = 60_000) -> bytes:
    """A binary PLY declaring ``declared`` vertices whose body holds only ``holds``."""
    return _ply_header("binary_little_endian", declared) + _points(holds).tobytes()


def corrupt_ascii_ply() -> tuple[bytes, int]:
    """An ASCII PLY with a non-numeric value; (bytes, the bad line's number)."""
    pts = _points(1000)
    rows = [f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in pts]
    rows[300] = "1.0 #### 0.0"
    head = _ply_header("ascii", 1000)
    return head + ("\n".join(rows) + "\n").encode(), head.count(b"\n") + 301


def scan_bundle(scan: bytes, name: str = "scan.ply", manifest: dict | None = None) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("manifest.json", json.dumps(manifest or {**SCAN_MANIFEST, "scan": name}))
        zf.writestr(name, scan)
    return buf.getvalue()


def zip_bomb(unpacked: int) -> bytes:
    """A deflection bundle whose forces.csv is a header and ``unpacked`` bytes of '0'
    (one line), deflated about 1000:1. The header declares the true size: the ratio check
    must refuse it before a byte is written (the old server inflated and read it whole)."""
    folder = SAMPLES / "ramp-450"
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as zf:
        zf.writestr("manifest.json", (folder / "manifest.json").read_bytes())
        zf.writestr("scan.ply", (folder / "scan.ply").read_bytes())
        chunk = b"0" * (1 << 20)
        with zf.open("forces.csv", "w") as out:  # deflated at the zip's level 9
            out.write(b"t,y,fn,ft\n")
            for _ in range(unpacked // len(chunk)):
                out.write(chunk)
    return buf.getvalue()


def _deflection_files(forces: bytes | None = None, manifest_text: str | None = None):
    """multipart (data, files) of the ramp-450 sample with ``forces.csv`` / manifest replaced."""
    folder = SAMPLES / "ramp-450"
    manifest = (
        manifest_text if manifest_text is not None else (folder / "manifest.json").read_text()
    )
    files = [
        (
            "files",
            ("forces.csv", forces if forces is not None else (folder / "forces.csv").read_bytes()),
        ),
        ("files", ("scan.ply", (folder / "scan.ply").read_bytes())),
    ]
    return {"manifest": manifest}, files


def _manifest_with(meta_text: str) -> str:
    """The sample manifest's text with ``"meta": <meta_text>`` spliced in (as raw JSON)."""
    text = (SAMPLES / "ramp-450" / "manifest.json").read_text().rstrip()
    assert text.endswith("}")
    return text[:-1].rstrip() + f', "meta": {meta_text}}}'


def _blank_line_csv() -> tuple[bytes, int]:
    lines = (SAMPLES / "ramp-450" / "forces.csv").read_text().splitlines()
    lines.insert(49, "")  # becomes line 50 of the file
    return ("\n".join(lines) + "\n").encode(), 50


def _kilonewton_csv() -> bytes:
    """The sample force log with fn written in kN (a unit mistake, not an attack)."""
    lines = (SAMPLES / "ramp-450" / "forces.csv").read_text().splitlines()
    i = lines[0].split(",").index("fn")
    rows = []
    for line in lines[1:]:
        cells = line.split(",")
        cells[i] = repr(float(cells[i]) / 1000.0)
        rows.append(",".join(cells))
    return ("\n".join([lines[0], *rows]) + "\n").encode()


# -- the live servers --------------------------------------------------------------------------
@pytest.fixture(scope="module", params=["sqlite", "postgres"])
def server(request, tmp_path_factory):
    for srv in serve_for_module(request.param, tmp_path_factory, "attack"):
        url = srv.database_url
        srv.engineer = make_key(srv.base, "engineer", srv.data_dir, url)
        srv.controller = make_key(srv.base, "controller", srv.data_dir, url)
        yield srv


def _stored(srv) -> tuple:
    """(dataset ids over HTTP, blob names, temp blobs, scratch entries)."""
    ids = sorted(
        d["id"]
        for d in httpx.get(srv.base + "/v1/datasets", headers=auth(srv.engineer)).json()["datasets"]
    )
    blobs = srv.app.state.lfd.blobs
    scratch = srv.app.state.lfd.settings.scratch_dir
    return (
        ids,
        sorted(blobs.names()),
        sorted(p.name for p in blobs.root.glob(".tmp-*")),
        sorted(p.name for p in scratch.iterdir()) if scratch.exists() else [],
    )


class _Session:
    """A correction session (policy "none", no model) stepped before and after attacks."""

    def __init__(self, base: str, key: str):
        self.base, self.headers, self.seq = base, auth(key), 0
        r = httpx.post(
            base + "/v1/sessions", json={"policy": "none", "dt": 0.004}, headers=self.headers
        )
        assert r.status_code == 201, r.text
        self.id = r.json()["id"]
        self.step()

    def step(self) -> dict:
        self.seq += 1
        r = httpx.post(
            f"{self.base}/v1/sessions/{self.id}/step",
            headers=self.headers,
            json={"seq": self.seq, "t": 0.004 * self.seq, "fn": 1.0, "ft": 0.0},
            timeout=10,
        )
        assert r.status_code == 200, r.text
        assert r.json()["seq"] == self.seq
        return r.json()


@pytest.fixture(scope="module")
def session(server):
    return _Session(server.base, server.controller)


def _post(srv, files, data=None):
    return httpx.post(
        srv.base + "/v1/datasets", files=files, data=data, headers=auth(srv.engineer), timeout=120
    )


def _refused(srv, session, r, field: str, *phrases: str):
    """The answer is a 422 problem naming ``field`` and saying each phrase."""
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    doc = r.json()
    assert doc["field"] == field, doc
    for phrase in phrases:
        assert phrase in doc["detail"], doc
    session.step()  # the session opened before the attack still answers


def _bundle(name: str, data: bytes) -> tuple[dict, None]:
    return {"bundle": (name, data)}, None


def _with_manifest(meta_text: str) -> tuple[list, dict]:
    data, files = _deflection_files(manifest_text=_manifest_with(meta_text))
    return files, data


def _with_forces(forces: bytes) -> tuple[list, dict]:
    data, files = _deflection_files(forces=forces)
    return files, data


def _repetitive_scan() -> tuple[list, dict]:
    """A valid scan that deflates ~1000:1 (two points repeated): multipart needs no zip,
    but the stored bundle must stay within what the job workers will unpack."""
    manifest = {**SCAN_MANIFEST, "scan": "scan.csv"}
    return [("files", ("scan.csv", b"x,y,z\n" + b"0,0,0\n8,40,0\n" * 200_000))], {
        "manifest": json.dumps(manifest)
    }


# attack → (files, form fields), the field the 422 names, phrases its detail says
ATTACKS = {
    "long-header-ply": lambda: (
        *_bundle("a.zip", scan_bundle(long_header_ply())),
        "scan.ply",
        ["header line 3", "longer than 1000"],
    ),
    "truncated-binary-ply": lambda: (
        *_bundle("a.zip", scan_bundle(truncated_ply())),
        "scan.ply",
        ["declares 100000 vertices, holds 60000"],
    ),
    "corrupt-ascii-ply": lambda: (
        *_bundle("a.zip", scan_bundle(corrupt_ascii_ply()[0])),
        "scan.ply",
        [f"corrupt data at line {corrupt_ascii_ply()[1]}"],
    ),
    "zip-bomb": lambda: (
        *_bundle("bomb.zip", zip_bomb(8 << 20)),
        "bomb.zip:forces.csv",
        ["ratio over 200:1"],
    ),
    "deep-json": lambda: (
        *_with_manifest("[" * 50_000 + "]" * 50_000),
        "manifest.json",
        ["nested", "at most 32"],
    ),
    "1e309": lambda: (
        *_with_manifest('{"gain": 1e309}'),
        "manifest.json:meta.gain",
        ["overflows to infinity"],
    ),
    "5000-digit-int": lambda: (
        *_with_manifest('{"n": ' + "7" * 5000 + "}"),
        "manifest.json:meta.n",
        ["5000 digits"],
    ),
    "infinity-in-meta": lambda: (
        *_with_manifest('{"x": [1, -Infinity]}'),
        "manifest.json:meta.x.1",
        ["-Infinity"],
    ),
    "repetitive-scan-csv": lambda: (
        *_repetitive_scan(),
        "scan.csv",
        ["compresses more than 200:1"],
    ),
    "blank-csv-line": lambda: (
        *_with_forces(_blank_line_csv()[0]),
        "forces.csv:row 50",
        ["blank line"],
    ),
    "forces-in-kN": lambda: (*_with_forces(_kilonewton_csv()), "forces.csv:fn", ["is it in kN?"]),
}


@pytest.mark.parametrize("attack", list(ATTACKS))
def test_attack_file_is_422_and_stores_nothing(server, session, attack):
    files, data, field, phrases = ATTACKS[attack]()
    before = _stored(server)
    r = _post(server, files, data)
    _refused(server, session, r, field, *phrases)
    assert _stored(server) == before


def test_good_upload_still_stored_after_the_attacks(server, session):
    """The sandbox path stores valid data exactly as before (summary from the child)."""
    r = _post(server, {"bundle": ("ramp.zip", zip_dataset(SAMPLES / "ramp-450"))})
    assert r.status_code in (200, 201), r.text
    doc = r.json()
    assert doc["kind"] == "deflection" and doc["summary"]["n_force_samples"] == 2051
    assert doc["summary"]["n_scan_points"] > 10_000
    # the multipart form of the same content has the same id
    data, files = _deflection_files()
    again = _post(server, files, data)
    assert again.status_code == 200 and again.json()["id"] == doc["id"]
    session.step()


def test_a_crashing_reader_costs_only_its_subprocess(server, session, monkeypatch):
    """Open3D's own PLY reader really aborts on the 1100-character header line
    (``buffer overflow detected``, SIGABRT): reached here with the pre-check off, it kills
    the validating subprocess only; the server answers 422 and keeps serving."""
    monkeypatch.setenv("LFD_UNSAFE_OPEN3D_PLY", "1")  # the subprocess inherits it
    before = _stored(server)
    r = _post(server, {"bundle": ("a.zip", scan_bundle(long_header_ply()))})
    # Open3D's own last words prove it was the reader, not the start-up, that died
    assert "buffer overflow" in r.json()["detail"] or "Line too long" in r.json()["detail"]
    _refused(
        server,
        session,
        r,
        "scan.ply",
        "could not read scan.ply",
        "the reader crashed",
        "SIGABRT",
        "nothing was stored",
    )
    assert _stored(server) == before
    assert httpx.get(server.base + "/v1/health").status_code == 200


def test_a_reader_over_its_memory_or_time_limit_is_422(tmp_path):
    """A scan that needs more memory than the subprocess may have, and a reader stopped at
    its wall-time limit: 422, nothing stored, the session answers."""
    from service_support import ThreadServer

    srv = ThreadServer(tmp_path / "d", validate_memory_bytes=420 * 2**20).start()
    try:
        srv.engineer = make_key(srv.base, "engineer", srv.data_dir, None)
        srv.controller = make_key(srv.base, "controller", srv.data_dir, None)
        session = _Session(srv.base, srv.controller)
        # 14 M points as float32: 168 MB on disk and 336 MB as float64, over the 420 MiB
        # limit whatever the imports take
        n = 14_000_000
        body = np.zeros((n, 3), "<f4")
        body[:, 0] = np.linspace(0, 8, n, dtype=np.float32)
        body[:, 1] = np.linspace(0, 40, n, dtype=np.float32)
        ply = (
            b"ply\nformat binary_little_endian 1.0\nelement vertex %d\nproperty float x\n"
            b"property float y\nproperty float z\nend_header\n" % n
        ) + body.tobytes()
        del body
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
            zf.writestr("manifest.json", json.dumps(SCAN_MANIFEST))
            zf.writestr("scan.ply", ply)
        del ply
        before = _stored(srv)
        r = _post(srv, {"bundle": ("big.zip", buf.getvalue())})
        _refused(srv, session, r, "scan.ply", "could not read scan.ply", "nothing was stored")
        print("memory limit:", r.json()["detail"])
        assert "memory" in r.json()["detail"] or "crashed" in r.json()["detail"], r.json()
        assert _stored(srv) == before
        # the same limits object: a wall-time limit too short for any read
        srv.app.state.lfd.settings.validate_timeout_s = 0.01  # below a bare interpreter start
        r = _post(
            srv,
            {
                "bundle": (
                    "a.zip",
                    scan_bundle(
                        _ply_header("binary_little_endian", 1000) + _points(1000).tobytes()
                    ),
                )
            },
        )
        _refused(srv, session, r, r.json().get("field"), "took longer than 0.01 s")
        assert _stored(srv) == before
    finally:
        srv.stop()


def _store_unchecked(srv, name: str, bundle: bytes) -> str:
    """A dataset row and blob written directly, as a server before these checks stored
    them: the report job must meet the bad scan with a reason, not die on it."""
    import hashlib
    import secrets

    from service.storage.models import DatasetRow

    state = srv.app.state.lfd
    src = srv.data_dir / f"{name}.zip"
    src.write_bytes(bundle)
    blob, size = state.blobs.put_file(src)
    ds_id = "ds" + secrets.token_hex(7)
    with state.db() as db:
        db.add(
            DatasetRow(
                id=ds_id,
                sha256=hashlib.sha256(bundle).hexdigest(),
                kind="scan",
                name=name,
                summary={},
                blob_sha256=blob,
                size=size,
            )
        )
        db.commit()
    return ds_id


def test_report_job_on_a_bad_stored_scan_fails_with_a_reason(server, session):
    from service_support import wait_job

    with httpx.Client(base_url=server.base, headers=auth(server.engineer), timeout=60) as c:
        for name, ply, phrase in [
            ("cut", truncated_ply(), "declares 100000 vertices, holds 60000"),
            ("long", long_header_ply(), "header line 3 is longer than 1000"),
        ]:
            ds_id = _store_unchecked(server, name, scan_bundle(ply))
            r = c.post("/v1/reports", json={"scans": [{"dataset_id": ds_id, "label": name}]})
            assert r.status_code == 202, r.text
            doc = wait_job(c, f"/v1/reports/{r.json()['id']}", timeout=120)
            assert doc["status"] == "failed" and phrase in doc["error"], doc
            assert doc["error"].startswith("scan.ply:"), doc
            session.step()


# -- zip bomb against a server in its own process: its peak RSS ---------------------------------
def _vm(pid: int, key: str) -> int:
    """A /proc/PID/status figure (kB)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    raise KeyError(key)


def test_zip_bomb_leaves_server_rss_low_and_sessions_answering(tmp_path):
    bomb = zip_bomb(200 << 20)  # 200 MiB of "0" in a ~0.2 MB zip
    member = zipfile.ZipFile(io.BytesIO(bomb)).getinfo("forces.csv")
    ratio = member.file_size / member.compress_size
    assert ratio > 800 and len(bomb) < 500_000
    srv = ProcessServer(tmp_path / "data").start()
    try:
        controller = make_key(srv.base, "controller", srv.data_dir, None)
        session = _Session(srv.base, controller)
        peak = [_vm(srv.proc.pid, "VmRSS")]
        done = threading.Event()

        def sample():
            while not done.is_set():
                try:
                    peak.append(_vm(srv.proc.pid, "VmRSS"))
                except (OSError, KeyError):
                    return
                time.sleep(0.01)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        started = time.monotonic()
        r = httpx.post(
            srv.base + "/v1/datasets",
            files={"bundle": ("bomb.zip", bomb)},
            headers=auth(),
            timeout=120,
        )
        elapsed = time.monotonic() - started
        done.set()
        sampler.join(5)
        hwm = _vm(srv.proc.pid, "VmHWM")
        print(
            f"zip bomb: {len(bomb)} B zip (forces.csv {ratio:.0f}:1), answered "
            f"{r.status_code} in {elapsed:.2f} s; server VmRSS peak {max(peak) / 1024:.0f} MB, "
            f"VmHWM {hwm / 1024:.0f} MB"
        )
        assert max(peak) < 500 * 1024 and hwm < 500 * 1024
        assert r.status_code == 422, r.text
        assert r.json()["field"] == "bomb.zip:forces.csv" and "ratio" in r.json()["detail"]
        session.step()
        ids = httpx.get(srv.base + "/v1/datasets", headers=auth()).json()["datasets"]
        assert ids == []
        assert list((srv.data_dir / "blobs").rglob("*.zip")) == []
        assert [p for p in (srv.data_dir / "tmp").iterdir()] == []
    finally:
        srv.stop()


# -- the same files through the CLI ------------------------------------------------------------
def test_cli_report_refuses_a_truncated_scan(tmp_path):
    scan = tmp_path / "scan.ply"
    scan.write_bytes(truncated_ply())
    out = tmp_path / "out"
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            "from lfd_app.cli import main; main()",
            "report",
            str(scan),
            "--out",
            str(out),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert proc.returncode == 2, proc.stderr
    assert "declares 100000 vertices, holds 60000" in proc.stderr
    assert f"{scan.parent.name}/{scan.name}" in proc.stderr  # the file, without temp paths
    assert not out.exists() or not any(out.iterdir())


def test_a_scan_with_no_return_points_is_stored_and_reported(server, session):
    """A scanner's no-return points (NaN) in a report-only scan: stored, counted in the
    summary; the report drops and counts them, and refuses the scan when asked strict."""
    from service_support import wait_job

    pts = _points(2000, seed=4)
    pts[[5, 17, 1999], 2] = np.nan
    ply = _ply_header("binary_little_endian", len(pts)) + pts.astype("<f8").tobytes()
    manifest = {**SCAN_MANIFEST, "name": "no-return"}
    r = _post(server, {"bundle": ("nan.zip", scan_bundle(ply, manifest=manifest))})
    assert r.status_code == 201, r.text
    doc = r.json()
    assert doc["summary"]["n_nonfinite_points"] == 3 and doc["summary"]["n_scan_points"] == 2000
    with httpx.Client(base_url=server.base, headers=auth(server.engineer), timeout=60) as c:
        for strict in (False, True):
            r = c.post(
                "/v1/reports",
                json={"scans": [{"dataset_id": doc["id"], "label": "A"}], "strict": strict},
            )
            assert r.status_code == 202, r.text
            job = wait_job(c, f"/v1/reports/{r.json()['id']}", timeout=120)
            if strict:
                assert job["status"] == "failed" and "NaN" in job["error"], job
            else:
                assert job["status"] == "ready", job
                scan = job["result"]["scans"][0]
                assert scan["counts"]["non_finite"] == 3, scan["counts"]
                assert any("non-finite" in w or "NaN" in w for w in scan["warnings"]), scan
    session.step()
