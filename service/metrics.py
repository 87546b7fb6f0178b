"""Prometheus metrics at ``GET /metrics`` (prometheus-client's text format; no key, like
the health check: serve it on the cell network only, docs/deploy.md).

- ``lfd_step_latency_seconds`` (histogram): policy-step latency of every correction cycle.
  Nothing is added to the per-cycle path: each session already counts its latencies in a
  fine histogram (:class:`service.sessions.LiveSession`, 0.256 µs bins); :meth:`Metrics.
  fold_steps` adds what each session counted since the last fold, off the step path (at
  each scrape and with the idle-session sweeper; a session that closes between two folds
  loses what it counted since the last one). A fine bin goes to the bucket of its middle.
- ``lfd_sessions_open`` (gauge): open sessions on this instance.
- ``lfd_job_queue_depth`` (gauge, ``queue``): jobs waiting (task-engine tasks, or queued
  rows with the local pool).
- ``lfd_job_duration_seconds`` (histogram, ``kind``, ``status``): run time of every job that
  ended since this instance started, added at the first scrape after it ended (however short
  the job, and one that ended before the first scrape too), read from the database (so with
  several instances it is the cluster's, once per instance: aggregate with ``max``, not
  ``sum``).
- ``lfd_api_held_total`` / ``lfd_api_refused_total`` (counters): requests that waited for
  their key's share of the API, and those answered 429 (:class:`service.share.KeyShare`).
"""

from __future__ import annotations

import threading

import numpy as np
from sqlalchemy import func, select

__all__ = ["Metrics"]

#: step latency buckets (s): 5 µs … 10 ms (a 1 kHz cycle is 1 ms; 250 Hz 4 ms)
STEP_BUCKETS = (5e-6, 1e-5, 2e-5, 5e-5, 1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 4e-3, 1e-2)
JOB_BUCKETS = (1, 2, 5, 10, 30, 60, 120, 300, 600, 1800, 3600)


class Metrics:
    """This instance's metrics (a registry of its own: several apps in one process, as in
    the tests, do not collide)."""

    def __init__(self):
        from prometheus_client import CollectorRegistry, Gauge, Histogram

        self.registry = CollectorRegistry(auto_describe=True)
        # the step histogram's counts, filled in bulk by fold_steps (numpy), exposed by a
        # collector of our own: one observe() per sample would cost µs each (measured
        # 1-4 µs), 0.3 s of event loop for a minute of one 1 kHz session
        self._step_counts = np.zeros(len(STEP_BUCKETS) + 1, dtype=np.int64)
        self._step_sum = 0.0
        self._edges_ns = np.asarray(STEP_BUCKETS) * 1e9
        self.registry.register(_StepCollector(self))
        self._share = None  # the app's KeyShare, seen at the first scrape
        self.registry.register(_ShareCollector(self))
        self.sessions = Gauge(
            "lfd_sessions_open", "open correction sessions on this instance", registry=self.registry
        )
        self.queue_depth = Gauge(
            "lfd_job_queue_depth", "jobs waiting to run", ["queue"], registry=self.registry
        )
        self.job_duration = Histogram(
            "lfd_job_duration_seconds",
            "run time of ended jobs (s)",
            ["kind", "status"],
            buckets=JOB_BUCKETS,
            registry=self.registry,
        )
        # session id → (cycles, per-bucket counts, latency sum ns) folded so far
        self._seen: dict[str, tuple] = {}
        self._bucket_of_bin = None
        # jobs are counted from this instance's start, not from its first scrape: a job
        # that ends before the first scrape is counted at it
        from service.storage.models import utcnow

        self._jobs_since = utcnow()
        self._lock = threading.Lock()

    def fold_steps(self, sessions) -> int:
        """Move the step latencies recorded since the last fold into the histogram;
        returns how many samples were added."""
        from service.sessions import LATENCY_BINS, latency_bin_value_ns

        if self._bucket_of_bin is None:
            middles = np.array([latency_bin_value_ns(b) for b in range(LATENCY_BINS)])
            # bucket i counts le = STEP_BUCKETS[i]; the last one is +Inf
            self._bucket_of_bin = np.searchsorted(self._edges_ns, middles, side="left")
        added = 0
        n_buckets = len(self._step_counts)
        with self._lock:
            live = dict(sessions.sessions)
            for sid, s in live.items():
                n = s.cycles
                seen = self._seen.get(sid)
                if seen is not None and n <= seen[0]:
                    continue
                counts = np.bincount(
                    self._bucket_of_bin,
                    weights=np.frombuffer(s.latency, dtype=np.int64),
                    minlength=n_buckets,
                ).astype(np.int64)
                total_ns = s.sum_ns
                if seen is None:
                    seen = (0, np.zeros(n_buckets, dtype=np.int64), 0)
                self._step_counts += counts - seen[1]
                self._step_sum += (total_ns - seen[2]) * 1e-9
                added += int(counts.sum() - seen[1].sum())
                self._seen[sid] = (n, counts, total_ns)
            for sid in [k for k in self._seen if k not in live]:
                del self._seen[sid]
        return added

    def collect(self, state) -> bytes:
        """Refresh the gauges and job durations, fold the steps; the text exposition."""
        from prometheus_client import generate_latest

        self.fold_steps(state.sessions)
        self._share = state.share
        self.sessions.set(len(state.sessions))
        with state.db() as db:
            for queue, n in _queue_depth(state, db).items():
                self.queue_depth.labels(queue=queue).set(n)
            self._fold_jobs(db)
        return generate_latest(self.registry)

    def _fold_jobs(self, db) -> None:
        from service.storage.models import ModelRow, ReportRow, utcnow

        now = utcnow()
        since = self._jobs_since
        self._jobs_since = now
        for table, kind in ((ModelRow, "train"), (ReportRow, "report")):
            rows = db.execute(
                select(table.status, table.started, table.finished).where(
                    table.finished > since, table.finished <= now, table.started.is_not(None)
                )
            ).all()
            for status, started, finished in rows:
                seconds = (_aware(finished) - _aware(started)).total_seconds()
                self.job_duration.labels(kind=kind, status=status).observe(max(0.0, seconds))


