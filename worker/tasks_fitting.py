"""Fitting task (queue ``fitting``): a thin adapter from Celery to
:func:`services.jobs.fit_job.execute_fit_job`.

Delivery is at-least-once (acks_late, reject on worker loss); the use case fences each
attempt and creates the parameter set idempotently, so redelivery is safe. The fit's own
deadline is the job's ``time_limit_s``; Celery's soft/hard limits are backstops.
"""

from __future__ import annotations

import logging
import time
from typing import Any

from celery import signals
from celery.exceptions import Reject, SoftTimeLimitExceeded

from services.settings import get_settings
from services.stores import audit
from services.stores.datasets import DatasetStore, FitJobStore
from services.stores.keys import get_keys
from services.stores.leases import LeaseKeeper
from services.stores.parameter_sets import ParameterSetRegistry
from services.stores.redis_conn import ReplicaWait
from worker import metrics
from worker.celery_app import (
    FITTING_QUEUE,
    JOB_ID_FIELDS,
    celery_app,
    ensure_broker,
    worker_id,
    worker_redis,
)

log = logging.getLogger("capstan.worker.fitting")

RUN_FIT = "capstan.fitting.run_fit"
JOB_ID_FIELDS[RUN_FIT] = "fit_id"


@signals.worker_init.connect
@signals.worker_process_init.connect
def _warm_fitting(**_: Any) -> None:
    """Load/compile the fitting kernels (numba on-disk cache) at worker and pool-process
    start, never inside a job."""
    from services.fitting.engine import warmup

    warmup()


@celery_app.task(name=RUN_FIT, acks_late=True, reject_on_worker_lost=True)
def run_fit(tenant: str, job_id: str) -> str:
    s = get_settings()
    client = worker_redis()
    keys = get_keys()
    jobs = FitJobStore(client, keys)
    from services.jobs.fit_job import HANDED_BACK, execute_fit_job

    drain_key = keys.worker_draining(worker_id())
    lease = LeaseKeeper(
        lambda attempt: jobs.renew_lease(tenant, job_id, attempt, s.job_lease_s),
        s.job_lease_s,
        "fit",
        on_renewed=lambda: metrics.lease_renewed("fit"),
    )
    t0 = time.monotonic()
    outcome = "handed-back"
    failure_reason = ""
    try:
        outcome = execute_fit_job(
            tenant,
            job_id,
            jobs=jobs,
            datasets=DatasetStore(client, keys),
            registry=ParameterSetRegistry(client, keys, ReplicaWait.from_settings(s)),
            max_attempts=s.max_job_attempts,
            max_time_limit_s=s.fitting_max_time_s,
            should_drain=lambda: bool(client.exists(drain_key)),
            lease_s=s.job_lease_s,
            on_started=lease.start,
        )
    except SoftTimeLimitExceeded:
        outcome, failure_reason = "failed", "time_limit_backstop"
        job = jobs.get(tenant, job_id)
        jobs.fail(tenant, job_id, str(job.attempts), "time-limit", "stopped by the worker backstop")
        return "failed"
    except Exception as exc:
        log.exception("fit job failed")
        outcome, failure_reason = "failed", "internal_error"
        job = jobs.get(tenant, job_id)
        jobs.fail(tenant, job_id, str(job.attempts), "internal-error", type(exc).__name__)
        return "failed"
    finally:
        lease.stop()
        duration_s = time.monotonic() - t0
        if lease.attempt is not None:
            log.info("fit delivery ended: %s after %.2f s", outcome, duration_s)
        _count_fit(lease.attempt, outcome, duration_s, failure_reason)
    if outcome == HANDED_BACK:
        # warm shutdown (SIGTERM): the message goes back to the queue for another worker
        raise Reject("worker shutting down; fit handed back", requeue=True)
    if outcome == "succeeded":
        _audit_created_parameter_set(jobs, tenant, job_id)
    return outcome


def _count_fit(attempt: str | None, outcome: str, duration_s: float, failure_reason: str) -> None:
    """Metrics of one delivery (worker/metrics.py)."""
    if outcome == "leased":
        metrics.duplicate_delivery("fit")
    if attempt is None:
        return  # not started here: missing, terminal, leased or exhausted
    if int(attempt) > 1:
        metrics.redelivered("fit")
    metrics.fit_finished(outcome, duration_s)
    if outcome == "failed":
        metrics.failed("fit", failure_reason or "fit_failed")


def _audit_created_parameter_set(jobs: FitJobStore, tenant: str, job_id: str) -> None:
    """The version a fit creates is a write too: audited under the key that started the fit
    (at least once: a redelivery after success may record it again)."""
    try:
        job = jobs.get(tenant, job_id)
        if job.parameter_set_id:
            audit.record(
                jobs.r, job.created_by, tenant, "parameter_set.create", job.parameter_set_id
            )
    except Exception as exc:  # the fit is done; a lost audit line must not fail it
        log.warning("audit of the fitted parameter set failed: %s", type(exc).__name__)


def enqueue_fit(tenant: str, job_id: str, time_limit_s: float) -> None:
    """Send the job to the ``fitting`` queue with backstop limits above its own deadline."""
    s = get_settings()
    limit = min(time_limit_s, s.fitting_max_time_s)
    ensure_broker()
    run_fit.apply_async(
        args=(tenant, job_id),
        queue=FITTING_QUEUE,
        soft_time_limit=s.soft_time_limit_s(limit),
        time_limit=s.hard_time_limit_s(limit),
    )
