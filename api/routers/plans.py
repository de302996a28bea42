"""``/v1/plans``: submit (idempotent), status, solutions, SSE events, cancel.

Writes go through the Lua scripts of :mod:`services.stores.plans`; the hot reads (status
polling, solutions, the event stream) use the asyncio Redis client directly.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from collections.abc import AsyncIterator
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Header, Query, Request, Response
from fastapi.responses import StreamingResponse
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from api.auth import Principal, audit_write, require
from api.deps import (
    anatomy_store,
    in_thread,
    keys_of,
    plan_store,
    resolve_parameter_set,
    settings_of,
)
from api.idempotency import key_sha256, replayed_id
from api.problems import ProblemError, field_errors, is_outage, problem_responses
from api.response_headers import header_responses
from schemas.jobs import JobError, job_error, rfc3339
from schemas.planning import PlanningProblem, Progress, Solution
from services.anatomy.containment import ContainmentCache, ContainmentIndex
from services.stores.keys import is_valid_id, new_id
from services.stores.pagination import (
    InvalidCursorError,
    is_stream_entry_id,
    page_ids,
    parse_index_cursor,
)
from services.stores.plans import STATUS_FIELDS, TERMINAL, PlanRecord, record_from_fields

router = APIRouter(prefix="/v1/plans", tags=["plans"])

_BLOCK_MS = 1000
_status_cache: dict[str, tuple[float, bytes]] = {}
"""Redis key of a plan -> (monotonic expiry, serialised PlanOut); see get_plan."""
log = logging.getLogger("capstan.api.plans")


PlanStatus = Literal["queued", "running", "succeeded", "no_solution", "failed", "cancelled"]


class PlanRequest(PlanningProblem):
    """A planning problem (see the planner's schema) plus where its obstacles and force
    parameters come from. Either ``anatomy_id`` (meshes uploaded to /v1/anatomies) or inline
    ``spheres`` (or both). For ``objective: force`` give ``parameter_set`` (an ID, a
    ``name/version``, an alias such as ``default``, or a name); it is resolved at submission
    to one immutable version, recorded in the job. Inline ``friction`` is accepted instead
    for parameters that are not in the registry."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "workspace": {"min_mm": [0, 0, 0], "max_mm": [60, 60, 100]},
                    "spheres": [{"center_mm": [30, 30, 50], "radius_mm": 6.0}],
                    "target": {"position_mm": [30, 30, 92], "approach_direction": [0, 0, 1]},
                    "insertion": {"position_mm": [30, 30, 4], "max_angle_deg": 45},
                    "objective": "force",
                    "parameter_set": "default",
                    "time_limit_s": 2.0,
                }
            ]
        }
    )

    anatomy_id: str | None = Field(default=None, max_length=64)
    parameter_set: str | None = Field(default=None, min_length=1, max_length=200)

    @model_validator(mode="after")
    def _consistent(self) -> PlanRequest:  # replaces PlanningProblem's (friction comes later)
        if self.parameter_set is not None and self.friction is not None:
            raise ValueError("give either parameter_set or friction, not both")
        if self.tissues and self.friction is None:
            raise ValueError(
                "inline tissues go with inline friction (the default tissue); a parameter "
                "set brings its own tissue table"
            )
        if self.objective == "force" and self.parameter_set is None and self.friction is None:
            raise ValueError(
                'objective \'force\' needs parameter_set (e.g. "default" or "shear-double/1")'
            )
        if self.anatomy_id is not None and not is_valid_id(self.anatomy_id, "anatomy"):
            raise ValueError("anatomy_id is not an anatomy ID (ana_...)")
        return self


class BestCost(BaseModel):
    max_normal_force_mN_per_mm: float | None
    length_mm: float | None


class PlanOut(BaseModel):
    """A planning job. Epoch seconds (``created_at``...) and their RFC 3339 twins
    (``created_at_rfc3339``...) carry the same instants; ``error`` is set exactly when the
    status is ``failed`` and repeats ``message`` as its ``detail``."""

    id: str
    status: PlanStatus
    done: bool = Field(description="True once the status is final (no further change).")
    message: str
    error: JobError | None
    objective: Literal["force", "length"]
    created_at: float
    created_at_rfc3339: str
    updated_at: float
    updated_at_rfc3339: str
    started_at: float | None
    started_at_rfc3339: str | None
    finished_at: float | None
    finished_at_rfc3339: str | None
    cancel_requested: bool
    time_limit_s: float
    anatomy_id: str | None
    parameter_set: dict[str, Any] | None
    """The exact version used: id, name, version, ref, content_sha256, and what was requested."""
    progress: Progress | None
    solution_count: int
    best: BestCost | None
    attempts: int
    """Deliveries that started running (more than 1 after a worker stopped or handed back)."""
    worker_losses: int
    """Deliveries whose worker died mid-job (the job fails after CAPSTAN_MAX_JOB_ATTEMPTS)."""
    links: dict[str, str]


