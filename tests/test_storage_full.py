"""A full Redis (``maxmemory`` reached, ``noeviction``) against real processes: a planning API
and a Celery worker on a small private Redis of this module.

While it is full: reads are served, writes answer 503 ``storage-full`` with Retry-After and
store nothing, ``/readyz`` says why, and a worker that takes a message meanwhile (the moment
kombu records it as unacknowledged, a write) waits instead of dying. When memory is back the
job that message carries completes.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Callable, Iterator
from typing import Any

import httpx
import pytest
import redis

from services.stores.embedded import EmbeddedRedis
from tests.badinput.support import (
    assert_problem,
    bearer,
    diff_snapshots,
    keyspace_snapshot,
    make_key,
    sphere_scene,
    wait_for,
)

pytestmark = pytest.mark.slow

FILL_VALUE = b"x" * 10_000
FINAL = ("succeeded", "no_solution", "failed", "cancelled")


@pytest.fixture(scope="module")
def full_redis(tmp_path_factory: pytest.TempPathFactory) -> Iterator[EmbeddedRedis]:
    server = EmbeddedRedis(tmp_path_factory.mktemp("storage-full-redis"))
    server.start()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def stack(
    full_redis: EmbeddedRedis,
    start_api: Callable[..., Any],
    start_worker: Callable[..., Any],
) -> tuple[Any, Any]:
    env = {"REDIS_URL": full_redis.url}
    worker = start_worker(queues=("planning",), env=env, timeout_s=400)
    api = start_api("api.planning_app:create_app", env=env)
    return api, worker


def _fill(client: redis.Redis) -> int:
    """Cap memory a little above what is used and write until Redis refuses; then cap it
    below what is used now, so that it stays full (right at the cap, freed client buffers
    would let small writes through again)."""
    used = int(client.info("memory")["used_memory"])
    client.config_set("maxmemory", used + 2_000_000)
    n = 0
    with pytest.raises(redis.exceptions.OutOfMemoryError):
        while n < 100_000:
            client.set(f"test:fill:{n}", FILL_VALUE)
            n += 1
    client.config_set("maxmemory", int(client.info("memory")["used_memory"]) - 1_000_000)
    return n


def _metric(text: str, name: str) -> float:
    for line in text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[1])
    return 0.0


def test_full_redis_serves_reads_refuses_writes_and_the_worker_waits_it_out(
    full_redis: EmbeddedRedis, stack: tuple[Any, Any]
) -> None:
    api, worker = stack
    client = redis.Redis.from_url(full_redis.url)
    tenant = f"full{int(time.time() * 1000) % 10**9}"
    auth = bearer(make_key(full_redis.url, tenant))
    try:
        with httpx.Client(base_url=api.url, timeout=30) as c:
            # The worker's main process is stopped while the plan is queued and Redis fills
            # up, so it takes the message only once Redis refuses writes.
            worker.signal(signal.SIGSTOP)
            try:
                r = c.post("/v1/plans", json=sphere_scene("length", time_limit_s=1.0), headers=auth)
                assert r.status_code == 202, r.text
                plan_id = r.json()["id"]
                assert _fill(client) > 0
            finally:
                worker.signal(signal.SIGCONT)

            # Reads are served although their rate-limit count cannot be stored.
            got = c.get(f"/v1/plans/{plan_id}", headers=auth)
            assert got.status_code == 200, got.text
            assert got.json()["status"] in ("queued", "running")
            listing = c.get("/v1/plans", headers=auth)
            assert listing.status_code == 200, listing.text
            assert plan_id in [p["id"] for p in listing.json()["items"]]

            # Writes: 503 storage-full with Retry-After, and nothing stored.
            ignore = ["capstan:workers*", "capstan:worker:*", "_kombu*", "*unacked*"]
            before = keyspace_snapshot(full_redis.url, ignore)
            for _ in range(2):  # the second hits the per-process key cache path of auth
                w = c.post("/v1/plans", json=sphere_scene("length"), headers=auth)
                body = assert_problem(w, 503, "storage-full")
                assert int(w.headers["retry-after"]) > 0
                assert "full" in body["detail"]
            cancel = c.post(f"/v1/plans/{plan_id}/cancel", headers=auth)
            assert_problem(cancel, 503, "storage-full")
            assert diff_snapshots(before, keyspace_snapshot(full_redis.url, ignore)) == []

            ready = c.get("/readyz")
            body = assert_problem(ready, 503, "storage-full")
            assert body["checks"]["redis"].startswith("storage full"), body
            assert "storage full" in body["detail"]
            assert int(ready.headers["retry-after"]) > 0
            assert c.get("/livez").status_code == 200
            scrape = c.get("/metrics").text
            assert _metric(scrape, "capstan_rate_limit_unrecorded_total") >= 2

            # The worker took the message, could not record it, and waits instead of exiting.
            wait_for(lambda: "refused: redis is full" in worker.output(), 60, "the worker to wait")
            assert worker.alive(), worker.output()[-3000:]
            assert c.get(f"/v1/plans/{plan_id}", headers=auth).json()["status"] == "queued"

            # Memory back: the waiting message is recorded, the job runs and completes.
            client.config_set("maxmemory", 0)
            final = wait_for(
                lambda: (
                    s
                    if (s := c.get(f"/v1/plans/{plan_id}", headers=auth).json())["status"] in FINAL
                    else None
                ),
                120,
                "the plan to finish",
            )
            assert final["status"] == "succeeded", final
            assert worker.alive()
            assert c.get("/readyz").status_code == 200
            again = c.post("/v1/plans", json=sphere_scene("length", time_limit_s=0.5), headers=auth)
            assert again.status_code == 202, again.text
    finally:
        client.config_set("maxmemory", 0)
        for key in client.scan_iter("test:fill:*", count=1000):
            client.delete(key)
        client.close()
