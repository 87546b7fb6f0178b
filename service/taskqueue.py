"""Jobs on the task engine (procrastinate, in the service's PostgreSQL): the backend an API
instance submits to, and ``lfd-deburr worker``, the processes that run them.

Why procrastinate (docs/deploy.md): the queue lives in the PostgreSQL the service needs
anyway (no broker to run), jobs are taken with ``SELECT ... FOR UPDATE SKIP LOCKED``, and
workers are plain processes anywhere that reaches the database.

The engine only says *which row to run*; the job row (``models``, ``reports``,
``report_scans``) stays the truth about the job. A task claims its row with one conditional
``UPDATE ... WHERE id = :id AND status = 'queued'`` (:func:`service.jobs.claim_job`), so a
task delivered twice (a retry, a second instance's recovery) runs the job once; a worker
that is lost mid-job stops beating, and whoever sweeps first (any API instance or worker)
queues the row again and defers a new task (:meth:`service.jobs.JobPool.sweep`).

A worker also *holds* tasks it fetched but has not started (a slot busy): those have no
claim yet. Every task a worker holds, fetched or running, is covered by the worker's lease:
procrastinate's worker heartbeat (every ``job_heartbeat_s``) and an advisory lock the worker
holds on a connection of its own for its life (:class:`Liveness`; PostgreSQL releases it the
moment the process dies). The sweep gives back to the queue every ``doing`` task whose
worker's lock is free (dead) or whose heartbeat is older than ``job_lease_s``
(:meth:`QueueJobs.retry_lost_tasks`); its next delivery claims the row as any delivery does,
so it still runs once. A restarted worker of the same ``--name`` takes back the running jobs
of an earlier run at once only when that run's own lock is free (it is dead), never those of a
live process of that name (:meth:`QueueJobs.run_alive`).

Each job runs in a process of the worker's own (``--concurrency`` of them, spawned once,
lowest CPU priority as in :mod:`service.jobs`): fitting holds the GIL, a cancelled job's
process exits at once (its heartbeat thread sees the status), and a killed worker's
children exit with it.

A batch report fans out in three phases, each task a ``report_scans`` row of its own (claimed,
leased and retried as any job):

1. ``lfd.report`` claims the report, makes one ``analyse`` row per scan and defers one
   ``lfd.report_scan`` task per scan; each scan's analysis is a blob; the report's
   ``scans_done`` counts the scans analysed (progress 0 → :data:`ANALYSE_SHARE`).
2. The scan that completes the set defers ``lfd.report_aggregate``: the common colour
   scales of the report's maps (``reports.plot_plan``), then one ``plot`` row and
   ``lfd.report_plot`` task per chunk of ``report_plot_chunk`` scans, each drawing its
   scans' maps into a blob, and one more drawing the two figures that overlay every scan
   (progress → ``ANALYSE_SHARE + PLOT_SHARE``, by chunks done).
3. The chunk that completes the set defers ``lfd.report_write``, which writes the report's
   JSON, CSV and HTML from the analyses and figures (progress 1).
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as _dt
import logging
import multiprocessing
import os
import threading
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

from sqlalchemy import delete, func, select, text, update

from service.jobs import (
    FANOUT_STAGE,
    PLOT_STAGE,
    JobPool,
    announce_ready,
    claim_job,
    error_text,
    job_db,
    log_outcome,
    open_dataset,
    pool_workers,
    report_config,
    run_job,
    run_training,
    spawn_env,
    update_job,
    worker_init,
)
from service.settings import Settings

__all__ = ["QueueJobs", "run_worker", "conninfo", "TASKS", "queue_depth"]

log = logging.getLogger("service")

#: task name → queue
TASKS = {
    "lfd.train": "train",
    "lfd.report": "report",
    "lfd.report_scan": "report",
    "lfd.report_aggregate": "report",
    "lfd.report_plot": "report",
    "lfd.report_write": "report",
}
#: a fanned-out report's progress when all its scans are analysed, and what its plot phase
#: adds (the writing of the report is the rest); about the phases' shares of the work
ANALYSE_SHARE = 0.7
PLOT_SHARE = 0.25
#: why a job whose worker process died is retried
DIED_REASON = "the worker process died ({exc})"
#: the advisory locks a live worker holds are named by text, hashed by PostgreSQL with the
#: schema the queue lives in (a schema per deployment or test shares one database's locks)
_LOCK_KEY = "hashtextextended(current_schema() || ' ' || {}, 0)"


def run_lock_key(owner: str) -> str:
    """The name of worker run ``owner``'s advisory lock."""
    return f"lfd-run {owner}"


def queue_worker_lock_key(worker_id: int) -> str:
    """The name of procrastinate worker ``worker_id``'s advisory lock."""
    return f"lfd-queue-worker {int(worker_id)}"


def _lock_free(db, key: str) -> bool:
    """Whether nobody holds advisory lock ``key`` (taken for this transaction only: it ends
    with the caller's commit or rollback)."""
    stmt = text(f"SELECT pg_try_advisory_xact_lock({_LOCK_KEY.format(':k')})")
    return bool(db.scalar(stmt, {"k": key}))


