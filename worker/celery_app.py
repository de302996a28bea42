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
from kombu import Queue

from services.settings import get_settings
from services.stores import workers as worker_store
from services.stores.keys import get_keys

PLANNING_QUEUE = "planning"
FITTING_QUEUE = "fitting"
# Loud failure instead of silently using someone's localhost Redis.
_UNSET_BROKER = "redis://redis-url-not-set.invalid:6379/0"

log = logging.getLogger("capstan.worker")


def _includes() -> list[str]:
    mods = ["worker.tasks_planning", "worker.tasks_fitting"]
    return [m for m in mods if importlib.util.find_spec(m) is not None]


def make_celery() -> Celery:
    s = get_settings()
    app = Celery("capstan", include=_includes())
    longest_s = max(s.max_time_limit_s, s.fitting_max_time_s)
    app.conf.update(
        broker_url=s.redis_url or _UNSET_BROKER,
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
        worker_cancel_long_running_tasks_on_connection_loss=True,
        task_soft_time_limit=s.soft_time_limit_s(longest_s),
        task_time_limit=s.hard_time_limit_s(longest_s),
        broker_connection_retry_on_startup=True,
        broker_transport_options={
            "visibility_timeout": s.visibility_timeout_s,
            "global_keyprefix": f"{s.key_prefix}:celery:",
            "socket_timeout": s.redis_socket_timeout_s,
            "socket_connect_timeout": s.redis_socket_timeout_s,
            "retry_on_timeout": True,
        },
        worker_hijack_root_logger=False,
        worker_send_task_events=False,
        task_send_sent_event=False,
        worker_enable_remote_control=True,
    )
    return app


celery_app = make_celery()
app = celery_app  # `celery -A worker.celery_app` finds `app` / `celery`

# --- worker lifecycle ----------------------------------------------------------------------------

_warm = False
_heartbeat_stop = threading.Event()
_heartbeat_thread: threading.Thread | None = None


def warmup_numerics() -> None:
    """Compile every numba kernel once per worker process, never inside a job."""
    global _warm
    if _warm:
        return
    import services.planning as planning

    fn = getattr(planning, "warmup", None)
    if fn is None:
        log.warning("services.planning.warmup() not available; kernels compile on first job")
    else:
        fn()
    _warm = True


@signals.worker_init.connect
def _on_worker_init(**_: Any) -> None:
    # Before the pool forks: prefork children inherit the compiled kernels.
    warmup_numerics()


@signals.worker_process_init.connect
def _on_process_init(**_: Any) -> None:
    warmup_numerics()


def _hostname(sender: Any) -> str:
    name = getattr(sender, "hostname", None) or f"celery@{socket.gethostname()}"
    return f"{name}:{os.getpid()}"


@signals.worker_ready.connect
def _on_worker_ready(sender: Any = None, **_: Any) -> None:
    """Heartbeat thread in the worker's main process (stays responsive while a child plans)."""
    s = get_settings()
    consumer = sender
    try:
        queues = sorted(consumer.app.amqp.queues.consume_from.keys())
    except AttributeError:
        queues = [PLANNING_QUEUE, FITTING_QUEUE]
    hostname = _hostname(consumer)
    from services.stores.redis_conn import get_redis

    client = get_redis(s)
    keys = get_keys()

    def loop() -> None:
        while not _heartbeat_stop.is_set():
            try:
                worker_store.beat(client, keys, hostname, queues, s.worker_heartbeat_ttl_s)
            except Exception as exc:  # Redis restarting: keep trying, readiness follows
                log.warning("heartbeat failed: %s", type(exc).__name__)
            _heartbeat_stop.wait(s.worker_heartbeat_s)
        with contextlib.suppress(Exception):
            worker_store.forget(client, keys, hostname)

    global _heartbeat_thread
    _heartbeat_thread = threading.Thread(target=loop, name="capstan-heartbeat", daemon=True)
    _heartbeat_thread.start()
    log.info("worker ready: %s queues=%s", hostname, ",".join(queues))


@signals.worker_shutdown.connect
def _on_worker_shutdown(**_: Any) -> None:
    """Stop beating and remove our entry so /readyz turns not-ready at once."""
    _heartbeat_stop.set()
    if _heartbeat_thread is not None:
        _heartbeat_thread.join(timeout=5)
