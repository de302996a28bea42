"""Prometheus metrics of an API process, served at ``GET /metrics``.

Each app has its own registry (several apps may share a process: tests, ``capstan serve``),
filled by :class:`MetricsMiddleware` for requests and, at scrape time, from Redis for what no
request sees: queue depths, live workers per queue and Redis memory. Those are read from the
queues this API feeds (planning or fitting), so two APIs never report the same series.

Labels are route templates (``/v1/plans/{plan_id}``), methods and status codes only: never a
raw path, an ID, a tenant or anything a request carries.

``/metrics`` answers without an API key by default: Prometheus scrapes from inside the cluster
and the exposition holds no patient data. ``CAPSTAN_METRICS_REQUIRE_ADMIN=true`` makes it need
a key with the ``admin`` scope (Prometheus then sends it as ``authorization: credentials``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any, Protocol

from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response
from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from api.problems import is_outage
from services.settings import Settings
from services.stores import health

UNMATCHED_ROUTE = "unmatched"
"""Route label of a request no route matched (404s of unknown paths): one series for all."""

_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})
"""Methods labelled as themselves; any other is ``other``: a label value a client chooses
must not create series without bound."""

_LATENCY_BUCKETS_S = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)

OPERATIONS_TAG = {
    "name": "operations",
    "description": "Metrics and worker health, for operators.",
}


class StreamSlotCounts(Protocol):
    @property
    def open(self) -> int: ...


class StreamReader(Protocol):
    @property
    def streams(self) -> int: ...


class ApiMetrics:
    """The metric families of one API app."""

    def __init__(self, queues: Sequence[str]) -> None:
        self.queues = tuple(queues)
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.requests = Counter(
            "capstan_http_requests",
            "HTTP requests answered, by method, route template and status code",
            ["method", "route", "status"],
            registry=r,
        )
        self.latency = Histogram(
            "capstan_http_request_duration_seconds",
            "Time from request start to the end of the response body (streams included)",
            ["method", "route", "status"],
            buckets=_LATENCY_BUCKETS_S,
            registry=r,
        )
        self.queue_depth = Gauge(
            "capstan_queue_depth_messages",
            "Messages waiting in a Celery queue (not yet taken by a worker)",
            ["queue"],
            registry=r,
        )
        self.workers_alive = Gauge(
            "capstan_workers_alive",
            "Workers with a fresh heartbeat that consume a queue",
            ["queue"],
            registry=r,
        )
        self.redis_used_memory = Gauge(
            "capstan_redis_used_memory_bytes",
            "Redis INFO memory used_memory (Redis runs with noeviction: full means no writes)",
            registry=r,
        )
        self.rate_limit_unrecorded = Counter(
            "capstan_rate_limit_unrecorded",
            "Reads whose rate-limit count Redis refused (full) and this process counted itself",
            registry=r,
        )
        self.sse_streams_open = Gauge(
            "capstan_sse_streams_open",
            "Event streams (SSE) open on this API process",
            registry=r,
        )
        self.sse_streams_followed = Gauge(
            "capstan_sse_streams_followed",
            "Plan event streams the process's shared reader follows (one XREAD for all)",
            registry=r,
        )
        self.sse_streams_refused = Counter(
            "capstan_sse_streams_refused",
            "Event streams refused (429) by the per-key or per-tenant cap",
            registry=r,
        )
        self.redis_up = Gauge(
            "capstan_redis_up", "1 if Redis answered this scrape, else 0", registry=r
        )
        self.scrape_redis_seconds = Gauge(
            "capstan_metrics_redis_read_seconds",
            "Time this scrape spent reading queue depths, workers and memory from Redis",
            registry=r,
        )

    def watch_streams(
        self, slots: StreamSlotCounts, hub: Callable[[], StreamReader | None]
    ) -> None:
        """Open SSE streams and the streams the shared reader follows, read at scrape time.
        ``hub`` is a getter: the reader exists only while the app runs."""
        self.sse_streams_open.set_function(lambda: float(slots.open))

        def followed() -> float:
            reader = hub()
            return float(reader.streams) if reader is not None else 0.0

        self.sse_streams_followed.set_function(followed)

    def observe_request(self, method: str, route: str, status: int, duration_s: float) -> None:
        labels = (method if method in _METHODS else "other", route, str(status))
        self.requests.labels(*labels).inc()
        self.latency.labels(*labels).observe(duration_s)

    async def refresh_from_redis(self, client: Any, keys: Any, settings: Settings) -> None:
        """Read the scrape-time gauges; on an outage report ``capstan_redis_up 0`` and drop
        the Redis-derived series instead of repeating stale values."""
        t0 = time.perf_counter()
        try:
            depths = await health.queue_depths(client, keys, self.queues)
            beats = await health.live_worker_beats(client, keys, settings.worker_heartbeat_ttl_s)
            memory = await health.used_memory_bytes(client)
        except Exception as exc:
            if not is_outage(exc):
                raise
            self.redis_up.set(0)
            self.queue_depth.clear()
            self.workers_alive.clear()
            self.redis_used_memory.set(float("nan"))
            return
        finally:
            self.scrape_redis_seconds.set(time.perf_counter() - t0)
        self.redis_up.set(1)
        self.redis_used_memory.set(memory)
        for q in self.queues:
            self.queue_depth.labels(q).set(depths[q])
            self.workers_alive.labels(q).set(sum(1 for b in beats if q in b.queues))

    def exposition(self) -> bytes:
        return generate_latest(self.registry)


class MetricsMiddleware:
    """Counts and times every HTTP request by route template and final status.

    Outermost, so the status is the one the client got (500s answered for unhandled
    exceptions, 413s of the body cap); the route template is the one the router matched."""

    def __init__(self, app: ASGIApp, metrics: ApiMetrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        status = 500
        t0 = time.perf_counter()

        async def send_tracking(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, send_tracking)
        finally:
            route = getattr(scope.get("route"), "path", None) or UNMATCHED_ROUTE
            self.metrics.observe_request(
                str(scope.get("method", "")), route, status, time.perf_counter() - t0
            )


def metrics_router(settings: Settings) -> APIRouter:
    """``GET /metrics`` in the Prometheus text format; public unless the setting asks for the
    ``admin`` scope (then the OpenAPI document says so too)."""
    from api.auth import require

    deps = [Depends(require("admin"))] if settings.metrics_require_admin else []
    router = APIRouter(tags=[OPERATIONS_TAG["name"]], dependencies=deps)

    @router.get(
        "/metrics",
        operation_id="getMetrics",
        summary="Prometheus metrics of this API (requests, queues, workers, Redis)",
        response_class=Response,
        responses={
            200: {
                "description": "Prometheus text exposition format",
                "content": {"text/plain": {"schema": {"type": "string"}}},
            }
        },
    )
    async def metrics(request: Request) -> Response:
        state = request.app.state
        m: ApiMetrics = state.metrics
        await m.refresh_from_redis(state.aredis, state.keys, state.settings)
        return Response(m.exposition(), media_type=CONTENT_TYPE_LATEST)

    return router