class Liveness:
    """A worker's proof of life: session advisory locks held on a connection of its own for
    the process's life (its run, then the procrastinate worker it registers). Whoever can take
    such a lock knows the holder is gone: PostgreSQL drops them the moment the process dies
    (its connection closes), without waiting for a lease. Should the connection drop (the
    database restarted), :meth:`keep` takes them again."""

    def __init__(self, url: str):
        self.info = conninfo(url)
        self.keys: list[str] = []
        self.conn = None
        self._lock = threading.Lock()

    def hold(self, key: str) -> None:
        with self._lock:
            self.keys.append(key)
            self._take([key])

    def keep(self) -> None:
        """Make sure the locks are held (reconnecting when the connection was lost)."""
        with self._lock:
            if self.conn is not None and not self.conn.closed:
                try:
                    self.conn.execute("SELECT 1")
                    return
                except Exception:
                    with contextlib.suppress(Exception):
                        self.conn.close()
            self.conn = None
            self._take(self.keys)

    def _take(self, keys) -> None:
        import psycopg

        if self.conn is None or self.conn.closed:
            self.conn = psycopg.connect(self.info, autocommit=True, connect_timeout=10)
            # only a sweeper testing the lock can be in the way, and only for a moment
            self.conn.execute("SET lock_timeout = '30s'")
        for key in keys:
            self.conn.execute(f"SELECT pg_advisory_lock({_LOCK_KEY.format('%s')})", (key,))

    def close(self) -> None:
        with self._lock, contextlib.suppress(Exception):
            if self.conn is not None:
                self.conn.close()


def conninfo(url: str) -> str:
    """The libpq URI of SQLAlchemy URL ``url`` (``postgresql+psycopg://`` → ``postgresql://``)."""
    scheme, sep, rest = url.partition("://")
    return f"{scheme.split('+')[0]}{sep}{rest}"


def _sync_app(settings: Settings):
    import procrastinate

    app = procrastinate.App(
        connector=procrastinate.SyncPsycopgConnector(conninfo=conninfo(settings.url))
    )
    app.open()
    return app


def queue_depth(db) -> dict[str, int]:
    """Tasks waiting (``todo``) per queue, from procrastinate's table."""
    from sqlalchemy import text

    rows = db.execute(
        text(
            "SELECT queue_name, count(*) FROM procrastinate_jobs WHERE status = 'todo' "
            "GROUP BY queue_name"
        )
    ).all()
    return {q: int(n) for q, n in rows}


