"""Audit trail of every write (who, tenant, action, resource, time), kept in a Redis stream.

Entries never contain request bodies or free text: only identifiers and the action verb.
"""

from __future__ import annotations

import time
from typing import Any

import redis
import redis.asyncio as aredis

from services.stores.keys import RedisKeys, get_keys

AUDIT_MAXLEN = 1_000_000  # approximate trim bound; older entries go first


def audit_fields(
    actor: str, tenant: str, action: str, resource: str, outcome: str
) -> dict[str, str]:
    return {
        "time": f"{time.time():.6f}",
        "actor": actor,
        "tenant": tenant,
        "action": action,
        "resource": resource,
        "outcome": outcome,
    }


_TRIM: dict[str, Any] = {"maxlen": AUDIT_MAXLEN, "approximate": True}


def _entry(
    actor: str, tenant: str, action: str, resource: str, outcome: str, keys: RedisKeys | None
) -> tuple[str, Any]:
    """Stream key and fields of one entry (shared by the sync and async writers)."""
    return (keys or get_keys()).audit(), audit_fields(actor, tenant, action, resource, outcome)


def record(
    client: redis.Redis,
    actor: str,
    tenant: str,
    action: str,
    resource: str,
    outcome: str = "ok",
    keys: RedisKeys | None = None,
) -> None:
    client.xadd(*_entry(actor, tenant, action, resource, outcome, keys), **_TRIM)


async def arecord(
    client: aredis.Redis,
    actor: str,
    tenant: str,
    action: str,
    resource: str,
    outcome: str = "ok",
    keys: RedisKeys | None = None,
) -> None:
    await client.xadd(*_entry(actor, tenant, action, resource, outcome, keys), **_TRIM)


def read(
    client: redis.Redis,
    *,
    after: str = "-",
    count: int = 100,
    tenant: str | None = None,
    keys: RedisKeys | None = None,
) -> list[dict[str, Any]]:
    """Oldest first from ``after`` (exclusive when an entry id is given)."""
    k = keys or get_keys()
    start = "-" if after == "-" else f"({after}"
    out: list[dict[str, Any]] = []
    entries: list[tuple[str, dict[str, str]]] = client.xrange(k.audit(), min=start, count=count)  # type: ignore[assignment]
    for entry_id, fields in entries:
        if tenant is None or fields.get("tenant") == tenant:
            out.append({"id": entry_id, **fields})
    return out
