"""What a lost worker leaves of a fanned-out report's plot phase, finished by the sweep
(real PostgreSQL, a schema of its own; no worker runs, so the tasks the sweep defers stay
in procrastinate's table to be read): all chunks drawn but the writer never deferred → it
is deferred; chunks queued but never deferred → deferred again; a failed chunk → the
report fails with its reason. A report whose heartbeat is within the lease is left alone."""

from __future__ import annotations

import datetime as dt
import secrets

import pytest
from service_support import drop_schema, new_pg_schema, postgres_available

pytestmark = pytest.mark.postgres


@pytest.fixture
def store(tmp_path):
    if not postgres_available():
        pytest.skip("no PostgreSQL on 127.0.0.1:5432")
    from service.settings import Settings
    from service.storage import make_engine, make_sessionmaker, migrate
    from service.taskqueue import QueueJobs

    url, schema = new_pg_schema()
    engine = make_engine(url)
    migrate(engine)
    settings = Settings(
        data_dir=tmp_path, database_url=url, job_backend="procrastinate", job_lease_s=2.0
    )
    jobs = QueueJobs(settings)

    class State:
        db = make_sessionmaker(engine)

    try:
        yield jobs, State()
    finally:
        jobs.stop()
        engine.dispose()
        drop_schema(schema)


def _report(db, plot_statuses, age_s: float) -> tuple[str, list[str]]:
    from service.jobs import PLOT_STAGE
    from service.storage.models import ReportRow, ReportScanRow, utcnow

    rid = "rp_" + secrets.token_hex(6)
    old = utcnow() - dt.timedelta(seconds=age_s)
    ids = [f"{rid}-1-p{k}" for k in range(len(plot_statuses))]
    with db() as s:
        s.add(
            ReportRow(
                id=rid,
                request={"scans": []},
                status="running",
                stage=PLOT_STAGE,
                scans_total=2,
                scans_done=2,
                attempts=1,
                heartbeat=old,
                started=old,
                plot_plan={"scales": {"deviation": 0.1, "removal": 0.001}, "chunk": 2, "chunks": 1},
            )
        )
        for k, status in enumerate(plot_statuses):
            s.add(
                ReportScanRow(
                    id=ids[k],
                    report_id=rid,
                    idx=k,
                    phase="plot",
                    status=status,
                    error="drawing: no memory" if status == "failed" else None,
                    attempts=0 if status == "queued" else 1,
                )
            )
        s.commit()
    return rid, ids


def _deferred(db) -> list[tuple[str, dict]]:
    from sqlalchemy import text

    with db() as s:
        rows = s.execute(text("SELECT task_name, args FROM procrastinate_jobs ORDER BY id")).all()
    return [(name, dict(args)) for name, args in rows]


def test_the_sweep_finishes_a_plot_phase_a_lost_worker_left(store):
    from service.storage.models import ReportRow

    jobs, state = store
    drawn, _ = _report(state.db, ["ready", "ready"], age_s=10)
    undeferred, ids = _report(state.db, ["ready", "queued"], age_s=10)
    broken, _ = _report(state.db, ["ready", "failed"], age_s=10)
    fresh, _ = _report(state.db, ["ready", "ready"], age_s=0)  # within the lease: not stuck
    jobs.sweep(state)
    got = _deferred(state.db)
    assert ("lfd.report_write", {"report_id": drawn}) in got
    assert ("lfd.report_plot", {"plot_id": ids[1]}) in got
    assert not any(fresh in str(args) for _, args in got)
    assert not any(broken in str(args) for _, args in got)
    with state.db() as s:
        failed = s.get(ReportRow, broken)
        assert failed.status == "failed" and failed.error == "drawing: no memory"
        assert s.get(ReportRow, fresh).status == "running"
        assert s.get(ReportRow, undeferred).status == "running"
    # the re-deferral renewed the report's heartbeat: the next sweep does not repeat it
    jobs.sweep(state)
    assert _deferred(state.db).count(("lfd.report_plot", {"plot_id": ids[1]})) == 1
