"""Two API instances and two workers on one PostgreSQL database (a database of its own,
dropped afterwards), all real processes over loopback: jobs submitted to both instances
run exactly once, a worker killed with SIGKILL mid-job has its job retried on the other,
restarting an API instance leaves the jobs running elsewhere alone, a cancel reaches a
running job, and a session step that reaches the wrong instance is a 421 naming the right
one (docs/deploy.md)."""

from __future__ import annotations

import os
import secrets
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest
from service_support import (
    ADMIN_KEY,
    ROOT,
    SAMPLES,
    ProcessServer,
    auth,
    postgres_available,
    zip_dataset,
)

pytestmark = pytest.mark.postgres

#: A worker beats every HEARTBEAT s; a job whose beat is LEASE s old is taken back. On a
#: loaded machine (two CPU hogs beside the suite) a job process and the database can each
#: be kept off a CPU for seconds, so the lease is 20 beats: long enough that a live worker
#: never loses its job (a job run twice, `attempts == 2`, was such a case with 8 beats of
#: 0.5 s), short enough for the kill tests, which wait for it with a deadline of minutes.
LEASE = 20.0
HEARTBEAT = 1.0
#: a training job of about a second, and one of several seconds (400 τ values per dataset)
QUICK = {"estimator": "rbf", "cv_folds": 2, "tau_count": 2, "angular": False}
SLOW = {"estimator": "rbf", "cv_folds": 2, "tau_count": 400, "angular": False}
DEFLECTION = ("ramp-450", "ramped-450", "sinusoidal-400", "straight-450", "trapezoidal-450")
ENV = {
    "LFD_JOB_BACKEND": "procrastinate",
    "LFD_JOB_LEASE_S": str(LEASE),
    "LFD_JOB_HEARTBEAT_S": str(HEARTBEAT),
    # a shared 2-core machine: SCHED_IDLE workers could wait minutes for a CPU
    "LFD_JOB_SCHED_IDLE": "0",
    # a report of a few scans still draws its maps in several tasks
    "LFD_REPORT_PLOT_CHUNK": "2",
}


def _pg(sql: str) -> None:
    import psycopg

    with psycopg.connect(
        "host=127.0.0.1 port=5432 user=postgres dbname=test", autocommit=True
    ) as c:
        c.execute(sql)


class Worker:
    """``lfd-deburr worker`` in a subprocess."""

    def __init__(self, name: str, data_dir: Path, url: str, log_dir: Path):
        self.name, self.data_dir, self.url = name, data_dir, url
        self.log_path = log_dir / f"worker-{name}.log"
        self.proc = None

    def start(self, db) -> Worker:
        env = dict(os.environ, **ENV)
        env.pop("LFD_DATABASE_URL", None)
        self.log = open(self.log_path, "ab")
        started = time.time()
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-c",
                "from lfd_app.cli import main; main()",
                "worker",
                "--queues",
                "train,report",
                "--concurrency",
                "1",
                "--database-url",
                self.url,
                "--data-dir",
                str(self.data_dir),
                "--name",
                self.name,
            ],
            env=env,
            cwd=ROOT,
            stdout=self.log,
            stderr=subprocess.STDOUT,
        )
        self.run_id = _wait_registered(db, self.name, started, self.proc)
        return self

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=30)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.kill()
        self.log.close()

    def claims(self) -> list[str]:
        """Job ids this worker's log says it claimed (every run of it)."""
        out = []
        for line in self.log_path.read_text(errors="replace").splitlines():
            if " claimed " in line:
                out.append(line.split(" claimed ", 1)[1].split()[1])
        return out


