"""``/v1/plans``: submit (idempotent), status, solutions, SSE events, cancel, delete.

Writes go through the Lua scripts of :mod:`services.stores.plans`; the hot reads (status
polling, solutions, the event stream) use the asyncio Redis client directly.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import time
from collections.abc import AsyncIterator, Callable
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Header, Path, Query, Request, Response
from fastapi.responses import StreamingResponse
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from redis.asyncio import Redis as AsyncRedis
from starlette.types import Receive, Scope, Send

from api.auth import Principal, audit_write, require
from api.deps import (
    anatomy_store,
    in_thread,
    keys_of,
    plan_store,
    resolve_parameter_set,
    settings_of,
    shutdown_of,
)
from api.event_hub import Entry, EventHub, StreamSlots, entry_order
from api.idempotency import key_sha256, replayed_id
from api.negotiation import accepts, choose_media_type
from api.parse_gate import parse_gate_of
from api.problems import ProblemError, field_errors, is_outage, problem_responses
from api.response_headers import header_responses
from schemas.jobs import JobError, job_error, rfc3339
from schemas.markups import PlanMarkups
from schemas.planning import InsertionSite, PlanningProblem, Progress, Solution, Target, Vec3
from services.anatomy.containment import ContainmentCache, ContainmentIndex
from services.stores.keys import RedisKeys, is_valid_id, new_id
from services.stores.pagination import (
    InvalidCursorError,
    is_stream_entry_id,
    member_id,
    page_members,
    parse_index_cursor,
)
from services.stores.plans import (
    STATUS_FIELDS,
    TERMINAL,
    PlanRecord,
    Retention,
    prune_listing,
    record_from_fields,
    resolve_solutions,
)

router = APIRouter(prefix="/v1/plans", tags=["plans"])

_REPLAY_BATCH = 200
_SHUTDOWN_POLL_S = 0.25
"""How often an idle event stream checks whether the server is shutting down."""
_status_cache: dict[str, tuple[float, bytes]] = {}
"""Redis key of a plan -> (monotonic expiry, serialised PlanOut); see get_plan."""
log = logging.getLogger("capstan.api.plans")


PlanStatus = Literal["queued", "running", "succeeded", "no_solution", "failed", "cancelled"]


class TargetRequest(Target):
    """The target; ``position_mm`` may come from ``markups`` instead."""

    position_mm: Vec3 | None = None  # type: ignore[assignment]


class InsertionRequest(InsertionSite):
    """The insertion site; ``position_mm`` (and ``direction``, ``candidates_mm``) may come
    from ``markups`` instead."""

    position_mm: Vec3 | None = None  # type: ignore[assignment]


class PlanRequest(PlanningProblem):
    """A planning problem (see the planner's schema) plus where its obstacles and force
    parameters come from. Either ``anatomy_id`` (meshes uploaded to /v1/anatomies) or inline
    ``spheres`` (or both). For ``objective: force`` give ``parameter_set`` (an ID, a
    ``name/version``, an alias such as ``default``, or a name); it is resolved at submission
    to one immutable version, recorded in the job. Inline ``friction`` is accepted instead
    for parameters that are not in the registry. ``markups`` (3D Slicer ``.mrk.json``
    documents) may give the target position, the insertion point, the insertion direction
    and the entry candidates by name; a value given both there and in ``target`` /
    ``insertion`` is refused."""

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

    target: TargetRequest = Field(default_factory=TargetRequest)
    insertion: InsertionRequest = Field(default_factory=InsertionRequest)
    anatomy_id: str | None = Field(default=None, max_length=64)
    parameter_set: str | None = Field(default=None, min_length=1, max_length=200)
    markups: PlanMarkups | None = None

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
    frame: Literal["LPS"] = "LPS"
    """The frame of the stored problem and of every solution (a RAS problem is converted on
    submission)."""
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


def _problem_fields(body: PlanRequest) -> dict[str, Any]:
    """The request as problem data, with the markups' points filled in (a point given both
    ways is a 422 naming the field)."""
    from services.planning.markups import MarkupsError, apply_markups, read_markups

    fields = body.model_dump(
        exclude={"anatomy_id", "parameter_set", "friction", "markups", "tissues"}
    )
    for part in ("target", "insertion"):
        if fields[part].get("position_mm") is None:
            del fields[part]["position_mm"]
    if body.markups is None:
        return fields
    try:
        points = read_markups(body.markups, prefix="body.markups")
        return apply_markups(fields, points, override=False, prefix="body.")
    except MarkupsError as exc:
        raise ProblemError(
            "validation-error",
            str(exc),
            errors=[{"field": exc.field, "message": exc.message, "code": "markups"}],
        ) from None


def _canonical_sha256(body: PlanRequest) -> str:
    # a request without tissues hashes as it did before the field existed
    dumped = body.model_dump(mode="json", exclude={"tissues"} if body.tissues is None else None)
    text = json.dumps(dumped, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def _anatomy_index(request: Request, tenant: str, anatomy_id: str) -> ContainmentIndex | None:
    """The stored anatomy's closed parts, read once per content hash in this process; None
    when it is unknown or not ready (the submit script refuses those with their own error).

    Read from the containment artefact the preparing worker stored beside the prepared
    anatomy, so a plan request never parses meshes. An anatomy prepared before that artefact
    existed has none: its meshes are parsed here, under the process's parse gate."""
    from services.anatomy.containment import ContainmentFormatError
    from services.anatomy.ingest import Anatomy, load_mesh
    from services.stores.prepared import PreparedStore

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
                frame=u.frame,
                tissue=u.tissue,
            )
            for u in store.mesh_uploads(tenant, anatomy_id)
        )

    def load() -> ContainmentIndex:
        prepared = PreparedStore(request.app.state.redis_bin, None, keys_of(request))
        data = prepared.get_containment(tenant, anatomy_id, rec.content_hash)
        if data is not None:
            try:
                return ContainmentIndex.from_bytes(data)
            except ContainmentFormatError as exc:
                log.warning("containment artefact of %s unreadable (%s)", anatomy_id, exc)
        log.info("anatomy %s has no containment artefact: parsing its meshes", anatomy_id)
        with parse_gate_of(request).hold():
            anatomy = parse()
        if anatomy.content_hash != rec.content_hash:
            raise RuntimeError("stored mesh bytes do not match the anatomy's content hash")
        return ContainmentIndex.from_anatomy(anatomy)

    cache = getattr(request.app.state, "containment_cache", None)
    if cache is None:
        cache = request.app.state.containment_cache = ContainmentCache()
    return cache.get_index(rec.content_hash, load)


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
    if len(body.spheres) > s.max_spheres:
        msg = (
            f"at most {s.max_spheres} spheres on this server (CAPSTAN_MAX_SPHERES; got "
            f"{len(body.spheres)}); merge small obstacles or upload them as a mesh anatomy"
        )
        raise ProblemError(
            "limit-exceeded",
            f"body.spheres: {msg}",
            errors=[{"field": "body.spheres", "message": msg, "code": "limit"}],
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
    fields = _problem_fields(body)
    try:
        problem = PlanningProblem.model_validate(
            {**fields, "friction": friction, "tissues": tissues}
        )
    except ValidationError as exc:
        errs = field_errors(exc.errors(), prefix=("body",))
        raise ProblemError(
            "validation-error", f"{errs[0]['field']}: {errs[0]['message']}", errors=errs
        ) from None
    from services.anatomy.frames import problem_to_lps

    problem = problem_to_lps(problem, problem.frame)  # stored, pre-checked and planned in LPS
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
        retention=Retention.from_settings(s),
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
    # Read before the broker has the message: a worker may claim the job the moment it is
    # sent, and the answer to this request is the job as submitted (``queued``).
    submitted = await _load(request, tenant, plan_id)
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
    return plan_out(submitted)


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
        members, nxt = await in_thread(
            page_members,
            request.app.state.redis,
            keys_of(request).plan_index(principal.tenant),
            after=after,
            limit=n,
        )
    except InvalidCursorError as exc:
        raise ProblemError("validation-error", f"query.after: {exc}") from None
    out = []
    gone = []
    for member in members:
        values = await request.app.state.aredis.hmget(
            keys_of(request).plan(principal.tenant, member_id(member)), STATUS_FIELDS
        )
        if (rec := record_from_fields(values)) is not None:
            out.append(plan_out(rec))
        else:
            gone.append(member)
    if gone:  # expired by retention: drop them from the listing too
        await in_thread(
            prune_listing, request.app.state.redis, keys_of(request), principal.tenant, gone
        )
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


SOLUTION_JSON = "application/json"
ExportFormatName = Literal["json", "mrk", "vtp", "stl", "csv", "rtstruct"]


def _export_formats() -> dict[str, Any]:
    from services.exports import EXPORT_FORMATS

    return EXPORT_FORMATS


def _solution_content() -> dict[str, Any]:
    """OpenAPI 200 content: the Solution JSON and every export's media type."""
    content: dict[str, Any] = {SOLUTION_JSON: {"schema": {"$ref": "#/components/schemas/Solution"}}}
    for f in _export_formats().values():
        schema: dict[str, Any] = {"type": "string", "description": f.title}
        if f.media_type.endswith("+json"):
            schema = {"type": "object", "description": f.title}
        elif f.media_type in ("model/stl", "application/dicom"):
            schema["format"] = "binary"
        content[f.media_type] = {"schema": schema}
    return content


_SOLUTION_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {
        "description": "The solution: JSON, or an export chosen by ?format= or Accept",
        "content": _solution_content(),
    },
    **problem_responses(401, 403, 404, 406, 422, 503),
}

