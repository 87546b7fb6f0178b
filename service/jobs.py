"""Training and report jobs, run off the request path in a pool of worker *processes*.

Processes, not threads: fitting (scikit-learn, NumPy) and scan analysis (Open3D) hold the
GIL for long stretches, and the event loop that answers 1 kHz correction sessions must not
wait for them. Workers are started with ``spawn`` (Open3D/BLAS threads do not survive a
fork) and kept for the server's life.

Job state lives in the database (``models`` and ``reports`` rows: status queued / running /
ready / failed, stage, progress 0–1, error), written by the worker itself, so it survives
polling, the worker and the server. Every transition is one conditional ``UPDATE`` (the
claim: ``... WHERE id = :id AND status = 'queued'``, counting the attempt and recording the
owner ``<instance id>/<run>``; every later write: ``... AND owner = :me AND attempts = :n``),
so a job runs once however often it is handed out. At start-up the jobs *this* instance's
previous run left ``running`` are taken back (run again while ``job_max_attempts`` allows,
else failed with a reason), and ``queued`` jobs are submitted again; jobs another instance
owns are left alone. The same interface runs jobs on the task engine (procrastinate) when
the service runs on PostgreSQL: :mod:`service.taskqueue`.

Workers must not starve the control loop: each runs at the lowest CPU priority (nice 19 and
``SCHED_IDLE`` where the kernel allows), with ``job_blas_threads`` BLAS/OpenMP threads
(default 1), optionally pinned to ``worker_cpus``; the pool is started and its heavy imports
done during the server's start-up. A running job's worker writes a heartbeat every
``job_heartbeat_s``; :meth:`JobPool.sweep` takes back a job whose heartbeat is older than
``job_lease_s`` (the worker was killed, frozen, or lost the database; it is queued again or,
out of attempts, failed) and kills that worker.

Training and reports have their own pools (``job_workers`` and ``report_workers``
processes), so a report starts while a long fit runs.

Cancelling (:meth:`JobPool.cancel`) is one conditional ``UPDATE ... WHERE status IN
('queued', 'running')`` to ``cancelled``; every later write of the job is conditional on
``status = 'running'``, so a job finishing at that moment ends either ``ready`` or
``cancelled``, never both. A running job is then stopped by killing its worker process:
fitting code does not have to cooperate (an MLP fit does not call back for minutes, and a
C extension ignores a Python exception raised at it), and a killed process leaves no
thread behind holding memory or the GIL. The pool the worker belonged to is replaced and
the jobs queued in it submitted again. Should the kill not reach the worker (it belongs to
another server process), the worker's own watcher sees the status every
``job_cancel_poll_s`` and exits. Either way the job's scratch directory is removed, and an
artifact written by a job that lost the race to a cancel is removed unless another row
uses it.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import gc
import json
import logging
import multiprocessing
import os
import secrets
import select as io_select
import shutil
import signal
import tempfile
import threading
import time
import traceback
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

from sqlalchemy import and_, or_, select, text, update
from sqlalchemy.exc import OperationalError

from service.settings import Settings

__all__ = [
    "JobPool",
    "run_training",
    "run_report",
    "RESTART_REASON",
    "STALE_REASON",
    "CANCEL_REASON",
    "pin_threads",
    "worker_info",
    # the job store and runner both backends share (service.taskqueue runs them from
    # PostgreSQL's queue)
    "job_db",
    "update_job",
    "claim_job",
    "run_job",
    "announce_ready",
    "log_outcome",
    "error_text",
    "open_dataset",
    "Heartbeat",
    "spawn_env",
    "worker_init",
    "pool_workers",
]

log = logging.getLogger("service")

RESTART_REASON = "the server stopped while this job was running; submit it again"
#: why :meth:`JobPool.sweep` failed a job (formatted with the lease, s)
STALE_REASON = "the worker stopped answering (no heartbeat for {lease:g} s)"
CANCEL_REASON = "cancelled on request"
#: the stage of a fanned-out report while its scans are analysed (by tasks of their own)
FANOUT_STAGE = "analysing scans"
#: then while its scans' maps are drawn (by tasks of their own, on the common colour scale)
PLOT_STAGE = "plotting scans"
#: the stages in which a fanned-out report's liveness is its tasks', not its own heartbeat
WAITING_STAGES = (FANOUT_STAGE, PLOT_STAGE)
#: job kinds and their pools
KINDS = ("train", "report")

#: thread-count variables of the BLAS and OpenMP runtimes NumPy, SciPy, scikit-learn and
#: Open3D load; read once, when the library loads
BLAS_VARS = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "BLIS_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
)

_WORKER_ENGINES: dict[str, object] = {}


# -- in the worker process -----------------------------------------------------------------
def job_db(url: str):
    """The sessionmaker of the database at ``url``, one per process (a worker's engine)."""
    from service.storage.db import make_engine, make_sessionmaker

    if url not in _WORKER_ENGINES:
        _WORKER_ENGINES[url] = make_sessionmaker(make_engine(url))
    return _WORKER_ENGINES[url]


def update_job(
    url: str, table, row_id: str, only_if_running: bool = True, claim=None, then=None, **values
) -> bool:
    """Write job fields; skipped once the row is no longer running (e.g. cancelled, or a
    restarted server failed it: an orphaned worker's late result must not overwrite that).
    One conditional ``UPDATE``, so a concurrent cancel either lands first (nothing written
    here) or after (it finds the row no longer running). With ``claim`` ((owner, attempt)
    of the claim this process holds) only while that claim holds: after a lost worker's
    job was given to another worker, the first one's late writes change nothing. True if
    the row was written. ``then(db, row_id)``, if given, runs in the same transaction once
    the row was written (e.g. the event that announces it: service/events.py)."""
    stmt = update(table).where(table.id == row_id)
    if only_if_running:
        stmt = stmt.where(table.status == "running")
    if claim is not None:
        stmt = stmt.where(table.owner == claim[0], table.attempts == claim[1])
    with job_db(url)() as db:
        done = db.execute(stmt.values(**values))
        if done.rowcount and then is not None:
            then(db, row_id)
        db.commit()
        return bool(done.rowcount)


class _Progress:
    """Throttled progress writer: at most one database write per ``period`` (s)."""

    def __init__(self, url, table, row_id, period=0.25, claim=None):
        self.url, self.table, self.row_id, self.period = url, table, row_id, period
        self.claim = claim
        self.last = 0.0

    def __call__(self, stage: str, fraction: float) -> None:
        now = time.monotonic()
        if now - self.last < self.period and fraction < 1.0:
            return
        self.last = now
        try:
            fraction = min(1.0, max(0.0, float(fraction)))
        except (TypeError, ValueError):
            fraction = 0.0
        update_job(
            self.url,
            self.table,
            self.row_id,
            claim=self.claim,
            stage=str(stage)[:64],
            progress=fraction,
            heartbeat=_now(),
        )


def _now():
    from service.storage.models import utcnow

    return utcnow()


class Heartbeat:
    """A thread that writes the running job's ``heartbeat`` every ``period`` (s), so the
    server can tell a long fit from a dead or frozen worker, and reads its status every
    ``poll`` (s): once the job is no longer running (cancelled), it removes ``scratch`` and
    ends this worker process at once (the server replaces it)."""

    def __init__(self, url, table, row_id, period, poll=None, scratch=None, claim=None):
        self.url, self.table, self.row_id, self.period = url, table, row_id, period
        self.claim = claim
        self.poll = min(period, poll or period)
        self.scratch = scratch
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="lfd-heartbeat")

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(timeout=5)

    def _run(self) -> None:
        last_beat = time.monotonic()
        while not self._stop.wait(self.poll):
            try:
                with job_db(self.url)() as db:
                    if time.monotonic() - last_beat >= self.period:
                        last_beat = time.monotonic()
                        stmt = update(self.table).where(
                            self.table.id == self.row_id, self.table.status == "running"
                        )
                        if self.claim is not None:
                            stmt = stmt.where(
                                self.table.owner == self.claim[0],
                                self.table.attempts == self.claim[1],
                            )
                        done = db.execute(stmt.values(heartbeat=_now()))
                        db.commit()
                        running = bool(done.rowcount)
                    else:
                        row = db.execute(
                            select(self.table.status, self.table.owner, self.table.attempts).where(
                                self.table.id == self.row_id
                            )
                        ).first()
                        running = row is not None and row[0] == "running"
                        if running and self.claim is not None:
                            running = (row[1], row[2]) == tuple(self.claim)
            except Exception:  # a database hiccup: the next beat tries again
                log.debug("heartbeat of %s failed", self.row_id, exc_info=True)
                continue
            if not running and not self._stop.is_set():
                # cancelled (or failed by the sweeper): stop the job now, whatever it does
                if self.scratch is not None:
                    shutil.rmtree(self.scratch, ignore_errors=True)
                os._exit(0)


