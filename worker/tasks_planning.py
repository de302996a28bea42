"""Planning tasks: thin adapters between Celery, the Redis stores and the planner.

``run_plan`` claims the job (fencing attempt), runs :func:`services.planning.anytime.run_anytime`
and streams each improved solution to Redis from inside the planner's callback (one Lua call,
well under 10 ms). Redelivery is safe: the planner is given the best stored cost as its initial
bound (and the best stored plan to continue from) and the store refuses a solution whose
sequence number or cost is not the next one.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

from celery import Task
from celery.exceptions import SoftTimeLimitExceeded

from schemas.planning import PlanningProblem, Progress, Solution
from services.observability import logs, tracing
from services.planning.objective import objective_named
from services.settings import get_settings
from services.stores.anatomies import VOLUME_ROLE, AnatomyStore, MeshUpload, file_format
from services.stores.keys import get_keys
from services.stores.leases import LeaseKeeper
from services.stores.plans import PlanStore
from services.stores.prepared import LocalPreparedCache, PreparedStore
from worker import metrics
from worker.celery_app import JOB_ID_FIELDS, celery_app, ensure_broker, worker_id, worker_redis

log = logging.getLogger("capstan.worker.planning")

RUN_PLAN = "capstan.planning.run_plan"
PREPARE_ANATOMY = "capstan.planning.prepare_anatomy"
JOB_ID_FIELDS[RUN_PLAN] = "plan_id"
JOB_ID_FIELDS[PREPARE_ANATOMY] = "anatomy_id"


@lru_cache(maxsize=8)
def _parsed_anatomy(tenant: str, anatomy_id: str, content_hash: str) -> Any:
    """Parse the stored meshes once per process (keyed by content hash: immutable)."""
    from services.anatomy.ingest import Anatomy, load_mesh

    s = get_settings()
    store = AnatomyStore(worker_redis(), worker_redis(binary=True))
    structures = [
        load_mesh(
            u.data,
            u.filename,
            role=u.role,  # type: ignore[arg-type]
            structure=u.structure,
            max_triangles=s.max_triangles_per_anatomy,
            label_names=u.label_names,
            frame=u.frame,
            tissue=u.tissue,
        )
        for u in store.mesh_uploads(tenant, anatomy_id)
    ]
    anatomy = Anatomy.from_structures(structures)
    if content_hash and anatomy.content_hash != content_hash:
        raise RuntimeError("stored mesh bytes do not match the anatomy's content hash")
    return anatomy


def preparation_parameters() -> Any:
    from services.anatomy.prepared import PreparationParameters

    return PreparationParameters(grid_nodes=get_settings().anatomy_grid_nodes)


def prepared_store() -> PreparedStore:
    s = get_settings()
    return PreparedStore(
        worker_redis(binary=True),
        LocalPreparedCache(s.prepared_cache_dir, s.prepared_cache_max_bytes),
    )


def load_geometry(tenant: str, anatomy_id: str) -> tuple[Any, Any, Any, str]:
    """(anatomy, its preparation, its exact checker, where the preparation came from). The
    stored preparation (local copy, else the shared one) is fetched while the meshes are
    parsed and the checker built; it is built and stored here only when neither copy exists
    (an anatomy prepared by an older version)."""
    from concurrent.futures import ThreadPoolExecutor

    from services.anatomy.certify import Certifier

    store = AnatomyStore(worker_redis(), worker_redis(binary=True))
    rec = store.get(tenant, anatomy_id)
    if rec is None:
        raise LookupError(f"anatomy {anatomy_id} no longer exists")
    params = preparation_parameters()
    key = params.key(rec.content_hash)
    fields = prepared_store()
    with ThreadPoolExecutor(max_workers=1) as pool:
        stored = pool.submit(fields.get, tenant, anatomy_id, key)
        anatomy = _parsed_anatomy(tenant, anatomy_id, rec.content_hash)
        certifier = Certifier(anatomy)
        prepared = stored.result()
    if prepared is not None:
        return anatomy, prepared, certifier, "stored"
    prepared = _build_and_store(tenant, anatomy_id, anatomy, key, fields)
    return anatomy, prepared, certifier, "missing, rebuilt"


def _build_and_store(
    tenant: str, anatomy_id: str, anatomy: Any, key: str, store: PreparedStore
) -> Any:
    from services.anatomy.prepared import prepare_anatomy, to_bytes

    prepared = prepare_anatomy(anatomy, preparation_parameters())
    store.put(tenant, anatomy_id, key, to_bytes(prepared))
    _store_containment(store, tenant, anatomy_id, anatomy)
    if AnatomyStore(worker_redis(), worker_redis(binary=True)).get(tenant, anatomy_id) is None:
        store.delete(tenant, anatomy_id)  # deleted meanwhile: keep nothing of it
    return prepared


def _store_containment(store: PreparedStore, tenant: str, anatomy_id: str, anatomy: Any) -> None:
    """The closed parts' triangles for the API's submit-time containment pre-check, so that no
    API process parses the meshes of an anatomy (services/anatomy/containment.py)."""
    from services.anatomy.containment import ContainmentIndex

    index = ContainmentIndex.from_anatomy(anatomy)
    store.put_containment(tenant, anatomy_id, anatomy.content_hash, index.to_bytes())


@celery_app.task(name=PREPARE_ANATOMY, acks_late=True, reject_on_worker_lost=True)
def prepare_anatomy(tenant: str, anatomy_id: str) -> str:
    """Off the request path: parse the stored meshes, prepare them for planning (distance
    grid + exact triangle hierarchy) and store the result where every worker finds it.

    Runs as a leased attempt (AnatomyStore.start_preparation): a second delivery while this
    one holds the lease does nothing, and if this process dies the lease lapses and a
    worker's reaper sends the preparation again."""
    s = get_settings()
    store = AnatomyStore(worker_redis(), worker_redis(binary=True))
    rec = store.get(tenant, anatomy_id)
    if rec is None or rec.status != "processing":
        return "skipped"
    outcome, attempt = store.start_preparation(
        tenant, anatomy_id, s.max_job_attempts, s.job_lease_s
    )
    if outcome == "leased":
        log.info("anatomy %s is being prepared under a live lease: duplicate", anatomy_id)
        metrics.duplicate_delivery("anatomy_preparation")
    if outcome != "run":
        return outcome
    lease = LeaseKeeper(
        lambda a: store.renew_preparation(tenant, anatomy_id, a, s.job_lease_s),
        s.job_lease_s,
        "preparation",
        on_renewed=lambda: metrics.lease_renewed("anatomy_preparation"),
    )
    lease.start(attempt)
    log.info("anatomy preparation started: attempt %s", attempt)
    t0 = time.monotonic()
    status = "failed"
    try:
        status = _prepare(store, tenant, anatomy_id, rec.content_hash, attempt)
        return status
    finally:
        lease.stop()
        duration_s = time.monotonic() - t0
        log.info("anatomy preparation ended: %s after %.2f s", status, duration_s)
        metrics.preparation_finished(status, duration_s)


