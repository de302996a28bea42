"""Anatomy status updates lose only to a DELETE, never to a concurrent write (real Redis)."""

from __future__ import annotations

from typing import Any

import redis

from services.stores.anatomies import AnatomyStore, MeshUpload
from services.stores.keys import RedisKeys


class _RacingPipeline:
    """A real pipeline; the first MULTI is preceded by another client's write to the key,
    so that EXEC fails with a WatchError exactly as it does when a worker races."""

    def __init__(self, inner: Any, other: redis.Redis, key: str, writes: list[int]) -> None:
        self._inner, self._other, self._key, self._writes = inner, other, key, writes

    def __enter__(self) -> _RacingPipeline:
        self._inner.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self._inner.__exit__(*exc)

    def multi(self) -> None:
        if not self._writes:
            self._other.hset(self._key, "status", "ready")  # e.g. the prepare_anatomy task
            self._writes.append(1)
        self._inner.multi()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)


def test_status_update_retries_after_a_concurrent_write_and_fails_after_delete(
    redis_client: redis.Redis, tenant: str
) -> None:
    keys = RedisKeys(f"capstan-test-{tenant}")
    store = AnatomyStore(redis_client, redis_client, keys)
    rec = store.create(
        tenant, [MeshUpload(b"solid x\nendsolid x\n", "a.stl", "obstacle", "a")], [], "h"
    ).record
    assert rec is not None
    key = keys.anatomy(tenant, rec.id)
    writes: list[int] = []
    real_pipeline = redis_client.pipeline

    class Racing(redis.Redis):
        def pipeline(self, transaction: bool = True, shard_hint: Any = None) -> Any:
            return _RacingPipeline(
                real_pipeline(transaction, shard_hint), redis_client, key, writes
            )

    racing = Racing(connection_pool=redis_client.connection_pool)
    racing_store = AnatomyStore(racing, racing, keys)
    assert racing_store.set_status(tenant, rec.id, "failed", error="boom")
    assert writes == [1]  # the race happened, and the update still landed
    got = store.get(tenant, rec.id)
    assert got is not None and got.status == "failed"
    assert store.delete(tenant, rec.id)
    assert not store.set_status(tenant, rec.id, "ready")
    assert redis_client.exists(key) == 0


def test_preparation_attempts_are_leased_fenced_and_bounded(
    redis_client: redis.Redis, tenant: str
) -> None:
    """A delivery under a live lease changes nothing; each lapsed lease counts a lost attempt;
    past the bound the anatomy is ``failed`` with the reason; a superseded attempt's finish is
    refused."""
    keys = RedisKeys(f"capstan-test-{tenant}")
    store = AnatomyStore(redis_client, redis_client, keys)
    rec = store.create(
        tenant, [MeshUpload(b"solid x\nendsolid x\n", "a.stl", "obstacle", "a")], [], "h"
    ).record
    assert rec is not None
    lease = keys.anatomy_lease(tenant, rec.id)
    member = f"{tenant} {rec.id}"
    assert store.start_preparation(tenant, rec.id, 3, 30.0) == ("run", "1")
    assert store.start_preparation(tenant, rec.id, 3, 30.0) == ("leased", "")
    assert redis_client.sismember(keys.preparing_anatomies(), member)
    for attempt in ("2", "3"):
        redis_client.delete(lease)  # the worker died: its lease lapsed
        assert store.start_preparation(tenant, rec.id, 3, 30.0) == ("run", attempt)
    assert store.finish_preparation(tenant, rec.id, "2", "ready") == "fenced"
    redis_client.delete(lease)
    assert store.start_preparation(tenant, rec.id, 3, 30.0) == ("exhausted", "3")
    after = store.get(tenant, rec.id)
    assert after is not None and after.status == "failed"
    assert after.error is not None and "stopped unexpectedly 3 time(s)" in after.error
    assert not redis_client.exists(lease)
    assert not redis_client.sismember(keys.preparing_anatomies(), member)
    assert store.start_preparation(tenant, rec.id, 3, 30.0) == ("terminal", "failed")