class QueueJobs(JobPool):
    """The job interface of :class:`service.jobs.JobPool` on the task engine: ``submit``
    defers a task; ``cancel`` is the same conditional ``UPDATE`` (the worker's process sees
    it within ``job_cancel_poll_s`` and exits); ``sweep`` takes back jobs of lost workers.

    An API instance runs no job (``owns_jobs`` False: its start-up touches no job row); a
    worker (:func:`run_worker`) makes one with ``owns_jobs=True`` and its children's pids.
    """

    resubmits_queued = False  # the queue is in the database

    def __init__(self, settings: Settings, owns_jobs: bool = False, pids=None):
        super().__init__(settings)
        self.owns_jobs = owns_jobs
        self._pids = pids or (lambda: [])
        self._app = None
        #: row ids whose held task the running sweep gave back to the queue
        self._given_back: set[str] = set()

    def run_alive(self, db, owner: str) -> bool:
        """Whether worker run ``owner`` still lives: it holds its run lock
        (:class:`Liveness`). A run that cannot be shown dead counts as live."""
        try:
            return not _lock_free(db, run_lock_key(owner))
        except Exception:
            db.rollback()
            return True

    def retry_lost_tasks(self, db) -> list[str]:
        """Give back to the queue every ``doing`` task whose worker is gone: its
        procrastinate worker lock is free (the process died), its heartbeat is older than
        ``job_lease_s`` or its worker row was pruned. That covers the tasks a worker had
        fetched but not started as well as its running ones; the next delivery claims the
        job row (:func:`service.jobs.claim_job`), so a job still runs once. Returns the row
        ids (the tasks' ``job_id``/``scan_id``/``plot_id``/``report_id``) given back."""
        rows = db.execute(
            text(
                "SELECT j.id, j.args, j.worker_id, w.id IS NULL OR w.last_heartbeat < "
                "now() - make_interval(secs => :lease) AS stale "
                "FROM procrastinate_jobs j "
                "LEFT JOIN procrastinate_workers w ON w.id = j.worker_id "
                "WHERE j.status = 'doing'"
            ),
            {"lease": float(self.settings.job_lease_s)},
        ).all()
        dead: dict[int | None, bool] = {}
        for row in rows:
            if row.worker_id not in dead:
                dead[row.worker_id] = bool(row.stale) or _lock_free(
                    db, queue_worker_lock_key(row.worker_id)
                )
        db.commit()  # the locks tried above are released
        given = []
        now = _dt.datetime.now(_dt.UTC)
        for row in rows:
            if not dead[row.worker_id]:
                continue
            try:  # conditional on 'doing': of two sweepers one gives it back
                self._manager().retry_job_by_id(row.id, retry_at=now)
            except Exception as exc:
                log.debug("task %s not given back: %s", row.id, exc)
                continue
            args = row.args or {}
            log.warning("task %s (%s) of a lost worker given back to the queue", row.id, dict(args))
            given += [str(v) for v in args.values()]
        return given

    def _manager(self):
        if self._app is None:
            with self._lock:
                if self._app is None:
                    self._app = _sync_app(self.settings)
        return self._app.job_manager

    def _deferrer(self, name: str):
        self._manager()
        return self._app.configure_task(name, queue=TASKS[name])

    def defer(self, name: str, **kwargs) -> None:
        """Defer task ``name`` (:data:`TASKS`) with ``kwargs``."""
        if self._stopped:
            return
        self._deferrer(name).defer(**kwargs)

    def submit(self, kind: str, job_id: str) -> None:
        self.defer("lfd.train" if kind == "train" else "lfd.report", job_id=job_id)

    def resubmit(self, table, job_id: str) -> None:
        if job_id in self._given_back:  # its own task was given back this sweep: delivered
            return
        if table.__tablename__ == "report_scans":
            if _is_plot_row(job_id):
                self.defer("lfd.report_plot", plot_id=job_id)
            else:
                self.defer("lfd.report_scan", scan_id=job_id)
        else:
            super().resubmit(table, job_id)

    def warm_up(self, timeout: float = 120.0) -> int:
        return 0

    def sweep(self, state) -> list[str]:
        """Give back the tasks lost workers held (:meth:`retry_lost_tasks`), then
        :meth:`JobPool.sweep` (a row taken back whose task was just given back is not
        deferred twice), then finish what a lost worker left of a fan-out, once the
        report's heartbeat is past the lease: a phase whose rows are all ready but whose
        next task was never deferred (it is deferred now), a failed row that did not fail
        its report yet (it does now), plot rows queued but never deferred (deferred again;
        a second delivery is harmless, the claim decides)."""
        from service.storage.models import ReportRow, ReportScanRow, utcnow

        with state.db() as db:
            self._given_back = set(self.retry_lost_tasks(db))
        try:
            taken = super().sweep(state)
        finally:
            self._given_back = set()
        cutoff = utcnow() - _dt.timedelta(seconds=self.settings.job_lease_s)
        with state.db() as db:
            stuck = db.execute(
                select(ReportRow.id, ReportRow.scans_total, ReportRow.stage).where(
                    ReportRow.status == "running",
                    ReportRow.stage.in_((FANOUT_STAGE, PLOT_STAGE)),
                    ReportRow.heartbeat < cutoff,
                )
            ).all()
            for rid, total, stage in stuck:
                phase = "plot" if stage == PLOT_STAGE else "analyse"
                counts = dict(
                    db.execute(
                        select(ReportScanRow.status, func.count())
                        .where(ReportScanRow.report_id == rid, ReportScanRow.phase == phase)
                        .group_by(ReportScanRow.status)
                    ).all()
                )
                if phase == "plot":
                    total = sum(counts.values())
                if counts.get("failed"):
                    error = db.scalar(
                        select(ReportScanRow.error)
                        .where(ReportScanRow.report_id == rid, ReportScanRow.status == "failed")
                        .limit(1)
                    )
                    db.execute(
                        update(ReportRow)
                        .where(ReportRow.id == rid, ReportRow.status == "running")
                        .values(status="failed", error=error, finished=utcnow())
                    )
                    db.commit()
                elif total and counts.get("ready", 0) >= total:
                    values = {"heartbeat": utcnow()}
                    if phase == "analyse":
                        values["scans_done"] = total
                    db.execute(
                        update(ReportRow)
                        .where(ReportRow.id == rid, ReportRow.status == "running")
                        .values(**values)
                    )
                    db.commit()
                    if phase == "analyse":
                        self.defer("lfd.report_aggregate", report_id=rid)
                    else:
                        self.defer("lfd.report_write", report_id=rid)
                elif phase == "plot" and counts.get("queued"):
                    queued = db.scalars(
                        select(ReportScanRow.id).where(
                            ReportScanRow.report_id == rid,
                            ReportScanRow.phase == "plot",
                            ReportScanRow.status == "queued",
                        )
                    ).all()
                    db.execute(
                        update(ReportRow)
                        .where(ReportRow.id == rid, ReportRow.status == "running")
                        .values(heartbeat=utcnow())
                    )
                    db.commit()
                    for plot_id in queued:
                        self.defer("lfd.report_plot", plot_id=plot_id)
        return taken

    def worker_pids(self, kind: str | None = None) -> list[int]:
        return sorted(self._pids())

    def call(self, fn, *args, kind: str = "train"):
        raise RuntimeError("jobs run in 'lfd-deburr worker' processes with this backend")

    def cancel(self, state, kind: str, job_id: str) -> str | None:
        status = super().cancel(state, kind, job_id)
        if status is not None and kind == "report":
            from service.storage.models import ReportScanRow, utcnow

            with state.db() as db:  # its scans' processes see it and stop
                db.execute(
                    update(ReportScanRow)
                    .where(
                        ReportScanRow.report_id == job_id,
                        ReportScanRow.status.in_(("queued", "running")),
                    )
                    .values(status="cancelled", stage="cancelled", finished=utcnow())
                )
                db.commit()
        return status

    def stop(self) -> None:
        self._stopped = True
        self._stop_event.set()
        if self._app is not None:
            with contextlib.suppress(Exception):
                self._app.close()


