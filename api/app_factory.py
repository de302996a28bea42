"""Shared FastAPI app factory for the planning and fitting services.

Both apps get the same: problem+json handlers, request IDs + structured access logs (no bodies,
no file names, no free text), a request-body cap that also covers chunked uploads, Redis
clients on ``app.state`` (``redis`` sync text, ``redis_bin`` sync bytes, ``aredis`` asyncio
text), the probes ``/livez`` (alias ``/healthz``) + ``/readyz``, ``/metrics``,
``/v1/admin/workers``, and ``/docs`` + ``/redoc`` served offline (api/docs_pages.py).
"""

from __future__ import annotations

import difflib
import gc
import importlib
import json
import time
import uuid
from collections.abc import AsyncIterator, Iterable, Sequence
from contextlib import asynccontextmanager
from typing import Any

import structlog
from fastapi import APIRouter, Depends, FastAPI, Request
from fastapi.responses import JSONResponse
from redis.exceptions import RedisError
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from api.docs_pages import install_offline_docs
from api.event_hub import EventHub, StreamSlots
from api.metrics import OPERATIONS_TAG, ApiMetrics, MetricsMiddleware, metrics_router
from api.problems import (
    PROBLEM_KINDS,
    PROBLEM_MEDIA_TYPE,
    STORAGE_FULL_RETRY_AFTER_S,
    ProblemError,
    install_problem_handlers,
    is_outage,
    problem_response,
    problem_responses,
    unhandled_exception_response,
)
from api.response_headers import RESPONSE_HEADERS
from api.shutdown import ShutdownNotice
from services.observability.logs import configure_logging
from services.observability.tracing import api_telemetry, configure_tracing
from services.settings import Settings, SettingsError, exit_on_bad_settings, get_settings
from services.stores.health import probe_writable
from services.stores.keys import get_keys
from services.stores.redis_conn import (
    get_redis,
    is_storage_full,
    make_async_redis,
    make_async_stream_reader,
)

EVENT_READ_BLOCK_MS = 1000
"""Longest block of the shared event reader's XREAD: below the client socket timeout, and the
most a newly followed stream waits before the reader includes it."""


class BodyLimitMiddleware:
    """413 problem once a body exceeds the cap, counted as it streams (Content-Length may lie
    or be absent with chunked transfer encoding)."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope.get("headers", []):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = -1
                if declared > self.max_bytes or declared < 0:
                    await self._reject(scope, receive, send)
                    return
        received = 0
        exceeded = False
        rejected = False

        async def limited_receive() -> Message:
            nonlocal received, exceeded
            if exceeded:
                return {"type": "http.disconnect"}
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    # Frameworks wrap exceptions raised while parsing (FastAPI -> 400), so
                    # end the body as a disconnect and replace whatever response follows.
                    exceeded = True
                    return {"type": "http.disconnect"}
            return message

        async def guarded_send(message: Message) -> None:
            nonlocal rejected
            if exceeded:
                if not rejected:
                    rejected = True
                    await self._reject(scope, receive, send)
                return
            await send(message)

        try:
            await self.app(scope, limited_receive, guarded_send)
        except Exception:
            if not exceeded:
                raise
        if exceeded and not rejected:
            await self._reject(scope, receive, send)

    async def _reject(self, scope: Scope, receive: Receive, send: Send) -> None:
        resp = problem_response(
            "payload-too-large",
            f"the request body exceeds {self.max_bytes} bytes (CAPSTAN_MAX_BODY_BYTES)",
            instance=scope.get("path"),
            headers={"Connection": "close"},
        )
        await resp(scope, receive, send)


_NO_STORE_MEDIA_TYPES = (b"application/json", b"text/event-stream")


class SecurityHeadersMiddleware:
    """``X-Content-Type-Options: nosniff`` on every response; ``Cache-Control: no-store`` on
    every JSON (problems included) and event-stream response.

    API JSON carries patient-derived data (plans, anatomies, datasets, fits) and nothing on
    the JSON routes benefits from a shared or browser cache, so the rule is by media type
    rather than per route: a route added later cannot forget it. Other media types (the
    viewer's content-hashed assets, display meshes) keep the caching their routes chose.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                names = {k.lower() for k, _ in headers}
                media_type = next((v for k, v in headers if k.lower() == b"content-type"), b"")
                base = media_type.split(b";", 1)[0].strip().lower()
                if base in _NO_STORE_MEDIA_TYPES or base.endswith(b"+json"):
                    headers = [(k, v) for k, v in headers if k.lower() != b"cache-control"]
                    headers.append((b"cache-control", b"no-store"))
                if b"x-content-type-options" not in names:
                    headers.append((b"x-content-type-options", b"nosniff"))
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, send_with_headers)


