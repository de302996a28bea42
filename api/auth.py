"""Authentication, scopes, per-key rate limits and the per-client limit of failed
authentications: the single place every route goes through.

Routes declare ``principal: Principal = Depends(require("plans:write"))`` and pass
``principal.tenant`` to the stores, whose keys contain the tenant, so another hospital's IDs are
simply not found (404, never 403). Only the probes, ``/metrics`` (unless
``CAPSTAN_METRICS_REQUIRE_ADMIN``), ``/openapi.json`` and the viewer page shells answer without
a key.
"""

from __future__ import annotations

import ipaddress
import logging
import math
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import NoReturn

import structlog
from fastapi import Depends, Request
from redis.exceptions import RedisError

from api.problems import ProblemError, storage_full_error
from services.settings import ALL_SCOPES, Settings
from services.stores import audit
from services.stores.api_keys import ApiKeyStore, is_live_match, parse_token, secret_digest
from services.stores.redis_conn import is_storage_full

log = logging.getLogger("capstan.api.auth")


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
_CHALLENGE = {"WWW-Authenticate": 'Bearer realm="capstan"'}


def _settings(request: Request) -> Settings:
    s: Settings = request.app.state.settings
    return s


def _retry_after_s(window: int) -> str:
    return str(max(1, math.ceil((window + 1) * 60 - time.time())))


def _client_bucket(request: Request) -> str:
    """Who a failed authentication is counted against: the client's address as the server
    sees it (behind a proxy, run uvicorn with ``--proxy-headers`` so it is the real client),
    an IPv6 client's /64 network (one host usually holds a whole /64)."""
    host = request.client.host if request.client else ""
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return host[:64] or "unknown"
    if isinstance(ip, ipaddress.IPv6Address):
        if ip.ipv4_mapped is not None:
            return str(ip.ipv4_mapped)
        return str(ipaddress.IPv6Network((ip, 64), strict=False))
    return str(ip)


async def _refuse(request: Request, message: str) -> NoReturn:
    """401, or 429 once this client failed more than CAPSTAN_AUTH_FAILURES_PER_MINUTE times
    this minute.

    Failures are counted per client, never per key ID: key IDs are not secret (audit actor,
    ``keys list``), so a counter under the key ID would let anyone lock its holder out. The
    refusal only ever replaces a 401, so a correct key from the same address is still served.
    Counting is best effort: if Redis refuses the write, the answer stays 401.
    """
    settings = _settings(request)
    limit = settings.auth_failures_per_minute
    if limit:
        window = int(time.time() // 60)
        key = request.app.state.keys.auth_failures(window)
        try:
            async with request.app.state.aredis.pipeline(transaction=False) as pipe:
                pipe.hincrby(key, _client_bucket(request), 1)
                pipe.expire(key, 120)
                failures, _ = await pipe.execute()
        except RedisError:
            failures = 0
        if int(failures) > limit:
            raise ProblemError(
                "rate-limited",
                f"more than {limit} failed authentications in this minute from this client; "
                "check the API key",
                headers={"Retry-After": _retry_after_s(window)},
            )
    raise ProblemError("unauthorized", message, headers=_CHALLENGE)


_READ_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})

# (key_id, minute window) -> requests counted in this process while Redis refused the count.
_local_counts: dict[tuple[str, int], int] = {}


def _counted(request: Request, key_id: str, window: int, counted: object) -> int:
    """This minute's request count for the key, from the pipeline's INCR result.

    When Redis is full (``maxmemory``, ``noeviction``) it refuses the INCR. A write would be
    refused a moment later anyway, so it is answered ``storage-full`` now, before it touches
    anything. A read needs no write to be served, so it must not fail because its count could
    not be stored: it is counted in this process instead (same limit, per process rather than
    per deployment while Redis is full), with a warning and
    ``capstan_rate_limit_unrecorded_total``. Any other Redis error propagates as before.
    """
    if isinstance(counted, Exception):
        if not is_storage_full(counted):
            raise counted
        if request.method not in _READ_METHODS:
            raise storage_full_error()
        if len(_local_counts) > _CACHE_MAX:
            _local_counts.clear()
        for stale in [w for w in _local_counts if w[1] < window]:
            del _local_counts[stale]
        n = _local_counts.get((key_id, window), 0) + 1
        _local_counts[(key_id, window)] = n
        if n == 1:
            log.warning("rate limit counted in process: redis is full and refuses the count")
        request.app.state.metrics.rate_limit_unrecorded.inc()
        return n
    return int(str(counted))


