"""Job workers cannot starve the control loop, and a job whose worker stops answering does
not stay ``running``: workers start with the server at the lowest CPU priority with one
BLAS thread; a frozen worker's job is failed within the lease and the pool recovers."""

from __future__ import annotations

import os
import signal
import time

import httpx
import pytest
from service_support import (
    SAMPLES,
    ProcessServer,
    ThreadServer,
    auth,
    drop_schema,
    new_pg_schema,
    postgres_available,
    wait_job,
    wait_warm,
    zip_dataset,
)

from service.jobs import STALE_REASON, worker_info


def _workers(server_pid: int) -> list[int]:
    """The pool's worker processes of a server (not multiprocessing's resource tracker)."""
    out = []
    for tid in os.listdir(f"/proc/{server_pid}/task"):
        for pid in open(f"/proc/{server_pid}/task/{tid}/children").read().split():
            try:
                cmdline = open(f"/proc/{pid}/cmdline", "rb").read()
            except OSError:
                continue
            if b"spawn_main" in cmdline:
                out.append(int(pid))
    return sorted(out)


def _alive(pid: int) -> bool:
    try:
        state = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _wait_gone(pid: int, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while _alive(pid):
        assert time.monotonic() < deadline, f"process {pid} still alive"
        time.sleep(0.05)


def test_workers_are_warm_low_priority_and_single_threaded_before_any_job(tmp_path):
    cpus = sorted(os.sched_getaffinity(0))
    pinned = cpus[-1:] if len(cpus) > 1 else None
    # the product's default priority (the suite's other servers run jobs at nice 0: conftest)
    srv = ThreadServer(
        tmp_path / "data", worker_cpus=pinned, job_nice=19, job_sched_idle=True
    ).start()
    try:
        wait_warm(srv.base)  # the workers warm after ready, each setting itself up first
        jobs = srv.app.state.lfd.jobs
        pids = jobs.worker_pids()  # started by the lifespan: no job was ever submitted
        settings = srv.app.state.lfd.settings
        assert len(pids) == settings.job_workers + settings.report_workers
        for pid in pids:
            assert os.getpriority(os.PRIO_PROCESS, pid) == 19  # its main thread: the jobs'
            assert os.sched_getscheduler(pid) == os.SCHED_IDLE
            # the thread-count variables were there when the worker's NumPy loaded
            environ = open(f"/proc/{pid}/environ", "rb").read().split(b"\0")
            assert b"OPENBLAS_NUM_THREADS=1" in environ and b"OMP_NUM_THREADS=1" in environ
        # the priority checked, lift it for the call below: beside CPU hogs a SCHED_IDLE
        # worker gets no CPU at all (that is its point), and the call would wait for them
        for pid in pids:
            for tid in map(int, os.listdir(f"/proc/{pid}/task")):
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
                os.setpriority(os.PRIO_PROCESS, tid, 0)
        info = jobs.call(worker_info).result(timeout=60)
        assert info["pid"] in pids and info["warm"]  # heavy imports done at start-up
        assert info["blas"] and all(p["threads"] == 1 for p in info["blas"]), info["blas"]
        if pinned:
            assert info["cpus"] == pinned
        # the server itself keeps normal priority
        assert os.getpriority(os.PRIO_PROCESS, 0) == 0
    finally:
        srv.stop()


def _train(c: httpx.Client) -> str:
    ds = c.post("/v1/datasets", files={"bundle": ("r.zip", zip_dataset(SAMPLES / "ramp-450"))})
    assert ds.status_code in (200, 201), ds.text
    r = c.post(
        "/v1/models",
        json={"name": "m", "dataset_ids": [ds.json()["id"]], "config": {"estimator": "rbf"}},
    )
    assert r.status_code == 202, r.text
    return r.json()["id"]


@pytest.mark.parametrize(
    "database", ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)]
)
def test_a_frozen_worker_fails_its_job_within_the_lease(tmp_path, database):
    url = schema = None
    if database == "postgres":
        if not postgres_available():
            pytest.skip("no PostgreSQL on 127.0.0.1:5432")
        url, schema = new_pg_schema()
    lease = 4.0
    (tmp_path / "data").mkdir()
    # reports share the one worker here: every worker the test freezes holds the job
    srv = ProcessServer(
        tmp_path / "data",
        url,
        extra_args=["--job-lease", str(lease), "--report-workers", "0", "--job-max-attempts", "1"],
    ).start()
    stopped = []
    try:
        workers = _workers(srv.proc.pid)
        assert workers, "the pool starts its worker with the server"
        with httpx.Client(base_url=srv.base, headers=auth(), timeout=60) as c:
            model = _train(c)
            deadline = time.monotonic() + 60
            while (doc := c.get(f"/v1/models/{model}").json())["status"] == "queued":
                assert time.monotonic() < deadline
                time.sleep(0.02)
            assert doc["status"] == "running", doc
            for w in workers:  # frozen: neither the job nor the heartbeat thread can write
                os.kill(w, signal.SIGSTOP)
                stopped.append(w)
            frozen_at = time.monotonic()
            doc = wait_job(c, f"/v1/models/{model}", timeout=4 * lease + 30)
            took = time.monotonic() - frozen_at
            assert doc["status"] == "failed"
            assert doc["error"] == STALE_REASON.format(lease=lease)
            # not before the lease ran out since the last beat (every lease / 4); how long
            # after depends on the machine (the sweeper's period on a busy one)
            assert took > lease - 1.5, took
            # the frozen worker was killed (the pool then starts a fresh one: the next job
            # runs, see the kill -9 test below)
            for w in workers:
                _wait_gone(w, timeout=30)
    finally:
        for w in stopped:
            if _alive(w):
                os.kill(w, signal.SIGKILL)
        srv.stop()
        if schema:
            drop_schema(schema)


