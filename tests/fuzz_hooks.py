"""Schemathesis hooks of ``tests/test_service_fuzz.py`` (loaded by ``st`` through
``SCHEMATHESIS_HOOKS=fuzz_hooks``): what a request body must hold that its schema cannot say.

The schemas say every bound, pattern, enum and combination the validation checks (e.g.
``config`` of the model's ``kind``, a bundle *or* a manifest, ``gain`` in (0, 1], unique
``session_ids``, the tolerance names); what they cannot say is filled in here, as a
``map_case`` hook, so it applies to the coverage phase's cases as well as to the fuzzing
phase's:

- **ids that name stored resources** (``dataset_ids`` of ``POST /v1/models``,
  ``session_ids`` of refine, ``model_id`` of ``POST /v1/sessions``, a report's
  ``scans[].dataset_id``, any ``calibration_id``): generated as any string they name
  nothing, so the operation would only answer 404. Every second body of an operation gets
  the real ids from ``LFD_FUZZ_IDS`` (JSON written by the test), the rest as generated (the
  404 path stays tested); "every second" counts per operation, phase and mode, from the
  first, so a phase with one valid case still sends real ids once. ``POST /v1/models`` gets real ids every time (its body names
  datasets and a calibration; with either generated it is a 404 nearly always), of the
  dataset kind its ``kind`` trains on.
- **file contents** (valid, positive cases only, every second one, at most three per
  phase: each costs a validating subprocess): ``POST /v1/datasets`` sends a real sample
  bundle (a zip holding a manifest and its files) instead of the generated parts;
  ``POST /v1/sessions/{id}/scan`` a real scan (CSV) of the session's pass, with a valid
  JSON ``scan_direction`` / ``reference`` where the body has one.
- **path parameters**: the config's values, set again on every case (schemathesis fills
  some from earlier answers — a model just queued, a session still open — which reach
  only 404s and 409s).
- **references inside a body**: a report's ``baseline`` must be one of its scans' labels,
  and the labels distinct; a real report body gets them so.

The other half of the bodies keeps what was generated, so refused contents (a PNG as a
bundle, a zip of junk, garbage as a scan) stay tested. With ``LFD_FUZZ_LOG=path`` every
answer is appended to ``path`` as a JSON line (operation, phase, mode, status, body,
answer): the way to see why generated data was refused.
"""

from __future__ import annotations

import json
import os
import time
from collections import Counter
from pathlib import Path

import schemathesis

_IDS = json.loads(os.environ.get("LFD_FUZZ_IDS", "{}"))
_FILES = {k: Path(v).read_bytes() for k, v in _IDS.get("files", {}).items()}
_drawn: Counter = Counter()
_LOG = os.environ.get("LFD_FUZZ_LOG")
_UPLOADS = ("/v1/datasets", "/v1/sessions/{session_id}/scan")
_MAX_REAL_UPLOADS = 3  # per operation and phase


def _real_this_time(case) -> bool:
    # the first case of each operation, phase and mode, the third, ...: a phase that makes
    # only one valid case still sends real data once
    meta = case.meta
    label = f"{case.operation.method.upper()} {case.operation.path}"
    key = (label, meta and meta.phase.name, meta and meta.generation.mode)
    _drawn[key] += 1
    return _drawn[key] % 2 == 1


def _positive(case) -> bool:
    return case.meta is not None and case.meta.generation.mode.value == "positive"


def _real_ids(method: str, path: str, body: dict) -> None:
    if "calibration_id" in body and _IDS.get("calibration"):
        body["calibration_id"] = _IDS["calibration"]  # names a stored profile
    if method == "POST" and path == "/v1/models" and isinstance(body.get("dataset_ids"), list):
        kind = body.get("kind", "compensation")
        ids = _IDS["skill_datasets"] if kind == "skill" else _IDS["datasets"]
        body["dataset_ids"] = ids[: max(1, min(len(ids), len(body["dataset_ids"])))]
    elif path.endswith("/refine") and isinstance(body.get("session_ids"), list):
        body["session_ids"] = _IDS["scanned_sessions"]
    elif method == "POST" and path == "/v1/sessions" and "model_id" in body:
        body["model_id"] = _IDS["model"]
    elif method == "POST" and path == "/v1/reports" and isinstance(body.get("scans"), list):
        for scan in body["scans"]:
            if isinstance(scan, dict) and "dataset_id" in scan:
                scan["dataset_id"] = _IDS["datasets"][0]


def _real_report(body: dict) -> None:
    labels = []
    for i, scan in enumerate(body.get("scans") or []):
        if isinstance(scan, dict) and isinstance(scan.get("label"), str):
            if scan["label"] in labels:  # distinct, within the schema's 64 characters
                scan["label"] = f"{scan['label'][:54]}~{i}"
            labels.append(scan["label"])
    if isinstance(body.get("baseline"), str) and labels:
        body["baseline"] = labels[0]


def _real_scan(body: dict) -> None:
    body["scan"] = _FILES["scan"]
    if "scan_direction" in body:
        body["scan_direction"] = "[0, 1, 0]"
    if "reference" in body:
        body["reference"] = '{"type": "plane", "z": 0}'


@schemathesis.hook
def map_case(ctx, case):
    if not _IDS:
        return case
    method, path = case.operation.method.upper(), case.operation.path
    label = f"{method} {path}"
    if label in _IDS.get("paths", {}):
        # the config's path parameters, again: schemathesis fills some from earlier
        # answers (a model just queued, a session still open), which reach only 404s/409s
        case.path_parameters = {**(case.path_parameters or {}), **_IDS["paths"][label]}
    body = case.body
    if not isinstance(body, dict):
        return case
    # a model's body names datasets and maybe a calibration: all real every time (an
    # unknown id's 404 is tested in test_service_api), else every second body
    if not (method == "POST" and path == "/v1/models") and not _real_this_time(case):
        return case
    _real_ids(method, path, body)
    if not _positive(case):
        return case  # contents stay as generated: refused as they should be
    if path in _UPLOADS:
        # a real upload costs a validating subprocess (~1 s): a few per phase are enough
        key = ("upload", label, case.meta.phase.name)
        _drawn[key] += 1
        if _drawn[key] > _MAX_REAL_UPLOADS:
            return case
    if method == "POST" and path == "/v1/datasets":
        body.clear()  # in place: the case's body is this dict
        body["bundle"] = _FILES["bundle"]
    elif method == "POST" and path == "/v1/sessions/{session_id}/scan":
        _real_scan(body)
    elif method == "POST" and path == "/v1/reports":
        _real_report(body)
    return case


@schemathesis.hook
def after_call(ctx, case, response):
    if not _LOG or case.meta is None:
        return
    record = {
        "op": f"{case.operation.method.upper()} {case.operation.path}",
        "phase": str(case.meta.phase.name),
        "mode": str(case.meta.generation.mode.value),
        "status": response.status_code,
        "body": repr(case.body)[:300],
        "answer": response.text[:400],
        "t": time.time(),
    }
    with open(_LOG, "a") as fh:
        fh.write(json.dumps(record) + "\n")