def error_text(exc: BaseException) -> str:
    from lfd_deburr.errors import InputError
    from service.storage.blobs import disk_full

    full = disk_full(exc)
    if full is not None:  # the server's condition, whatever the job was doing
        return f"the server's disk is full ({full.strerror}); submit the job again later"
    from service.problems import storage_full

    if storage_full(exc) is not None:  # the database's disk (SQLite in the data directory)
        return f"the server's disk is full ({storage_full(exc)}); submit the job again later"
    if isinstance(exc, InputError):
        return f"{exc.field}: {exc.message}"
    return f"{type(exc).__name__}: {exc}"


def open_dataset(blobs, row, work: Path):
    """Extract a stored dataset bundle into ``work`` and read it."""
    from lfd_deburr.datasets import read_dataset, safe_extract_zip

    dest = work / row.id
    safe_extract_zip(blobs.path(row.blob_sha256), dest)
    return read_dataset(dest)


def _train_skill(datasets, rows, ids, config, calibration, progress) -> dict:
    """The human-skill DMP of demonstration ``datasets`` (``lfd-deburr/skill@1`` artifact)."""
    from lfd_deburr.skills import train_skill

    refs = [{"id": i, "sha256": rows[i].sha256, "name": rows[i].name} for i in ids]
    return train_skill(
        datasets, config, dataset_refs=refs, progress=progress, calibration=calibration
    )


def claim_job(db, row_type, job_id: str, owner: str, stage: str):
    """Claim queued job ``job_id`` for ``owner``: one conditional ``UPDATE ... WHERE id =
    :id AND status = 'queued'`` that also counts the attempt, so of any number of workers
    handed the same job exactly one gets it; the attempt is logged in the same transaction.
    Returns the claimed row, or None (gone, cancelled, or claimed by another worker)."""
    from service.storage.models import utcnow

    started = utcnow()
    claimed = db.execute(
        update(row_type)
        .where(row_type.id == job_id, row_type.status == "queued")
        .values(
            status="running",
            started=started,
            stage=stage,
            heartbeat=started,
            worker_pid=os.getpid(),
            owner=owner,
            attempts=row_type.attempts + 1,
        )
    )
    if not claimed.rowcount:
        db.rollback()
        return None
    # still the claim's transaction (the row is locked): nobody sees the claim unlogged
    row = db.get(row_type, job_id, populate_existing=True)
    entry = {"attempt": row.attempts, "owner": owner, "pid": os.getpid(), "started": _iso(started)}
    db.execute(
        update(row_type)
        .where(row_type.id == job_id)
        .values(attempt_log=[*(row.attempt_log or []), entry])
    )
    db.commit()
    log.info(
        "claimed %s %s (attempt %d) as %s", row_type.__tablename__, job_id, row.attempts, owner
    )
    return db.get(row_type, job_id, populate_existing=True)


def _iso(t) -> str:
    return t.isoformat(timespec="milliseconds")


def log_outcome(attempt_log, attempt: int, outcome: str, reason: str | None = None) -> list:
    """``attempt_log`` with attempt ``attempt``'s record closed (``ended``, ``outcome``)."""
    out, found = [], False
    for entry in attempt_log or []:
        entry = dict(entry)
        if entry.get("attempt") == attempt and "outcome" not in entry:
            entry.update(ended=_iso(_now()), outcome=outcome)
            if reason:
                entry["reason"] = reason
            found = True
        out.append(entry)
    if not found:  # a record written before attempts were logged
        out.append({"attempt": attempt, "ended": _iso(_now()), "outcome": outcome})
        if reason:
            out[-1]["reason"] = reason
    return out


