"""RFC 9457 problem details: the only error format Capstan's HTTP APIs answer with.

Every error kind has a stable ``type`` URI (``PROBLEM_BASE + kind``) that clients can switch on.
Handlers here turn validation errors (naming the field and what to fix), HTTP errors, Redis
outages (503 + Retry-After) and anything unexpected (500, no stack trace) into problems.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Any

import redis
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

from schemas.jobs import PROBLEM_BASE
from services.stores.redis_conn import is_storage_full

PROBLEM_MEDIA_TYPE = "application/problem+json"
REDIS_RETRY_AFTER_S = 2
STORAGE_FULL_RETRY_AFTER_S = 30
"""A full Redis frees memory only when an operator acts or data expires: retry slowly."""

log = logging.getLogger("capstan.api")

# kind -> (status, title). Titles are fixed per kind (RFC 9457 §3.1.3); detail says what to fix.
PROBLEM_KINDS: dict[str, tuple[int, str]] = {
    "bad-request": (400, "Bad request"),
    "unauthorized": (401, "Authentication required"),
    "forbidden": (403, "Missing scope"),
    "not-found": (404, "Resource not found"),
    "method-not-allowed": (405, "Method not allowed"),
    "not-acceptable": (406, "Not acceptable"),
    "conflict": (409, "Conflict with the resource's current state"),
    "precondition-failed": (412, "Precondition failed"),
    "payload-too-large": (413, "Request body too large"),
    "unsupported-media-type": (415, "Unsupported media type"),
    "validation-error": (422, "Request failed validation"),
    "invalid-mesh": (422, "Mesh file rejected"),
    "invalid-problem": (422, "Planning problem cannot be solved as posed"),
    "anatomy-not-usable": (422, "Anatomy cannot be used"),
    "parameter-set-not-usable": (422, "Parameter set cannot be used"),
    "idempotency-key-reused": (422, "Idempotency-Key reused with a different body"),
    "limit-exceeded": (422, "Configured limit exceeded"),
    "precondition-required": (428, "Precondition required"),
    "rate-limited": (429, "Too many requests"),
    "too-many-jobs": (429, "Too many queued jobs"),
    "too-many-streams": (429, "Too many open event streams"),
    "internal-error": (500, "Internal server error"),
    "service-unavailable": (503, "Service temporarily unavailable"),
    "storage-full": (503, "Storage full: writes are refused"),
}


def problem_type(kind: str) -> str:
    return PROBLEM_BASE + kind


class FieldError(BaseModel):
    field: str = Field(description="Dotted location, e.g. body.target.position_mm[0]")
    message: str
    code: str


class Problem(BaseModel):
    """Wire form of a problem (for OpenAPI); extension members are allowed."""

    model_config = ConfigDict(extra="allow")
    type: str
    title: str
    status: int
    detail: str | None = None
    instance: str | None = None
    errors: list[FieldError] | None = None


class ProblemError(Exception):
    """Raise anywhere in a request to answer with a problem of ``kind``."""

    def __init__(
        self,
        kind: str,
        detail: str | None = None,
        *,
        status: int | None = None,
        headers: Mapping[str, str] | None = None,
        **extensions: Any,
    ) -> None:
        if kind not in PROBLEM_KINDS:
            raise ValueError(f"unknown problem kind {kind!r}")
        default_status, self.title = PROBLEM_KINDS[kind]
        self.kind = kind
        self.status = status or default_status
        self.detail = detail
        self.headers = dict(headers or {})
        self.extensions = extensions
        super().__init__(f"{kind}: {detail}")


def problem_response(
    kind: str,
    detail: str | None = None,
    *,
    status: int | None = None,
    instance: str | None = None,
    headers: Mapping[str, str] | None = None,
    **extensions: Any,
) -> JSONResponse:
    default_status, title = PROBLEM_KINDS[kind]
    code = status or default_status
    body: dict[str, Any] = {"type": problem_type(kind), "title": title, "status": code}
    if detail:
        body["detail"] = detail
    if instance:
        body["instance"] = instance
    body.update({k: v for k, v in extensions.items() if v is not None})
    return JSONResponse(
        body, status_code=code, headers=dict(headers or {}), media_type=PROBLEM_MEDIA_TYPE
    )


def _loc_to_field(loc: Sequence[Any]) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "request"


def field_errors(
    errors: Sequence[Mapping[str, Any]], prefix: Sequence[str] = ()
) -> list[dict[str, str]]:
    """Pydantic errors without their ``input`` (could be patient free text)."""
    out = []
    for e in errors:
        loc = [*prefix, *e.get("loc", ())]
        msg = str(e.get("msg", "invalid value"))
        ctx = e.get("ctx") or {}
        if e.get("type") == "extra_forbidden":
            msg = "unknown field; remove it (see the OpenAPI schema for the accepted fields)"
        elif "error" in ctx and msg.startswith("Value error"):
            msg = str(ctx["error"])
        out.append(
            {"field": _loc_to_field(loc), "message": msg, "code": str(e.get("type", "invalid"))}
        )
    return out


def validation_problem(errors: list[dict[str, str]], instance: str | None = None) -> JSONResponse:
    head = errors[0] if errors else {"field": "request", "message": "invalid"}
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    detail = f"{head['field']}: {head['message']}{more}"
    return problem_response("validation-error", detail, instance=instance, errors=errors)


def _request_id(request: Request) -> str | None:
    return getattr(request.state, "request_id", None)


async def _problem_error_handler(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ProblemError)
    return problem_response(
        exc.kind,
        exc.detail,
        status=exc.status,
        instance=request.url.path,
        headers=exc.headers,
        request_id=_request_id(request),
        **exc.extensions,
    )


async def _validation_handler(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError | ValidationError)
    errs = field_errors(exc.errors())
    return validation_problem(errs, instance=request.url.path)


_STATUS_KIND = {
    400: "bad-request",
    401: "unauthorized",
    403: "forbidden",
    404: "not-found",
    405: "method-not-allowed",
    406: "not-acceptable",
    409: "conflict",
    412: "precondition-failed",
    413: "payload-too-large",
    415: "unsupported-media-type",
    422: "validation-error",
    428: "precondition-required",
    429: "rate-limited",
    503: "service-unavailable",
}


async def _http_handler(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    kind = _STATUS_KIND.get(
        exc.status_code, "internal-error" if exc.status_code >= 500 else "bad-request"
    )
    detail = exc.detail if isinstance(exc.detail, str) else None
    if exc.status_code == 404 and detail == "Not Found":
        detail = f"no route {request.method} {request.url.path}; see /openapi.json"
    return problem_response(
        kind,
        detail,
        status=exc.status_code,
        instance=request.url.path,
        headers=getattr(exc, "headers", None),
        request_id=_request_id(request),
    )


REDIS_OUTAGE_ERRORS: tuple[type[Exception], ...] = (
    redis.ConnectionError,
    redis.TimeoutError,
    redis.BusyLoadingError,
    redis.ReadOnlyError,
)


STORAGE_FULL_DETAIL = (
    "the data store is full (Redis maxmemory reached) and refuses writes; nothing was stored. "
    "Reads still work; retry the write later"
)


def storage_full_error() -> ProblemError:
    """The 503 every refused write answers with while Redis is full."""
    return ProblemError(
        "storage-full",
        STORAGE_FULL_DETAIL,
        headers={"Retry-After": str(STORAGE_FULL_RETRY_AFTER_S)},
    )


def unavailable_response(request: Request | None, detail: str) -> JSONResponse:
    return problem_response(
        "service-unavailable",
        detail,
        instance=request.url.path if request else None,
        headers={"Retry-After": str(REDIS_RETRY_AFTER_S)},
        request_id=_request_id(request) if request else None,
    )


def is_outage(exc: BaseException) -> bool:
    """Redis/broker unreachable, loading its AOF, or out of memory (noeviction)."""
    if isinstance(exc, REDIS_OUTAGE_ERRORS):
        return True
    if is_storage_full(exc):
        return True
    try:
        from kombu.exceptions import OperationalError

        if isinstance(exc, OperationalError):
            return True
    except ImportError:  # pragma: no cover - kombu is a dependency
        pass
    return False


async def _unhandled_handler(request: Request, exc: Exception) -> JSONResponse:
    return await unhandled_exception_response(request.scope, exc, _request_id(request))


async def unhandled_exception_response(
    scope: Mapping[str, Any], exc: BaseException, request_id: str | None
) -> JSONResponse:
    """503 for a full Redis (``storage-full``) or a Redis/broker outage, else a 500 problem;
    the stack trace goes to the log only."""
    path = str(scope.get("path", ""))
    if is_storage_full(exc):
        log.warning("redis refused a write: storage full (maxmemory)")
        return problem_response(
            "storage-full",
            STORAGE_FULL_DETAIL,
            instance=path,
            headers={"Retry-After": str(STORAGE_FULL_RETRY_AFTER_S)},
            request_id=request_id,
        )
    if is_outage(exc):
        log.warning("redis unavailable: %s", type(exc).__name__)
        return problem_response(
            "service-unavailable",
            "the data store is unreachable; retry shortly",
            instance=path,
            headers={"Retry-After": str(REDIS_RETRY_AFTER_S)},
            request_id=request_id,
        )
    log.error("unhandled %s on %s %s", type(exc).__name__, scope.get("method"), path, exc_info=exc)
    return problem_response(
        "internal-error",
        "unexpected error; it has been logged under this request_id",
        instance=path,
        request_id=request_id,
    )


def install_problem_handlers(app: FastAPI) -> None:
    app.add_exception_handler(ProblemError, _problem_error_handler)
    app.add_exception_handler(RequestValidationError, _validation_handler)
    app.add_exception_handler(ValidationError, _validation_handler)
    app.add_exception_handler(StarletteHTTPException, _http_handler)
    for exc_type in REDIS_OUTAGE_ERRORS:
        app.add_exception_handler(exc_type, _unhandled_handler)
    # Anything else is answered by RequestContextMiddleware (api/app_factory.py) so the 500
    # problem still carries the request id.


def problem_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses=`` entries documenting problem+json for the given statuses."""
    out: dict[int | str, dict[str, Any]] = {}
    for code in statuses:
        out[code] = {
            "model": Problem,
            "content": {PROBLEM_MEDIA_TYPE: {"schema": {"$ref": "#/components/schemas/Problem"}}},
            "description": next((t for s, t in PROBLEM_KINDS.values() if s == code), "Error"),
        }
    return out
