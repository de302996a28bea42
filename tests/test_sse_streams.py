"""Many event streams against a real API process on a private Redis of this module (no worker:
the test writes the plans' events itself, as a worker would).

Forty open streams over four plans hold no Redis connection each: the API's connections stay
within its pool size plus the one shared reader, and when the last stream ends the reader's
and the pool's idle connections close. Every
stream of a plan gets that plan's events exactly once, in order: the replay of what was there
before it connected, then the live ones. The per-tenant cap answers a
429 problem with Retry-After while another tenant is served.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable, Iterator
from typing import Any
from urllib.parse import urlparse

import httpx
import psutil
import pytest
import redis

from services.stores.embedded import EmbeddedRedis
from services.stores.keys import get_keys
from services.stores.redis_conn import STREAM_READER_CLIENT_NAME
from tests.badinput.support import assert_problem, bearer, make_key, sphere_scene, wait_for

pytestmark = pytest.mark.slow

POOL = 10
PER_KEY = 25
PER_TENANT = 40
PLANS = 4
STREAMS_PER_KEY = 20


@pytest.fixture(scope="module")
def sse_redis(tmp_path_factory: pytest.TempPathFactory) -> Iterator[EmbeddedRedis]:
    server = EmbeddedRedis(tmp_path_factory.mktemp("sse-redis"))
    server.start()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def api(sse_redis: EmbeddedRedis, start_api: Callable[..., Any]) -> Any:
    return start_api(
        "api.planning_app:create_app",
        env={
            "REDIS_URL": sse_redis.url,
            "CAPSTAN_API_REDIS_MAX_CONNECTIONS": str(POOL),
            "CAPSTAN_SSE_MAX_STREAMS_PER_KEY": str(PER_KEY),
            "CAPSTAN_SSE_MAX_STREAMS_PER_TENANT": str(PER_TENANT),
            "CAPSTAN_SSE_HEARTBEAT_S": "60",
        },
    )


def _api_redis_ports(api: Any, redis_url: str) -> set[int]:
    """Local ports of the API process's TCP connections to Redis (by the OS, not the app)."""
    port = urlparse(redis_url).port
    return {
        c.laddr.port
        for c in psutil.Process(api.pid).net_connections(kind="tcp")
        if c.raddr and c.raddr.port == port and c.status == psutil.CONN_ESTABLISHED
    }


def _reader_connections(client: redis.Redis, ports: set[int]) -> int:
    return sum(
        1
        for c in client.client_list()
        if c.get("name") == STREAM_READER_CLIENT_NAME and int(c["addr"].rsplit(":", 1)[1]) in ports
    )


def _metric(text: str, name: str) -> float:
    for line in text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[1])
    raise AssertionError(f"{name} not exposed")


class Stream:
    """One open SSE connection, read in the background into ``events``."""

    def __init__(self, client: httpx.AsyncClient, path: str, headers: dict[str, str]) -> None:
        self.events: list[dict[str, str]] = []
        self.opened = asyncio.Event()
        self.task = asyncio.create_task(self._read(client, path, headers))

    async def _read(self, client: httpx.AsyncClient, path: str, headers: dict[str, str]) -> None:
        async with client.stream("GET", path, headers=headers) as r:
            assert r.status_code == 200, await r.aread()
            ev: dict[str, str] = {}
            async for line in r.aiter_lines():
                if line.startswith("retry:"):
                    self.opened.set()
                elif line == "":
                    if "data" in ev:
                        self.events.append(ev)
                    ev = {}
                elif not line.startswith(":"):
                    name, _, value = line.partition(":")
                    ev[name] = value.removeprefix(" ")


