"""``GET /v1/audit``: the tenant's audit trail of writes (admin scope only)."""

from __future__ import annotations

import re
from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request
from pydantic import BaseModel

from api.auth import Principal, require
from api.deps import in_thread
from api.problems import ProblemError, problem_responses
from services.stores import audit

router = APIRouter(prefix="/v1/audit", tags=["audit"])
_ID = re.compile(r"^\d{1,20}-\d{1,20}$")


class AuditEntry(BaseModel):
    id: str
    time: float
    actor: str
    """API key ID that made the request."""
    tenant: str
    action: str
    resource: str
    outcome: str


class AuditPage(BaseModel):
    items: list[AuditEntry]
    next_cursor: str | None


@router.get(
    "",
    response_model=AuditPage,
    summary="Audit trail of the tenant's writes, oldest first (admin)",
    responses=problem_responses(401, 403, 422, 503),
)
async def read_audit(
    request: Request,
    after: Annotated[
        str | None, Query(max_length=45, description="next_cursor of the previous page")
    ] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    principal: Principal = Depends(require("admin")),
) -> AuditPage:
    if after is not None and not _ID.match(after):
        raise ProblemError("validation-error", "query.after: cursor is not one this API returned")
    items: list[AuditEntry] = []
    cursor = after or "-"
    # The stream holds every tenant: scan forward until a page of this tenant's entries.
    for _ in range(50):
        batch = await in_thread(audit.read, request.app.state.redis, after=cursor, count=500)
        if not batch:
            break
        for e in batch:
            cursor = e["id"]
            if e.get("tenant") == principal.tenant:
                items.append(AuditEntry(**{**e, "time": float(e["time"])}))
                if len(items) == limit:
                    return AuditPage(items=items, next_cursor=cursor)
    return AuditPage(items=items, next_cursor=None)