def announce_ready(settings: Settings, what: str):
    """The event of a job's ``ready`` row, recorded with that status (nothing without
    ``--mqtt``): a model's ``model/ready``, a report's ``pass/report`` per pass it covers."""
    from service import events

    if not events.enabled(settings):
        return None

    def then(db, row_id: str) -> None:
        from service.storage.models import ModelRow, ReportRow

        if what == "models":
            row = db.get(ModelRow, row_id)
            if row is not None:
                events.record(db, settings, events.model_ready(row))
            return
        report = db.get(ReportRow, row_id)
        if report is not None:
            for event in events.pass_reports(db, report):
                events.record(db, settings, event)

    return then


def run_job(
    settings: Settings, row_type, job_id: str, stage: str, load, work, owner: str | None = None
) -> str:
    """Claim a queued job row, run it, record ``ready`` (with ``work``'s fields) or why it
    failed; returns the final status (``skipped`` when the row is gone or not queued).

    ``load(db, row)`` reads what the job needs while the row is claimed (plain values);
    ``work(loaded, blobs, scratch, progress)`` does the job in a scratch directory (removed
    afterwards) and returns the row fields to store. ``owner`` (``<instance>/<run>``) is
    recorded with the attempt; every later write holds only while this claim does.
    """
    from service.storage.blobs import open_blob_store
    from service.storage.models import utcnow

    url = settings.url
    owner = owner or f"{settings.instance_id}/{os.getpid()}"
    what = row_type.__tablename__
    blobs = open_blob_store(settings)
    claim = None
    scratch = None
    try:
        with job_db(url)() as db:
            # the claim is conditional: a cancel of the queued job may land meanwhile
            row = claim_job(db, row_type, job_id, owner, stage)
            if row is None:
                return "skipped"
            claim = (owner, row.attempts)
            attempt_log = list(row.attempt_log or [])
            loaded = load(db, row)
        # claimed first: a scratch directory that cannot be made (a full disk) fails the job
        # with that reason instead of leaving it queued
        settings.scratch_dir.mkdir(parents=True, exist_ok=True)
        scratch = Path(tempfile.mkdtemp(prefix=f"{what}-{job_id}-", dir=settings.scratch_dir))
        _limit_threads(settings.job_blas_threads)  # libraries a job loaded late included
        with Heartbeat(
            url,
            row_type,
            job_id,
            settings.job_heartbeat_s,
            settings.job_cancel_poll_s,
            scratch,
            claim,
        ):
            fields = work(loaded, blobs, scratch, _Progress(url, row_type, job_id, claim=claim))
        if update_job(
            url,
            row_type,
            job_id,
            claim=claim,
            status="ready",
            progress=1.0,
            stage="done",
            finished=utcnow(),
            attempt_log=log_outcome(attempt_log, claim[1], "ready"),
            then=announce_ready(settings, what),
            **fields,
        ):
            return "ready"
        # cancelled (or failed) while finishing: leave no artifact only this job made
        with job_db(url)() as db:
            for sha in {v for k, v in fields.items() if k.endswith("sha256") and v}:
                if not blob_in_use(db, sha):
                    blobs.delete(sha)
        return "skipped"
    except BaseException as exc:  # noqa: BLE001 - a failed job says why
        log.info("%s %s failed: %s", what, job_id, traceback.format_exc())
        if claim is None:
            raise
        error = error_text(exc)[:4000]
        # the job's scratch first: on a full disk (often filled by this very job) that is
        # the room the database needs to record the failure
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)
        _record_failure(
            url,
            row_type,
            job_id,
            claim=claim,
            status="failed",
            error=error,
            finished=utcnow(),
            attempt_log=log_outcome(attempt_log, claim[1], "failed", error),
        )
        return "failed"
    finally:
        if scratch is not None:
            shutil.rmtree(scratch, ignore_errors=True)


#: how often, and how far apart (s, doubling), a failed job's own failure is written again
#: when the database refuses it (its disk full, the database away a moment)
FAILURE_WRITES = 6
FAILURE_WRITE_PAUSE_S = 0.25


def _record_failure(url: str, row_type, job_id: str, **values) -> bool:
    """:func:`update_job` for a job's failure, tried again while the database refuses the
    write because its disk is full or it is away a moment: the failure is what the client
    waits for, and left unwritten the job would show ``running`` until its lease."""
    from service.problems import database_unavailable, storage_full

    pause = FAILURE_WRITE_PAUSE_S
    for attempt in range(FAILURE_WRITES):
        try:
            return update_job(url, row_type, job_id, **values)
        except Exception as exc:
            if attempt == FAILURE_WRITES - 1 or (
                storage_full(exc) is None and database_unavailable(exc) is None
            ):
                raise
            log.warning(
                "recording the failure of %s %s: %s; again in %g s",
                row_type.__tablename__,
                job_id,
                exc,
                pause,
            )
            time.sleep(pause)
            pause *= 2
    return False


def _job_tables() -> tuple:
    """The tables whose rows are jobs (status, heartbeat, attempts, owner)."""
    from service.storage.models import ModelRow, ReportRow, ReportScanRow

    return (ModelRow, ReportRow, ReportScanRow)


def blob_in_use(db, sha256: str, ignore=None) -> bool:
    """Whether any dataset, model or report row (but ``ignore``, a row object) refers to
    blob ``sha256``."""
    from service.storage.models import (
        DatasetRow,
        FeedforwardRow,
        ModelRow,
        ReportRow,
        SessionRow,
    )

    columns = (
        DatasetRow.blob_sha256,
        ModelRow.artifact_sha256,
        ModelRow.feedforward_sha256,
        FeedforwardRow.sha256,
        SessionRow.log_sha256,
        ReportRow.json_sha256,
        ReportRow.csv_sha256,
        ReportRow.html_sha256,
    )
    for column in columns:
        table = column.class_
        stmt = select(table.id).where(column == sha256)
        if ignore is not None and isinstance(ignore, table):
            stmt = stmt.where(table.id != ignore.id)
        if db.scalar(stmt.limit(1)) is not None:
            return True
    return False


