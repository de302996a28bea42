"""The Celery app: queues ``planning`` and ``fitting`` on the Redis broker.

Delivery is at-least-once by design (``acks_late`` + reject on worker loss + visibility timeout
above the longest job); tasks make that safe by being idempotent per job ID (see
worker/tasks_planning.py). Soft/hard time limits are backstops behind the planner's own deadline.

Start a worker: ``celery -A worker.celery_app worker -Q planning,fitting -c 1``.
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import os
import socket
import threading
from typing import Any

from celery import Celery, signals
from celery.exceptions import Reject
from kombu import Queue

from services.observability import logs, tracing
from services.settings import SettingsError, exit_on_bad_settings, get_settings
from services.stores import workers as worker_store
from services.stores.keys import get_keys
from worker import metrics as worker_metrics
from worker.broker import broker_config

PLANNING_QUEUE = "planning"
UNENQUEUED_GRACE_S = 30.0
"""A stored job whose message is not confirmed sent after this long is re-sent."""
FITTING_QUEUE = "fitting"
# Loud failure instead of silently using someone's localhost Redis.
_UNSET_BROKER = "redis://redis-url-not-set.invalid:6379/0"

log = logging.getLogger("capstan.worker")

REQUEST_ID_HEADER = "capstan_request_id"
"""Message header carrying the id of the HTTP request that enqueued the task (Celery makes a
message's headers attributes of ``task.request`` in the worker)."""

JOB_ID_FIELDS: dict[str, str] = {}
"""Task name -> the log field its job id fills (``plan_id``, ``anatomy_id``, ``fit_id``); every
job task takes ``(tenant, job_id)``. Each task module registers its own tasks."""


class _HandBackIsNotAnError(logging.Filter):
    """Celery logs every rejected task with a traceback; a job handed back on shutdown
    (``Reject`` with requeue) is the planned drain, so its line keeps the reason only."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info and isinstance(record.exc_info[1], Reject):
            record.exc_info = None
            record.exc_text = None
        return True


logging.getLogger("celery.app.trace").addFilter(_HandBackIsNotAnError())


def _includes() -> list[str]:
    mods = ["worker.tasks_planning", "worker.tasks_fitting"]
    return [m for m in mods if importlib.util.find_spec(m) is not None]


def make_celery() -> Celery:
    """The app, built at import: an invalid setting ends the worker here, as one line with
    exit status 2, before Celery starts connecting."""
    try:
        s = get_settings()
    except SettingsError as exc:
        exit_on_bad_settings(exc)
    app = Celery("capstan", include=_includes())
    longest_s = max(s.max_time_limit_s, s.fitting_max_time_s)
    broker_url, transport, sentinel_options = broker_config(s.redis_url or _UNSET_BROKER)
    app.conf.update(
        broker_url=broker_url,
        # kombu's Redis transport whose bookkeeping writes wait out a full Redis
        # (worker/broker.py); any other Redis error in the consumer restarts the consumer
        # instead of ending the worker.
        broker_transport=transport,
        broker_channel_error_retry=True,
        result_backend=None,
        task_ignore_result=True,
        task_serializer="json",
        accept_content=["json"],
        task_queues=(Queue(PLANNING_QUEUE), Queue(FITTING_QUEUE)),
        task_default_queue=PLANNING_QUEUE,
        task_routes={
            "capstan.planning.*": {"queue": PLANNING_QUEUE},
            "capstan.fitting.*": {"queue": FITTING_QUEUE},
        },
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        task_acks_on_failure_or_timeout=True,
        worker_prefetch_multiplier=1,
        # A Redis restart must not kill running jobs: task code retries through the outage
        # (worker_redis) and finishes; the late ack may be lost, so the message comes back
        # after the visibility timeout and is skipped (job already terminal).
        worker_cancel_long_running_tasks_on_connection_loss=False,
        task_soft_time_limit=s.soft_time_limit_s(longest_s),
        task_time_limit=s.hard_time_limit_s(longest_s),
        broker_connection_retry_on_startup=True,
        broker_transport_options={
            "visibility_timeout": s.visibility_timeout_s,
            "global_keyprefix": get_keys().broker_prefix(),
            "socket_timeout": s.redis_socket_timeout_s,
            "socket_connect_timeout": s.redis_socket_timeout_s,
            "retry_on_timeout": True,
            **sentinel_options,
        },
        worker_hijack_root_logger=False,
        worker_send_task_events=False,
        task_send_sent_event=False,
        worker_enable_remote_control=True,
    )
    return app


celery_app = make_celery()
app = celery_app  # `celery -A worker.celery_app` finds `app` / `celery`


def ensure_broker() -> None:
    """Follow the current settings' REDIS_URL before sending a task.

    The app reads its broker URL at import; a process whose settings change afterwards (the
    test-suite, a CLI that sets REDIS_URL late) would otherwise publish to the old broker.
    Call before ``apply_async`` from API code; cheap when nothing changed.
    """
    url, transport, sentinel_options = broker_config(get_settings().redis_url or _UNSET_BROKER)
    if celery_app.conf.broker_url == url:
        return
    celery_app.conf.broker_url = url
    celery_app.conf.broker_transport = transport
    options = dict(celery_app.conf.broker_transport_options or {})
    options.pop("master_name", None)
    options.pop("sentinel_kwargs", None)
    celery_app.conf.broker_transport_options = {**options, **sentinel_options}
    pool = celery_app._pool
    if pool is not None:
        with contextlib.suppress(Exception):
            pool.force_close_all()
        celery_app._pool = None
    celery_app.amqp._producer_pool = None


# --- worker lifecycle ----------------------------------------------------------------------------

_warm = False
_warm_meshes = False
_heartbeat_stop = threading.Event()
_heartbeat_thread: threading.Thread | None = None


def warmup_numerics(*, meshes: bool = True) -> None:
    """Compile every numba kernel once per worker process, never inside a job.

    ``meshes=False`` in the prefork parent: the anatomy kernels start numba's parallel
    thread pool, which must not exist before a fork; each pool child warms them itself."""
    global _warm, _warm_meshes
    import services.planning as planning

    if not _warm:
        planning.warmup(meshes=False)
        _warm = True
    if meshes and not _warm_meshes:
        planning.warmup_meshes()
        _warm_meshes = True


_WORKER_ID_ENV = "CAPSTAN_WORKER_ID"


def worker_id(hostname: str | None = None) -> str:
    """``<celery hostname>:<main pid>``: the identity used for heartbeats and drain flags.

    Set in the main process before the pool forks, so prefork children report their parent.
    """
    wid = os.environ.get(_WORKER_ID_ENV)
    if wid:
        return wid
    return f"{hostname or 'celery@' + socket.gethostname()}:{os.getpid()}"


_redis_clients: dict[tuple[int, bool], Any] = {}


def worker_redis(binary: bool = False) -> Any:
    """Redis client for task code: retries with backoff through a short Redis outage
    (restart with AOF) instead of failing the job. One per process and kind, created lazily
    so a forked child never shares its parent's sockets."""
    key = (os.getpid(), binary)
    client = _redis_clients.get(key)
    if client is None:
        import redis
        from redis.backoff import ExponentialBackoff
        from redis.retry import Retry

        from services.stores.redis_conn import sync_client

        s = get_settings()
        client = sync_client(
            s.redis_url or _UNSET_BROKER,
            decode_responses=not binary,
            socket_timeout=s.redis_socket_timeout_s,
            socket_connect_timeout=s.redis_socket_timeout_s,
            retry=Retry(ExponentialBackoff(cap=1.0, base=0.05), retries=30),
            retry_on_error=[redis.ConnectionError, redis.TimeoutError, redis.BusyLoadingError],
            health_check_interval=30,
        )
        _redis_clients[key] = client
    return client


# --- one log stream, traces ----------------------------------------------------------------------


@signals.setup_logging.connect
def _on_setup_logging(loglevel: int | None = None, **_: Any) -> None:
    """Celery's own logging replaced by the APIs' JSON pipeline (services/observability/logs.py).

    Connecting this signal is what stops Celery from installing its plain-text handlers (it
    then sends no ``after_setup_logger`` / ``after_setup_task_logger`` either): its loggers,
    the task loggers included, reach our handler through the root logger, at the worker's
    ``-l`` level. Whatever is printed to stdout/stderr (a library's warning) becomes a log line
    too, instead of a line of plain text in the stream."""
    logs.configure_logging(get_settings().log_level, root_level=loglevel)
    # numba logs each compilation step at DEBUG (bytecode and IR dumps): nothing an operator
    # reads, and hundreds of thousands of lines when a worker at -l debug compiles afresh
    logging.getLogger("numba").setLevel(max(loglevel or logging.INFO, logging.INFO))
    celery_app.log.redirect_stdouts_to_logger(
        logging.getLogger("celery.redirected"), loglevel=logging.WARNING
    )


@signals.celeryd_after_setup.connect
def _no_banner(sender: Any = None, instance: Any = None, **_: Any) -> None:
    """Celery prints a multi-line plain-text banner next; the same facts go out as one JSON
    line when the worker is ready (``_on_worker_ready``)."""
    if instance is not None:
        instance.quiet = True


@signals.before_task_publish.connect
def _send_request_id(headers: dict[str, Any] | None = None, **_: Any) -> None:
    """Enqueued from inside an HTTP request: the task's log lines will carry its request id.
    (The trace context travels in the same headers, put there by the Celery instrumentation
    when tracing is on.)"""
    rid = logs.current_request_id()
    if rid is not None and headers is not None:
        headers.setdefault(REQUEST_ID_HEADER, rid)


@signals.task_prerun.connect
def _bind_task_context(task: Any = None, args: Any = None, **_: Any) -> None:
    """Every log line of a job's delivery carries its tenant, its id and, when an HTTP request
    enqueued it, that request's id."""
    field_name = JOB_ID_FIELDS.get(task.name) if task is not None else None
    if field_name is None or not args or len(args) < 2:
        logs.clear_job_context()
        return
    rid = task.request.get(REQUEST_ID_HEADER)
    logs.bind_job_context(
        request_id=rid if logs.is_request_id(rid) else "",
        tenant=str(args[0]),
        **{field_name: str(args[1])},
    )


@signals.task_postrun.connect
def _clear_task_context(**_: Any) -> None:
    logs.clear_job_context()


@signals.worker_init.connect
def _on_worker_init(sender: Any = None, **_: Any) -> None:
    os.environ[_WORKER_ID_ENV] = (
        f"{getattr(sender, 'hostname', None) or 'celery@' + socket.gethostname()}:{os.getpid()}"
    )
    # Before the pool forks: prefork children inherit the compiled kernels (all but the
    # anatomy kernels, which start a thread pool; the children warm those themselves) and
    # the metrics' multiprocess directory.
    worker_metrics.setup(get_settings())
    tracing.configure_tracing(get_settings(), "capstan-worker")
    _prune_kernel_caches()
    warmup_numerics(meshes=False)


def _prune_kernel_caches() -> None:
    from services.kernel_cache import prune_kernel_caches

    try:
        removed = prune_kernel_caches(get_settings().kernel_cache_max_age_days * 24 * 3600)
    except OSError as exc:  # a shared volume another machine prunes at the same time
        log.warning("kernel cache pruning failed: %s", exc)
        return
    if removed:
        log.info("removed %d kernel cache(s) of versions unused for long", len(removed))


@signals.worker_process_init.connect
def _on_process_init(**_: Any) -> None:
    # Planning is throughput work; API latency (polls, SSE) wins when both share cores.
    nice = get_settings().worker_nice
    if nice:
        with contextlib.suppress(OSError):
            os.nice(nice)
    warmup_numerics()


def tasks_run_in_main_process(consumer: Any) -> bool:
    """True for pools without child processes (solo, threads): their tasks run in the worker's
    main process, so no ``worker_process_init`` warms the anatomy kernels. Unknown -> False
    (a prefork parent must not start numba's thread pool before it forks)."""
    from celery.concurrency.prefork import TaskPool as PreforkPool

    pool_cls = getattr(getattr(consumer, "controller", None), "pool_cls", None)
    return isinstance(pool_cls, type) and not issubclass(pool_cls, PreforkPool)


@signals.worker_ready.connect
def _on_worker_ready(sender: Any = None, **_: Any) -> None:
    """Heartbeat thread in the worker's main process (stays responsive while a child plans)."""
    s = get_settings()
    consumer = sender
    if tasks_run_in_main_process(consumer):
        warmup_numerics()  # before the first heartbeat announces the worker
    try:
        queues = sorted(consumer.app.amqp.queues.consume_from.keys())
    except AttributeError:
        queues = [PLANNING_QUEUE, FITTING_QUEUE]
    hostname = worker_id(getattr(consumer, "hostname", None))
    client = worker_redis()
    keys = get_keys()

    def loop() -> None:
        beats = 0
        while not _heartbeat_stop.is_set():
            try:
                worker_store.beat(client, keys, hostname, queues, s.worker_heartbeat_ttl_s)
                _reap(client, keys, s.worker_heartbeat_ttl_s, queues)
                if beats % SWEEP_EVERY_BEATS == 0:
                    _sweep_prepared(client)
                    if PLANNING_QUEUE in queues:
                        _sweep_expired_plans(client, keys)
            except Exception as exc:  # Redis restarting: keep trying, readiness follows
                log.warning("heartbeat failed: %s", type(exc).__name__)
            beats += 1
            _heartbeat_stop.wait(s.worker_heartbeat_s)
        with contextlib.suppress(Exception):
            worker_store.forget(client, keys, hostname)

    global _heartbeat_thread
    _heartbeat_thread = threading.Thread(target=loop, name="capstan-heartbeat", daemon=True)
    _heartbeat_thread.start()
    worker_metrics.serve(s)
    log.info("worker ready: %s queues=%s", hostname, ",".join(queues))


SWEEP_EVERY_BEATS = 5
"""Every this many heartbeats, this machine's copies of deleted anatomies are removed, and
the tenants' plan listings lose the entries of plans that retention expired."""


def _sweep_expired_plans(client: Any, keys: Any) -> None:
    from services.stores.plans import sweep_expired_plans

    removed = sweep_expired_plans(client, keys)
    if removed:
        log.info("removed %d expired plan(s) from the tenants' listings", removed)


def _sweep_prepared(client: Any) -> None:
    """Delete local copies of prepared anatomies whose anatomy no longer exists."""
    from services.stores.anatomies import AnatomyStore
    from services.stores.prepared import LocalPreparedCache

    s = get_settings()
    anatomies = AnatomyStore(client, client)

    def exists(owner: str) -> bool:
        tenant, _, anatomy_id = owner.partition(".")
        if tenant == "hash":
            return True  # a scene planned from files, not an uploaded anatomy
        return anatomies.get(tenant, anatomy_id) is not None

    removed = LocalPreparedCache(s.prepared_cache_dir, s.prepared_cache_max_bytes).sweep(exists)
    if removed:
        log.info("removed %d local prepared-anatomy file(s) of deleted anatomies", removed)


def _reap(client: Any, keys: Any, ttl_s: float, queues: list[str]) -> None:
    """Re-send jobs (of the queues this worker serves) whose lease lapsed or whose message
    never reached the broker."""
    if FITTING_QUEUE in queues:
        _reap_fits(client, keys, ttl_s)
    if PLANNING_QUEUE not in queues:
        return
    from services.stores.plans import reap_orphans, reap_unenqueued
    from worker.tasks_planning import enqueue_plan

    _reap_preparations(client, keys, ttl_s)

    orphans = reap_orphans(client, keys, lock_s=3 * ttl_s)
    lost = reap_unenqueued(client, keys, older_than_s=UNENQUEUED_GRACE_S)
    for why, jobs in (
        ("its lease lapsed (worker or task died)", orphans),
        ("never reached the broker", lost),
    ):
        for tenant, plan_id in jobs:
            limit = client.hget(keys.plan(tenant, plan_id), "time_limit_s")
            log.warning("re-enqueueing %s: %s", plan_id, why)
            enqueue_plan(tenant, plan_id, float(limit or 0.0))


def _reap_preparations(client: Any, keys: Any, ttl_s: float) -> None:
    from services.stores.anatomies import (
        reap_orphaned_preparations,
        reap_unenqueued_preparations,
    )
    from worker.tasks_planning import enqueue_prepare_anatomy

    orphans = reap_orphaned_preparations(client, keys, lock_s=3 * ttl_s)
    lost = reap_unenqueued_preparations(client, keys, older_than_s=UNENQUEUED_GRACE_S)
    for why, anatomies in (
        ("its lease lapsed (worker died)", orphans),
        ("never reached the broker", lost),
    ):
        for tenant, anatomy_id in anatomies:
            log.warning("re-sending the preparation of %s: %s", anatomy_id, why)
            # the next delivery counts a lost attempt: bounded, ends `failed` with the reason
            enqueue_prepare_anatomy(tenant, anatomy_id)


def _reap_fits(client: Any, keys: Any, ttl_s: float) -> None:
    from services.stores.datasets import FitJobStore, StoreNotFoundError, reap_fit_orphans
    from worker.tasks_fitting import enqueue_fit

    jobs = FitJobStore(client, keys)
    for tenant, job_id in reap_fit_orphans(client, keys, lock_s=3 * ttl_s):
        try:
            limit_s = jobs.get(tenant, job_id).request.time_limit_s
        except StoreNotFoundError:
            continue
        log.warning("re-enqueueing %s: its lease lapsed (worker or task died)", job_id)
        # the next delivery counts an attempt: bounded, ends `failed` (worker-lost)
        enqueue_fit(tenant, job_id, limit_s)


@signals.worker_shutting_down.connect
def _on_worker_shutting_down(how: str = "", **_: Any) -> None:
    """Warm shutdown: tell our running jobs to hand themselves back (they requeue at once
    instead of being waited for, and resume elsewhere from the stored best cost)."""
    log.info("worker shutting down (%s)", how.lower() or "warm")
    try:
        worker_redis().set(get_keys().worker_draining(worker_id()), "1", ex=3600)
    except Exception as exc:
        log.warning("could not flag drain: %s", type(exc).__name__)


@signals.worker_shutdown.connect
def _on_worker_shutdown(**_: Any) -> None:
    """Stop beating and remove our entry so /readyz turns not-ready at once."""
    _heartbeat_stop.set()
    if _heartbeat_thread is not None:
        _heartbeat_thread.join(timeout=5)
    worker_metrics.shutdown()
