"""Shared plumbing of the fitting routers: stores on app.state, limits, error mapping."""

from __future__ import annotations

from fastapi import Request

from api.auth import Principal
from api.problems import ProblemError
from services.settings import Settings
from services.stores import audit
from services.stores.datasets import DatasetStore, FitJobStore
from services.stores.keys import RedisKeys
from services.stores.parameter_sets import (
    AliasPreconditionFailedError,
    ParameterSetRegistry,
    RecordIntegrityError,
    RegistryError,
)

READ = "models:read"
WRITE = "models:write"


def settings_of(request: Request) -> Settings:
    s: Settings = request.app.state.settings
    return s


def _keys(request: Request) -> RedisKeys:
    k: RedisKeys = request.app.state.keys
    return k


def registry(request: Request) -> ParameterSetRegistry:
    reg = getattr(request.app.state, "pset_registry", None)
    if reg is None:
        reg = request.app.state.pset_registry = ParameterSetRegistry(
            request.app.state.redis, _keys(request)
        )
    return reg


def datasets(request: Request) -> DatasetStore:
    store = getattr(request.app.state, "dataset_store", None)
    if store is None:
        store = request.app.state.dataset_store = DatasetStore(
            request.app.state.redis, _keys(request)
        )
    return store


def fit_jobs(request: Request) -> FitJobStore:
    store = getattr(request.app.state, "fit_job_store", None)
    if store is None:
        store = request.app.state.fit_job_store = FitJobStore(
            request.app.state.redis, _keys(request)
        )
    return store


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
        headers = {"ETag": f'"{exc.current}"'} if exc.current else None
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
        keys=_keys(request),
    )