def _datasets_by_id(db, ids) -> dict:
    from service.storage.models import DatasetRow

    return {r.id: r for r in db.scalars(select(DatasetRow).where(DatasetRow.id.in_(ids)))}


def run_training(settings: Settings, model_id: str, owner: str | None = None) -> str:
    """Train model ``model_id`` (a ``models`` row) of its kind; returns its final status.

    Kind ``compensation``: :func:`lfd_deburr.training.fitting.train`; kind ``skill``:
    :func:`lfd_deburr.skills.train_skill`.
    """
    from service.storage.models import ModelRow

    def load(db, model):
        parent_id = (model.lineage or {}).get("parent")
        parent = db.get(ModelRow, parent_id) if parent_id else None
        return {
            "rows": _datasets_by_id(db, model.dataset_ids),
            "ids": list(model.dataset_ids),
            "config": dict(model.config),
            "calibration": model.calibration,
            "kind": model.kind or "compensation",
            "lineage": model.lineage,
            # a refine is checked against its parent's predicted next pass (design.md §10)
            "parent_sha256": None if parent is None else parent.artifact_sha256,
        }

    def work(job, blobs, scratch, progress):
        rows, ids = job["rows"], job["ids"]
        missing = [i for i in ids if i not in rows]
        if missing:
            raise LookupError(f"dataset {missing[0]} was deleted before training started")
        datasets = [open_dataset(blobs, rows[i], scratch) for i in ids]
        if job["kind"] == "skill":
            artifact = _train_skill(
                datasets, rows, ids, job["config"], job["calibration"], progress
            )
        else:
            from lfd_deburr.training.fitting import train

            sha = job.get("parent_sha256")
            artifact = train(
                datasets,
                job["config"],
                progress=progress,
                dataset_ids=ids,
                calibration=job["calibration"],
                # a refine (docs/design.md §10): newest passes weighted highest
                weights=(job["lineage"] or {}).get("weights"),
                lineage=job["lineage"],
                parent=None if not sha else json.loads(blobs.read(sha)),
            )
        text = json.dumps(artifact, sort_keys=True, allow_nan=False).encode()
        return {"artifact_sha256": blobs.put_bytes(text), "metrics": artifact.get("metrics", {})}

    return run_job(settings, ModelRow, model_id, "loading datasets", load, work, owner)


def report_config(request: dict):
    """The validated :class:`~lfd_deburr.reports.analysis.AnalysisConfig` of a stored
    ``POST /v1/reports`` request (one place for the in-process and the fanned-out job)."""
    from lfd_deburr.reports.analysis import AnalysisConfig

    return AnalysisConfig(
        reference=request.get("reference") or {"type": "plane", "z": 0.0},
        tolerances=request.get("tolerances"),
        strict=bool(request.get("strict", False)),
        # the per-point PLYs are for the CLI; the service keeps the
        # report's JSON, CSV and HTML (with the deviation maps)
        export_deviations=False,
        # a request stored before the analysis settings existed has none: the defaults
        **(request.get("analysis") or {}),
    ).validated()


def run_report(settings: Settings, report_id: str, owner: str | None = None) -> str:
    """Build report ``report_id`` (a ``reports`` row); returns its final status."""
    from lfd_deburr.reports import build_report
    from service.storage.models import ReportRow

    def load(db, report):
        request = dict(report.request)
        return {
            "request": request,
            "rows": _datasets_by_id(db, [s["dataset_id"] for s in request["scans"]]),
        }

    def work(job, blobs, scratch, progress):
        request, rows = job["request"], job["rows"]
        scans = []
        for i, scan in enumerate(request["scans"]):
            row = rows.get(scan["dataset_id"])
            if row is None:
                raise LookupError(f"dataset {scan['dataset_id']} was deleted before the report ran")
            ds = open_dataset(blobs, row, scratch / f"s{i}")
            name = getattr(ds.manifest, "scan", None)
            if not name:
                raise ValueError(f"dataset {row.id} ({row.kind}) holds no scan")
            # rows name the dataset, never the job's scratch path
            scans.append((scan["label"], ds.files[name], f"dataset '{row.name}' ({row.id})"))
        done = []

        def on_done(label):
            done.append(label)
            progress("analysing scans", 0.9 * len(done) / len(scans))

        out = scratch / "report"
        build_report(
            scans,
            out,
            report_config(request),
            title=request.get("title", ""),
            workers=1,
            on_scan_done=on_done,
            baseline=request.get("baseline"),
            dataset_ids=[s["dataset_id"] for s in request["scans"]],
        )
        shas = {ext: blobs.put_file(out / f"report.{ext}")[0] for ext in ("json", "csv", "html")}
        return {"json_sha256": shas["json"], "csv_sha256": shas["csv"], "html_sha256": shas["html"]}

    return run_job(settings, ReportRow, report_id, "loading scans", load, work, owner)


def _watch_parent(parent_pid: int) -> None:
    """Exit this worker the moment the process that started it is gone (even after
    SIGKILL), so a dead worker's job does not go on to finish under its claim. Waits on a
    pidfd of the parent (Linux ≥ 5.3: readable when it exits); elsewhere polls the parent
    pid every 50 ms. (``PR_SET_PDEATHSIG`` would fire when the *thread* that spawned this
    process ends, and pools spawn from whichever thread submits.)"""
    try:
        pidfd = os.pidfd_open(parent_pid)
    except (AttributeError, OSError):  # no pidfd, or the parent is already gone
        pidfd = None
    if pidfd is not None:
        if os.getppid() == parent_pid:  # the pidfd is of our parent, not a reused pid
            poller = io_select.poll()
            poller.register(pidfd, io_select.POLLIN)
            while not poller.poll():
                pass
        os._exit(3)
    while os.getppid() == parent_pid:
        time.sleep(0.05)
    os._exit(3)


def _thread_ids() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:  # no /proc: the calling thread only
        return [0]