FormatQuery = Annotated[
    ExportFormatName | None,
    Query(
        alias="format",
        description="json (default), mrk (3D Slicer markups curve), vtp (VTK polyline), stl "
        "(needle tube), csv (force profile), rtstruct (DICOM RT Structure Set); wins over Accept",
    ),
]
AcceptHeader = Annotated[str | None, Header(alias="Accept", max_length=1000)]


def _choose_format(fmt: str | None, accept: str | None) -> tuple[str, str]:
    """(format name, response media type): ``?format=`` first, else the Accept header."""
    formats = _export_formats()
    if fmt is not None:
        if fmt == "json":
            return "json", SOLUTION_JSON
        media = formats[fmt].media_type
        # Markups are JSON: a client that asked for JSON by name gets that media type.
        if fmt == "mrk" and not accepts(accept, media) and accepts(accept, SOLUTION_JSON):
            media = SOLUTION_JSON
        return fmt, media
    offered = [SOLUTION_JSON, *(f.media_type for f in formats.values())]
    chosen = choose_media_type(accept, offered)
    if chosen is None:
        raise ProblemError(
            "not-acceptable",
            f"no representation of a solution matches Accept: {accept}; this route makes "
            + ", ".join(offered)
            + " (or pick one with ?format=)",
            available=offered,
        )
    if chosen == SOLUTION_JSON:
        return "json", chosen
    return next(f.name for f in formats.values() if f.media_type == chosen), chosen