# -- in a worker's job process -------------------------------------------------------------
def start_fanout(settings: Settings, report_id: str, owner: str) -> list[str]:
    """Claim report ``report_id`` and make one queued ``report_scans`` row per scan;
    returns their ids (to defer), or [] when the report was not queued."""
    from service.storage.models import ReportRow, ReportScanRow, utcnow

    with job_db(settings.url)() as db:
        row = claim_job(db, ReportRow, report_id, owner, "fanning out")
        if row is None:
            return []
        scans = row.request["scans"]
        # a retried fan-out starts afresh: the scans of an earlier attempt are dropped
        db.execute(delete(ReportScanRow).where(ReportScanRow.report_id == report_id))
        ids = [f"{report_id}-{row.attempts}-{i}" for i in range(len(scans))]
        now = utcnow()
        db.add_all(
            ReportScanRow(
                id=scan_id,
                report_id=report_id,
                idx=i,
                status="queued",
                stage="queued",
                progress=0.0,
                attempts=0,
                created=now,
            )
            for i, scan_id in enumerate(ids)
        )
        db.execute(
            update(ReportRow)
            .where(
                ReportRow.id == report_id,
                ReportRow.status == "running",
                ReportRow.owner == owner,
                ReportRow.attempts == row.attempts,
            )
            .values(scans_total=len(ids), scans_done=0, heartbeat=now)
        )
        db.commit()
    return ids


def mark_fanned_out(settings: Settings, report_id: str, owner: str) -> None:
    """All scan tasks deferred: from now on the report's liveness is its scans'."""
    from service.storage.models import ReportRow

    update_job(
        settings.url,
        ReportRow,
        report_id,
        stage=FANOUT_STAGE,
        heartbeat=_now(),
    )


def _now():
    from service.storage.models import utcnow

    return utcnow()


def run_report_scan(settings: Settings, scan_id: str, owner: str) -> tuple[str, str | None, bool]:
    """Analyse one scan of a fanned-out report; (status, report id, whether every scan of
    the report is now analysed). A scan that fails fails its report, with the reason."""
    from lfd_deburr.errors import InputError
    from lfd_deburr.reports.analysis import analyse_scan_safely, summary_to_bytes
    from service.storage.models import DatasetRow, ReportRow, ReportScanRow

    def load(db, scan):
        report = db.get(ReportRow, scan.report_id)
        if report is None or report.status != "running":
            raise LookupError(f"report {scan.report_id} is no longer running")
        request = dict(report.request)
        entry = request["scans"][scan.idx]
        return {"request": request, "entry": entry, "row": db.get(DatasetRow, entry["dataset_id"])}

    def work(job, blobs, scratch, progress):
        request, entry, row = job["request"], job["entry"], job["row"]
        if row is None:
            raise LookupError(f"dataset {entry['dataset_id']} was deleted before the report ran")
        ds = open_dataset(blobs, row, scratch)
        name = getattr(ds.manifest, "scan", None)
        if not name:
            raise ValueError(f"dataset {row.id} ({row.kind}) holds no scan")
        config = report_config(request)
        source = f"dataset '{row.name}' ({row.id})"
        status, value = analyse_scan_safely(str(ds.files[name]), entry["label"], config, source)
        if status != "ok":
            raise InputError(*value)
        # tagged with the scan's row: its blob is its own, removed with the report's end
        return {"result_sha256": blobs.put_bytes(summary_to_bytes(value, tag=scan_id))}

    status = run_job(settings, ReportScanRow, scan_id, "analysing scan", load, work, owner)
    return _part_done(settings, scan_id, status)


def _is_plot_row(row_id: str) -> bool:
    """Whether ``report_scans`` row ``row_id`` is a plot chunk (``<report>-<attempt>-p<k>``)."""
    return row_id.rsplit("-", 1)[-1].startswith("p")


def _part_done(settings: Settings, row_id: str, status: str) -> tuple[str, str | None, bool]:
    """After one ``report_scans`` row ran (status ``status``): a failed row fails its
    report, with the reason; a ready one moves the report's progress. Returns (status,
    report id, whether every row of that phase is now ready)."""
    from service.storage.models import ReportRow, ReportScanRow, utcnow

    with job_db(settings.url)() as db:
        part = db.get(ReportScanRow, row_id)
        if part is None:
            return status, None, False
        rid, phase = part.report_id, part.phase
        if status == "failed":  # the report fails with the row's reason
            db.execute(
                update(ReportRow)
                .where(ReportRow.id == rid, ReportRow.status == "running")
                .values(status="failed", error=part.error, finished=utcnow())
            )
            db.execute(
                update(ReportScanRow)
                .where(ReportScanRow.report_id == rid, ReportScanRow.status == "queued")
                .values(status="cancelled", stage="cancelled")
            )
            db.commit()
            return status, rid, False
        if status != "ready":
            return status, rid, False
        # counted, not incremented: a row counted twice, or a count lost with a dying
        # worker, is impossible; the count only grows
        counts = dict(
            db.execute(
                select(ReportScanRow.status, func.count())
                .where(ReportScanRow.report_id == rid, ReportScanRow.phase == phase)
                .group_by(ReportScanRow.status)
            ).all()
        )
        done = counts.get("ready", 0)
        report = db.get(ReportRow, rid)
        if phase == "analyse":
            total = report.scans_total
            db.execute(
                update(ReportRow)
                .where(
                    ReportRow.id == rid, ReportRow.status == "running", ReportRow.scans_done < done
                )
                .values(
                    scans_done=done,
                    progress=ANALYSE_SHARE * done / (total or 1),
                    heartbeat=utcnow(),
                )
            )
        else:
            total = sum(counts.values())
            progress = ANALYSE_SHARE + PLOT_SHARE * done / (total or 1)
            db.execute(
                update(ReportRow)
                .where(
                    ReportRow.id == rid,
                    ReportRow.status == "running",
                    ReportRow.stage == PLOT_STAGE,
                    ReportRow.progress < progress,
                )
                .values(progress=progress, heartbeat=utcnow())
            )
        db.commit()
        return status, rid, done >= total