async def authenticate(request: Request) -> Principal:
    """Bearer API key -> Principal; 401 if missing/invalid/revoked, 429 past the rate limit.

    The secret is verified before anything is counted against the key: only requests that
    prove the secret spend the key's budget (CAPSTAN_RATE_LIMIT_PER_MINUTE). Failures are
    limited per client by :func:`_refuse`.
    """
    cached = getattr(request.state, "principal", None)
    if isinstance(cached, Principal):
        return cached
    settings = _settings(request)
    if settings.auth_disabled:
        p = Principal("anonymous", settings.default_tenant, ALL_SCOPES)
        request.state.principal = p
        structlog.contextvars.bind_contextvars(tenant=p.tenant)
        return p
    header = request.headers.get("authorization", "")
    scheme, _, token = header.partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        await _refuse(
            request,
            "send `Authorization: Bearer <API key>` (create one with `capstan keys create`)",
        )
    parsed = parse_token(token.strip())
    if parsed is None:
        await _refuse(request, "the API key is malformed")
    key_id, secret = parsed
    r = request.app.state.aredis
    k = request.app.state.keys
    limit = settings.rate_limit_per_minute
    window = int(time.time() // 60)
    digest = secret_digest(secret)
    now = time.monotonic()
    cached_p = _verified.get((key_id, digest))
    principal = cached_p[0] if cached_p is not None and cached_p[1] > now else None
    count = 0
    if principal is None:
        rec = ApiKeyStore.verify_fields(key_id, digest, await r.hgetall(k.api_key(key_id)))
        if rec is None:
            await _refuse(request, "the API key is unknown or revoked")
        principal = Principal(rec.key_id, rec.tenant, rec.scopes)
        if settings.auth_cache_s > 0:
            if len(_verified) > _CACHE_MAX:
                _verified.clear()
            _verified[(key_id, digest)] = (principal, now + settings.auth_cache_s)
        if limit:
            async with r.pipeline(transaction=False) as pipe:
                pipe.incr(k.rate_window(key_id, window))
                pipe.expire(k.rate_window(key_id, window), 120)
                counted, _ = await pipe.execute(raise_on_error=False)
            count = _counted(request, key_id, window, counted)
    elif limit:
        # The rate limit costs a round trip anyway: re-check revocation in it for free. The
        # cache holds only (key ID, digest) pairs that were verified, so this counts only the
        # holder of the right secret.
        async with r.pipeline(transaction=False) as pipe:
            pipe.hmget(k.api_key(key_id), ["sha256", "revoked_at"])
            pipe.incr(k.rate_window(key_id, window))
            pipe.expire(k.rate_window(key_id, window), 120)
            fields, counted, _ = await pipe.execute(raise_on_error=False)
        if isinstance(fields, Exception):
            raise fields
        stored_sha, revoked_at = fields
        if not is_live_match(stored_sha, revoked_at, digest):
            _verified.pop((key_id, digest), None)
            await _refuse(request, "the API key is unknown or revoked")
        count = _counted(request, key_id, window, counted)
    if limit and count > limit:
        raise ProblemError(
            "rate-limited",
            f"more than {limit} requests in this minute for this API key",
            headers={"Retry-After": _retry_after_s(window)},
        )
    request.state.principal = principal
    # the request's log lines (the access line included) and the jobs it enqueues carry it
    structlog.contextvars.bind_contextvars(tenant=principal.tenant)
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
