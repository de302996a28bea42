"""Authentication, scopes and per-key rate limits: the single place every route goes through.

Routes declare ``principal: Principal = Depends(require("plans:write"))`` and pass
``principal.tenant`` to the stores, whose keys contain the tenant, so another hospital's IDs are
simply not found (404, never 403). ``/healthz`` is the only unauthenticated route.
"""

from __future__ import annotations

import math
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

from fastapi import Depends, Request

from api.problems import ProblemError
from services.settings import ALL_SCOPES, Settings
from services.stores import audit
from services.stores.api_keys import ApiKeyStore, is_live_match, parse_token, secret_digest


@dataclass(frozen=True)
class Principal:
    """The authenticated caller: one tenant (hospital) and its granted scopes."""

    key_id: str
    tenant: str
    scopes: frozenset[str]

    def has(self, scope: str) -> bool:
        return "admin" in self.scopes or scope in self.scopes


# (key_id, sha256(secret)) -> (principal, monotonic expiry): a poll does not need to re-read and
# re-verify its key. With rate limiting on (the default) each request still makes one round
# trip, which also re-checks revocation, so a revoked key is refused at once; with the limit
# off, revocation takes effect within CAPSTAN_AUTH_CACHE_S.
_verified: dict[tuple[str, str], tuple[Principal, float]] = {}
_CACHE_MAX = 10_000


def _settings(request: Request) -> Settings:
    s: Settings = request.app.state.settings
    return s


async def authenticate(request: Request) -> Principal:
    """Bearer API key -> Principal; 401 if missing/invalid/revoked, 429 past the rate limit."""
    cached = getattr(request.state, "principal", None)
    if isinstance(cached, Principal):
        return cached
    settings = _settings(request)
    if settings.auth_disabled:
        p = Principal("anonymous", settings.default_tenant, ALL_SCOPES)
        request.state.principal = p
        return p
    header = request.headers.get("authorization", "")
    scheme, _, token = header.partition(" ")
    challenge = {"WWW-Authenticate": 'Bearer realm="capstan"'}
    if scheme.lower() != "bearer" or not token.strip():
        raise ProblemError(
            "unauthorized",
            "send `Authorization: Bearer <API key>` (create one with `capstan keys create`)",
            headers=challenge,
        )
    parsed = parse_token(token.strip())
    if parsed is None:
        raise ProblemError("unauthorized", "the API key is malformed", headers=challenge)
    key_id, secret = parsed
    r = request.app.state.aredis
    k = request.app.state.keys
    limit = settings.rate_limit_per_minute
    window = int(time.time() // 60)
    digest = secret_digest(secret)
    now = time.monotonic()
    cached_p = _verified.get((key_id, digest))
    principal = cached_p[0] if cached_p is not None and cached_p[1] > now else None
    if principal is None or limit:
        async with r.pipeline(transaction=False) as pipe:
            if principal is None:
                pipe.hgetall(k.api_key(key_id))
            else:
                # the rate limit costs a round trip anyway: re-check revocation in it for free
                pipe.hmget(k.api_key(key_id), ["sha256", "revoked_at"])
            if limit:
                pipe.incr(k.rate_window(key_id, window))
                pipe.expire(k.rate_window(key_id, window), 120)
            results = await pipe.execute()
        if principal is not None:
            stored_sha, revoked_at = results[0]
            if not is_live_match(stored_sha, revoked_at, digest):
                _verified.pop((key_id, digest), None)
                raise ProblemError(
                    "unauthorized", "the API key is unknown or revoked", headers=challenge
                )
            results = results[1:]
        else:
            rec = ApiKeyStore.verify_fields(key_id, digest, results[0])
            if rec is None:
                raise ProblemError(
                    "unauthorized", "the API key is unknown or revoked", headers=challenge
                )
            principal = Principal(rec.key_id, rec.tenant, rec.scopes)
            if settings.auth_cache_s > 0:
                if len(_verified) > _CACHE_MAX:
                    _verified.clear()
                _verified[(key_id, digest)] = (principal, now + settings.auth_cache_s)
            results = results[1:]
        if limit and int(results[0]) > limit:
            retry = max(1, math.ceil((window + 1) * 60 - time.time()))
            raise ProblemError(
                "rate-limited",
                f"more than {limit} requests in this minute for this API key",
                headers={"Retry-After": str(retry)},
            )
    request.state.principal = principal
    return principal


def require(*scopes: str) -> Callable[..., Awaitable[Principal]]:
    """Dependency factory: authenticated and holding every listed scope (``admin`` holds all)."""
    unknown = set(scopes) - ALL_SCOPES
    if unknown:
        raise ValueError(f"unknown scopes {unknown}")

    async def dependency(principal: Principal = Depends(authenticate)) -> Principal:
        missing = [s for s in scopes if not principal.has(s)]
        if missing:
            raise ProblemError("forbidden", f"this API key lacks the scope(s) {', '.join(missing)}")
        return principal

    return dependency


async def audit_write(request: Request, principal: Principal, action: str, resource: str) -> None:
    """Record a successful write in the audit stream (identifiers only, no payloads)."""
    await audit.arecord(
        request.app.state.aredis,
        principal.key_id,
        principal.tenant,
        action,
        resource,
        keys=request.app.state.keys,
    )
