"""Training and report jobs, run off the request path in a pool of worker *processes*.

Processes, not threads: fitting (scikit-learn, NumPy) and scan analysis (Open3D) hold the
GIL for long stretches, and the event loop that answers 1 kHz correction sessions must not
wait for them. Workers are started with ``spawn`` (Open3D/BLAS threads do not survive a
fork) and kept for the server's life.

Job state lives in the database (``models`` and ``reports`` rows: status queued / running /
ready / failed, stage, progress 0–1, error), written by the worker itself, so it survives
polling, the worker and the server. At start-up a job a dead server left ``running`` is
failed with a reason, and ``queued`` jobs are submitted again.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import shutil
import tempfile
import threading
import time
import traceback
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

from sqlalchemy import select

from service.settings import Settings

__all__ = ["JobPool", "run_training", "run_report", "RESTART_REASON"]

log = logging.getLogger("service")

RESTART_REASON = "the server stopped while this job was running; submit it again"

_WORKER_ENGINES: dict[str, object] = {}


# -- in the worker process -----------------------------------------------------------------
def _db(url: str):
    from service.storage.db import make_engine, make_sessionmaker

    if url not in _WORKER_ENGINES:
        _WORKER_ENGINES[url] = make_sessionmaker(make_engine(url))
    return _WORKER_ENGINES[url]


def _update(url: str, table, row_id: str, only_if_running: bool = True, **values) -> None:
    """Write job fields; skipped once the row is no longer running (e.g. a restarted server
    failed it: an orphaned worker's late result must not overwrite that)."""
    with _db(url)() as db:
        row = db.get(table, row_id)
        if row is None or (only_if_running and row.status != "running"):
            return
        for k, v in values.items():
            setattr(row, k, v)
        db.commit()


class _Progress:
    """Throttled progress writer: at most one database write per ``period`` (s)."""

    def __init__(self, url, table, row_id, period=0.25):
        self.url, self.table, self.row_id, self.period = url, table, row_id, period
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
        _update(self.url, self.table, self.row_id, stage=str(stage)[:64], progress=fraction)


def _error_text(exc: BaseException) -> str:
    from lfd_deburr.errors import InputError

    if isinstance(exc, InputError):
        return f"{exc.field}: {exc.message}"
    return f"{type(exc).__name__}: {exc}"


def _open_dataset(blobs, row, work: Path):
    """Extract a stored dataset bundle into ``work`` and read it."""
    from lfd_deburr.training.datasets import read_dataset, safe_extract_zip

    dest = work / row.id
    safe_extract_zip(blobs.path(row.blob_sha256), dest)
    return read_dataset(dest)


def _train_skill(datasets, rows, ids, config, calibration, progress) -> dict:
    """The human-skill DMP of demonstration ``datasets`` (``lfd-deburr/skill@1`` artifact)."""
    from lfd_deburr.skills import train_skill

    refs = [{"id": i, "sha256": rows[i].sha256, "name": rows[i].name} for i in ids]
    return train_skill(datasets, config, dataset_refs=refs, progress=progress,
                       calibration=calibration)


def _run_job(settings: Settings, row_type, job_id: str, stage: str, load, work) -> str:
    """Claim a queued job row, run it, record ``ready`` (with ``work``'s fields) or why it
    failed; returns the final status (``skipped`` when the row is gone or not queued).

    ``load(db, row)`` reads what the job needs while the row is claimed (plain values);
    ``work(loaded, blobs, scratch, progress)`` does the job in a scratch directory (removed
    afterwards) and returns the row fields to store.
    """
    from service.storage.blobs import BlobStore
    from service.storage.models import utcnow

    url = settings.url
    what = row_type.__tablename__
    scratch = Path(tempfile.mkdtemp(prefix=f"{what}-{job_id}-", dir=settings.scratch_dir))
    try:
        with _db(url)() as db:
            row = db.get(row_type, job_id)
            if row is None or row.status != "queued":
                return "skipped"
            row.status, row.started, row.stage = "running", utcnow(), stage
            db.commit()
            loaded = load(db, row)
        fields = work(loaded, BlobStore(settings.blob_dir), scratch,
                      _Progress(url, row_type, job_id))
        _update(url, row_type, job_id, status="ready", progress=1.0, stage="done",
                finished=utcnow(), **fields)
        return "ready"
    except BaseException as exc:  # noqa: BLE001 - a failed job says why
        log.info("%s %s failed: %s", what, job_id, traceback.format_exc())
        _update(url, row_type, job_id, status="failed", error=_error_text(exc)[:4000],
                finished=utcnow())
        return "failed"
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def _datasets_by_id(db, ids) -> dict:
    from service.storage.models import DatasetRow

    return {r.id: r for r in db.scalars(select(DatasetRow).where(DatasetRow.id.in_(ids)))}


def run_training(settings: Settings, model_id: str) -> str:
    """Train model ``model_id`` (a ``models`` row) of its kind; returns its final status.

    Kind ``compensation``: :func:`lfd_deburr.training.fitting.train`; kind ``skill``:
    :func:`lfd_deburr.skills.train_skill`.
    """
    from service.storage.models import ModelRow

    def load(db, model):
        return {"rows": _datasets_by_id(db, model.dataset_ids), "ids": list(model.dataset_ids),
                "config": dict(model.config), "calibration": model.calibration,
                "kind": model.kind or "compensation"}

    def work(job, blobs, scratch, progress):
        rows, ids = job["rows"], job["ids"]
        missing = [i for i in ids if i not in rows]
        if missing:
            raise LookupError(f"dataset {missing[0]} was deleted before training started")
        datasets = [_open_dataset(blobs, rows[i], scratch) for i in ids]
        if job["kind"] == "skill":
            artifact = _train_skill(datasets, rows, ids, job["config"], job["calibration"],
                                    progress)
        else:
            from lfd_deburr.training.fitting import train

            artifact = train(datasets, job["config"], progress=progress, dataset_ids=ids,
                             calibration=job["calibration"])
        text = json.dumps(artifact, sort_keys=True, allow_nan=False).encode()
        return {"artifact_sha256": blobs.put_bytes(text),
                "metrics": artifact.get("metrics", {})}

    return _run_job(settings, ModelRow, model_id, "loading datasets", load, work)


def run_report(settings: Settings, report_id: str) -> str:
    """Build report ``report_id`` (a ``reports`` row); returns its final status."""
    from lfd_deburr.reports import AnalysisConfig, build_report
    from service.storage.models import ReportRow

    def load(db, report):
        request = dict(report.request)
        return {"request": request,
                "rows": _datasets_by_id(db, [s["dataset_id"] for s in request["scans"]])}

    def work(job, blobs, scratch, progress):
        request, rows = job["request"], job["rows"]
        scans = []
        for i, scan in enumerate(request["scans"]):
            row = rows.get(scan["dataset_id"])
            if row is None:
                raise LookupError(f"dataset {scan['dataset_id']} was deleted before the report ran")
            ds = _open_dataset(blobs, row, scratch / f"s{i}")
            name = getattr(ds.manifest, "scan", None)
            if not name:
                raise ValueError(f"dataset {row.id} ({row.kind}) holds no scan")
            scans.append((scan["label"], ds.files[name]))
        done = []

        def on_done(label):
            done.append(label)
            progress("analysing scans", 0.9 * len(done) / len(scans))

        out = scratch / "report"
        build_report(scans, out, AnalysisConfig(reference=request.get("reference")
                                                or {"type": "plane", "z": 0.0}),
                     title=request.get("title", ""), workers=1, on_scan_done=on_done)
        shas = {ext: blobs.put_file(out / f"report.{ext}")[0] for ext in ("json", "csv", "html")}
        return {"json_sha256": shas["json"], "csv_sha256": shas["csv"],
                "html_sha256": shas["html"]}

    return _run_job(settings, ReportRow, report_id, "loading scans", load, work)


def _watch_parent(parent_pid: int) -> None:
    """Exit this worker soon after the server process is gone (even after SIGKILL)."""
    while True:
        time.sleep(0.5)
        if os.getppid() != parent_pid:
            os._exit(3)


def _worker_init(parent_pid: int) -> None:
    threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True,
                     name="lfd-parent-watch").start()
    _warm_up()