def test_many_streams_share_one_reader_and_give_their_connections_back(
    api: Any, sse_redis: EmbeddedRedis
) -> None:
    url = sse_redis.url
    client = redis.Redis.from_url(url, decode_responses=True)
    keys = get_keys()
    tenant, other = "sse-one", "sse-two"
    key_a, key_b = bearer(make_key(url, tenant)), bearer(make_key(url, tenant))
    key_other = bearer(make_key(url, other))
    with httpx.Client(base_url=api.url, timeout=30) as c:
        plans = []
        for seed in range(PLANS):
            r = c.post("/v1/plans", json=sphere_scene("length", seed=seed + 1), headers=key_a)
            assert r.status_code == 202, r.text
            plans.append(r.json()["id"])
        mine = c.post("/v1/plans", json=sphere_scene("length"), headers=key_other).json()["id"]
        for p in plans:
            assert c.get(f"/v1/plans/{p}", headers=key_b).status_code == 200
    before = _api_redis_ports(api, url)

    async def run() -> None:
        limits = httpx.Limits(max_connections=200, max_keepalive_connections=0)
        async with httpx.AsyncClient(base_url=api.url, timeout=60, limits=limits) as ac:
            streams = [
                (plans[i % PLANS], Stream(ac, f"/v1/plans/{plans[i % PLANS]}/events", auth))
                for auth in (key_a, key_b)
                for i in range(STREAMS_PER_KEY)
            ]
            await asyncio.wait_for(asyncio.gather(*(s.opened.wait() for _, s in streams)), 120)

            during = await asyncio.to_thread(_api_redis_ports, api, url)
            assert len(during) <= len(before) + POOL + 1, (len(before), len(during))
            assert await asyncio.to_thread(_reader_connections, client, during) == 1
            metrics = (await ac.get("/metrics")).text
            assert _metric(metrics, "capstan_sse_streams_open") == 2 * STREAMS_PER_KEY
            assert _metric(metrics, "capstan_sse_streams_followed") == PLANS

            # Over the tenant's cap: 429 with Retry-After; another tenant is served meanwhile.
            over = await ac.get(f"/v1/plans/{plans[0]}/events", headers=key_a)
            assert_problem(over, 429, "too-many-streams")
            assert int(over.headers["retry-after"]) > 0
            assert "CAPSTAN_SSE_MAX_STREAMS_PER_TENANT" in over.json()["detail"]
            assert (await ac.get(f"/v1/plans/{mine}", headers=key_other)).status_code == 200

            # A worker's events: each stream of a plan gets exactly its plan's, in order.
            sent: dict[str, list[str]] = {}
            for i, p in enumerate(plans):
                stream = keys.plan_events(tenant, p)
                progress = {"iterations": i, "restarts": 0, "solution_count": 0}
                final = {"status": "cancelled", "message": "cancelled", "final": True}
                # What the API wrote at submission (the queued status), replayed first.
                sent[p] = [entry_id for entry_id, _ in client.xrange(stream)]
                sent[p] += [
                    client.xadd(stream, {"type": "progress", "data": json.dumps(progress)}),
                    client.xadd(stream, {"type": "status", "data": json.dumps(final)}),
                ]
            await asyncio.wait_for(asyncio.gather(*(s.task for _, s in streams)), 120)
            for p, s in streams:
                assert [e["id"] for e in s.events] == sent[p]
                assert [e["event"] for e in s.events[-2:]] == ["progress", "status"]
                assert json.loads(s.events[-2]["data"])["iterations"] == plans.index(p)

            def closed() -> bool:
                text = httpx.get(api.url + "/metrics").text
                return (
                    _metric(text, "capstan_sse_streams_open") == 0
                    and _metric(text, "capstan_sse_streams_followed") == 0
                )

            await asyncio.to_thread(wait_for, closed, 30, "streams and reader to close")

    try:
        asyncio.run(run())
        # With no stream left the reader's connection is closed, and so are the pool's idle
        # ones the burst opened: back to what the API held before the streams.
        wait_for(lambda: _reader_connections(client, _api_redis_ports(api, url)) == 0, 30, "reader")
        wait_for(
            lambda: len(_api_redis_ports(api, url)) <= len(before),
            30,
            f"connections back to {len(before)}",
        )
    finally:
        client.close()