async def _solution_response(
    request: Request,
    tenant: str,
    plan_id: str,
    raw: str,
    fmt: str | None,
    accept: str | None,
) -> Response:
    name, media = _choose_format(fmt, accept)
    if name == "json":
        return Response(content=raw, media_type=SOLUTION_JSON, headers={"Vary": "Accept"})
    from services.exports import needle_track, render

    solution = Solution.model_validate_json(raw)
    problem_json = await request.app.state.aredis.hget(
        keys_of(request).plan(tenant, plan_id), "problem"
    )
    problem = PlanningProblem.model_validate_json(problem_json)
    label = f"{plan_id}-solution-{solution.index}"

    def build() -> bytes:
        track = needle_track(
            solution,
            name=label,
            outer_diameter_mm=problem.needle.outer_diameter_mm,
            spheres=problem.spheres,
        )
        return render(track, name)

    body = await in_thread(build)
    suffix = _export_formats()[name].suffix
    return Response(
        content=body,
        media_type=media,
        headers={
            "Content-Disposition": f'attachment; filename="{label}{suffix}"',
            "Cache-Control": "no-store",
            "Vary": "Accept",
        },
    )


@router.get(
    "/{plan_id}/solutions/best",
    operation_id="getBestSolution",
    summary="The best solution so far (the last one found), as JSON or an export",
    description="The format is ?format= if given, else negotiated from Accept; "
    "see docs/exports.md.",
    responses=_SOLUTION_RESPONSES,
)
async def best_solution(
    request: Request,
    plan_id: str,
    fmt: FormatQuery = None,
    accept: AcceptHeader = None,
    principal: Principal = Depends(require("plans:read")),
) -> Response:
    rec = await _load(request, principal.tenant, plan_id)
    raw = await request.app.state.aredis.lindex(
        keys_of(request).plan_solutions(principal.tenant, plan_id), -1
    )
    if raw is None:
        raise ProblemError("not-found", f"plan {plan_id} has no solution yet (status {rec.status})")
    return await _solution_response(request, principal.tenant, plan_id, raw, fmt, accept)