def _prepare(
    store: AnatomyStore, tenant: str, anatomy_id: str, content_hash: str, attempt: str
) -> str:
    from services.anatomy.ingest import MeshValidationError
    from services.anatomy.prepared import prepare_anatomy as prepare
    from services.anatomy.prepared import to_bytes
    from services.anatomy.volumes import VolumeError

    fields = prepared_store()
    try:
        surfaced = _surfaces_from_volume(store, tenant, anatomy_id, attempt)
        if surfaced is None:
            return "skipped"
        content_hash = surfaced or content_hash
        anatomy = _parsed_anatomy(tenant, anatomy_id, content_hash)
        params = preparation_parameters()
        prepared = prepare(anatomy, params)
        data = to_bytes(prepared)
        fields.put(tenant, anatomy_id, params.key(anatomy.content_hash), data)
        _store_containment(fields, tenant, anatomy_id, anatomy)
    except (MeshValidationError, VolumeError) as exc:
        metrics.failed("anatomy_preparation", "mesh_invalid")
        store.finish_preparation(tenant, anatomy_id, attempt, "failed", error=exc.message)
        return "failed"
    except Exception as exc:
        log.exception("anatomy preparation failed")
        metrics.failed("anatomy_preparation", "internal_error")
        error = f"internal error ({type(exc).__name__})"
        store.finish_preparation(tenant, anatomy_id, attempt, "failed", error=error)
        return "failed"
    summary = {
        "prepared": True,
        "spacing_mm": round(float(prepared.grid.spacing_mm), 4),
        "shape": list(prepared.grid.shape),
        "triangles": int(prepared.index.triangles.shape[0]),
        "bytes": len(data),
        "build_seconds": round(float(prepared.build_seconds), 3),
    }
    done = store.finish_preparation(tenant, anatomy_id, attempt, "ready", grid=summary)
    if done == "missing":
        fields.delete(tenant, anatomy_id)  # deleted while it was being prepared
        return "skipped"
    return "ready" if done == "ok" else done