def _part_shas(db, report_id: str, phase: str, lo: int = 0, hi: int | None = None) -> list:
    """Result blobs of the ready ``phase`` rows of a report with ``lo <= idx < hi``, by idx."""
    from service.storage.models import ReportScanRow

    stmt = select(ReportScanRow.result_sha256).where(
        ReportScanRow.report_id == report_id,
        ReportScanRow.phase == phase,
        ReportScanRow.status == "ready",
        ReportScanRow.idx >= lo,
    )
    if hi is not None:
        stmt = stmt.where(ReportScanRow.idx < hi)
    return list(db.scalars(stmt.order_by(ReportScanRow.idx)))


def plan_plots(settings: Settings, report_id: str) -> list[str]:
    """Every scan of report ``report_id`` analysed: its maps' common colour scales, then
    one queued ``plot`` row per chunk of ``report_plot_chunk`` scans; returns their ids
    (to defer), or [] when the report is not waiting for this (already planned, failed,
    cancelled). The scales, the stage change and the rows are one transaction, its
    ``UPDATE`` conditional on the stage: planned once, however often it is delivered."""
    from lfd_deburr.reports.analysis import summary_from_bytes
    from lfd_deburr.reports.batch import report_scales
    from service.storage.blobs import open_blob_store
    from service.storage.models import ReportRow, ReportScanRow, utcnow

    blobs = open_blob_store(settings)
    waiting = (
        ReportRow.id == report_id,
        ReportRow.status == "running",
        ReportRow.stage == FANOUT_STAGE,
        ReportRow.scans_done >= ReportRow.scans_total,
    )
    with job_db(settings.url)() as db:
        attempt = db.scalar(select(ReportRow.attempts).where(*waiting))
        if attempt is None:
            return []
        shas = _part_shas(db, report_id, "analyse")
    # the maps need only the summaries' grids; small, read once here
    scales = report_scales([summary_from_bytes(blobs.read(sha)) for sha in shas])
    chunk = settings.report_plot_chunk
    n_chunks = -(-len(shas) // chunk)
    # chunks 0 … n−1 of the scans' maps, and chunk n: the two figures overlaying every scan
    ids = [f"{report_id}-{attempt}-p{k}" for k in range(n_chunks + 1)]
    with job_db(settings.url)() as db:
        planned = db.execute(
            update(ReportRow)
            .where(*waiting, ReportRow.attempts == attempt)
            .values(
                stage=PLOT_STAGE,
                plot_plan={"scales": scales.to_dict(), "chunk": chunk, "chunks": n_chunks},
                progress=ANALYSE_SHARE,
                heartbeat=utcnow(),
            )
        )
        if not planned.rowcount:
            db.rollback()
            return []
        now = utcnow()
        db.add_all(
            ReportScanRow(
                id=plot_id,
                report_id=report_id,
                idx=k,
                phase="plot",
                status="queued",
                stage="queued",
                progress=0.0,
                attempts=0,
                created=now,
            )
            for k, plot_id in enumerate(ids)
        )
        db.commit()
    return ids[-1:] + ids[:-1]  # the longest task first: it ends with the maps


def run_report_plot(settings: Settings, plot_id: str, owner: str) -> tuple[str, str | None, bool]:
    """Draw the maps of one chunk of a fanned-out report's scans on the report's common
    scales (:func:`lfd_deburr.reports.batch.render_scan_plots`), or (the last chunk) the
    figures overlaying every scan (:func:`~lfd_deburr.reports.batch.render_overlays`);
    (status, report id, whether every chunk is now drawn)."""
    from lfd_deburr.reports.analysis import summary_from_bytes
    from lfd_deburr.reports.batch import (
        ReportScales,
        figures_to_bytes,
        plots_to_bytes,
        render_overlays,
        render_scan_plots,
    )
    from service.storage.models import ReportRow, ReportScanRow

    def load(db, part):
        report = db.get(ReportRow, part.report_id)
        if report is None or report.status != "running" or report.stage != PLOT_STAGE:
            raise LookupError(f"report {part.report_id} is no longer plotting")
        plan = dict(report.plot_plan)
        overlays = part.idx == plan["chunks"]
        lo, hi = (
            (0, None) if overlays else (part.idx * plan["chunk"], (part.idx + 1) * plan["chunk"])
        )
        return {
            "scales": ReportScales(**plan["scales"]),
            "overlays": overlays,
            "shas": _part_shas(db, part.report_id, "analyse", lo, hi),
        }

    def work(job, blobs, scratch, progress):
        summaries = (summary_from_bytes(blobs.read(sha)) for sha in job["shas"])
        if job["overlays"]:
            figures = vars(render_overlays(list(summaries)))
            return {"result_sha256": blobs.put_bytes(figures_to_bytes(figures, tag=plot_id))}
        plots = []
        for i, summary in enumerate(summaries):
            plots.append(render_scan_plots(summary, job["scales"]))
            progress("plotting scans", (i + 1) / len(job["shas"]))
        return {"result_sha256": blobs.put_bytes(plots_to_bytes(plots, tag=plot_id))}

    status = run_job(settings, ReportScanRow, plot_id, "plotting scans", load, work, owner)
    return _part_done(settings, plot_id, status)


def _claim_report_write(settings: Settings, report_id: str, owner: str):
    """Claim the writing of report ``report_id`` with one conditional ``UPDATE`` (stage
    plotting → writing, every plot chunk drawn); None if another run has it or it is not
    waiting for this, else what the writing needs of its row: (claim, attempt log,
    request, common scales, analyses' blobs, plot chunks' blobs)."""
    from sqlalchemy import exists

    from lfd_deburr.reports.batch import ReportScales
    from service.storage.models import ReportRow, ReportScanRow, utcnow

    undrawn = exists().where(
        ReportScanRow.report_id == report_id,
        ReportScanRow.phase == "plot",
        ReportScanRow.status != "ready",
    )
    with job_db(settings.url)() as db:
        claimed = db.execute(
            update(ReportRow)
            .where(
                ReportRow.id == report_id,
                ReportRow.status == "running",
                ReportRow.stage == PLOT_STAGE,
                ~undrawn,
            )
            .values(stage="writing report", owner=owner, heartbeat=utcnow(), worker_pid=os.getpid())
        )
        db.commit()
        if not claimed.rowcount:
            return None
        report = db.get(ReportRow, report_id, populate_existing=True)
        return (
            (owner, report.attempts),
            list(report.attempt_log or []),
            dict(report.request),
            ReportScales(**report.plot_plan["scales"]),
            _part_shas(db, report_id, "analyse"),
            _part_shas(db, report_id, "plot"),
        )


def _write_report_files(blobs, request: dict, scales, shas, plot_shas, out) -> dict[str, str]:
    """Write the report into folder ``out`` from its analyses' and plot chunks' blobs (the
    overlays are the last chunk); returns the blobs of its JSON, CSV and HTML by suffix."""
    from lfd_deburr.reports.analysis import summary_from_bytes
    from lfd_deburr.reports.batch import (
        ReportOverlays,
        figures_from_bytes,
        plots_from_bytes,
        write_report,
    )

    summaries = [summary_from_bytes(blobs.read(sha)) for sha in shas]
    *chunks, overlays = plot_shas  # by chunk number: the overlays are the last
    plots = [p for sha in chunks for p in plots_from_bytes(blobs.read(sha))]
    overlays = ReportOverlays(**figures_from_bytes(blobs.read(overlays)))
    write_report(
        summaries,
        out,
        report_config(request),
        title=request.get("title", ""),
        scales=scales,
        plots=plots,
        overlays=overlays,
        baseline=request.get("baseline"),
        dataset_ids=[s["dataset_id"] for s in request["scans"]],
    )
    return {ext: blobs.put_file(out / f"report.{ext}")[0] for ext in ("json", "csv", "html")}


def run_report_write(settings: Settings, report_id: str, owner: str) -> str:
    """Write the report of a fanned-out report whose scans are all analysed and drawn:
    claimed with one conditional ``UPDATE`` (stage plotting → writing), so it runs once."""
    import shutil
    import tempfile
    from pathlib import Path

    from service.jobs import Heartbeat, _record_failure
    from service.storage.blobs import open_blob_store
    from service.storage.models import ReportRow, utcnow

    url = settings.url
    blobs = open_blob_store(settings)
    claimed = _claim_report_write(settings, report_id, owner)
    if claimed is None:
        return "skipped"
    claim, attempt_log, request, scales, shas, plot_shas = claimed
    settings.scratch_dir.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix=f"reports-{report_id}-", dir=settings.scratch_dir))
    try:
        with Heartbeat(
            url,
            ReportRow,
            report_id,
            settings.job_heartbeat_s,
            settings.job_cancel_poll_s,
            scratch,
            claim,
        ):
            files = _write_report_files(blobs, request, scales, shas, plot_shas, scratch / "report")
        ok = update_job(
            url,
            ReportRow,
            report_id,
            claim=claim,
            status="ready",
            progress=1.0,
            stage="done",
            finished=utcnow(),
            json_sha256=files["json"],
            csv_sha256=files["csv"],
            html_sha256=files["html"],
            attempt_log=log_outcome(attempt_log, claim[1], "ready"),
            then=announce_ready(settings, "reports"),
        )
        for sha in set(shas) | set(plot_shas):  # the analyses and maps were scaffolding
            blobs.delete(sha)
        return "ready" if ok else "skipped"
    except Exception as exc:
        log.exception("report %s: writing failed", report_id)
        error = error_text(exc)[:4000]
        shutil.rmtree(scratch, ignore_errors=True)  # room for the failure's write (a full disk)
        _record_failure(
            url, ReportRow, report_id, claim=claim, status="failed", error=error, finished=utcnow()
        )
        return "failed"
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