class SolutionPage(BaseModel):
    items: list[Solution]
    next_cursor: str | None


class PlanPage(BaseModel):
    items: list[PlanOut]
    next_cursor: str | None


def plan_out(rec: PlanRecord) -> PlanOut:
    base = f"/v1/plans/{rec.id}"
    progress = Progress.model_validate(rec.progress) if rec.progress else None
    best = (
        BestCost(max_normal_force_mN_per_mm=rec.best_force, length_mm=rec.best_length)
        if rec.solution_count
        else None
    )
    return PlanOut(
        id=rec.id,
        status=rec.status,  # type: ignore[arg-type]
        done=rec.terminal,
        message=rec.message,
        # The store keeps only the message of a failure, so every failed plan has one kind.
        error=job_error("plan-failed", rec.message) if rec.status == "failed" else None,
        objective=rec.objective,  # type: ignore[arg-type]
        created_at=rec.created_at,
        created_at_rfc3339=rfc3339(rec.created_at),
        updated_at=rec.updated_at,
        updated_at_rfc3339=rfc3339(rec.updated_at),
        started_at=rec.started_at,
        started_at_rfc3339=rfc3339(rec.started_at),
        finished_at=rec.finished_at,
        finished_at_rfc3339=rfc3339(rec.finished_at),
        cancel_requested=rec.cancel_requested_at is not None,
        time_limit_s=rec.time_limit_s,
        anatomy_id=rec.anatomy_id,
        parameter_set=rec.parameter_set,
        progress=progress,
        solution_count=rec.solution_count,
        best=best,
        attempts=rec.attempt,
        worker_losses=rec.crashes,
        links={
            "self": base,
            "solutions": base + "/solutions",
            "best": base + "/solutions/best",
            "events": base + "/events",
            "cancel": base + "/cancel",
        },
    )


def _not_found(plan_id: str) -> ProblemError:
    return ProblemError("not-found", f"no plan {plan_id!r} for this tenant")


async def _load(request: Request, tenant: str, plan_id: str) -> PlanRecord:
    """The job's status fields (tenant-scoped key: another tenant's job is not found)."""
    if not is_valid_id(plan_id, "plan"):
        raise _not_found(plan_id)
    values = await request.app.state.aredis.hmget(
        keys_of(request).plan(tenant, plan_id), STATUS_FIELDS
    )
    rec = record_from_fields(values)
    if rec is None:
        raise _not_found(plan_id)
    return rec