def _surfaces_from_volume(
    store: AnatomyStore, tenant: str, anatomy_id: str, attempt: str
) -> str | None:
    """For an anatomy uploaded as a label volume whose surfaces are not stored yet: extract
    them (services.anatomy.volumes) and store them beside the volume, fenced by ``attempt``.
    The new content hash; "" when there is nothing to extract; None when this attempt may
    no longer write (superseded, deleted)."""
    from services.anatomy.ingest import Anatomy
    from services.anatomy.volumes import describe_extracted, structures_from_volume, table_from_json

    rec = store.get(tenant, anatomy_id)
    if rec is None:
        return None
    if not any(f["role"] == VOLUME_ROLE for f in rec.files) or rec.structures:
        return ""
    volume = store.volume_upload(tenant, anatomy_id)
    assert volume is not None and volume.volume is not None
    s = get_settings()
    extracted, notes = structures_from_volume(
        volume.data,
        file_format(volume.filename),
        table_from_json(volume.volume["label_table"]),
        strict=bool(volume.volume["strict"]),
        triangle_budget=s.volume_triangle_budget,
        max_triangles=s.max_triangles_per_anatomy,
    )
    anatomy = Anatomy.from_structures(e.structure for e in extracted)
    uploads = [
        MeshUpload(e.stl, "surface.stl", e.structure.role, e.structure.name) for e in extracted
    ]
    meta = [describe_extracted(e) for e in extracted]
    done = store.attach_surfaces(
        tenant, anatomy_id, attempt, uploads, meta, anatomy.content_hash, list(notes)
    )
    if done != "ok":
        log.info("surfaces of anatomy %s not stored: %s", anatomy_id, done)
        return None
    return anatomy.content_hash


@dataclass
class _Flags:
    cancel: bool = False
    superseded: bool = False
    draining: bool = False
    stop: threading.Event = field(default_factory=threading.Event)

    def should_stop(self) -> bool:
        return self.cancel or self.superseded or self.draining


