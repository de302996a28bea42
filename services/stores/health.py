"""What probes and metrics read from Redis: writability, queue depths, memory, live workers.

Kept apart from the resource stores: these reads are about the deployment (the broker's lists,
the server's INFO), never about a tenant's data, so nothing here takes a tenant.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass

import redis.asyncio as aredis

from services.stores.keys import RedisKeys

READINESS_PROBE_TTL_MS = 5000
"""The probe key expires on its own: a probe leaves nothing behind."""


async def probe_writable(client: aredis.Redis, keys: RedisKeys) -> None:
    """SET a short-lived key: raises if Redis is unreachable or refuses writes (a replica,
    ``MISCONF`` after a failed AOF write, ``OOM`` under ``noeviction``), which a PING alone
    would not show."""
    await client.set(keys.readiness_probe(), str(time.time()), px=READINESS_PROBE_TTL_MS)


async def queue_depths(
    client: aredis.Redis, keys: RedisKeys, queues: Iterable[str]
) -> dict[str, int]:
    """Messages waiting in each Celery queue (all its priority lists; not those in flight)."""
    names = list(queues)
    async with client.pipeline(transaction=False) as pipe:
        for q in names:
            for key in keys.broker_queue_lists(q):
                pipe.llen(key)
        lengths = await pipe.execute()
    per_queue = len(lengths) // len(names) if names else 0
    return {q: int(sum(lengths[i * per_queue : (i + 1) * per_queue])) for i, q in enumerate(names)}


async def used_memory_bytes(client: aredis.Redis) -> int:
    """``INFO memory`` ``used_memory``: under ``noeviction`` a full Redis refuses writes."""
    info = await client.info("memory")
    return int(info["used_memory"])


@dataclass(frozen=True)
class WorkerBeat:
    hostname: str
    queues: frozenset[str]
    last_beat_age_s: float


async def live_worker_beats(
    client: aredis.Redis, keys: RedisKeys, ttl_s: float
) -> list[WorkerBeat]:
    """Workers whose heartbeat is younger than ``ttl_s``, with their queues."""
    now = time.time()
    hosts: list[tuple[str, float]] = await client.zrangebyscore(  # type: ignore[assignment]
        keys.worker_heartbeats(), now - ttl_s, "+inf", withscores=True
    )
    if not hosts:
        return []
    queues: list[str | None] = await client.mget(  # type: ignore[assignment]
        [keys.worker_queues(h) for h, _ in hosts]
    )
    return [
        WorkerBeat(h, frozenset(q.split(",")) - {""}, round(max(0.0, now - t), 3))
        for (h, t), q in zip(hosts, queues, strict=True)
        if q
    ]
