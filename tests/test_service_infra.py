"""Shared service infrastructure: settings, keys, problems, embedded Redis, auth, workers."""

from __future__ import annotations

import hashlib
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path

import httpx
import pytest
import redis
from fastapi import APIRouter, Depends, Response
from fastapi.responses import StreamingResponse
from fastapi.testclient import TestClient
from pydantic import BaseModel, Field, ValidationError

from api.app_factory import create_service_app
from api.auth import Principal, require
from api.problems import PROBLEM_BASE, ProblemError
from services.settings import Settings
from services.stores.api_keys import ApiKeyStore, is_live_match, secret_digest
from services.stores.embedded import EmbeddedRedis
from services.stores.keys import InvalidKeyComponentError, RedisKeys, is_valid_id, new_id

PROBLEM = "application/problem+json"


def test_settings_env_names(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("REDIS_URL", "redis://example:1/2")
    monkeypatch.setenv("CAPSTAN_API_PORT", "9123")
    s = Settings()
    assert s.redis_url == "redis://example:1/2"
    assert s.api_port == 9123


def test_settings_refuse_visibility_below_longest_job(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAPSTAN_MAX_TIME_LIMIT_S", "3000")
    monkeypatch.setenv("CAPSTAN_VISIBILITY_TIMEOUT_S", "3000")
    with pytest.raises(ValidationError, match="VISIBILITY_TIMEOUT"):
        Settings()


def test_keys_embed_tenant_and_refuse_crafted_components() -> None:
    k = RedisKeys("cap")
    pid = new_id("plan")
    assert is_valid_id(pid, "plan") and not is_valid_id(pid, "anatomy")
    assert k.plan("h1", pid) == f"cap:t:h1:plan:{pid}"
    assert k.plan("h1", pid) != k.plan("h2", pid)
    for bad_tenant in ("", "H1", "a:b", "a*"):
        with pytest.raises(InvalidKeyComponentError):
            k.plan(bad_tenant, pid)
    for bad_id in ("pln_../x", "pln_1:2", pid + ":events", "*"):
        with pytest.raises(InvalidKeyComponentError):
            k.plan("h1", bad_id)


def test_embedded_redis_persists_across_restart(tmp_path: Path) -> None:
    server = EmbeddedRedis(tmp_path)
    server.start()
    port = server.port
    client = redis.Redis.from_url(server.url, decode_responses=True)
    assert client.config_get("appendonly")["appendonly"] == "yes"
    assert client.config_get("appendfsync")["appendfsync"] == "everysec"
    assert client.config_get("maxmemory-policy")["maxmemory-policy"] == "noeviction"
    client.xadd("s", {"a": "1"})
    server.stop()
    with pytest.raises(redis.ConnectionError):
        client.ping()
    server.start()
    assert server.port == port
    assert [f for _, f in client.xrange("s")] == [{"a": "1"}]  # type: ignore[union-attr]
    client.close()
    server.stop()


class _Body(BaseModel):
    time_limit_s: float = Field(gt=0)


def _demo_app(settings: Settings) -> TestClient:
    router = APIRouter(prefix="/v1")

    @router.post("/echo")
    async def echo(body: _Body, p: Principal = Depends(require("plans:write"))) -> dict[str, str]:
        return {"tenant": p.tenant}

    @router.get("/boom")
    async def boom(p: Principal = Depends(require("plans:read"))) -> None:
        raise RuntimeError("secret internal detail")

    @router.get("/gone")
    async def gone() -> None:
        raise ProblemError("not-found", "no such thing")

    @router.get("/events")
    async def events() -> StreamingResponse:
        async def body() -> AsyncIterator[bytes]:
            yield b"data: {}\n\n"

        return StreamingResponse(
            body(), media_type="text/event-stream", headers={"Cache-Control": "no-cache"}
        )

    @router.get("/asset")
    async def asset() -> Response:
        return Response(b"x", media_type="text/css", headers={"Cache-Control": "max-age=60"})

    @router.get("/redis-down")
    async def redis_down() -> None:
        raise redis.ConnectionError("refused")

    app = create_service_app(
        title="t",
        description="d",
        version="0",
        routers=[router],
        queues=("planning",),
        settings=settings,
    )
    return TestClient(app, raise_server_exceptions=False)


def test_problems_auth_and_limits(
    service_settings: None, redis_url: str, tenant: str, api_key: Callable[..., str]
) -> None:
    settings = Settings(max_body_bytes=2048, auth_cache_s=0)
    with _demo_app(settings) as client:
        # 401 without / with a bad key; never a stack trace
        r = client.post("/v1/echo", json={"time_limit_s": 1})
        assert r.status_code == 401 and r.headers["content-type"].startswith(PROBLEM)
        assert r.json()["type"] == PROBLEM_BASE + "unauthorized"
        r = client.post(
            "/v1/echo", json={"time_limit_s": 1}, headers={"Authorization": "Bearer nope"}
        )
        assert r.status_code == 401

        reader = {"Authorization": "Bearer " + api_key(tenant, "plans:read")}
        writer = {"Authorization": "Bearer " + api_key(tenant, "plans:write")}
        r = client.post("/v1/echo", json={"time_limit_s": 1}, headers=reader)
        assert r.status_code == 403 and r.json()["type"] == PROBLEM_BASE + "forbidden"
        r = client.post("/v1/echo", json={"time_limit_s": 1}, headers=writer)
        assert r.status_code == 200 and r.json() == {"tenant": tenant}

        # validation error names the field
        r = client.post("/v1/echo", json={"time_limit_s": -1}, headers=writer)
        body = r.json()
        assert r.status_code == 422 and body["type"] == PROBLEM_BASE + "validation-error"
        assert body["errors"][0]["field"] == "body.time_limit_s"
        assert "greater than 0" in body["detail"]

        r = client.get("/v1/boom", headers=reader)
        assert r.status_code == 500 and "secret" not in r.text and "Traceback" not in r.text
        assert r.json()["request_id"] == r.headers["x-request-id"]

        r = client.get("/v1/redis-down")
        assert r.status_code == 503 and r.headers["retry-after"].isdigit()

        r = client.get("/v1/gone")
        assert r.status_code == 404 and r.json()["detail"] == "no such thing"
        r = client.get("/v1/nowhere")
        assert r.status_code == 404 and r.headers["content-type"].startswith(PROBLEM)

        # body cap: declared length and chunked bodies without Content-Length
        r = client.post("/v1/echo", content=b"x" * 5000, headers=writer)
        assert r.status_code == 413 and r.json()["type"] == PROBLEM_BASE + "payload-too-large"

        def chunks() -> object:
            for _ in range(10):
                yield b"y" * 1000

        r = client.post("/v1/echo", content=chunks(), headers=writer)
        assert r.status_code == 413

        # revoked key
        token = writer["Authorization"].split()[1]
        store = ApiKeyStore(redis.Redis.from_url(redis_url, decode_responses=True))
        assert store.revoke(token.split("_")[1] + "_" + token.split("_")[2])
        r = client.post("/v1/echo", json={"time_limit_s": 1}, headers=writer)
        assert r.status_code == 401


def test_revocation_applies_within_the_auth_cache_ttl(
    service_settings: None, redis_url: str, tenant: str, api_key: Callable[..., str]
) -> None:
    with _demo_app(Settings(auth_cache_s=0.5)) as client:
        token = api_key(tenant, "plans:write")
        h = {"Authorization": "Bearer " + token}
        assert client.post("/v1/echo", json={"time_limit_s": 1}, headers=h).status_code == 200
        store = ApiKeyStore(redis.Redis.from_url(redis_url, decode_responses=True))
        assert store.revoke("_".join(token.split("_")[1:3]))
        time.sleep(0.6)
        assert client.post("/v1/echo", json={"time_limit_s": 1}, headers=h).status_code == 401


def test_revocation_is_immediate_while_rate_limiting_is_on(
    service_settings: None, redis_url: str, tenant: str, api_key: Callable[..., str]
) -> None:
    """The cached key is re-checked in the rate limiter's round trip: no revocation delay."""
    with _demo_app(Settings(auth_cache_s=60.0, rate_limit_per_minute=10_000)) as client:
        token = api_key(tenant, "plans:write")
        h = {"Authorization": "Bearer " + token}
        for _ in range(3):  # the key is verified once, then served from the cache
            assert client.post("/v1/echo", json={"time_limit_s": 1}, headers=h).status_code == 200
        store = ApiKeyStore(redis.Redis.from_url(redis_url, decode_responses=True))
        assert store.revoke("_".join(token.split("_")[1:3]))
        r = client.post("/v1/echo", json={"time_limit_s": 1}, headers=h)
        assert r.status_code == 401 and r.json()["type"].endswith("unauthorized")


def test_one_rule_decides_whether_a_stored_key_accepts_a_secret() -> None:
    d = secret_digest("s3cret")
    assert d == hashlib.sha256(b"s3cret").hexdigest()
    assert is_live_match(d, None, d) and is_live_match(d, "", d)  # never revoked
    assert not is_live_match(d, "1765000000.0", d)  # revoked
    assert not is_live_match(None, None, d)  # no such key
    assert not is_live_match(d, None, secret_digest("other"))
    # the full check on a fetched hash takes the digest the API already computed
    stored = {"sha256": d, "tenant": "t1", "scopes": "plans:read,plans:write", "created_at": "1"}
    rec = ApiKeyStore.verify_fields("apikey_0", d, stored)
    assert rec is not None and rec.tenant == "t1" and rec.scopes == {"plans:read", "plans:write"}
    assert ApiKeyStore.verify_fields("apikey_0", secret_digest("other"), stored) is None
    assert ApiKeyStore.verify_fields("apikey_0", d, {**stored, "revoked_at": "2"}) is None
    assert ApiKeyStore.verify_fields("apikey_0", d, {}) is None


def test_rate_limit_429(service_settings: None, tenant: str, api_key: Callable[..., str]) -> None:
    with _demo_app(Settings(rate_limit_per_minute=3)) as client:
        h = {"Authorization": "Bearer " + api_key(tenant, "plans:write")}
        codes = [
            client.post("/v1/echo", json={"time_limit_s": 1}, headers=h).status_code
            for _ in range(8)
        ]
        # The window may roll over mid-test; at least one request is refused either way.
        assert codes.count(429) >= 1 and codes[0] == 200
        r = client.post("/v1/echo", json={"time_limit_s": 1}, headers=h)
        if r.status_code == 429:
            assert 1 <= int(r.headers["retry-after"]) <= 60


@pytest.mark.slow
def test_worker_heartbeat_makes_api_ready(
    start_worker: Callable[..., object], start_api: Callable[..., object]
) -> None:
    api = start_api("api.planning_app:create_app")
    r = httpx.get(api.url + "/healthz")  # type: ignore[attr-defined]
    assert r.status_code == 200
    worker = start_worker(queues=("planning",))
    r = httpx.get(api.url + "/readyz")  # type: ignore[attr-defined]
    assert r.status_code == 200, r.text
    assert r.json()["checks"]["redis"] == "ok"
    worker.stop()  # type: ignore[attr-defined]


def test_poolless_workers_warm_every_kernel_in_their_main_process() -> None:
    """solo/threads pools run tasks in the main process (no worker_process_init): it warms the
    anatomy kernels itself; a prefork parent (or an unknown pool) must not before it forks."""
    from types import SimpleNamespace

    from celery.concurrency import get_implementation

    from worker.celery_app import tasks_run_in_main_process

    def consumer(pool: str) -> SimpleNamespace:
        return SimpleNamespace(controller=SimpleNamespace(pool_cls=get_implementation(pool)))

    assert tasks_run_in_main_process(consumer("solo"))
    assert tasks_run_in_main_process(consumer("threads"))
    assert not tasks_run_in_main_process(consumer("prefork"))
    assert not tasks_run_in_main_process(SimpleNamespace())


def test_security_headers_on_every_response(
    service_settings: None, tenant: str, api_key: Callable[..., str]
) -> None:
    """JSON (results and problems alike) is never stored by a cache; nothing is sniffed."""
    with _demo_app(Settings(max_body_bytes=2048)) as client:
        writer = {"Authorization": "Bearer " + api_key(tenant, "plans:write,plans:read")}
        responses = {
            "result": client.post("/v1/echo", json={"time_limit_s": 1}, headers=writer),
            "unauthorized": client.post("/v1/echo", json={"time_limit_s": 1}),
            "invalid": client.post("/v1/echo", json={"time_limit_s": -1}, headers=writer),
            "too large": client.post("/v1/echo", content=b"x" * 5000, headers=writer),
            "unhandled": client.get("/v1/boom", headers=writer),
            "unmatched": client.get("/v1/nowhere"),
            "probe": client.get("/healthz"),
            "event stream": client.get("/v1/events"),
        }
        for why, r in responses.items():
            assert r.headers["cache-control"] == "no-store", (why, r.headers)
            assert r.headers["x-content-type-options"] == "nosniff", (why, r.headers)
        assert responses["result"].status_code == 200
        assert responses["unhandled"].status_code == 500
        # other media types keep the caching their route chose
        r = client.get("/v1/asset")
        assert r.headers["cache-control"] == "max-age=60"
        assert r.headers["x-content-type-options"] == "nosniff"