# -- the worker process ---------------------------------------------------------------------
def _slot_init(json_logs: bool, level: str, *args) -> None:
    """A job process: the worker's logging (to the same output), then
    :func:`service.jobs.worker_init`."""
    from service.logs import configure_logging

    configure_logging(json_logs, level)
    worker_init(*args)


class _Slots:
    """``n`` job processes, each a one-process pool of its own: a job that ends its process
    (cancelled, killed, out of memory) costs a new process for that slot only."""

    def __init__(self, settings: Settings, n: int):
        self.settings = settings
        self.pools: list[ProcessPoolExecutor | None] = [None] * n
        self.free: asyncio.Queue[int] = asyncio.Queue()
        for i in range(n):
            self.free.put_nowait(i)

    def _pool(self, i: int) -> ProcessPoolExecutor:
        if self.pools[i] is None:
            s = self.settings
            ctx = multiprocessing.get_context("spawn")
            with spawn_env(s.job_blas_threads):
                self.pools[i] = ProcessPoolExecutor(
                    max_workers=1,
                    mp_context=ctx,
                    initializer=_slot_init,
                    initargs=(
                        s.json_logs,
                        logging.getLevelName(logging.getLogger().level),
                        os.getpid(),
                        s.job_blas_threads,
                        (s.job_nice, s.job_sched_idle),
                        s.worker_cpus,
                        None,
                        s.url,
                    ),
                )
                self.pools[i].submit(os.getpid).result()  # started and warm
        return self.pools[i]

    def warm(self) -> None:
        for i in range(len(self.pools)):
            self._pool(i)

    def pids(self) -> list[int]:
        out = []
        for pool in self.pools:
            out += [p.pid for p in pool_workers(pool) if p.is_alive()]
        return out

    async def run(self, fn, *args):
        i = await self.free.get()
        try:
            pool = await asyncio.to_thread(self._pool, i)
            try:
                return await asyncio.get_running_loop().run_in_executor(pool, fn, *args)
            except BrokenProcessPool:
                self.pools[i] = None
                with contextlib.suppress(Exception):
                    pool.shutdown(wait=False, cancel_futures=True)
                raise
        finally:
            self.free.put_nowait(i)

    def stop(self) -> None:
        for pool in self.pools:
            if pool is not None:
                procs = pool_workers(pool)
                pool.shutdown(wait=False, cancel_futures=True)
                for p in procs:
                    with contextlib.suppress(Exception):
                        p.terminate()


