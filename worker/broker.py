"""The Redis broker transport, made to wait out a full Redis instead of crashing the worker.

Under ``maxmemory`` with ``noeviction`` Redis refuses every command that may grow memory. The
worker's main process issues such commands on its own, outside any task: when it takes a
message it records it as unacknowledged (ZADD + HSET), and when it hands a message back
(worker lost, visibility timeout) it pushes it onto the queue again. kombu raises the refusal
as a channel error, which Celery does not treat as recoverable, so the main process used to
exit, and the message it had just taken off the queue was gone with it.

:class:`Transport` keeps kombu's Redis transport and retries exactly those bookkeeping writes
with a capped backoff while Redis is full. Nothing is lost meanwhile: the message taken off the
queue stays in this process until its record is written, a hand-back is one MULTI/EXEC (Redis
discards it whole when one of its commands is refused), and an acknowledgement only deletes.
The wait ends when Redis has memory again, or when the worker is asked to stop.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any, TypeVar

from kombu.transport import redis as kombu_redis

from services.stores.redis_conn import celery_broker, is_storage_full

T = TypeVar("T")

FULL_RETRY_FIRST_S = 0.1
FULL_RETRY_CAP_S = 5.0
"""Backoff between attempts while Redis is full: quick for a blip, then one try every 5 s."""

log = logging.getLogger("capstan.worker.broker")


def _stopping() -> bool:
    from celery.worker import state

    return bool(state.should_stop or state.should_terminate)


def retry_while_full(
    action: Callable[[], T],
    what: str,
    *,
    stopping: Callable[[], bool] = _stopping,
    sleep: Callable[[float], None] = time.sleep,
) -> T:
    """``action()``, retried with capped exponential backoff while Redis refuses it for lack of
    memory. Any other error, or a refusal once the worker is stopping, propagates."""
    delay_s = FULL_RETRY_FIRST_S
    waited = False
    while True:
        try:
            result = action()
        except Exception as exc:
            if not is_storage_full(exc) or stopping():
                raise
            if not waited:
                log.warning("broker %s refused: redis is full; retrying until it has memory", what)
                waited = True
            sleep(delay_s)
            delay_s = min(delay_s * 2, FULL_RETRY_CAP_S)
            continue
        if waited:
            log.warning("broker %s done: redis accepts writes again", what)
        return result


class QoS(kombu_redis.QoS):
    """kombu's unacked-message bookkeeping, each write retried while Redis is full."""

    def append(self, message: Any, delivery_tag: Any) -> None:
        retry_while_full(lambda: super(QoS, self).append(message, delivery_tag), "delivery record")

    def ack(self, delivery_tag: Any) -> None:
        retry_while_full(lambda: super(QoS, self).ack(delivery_tag), "ack")

    def reject(self, delivery_tag: Any, requeue: bool = False) -> None:
        retry_while_full(lambda: super(QoS, self).reject(delivery_tag, requeue), "reject")

    def restore_by_tag(self, tag: Any, client: Any = None, leftmost: bool = False) -> None:
        retry_while_full(
            lambda: super(QoS, self).restore_by_tag(tag, client, leftmost), "message restore"
        )


class Channel(kombu_redis.Channel):
    QoS = QoS


class Transport(kombu_redis.Transport):
    """``broker_transport`` of the Celery app (worker/celery_app.py) on a single Redis."""

    Channel = Channel


class SentinelChannel(kombu_redis.SentinelChannel):
    QoS = QoS


class SentinelTransport(kombu_redis.SentinelTransport):
    """``broker_transport`` when ``REDIS_URL`` names a Sentinel set: kombu's Sentinel
    transport (it asks the sentinels for the primary on every reconnect) with the same
    bookkeeping writes that wait out a full Redis."""

    Channel = SentinelChannel


TRANSPORT = f"{__name__}:Transport"
SENTINEL_TRANSPORT = f"{__name__}:SentinelTransport"


def broker_config(redis_url: str) -> tuple[str, str, dict[str, Any]]:
    """``(broker_url, broker_transport, extra transport options)`` for ``REDIS_URL``."""
    url, options = celery_broker(redis_url)
    return url, (SENTINEL_TRANSPORT if options else TRANSPORT), options