def _canonical_sha256(body: PlanRequest) -> str:
    # a request without tissues hashes as it did before the field existed
    dumped = body.model_dump(mode="json", exclude={"tissues"} if body.tissues is None else None)
    text = json.dumps(dumped, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def _anatomy_index(request: Request, tenant: str, anatomy_id: str) -> ContainmentIndex | None:
    """The stored anatomy's closed parts, parsed once per content hash in this process; None
    when it is unknown or not ready (the submit script refuses those with their own error)."""
    from services.anatomy.ingest import Anatomy, load_mesh

    store = anatomy_store(request)
    rec = store.get(tenant, anatomy_id)
    if rec is None or rec.status != "ready":
        return None
    max_triangles = settings_of(request).max_triangles_per_anatomy

    def parse() -> Anatomy:
        return Anatomy.from_structures(
            load_mesh(
                u.data,
                u.filename,
                role=u.role,  # type: ignore[arg-type]
                structure=u.structure,
                max_triangles=max_triangles,
                label_names=u.label_names,
                tissue=u.tissue,
            )
            for u in store.mesh_uploads(tenant, anatomy_id)
        )

    cache = getattr(request.app.state, "containment_cache", None)
    if cache is None:
        cache = request.app.state.containment_cache = ContainmentCache()
    return cache.get(rec.content_hash, parse)


def _precheck(problem: PlanningProblem, anatomy: ContainmentIndex | None) -> None:
    """Semantic checks the schema cannot do, before anything is stored: target inside a
    sphere or a closed mesh obstacle, outside the boundary mesh, every insertion point inside
    a non-entry obstacle."""
    from services.planning.problem import InvalidProblemError, prepare

    try:
        prepare(problem)
    except InvalidProblemError as exc:
        raise ProblemError("invalid-problem", exc.message) from None
    if anatomy is None:
        return
    msg = anatomy.target_problem(problem.target.position_mm)
    where = "body.target.position_mm"
    if msg is None:
        ins = problem.insertion
        msg, where = (
            anatomy.entries_problem(ins.entry_points_mm(), ins.entry_structure),
            "body.insertion",
        )
    if msg is not None:
        raise ProblemError(
            "invalid-problem", msg, errors=[{"field": where, "message": msg, "code": "geometry"}]
        )


@router.post(
    "",
    operation_id="submitPlan",
    status_code=202,
    response_model=PlanOut,
    summary="Submit a planning job (honours Idempotency-Key)",
    responses={
        **problem_responses(401, 403, 409, 413, 422, 429, 503),
        **header_responses(202, "Location"),
    },
)
async def submit_plan(
    request: Request,
    response: Response,
    body: PlanRequest,
    idempotency_key: Annotated[
        str | None,
        Header(
            alias="Idempotency-Key",
            max_length=200,
            description="Same key + same body = the same job; same key + another body = 422",
        ),
    ] = None,
    principal: Principal = Depends(require("plans:write")),
) -> PlanOut:
    s = settings_of(request)
    tenant = principal.tenant
    if body.time_limit_s > s.max_time_limit_s:
        msg = f"must be at most {s.max_time_limit_s:g} s on this server (CAPSTAN_MAX_TIME_LIMIT_S)"
        raise ProblemError(
            "limit-exceeded",
            f"body.time_limit_s: {msg}",
            errors=[{"field": "body.time_limit_s", "message": msg, "code": "limit"}],
        )
    body_sha = _canonical_sha256(body)
    idem_sha = key_sha256(idempotency_key)
    store = plan_store(request)
    if idem_sha:  # fast path for a retried request (no parameter resolution needed)
        existing = await request.app.state.aredis.get(
            keys_of(request).idempotency(tenant, idem_sha)
        )
        if existing:
            return await _replay(request, response, tenant, existing, body_sha)

    param_record = None
    friction = body.friction
    if body.parameter_set is not None:
        resolved = await in_thread(
            resolve_parameter_set, request, body.parameter_set, tenant, "body.parameter_set"
        )
        friction, param_record = resolved.parameters, resolved.record
        tissues = resolved.tissues or None
    else:
        tissues = body.tissues
    fields = body.model_dump(exclude={"anatomy_id", "parameter_set", "friction", "tissues"})
    try:
        problem = PlanningProblem.model_validate(
            {**fields, "friction": friction, "tissues": tissues}
        )
    except ValidationError as exc:
        errs = field_errors(exc.errors(), prefix=("body",))
        raise ProblemError(
            "validation-error", f"{errs[0]['field']}: {errs[0]['message']}", errors=errs
        ) from None
    anatomy = None
    if body.anatomy_id is not None:
        anatomy = await in_thread(_anatomy_index, request, tenant, body.anatomy_id)
    await in_thread(_precheck, problem, anatomy)

    plan_id = new_id("plan")
    result = await in_thread(
        store.submit,
        tenant,
        plan_id,
        problem_json=problem.model_dump_json(),
        objective=problem.objective,
        time_limit_s=problem.time_limit_s,
        body_sha256=body_sha,
        anatomy_id=body.anatomy_id,
        parameter_set=param_record,
        max_active=s.max_queued_jobs_per_tenant,
        idempotency_key_sha256=idem_sha,
        idempotency_ttl_s=s.idempotency_ttl_s,
    )
    if result.outcome == "idem":
        assert result.plan_id and result.idem_body_sha256
        return await _replay(
            request, response, tenant, f"{result.idem_body_sha256} {result.plan_id}", body_sha
        )
    if result.outcome == "no_anatomy":
        raise ProblemError(
            "anatomy-not-usable",
            f"body.anatomy_id: no anatomy {body.anatomy_id!r} for this tenant",
            errors=[{"field": "body.anatomy_id", "message": "unknown anatomy", "code": "unknown"}],
        )
    if result.outcome == "anatomy_status":
        if result.anatomy_status == "processing":
            raise ProblemError(
                "conflict",
                f"anatomy {body.anatomy_id} is still being prepared; retry when it is ready",
                headers={"Retry-After": "2"},
            )
        raise ProblemError(
            "anatomy-not-usable",
            f"body.anatomy_id: anatomy {body.anatomy_id} failed preparation; upload it again",
        )
    if result.outcome == "too_many":
        raise ProblemError(
            "too-many-jobs",
            f"this tenant already has {s.max_queued_jobs_per_tenant} queued or running plans "
            "(CAPSTAN_MAX_QUEUED_JOBS_PER_TENANT); wait for some to finish",
            headers={"Retry-After": "5"},
        )
    from worker.tasks_planning import enqueue_plan

    try:
        await in_thread(enqueue_plan, tenant, plan_id, problem.time_limit_s)
        await in_thread(store.mark_enqueued, tenant, plan_id)
    except Exception:
        rec = await in_thread(store.get, tenant, plan_id)
        if rec is not None:
            await in_thread(
                store.fail_unqueued, tenant, rec, "could not be queued (broker unavailable)"
            )
        raise
    await audit_write(request, principal, "plan.create", plan_id)
    response.headers["Location"] = f"/v1/plans/{plan_id}"
    return plan_out(await _load(request, tenant, plan_id))


async def _replay(
    request: Request, response: Response, tenant: str, stored: str, body_sha: str
) -> PlanOut:
    plan_id = replayed_id(
        response, stored, body_sha, location_prefix="/v1/plans", existing_field="existing_plan",
        mismatch="this Idempotency-Key was used for a different request body; use a new key",
    )  # fmt: skip
    return plan_out(await _load(request, tenant, plan_id))


@router.get(
    "",
    operation_id="listPlans",
    response_model=PlanPage,
    summary="The tenant's plans, newest first (cursor pagination)",
    responses=problem_responses(401, 403, 422, 503),
)
async def list_plans(
    request: Request,
    after: Annotated[str | None, Query(max_length=200)] = None,
    limit: Annotated[int | None, Query(ge=1, le=500)] = None,
    principal: Principal = Depends(require("plans:read")),
) -> PlanPage:
    s = settings_of(request)
    n = min(limit or s.page_limit_default, s.page_limit_max)
    try:
        ids, nxt = await in_thread(
            page_ids,
            request.app.state.redis,
            keys_of(request).plan_index(principal.tenant),
            after=after,
            limit=n,
        )
    except InvalidCursorError as exc:
        raise ProblemError("validation-error", f"query.after: {exc}") from None
    out = []
    for pid in ids:
        values = await request.app.state.aredis.hmget(
            keys_of(request).plan(principal.tenant, pid), STATUS_FIELDS
        )
        if (rec := record_from_fields(values)) is not None:
            out.append(plan_out(rec))
    return PlanPage(items=out, next_cursor=nxt)


@router.get(
    "/{plan_id}",
    operation_id="getPlan",
    response_model=PlanOut,
    summary="Status, timestamps, parameter-set version and progress of a plan",
    responses=problem_responses(401, 403, 404, 503),
)
async def get_plan(
    request: Request, plan_id: str, principal: Principal = Depends(require("plans:read"))
) -> Response:
    # The polling hot path. Many clients poll the same job: within CAPSTAN_STATUS_CACHE_S they
    # share one Redis read and one serialisation (the key is the tenant-scoped Redis key, so
    # tenants never share entries). Serialised once: FastAPI would re-validate a model.
    ttl = settings_of(request).status_cache_s
    key = keys_of(request).plan(principal.tenant, plan_id) if is_valid_id(plan_id, "plan") else ""
    now = time.monotonic()
    hit = _status_cache.get(key) if ttl > 0 and key else None
    if hit is not None and hit[0] > now:
        return Response(hit[1], media_type="application/json")
    rec = await _load(request, principal.tenant, plan_id)
    body = plan_out(rec).model_dump_json().encode()
    if ttl > 0:
        if len(_status_cache) > 10_000:
            _status_cache.clear()
        _status_cache[key] = (now + ttl, body)
    return Response(body, media_type="application/json")


def _json_page(items: list[str], next_cursor: str | None) -> Response:
    """Stored solution JSON embedded verbatim (no re-serialisation of large polylines)."""
    nxt = json.dumps(next_cursor)
    return Response(
        content='{"items":[' + ",".join(items) + '],"next_cursor":' + nxt + "}",
        media_type="application/json",
    )


@router.get(
    "/{plan_id}/solutions",
    operation_id="listSolutions",
    response_model=SolutionPage,
    summary="Improved solutions in the order found (cursor pagination)",
    responses=problem_responses(401, 403, 404, 422, 503),
)
async def list_solutions(
    request: Request,
    plan_id: str,
    after: Annotated[
        str | None, Query(max_length=24, description="next_cursor of the previous page")
    ] = None,
    limit: Annotated[int | None, Query(ge=1, le=500)] = None,
    principal: Principal = Depends(require("plans:read")),
) -> Response:
    s = settings_of(request)
    await _load(request, principal.tenant, plan_id)
    n = min(limit or 20, s.page_limit_max)
    start = 0
    if after is not None:
        try:
            start = parse_index_cursor(after) + 1
        except InvalidCursorError as exc:
            raise ProblemError(
                "validation-error",
                f"query.after: {exc}",
                errors=[{"field": "query.after", "message": "invalid cursor", "code": "cursor"}],
            ) from None
    raw: list[str] = await request.app.state.aredis.lrange(
        keys_of(request).plan_solutions(principal.tenant, plan_id), start, start + n
    )
    more = len(raw) > n
    items = raw[:n]
    return _json_page(items, str(start + n - 1) if more else None)


@router.get(
    "/{plan_id}/solutions/best",
    operation_id="getBestSolution",
    response_model=Solution,
    summary="The best solution so far (the last one found)",
    responses=problem_responses(401, 403, 404, 503),
)
async def best_solution(
    request: Request, plan_id: str, principal: Principal = Depends(require("plans:read"))
) -> Response:
    rec = await _load(request, principal.tenant, plan_id)
    raw = await request.app.state.aredis.lindex(
        keys_of(request).plan_solutions(principal.tenant, plan_id), -1
    )
    if raw is None:
        raise ProblemError("not-found", f"plan {plan_id} has no solution yet (status {rec.status})")
    return Response(content=raw, media_type="application/json")


@router.post(
    "/{plan_id}/cancel",
    operation_id="cancelPlan",
    status_code=202,
    response_model=PlanOut,
    summary="Cancel a plan (stops within 1 s; solutions found so far are kept)",
    responses=problem_responses(401, 403, 404, 409, 503),
)
async def cancel_plan(
    request: Request, plan_id: str, principal: Principal = Depends(require("plans:write"))
) -> PlanOut:
    rec = await _load(request, principal.tenant, plan_id)
    outcome, status = await in_thread(plan_store(request).cancel, principal.tenant, rec)
    _status_cache.pop(keys_of(request).plan(principal.tenant, plan_id), None)
    if outcome == "missing":
        raise _not_found(plan_id)
    if outcome == "terminal" and status != "cancelled":
        raise ProblemError("conflict", f"plan {plan_id} already finished with status {status}")
    if outcome != "terminal":
        await audit_write(request, principal, "plan.cancel", plan_id)
    return plan_out(await _load(request, principal.tenant, plan_id))


# ------------------------------------------------------------------------------------ SSE


class PlanStatusEvent(BaseModel):
    """`data` of a `status` event: the job changed state; `final: true` ends the stream."""

    status: PlanStatus
    message: str
    final: bool


class EventStreamResponse(StreamingResponse):
    """An SSE body. As the route's ``response_class`` it makes ``text/event-stream`` the only
    200 media type in the OpenAPI document: the JSON default would tell generated clients to
    parse the stream as one JSON value."""

    media_type = "text/event-stream"


def _event_schema(event: str, data: dict[str, Any], description: str) -> dict[str, Any]:
    return {
        "type": "object",
        "title": f"{event} event",
        "description": description,
        "required": ["id", "event", "data"],
        "properties": {
            "id": {
                "type": "string",
                "description": "Stream entry ID; send it back as Last-Event-ID to resume",
            },
            "event": {"type": "string", "const": event},
            "data": {
                "type": "string",
                "contentMediaType": "application/json",
                "contentSchema": data,
            },
        },
    }


EVENT_STREAM_CONTENT: dict[str, Any] = {
    "schema": {
        "type": "string",
        "description": (
            "A WHATWG Server-Sent Events stream: a `retry` line first, then `status`, "
            "`progress` and `solution` events (each with `id`, `event` and one JSON `data` "
            "line, described by `itemSchema`) and `:` comment heartbeats, up to the `status` "
            "event with `final: true`."
        ),
    },
    # One event of the stream (OpenAPI 3.2 itemSchema, as FastAPI writes for SSE routes).
    "itemSchema": {
        "oneOf": [
            {
                "type": "object",
                "title": "retry",
                "description": "Sent first: reconnect after this many milliseconds.",
                "required": ["retry"],
                "properties": {"retry": {"type": "integer", "minimum": 0}},
            },
            _event_schema(
                "status",
                PlanStatusEvent.model_json_schema(),
                "The job's status changed; the last one has `final: true`.",
            ),
            _event_schema(
                "progress",
                {"$ref": "#/components/schemas/Progress"},
                "Search progress: iterations, restarts, best costs so far.",
            ),
            _event_schema(
                "solution",
                {"$ref": "#/components/schemas/Solution"},
                "An improved solution, as GET /v1/plans/{plan_id}/solutions lists it.",
            ),
        ]
    },
}


def _sse(entry_id: str, event: str, data: str) -> bytes:
    return f"id: {entry_id}\nevent: {event}\ndata: {data}\n\n".encode()


async def _event_stream(
    request: Request, tenant: str, plan_id: str, last_id: str
) -> AsyncIterator[bytes]:
    """XREAD from ``last_id`` (exclusive) until the final status event.

    Blocks at most ``_BLOCK_MS`` per read (below the client's socket timeout) and sends a
    comment heartbeat after ``sse_heartbeat_s`` of silence. A Redis outage ends the stream;
    the client reconnects with Last-Event-ID and loses nothing.
    """
    r = request.app.state.aredis
    k = keys_of(request)
    stream = k.plan_events(tenant, plan_id)
    heartbeat_s = settings_of(request).sse_heartbeat_s
    yield b"retry: 1000\n\n"
    cursor = last_id
    quiet_since = time.monotonic()
    try:
        while True:
            resp = await r.xread({stream: cursor}, count=200, block=_BLOCK_MS)
            if resp:
                for entry_id, fields in resp[0][1]:
                    cursor = entry_id
                    kind = fields.get("type", "message")
                    data = fields.get("data", "{}")
                    yield _sse(entry_id, kind, data)
                    if kind == "status" and json.loads(data).get("final"):
                        return
                quiet_since = time.monotonic()
                continue
            status = await r.hget(k.plan(tenant, plan_id), "status")
            if status is None or status in TERMINAL:
                # The final event was delivered before this connection (resumed past it).
                if not await r.xread({stream: cursor}, count=1):
                    return
                continue
            if time.monotonic() - quiet_since >= heartbeat_s:
                yield b": heartbeat\n\n"
                quiet_since = time.monotonic()
    except Exception as exc:
        if not is_outage(exc):
            raise
        log.warning("event stream ended: redis unavailable (%s)", type(exc).__name__)


@router.get(
    "/{plan_id}/events",
    operation_id="streamPlanEvents",
    summary="Server-Sent Events: status, progress and solution events; resumable",
    description=(
        "Each event's `id` is its Redis stream entry ID. Reconnect with `Last-Event-ID` (or "
        "`?last_event_id=`) to resume without gaps or duplicates. Comment heartbeats keep idle "
        "connections open; the stream ends after the final `status` event (`final: true`)."
    ),
    response_class=EventStreamResponse,
    responses={
        200: {
            "description": "The event stream",
            "content": {"text/event-stream": EVENT_STREAM_CONTENT},
        },
        **problem_responses(401, 403, 404, 422, 503),
    },
)
async def plan_events(
    request: Request,
    plan_id: str,
    last_event_id_header: Annotated[
        str | None, Header(alias="Last-Event-ID", max_length=45)
    ] = None,
    last_event_id: Annotated[str | None, Query(max_length=45)] = None,
    principal: Principal = Depends(require("plans:read")),
) -> EventStreamResponse:
    await _load(request, principal.tenant, plan_id)
    last = last_event_id_header or last_event_id or "0-0"
    if not is_stream_entry_id(last):
        raise ProblemError(
            "validation-error",
            "Last-Event-ID must be an event id this stream sent (e.g. 1718000000000-0)",
            errors=[
                {
                    "field": "header.Last-Event-ID",
                    "message": "malformed event id",
                    "code": "event_id",
                }
            ],
        )
    return EventStreamResponse(
        _event_stream(request, principal.tenant, plan_id, last),
        headers={"X-Accel-Buffering": "no"},
    )
