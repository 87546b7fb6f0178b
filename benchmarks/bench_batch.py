"""Batch report fan-out: one report of N scans (200 by default) run by 1 and then by 2
``lfd-deburr worker`` processes on PostgreSQL, in one run; prints scans/s and the speed-up.

    python benchmarks/bench_batch.py [--scans 200] [--workers 1,2]

Needs the PostgreSQL on 127.0.0.1:5432 (trust auth; a database of its own is created and
dropped). The scans are the sample datasets' scans, repeated under distinct labels. Each
worker runs one job process (``--concurrency 1``). Phases: the scan phase (first scan
claimed → last scan analysed, one task per scan), the plot phase (first plot chunk claimed →
last drawn: each scan's deviation map on the common colour scale, ``report_plot_chunk``
scans per task), then one task draws the two overlay figures and writes JSON/CSV/HTML; the
end-to-end time is submit → ready.
"""

from __future__ import annotations

import argparse
import datetime as dt
import io
import os
import secrets
import signal
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SAMPLES = ROOT / "data" / "samples"
NAMES = ("straight-450", "ramp-450", "ramped-450", "sinusoidal-400", "trapezoidal-450")
ADMIN = "postgresql+psycopg://postgres@127.0.0.1:5432/test"


def _pg(sql: str) -> None:
    import psycopg

    with psycopg.connect(
        "host=127.0.0.1 port=5432 user=postgres dbname=test", autocommit=True
    ) as c:
        c.execute(sql)


def _zip(folder: Path) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for p in sorted(folder.iterdir()):
            zf.write(p, p.name)
    return buf.getvalue()


def _datasets(db, blobs) -> list[str]:
    import hashlib

    from service.storage.models import DatasetRow

    ids = []
    with db() as s:
        for name in NAMES:
            data = _zip(SAMPLES / name)
            sha = blobs.put_bytes(data)
            row = DatasetRow(
                id="ds_" + secrets.token_hex(8),
                sha256=hashlib.sha256(data + name.encode()).hexdigest(),
                kind="deflection",
                name=name,
                summary={},
                blob_sha256=sha,
                size=len(data),
            )
            s.add(row)
            ids.append(row.id)
        s.commit()
    return ids