def _wait_registered(db, name: str, after: float, proc, timeout: float = 180.0) -> str:
    """The run id of worker ``name`` once it registered (its job processes are warm)."""
    import datetime as dt

    from sqlalchemy import select

    from service.storage.models import InstanceRow

    since = dt.datetime.fromtimestamp(after - 1, dt.UTC)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, f"worker {name} exited with {proc.returncode}"
        with db() as s:
            run = s.scalar(
                select(InstanceRow.id).where(
                    InstanceRow.instance_id == name, InstanceRow.started >= since
                )
            )
        if run:
            return run
        time.sleep(0.2)
    raise TimeoutError(f"worker {name} did not register in {timeout} s")


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    if not postgres_available():
        pytest.skip("no PostgreSQL on 127.0.0.1:5432")
    from service.storage import make_engine, make_sessionmaker, migrate

    name = "lfd_cluster_" + secrets.token_hex(5)
    _pg(f"CREATE DATABASE {name}")
    url = f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}"
    root = tmp_path_factory.mktemp("cluster")
    data = root / "data"  # one blob store for all: a shared filesystem
    data.mkdir()
    engine = make_engine(url)
    migrate(engine)
    db = make_sessionmaker(engine)
    procs = []
    try:
        apis = []
        for _ in range(2):
            srv = ProcessServer(data, url, env=ENV)
            srv.extra_args = ["--advertised-url", srv.base]
            apis.append(srv)
        workers = [Worker(n, data, url, root) for n in ("w1", "w2")]
        # all four start at once (each waits for its own readiness)
        with ThreadPoolExecutor(4) as pool:
            started = [pool.submit(srv.start) for srv in apis]
            started += [pool.submit(w.start, db) for w in workers]
        procs += [*apis, *workers]
        for f in started:
            f.result()
        yield {"apis": apis, "workers": workers, "db": db, "url": url}
    finally:
        for p in procs:
            p.stop()
        engine.dispose()
        _pg(f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")


def _client(srv) -> httpx.Client:
    return httpx.Client(base_url=srv.base, headers=auth(ADMIN_KEY), timeout=60)


@pytest.fixture(scope="module")
def datasets(cluster):
    with _client(cluster["apis"][0]) as c:
        out = {}
        for name in DEFLECTION:
            r = c.post(
                "/v1/datasets", files={"bundle": (f"{name}.zip", zip_dataset(SAMPLES / name))}
            )
            assert r.status_code in (200, 201), r.text
            out[name] = r.json()["id"]
    return out


def _wait(c: httpx.Client, path: str, statuses, timeout: float = 600.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        doc = c.get(path).json()
        if doc["status"] in statuses:
            return doc
        time.sleep(0.1)
    raise TimeoutError(f"{path} still {doc['status']} after {timeout} s")


def _row(cluster, table, job_id: str):
    with cluster["db"]() as s:
        return s.get(table, job_id, populate_existing=True)


def _train(c, datasets, config, names=("ramp-450",)) -> str:
    r = c.post(
        "/v1/models",
        json={"name": "m", "dataset_ids": [datasets[n] for n in names], "config": config},
    )
    assert r.status_code == 202, r.text
    return r.json()["id"]


def _running(cluster, c, model_id: str, timeout: float = 300.0):
    from service.storage.models import ModelRow

    _wait(c, f"/v1/models/{model_id}", ("running",), timeout)
    return _row(cluster, ModelRow, model_id)


def test_jobs_submitted_to_both_instances_run_exactly_once(cluster, datasets):
    from sqlalchemy import select

    from service.storage.models import ModelRow, ReportRow, ReportScanRow

    a, b = cluster["apis"]
    report = {
        "scans": [
            {"dataset_id": datasets["straight-450"], "label": "SGP"},
            {"dataset_id": datasets["ramp-450"], "label": "ramp"},
        ]
    }
    submitted = []
    with _client(a) as ca, _client(b) as cb:
        for i in range(10):
            c = (ca, cb)[i % 2]
            submitted.append(("models", _train(c, datasets, QUICK)))
            r = c.post("/v1/reports", json=report)
            assert r.status_code == 202, r.text
            submitted.append(("reports", r.json()["id"]))
        for i, (what, job_id) in enumerate(submitted):
            doc = _wait((ca, cb)[i % 2], f"/v1/{what}/{job_id}", ("ready", "failed", "cancelled"))
            assert doc["status"] == "ready", doc
        # the outputs: each model's artifact, each report's files
        for what, job_id in submitted:
            if what == "models":
                assert cb.get(f"/v1/models/{job_id}/artifact").status_code == 200
            else:
                assert ca.get(f"/v1/reports/{job_id}.json").status_code == 200
                assert len(cb.get(f"/v1/reports/{job_id}").json()["result"]["scans"]) == 2
    runs = {w.run_id for w in cluster["workers"]}
    owners = set()
    with cluster["db"]() as s:
        for what, job_id in submitted:
            row = s.get(ModelRow if what == "models" else ReportRow, job_id)
            # claimed once, by a worker, one attempt logged and it ended ready
            assert row.attempts == 1, (job_id, row.attempt_log)
            assert [e["outcome"] for e in row.attempt_log] == ["ready"], row.attempt_log
            assert row.attempt_log[0]["owner"] in runs
            owners.add(row.owner)
            if what == "reports":
                parts = s.scalars(select(ReportScanRow).where(ReportScanRow.report_id == job_id))
                parts = list(parts)
                # two scans analysed; their maps drawn in one chunk (of 2), the overlays
                # in another
                assert sorted((x.phase, x.idx) for x in parts) == [
                    ("analyse", 0),
                    ("analyse", 1),
                    ("plot", 0),
                    ("plot", 1),
                ]
                assert all(x.attempts == 1 and x.status == "ready" for x in parts)
                owners.update(x.owner for x in parts)
    assert owners <= runs and len(owners) == 2, owners  # both workers took jobs
    # each worker's own log: every job claimed once in all (a duplicate claim would show)
    claims = [j for w in cluster["workers"] for j in w.claims()]
    for _, job_id in submitted:
        assert claims.count(job_id) == 1, job_id


def test_a_fanned_out_report_is_the_report_one_process_builds(cluster, datasets, tmp_path):
    """5 scans, analysed in 5 tasks, their maps drawn in 3 (chunks of 2) on the common
    colour scale and the overlay figures in a fourth, across both workers: the same files, JSON, CSV and HTML (maps included) as
    :func:`build_report` in one process on the same scans, but for the time stamp; with
    analysis settings, tolerances and a baseline, the long CSV too."""
    import json

    from sqlalchemy import select

    from lfd_deburr.reports import build_report
    from service.jobs import report_config
    from service.storage.models import DatasetRow, ReportRow, ReportScanRow

    a, b = cluster["apis"]
    names = DEFLECTION
    body = {
        "scans": [{"dataset_id": datasets[n], "label": f"L{i}"} for i, n in enumerate(names)],
        "title": "fan-out",
        "baseline": "L3",
        "tolerances": {"mean": 0.05, "flatness": 0.05},
        "analysis": {
            "outliers": {"neighbours": 8, "std_ratio": 3.0},
            "flatness": {"method": "filtered", "cutoff": 2.0},
        },
    }
    with _client(a) as ca, _client(b) as cb:
        r = ca.post("/v1/reports", json=body)
        assert r.status_code == 202, r.text
        rid = r.json()["id"]
        doc = _wait(cb, f"/v1/reports/{rid}", ("ready", "failed", "cancelled"))
        assert doc["status"] == "ready" and doc["progress"] == 1.0, doc
        got = {ext: cb.get(f"/v1/reports/{rid}.{ext}") for ext in ("json", "csv", "html")}
        got["long"] = ca.get(f"/v1/reports/{rid}.csv", params={"layout": "long"})
    assert all(v.status_code == 200 for v in got.values())
    with cluster["db"]() as s:
        request = s.get(ReportRow, rid).request
        parts = list(s.scalars(select(ReportScanRow).where(ReportScanRow.report_id == rid)))
        rows = {n: s.get(DatasetRow, datasets[n]) for n in names}
    plots = sorted(x.idx for x in parts if x.phase == "plot")
    assert plots == [0, 1, 2, 3] and all(x.status == "ready" and x.attempts == 1 for x in parts)
    scans = [
        (f"L{i}", SAMPLES / n / "scan.ply", f"dataset '{rows[n].name}' ({rows[n].id})")
        for i, n in enumerate(names)
    ]
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):  # as in a job process (job_blas_threads): same sums
        local = build_report(
            scans,
            tmp_path / "one",
            report_config(request),
            title="fan-out",
            baseline="L3",
            dataset_ids=[datasets[n] for n in names],
        )
    assert sorted(p.name for p in local.out_dir.iterdir()) == [
        "report-long.csv",
        "report.csv",
        "report.html",
        "report.json",
    ]
    mine = json.loads((local.out_dir / "report.json").read_text())
    theirs = got["json"].json()
    created = theirs.pop("created")
    mine.pop("created")
    assert theirs == mine
    assert got["csv"].text == (local.out_dir / "report.csv").read_text()
    assert got["long"].text == (local.out_dir / "report-long.csv").read_text()
    assert theirs["settings"]["outlier_neighbours"] == 8
    assert theirs["settings"]["flatness_cutoff"] == 2.0 and theirs["baseline"] == "L3"
    html = (local.out_dir / "report.html").read_text().replace(local.document["created"], created)
    assert html.count("data:image/png;base64,") == 5 + 2  # a map per scan, two overlays
    assert got["html"].text == html


def test_a_worker_killed_mid_plot_task_has_the_chunk_redrawn_on_the_other(cluster, datasets):
    """kill -9 of the worker drawing a chunk of a report's maps: the chunk's lease runs out,
    it is drawn again on the other worker, and the report is written once."""
    import datetime as dt

    from sqlalchemy import select

    from service.jobs import STALE_REASON
    from service.storage.models import ReportRow, ReportScanRow, utcnow

    a, _ = cluster["apis"]
    workers = cluster["workers"]
    body = {
        "scans": [{"dataset_id": datasets[DEFLECTION[i % 5]], "label": f"K{i}"} for i in range(32)]
    }
    with _client(a) as ca:
        r = ca.post("/v1/reports", json=body)
        assert r.status_code == 202, r.text
        rid = r.json()["id"]
        deadline = time.monotonic() + 600
        victim_row = None
        while victim_row is None:  # a plot chunk that began drawing just now
            assert time.monotonic() < deadline, "no plot task was seen starting"
            with cluster["db"]() as s:
                victim_row = s.scalars(
                    select(ReportScanRow).where(
                        ReportScanRow.report_id == rid,
                        ReportScanRow.phase == "plot",
                        ReportScanRow.status == "running",
                        ReportScanRow.started > utcnow() - dt.timedelta(seconds=0.3),
                    )
                ).first()
            time.sleep(0.01)
        victim = next(w for w in workers if w.run_id == victim_row.owner)
        other = next(w for w in workers if w is not victim)
        victim_run, other_run = victim.run_id, other.run_id  # a restart takes a new run id
        victim.kill()
        try:
            doc = _wait(ca, f"/v1/reports/{rid}", ("ready", "failed", "cancelled"))
        finally:  # both workers again for the next tests, whatever happened here
            victim.start(cluster["db"])
        assert doc["status"] == "ready", doc
        assert ca.get(f"/v1/reports/{rid}.html").status_code == 200
    with cluster["db"]() as s:
        report = s.get(ReportRow, rid)
        part = s.get(ReportScanRow, victim_row.id)
        parts = list(s.scalars(select(ReportScanRow).where(ReportScanRow.report_id == rid)))
    assert report.attempts == 1 and [e["outcome"] for e in report.attempt_log] == ["ready"]
    assert len([x for x in parts if x.phase == "plot"]) == 16 + 1
    assert all(x.status == "ready" for x in parts)
    # a chunk draws for ~1 s, the kill came within 0.3 s of its start, and the killed
    # worker's job process follows it at once (service.jobs._watch_parent): no chunk may
    # end under the dead worker's claim
    assert len(part.attempt_log) == 2, (part.attempt_log, part.attempts, part.owner, part.status)
    first, second = part.attempt_log
    assert first["owner"] == victim_run and first["outcome"] == "lost"
    assert first["reason"] == STALE_REASON.format(lease=LEASE)
    assert second["owner"] == other_run and second["outcome"] == "ready"


def test_a_worker_killed_mid_job_has_its_job_retried_on_the_other(cluster, datasets):
    from service.jobs import STALE_REASON
    from service.storage.models import ModelRow

    a, b = cluster["apis"]
    w1, w2 = cluster["workers"]
    with _client(a) as ca:
        model = _train(ca, datasets, SLOW)
        row = _running(cluster, ca, model)
        victim = w1 if row.owner == w1.run_id else w2
        other = w2 if victim is w1 else w1
        assert row.owner == victim.run_id
        time.sleep(0.5)
        victim.kill()  # SIGKILL: no goodbye, its job process follows it
        doc = _wait(ca, f"/v1/models/{model}", ("ready", "failed"))
    assert doc["status"] == "ready", doc
    row = _row(cluster, ModelRow, model)
    assert row.attempts == 2
    first, second = row.attempt_log
    assert first["owner"] == victim.run_id and first["outcome"] == "lost"
    assert first["reason"] == STALE_REASON.format(lease=LEASE)
    assert second["owner"] == other.run_id and second["outcome"] == "ready"
    # (the other worker alone runs the next tests' jobs)


def test_restarting_an_api_instance_leaves_jobs_running_elsewhere_alone(cluster, datasets):
    from service.storage.models import ModelRow, utcnow

    a, b = cluster["apis"]
    with _client(b) as cb:
        model = _train(cb, datasets, SLOW, DEFLECTION[:3])
        before = _running(cluster, cb, model)
        a.kill()  # the old bug: a starting instance failed every running job
        a.start()  # returns once it answers /v1/health: its start-up recovery is done
        up = utcnow()
        doc = _wait(cb, f"/v1/models/{model}", ("ready", "failed"))
    assert doc["status"] == "ready", doc
    row = _row(cluster, ModelRow, model)
    # the job was still running when the restarted instance was up (else this proves
    # nothing): read from the row, not from a poll that races the job's end
    assert row.finished > up, (row.finished, up)
    assert row.attempts == 1 and row.owner == before.owner
    assert [e["outcome"] for e in row.attempt_log] == ["ready"]


def test_a_cancel_through_either_instance_reaches_the_running_job(cluster, datasets):
    a, b = cluster["apis"]
    with _client(a) as ca, _client(b) as cb:
        model = _train(ca, datasets, SLOW)
        row = _running(cluster, ca, model)
        pid = row.worker_pid
        t0 = time.monotonic()
        r = cb.post(f"/v1/models/{model}/cancel")
        assert r.status_code == 200 and r.json()["status"] == "cancelled", r.text
        while os.path.exists(f"/proc/{pid}") and _zombie(pid) is False:
            assert time.monotonic() - t0 < 120, "the job's process did not stop"
            time.sleep(0.05)
        time.sleep(1.0)
        doc = ca.get(f"/v1/models/{model}").json()
        assert (
            doc["status"] == "cancelled"
            and ca.get(f"/v1/models/{model}/artifact").status_code == 409
        )
        # the worker goes on: the next job runs
        nxt = _train(cb, datasets, QUICK)
        assert _wait(cb, f"/v1/models/{nxt}", ("ready", "failed"))["status"] == "ready"


def _zombie(pid: int) -> bool:
    try:
        return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


def test_a_session_step_on_the_wrong_instance_is_421_with_the_right_url(cluster):
    a, b = cluster["apis"]
    with _client(a) as ca, _client(b) as cb:
        r = ca.post("/v1/sessions", json={"policy": "none", "dt": 0.004})
        assert r.status_code == 201, r.text
        doc = r.json()
        sid = doc["id"]
        assert doc["step_url"] == f"{a.base}/v1/sessions/{sid}/step"
        assert doc["stream_url"] == f"ws://127.0.0.1:{a.port}/v1/sessions/{sid}/stream"
        step = {"seq": 1, "t": 0.0, "fn": 5.0, "ft": 1.0}
        wrong = cb.post(f"/v1/sessions/{sid}/step", json=step)
        assert wrong.status_code == 421, wrong.text
        assert wrong.headers["location"] == doc["step_url"]
        assert wrong.json()["location"] == doc["step_url"]
        right = ca.post(doc["step_url"], json=step)
        assert right.status_code == 200, right.text
        # the wrong instance made no state of its own: the session has one cycle
        assert ca.get(f"/v1/sessions/{sid}").json()["cycles"] == 1
        # a session that does not exist anywhere is still a 404
        assert cb.post("/v1/sessions/nope/step", json=step).status_code == 404
        assert cb.get("/v1/ready").status_code == 200
        metrics = cb.get("/metrics").text
        assert "lfd_job_queue_depth" in metrics and "lfd_step_latency_seconds" in metrics