class PlanJob:
    """One delivery of one planning job."""

    def __init__(self, tenant: str, plan_id: str, worker: str) -> None:
        self.tenant = tenant
        self.plan_id = plan_id
        self.worker = worker
        self.settings = get_settings()
        self.store = PlanStore(worker_redis())
        self.flags = _Flags()
        self.attempt = 0
        self.next_seq = 0
        self.prior_s = 0.0
        self.objective = "force"
        self.last_elapsed_s = 0.0
        self.failure_reason = ""
        # the delivery's log context (request id, tenant, plan id), for the watcher thread
        self.log_context = {k: str(v) for k, v in logs.structlog_context().items()}

    def _watch(self) -> None:
        """Poll cancel flag, fencing token and the worker's drain flag (one round trip).

        Runs in its own thread, outside the task's trace: a span per poll (20 a second) would
        bury the job's own spans; its log lines carry the job's context all the same."""
        logs.bind_job_context(**self.log_context)
        drain_key = get_keys().worker_draining(self.worker)
        lease_s = self.settings.job_lease_s
        renewed = time.monotonic()
        while not self.flags.stop.wait(self.settings.cancel_poll_s):
            renew = None
            if time.monotonic() - renewed >= min(1.0, lease_s / 4):
                renew, renewed = (self.attempt, lease_s), time.monotonic()
            try:
                cancel, attempt, drain = self.store.watch_state(
                    self.tenant, self.plan_id, drain_key, renew
                )
            except Exception as exc:  # Redis restarting: keep planning, retry
                log.warning("cancel poll failed: %s", type(exc).__name__)
                continue
            if renew is not None:
                metrics.lease_renewed("plan")
            self.flags.cancel = self.flags.cancel or cancel
            self.flags.draining = self.flags.draining or drain
            if attempt is not None and attempt != str(self.attempt):
                self.flags.superseded = True

    def on_solution(self, sol: Solution) -> None:
        found_at = time.time()
        seq = self.next_seq
        sol = sol.model_copy(update={"index": seq, "found_at_s": self.prior_s + sol.found_at_s})
        force = sol.cost.max_normal_force_mN_per_mm
        length = sol.cost.length_mm
        cost = objective_named(self.objective).cost(length, force)
        assert cost is not None
        with tracing.tracer().start_as_current_span(
            "capstan.solution.write", attributes={"capstan.solution.index": seq}
        ) as span:
            code, _ = self.store.add_solution(
                self.tenant,
                self.plan_id,
                self.attempt,
                seq,
                cost,
                sol.model_dump_json(),
                force,
                length,
                found_at,
            )
            span.set_attribute("capstan.solution.stored", code == 1)
        if code == 1:
            self.next_seq = seq + 1
            if seq == 0:
                metrics.first_solution(self.objective, sol.found_at_s)
        elif code == -1:
            self.flags.superseded = True
        elif code == -3:  # cannot happen with fencing; resynchronise rather than overwrite
            key = get_keys().plan_solutions(self.tenant, self.plan_id)
            self.next_seq = int(self.store.r.llen(key))

    def _progress_json(self, p: Progress) -> str:
        p = p.model_copy(
            update={"elapsed_s": self.prior_s + p.elapsed_s, "solution_count": self.next_seq}
        )
        return p.model_dump_json()

    def on_progress(self, p: Progress) -> None:
        self.last_elapsed_s = p.elapsed_s
        with tracing.untraced():
            code = self.store.progress(
                self.tenant, self.plan_id, self.attempt, self._progress_json(p), p.elapsed_s
            )
        if code == -1:
            self.flags.superseded = True

    def _hand_back(self, time_limit_s: float, elapsed_s: float) -> str:
        """The worker is shutting down: requeue the job now, progress kept, instead of being
        waited for. A new message rather than a rejected one: Celery logs a rejection with a
        traceback, and the store's outbox covers a death between the two steps."""
        handed = self.store.hand_back(
            self.tenant, self.plan_id, self.attempt, "handed back: worker shutting down", elapsed_s
        )
        if handed != 1:
            return "superseded"
        try:
            enqueue_plan(self.tenant, self.plan_id, time_limit_s)
        except Exception as exc:  # the reaper sends it from the outbox
            log.warning("could not re-send handed-back plan %s: %s", self.plan_id, exc)
            return "handed_back"
        self.store.mark_enqueued(self.tenant, self.plan_id)
        log.info("plan %s handed back: worker shutting down", self.plan_id)
        return "handed_back"

    def _stored_best(self) -> Solution | None:
        """The best solution earlier attempts stored (the last: each improves on the one
        before), for the planner to continue from; None on a first attempt."""
        if self.next_seq == 0:
            return None
        raw = self.store.solutions(self.tenant, self.plan_id, self.next_seq - 1, 1)
        return Solution.model_validate_json(raw[0]) if raw else None

    def run(self) -> str:
        """One delivery, timed and counted (worker/metrics.py)."""
        t0 = time.monotonic()
        status = "failed"
        try:
            status = self._run()
            return status
        except BaseException:
            status, self.failure_reason = "failed", "worker_error"
            raise
        finally:
            if self.attempt:  # this delivery ran the job
                duration_s = time.monotonic() - t0
                log.info(
                    "plan delivery ended: %s after %.2f s, %d solution(s)",
                    status,
                    duration_s,
                    self.next_seq,
                )
                metrics.plan_finished(self.objective, status, duration_s, self.next_seq)
            if status == "exhausted":
                metrics.failed("plan", "attempts_exhausted")
            elif status == "failed":
                metrics.failed("plan", self.failure_reason or "planner_failed")

    def _run(self) -> str:
        from services.planning.anytime import (
            InvalidProblemError,
            PreparationOverrunError,
            run_anytime,
        )

        plan = self.store.get(self.tenant, self.plan_id)
        if plan is None:
            log.warning("plan %s unknown (deleted?)", self.plan_id)
            return "missing"
        started = self.store.start(
            self.tenant,
            self.plan_id,
            plan.anatomy_id,
            self.worker,
            self.settings.max_job_attempts,
            self.settings.job_lease_s,
        )
        if started.outcome == "leased":
            log.info("plan %s runs elsewhere under a live lease: duplicate delivery", self.plan_id)
            metrics.duplicate_delivery("plan")
        elif started.outcome == "run" and started.attempt > 1:
            metrics.redelivered("plan")
        if started.outcome != "run":
            return started.outcome
        self.attempt = started.attempt
        log.info(
            "plan started: attempt %d, %d solution(s) stored", self.attempt, started.solution_count
        )
        self.next_seq = started.solution_count
        self.prior_s = started.run_s_prior
        self.objective = plan.objective

        def finish(status: str, message: str, progress_json: str = "") -> None:
            self.store.finish(
                self.tenant,
                self.plan_id,
                plan.anatomy_id,
                self.attempt,
                status,
                message,
                progress_json,
            )

        remaining_s = plan.time_limit_s - self.prior_s
        if remaining_s <= 0.05:
            status = "succeeded" if self.next_seq else "no_solution"
            finish(status, "time limit reached (the job was redelivered after a worker stopped)")
            return status
        watcher = threading.Thread(target=self._watch, name=f"watch-{self.plan_id}", daemon=True)
        watcher.start()
        try:
            problem = PlanningProblem.model_validate_json(plan.problem_json)
            problem = problem.model_copy(update={"time_limit_s": remaining_s})
            anatomy = prepared = certifier = None
            loaded = ""
            budget_s = self.settings.preparation_budget_s
            if plan.anatomy_id:
                t_load = time.monotonic()
                anatomy, prepared, certifier, source = load_geometry(self.tenant, plan.anatomy_id)
                load_s = time.monotonic() - t_load
                loaded = f"; {source} preparation loaded in {load_s:.2f} s"
                if load_s > budget_s:
                    raise PreparationOverrunError("loading the anatomy", load_s, budget_s)
                budget_s -= load_s
            outcome = run_anytime(
                problem,
                anatomy,
                on_solution=self.on_solution,
                on_progress=self.on_progress,
                should_cancel=self.flags.should_stop,
                initial_cost_bound=started.best_cost if started.best_cost is not None else math.inf,
                prepared=prepared,
                certifier=certifier,
                incumbent=self._stored_best(),
                preparation_budget_s=budget_s,
            )
        except PreparationOverrunError as exc:
            self.failure_reason = "preparation_overrun"
            finish(
                "failed",
                f"{exc.message} (CAPSTAN_PREPARATION_BUDGET_S); solutions found so far are kept",
            )
            return "failed"
        except InvalidProblemError as exc:
            self.failure_reason = "invalid_problem"
            finish("failed", f"the problem cannot be planned: {exc.message}")
            return "failed"
        except SoftTimeLimitExceeded:
            self.failure_reason = "time_limit_backstop"
            finish("failed", "stopped by the worker's time-limit backstop (solutions are kept)")
            return "failed"
        except LookupError as exc:
            self.failure_reason = "anatomy_missing"
            finish("failed", str(exc))
            return "failed"
        except Exception as exc:
            log.exception("planning job failed")
            self.failure_reason = "internal_error"
            finish(
                "failed", f"internal error ({type(exc).__name__}); solutions found so far are kept"
            )
            return "failed"
        finally:
            self.flags.stop.set()
            watcher.join(timeout=2)

        if self.flags.superseded:
            return "superseded"
        progress_json = self._progress_json(outcome.progress)
        if self.flags.draining and not self.flags.cancel:
            return self._hand_back(plan.time_limit_s, outcome.progress.elapsed_s)
        status = outcome.status
        message = outcome.message + loaded
        if status == "cancelled":
            message = f"cancelled on request; {self.next_seq} solution(s) kept"
        elif status == "no_solution" and self.next_seq:
            status, message = "succeeded", "no further improvement after redelivery; " + message
        finish(status, message, progress_json)
        return status


@celery_app.task(name=RUN_PLAN, bind=True, acks_late=True, reject_on_worker_lost=True)
def run_plan(self: Task, tenant: str, plan_id: str) -> str:
    return PlanJob(tenant, plan_id, worker_id(self.request.hostname)).run()


def enqueue_plan(tenant: str, plan_id: str, time_limit_s: float) -> None:
    """Send the job to the planning queue with backstop limits derived from its time limit."""
    s = get_settings()
    ensure_broker()
    run_plan.apply_async(
        args=(tenant, plan_id),
        task_id=plan_id,
        queue="planning",
        soft_time_limit=s.soft_time_limit_s(time_limit_s),
        time_limit=s.hard_time_limit_s(time_limit_s),
    )


def enqueue_prepare_anatomy(tenant: str, anatomy_id: str) -> None:
    ensure_broker()
    prepare_anatomy.apply_async(args=(tenant, anatomy_id), queue="planning")


__all__ = ["PlanJob", "enqueue_plan", "enqueue_prepare_anatomy", "prepare_anatomy", "run_plan"]