@router.get(
    "/{plan_id}/solutions/{index}",
    operation_id="getSolution",
    summary="One solution by its index (0 = the first found), as JSON or an export",
    description="The format is ?format= if given, else negotiated from Accept; "
    "see docs/exports.md.",
    responses=_SOLUTION_RESPONSES,
)
async def get_solution(
    request: Request,
    plan_id: str,
    index: Annotated[int, Path(ge=0, le=1_000_000)],
    fmt: FormatQuery = None,
    accept: AcceptHeader = None,
    principal: Principal = Depends(require("plans:read")),
) -> Response:
    rec = await _load(request, principal.tenant, plan_id)
    raw = await request.app.state.aredis.lindex(
        keys_of(request).plan_solutions(principal.tenant, plan_id), index
    )
    if raw is None:
        raise ProblemError(
            "not-found",
            f"plan {plan_id} has no solution {index} ({rec.solution_count} so far)",
        )
    return await _solution_response(request, principal.tenant, plan_id, raw, fmt, accept)


@router.post(
    "/{plan_id}/cancel",
    operation_id="cancelPlan",
    status_code=202,
    response_model=PlanOut,
    summary="Cancel a plan (stops within 1 s; solutions found so far are kept)",
    description=(
        "A queued plan is `cancelled` at once. A running plan answers `running` with "
        "`cancel_requested: true` (and a `status` event says so) until its worker stops, "
        "within 1 s, and writes `cancelled`. Cancelling a cancelled plan answers it again; "
        "any other final status is a 409."
    ),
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


@router.delete(
    "/{plan_id}",
    operation_id="deletePlan",
    status_code=204,
    summary="Delete a finished plan and everything stored for it (409 while queued or running)",
    description=(
        "Removes the plan's status, solutions and events and its Idempotency-Key. A queued or "
        "running plan is refused with 409: cancel it first (`POST /v1/plans/{id}/cancel`), "
        "then delete it once its status is final. Deleting again answers 404."
    ),
    responses=problem_responses(401, 403, 404, 409, 503),
)
async def delete_plan(
    request: Request, plan_id: str, principal: Principal = Depends(require("plans:write"))
) -> Response:
    outcome, status = await in_thread(plan_store(request).delete, principal.tenant, plan_id)
    if outcome == "missing":
        raise _not_found(plan_id)
    if outcome == "active":
        raise ProblemError(
            "conflict",
            f"plan {plan_id} is {status}; cancel it (POST /v1/plans/{plan_id}/cancel) and "
            "delete it once it has finished",
            plan_status=status,
        )
    _status_cache.pop(keys_of(request).plan(principal.tenant, plan_id), None)
    await audit_write(request, principal, "plan.delete", plan_id)
    return Response(status_code=204)


# ------------------------------------------------------------------------------------ SSE


class PlanStatusEvent(BaseModel):
    """`data` of a `status` event: the job changed state (or a cancel was requested);
    `final: true` ends the stream. `status`, `message` and `cancel_requested` are what
    GET /v1/plans/{plan_id} answered at that moment."""

    status: PlanStatus
    message: str
    final: bool
    cancel_requested: bool = Field(
        description="A cancel was requested; a running job stays `running` until it stops."
    )


class PlanReconnectEvent(BaseModel):
    """`data` of a `reconnect` event: this server is shutting down before the job's final
    event; reconnect (after the `retry` it carries) with the last event ID you saw to resume
    on a server that is up."""

    reason: str
    retry_ms: int


RECONNECT_RETRY_MS = 1000
"""How long a client waits before reconnecting after a `reconnect` event."""


class EventStreamResponse(StreamingResponse):
    """An SSE body. As the route's ``response_class`` it makes ``text/event-stream`` the only
    200 media type in the OpenAPI document: the JSON default would tell generated clients to
    parse the stream as one JSON value."""

    media_type = "text/event-stream"

    def __init__(
        self,
        content: AsyncIterator[bytes],
        status_code: int = 200,
        headers: dict[str, str] | None = None,
        *,
        on_close: Callable[[], None] | None = None,
    ) -> None:
        super().__init__(content, status_code=status_code, headers=headers)
        self._on_close = on_close

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Stream, then run ``on_close`` however the stream ended (done, client gone, error):
        it gives back the stream's slot under the per-key and per-tenant caps."""
        try:
            await super().__call__(scope, receive, send)
        finally:
            if self._on_close is not None:
                self._on_close()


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
            "line, described by `x-itemSchema`) and `:` comment heartbeats, up to the `status` "
            "event with `final: true`; or, when the server shuts down first, up to a "
            "`reconnect` event (no `id`, so Last-Event-ID stays the last entry seen)."
        ),
    },
    # One event of the stream. OpenAPI 3.2 calls this ``itemSchema``; these documents are
    # 3.1, where a Media Type Object admits no such field, so it is carried as an extension.
    "x-itemSchema": {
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
            {
                "type": "object",
                "title": "reconnect event",
                "description": (
                    "The server is shutting down before the final `status` event: reconnect "
                    "after `retry` milliseconds with Last-Event-ID = the last `id` received."
                ),
                "required": ["retry", "event", "data"],
                "properties": {
                    "retry": {"type": "integer", "minimum": 0},
                    "event": {"type": "string", "const": "reconnect"},
                    "data": {
                        "type": "string",
                        "contentMediaType": "application/json",
                        "contentSchema": PlanReconnectEvent.model_json_schema(),
                    },
                },
            },
        ]
    },
}


