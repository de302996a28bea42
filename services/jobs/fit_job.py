"""Running one stored fit job: the use case behind the Celery task.

It talks to the stores (passed in, never created here) so that services/fitting does not:
load the dataset, run the fit with throttled progress and cancellation, and turn a
converged fit into the next version of the requested parameter-set name.

Safe under at-least-once delivery: every attempt is fenced by its attempt number, the
finished result is saved before the parameter set is written, and the parameter set is
created with the job ID as idempotency token, so a redelivered job neither refits a
finished result nor creates a second version.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable

from schemas.fitting import FitProgressOut, FitResultOut
from services.fitting.fit import FitError, FitProgress, run_fit_job
from services.stores.datasets import (
    DatasetStore,
    FitJobStore,
    StoreIntegrityError,
    StoreNotFoundError,
)
from services.stores.parameter_sets import Lineage, ParameterSetRegistry, RegistryError

log = logging.getLogger("capstan.fitting")

PROGRESS_INTERVAL_S = 0.25
CANCEL_POLL_S = 0.2
HANDED_BACK = "handed-back"


def execute_fit_job(
    tenant: str,
    job_id: str,
    *,
    jobs: FitJobStore,
    datasets: DatasetStore,
    registry: ParameterSetRegistry,
    max_attempts: int,
    max_time_limit_s: float,
    should_drain: Callable[[], bool] | None = None,
    lease_s: float = 10.0,
    on_started: Callable[[str], None] | None = None,
) -> str:
    """Run the job once; returns its status afterwards (or 'missing').

    ``should_drain`` (polled like cancellation) says the worker is shutting down warm: the
    fit stops and the job is handed back (``HANDED_BACK``) for another worker to redo.
    A started attempt holds a lease of ``lease_s``; ``on_started(attempt)`` is where the
    caller begins renewing it (the fit's own callbacks are too irregular to rely on).
    """
    state, value = jobs.start_attempt(tenant, job_id, max_attempts, lease_s)
    if state == "MISSING":
        return "missing"
    if state == "TERMINAL":
        return value
    if state == "LEASED":
        log.info("fit %s runs elsewhere under a live lease: duplicate delivery", job_id)
        return "leased"
    if state == "EXHAUSTED":
        jobs.fail(
            tenant,
            job_id,
            value,
            "worker-lost",
            f"the job was started {int(value) - 1} times without finishing (worker lost); "
            "giving up",
        )
        return "failed"
    attempt = value
    if on_started is not None:
        on_started(attempt)
    job = jobs.get(tenant, job_id)
    req = job.request
    if jobs.cancel_requested(tenant, job_id):
        jobs.finish(tenant, job_id, attempt, "cancelled")
        return "cancelled"
    try:
        result = jobs.pending_result(tenant, job_id)
        if result is None:
            meta, runs = datasets.get_runs(tenant, req.dataset_id)
            options = req.to_job_options()
            limit_s = min(options.fit.time_limit_s, max_time_limit_s)
            options = dataclasses.replace(
                options, fit=dataclasses.replace(options.fit, time_limit_s=limit_s)
            )
            progress = _Throttle(jobs, tenant, job_id, attempt, should_drain)
            report = run_fit_job(
                runs, options, on_progress=progress, should_cancel=progress.should_cancel
            )
            if progress.drained:
                jobs.hand_back(tenant, job_id, attempt)
                return HANDED_BACK
            result = FitResultOut.from_report(report)
            if result.stopped == "cancelled":
                jobs.finish(tenant, job_id, attempt, "cancelled", result=result.model_dump_json())
                return "cancelled"
            if result.stopped != "converged":
                jobs.finish(
                    tenant,
                    job_id,
                    attempt,
                    "failed",
                    result=result.model_dump_json(),
                    error=_error(
                        "time-limit" if result.stopped == "time_limit" else "not-converged",
                        f"the fit stopped before converging ({result.stopped}); no parameter "
                        "set was created. Raise time_limit_s or use fewer runs.",
                    ),
                )
                return "failed"
            jobs.save_pending_result(tenant, job_id, result)
        else:
            meta = datasets.get(tenant, req.dataset_id)
        record = registry.create(
            tenant,
            req.parameter_set_name,
            result.parameters.to_model(),
            Lineage(
                source="fit",
                dataset_id=meta.id,
                dataset_sha256=meta.content_sha256,
                method=req.method,
                fit_job_id=job_id,
                fit_options=req.model_dump(mode="json"),
                metrics=result.metrics(),
                note=req.note,
                tissue=meta.tissue,
            ),
            created_by=job.created_by,
            idempotency_token=f"fit.{job_id}",
        )
        jobs.finish(
            tenant,
            job_id,
            attempt,
            "succeeded",
            result=result.model_dump_json(),
            parameter_set_id=record.id,
        )
        return "succeeded"
    except StoreNotFoundError as exc:
        jobs.fail(tenant, job_id, attempt, "dataset-not-found", str(exc))
    except StoreIntegrityError as exc:
        jobs.fail(tenant, job_id, attempt, "dataset-corrupt", str(exc))
    except FitError as exc:
        jobs.fail(tenant, job_id, attempt, "fit-error", str(exc))
    except RegistryError as exc:
        jobs.fail(tenant, job_id, attempt, "parameter-set-conflict", exc.message)
    return "failed"


def _error(kind: str, message: str) -> str:
    from schemas.fitting import FitErrorOut

    return FitErrorOut(kind=kind, message=message).model_dump_json()


class _Throttle:
    """Progress writes and cancel polls at a bounded rate (Redis is shared)."""

    def __init__(
        self,
        jobs: FitJobStore,
        tenant: str,
        job_id: str,
        attempt: str,
        should_drain: Callable[[], bool] | None = None,
    ) -> None:
        self.jobs = jobs
        self.tenant = tenant
        self.job_id = job_id
        self.attempt = attempt
        self.should_drain = should_drain
        self._last_progress = 0.0
        self._last_poll = 0.0
        self._cancelled = False
        self.drained = False

    def __call__(self, p: FitProgress) -> None:
        now = time.monotonic()
        if now - self._last_progress < PROGRESS_INTERVAL_S:
            return
        self._last_progress = now
        try:
            self.jobs.set_progress(
                self.tenant,
                self.job_id,
                self.attempt,
                FitProgressOut(
                    stage=p.stage,
                    fraction=min(max(p.fraction, 0.0), 1.0),
                    elapsed_s=p.elapsed_s,
                    nfev=p.nfev,
                    cost=p.cost if p.cost == p.cost else None,
                    message=p.message,
                ),
            )
        except Exception as exc:  # progress is best effort; the result is what matters
            log.warning("progress write failed: %s", type(exc).__name__)

    def should_cancel(self) -> bool:
        now = time.monotonic()
        if self._cancelled or now - self._last_poll < CANCEL_POLL_S:
            return self._cancelled
        self._last_poll = now
        try:
            self._cancelled = self.jobs.cancel_requested(self.tenant, self.job_id)
            if not self._cancelled and self.should_drain is not None and self.should_drain():
                self.drained = self._cancelled = True
        except Exception as exc:
            log.warning("cancel poll failed: %s", type(exc).__name__)
        return self._cancelled