class _State:
    """What :meth:`JobPool.sweep` and :meth:`JobPool.start` need of an app state."""

    def __init__(self, settings: Settings):
        self.db = job_db(settings.url)
        self.keys = None


def _hold_lock_on_register(app, liveness: Liveness) -> None:
    """Make the procrastinate worker's registration also take its advisory lock, so the
    lock is held before the worker fetches its first task."""
    register_queue_worker = app.job_manager.register_worker

    async def register_and_hold() -> int:
        worker_id = await register_queue_worker()
        await asyncio.to_thread(liveness.hold, queue_worker_lock_key(worker_id))
        return worker_id

    app.job_manager.register_worker = register_and_hold


def _register_tasks(app, settings: Settings, slots: _Slots, jobs: QueueJobs, state: _State) -> None:
    """The worker's tasks (:data:`TASKS`) on procrastinate app ``app``: each job runs in
    one of ``slots``; a job whose process died under it is given another attempt."""
    import procrastinate

    owner = jobs.owner
    # a task that raised (the database away a moment) runs again: the claim makes that safe
    retry = procrastinate.RetryStrategy(max_attempts=5, wait=2)

    async def lost(table, job_id: str, exc: BaseException) -> None:
        """The job's process died under it: another attempt, if the claim was ours."""

        def recover():
            with state.db() as db:
                row = db.get(table, job_id, populate_existing=True)
                if row is not None and row.status == "running" and row.owner == owner:
                    jobs.recover(db, table, row, DIED_REASON.format(exc=exc))

        await asyncio.to_thread(recover)

    @app.task(name="lfd.train", queue="train", retry=retry)
    async def train(job_id: str) -> None:
        from service.storage.models import ModelRow

        try:
            await slots.run(run_training, settings, job_id, owner)
        except BrokenProcessPool as exc:
            await lost(ModelRow, job_id, exc)

    @app.task(name="lfd.report", queue="report", retry=retry)
    async def report(job_id: str) -> None:
        ids = await asyncio.to_thread(start_fanout, settings, job_id, owner)
        if ids:
            await asyncio.to_thread(
                lambda: jobs._deferrer("lfd.report_scan").batch_defer(
                    *({"scan_id": i} for i in ids)
                )
            )
            await asyncio.to_thread(mark_fanned_out, settings, job_id, owner)

    @app.task(name="lfd.report_scan", queue="report", retry=retry)
    async def report_scan(scan_id: str) -> None:
        from service.storage.models import ReportScanRow

        try:
            _status, rid, complete = await slots.run(run_report_scan, settings, scan_id, owner)
        except BrokenProcessPool as exc:
            await lost(ReportScanRow, scan_id, exc)
            return
        if complete:
            await asyncio.to_thread(jobs.defer, "lfd.report_aggregate", report_id=rid)

    @app.task(name="lfd.report_aggregate", queue="report", retry=retry)
    async def report_aggregate(report_id: str) -> None:
        # small (the scales of N grids): in the worker's own process, like the fan-out
        ids = await asyncio.to_thread(plan_plots, settings, report_id)
        if ids:
            await asyncio.to_thread(
                lambda: jobs._deferrer("lfd.report_plot").batch_defer(
                    *({"plot_id": i} for i in ids)
                )
            )

    @app.task(name="lfd.report_plot", queue="report", retry=retry)
    async def report_plot(plot_id: str) -> None:
        from service.storage.models import ReportScanRow

        try:
            _status, rid, complete = await slots.run(run_report_plot, settings, plot_id, owner)
        except BrokenProcessPool as exc:
            await lost(ReportScanRow, plot_id, exc)
            return
        if complete:
            await asyncio.to_thread(jobs.defer, "lfd.report_write", report_id=rid)

    @app.task(name="lfd.report_write", queue="report", retry=retry)
    async def report_write(report_id: str) -> None:
        from service.storage.models import ReportRow

        try:
            await slots.run(run_report_write, settings, report_id, owner)
        except BrokenProcessPool as exc:
            await lost(ReportRow, report_id, exc)