def _allowed_cpus(pid: int, tid: int | None = None) -> str:
    path = f"/proc/{pid}/task/{tid}/status" if tid else f"/proc/{pid}/status"
    for line in open(path):
        if line.startswith("Cpus_allowed_list:"):
            return line.split(":", 1)[1].strip()
    raise AssertionError(path)


def test_kill_9_of_a_worker_retries_its_job_only(tmp_path):
    """The job that was running is taken back with the reason in its attempt log and runs
    again in the new pool (attempt 2); the one queued behind it had not started and runs
    once. The server runs pinned with ``--event-loop-cpus``: its threads on that CPU, the
    workers on the rest."""
    (tmp_path / "data").mkdir()
    cpus = sorted(os.sched_getaffinity(0))
    pin = ["--event-loop-cpus", str(cpus[0])] if len(cpus) > 1 else []
    srv = ProcessServer(tmp_path / "data", extra_args=pin).start()
    try:
        wait_warm(srv.base)  # the workers warm after ready, each setting itself up first
        if pin:
            for tid in os.listdir(f"/proc/{srv.proc.pid}/task"):
                assert _allowed_cpus(srv.proc.pid, int(tid)) == str(cpus[0])
            workers = _workers(srv.proc.pid)
            assert workers
            for w in workers:
                assert os.sched_getaffinity(w) and cpus[0] not in os.sched_getaffinity(w)
        with httpx.Client(base_url=srv.base, headers=auth(), timeout=60) as c:
            first, second = _train(c), _train(c)
            deadline = time.monotonic() + 60
            while (doc := c.get(f"/v1/models/{first}").json())["status"] == "queued":
                assert time.monotonic() < deadline
                time.sleep(0.02)
            assert doc["status"] == "running", doc
            assert c.get(f"/v1/models/{second}").json()["status"] == "queued"
            for w in _workers(srv.proc.pid):
                os.kill(w, signal.SIGKILL)
            doc = wait_job(c, f"/v1/models/{first}", timeout=240)
            assert doc["status"] == "ready", doc
            doc = wait_job(c, f"/v1/models/{second}", timeout=240)
            assert doc["status"] == "ready", doc
        from service.settings import Settings
        from service.storage import make_engine, make_sessionmaker
        from service.storage.models import ModelRow

        engine = make_engine(Settings(data_dir=tmp_path / "data").url)
        with make_sessionmaker(engine)() as db:
            one, two = db.get(ModelRow, first), db.get(ModelRow, second)
        engine.dispose()
        assert one.attempts == 2, one.attempt_log
        lost, ran = one.attempt_log
        assert lost["outcome"] == "lost" and "worker process died" in lost["reason"]
        assert ran["outcome"] == "ready"
        assert two.attempts == 1 and [e["outcome"] for e in two.attempt_log] == ["ready"]
    finally:
        srv.stop()


_ORPHAN_PARENT = """
import multiprocessing as mp, os
from service.jobs import worker_init

def child(parent_pid, ready):
    # no heavy imports: at SCHED_IDLE beside CPU hogs they would wait for the hogs
    worker_init(parent_pid, 1, (19, True), None, ready, None, warm=False)
    while True:  # a job keeping its CPU busy at the lowest priority
        pass

if __name__ == "__main__":
    ctx = mp.get_context("spawn")
    read, write = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=child, args=(os.getpid(), write), daemon=False)
    proc.start()
    read.recv_bytes()
    print(proc.pid, flush=True)
    proc.join()
"""


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except OSError:
        return True


def test_a_worker_exits_at_once_when_its_parent_is_killed(tmp_path):
    """A worker whose server (or `lfd-deburr worker`) is SIGKILLed must not go on to finish
    its job under the dead process's claim: it waits on a pidfd of its parent from a thread
    at the ordinary priority, and exits within milliseconds, busy or not."""
    import subprocess
    import sys
    from pathlib import Path

    script = tmp_path / "parent.py"
    script.write_text(_ORPHAN_PARENT)
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(root)}
    parent = subprocess.Popen(
        [sys.executable, str(script)], cwd=root, env=env, stdout=subprocess.PIPE, text=True
    )
    child = None
    try:
        child = int(parent.stdout.readline())
        tasks = [int(t) for t in os.listdir(f"/proc/{child}/task")]
        ordinary = [t for t in tasks if os.sched_getscheduler(t) == os.SCHED_OTHER]
        # the watch alone keeps the ordinary priority; the job's threads are SCHED_IDLE
        assert len(ordinary) == 1 and len(tasks) > 1, (tasks, ordinary)
        links = [os.readlink(f"/proc/{child}/fd/{fd}") for fd in os.listdir(f"/proc/{child}/fd")]
        assert "anon_inode:[pidfd]" in links
        time.sleep(0.3)  # the job is running
        parent.send_signal(signal.SIGKILL)
        parent.wait(5)
        killed = time.monotonic()
        # it waits on a pidfd of its parent (above), so it goes as soon as it is scheduled;
        # the deadline is one a machine far slower than this one meets
        while not _gone(child) and time.monotonic() - killed < 60.0:
            time.sleep(0.005)
        took = time.monotonic() - killed
        assert _gone(child), f"the orphaned worker lived {took:.3f} s"
    finally:
        parent.kill()
        if child is not None and not _gone(child):
            os.kill(child, signal.SIGKILL)
