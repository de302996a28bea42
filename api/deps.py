"""Request-scoped access to stores and the parameter-set registry (one place for lookups)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

from fastapi import Request
from starlette.concurrency import run_in_threadpool

from api.problems import ProblemError
from api.shutdown import ShutdownNotice
from schemas.forcemodel import FrictionParameters
from services.settings import Settings
from services.stores.anatomies import AnatomyStore
from services.stores.keys import RedisKeys
from services.stores.plans import PlanStore
from services.stores.redis_conn import ReplicaWait

T = TypeVar("T")


def settings_of(request: Request) -> Settings:
    s: Settings = request.app.state.settings
    return s


def keys_of(request: Request) -> RedisKeys:
    k: RedisKeys = request.app.state.keys
    return k


def shutdown_of(request: Request) -> ShutdownNotice:
    n: ShutdownNotice = request.app.state.shutdown
    return n


def app_state_store(request: Request, name: str, make: Callable[[], T]) -> T:
    """The store kept on app.state under ``name``, made on first use (one per app)."""
    store = getattr(request.app.state, name, None)
    if store is None:
        store = make()
        setattr(request.app.state, name, store)
    return store


def plan_store(request: Request) -> PlanStore:
    return app_state_store(
        request,
        "plan_store",
        lambda: PlanStore(
            request.app.state.redis,
            keys_of(request),
            ReplicaWait.from_settings(request.app.state.settings),
        ),
    )


def anatomy_store(request: Request) -> AnatomyStore:
    state = request.app.state
    return app_state_store(
        request,
        "anatomy_store",
        lambda: AnatomyStore(state.redis, state.redis_bin, keys_of(request)),
    )


async def in_thread(fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
    """Blocking store / broker / CPU work off the event loop."""
    return await run_in_threadpool(fn, *args, **kwargs)


@dataclass(frozen=True)
class ResolvedParameters:
    parameters: FrictionParameters
    record: dict[str, Any]
    """What the job records: id, name, version, ref, tenant scope, content hash, reference."""
    tissues: dict[str, FrictionParameters] = field(default_factory=dict)
    """The version's named tissues over ``parameters`` (its default tissue); often none."""


def resolve_parameter_set(
    request: Request, ref: str, tenant: str, field: str
) -> ResolvedParameters:
    """Resolve an ID / name/version / alias / name to ONE immutable, non-deprecated version.

    Blocking (sync registry): call through ``in_thread``.
    """
    from services.stores import parameter_sets as ps

    registry = ps.ParameterSetRegistry(request.app.state.redis, keys_of(request))
    try:
        rec = registry.resolve(ref, tenant)
    except (ps.ParameterSetNotFoundError, ps.InvalidReferenceError) as exc:
        raise ProblemError(
            "parameter-set-not-usable",
            f"{field}: {exc}",
            errors=[{"field": field, "message": str(exc), "code": "parameter_set_unknown"}],
        ) from None
    if rec.deprecated:
        reason = rec.deprecation.reason if rec.deprecation and rec.deprecation.reason else ""
        why = f": {reason}" if reason else ""
        msg = f"parameter set {rec.ref} ({rec.id}) is deprecated{why}; choose a current version"
        raise ProblemError(
            "parameter-set-not-usable",
            f"{field}: {msg}",
            errors=[{"field": field, "message": msg, "code": "parameter_set_deprecated"}],
        )
    return ResolvedParameters(
        parameters=FrictionParameters.from_model(rec.model),
        tissues={t.name: FrictionParameters.from_model(t.model) for t in rec.tissues},
        record={
            "requested": ref,
            "id": rec.id,
            "name": rec.name,
            "version": rec.version,
            "ref": rec.ref,
            "scope": "shared" if rec.tenant is None else "tenant",
            "content_sha256": rec.content_sha256,
        },
    )
