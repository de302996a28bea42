"""Prometheus metrics of a Celery worker: prometheus-client's multiprocess mode, served by the
worker's main process on ``CAPSTAN_WORKER_METRICS_PORT``.

Why multiprocess mode rather than a port per process: the prefork pool runs jobs in child
processes that come and go (a crash, a hard time limit, a restart of the pool), and each would
need a port Prometheus cannot discover; a registry in the main process alone never sees what a
child counted. In multiprocess mode every process of the worker writes its samples to
memory-mapped files in one directory (``PROMETHEUS_MULTIPROC_DIR``) and the main process sums
them at scrape time, so a count survives the child that made it, and one target per worker
covers all its processes. The solo and threads pools run jobs in the main process: same files.

prometheus-client chooses its storage when it is first imported, from the environment; so
:func:`setup` sets the directory and only then imports it, in the worker's main process before
the pool forks (``worker_init``). Without ``CAPSTAN_WORKER_METRICS_PORT`` nothing is set up and
the hooks below do nothing (the CLI and the APIs import the task modules too). The directory is
private to one worker: a given ``PROMETHEUS_MULTIPROC_DIR`` is emptied at start, as
prometheus-client requires; else it is ``<CAPSTAN_DATA_DIR>/worker-metrics/<host>-<main
pid>``, removed at shutdown, and a worker starting removes those of dead workers of the same
host name (a killed worker cannot remove its own). The host name keeps containers that share
the data volume, and see each other's process IDs as absent, out of each other's way.

Labels are bounded sets: job kind, objective, final status, failure reason. Never an ID, a
tenant or a message.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import socket
import sys
from pathlib import Path
from typing import Any

from services.settings import Settings

log = logging.getLogger("capstan.worker.metrics")

MULTIPROC_ENV = "PROMETHEUS_MULTIPROC_DIR"

_JOB_BUCKETS_S = (0.5, 1, 2, 5, 10, 20, 30, 60, 120, 300, 600, 1200, 1800)
_FIRST_SOLUTION_BUCKETS_S = (0.05, 0.1, 0.25, 0.5, 1, 2, 5, 10, 30, 60, 120, 300)
_SOLUTION_COUNT_BUCKETS = (0, 1, 2, 5, 10, 20, 50, 100, 200, 500, 1000)
_PREPARATION_BUCKETS_S = (0.5, 1, 2, 5, 10, 20, 30, 60, 120, 300)


class WorkerMetrics:
    def __init__(self) -> None:
        from prometheus_client import Counter, Histogram

        self.plan_duration = Histogram(
            "capstan_plan_duration_seconds",
            "Wall time of one delivery of a planning job, by objective and resulting status",
            ["objective", "status"],
            buckets=_JOB_BUCKETS_S,
        )
        self.first_solution = Histogram(
            "capstan_plan_time_to_first_solution_seconds",
            "Planning time until a job's first solution (queue wait excluded; the planning "
            "time of earlier deliveries included)",
            ["objective"],
            buckets=_FIRST_SOLUTION_BUCKETS_S,
        )
        self.solutions = Histogram(
            "capstan_plan_solutions",
            "Solutions a planning job holds when it ends, by objective",
            ["objective"],
            buckets=_SOLUTION_COUNT_BUCKETS,
        )
        self.fit_duration = Histogram(
            "capstan_fit_duration_seconds",
            "Wall time of one delivery of a fit job, by resulting status",
            ["status"],
            buckets=_JOB_BUCKETS_S,
        )
        self.preparation = Histogram(
            "capstan_anatomy_preparation_seconds",
            "Time of the anatomy preparation task (parse, distance grid, triangle index, "
            "store), by resulting status",
            ["status"],
            buckets=_PREPARATION_BUCKETS_S,
        )
        self.lease_renewals = Counter(
            "capstan_lease_renewals",
            "Renewals of a running job's lease, by job kind",
            ["kind"],
        )
        self.redeliveries = Counter(
            "capstan_job_redeliveries",
            "Deliveries that started a job an earlier attempt had started (worker lost, "
            "hand-back on shutdown, reaped lease)",
            ["kind"],
        )
        self.duplicates = Counter(
            "capstan_job_duplicate_deliveries",
            "Deliveries skipped because the job runs elsewhere under a live lease",
            ["kind"],
        )
        self.failures = Counter(
            "capstan_job_failures",
            "Jobs that ended failed, by job kind and reason",
            ["kind", "reason"],
        )

    def zero_known_series(self) -> None:
        """Create every known series at 0 in the main process: a counter that was never
        incremented then exists (``rate()`` and alerts see 0, not "no data"), and a dashboard's
        queries resolve from the first scrape."""
        for kind in JOB_KINDS:
            self.lease_renewals.labels(kind)
            self.redeliveries.labels(kind)
            self.duplicates.labels(kind)
        for kind, reasons in FAILURE_REASONS.items():
            for reason in reasons:
                self.failures.labels(kind, reason)
        self.fit_duration.labels("succeeded")
        self.preparation.labels("ready")
        for objective in ("force", "length"):
            self.first_solution.labels(objective)
            self.solutions.labels(objective)
            self.plan_duration.labels(objective, "succeeded")


JOB_KINDS = ("plan", "fit")
FAILURE_REASONS: dict[str, tuple[str, ...]] = {
    "plan": (
        "invalid_problem",
        "preparation_overrun",
        "time_limit_backstop",
        "anatomy_missing",
        "internal_error",
        "worker_error",
        "attempts_exhausted",
        "planner_failed",
    ),
    "fit": ("time_limit_backstop", "internal_error", "fit_failed"),
    "anatomy_preparation": ("mesh_invalid", "internal_error"),
}
"""Every ``reason`` label the task modules use, per ``kind``."""

_metrics: WorkerMetrics | None = None
_owned_dir: Path | None = None
_server: Any = None


def setup(settings: Settings) -> None:
    """In the worker's main process, before the pool forks: choose the multiprocess
    directory, then create the metrics (inherited by every pool child)."""
    global _metrics, _owned_dir
    if settings.worker_metrics_port is None or _metrics is not None:
        return
    if "prometheus_client" in sys.modules and not os.environ.get(MULTIPROC_ENV):
        log.warning("worker metrics off: prometheus_client was imported before their setup")
        return
    given = os.environ.get(MULTIPROC_ENV)
    if given:
        directory = Path(given)
        directory.mkdir(parents=True, exist_ok=True)
        for stale in directory.glob("*.db"):
            stale.unlink()
    else:
        base = settings.data_dir / "worker-metrics"
        host = socket.gethostname()
        _remove_dead_workers_dirs(base, host)
        directory = base / f"{host}-{os.getpid()}"
        shutil.rmtree(directory, ignore_errors=True)  # a dead worker's, with our pid
        try:
            directory.mkdir(parents=True)
        except OSError as exc:  # the worker still works; its metrics are missing, say so
            log.error("worker metrics off: cannot create %s (%s)", base, type(exc).__name__)
            return
        _owned_dir = directory
        os.environ[MULTIPROC_ENV] = str(directory)
    _metrics = WorkerMetrics()
    _metrics.zero_known_series()


def _remove_dead_workers_dirs(base: Path, host: str) -> None:
    if not base.is_dir():
        return
    for entry in base.iterdir():
        name_host, _, pid = entry.name.rpartition("-")
        if name_host != host or not pid.isdigit():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            shutil.rmtree(entry, ignore_errors=True)
        except OSError:
            continue  # alive (another user's) or not ours to judge


def serve(settings: Settings) -> None:
    """Start the exporter in the worker's main process (sums every process's files)."""
    global _server
    if _metrics is None or _server is not None or settings.worker_metrics_port is None:
        return
    from prometheus_client import CollectorRegistry, start_http_server
    from prometheus_client.multiprocess import MultiProcessCollector

    registry = CollectorRegistry()
    MultiProcessCollector(registry)
    try:
        _server, _ = start_http_server(
            settings.worker_metrics_port, settings.worker_metrics_host, registry=registry
        )
    except OSError as exc:  # the worker still works; its metrics are missing, say so
        log.error(
            "worker metrics exporter could not bind %s:%d: %s",
            settings.worker_metrics_host,
            settings.worker_metrics_port,
            type(exc).__name__,
        )
        return
    log.info("worker metrics on %s:%d", settings.worker_metrics_host, settings.worker_metrics_port)


def shutdown() -> None:
    global _server
    if _server is not None:
        with contextlib.suppress(Exception):
            _server.shutdown()
        _server = None
    if _owned_dir is not None:
        shutil.rmtree(_owned_dir, ignore_errors=True)


def _safe(fn: Any) -> Any:
    """A metric must never fail a job."""

    def wrapper(*args: Any, **kwargs: Any) -> None:
        if _metrics is None:
            return
        try:
            fn(_metrics, *args, **kwargs)
        except Exception as exc:
            log.warning("metric update failed: %s", type(exc).__name__)

    return wrapper


@_safe
def plan_finished(
    m: WorkerMetrics, objective: str, status: str, duration_s: float, solutions: int
) -> None:
    m.plan_duration.labels(objective, status).observe(duration_s)
    if status not in ("superseded", "handed_back"):
        m.solutions.labels(objective).observe(solutions)


@_safe
def first_solution(m: WorkerMetrics, objective: str, planning_s: float) -> None:
    m.first_solution.labels(objective).observe(planning_s)


@_safe
def fit_finished(m: WorkerMetrics, status: str, duration_s: float) -> None:
    m.fit_duration.labels(status).observe(duration_s)


@_safe
def preparation_finished(m: WorkerMetrics, status: str, duration_s: float) -> None:
    m.preparation.labels(status).observe(duration_s)


@_safe
def lease_renewed(m: WorkerMetrics, kind: str) -> None:
    m.lease_renewals.labels(kind).inc()


@_safe
def redelivered(m: WorkerMetrics, kind: str) -> None:
    m.redeliveries.labels(kind).inc()


@_safe
def duplicate_delivery(m: WorkerMetrics, kind: str) -> None:
    m.duplicates.labels(kind).inc()


@_safe
def failed(m: WorkerMetrics, kind: str, reason: str) -> None:
    m.failures.labels(kind, reason).inc()
