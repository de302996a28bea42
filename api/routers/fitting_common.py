"""Shared plumbing of the fitting routers: stores on app.state, limits, error mapping."""

from __future__ import annotations

from fastapi import Request

from api.auth import Principal
from api.deps import app_state_store, keys_of, settings_of
from api.problems import ProblemError
from services.stores import audit
from services.stores.datasets import DatasetStore, FitJobStore
from services.stores.parameter_sets import (
    AliasPreconditionFailedError,
    ParameterSetRegistry,
    RecordIntegrityError,
    RegistryError,
)
from services.stores.redis_conn import ReplicaWait

READ = "models:read"
WRITE = "models:write"


def registry(request: Request) -> ParameterSetRegistry:
    return app_state_store(
        request,
        "pset_registry",
        lambda: ParameterSetRegistry(
            request.app.state.redis,
            keys_of(request),
            ReplicaWait.from_settings(request.app.state.settings),
        ),
    )


def datasets(request: Request) -> DatasetStore:
    return app_state_store(
        request, "dataset_store", lambda: DatasetStore(request.app.state.redis, keys_of(request))
    )


def fit_jobs(request: Request) -> FitJobStore:
    return app_state_store(
        request, "fit_job_store", lambda: FitJobStore(request.app.state.redis, keys_of(request))
    )


def page_limit(request: Request, limit: int | None) -> int:
    s = settings_of(request)
    if limit is None:
        return s.page_limit_default
    if not 1 <= limit <= s.page_limit_max:
        raise ProblemError(
            "validation-error",
            f"query.limit: must be between 1 and {s.page_limit_max}",
            errors=[
                {
                    "field": "query.limit",
                    "message": f"must be between 1 and {s.page_limit_max}",
                    "code": "range",
                }
            ],
        )
    return limit


def registry_problem(exc: RegistryError) -> ProblemError:
    """Registry errors -> problem+json (precondition failures carry the current ETag)."""
    if isinstance(exc, AliasPreconditionFailedError):
        headers = {"ETag": f'"{exc.current_etag}"'} if exc.current_etag else None
        return ProblemError(
            "precondition-failed", exc.message, headers=headers, current_target_id=exc.current
        )
    if isinstance(exc, RecordIntegrityError):
        return ProblemError("internal-error", exc.message)
    return ProblemError(exc.kind, exc.message)


def record_write(request: Request, principal: Principal, action: str, resource: str) -> None:
    """Audit trail entry (identifiers only)."""
    audit.record(
        request.app.state.redis,
        principal.key_id,
        principal.tenant,
        action,
        resource,
        keys=keys_of(request),
    )
