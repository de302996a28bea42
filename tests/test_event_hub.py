"""The shared plan-event reader (api/event_hub.py) against the session's real Redis, in process:
fan-out of one read to every subscriber, the reader's own connection opened and closed with
its subscribers, a newly followed stream woken at once, and the stream caps."""

from __future__ import annotations

import asyncio
import uuid
from collections.abc import Callable

import pytest
import redis
import redis.asyncio as aredis

from api.event_hub import EventHub, StreamSlots, Subscriber, entry_order
from api.problems import ProblemError
from services.stores.redis_conn import STREAM_READER_CLIENT_NAME

LONG_BLOCK_MS = 60_000
"""Longer than any wait below: an entry that arrives at all arrived because the reader was
woken, not because its XREAD timed out and re-read."""


def _reader_connections(client: redis.Redis) -> int:
    return sum(1 for c in client.client_list() if c.get("name") == STREAM_READER_CLIENT_NAME)


def _hub(redis_url: str, block_ms: int = LONG_BLOCK_MS) -> tuple[aredis.Redis, EventHub]:
    pooled = aredis.Redis.from_url(redis_url, decode_responses=True)

    def open_reader() -> aredis.Redis:
        return aredis.Redis.from_url(
            redis_url,
            decode_responses=True,
            single_connection_client=True,
            client_name=STREAM_READER_CLIENT_NAME,
        )

    return pooled, EventHub(pooled, open_reader, block_ms=block_ms)


async def _next_batch(sub: Subscriber) -> list[tuple[str, dict[str, str]]]:
    item = await asyncio.wait_for(sub.queue.get(), 30)
    assert isinstance(item, list), item
    return item


def test_entry_order_compares_numerically() -> None:
    assert entry_order("10-0") > entry_order("9-5")
    assert entry_order("9-10") > entry_order("9-9")
    assert entry_order("0-0") < entry_order("1-0")


def test_one_read_reaches_every_subscriber_and_the_reader_leaves_with_them(
    redis_url: str, redis_client: redis.Redis
) -> None:
    base = _reader_connections(redis_client)
    a = f"test:hub:{uuid.uuid4().hex}"
    b = f"test:hub:{uuid.uuid4().hex}"
    running = f"test:hub:plan:{uuid.uuid4().hex}"
    redis_client.hset(running, "status", "running")
    redis_client.xadd(a, {"type": "progress", "data": "{}"})

    async def run() -> None:
        pooled, hub = _hub(redis_url)
        try:
            async with (
                hub.subscribe(a, running) as s1,
                hub.subscribe(a, running) as s2,
            ):
                # One reader connection for both subscribers of the stream.
                assert hub.streams == 1 and hub.reading
                await asyncio.sleep(0)
                new_id = await pooled.xadd(a, {"type": "progress", "data": '{"n": 1}'})
                for sub in (s1, s2):
                    got = await _next_batch(sub)
                    # Only what came after subscribing: the older entry is the replay's job.
                    assert [e[0] for e in got] == [new_id]
                    assert got[0][1] == {"type": "progress", "data": '{"n": 1}'}
                # A stream followed for the first time is read although the reader is
                # blocked in an XREAD without it (LONG_BLOCK_MS): the hub woke it.
                async with hub.subscribe(b, running) as s3:
                    assert hub.streams == 2
                    b_id = await pooled.xadd(b, {"type": "progress", "data": "{}"})
                    assert [e[0] for e in await _next_batch(s3)] == [b_id]
                    assert s1.queue.empty() and s2.queue.empty()
                    assert await asyncio.to_thread(_reader_connections, redis_client) == base + 1
            assert hub.streams == 0
            # The last subscriber left: the reader stops and closes its connection.
            for _ in range(600):
                if not hub.reading:
                    break
                await asyncio.sleep(0.05)
            assert not hub.reading
            assert await asyncio.to_thread(_reader_connections, redis_client) == base
        finally:
            await hub.close()
            await pooled.aclose()

    asyncio.run(run())


def test_quiet_stream_of_a_finished_or_deleted_plan_is_announced(
    redis_url: str, redis_client: redis.Redis
) -> None:
    stream = f"test:hub:{uuid.uuid4().hex}"
    status_key = f"test:hub:plan:{uuid.uuid4().hex}"
    redis_client.hset(status_key, "status", "running")

    async def run() -> None:
        pooled, hub = _hub(redis_url, block_ms=200)
        try:
            async with hub.subscribe(stream, status_key) as sub:
                await pooled.hset(status_key, "status", "succeeded")
                assert await asyncio.wait_for(sub.queue.get(), 30) == "ended"
            redis_client.delete(status_key)
            async with hub.subscribe(stream, status_key) as sub:
                assert await asyncio.wait_for(sub.queue.get(), 30) == "ended"
        finally:
            await hub.close()
            await pooled.aclose()

    asyncio.run(run())


def _refused(acquire: Callable[[], object]) -> ProblemError:
    with pytest.raises(ProblemError) as info:
        acquire()
    return info.value


def test_stream_slots_cap_per_key_and_per_tenant_and_give_back() -> None:
    slots = StreamSlots(per_key=2, per_tenant=3)
    a1 = slots.acquire("key-a", "t1")
    slots.acquire("key-a", "t1")
    err = _refused(lambda: slots.acquire("key-a", "t1"))
    assert err.kind == "too-many-streams" and err.status == 429
    assert "CAPSTAN_SSE_MAX_STREAMS_PER_KEY" in (err.detail or "")
    assert int(err.headers["Retry-After"]) > 0
    slots.acquire("key-b", "t1")
    err = _refused(lambda: slots.acquire("key-c", "t1"))
    assert "CAPSTAN_SSE_MAX_STREAMS_PER_TENANT" in (err.detail or "")
    slots.acquire("key-d", "t2")  # another tenant is not affected
    a1()
    a1()  # releasing twice gives back one slot only
    assert slots.open == 3
    slots.acquire("key-a", "t1")
    _refused(lambda: slots.acquire("key-b", "t1"))
