"""Worker heartbeats: how the worker health check, ``GET /v1/admin/workers`` and the
``capstan_workers_alive`` metric know a worker consumes a queue without a broadcast ping (a
busy solo/prefork worker may not answer `celery inspect ping` in time)."""

from __future__ import annotations

import time
from collections.abc import Iterable
from typing import Any

import redis

from services.stores.keys import RedisKeys


def beat(
    client: redis.Redis, keys: RedisKeys, hostname: str, queues: Iterable[str], ttl_s: float
) -> None:
    now = time.time()
    pipe = client.pipeline(transaction=False)
    pipe.zadd(keys.worker_heartbeats(), {hostname: now})
    pipe.set(keys.worker_queues(hostname), ",".join(sorted(queues)), px=int(ttl_s * 1000))
    pipe.zremrangebyscore(keys.worker_heartbeats(), "-inf", now - 10 * ttl_s)
    pipe.execute()


def forget(client: redis.Redis, keys: RedisKeys, hostname: str) -> None:
    pipe = client.pipeline(transaction=False)
    pipe.zrem(keys.worker_heartbeats(), hostname)
    pipe.delete(keys.worker_queues(hostname))
    pipe.execute()


def live_workers(client: redis.Redis, keys: RedisKeys, ttl_s: float) -> dict[str, set[str]]:
    hosts: list[str] = client.zrangebyscore(keys.worker_heartbeats(), time.time() - ttl_s, "+inf")  # type: ignore[assignment]
    if not hosts:
        return {}
    return _pair(hosts, client.mget([keys.worker_queues(h) for h in hosts]))


def _pair(hosts: list[str], queues: Any) -> dict[str, set[str]]:
    """Hosts whose queue entry has not expired -> their queues."""
    return {h: set(q.split(",")) - {""} for h, q in zip(hosts, queues, strict=True) if q}