def pin_threads(cpus) -> bool:
    """Pin every thread of this process (and the threads they start) to ``cpus``.

    ``sched_setaffinity`` acts on one thread on Linux, so each is set; True if it worked.
    """
    if not cpus or not hasattr(os, "sched_setaffinity"):
        return False
    try:
        # until a pass finds no thread it has not pinned: a thread started meanwhile by one
        # not yet pinned (the warm-up's pool threads) keeps the old mask and is new in the
        # next pass; one started by a pinned thread inherits the mask
        pinned: set[int] = set()
        for _ in range(1000):
            new = [tid for tid in _thread_ids() if tid not in pinned]
            if not new:
                break
            for tid in new:
                with contextlib.suppress(ProcessLookupError):  # a thread that just ended
                    os.sched_setaffinity(tid, cpus)
                pinned.add(tid)
    except OSError as exc:
        log.warning("could not pin to CPUs %s: %s", sorted(cpus), exc)
        return False
    return True


def _lowest_priority(sched_idle: bool, keep: tuple = (), nice: int = 19) -> None:
    """``nice`` (19: the lowest) and, where allowed, SCHED_IDLE for every thread of this
    process but those in ``keep`` (thread ids); quietly keeps what the kernel refuses (both
    are per thread on Linux)."""
    for tid in _thread_ids():
        if tid in keep:
            continue
        with contextlib.suppress(OSError):
            if tid:
                os.setpriority(os.PRIO_PROCESS, tid, nice)
            else:
                os.nice(max(0, nice - os.nice(0)))
        if sched_idle and hasattr(os, "SCHED_IDLE"):
            with contextlib.suppress(OSError):
                os.sched_setscheduler(tid, os.SCHED_IDLE, os.sched_param(0))


def _limit_threads(n: int) -> None:
    """At most ``n`` threads in every BLAS/OpenMP pool loaded so far (threadpoolctl)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - comes with scikit-learn
        return
    threadpool_limits(limits=n)


def worker_init(
    parent_pid: int,
    blas_threads: int = 1,
    priority: tuple[int, bool] = (19, True),
    cpus=None,
    ready=None,
    url: str | None = None,
    warm: bool = True,
) -> None:
    """Set up a worker: lowest priority first (the imports below already run at it), its
    CPUs, the thread-count variables (for libraries not loaded yet; the parent sets them
    for the spawn too), the heavy imports (unless ``warm`` is False) and a database
    connection (``url``), then threadpoolctl's limit for what is loaded."""
    # the parent's watch keeps the ordinary priority (it only waits), so a killed parent's
    # worker exits at once even while its job keeps the machine busy at the lowest one
    watch = threading.Thread(
        target=_watch_parent, args=(parent_pid,), daemon=True, name="lfd-parent-watch"
    )
    watch.start()
    nice, sched_idle = priority  # (nice value, SCHED_IDLE too)
    _lowest_priority(sched_idle, keep=(watch.native_id,), nice=nice)
    if cpus:
        pin_threads(cpus)
    for name in BLAS_VARS:
        os.environ[name] = str(blas_threads)
    if warm:
        _warm_up()
    if url:
        # the first job's claim must not pay for SQLAlchemy, the driver and a connection
        # (seconds for a worker at SCHED_IDLE on a busy machine)
        with contextlib.suppress(Exception):
            with job_db(url)() as db:
                db.connection()
    _limit_threads(blas_threads)
    if ready is not None:  # a pipe (a Value's lock would be a named semaphore to leak)
        with contextlib.suppress(OSError):
            ready.send_bytes(b"r")


def worker_info() -> dict:
    """What a worker runs with (run it in one with :meth:`JobPool.call`): pid, nice value,
    whether ``SCHED_IDLE``, allowed CPUs, whether the heavy libraries are imported (``warm``)
    and each loaded BLAS/OpenMP pool's threads."""
    import sys

    try:
        from threadpoolctl import threadpool_info

        pools = [
            {"api": p.get("internal_api"), "threads": p.get("num_threads")}
            for p in threadpool_info()
        ]
    except ImportError:  # pragma: no cover
        pools = []
    idle = hasattr(os, "SCHED_IDLE") and os.sched_getscheduler(0) == os.SCHED_IDLE
    return {
        "pid": os.getpid(),
        "nice": os.getpriority(os.PRIO_PROCESS, 0),
        "sched_idle": idle,
        "cpus": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [],
        "warm": all(m in sys.modules for m in _HEAVY),
        "blas": pools,
    }


def _ready() -> int:
    """A no-op job: makes the pool start a worker."""
    return os.getpid()


def pool_workers(pool: ProcessPoolExecutor | None) -> list:
    """The worker processes (``multiprocessing.Process``) of ``pool``; [] for None or once
    it is shut down.

    The executor has no public list of them (nor, before Python 3.14, a way to terminate
    them); CPython keeps them in ``_processes`` (pid → Process, None after shut-down). This
    is the one place that reads it; ``tests/test_service_pins.py`` pins the behaviour.
    """
    if pool is None:
        return []
    return list((pool._processes or {}).values())


#: what :func:`_warm_up` imports (Open3D, scikit-learn, SciPy come with them)
_HEAVY = ("lfd_deburr.reports", "lfd_deburr.reports.analysis", "lfd_deburr.datasets")


def _warm_up() -> None:
    """Import the heavy libraries once per worker, so the first job does not pay for it."""
    import lfd_deburr.datasets  # noqa: F401
    import lfd_deburr.reports  # noqa: F401  (build_report: matplotlib included)
    import lfd_deburr.reports.analysis  # noqa: F401
    import service.storage.blobs  # noqa: F401

    try:
        import lfd_deburr.force_models.selection  # noqa: F401  (the package loads lazily)
        import lfd_deburr.skills.training  # noqa: F401
        import lfd_deburr.training.fitting  # noqa: F401
    except ImportError:
        pass


def _bounded_lock_wait(db, seconds: float = 2.0) -> None:
    """Make the current transaction's lock waits fail after ``seconds`` (PostgreSQL; SQLite
    has its busy timeout), so a sweep never hangs on a row a frozen process holds."""
    if db.get_bind().dialect.name == "postgresql":
        db.execute(text(f"SET LOCAL lock_timeout = '{int(seconds * 1000)}ms'"))


# -- in the server process -----------------------------------------------------------------
_ENV_LOCK = threading.Lock()


