"""Schemathesis hooks of ``tests/test_service_fuzz.py`` (loaded by ``st`` through
``SCHEMATHESIS_HOOKS=fuzz_hooks``): ids inside request bodies that name real resources.

A path parameter is set by the run's config; an id in a body (``dataset_ids`` of ``POST
/v1/models``, ``session_ids`` of refine, ``model_id`` of ``POST /v1/sessions``, a report's
``scans[].dataset_id``, any ``calibration_id``) is generated as any string and names nothing, so the operation
would only ever answer 404. Every other generated body keeps its generated ids (the 404
path stays tested); every second one gets the real ids from ``LFD_FUZZ_IDS`` (JSON written
by the test), the rest of the body as generated — so the validation past the lookup is
reached too. ``POST /v1/models`` gets real ids every time (its body names datasets and a
calibration; with either generated it is a 404 nearly always).
"""

from __future__ import annotations

import json
import os

import schemathesis

_IDS = json.loads(os.environ.get("LFD_FUZZ_IDS", "{}"))
_drawn = {"n": 0}


def _real_this_time() -> bool:
    _drawn["n"] += 1
    return _drawn["n"] % 2 == 0


@schemathesis.hook
def map_body(ctx, body):
    operation = ctx.operation
    if operation is None or not isinstance(body, dict) or not _IDS:
        return body
    method, path = operation.method.upper(), operation.path
    # a model's body names datasets and maybe a calibration: all real every time (an
    # unknown id's 404 is tested in test_service_api), else every second body
    if not (method == "POST" and path == "/v1/models") and not _real_this_time():
        return body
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
    return body