def _sse(entry_id: str, event: str, data: str) -> bytes:
    return f"id: {entry_id}\nevent: {event}\ndata: {data}\n\n".encode()


def _reconnect_frame(reason: str) -> bytes:
    """No ``id:`` line: a client's Last-Event-ID stays the last stream entry it got."""
    data = PlanReconnectEvent(reason=reason, retry_ms=RECONNECT_RETRY_MS).model_dump_json()
    return f"retry: {RECONNECT_RETRY_MS}\nevent: reconnect\ndata: {data}\n\n".encode()


async def _solution_bodies(
    r: AsyncRedis,
    k: RedisKeys,
    tenant: str,
    plan_id: str,
    entries: list[tuple[str, dict[str, str]]],
) -> dict[str, str]:
    """Entry ID -> solution JSON for the ``solution`` events of one read: they carry only the
    solution's sequence number (the body is stored once, in the solutions list)."""
    refs = [(eid, f["seq"]) for eid, f in entries if f.get("type") == "solution" and "seq" in f]
    if not refs:
        return {}
    found = await resolve_solutions(r, k, tenant, plan_id, [seq for _, seq in refs])
    return {eid: body for (eid, _), body in zip(refs, found, strict=True) if body is not None}


async def _event_stream(
    request: Request, tenant: str, plan_id: str, last_id: str
) -> AsyncIterator[bytes]:
    """The plan's events after ``last_id`` (exclusive), up to the final status event.

    Live events come from the process's shared reader (api/event_hub.py); what happened
    before this connection is replayed with non-blocking XREADs. A comment heartbeat follows
    ``sse_heartbeat_s`` of silence. A Redis outage ends the stream; the client reconnects with
    Last-Event-ID and loses nothing. When the server is asked to stop, the stream ends within
    ``_SHUTDOWN_POLL_S`` with a ``reconnect`` event, well inside uvicorn's graceful-shutdown
    timeout (which would otherwise cancel it mid-body).
    """
    r = request.app.state.aredis
    k = keys_of(request)
    hub: EventHub = request.app.state.event_hub
    shutdown = shutdown_of(request)
    stream = k.plan_events(tenant, plan_id)
    heartbeat_s = settings_of(request).sse_heartbeat_s
    yield f"retry: {RECONNECT_RETRY_MS}\n\n".encode()
    cursor = entry_order(last_id)
    cursor_id = last_id

    def fresh(entries: list[Entry]) -> list[Entry]:
        return [e for e in entries if entry_order(e[0]) > cursor]

    async def replay() -> list[Entry]:
        resp = await r.xread({stream: cursor_id}, count=_REPLAY_BATCH)
        return list(resp[0][1]) if resp else []

    async def next_item() -> object:
        """The reader's next batch (or end/error), None after ``heartbeat_s`` of silence;
        waits in short slices so that a shutdown is noticed promptly."""
        quiet_until = time.monotonic() + heartbeat_s
        while not shutdown.is_set():
            left = quiet_until - time.monotonic()
            if left <= 0:
                return None
            try:
                return await asyncio.wait_for(sub.queue.get(), min(left, _SHUTDOWN_POLL_S))
            except TimeoutError:
                continue
        return "shutdown"

    try:
        async with hub.subscribe(stream, k.plan(tenant, plan_id)) as sub:
            pending = await replay()
            if not pending:
                status = await r.hget(k.plan(tenant, plan_id), "status")
                if status is None or status in TERMINAL:
                    # Resumed past the final event (or the plan is gone): unless the final
                    # event landed just now, there is nothing more to send.
                    pending = await replay()
                    if not pending:
                        return
            while True:
                batch = fresh(pending)
                bodies = await _solution_bodies(r, k, tenant, plan_id, batch)
                for entry_id, fields in batch:
                    cursor, cursor_id = entry_order(entry_id), entry_id
                    kind = fields.get("type", "message")
                    data = fields.get("data") or bodies.get(entry_id)
                    if data is None:  # a superseded solution of a compacted plan
                        continue
                    yield _sse(entry_id, kind, data)
                    if kind == "status" and json.loads(data).get("final"):
                        return
                if shutdown.is_set():  # after what was read: the client resumes past it
                    yield _reconnect_frame("the server is shutting down")
                    return
                if len(pending) >= _REPLAY_BATCH:
                    pending = await replay()  # still catching up
                    continue
                item = await next_item()
                if item is None:
                    pending = []
                    yield b": heartbeat\n\n"
                    continue
                if item == "shutdown":
                    yield _reconnect_frame("the server is shutting down")
                    return
                if item == "ended":
                    pending = await replay()
                    if not pending:
                        return
                elif item in ("error", "overflow"):
                    return
                else:
                    assert isinstance(item, list)
                    pending = item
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
        "connections open; the stream ends after the final `status` event (`final: true`). "
        "A server shutting down ends open streams with a `reconnect` event (and a `retry`): "
        "reconnect then with the last `id` received; the job itself is handed back to the "
        "queue with its solutions and continues on the next worker."
        "Open streams are capped per API key and per tenant on each server (429 "
        "`too-many-streams` with Retry-After)."
    ),
    response_class=EventStreamResponse,
    responses={
        200: {
            "description": "The event stream",
            "content": {"text/event-stream": EVENT_STREAM_CONTENT},
        },
        **problem_responses(401, 403, 404, 422, 429, 503),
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
    slots: StreamSlots = request.app.state.stream_slots
    try:
        release = slots.acquire(principal.key_id, principal.tenant)
    except ProblemError:
        request.app.state.metrics.sse_streams_refused.inc()
        raise
    return EventStreamResponse(
        _event_stream(request, principal.tenant, plan_id, last),
        headers={"X-Accel-Buffering": "no"},
        on_close=release,
    )