async def _housekeeping(
    settings: Settings, liveness: Liveness, jobs: QueueJobs, state: _State
) -> None:
    """Forever, every quarter lease (0.2 to 10 s): keep the worker's locks, beat in the
    ``instances`` table and sweep lost workers' jobs; a failed round is logged."""
    from service.cluster import beat

    period = max(0.2, min(10.0, settings.job_lease_s / 4))
    while True:
        try:
            await asyncio.to_thread(liveness.keep)
            await asyncio.to_thread(beat, state, jobs.owner)
            await asyncio.to_thread(jobs.sweep, state)
        except Exception:
            log.warning("worker housekeeping failed", exc_info=True)
        await asyncio.sleep(period)


async def _work(
    app,
    settings: Settings,
    slots: _Slots,
    jobs: QueueJobs,
    liveness: Liveness,
    state: _State,
    *,
    queues: list[str],
    concurrency: int,
) -> None:
    """Warm the job processes, register the worker, then take tasks until SIGTERM/SIGINT;
    everything the worker holds is let go at the end."""
    from service.cluster import register

    owner = jobs.owner
    await asyncio.to_thread(slots.warm)
    await asyncio.to_thread(register, state, settings, owner, "worker", None)
    await asyncio.to_thread(jobs.start, state)
    log.info("worker %s ready: queues %s, concurrency %d", owner, ",".join(queues), concurrency)
    keeper = asyncio.create_task(_housekeeping(settings, liveness, jobs, state))
    try:
        async with app.open_async():
            await app.run_worker_async(
                queues=queues,
                concurrency=concurrency + 1,  # a fan-out starter never waits for a slot
                name=owner,
                install_signal_handlers=True,
                update_heartbeat_interval=max(1.0, settings.job_heartbeat_s),
                stalled_worker_timeout=settings.job_lease_s,
                delete_jobs="successful",
                # SIGTERM: running jobs get this long to end; then their processes stop
                # and their leases bring them back elsewhere
                shutdown_graceful_timeout=30.0,
            )
    finally:
        keeper.cancel()
        slots.stop()
        jobs.stop()
        liveness.close()


def run_worker(settings: Settings, queues: list[str], concurrency: int) -> None:
    """Run a worker until SIGTERM/SIGINT: ``concurrency`` job processes taking tasks of
    ``queues`` (``train``, ``report``); it also sweeps lost workers' jobs and registers
    itself in the ``instances`` table."""
    import procrastinate

    from service.storage import make_engine, migrate

    engine = make_engine(settings.url)
    migrate(engine)
    engine.dispose()
    settings.scratch_dir.mkdir(parents=True, exist_ok=True)
    slots = _Slots(settings, concurrency)
    jobs = QueueJobs(settings, owns_jobs=True, pids=slots.pids)
    state = _State(settings)
    liveness = Liveness(settings.url)
    liveness.hold(run_lock_key(jobs.owner))  # before any claim: a restart of this name sees it
    app = procrastinate.App(
        connector=procrastinate.PsycopgConnector(conninfo=conninfo(settings.url))
    )
    _hold_lock_on_register(app, liveness)
    _register_tasks(app, settings, slots, jobs, state)
    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(
            _work(
                app, settings, slots, jobs, liveness, state, queues=queues, concurrency=concurrency
            )
        )
