"""Idempotency-Key replays, shared by the routes that honour the header.

A store keeps, per tenant and key, ``"{sha256 of what the key is bound to} {resource id}"``
(the plan and anatomy stores write it when they create the resource); a retry with the same
key gets that resource again, a request with other content under the same key a problem.
"""

from __future__ import annotations

import hashlib
from typing import Any

from fastapi import Response

from api.problems import ProblemError


def key_sha256(key: str | None) -> str | None:
    """What the stores keep of a client's key (never the key itself)."""
    return hashlib.sha256(key.encode()).hexdigest() if key else None


def replayed_id(
    response: Response,
    stored: str,
    body_sha: str,
    *,
    location_prefix: str,
    existing_field: str,
    mismatch: str,
) -> str:
    """The ID a stored key points to, with ``Location`` and ``Idempotent-Replayed`` set on
    ``response``; a ``idempotency-key-reused`` problem (naming the existing resource in
    ``existing_field``) when the key was bound to other content."""
    stored_body, resource_id = stored.split(" ", 1)
    if stored_body != body_sha:
        existing: dict[str, Any] = {existing_field: f"{location_prefix}/{resource_id}"}
        raise ProblemError("idempotency-key-reused", mismatch, **existing)
    response.headers["Location"] = f"{location_prefix}/{resource_id}"
    response.headers["Idempotent-Replayed"] = "true"
    return resource_id
