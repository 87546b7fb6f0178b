"""Session and storage units in-process: step parsing, the seq rules, the never-crash
rule, latency bookkeeping, and the blob store's atomic writes."""

from __future__ import annotations

import json
import math

import pytest

from calibration.profile import default_profile
from lfd_deburr.control import Correction, Flag, Limits, make_policy
from lfd_deburr.control.base import Policy
from service.sessions import LiveSession, StepError, parse_step
from service.storage.blobs import BlobStore, TooLarge


class Exploding(Policy):
    name = "exploding"

    def _step(self, elapsed, fn, ft):
        if fn > 30:
            raise RuntimeError("model blew up")
        return Correction(-0.01 * fn, 0.0, 0.0, Flag.NONE)


def _session(policy=None):
    return LiveSession(
        "ss_t", policy or make_policy("none", dt=0.004), "h", "k", default_profile(), {}
    )


@pytest.mark.parametrize(
    "raw, field",
    [
        ("{", "body"),
        ("[]", "body"),
        ('{"seq": 1, "t": NaN, "fn": 1}', "body"),
        ('{"seq": 1, "t": 1e999, "fn": 1}', "t"),
        ('{"seq": -1, "t": 0, "fn": 1}', "seq"),
        ('{"seq": 1.5, "t": 0, "fn": 1}', "seq"),
        ('{"seq": true, "t": 0, "fn": 1}', "seq"),
        ('{"seq": 99999999999999999999, "t": 0, "fn": 1}', "seq"),
        ('{"seq": 1, "fn": 1}', "t"),
        ('{"seq": 1, "t": 0}', "fn"),
        ('{"seq": 1, "t": 0, "fn": "2"}', "fn"),
        ('{"seq": 1, "t": 0, "fn": 1, "x": 2}', "x"),
        ('{"seq": 1, "t": 0, "fn": null}', "fn"),
        ('{"seq": 1, "t": 0, "wrench": [1, 2, 3]}', "orientation"),
        ('{"seq": 1, "t": 0, "wrench": [1, 2, 3], "orientation": [0, 0, 1]}', "wrench"),
        ('{"seq": 1, "t": 1' + "0" * 5000 + ', "fn": 1}', "body"),
    ],
)
def test_bad_step_messages_name_the_field(raw, field):
    with pytest.raises(StepError) as info:
        parse_step(raw)
    assert info.value.field == field
    assert json.loads(info.value.as_json())["status"] == 422


def test_good_step_messages():
    assert parse_step(b'{"seq": 3, "t": 1, "fn": 2}') == (3, 1.0, 2.0, 0.0, None, None)
    seq, t, fn, ft, w, o = parse_step(
        '{"seq": 0, "t": 0.5, "wrench": [0,0,-5,0,0,0], "orientation": [0, 0, -1]}'
    )
    assert w == [0, 0, -5, 0, 0, 0] and o == [0, 0, -1]


def test_never_crash_holds_the_last_correction():
    s = _session(Exploding(0.004, Limits(max_rate=100.0)))  # 0.4 mm per answer
    first = json.loads(s.step(1, 0.004, 10.0, 1.0))
    boom = json.loads(s.step(2, 0.008, 35.0, 1.0))
    assert boom["flags"] == ["model_error"]
    assert boom["dz"] == first["dz"]
    after = json.loads(s.step(3, 0.012, 20.0, 1.0))
    assert after["flags"] == [] and after["dz"] == -0.2
    summary = s.summary()
    assert summary["cycles"] == 3 and summary["flags"] == {"model_error": 1}


class _ContractBreaker:
    """Not a GuardedStep: a policy object whose step itself raises above 30 N."""

    def step(self, m):
        if m.fn > 30.0:
            raise RuntimeError("step blew up")
        return Correction(-0.01 * m.fn, 0.0, 0.0, Flag.NONE)


def test_a_policy_raising_despite_the_contract_is_caught_at_the_edge():
    """The session's one guard of its own: the last answer again, flagged model_error."""
    s = _session(_ContractBreaker())
    first = json.loads(s.step(1, 0.004, 10.0, 1.0))
    boom = json.loads(s.step(2, 0.008, 35.0, 1.0))
    assert boom == {**first, "seq": 2, "flags": ["model_error"]}
    assert json.loads(s.step(3, 0.012, 20.0, 1.0))["dz"] == -0.2
    assert s.summary()["flags"] == {"model_error": 1}


def test_repeat_and_stale():
    s = _session(Exploding(0.004))
    a = s.step(5, 0.02, 10.0, 0.0)
    assert s.step(5, 0.02, 20.0, 0.0) == a
    stale = json.loads(s.step(4, 0.016, 20.0, 0.0))
    assert stale["flags"] == ["stale"] and stale["dz"] == json.loads(a)["dz"]
    # a non-advancing t with a new seq: the policy flags it stale
    assert json.loads(s.step(6, 0.02, 20.0, 0.0))["flags"] == ["stale"]
    summary = s.summary()
    assert summary["repeats"] == 1 and summary["flags"]["stale"] == 2


def test_wrench_steps_use_the_calibration_profile():
    s = _session(Exploding(0.004))
    out = json.loads(
        s.handle(
            '{"seq": 1, "t": 0.004, "wrench": [0, 0, -10, 0, 0, 0], '
            '"orientation": [[1,0,0],[0,1,0],[0,0,1]]}'
        )
    )
    assert math.isfinite(out["dz"])
    with pytest.raises(StepError):
        s.handle('{"seq": 2, "t": 0.008, "wrench": [0, 0, -10, 0, 0, 0], "orientation": [0, 0, 0]}')


def test_latency_percentiles():
    s = _session()
    for i in range(1, 501):
        s.step(i, i * 0.004, 10.0, 0.0)
    lat = s.summary()["latency_us"]
    assert lat["samples"] == 500 and 0 < lat["p50"] <= lat["p99"] <= lat["max"]


def test_blob_store_is_atomic_and_content_addressed(tmp_path):
    store = BlobStore(tmp_path / "blobs")
    sha = store.put_bytes(b"hello")
    assert store.put_bytes(b"hello") == sha and store.read(sha) == b"hello"
    assert store.verify(sha) and store.names() == [sha]
    src = tmp_path / "big"
    src.write_bytes(b"a" * 5000)
    with pytest.raises(TooLarge):
        store.put_file(src, max_bytes=1000)
    assert store.names() == [sha] and list(store.root.glob(".tmp-*")) == []
    fd, tmp = store.new_temp()  # a crash mid-write leaves only a temp name
    import os

    os.write(fd, b"half")
    os.close(fd)
    assert store.names() == [sha]
    assert store.clean_temp() == 1 and not tmp.exists()
    with pytest.raises(ValueError):
        store.path("../../etc/passwd")