@contextlib.contextmanager
def spawn_env(blas_threads: int):
    """The thread-count variables set while a worker may be spawned (it inherits them and
    reads them when its NumPy loads, before any code of ours runs there), then restored:
    the server's own libraries are loaded already and keep theirs."""
    with _ENV_LOCK:
        saved = {name: os.environ.get(name) for name in BLAS_VARS}
        os.environ.update({name: str(blas_threads) for name in BLAS_VARS})
        try:
            yield
        finally:
            for name, value in saved.items():
                if value is None:
                    os.environ.pop(name, None)
                else:
                    os.environ[name] = value


class JobPool:
    """The worker pools (one for training, one for reports) and the bookkeeping of
    submitted jobs.

    Parameters
    ----------
    settings : Settings
        ``job_workers`` training and ``report_workers`` report processes (0: reports share
        the training pool); the database URL and data directory the workers use.
    """

    def __init__(self, settings: Settings):
        self.settings = settings
        self._pools: dict[str, ProcessPoolExecutor | None] = {}
        self._ready_pipes: dict[str, tuple] = {}
        self._lock = threading.Lock()
        self._stopped = False
        self._requeued: dict[str, int] = {}
        #: pools whose worker was killed to cancel a job (their other jobs run again)
        self._cancel_broken: set = set()
        self._db_ok_since: float | None = None  # monotonic s: the sweeper's database answers
        self._stop_event = threading.Event()
        self._key_watch: threading.Thread | None = None
        #: ``<instance id>/<run>``: the owner of every job this process (or its pool) claims
        self.owner = f"{settings.instance_id}/{secrets.token_hex(4)}"
        self.worker_cpus = settings.worker_cpus
        if (
            self.worker_cpus is None
            and settings.event_loop_cpus
            and hasattr(os, "sched_getaffinity")
        ):
            # the loop's CPUs are its own: the workers get the rest (all, if none is left)
            rest = os.sched_getaffinity(0) - set(settings.event_loop_cpus)
            self.worker_cpus = sorted(rest) or None

    def _pool_name(self, kind: str) -> str:
        return "report" if kind == "report" and self.settings.report_workers > 0 else "train"

    def _size(self, name: str) -> int:
        return self.settings.report_workers if name == "report" else self.settings.job_workers

    def _names(self) -> list[str]:
        return ["train", "report"] if self.settings.report_workers > 0 else ["train"]

    def _executor(self, name: str = "train") -> ProcessPoolExecutor:
        with self._lock:
            if self._stopped:  # a late warm-up or submit: no new workers once stopping
                raise RuntimeError("the job pool is stopped")
            pool = self._pools.get(name)
            if pool is None:
                ctx = multiprocessing.get_context("spawn")
                for end in self._ready_pipes.pop(name, ()):
                    end.close()
                pipe = ctx.Pipe(duplex=False)  # (read, write): a byte per ready worker
                self._ready_pipes[name] = pipe
                s = self.settings
                pool = self._pools[name] = ProcessPoolExecutor(
                    max_workers=self._size(name),
                    mp_context=ctx,
                    initializer=worker_init,
                    initargs=(
                        os.getpid(),
                        s.job_blas_threads,
                        (s.job_nice, s.job_sched_idle),
                        self.worker_cpus,
                        pipe[1],
                        s.url,
                    ),
                )
            return pool

    def _submit(self, fn, *args, pool: str = "train") -> Future:
        """Submit to a pool (which may start a worker now: with the thread-count
        variables set, so they hold before the worker imports NumPy)."""
        with spawn_env(self.settings.job_blas_threads):
            return self._executor(pool).submit(fn, *args)

    def warm_up(self, timeout: float = 120.0) -> int:
        """Start every worker of every pool now and wait (at most ``timeout`` s) until each
        has done its heavy imports; returns how many are ready."""
        deadline = time.monotonic() + timeout
        futures, wanted = [], {}
        try:
            for name in self._names():
                futures += [self._submit(_ready, pool=name) for _ in range(self._size(name))]
                wanted[name] = self._size(name)
        except RuntimeError:  # stopped meanwhile
            return 0
        done = 0
        for name, n in wanted.items():
            reader, got = self._ready_pipes[name][0], 0
            with contextlib.suppress(OSError, EOFError):
                while got < n and reader.poll(max(0.0, deadline - time.monotonic())):
                    reader.recv_bytes()
                    got += 1
            done += got
        for f in futures:
            with contextlib.suppress(Exception):
                f.result(timeout=max(0.0, deadline - time.monotonic()))
        total = sum(wanted.values())
        if done < total:
            log.warning("only %d of %d job workers ready after %g s", done, total, timeout)
        return done

    def _processes(self, name: str | None = None) -> list:
        names = [name] if name else list(self._pools)
        out = []
        for n in names:
            out += pool_workers(self._pools.get(n))
        return out

    def worker_pids(self, kind: str | None = None) -> list[int]:
        """Process ids of the live workers (of the pool of ``kind`` only, if given)."""
        name = self._pool_name(kind) if kind else None
        return sorted(p.pid for p in self._processes(name) if p.is_alive())

    def call(self, fn, *args, kind: str = "train") -> Future:
        """Run ``fn(*args)`` (an importable function) in a worker of ``kind``'s pool."""
        return self._submit(fn, *args, pool=self._pool_name(kind))

    def cancel(self, state, kind: str, job_id: str) -> str | None:
        """Cancel job ``job_id`` of ``kind`` if it is queued or running; the status it had
        (``queued``/``running``), or None when it was in neither (it finished meanwhile).

        One conditional ``UPDATE``: whichever of this and the job's own final write comes
        first wins, the other changes nothing. A running job's worker is killed (when it is
        one of ours; else it sees the status within ``job_cancel_poll_s`` and exits) and
        its scratch directory removed.
        """
        from service.storage.models import ModelRow, ReportRow, utcnow

        table = ModelRow if kind == "train" else ReportRow
        with state.db() as db:
            for status in ("queued", "running"):
                done = db.execute(
                    update(table)
                    .where(table.id == job_id, table.status == status)
                    .values(
                        status="cancelled",
                        stage="cancelled",
                        error=CANCEL_REASON,
                        finished=utcnow(),
                    )
                )
                db.commit()
                if done.rowcount:
                    break
            else:
                return None
            pid = db.scalar(select(table.worker_pid).where(table.id == job_id))
        if status == "running":
            self._kill(kind, pid)
            what = table.__tablename__
            for path in self.settings.scratch_dir.glob(f"{what}-{job_id}-*"):
                shutil.rmtree(path, ignore_errors=True)
        return status

    def _kill(self, kind: str, pid: int | None) -> None:
        """SIGKILL worker ``pid`` if it is in ``kind``'s pool; that pool is replaced."""
        name = self._pool_name(kind)
        if pid is None or pid not in self.worker_pids(kind):
            return
        with self._lock:
            pool = self._pools.get(name)
            if pool is not None:
                self._cancel_broken.add(pool)
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)

    def sweep(self, state) -> list[str]:
        """Take back every running job whose heartbeat is older than ``job_lease_s``: kill
        its worker if it is one of ours (a frozen worker would hold its place in the pool
        for good), then queue it again for another worker while it has attempts left
        (``job_max_attempts``), else fail it, with the reason in its attempt log; returns
        the ids taken back.

        Each is one conditional ``UPDATE ... WHERE status = 'running' AND attempts = :n AND
        heartbeat < cutoff``: a job that finished, beat or was taken back by another
        instance meanwhile is left alone. A fanned-out report's liveness is its scans'.
        """
        from service.storage.models import utcnow

        lease = self.settings.job_lease_s
        now = utcnow()
        cutoff = now - _dt.timedelta(seconds=lease)
        reason = STALE_REASON.format(lease=lease)
        failed = []
        with state.db() as db:
            for table in _job_tables():
                stale = and_(
                    table.status == "running",
                    or_(
                        table.heartbeat < cutoff,
                        and_(table.heartbeat.is_(None), table.started < cutoff),
                    ),
                )
                if hasattr(table, "scans_total"):  # waiting for its scans is not being stale
                    stale = and_(
                        stale, or_(table.scans_total == 0, table.stage.not_in(WAITING_STAGES))
                    )
                try:
                    rows = db.execute(
                        select(table.id, table.worker_pid, table.attempts, table.attempt_log).where(
                            stale
                        )
                    ).all()
                except Exception:
                    self._db_ok_since = None
                    raise
                # the workers could not beat while the database was away either: give them
                # two beats after it is back before judging them
                if self._db_ok_since is None:
                    self._db_ok_since = time.monotonic()
                if time.monotonic() - self._db_ok_since < 2 * self.settings.job_heartbeat_s:
                    return []
                # Kill a stale worker of ours first: frozen in the middle of a write, it holds
                # its row's lock (PostgreSQL waits for it for ever); its death ends that
                # transaction, and the conditional update below then goes through.
                ours = set(self.worker_pids())
                for row in rows:
                    if row.worker_pid in ours:
                        with contextlib.suppress(OSError):
                            os.kill(row.worker_pid, signal.SIGKILL)
                for row in rows:
                    try:
                        _bounded_lock_wait(db)
                        outcome = self.recover(db, table, row, reason, stale)
                    except OperationalError:  # still locked by a worker not ours: next sweep
                        db.rollback()
                        log.warning(
                            "%s %s is stale but locked; retrying at the next sweep",
                            table.__tablename__,
                            row.id,
                        )
                        continue
                    if outcome:
                        log.warning(
                            "%s %s %s: %s",
                            table.__tablename__,
                            row.id,
                            "queued again" if outcome == "queued" else "failed",
                            reason,
                        )
                        failed.append(row.id)
        return failed

    def recover(self, db, table, row, reason: str, *where) -> str | None:
        """Take job ``row`` (id, attempts, attempt_log) back from a lost worker: queued
        again while it has attempts left, else failed with ``reason``; the attempt's record
        gets ``outcome: "lost"`` and the reason. One conditional ``UPDATE`` (on ``running``,
        the attempt number and ``where``); returns the new status, or None when the row had
        moved on meanwhile. A job queued again is submitted (:meth:`resubmit`)."""
        from service.storage.models import utcnow

        # a running job was claimed at least once (0: claimed before attempts were counted)
        retry = max(row.attempts or 0, 1) < self.settings.job_max_attempts
        values = {"attempt_log": log_outcome(row.attempt_log, row.attempts, "lost", reason)}
        if retry:
            values.update(status="queued", stage="queued", progress=0.0, heartbeat=None)
        else:
            values.update(status="failed", error=reason, finished=utcnow())
        done = db.execute(
            update(table)
            .where(
                table.id == row.id,
                table.status == "running",
                table.attempts == row.attempts,
                *where,
            )
            .values(**values)
        )
        db.commit()
        if not done.rowcount:
            return None
        if retry:
            self.resubmit(table, row.id)
        return "queued" if retry else "failed"

    def resubmit(self, table, job_id: str) -> None:
        """Submit again a job :meth:`recover` queued again."""
        kind = {"models": "train", "reports": "report"}.get(table.__tablename__)
        if kind is not None:
            self.submit(kind, job_id)

    #: whether this process's start-up takes back jobs its own previous run left running
    #: (an API instance with the task engine runs none)
    owns_jobs = True

    def start(self, state) -> None:
        """Recover after a restart: take back the jobs a previous run of this instance
        (same ``instance_id``) left running (:meth:`recover`: queued again, or failed with
        :data:`RESTART_REASON` once out of attempts), resubmit queued ones; start the
        thread that reads keys revoked by another process (:meth:`watch_keys`).

        A job another live instance or worker owns is never touched here: only its lease
        running out (:meth:`sweep`) makes it anyone else's business; nor is a job of an
        earlier run of this name that :meth:`run_alive` says still lives (two processes
        given one name).
        """
        keys = getattr(state, "keys", None)
        if keys is not None and self._key_watch is None:
            self._key_watch = threading.Thread(
                target=self.watch_keys, args=(keys,), daemon=True, name="lfd-key-watch"
            )
            self._key_watch.start()
        if not self.owns_jobs:
            return
        mine = f"{self.settings.instance_id}/"
        recovered: set[str] = set()
        with state.db() as db:
            queued = []
            for table in _job_tables():
                # NULL: left by a server from before owners were recorded
                left = and_(
                    table.status == "running",
                    or_(table.owner.is_(None), table.owner.startswith(mine, autoescape=True)),
                    or_(table.owner.is_(None), table.owner != self.owner),
                )
                rows = db.execute(
                    select(table.id, table.attempts, table.attempt_log, table.owner).where(left)
                ).all()
                alive = {o for o in {r.owner for r in rows} if o and self.run_alive(db, o)}
                for owner in sorted(alive):  # a live process of this name: not ours to take
                    log.warning(
                        "%s, a live run of instance %s, holds jobs: they are left to it (or to "
                        "their lease); is this name given to two processes?",
                        owner,
                        self.settings.instance_id,
                    )
                for row in rows:
                    if row.owner in alive:
                        continue
                    if self.recover(db, table, row, RESTART_REASON) == "queued":
                        recovered.add(row.id)
                if self.resubmits_queued and table.__tablename__ in ("models", "reports"):
                    kind = "train" if table.__tablename__ == "models" else "report"
                    queued += [
                        (kind, i)
                        for i in db.scalars(select(table.id).where(table.status == "queued"))
                    ]
        for kind, job_id in dict.fromkeys(queued):
            if job_id not in recovered:
                self.submit(kind, job_id)

    def run_alive(self, db, owner: str) -> bool:
        """Whether run ``owner`` (``<instance id>/<run>``, an earlier run of this instance's
        name) provably still lives, so :meth:`start` must not take its jobs. The local pool
        cannot tell (one server per instance id and database): False."""
        return False

    #: whether :meth:`start` submits the queued jobs (the local pool forgets its queue when
    #: the server stops; the task engine's queue is in the database)
    resubmits_queued = True

    def watch_keys(self, keys) -> None:
        """Every ``key_refresh_s`` until :meth:`stop`: read the revoked keys from the
        database (``lfd-deburr keys revoke`` writes it from another process), so the server
        refuses them and their open streams close (1008) at their next message. One small
        query a second, off the event loop and off the per-cycle path."""
        failing = False
        while not self._stop_event.wait(self.settings.key_refresh_s):
            try:
                keys.refresh_revoked()
                failing = False
            except Exception:  # the database is away: say so once, keep trying
                if not failing:
                    log.warning("could not read revoked keys", exc_info=True)
                failing = True

    def submit(self, kind: str, job_id: str) -> None:
        """Queue a ``"train"`` or ``"report"`` job for row ``job_id``."""
        if self._stopped:
            return
        fn = run_training if kind == "train" else run_report
        name = self._pool_name(kind)
        with spawn_env(self.settings.job_blas_threads):
            try:
                pool = self._executor(name)
                future = pool.submit(fn, self.settings, job_id, self.owner)
            except (BrokenProcessPool, RuntimeError):
                if self._stopped:  # queued in the database: a restart submits it
                    return
                with self._lock:
                    self._pools[name] = None
                pool = self._executor(name)
                future = pool.submit(fn, self.settings, job_id, self.owner)
        future.add_done_callback(lambda f: self._done(kind, job_id, f, pool))

    def _done(self, kind: str, job_id: str, future, submitted_to=None) -> None:
        if future.cancelled():  # stopped before it ran: still queued, resubmitted on restart
            return
        exc = future.exception()
        if exc is None:
            return
        # the worker died (killed, out of memory): it could not write its own failure
        from service.storage.db import make_engine, make_sessionmaker
        from service.storage.models import ModelRow, ReportRow, utcnow

        cancel_kill = (
            isinstance(exc, BrokenProcessPool)
            and submitted_to is not None
            and submitted_to in self._cancel_broken
        )
        if isinstance(exc, BrokenProcessPool):
            name = self._pool_name(kind)
            with self._lock:  # the broken pool only: a resubmit may have made a new one
                pool = self._pools.get(name)
                if pool is not None and getattr(pool, "_broken", False):
                    self._pools[name] = None
        reason = RESTART_REASON if self._stopped else f"the worker process died ({exc})"
        table = ModelRow if kind == "train" else ReportRow
        resubmit = False
        try:
            engine = make_engine(self.settings.url)
            with make_sessionmaker(engine)() as db:
                row = db.get(table, job_id)
                # never started: another job broke the pool, it runs in the new one (once:
                # a worker that dies before it claims anything must not loop forever)
                # (a pool broken by a cancel's kill does not count: that was no fault of
                # this job)
                resubmit = (
                    row is not None
                    and row.status == "queued"
                    and not self._stopped
                    and (cancel_kill or self._requeued.get(job_id, 0) < 1)
                )
                if row is not None and row.status == "running" and row.owner == self.owner:
                    # lost mid-job: another attempt (if any is left), conditional on this one
                    self.recover(db, table, row, reason)
                elif row is not None and not resubmit and row.status == "queued":
                    statuses = ("queued",)
                    db.execute(
                        update(table)
                        .where(table.id == job_id, table.status.in_(statuses))
                        .values(status="failed", error=reason, finished=utcnow())
                    )
                    db.commit()
            engine.dispose()
        except Exception:
            log.exception("recording the failure of job %s", job_id)
        if resubmit:
            if not cancel_kill:
                self._requeued[job_id] = self._requeued.get(job_id, 0) + 1
            self.submit(kind, job_id)

    def stop(self) -> None:
        """Stop the pool (running jobs are abandoned; a restart fails them with a reason)."""
        self._stopped = True
        self._stop_event.set()
        with self._lock:
            pools = [p for p in self._pools.values() if p is not None]
            self._pools = {name: None for name in self._pools}
        # A running fit can take minutes; do not wait for it. Terminate the workers (the
        # executor has no public way to), then let the executor tidy up.
        processes = []
        for pool in pools:
            processes += pool_workers(pool)
            pool.shutdown(wait=False, cancel_futures=True)
        for process in processes:
            if process.is_alive():
                process.terminate()
        for process in processes:
            process.join(timeout=5)
        # the executors' manager threads notice the dead workers and close their queues;
        # once they have, the executors can be collected now, which releases their
        # queues' semaphores (else multiprocessing's resource tracker warns of them on
        # stderr, past the logs, whenever the executors outlive the interpreter's end)
        while pools:
            pools.pop().shutdown(wait=True)
        gc.collect()