def _warm_up() -> None:
    """Import the heavy libraries once per worker, so the first job does not pay for it."""
    import lfd_deburr.reports.analysis  # noqa: F401
    import lfd_deburr.training.datasets  # noqa: F401
    try:
        import lfd_deburr.skills  # noqa: F401
        import lfd_deburr.training.fitting  # noqa: F401
    except ImportError:
        pass


# -- in the server process -----------------------------------------------------------------
class JobPool:
    """The worker pool and the bookkeeping of submitted jobs.

    Parameters
    ----------
    settings : Settings
        ``job_workers`` processes; the database URL and data directory the workers use.
    """

    def __init__(self, settings: Settings):
        self.settings = settings
        self._pool: ProcessPoolExecutor | None = None
        self._lock = threading.Lock()
        self._stopped = False

    def _executor(self) -> ProcessPoolExecutor:
        with self._lock:
            if self._pool is None:
                ctx = multiprocessing.get_context("spawn")
                self._pool = ProcessPoolExecutor(max_workers=self.settings.job_workers,
                                                 mp_context=ctx, initializer=_worker_init,
                                                 initargs=(os.getpid(),))
            return self._pool

    def start(self, state) -> None:
        """Recover after a restart: fail jobs left running, resubmit queued ones."""
        from service.storage.models import ModelRow, ReportRow, utcnow

        with state.db() as db:
            queued = []
            for table, kind in ((ModelRow, "train"), (ReportRow, "report")):
                for row in db.scalars(select(table).where(table.status == "running")):
                    row.status, row.error, row.finished = "failed", RESTART_REASON, utcnow()
                queued += [(kind, row.id) for row in
                           db.scalars(select(table).where(table.status == "queued"))]
            db.commit()
        for kind, job_id in queued:
            self.submit(kind, job_id)

    def submit(self, kind: str, job_id: str) -> None:
        """Queue a ``"train"`` or ``"report"`` job for row ``job_id``."""
        if self._stopped:
            return
        fn = run_training if kind == "train" else run_report
        try:
            future = self._executor().submit(fn, self.settings, job_id)
        except (BrokenProcessPool, RuntimeError):
            with self._lock:
                self._pool = None
            future = self._executor().submit(fn, self.settings, job_id)
        future.add_done_callback(lambda f: self._done(kind, job_id, f))

    def _done(self, kind: str, job_id: str, future) -> None:
        if future.cancelled():  # stopped before it ran: still queued, resubmitted on restart
            return
        exc = future.exception()
        if exc is None:
            return
        # the worker died (killed, out of memory): it could not write its own failure
        from service.storage.models import ModelRow, ReportRow, utcnow
        from service.storage.db import make_engine, make_sessionmaker

        if isinstance(exc, BrokenProcessPool):
            with self._lock:
                self._pool = None
        reason = RESTART_REASON if self._stopped else f"the worker process died ({exc})"
        table = ModelRow if kind == "train" else ReportRow
        try:
            engine = make_engine(self.settings.url)
            with make_sessionmaker(engine)() as db:
                row = db.get(table, job_id)
                statuses = ("running",) if self._stopped else ("queued", "running")
                if row is not None and row.status in statuses:
                    row.status, row.error, row.finished = "failed", reason, utcnow()
                    db.commit()
            engine.dispose()
        except Exception:
            log.exception("recording the failure of job %s", job_id)

    def stop(self) -> None:
        """Stop the pool (running jobs are abandoned; a restart fails them with a reason)."""
        self._stopped = True
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is None:
            return
        # A running fit can take minutes; do not wait for it. Terminate the workers (the
        # executor has no public way to), then let the executor tidy up.
        processes = list(getattr(pool, "_processes", {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for process in processes:
            if process.is_alive():
                process.terminate()
        for process in processes:
            process.join(timeout=5)