class RequestContextMiddleware:
    """Request ID (X-Request-ID in and out) bound to structlog; one access-log line per request
    with method, route template, status and duration; never bodies, query strings or names."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app
        self.log = structlog.get_logger("capstan.access")

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        rid = ""
        for name, value in scope.get("headers", []):
            if name == b"x-request-id":
                candidate = value.decode("latin-1")[:64]
                if candidate.replace("-", "").isalnum():
                    rid = candidate
        rid = rid or uuid.uuid4().hex
        scope.setdefault("state", {})["request_id"] = rid
        status = 500
        t0 = time.perf_counter()

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
                headers = list(message.get("headers", []))
                headers.append((b"x-request-id", rid.encode()))
                message = {**message, "headers": headers}
            await send(message)

        started = False

        async def send_tracking(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send_with_id(message)

        structlog.contextvars.bind_contextvars(request_id=rid)
        try:
            await self.app(scope, receive, send_tracking)
        except Exception as exc:
            # Unhandled: answer a problem here (inside the request-id wrapper) instead of
            # letting Starlette's ServerErrorMiddleware print a bare 500.
            if started:
                raise
            resp = await unhandled_exception_response(scope, exc, rid)
            await resp(scope, receive, send_with_id)
        finally:
            route = scope.get("route")
            path = getattr(route, "path", None) or "unmatched"
            self.log.info(
                "request",
                method=scope.get("method"),
                route=path,
                status=status,
                duration_ms=round((time.perf_counter() - t0) * 1000, 2),
            )
            structlog.contextvars.unbind_contextvars("request_id", "tenant")


HEALTH_TAG = {"name": "health", "description": "Liveness and readiness probes (no API key)."}


def health_router() -> APIRouter:
    """``/livez`` (and ``/healthz``, the same check under its older name): the process answers;
    nothing else is checked, so a Redis outage never restarts a healthy API.

    ``/readyz``: this API can serve, i.e. Redis answers and accepts a write. Workers are not
    checked: jobs wait in the queue while none is alive, and an API taken out of rotation for
    that would only turn queued jobs into connection errors. Worker health is
    ``GET /v1/admin/workers`` and the ``capstan_workers_alive`` metric. A full Redis
    (``maxmemory`` reached) answers 503 ``storage-full`` with that reason: reads would still be
    served, but every write would be refused, so the API should leave rotation."""
    router = APIRouter(tags=[HEALTH_TAG["name"]])

    @router.get("/livez", summary="Liveness: the process is up", operation_id="getLiveness")
    async def livez() -> dict[str, str]:
        return {"status": "ok"}

    @router.get(
        "/healthz",
        summary="Liveness under its older name (same as /livez)",
        operation_id="getHealth",
    )
    async def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @router.get(
        "/readyz",
        operation_id="getReadiness",
        summary="Readiness: Redis is reachable and accepts writes (workers are not checked)",
        responses=problem_responses(503),
    )
    async def readyz(request: Request) -> JSONResponse:
        checks: dict[str, str] = {}
        try:
            await request.app.state.aredis.ping()
            checks["redis"] = "reachable"
            await probe_writable(request.app.state.aredis, request.app.state.keys)
            checks["redis"] = "ok"
        except Exception as exc:
            if not (is_outage(exc) or isinstance(exc, RedisError)):
                raise
            if is_storage_full(exc):
                checks["redis"] = "storage full (maxmemory reached, writes refused)"
            elif checks.get("redis") == "reachable":
                checks["redis"] = f"refuses writes ({type(exc).__name__})"
            else:
                checks["redis"] = "unreachable"
        if checks["redis"] == "ok":
            return JSONResponse({"status": "ready", "checks": checks})
        full = checks["redis"].startswith("storage full")
        return problem_response(
            "storage-full" if full else "service-unavailable",
            f"not ready: redis {checks['redis']}",
            headers={"Retry-After": str(STORAGE_FULL_RETRY_AFTER_S if full else 2)},
            checks=checks,
        )

    return router


_FAMILIAR_NAMES = {"cursor": "after", "next_cursor": "after", "page_token": "after"}
"""Names other APIs page with, answered with a pointer to ours: every Capstan listing pages
with ``after`` (the ``next_cursor`` of the previous page)."""


def _declared_query_names(dependant: Any) -> frozenset[str]:
    names = {field.alias for field in dependant.query_params}
    for sub in dependant.dependencies:
        names |= _declared_query_names(sub)
    return frozenset(names)


async def reject_unknown_query_parameters(request: Request) -> None:
    """422 for a query parameter the route does not declare, naming the ones it does.

    Starlette ignores unknown query parameters, so a misspelt or foreign one (``cursor``
    instead of ``after``) would silently answer page 1 forever instead of failing.
    """
    route = request.scope.get("route")
    if route is None or not request.query_params:
        return
    # Per app (routes live as long as their app), computed on a route's first use.
    cache: dict[int, frozenset[str]] = request.app.state.query_names
    accepted = cache.get(id(route))
    if accepted is None:
        accepted = cache[id(route)] = _declared_query_names(route.dependant)
    unknown = [name for name in dict.fromkeys(request.query_params) if name not in accepted]
    if not unknown:
        return
    errors = []
    for name in unknown:
        shown = name if len(name) <= 40 else name[:40] + "..."
        suggestion = _FAMILIAR_NAMES.get(name)
        if suggestion not in accepted:
            close = difflib.get_close_matches(name, sorted(accepted), n=1)
            suggestion = close[0] if close else None
        message = f"unknown query parameter {shown!r}"
        if suggestion is not None:
            message += f"; use {suggestion!r}"
        errors.append({"field": f"query.{shown}", "message": message, "code": "extra_forbidden"})
    listed = ", ".join(repr(n) for n in sorted(accepted))
    takes = f"this route accepts {listed}" if accepted else "this route takes no query parameters"
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    raise ProblemError("validation-error", f"{errors[0]['message']}{more}; {takes}", errors=errors)


def _needs_key(dependant: Any) -> bool:
    from api.auth import authenticate

    return any(d.call is authenticate or _needs_key(d) for d in dependant.dependencies)


def _declare_retry_after(doc: dict[str, Any]) -> None:
    """Every 429 (rate limit, job quota) and 503 (Redis, queue or readiness) answer carries
    ``Retry-After``: the shared handlers that produce them always set it."""
    for ops in doc.get("paths", {}).values():
        for op in ops.values():
            for code in ("429", "503"):
                resp = op.get("responses", {}).get(code)
                if resp is not None:
                    resp.setdefault("headers", {})["Retry-After"] = RESPONSE_HEADERS["Retry-After"]


def _give_tuples_items(node: Any) -> None:
    """Add ``items`` beside pydantic's ``prefixItems`` on every fixed-length tuple (3-vectors,
    bounding boxes). OpenAPI 3.0-era generators and linters (Spectral ``array-items``) read
    only ``items``; with ``maxItems`` equal to the prefix length it adds no constraint."""
    if isinstance(node, dict):
        prefix = node.get("prefixItems")
        if isinstance(prefix, list) and prefix and "items" not in node:
            for item in prefix:
                _give_tuples_items(item)
            distinct = [p for i, p in enumerate(prefix) if p not in prefix[:i]]
            node["items"] = distinct[0] if len(distinct) == 1 else {"anyOf": distinct}
        for value in node.values():
            _give_tuples_items(value)
    elif isinstance(node, list):
        for value in node:
            _give_tuples_items(value)


def _document_common_responses(app: FastAPI) -> None:
    """Make the OpenAPI document say what every route can really answer, in one place.

    Routes document their own specific errors; this adds what the shared machinery answers
    everywhere: 401/403/429 (API key, scope, rate limit) and 503 (Redis down) on every
    authenticated route, 400/413 on every route with a body (unparseable, over the cap), 422
    on every route (an invalid body or parameter, an unknown query parameter), the Bearer
    security scheme, and problem+json (not FastAPI's default ``application/json``
    HTTPValidationError) as the only error media type.
    """
    from fastapi.openapi.utils import get_openapi
    from fastapi.routing import APIRoute, iter_route_contexts

    def problem(status: int) -> dict[str, Any]:
        title = next((t for code, t in PROBLEM_KINDS.values() if code == status), "Error")
        ref = {"$ref": "#/components/schemas/Problem"}
        return {"description": title, "content": {PROBLEM_MEDIA_TYPE: {"schema": ref}}}

    def openapi() -> dict[str, Any]:
        if app.openapi_schema:
            return app.openapi_schema
        doc = get_openapi(
            title=app.title,
            version=app.version,
            description=app.description,
            routes=app.routes,
            tags=app.openapi_tags,
            servers=app.servers or [{"url": "/", "description": "this server"}],
        )
        authed = set()
        for ctx in iter_route_contexts(app.routes):
            route = ctx.original_route
            if isinstance(route, APIRoute):
                dependant = getattr(ctx, "dependant", None) or route.dependant
                if _needs_key(dependant):
                    path_format = getattr(ctx, "path_format", route.path_format)
                    authed |= {(path_format, m.lower()) for m in route.methods or ()}
        for path, ops in doc.get("paths", {}).items():
            for method, op in ops.items():
                responses = op.setdefault("responses", {})
                extra: list[int] = []
                if (path, method) in authed:
                    extra += [401, 403, 429, 503]
                    op["security"] = [{"apiKey": []}]
                else:
                    # Said explicitly, so that no generator or linter assumes a key: the
                    # probes and the viewer's page shells answer without one.
                    op["security"] = []
                if "requestBody" in op:
                    extra += [400, 413]
                extra.append(422)  # at least for a query parameter it does not declare
                for code in extra:
                    responses.setdefault(str(code), problem(code))
                for code, resp in responses.items():
                    content = resp.get("content") or {}
                    error = code.isdigit() and int(code) >= 400
                    if error and (not content or "application/json" in content):
                        resp["content"] = problem(int(code))["content"]
        schemes = doc.setdefault("components", {}).setdefault("securitySchemes", {})
        schemes["apiKey"] = {
            "type": "http",
            "scheme": "bearer",
            "description": "API key from `capstan keys create` (Authorization: Bearer cap_...)",
        }
        comps = doc["components"].get("schemas", {})
        for unused in ("HTTPValidationError", "ValidationError"):
            if unused in comps and unused not in json.dumps(doc["paths"]):
                del comps[unused]
        _declare_retry_after(doc)
        _give_tuples_items(doc)
        app.openapi_schema = doc
        return doc

    app.openapi = openapi  # type: ignore[method-assign]


def create_service_app(
    *,
    title: str,
    description: str,
    version: str,
    routers: Iterable[APIRouter],
    queues: Sequence[str],
    settings: Settings | None = None,
    openapi_tags: Sequence[dict[str, str]] = (),
    startup_imports: Sequence[str] = (),
) -> FastAPI:
    """Build a Capstan service app. Feature routers carry their own ``/v1`` prefix and one
    tag each, described in ``openapi_tags`` (the probes' and operations' tags are added here).
    ``queues`` are the Celery queues this API feeds: their depth and live workers are in its
    ``/metrics``. An invalid setting ends the process here (one line, exit 2), before
    uvicorn binds a port."""
    try:
        s = settings or get_settings()
    except SettingsError as exc:
        exit_on_bad_settings(exc)
    configure_logging(s.log_level)
    provider = configure_tracing(s, f"capstan-{'-'.join(queues) or 'service'}-api")

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.aredis = make_async_redis(s)
        # installed after the server's own signal handlers, so it can chain to them
        uninstall_shutdown_notice = app.state.shutdown.install()
        app.state.event_hub = EventHub(
            app.state.aredis,
            lambda: make_async_stream_reader(s),
            block_ms=EVENT_READ_BLOCK_MS,
            # Idle pooled connections are closed (and reopened on demand) once no stream is
            # left: what a burst of streams opened does not stay open after it.
            on_idle=lambda: app.state.aredis.connection_pool.disconnect(inuse_connections=False),
        )
        # Import what requests will need now, then move every object alive at startup out of
        # the cyclic GC's reach: otherwise each full collection walks the ~10^6 objects of
        # numpy/numba/pydantic and stalls every in-flight request for 100+ ms.
        for module in startup_imports:
            importlib.import_module(module)
        gc.collect()
        gc.freeze()
        try:
            yield
        finally:
            uninstall_shutdown_notice()
            await app.state.event_hub.close()
            await app.state.aredis.aclose()
            app.state.redis.close()
            app.state.redis_bin.close()

    app = FastAPI(
        telemetry=api_telemetry(provider),  # type: ignore[arg-type]
        title=title,
        description=description,
        version=version,
        lifespan=lifespan,
        openapi_url="/openapi.json",
        # Both pages come from install_offline_docs (FastAPI's defaults load a public CDN).
        docs_url=None,
        redoc_url=None,
        dependencies=[Depends(reject_unknown_query_parameters)],
        openapi_tags=[*openapi_tags, HEALTH_TAG, OPERATIONS_TAG],
    )
    app.state.settings = s
    app.state.shutdown = ShutdownNotice()
    app.state.query_names = {}
    app.state.keys = get_keys()
    app.state.redis = get_redis(s)
    app.state.redis_bin = get_redis(s, binary=True)
    install_problem_handlers(app)
    app.state.stream_slots = StreamSlots(s.sse_max_streams_per_key, s.sse_max_streams_per_tenant)
    app.state.metrics = ApiMetrics(queues)
    app.state.metrics.watch_streams(
        app.state.stream_slots, lambda: getattr(app.state, "event_hub", None)
    )
    app.include_router(health_router())
    app.include_router(metrics_router(s))
    from api.routers import admin

    for r in (*routers, admin.router):
        app.include_router(r)
    _document_common_responses(app)
    install_offline_docs(app)
    # Outermost first: request id wraps the body cap, so 413s carry an id too; the security
    # headers wrap both, so every response (500s answered by the request-id layer included)
    # gets them; the metrics wrap everything, so they count the status the client got.
    app.add_middleware(BodyLimitMiddleware, max_bytes=s.max_body_bytes)
    app.add_middleware(RequestContextMiddleware)
    app.add_middleware(SecurityHeadersMiddleware)
    app.add_middleware(MetricsMiddleware, metrics=app.state.metrics)
    return app
