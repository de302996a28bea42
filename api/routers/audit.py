"""``GET /v1/audit``: the audit trail of every write, for keys with the ``admin`` scope.

Mounted in both services (they share one trail). An admin sees its own tenant's entries only,
like every other resource: tenants stay confined even for administrators.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request
from pydantic import BaseModel, Field

from api.auth import Principal, require
from api.deps import in_thread, keys_of, settings_of
from api.problems import ProblemError, problem_responses
from services.stores.pagination import is_stream_entry_id, stream_range_after

TAG = {"name": "audit", "description": "Who wrote what, when (admin keys, own tenant only)."}
router = APIRouter(prefix="/v1/audit", tags=[TAG["name"]])

_SCAN_FACTOR = 20
"""Entries scanned per entry returned at most: the trail is shared, filtered by tenant."""


class AuditEntry(BaseModel):
    id: str = Field(description="Stream entry ID (monotonic); pass as `after` to page on")
    time: float = Field(description="Unix time in seconds")
    actor: str = Field(description="API key ID (or `cli` for `capstan keys`)")
    tenant: str
    action: str = Field(description="e.g. plan.create, anatomy.delete, alias.move")
    resource: str
    outcome: str


class AuditPage(BaseModel):
    items: list[AuditEntry]
    next_cursor: str | None = Field(description="`after` for the next page; null at the end")


def _read_page(request: Request, tenant: str, after: str, limit: int) -> AuditPage:
    """Oldest first from ``after``; scans a bounded number of shared entries per call."""
    r = request.app.state.redis
    stream = keys_of(request).audit()
    items: list[AuditEntry] = []
    cursor = after
    budget = limit * _SCAN_FACTOR
    exhausted = False
    while len(items) < limit and budget > 0:
        start = stream_range_after(cursor)
        batch = [] if start is None else r.xrange(stream, min=start, count=min(budget, 500))
        if not batch:
            exhausted = True
            break
        budget -= len(batch)
        for entry_id, fields in batch:
            cursor = entry_id
            if fields.get("tenant") == tenant:
                items.append(
                    AuditEntry(
                        id=entry_id,
                        time=float(fields.get("time", 0.0)),
                        actor=fields.get("actor", ""),
                        tenant=fields.get("tenant", ""),
                        action=fields.get("action", ""),
                        resource=fields.get("resource", ""),
                        outcome=fields.get("outcome", ""),
                    )
                )
                if len(items) == limit:
                    break
    if not exhausted and not r.xrange(stream, min=stream_range_after(cursor), count=1):
        exhausted = True
    return AuditPage(items=items, next_cursor=None if exhausted else cursor)


@router.get(
    "",
    operation_id="listAuditEntries",
    response_model=AuditPage,
    summary="Audit trail of the tenant's writes (who, action, resource, time); admin only",
    responses=problem_responses(401, 403, 422, 429, 503),
)
async def read_audit(
    request: Request,
    after: Annotated[
        str | None,
        Query(max_length=45, description="next_cursor of the previous page (an entry ID)"),
    ] = None,
    limit: Annotated[int | None, Query(ge=1, le=500)] = None,
    principal: Principal = Depends(require("admin")),
) -> AuditPage:
    s = settings_of(request)
    n = min(limit or s.page_limit_default, s.page_limit_max)
    cursor = after or "0-0"
    if not is_stream_entry_id(cursor):
        raise ProblemError(
            "validation-error",
            "query.after: use the next_cursor of a previous page (e.g. 1718000000000-0)",
            errors=[{"field": "query.after", "message": "malformed cursor", "code": "cursor"}],
        )
    return await in_thread(_read_page, request, principal.tenant, cursor, n)


__all__ = ["AuditEntry", "AuditPage", "router"]