class _StepCollector:
    """Exposes :class:`Metrics`' bulk-filled step histogram (prometheus-client's public
    custom-collector interface)."""

    def __init__(self, metrics: Metrics):
        self.metrics = metrics

    def describe(self):
        return []

    def collect(self):
        from prometheus_client.core import HistogramMetricFamily

        m = self.metrics
        with m._lock:
            cumulative = np.cumsum(m._step_counts)
            total = m._step_sum
        buckets = [(repr(le), int(c)) for le, c in zip(STEP_BUCKETS, cumulative[:-1])]
        buckets.append(("+Inf", int(cumulative[-1])))
        yield HistogramMetricFamily(
            "lfd_step_latency_seconds",
            "policy-step latency of a correction cycle",
            buckets=buckets,
            sum_value=total,
        )


class _ShareCollector:
    """The per-key share's counters (prometheus-client's custom-collector interface)."""

    def __init__(self, metrics: Metrics):
        self.metrics = metrics

    def describe(self):
        return []

    def collect(self):
        from prometheus_client.core import CounterMetricFamily

        share = self.metrics._share
        for name, doc, value in (
            ("lfd_api_held", "requests that waited for their key's share of the API", "held"),
            ("lfd_api_refused", "requests answered 429: their key over its share", "refused"),
        ):
            yield CounterMetricFamily(name, doc, value=getattr(share, value, 0))


def _aware(t):
    import datetime as _dt

    return t if t.tzinfo else t.replace(tzinfo=_dt.UTC)


def _queue_depth(state, db) -> dict[str, int]:
    if state.settings.backend == "procrastinate":
        from service.taskqueue import queue_depth

        out = {"train": 0, "report": 0}
        out.update(queue_depth(db))
        return out
    from service.storage.models import ModelRow, ReportRow

    return {
        "train": db.scalar(select(func.count()).where(ModelRow.status == "queued")) or 0,
        "report": db.scalar(select(func.count()).where(ReportRow.status == "queued")) or 0,
    }