def _start_workers(n: int, url: str, data: Path, log_dir: Path) -> list:
    env = dict(os.environ, LFD_JOB_SCHED_IDLE="0", LFD_JOB_LEASE_S="30")
    procs = []
    for i in range(n):
        log = open(log_dir / f"bench-worker-{n}-{i}.log", "wb")
        procs.append(
            subprocess.Popen(
                [
                    sys.executable,
                    "-c",
                    "from lfd_app.cli import main; main()",
                    "worker",
                    "--concurrency",
                    "1",
                    "--database-url",
                    url,
                    "--data-dir",
                    str(data),
                    "--name",
                    f"bench-{n}-{i}",
                    "--log-level",
                    "warning",
                ],
                env=env,
                cwd=ROOT,
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        )
    return procs


def _wait_workers(db, n: int, since: dt.datetime, timeout: float = 300.0) -> None:
    from sqlalchemy import func, select

    from service.storage.models import InstanceRow

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with db() as s:
            got = s.scalar(
                select(func.count()).where(
                    InstanceRow.role == "worker", InstanceRow.started >= since
                )
            )
        if got >= n:
            return
        time.sleep(0.2)
    raise TimeoutError("workers did not start")


def run(n_scans: int, worker_counts: list[int]) -> dict[int, dict]:
    from sqlalchemy import func, select

    from service.settings import Settings
    from service.storage import make_engine, make_sessionmaker, migrate
    from service.storage.blobs import open_blob_store
    from service.storage.models import ReportRow, ReportScanRow
    from service.taskqueue import QueueJobs

    name = "lfd_bench_" + secrets.token_hex(4)
    _pg(f"CREATE DATABASE {name}")
    url = f"postgresql+psycopg://postgres@127.0.0.1:5432/{name}"
    tmp = Path(tempfile.mkdtemp(prefix="bench-batch-"))
    data = tmp / "data"
    results = {}
    engine = make_engine(url)
    try:
        migrate(engine)
        db = make_sessionmaker(engine)
        settings = Settings(data_dir=data, database_url=url, job_backend="procrastinate")
        ids = _datasets(db, open_blob_store(settings))
        jobs = QueueJobs(settings)
        for n in worker_counts:
            since = dt.datetime.now(dt.UTC)
            procs = _start_workers(n, url, data, tmp)
            try:
                _wait_workers(db, n, since)
                request = {
                    "scans": [
                        {"dataset_id": ids[i % len(ids)], "label": f"s{i:03d}"}
                        for i in range(n_scans)
                    ],
                    "reference": {"type": "plane", "z": 0.0},
                    "title": f"bench {n_scans} scans",
                    "tolerances": None,
                    "strict": False,
                }
                rid = "rp_" + secrets.token_hex(8)
                with db() as s:
                    s.add(ReportRow(id=rid, request=request, status="queued", stage="queued"))
                    s.commit()
                t0 = time.monotonic()
                jobs.submit("report", rid)
                while True:
                    with db() as s:
                        row = s.get(ReportRow, rid, populate_existing=True)
                    if row.status in ("ready", "failed", "cancelled"):
                        break
                    time.sleep(0.2)
                total = time.monotonic() - t0
                if row.status != "ready":
                    raise RuntimeError(f"report {row.status}: {row.error}")
                span, owners = {}, {}
                with db() as s:
                    for phase in ("analyse", "plot"):
                        where = (ReportScanRow.report_id == rid, ReportScanRow.phase == phase)
                        first, last = s.execute(
                            select(
                                func.min(ReportScanRow.started), func.max(ReportScanRow.finished)
                            ).where(*where)
                        ).one()
                        span[phase] = (last - first).total_seconds()
                        owners[phase] = s.scalar(
                            select(func.count(func.distinct(ReportScanRow.owner))).where(*where)
                        )
                    written = s.get(ReportRow, rid)
                write_s = (written.finished - last).total_seconds()
                results[n] = {
                    "total_s": total,
                    "scan_s": span["analyse"],
                    "plot_s": span["plot"],
                    "write_s": write_s,
                    "scans_per_s": n_scans / span["analyse"],
                    "end_to_end_scans_per_s": n_scans / total,
                    "workers_used": owners["analyse"],
                }
                r = results[n]
                print(
                    f"{n} worker(s): {n_scans} scans analysed in {span['analyse']:.1f} s "
                    f"({r['scans_per_s']:.2f} scans/s; {owners['analyse']} worker(s) took "
                    f"scans); plots {span['plot']:.1f} s ({owners['plot']} worker(s)); "
                    f"last plot → written {write_s:.1f} s; end to end {total:.1f} s "
                    f"({r['end_to_end_scans_per_s']:.2f} scans/s; load average "
                    f"{os.getloadavg()[0]:.1f})",
                    flush=True,
                )
            finally:
                for p in procs:
                    p.send_signal(signal.SIGTERM)
                for p in procs:
                    try:
                        p.wait(timeout=30)
                    except subprocess.TimeoutExpired:
                        p.kill()
        jobs.stop()
    finally:
        engine.dispose()
        _pg(f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")
    if 1 in results:
        for n, r in results.items():
            if n != 1:
                print(
                    f"speed-up {n} vs 1 worker: scan phase "
                    f"{results[1]['scan_s'] / r['scan_s']:.2f}x, plot phase "
                    f"{results[1]['plot_s'] / r['plot_s']:.2f}x, end to end "
                    f"{results[1]['total_s'] / r['total_s']:.2f}x "
                    f"(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs)"
                )
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=200)
    parser.add_argument("--workers", default="1,2", help="worker counts to run, e.g. 1,2")
    args = parser.parse_args()
    run(args.scans, [int(x) for x in args.workers.split(",")])


if __name__ == "__main__":
    main()
