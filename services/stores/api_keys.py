"""API keys: hashed at rest, each bound to one tenant and a set of scopes.

A key reads ``cap_<key_id>_<secret>``; only sha256(secret) is stored (the secret has 256 bits of
entropy, so a slow KDF adds nothing). Lookup is by key_id, comparison in constant time.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import time
from dataclasses import dataclass

import redis

from services.settings import ALL_SCOPES
from services.stores.keys import RedisKeys, get_keys, is_valid_id, is_valid_tenant, new_id


class ApiKeyError(ValueError):
    pass


@dataclass(frozen=True)
class ApiKeyRecord:
    key_id: str
    tenant: str
    scopes: frozenset[str]
    created_at: float
    revoked_at: float | None
    label: str


def secret_digest(secret: str) -> str:
    """What is stored of a secret: its SHA-256 (hex); the secret itself is never stored."""
    return hashlib.sha256(secret.encode()).hexdigest()


def is_live_match(stored_sha256: str | None, revoked_at: str | None, digest: str) -> bool:
    """A stored key (its ``sha256`` and ``revoked_at`` fields) accepts a secret of this digest:
    not revoked, and the hashes equal (constant-time compare). The one rule for both the
    full verification and the API's cached re-check."""
    if stored_sha256 is None or revoked_at:
        return False
    return hmac.compare_digest(stored_sha256, digest)


def parse_token(token: str) -> tuple[str, str] | None:
    """``cap_key_<hex>_<secret>`` -> (key_id, secret), or None if malformed."""
    if not token.startswith("cap_"):
        return None
    rest = token[4:]
    key_id, sep, secret = rest.rpartition("_")
    if not sep or not is_valid_id(key_id, "apikey") or len(secret) < 32:
        return None
    return key_id, secret


class ApiKeyStore:
    def __init__(self, client: redis.Redis, keys: RedisKeys | None = None) -> None:
        self.r = client
        self.k = keys or get_keys()

    def create(
        self, tenant: str, scopes: set[str] | frozenset[str], label: str = ""
    ) -> tuple[str, ApiKeyRecord]:
        """Returns (plaintext key, record); the plaintext is never stored."""
        if not is_valid_tenant(tenant):
            raise ApiKeyError("tenant must match [a-z0-9][a-z0-9_-]{0,62}")
        unknown = set(scopes) - ALL_SCOPES
        if unknown or not scopes:
            raise ApiKeyError(f"scopes must be a non-empty subset of {sorted(ALL_SCOPES)}")
        key_id = new_id("apikey")
        secret = secrets.token_urlsafe(32).replace("_", "-")
        now = time.time()
        rec = ApiKeyRecord(key_id, tenant, frozenset(scopes), now, None, label)
        pipe = self.r.pipeline()
        pipe.hset(
            self.k.api_key(key_id),
            mapping={
                "tenant": tenant,
                "scopes": ",".join(sorted(scopes)),
                "sha256": secret_digest(secret),
                "created_at": repr(now),
                "label": label,
            },
        )
        pipe.zadd(self.k.api_key_index(), {key_id: now})
        pipe.execute()
        return f"cap_{key_id}_{secret}", rec

    def get(self, key_id: str) -> ApiKeyRecord | None:
        if not is_valid_id(key_id, "apikey"):
            return None
        h: dict[str, str] = self.r.hgetall(self.k.api_key(key_id))  # type: ignore[assignment]
        if not h:
            return None
        return self._record(key_id, h)

    @staticmethod
    def _record(key_id: str, h: dict[str, str]) -> ApiKeyRecord:
        return ApiKeyRecord(
            key_id=key_id,
            tenant=h["tenant"],
            scopes=frozenset(s for s in h.get("scopes", "").split(",") if s),
            created_at=float(h.get("created_at", 0)),
            revoked_at=float(h["revoked_at"]) if h.get("revoked_at") else None,
            label=h.get("label", ""),
        )

    @classmethod
    def verify_fields(cls, key_id: str, digest: str, h: dict[str, str]) -> ApiKeyRecord | None:
        """The record of a stored key (its Redis hash ``h``, fetched by the caller) if it
        accepts a secret of this digest (:func:`is_live_match`), else None. Takes the digest,
        not the secret, so a caller that already hashed the secret does not hash it again."""
        if not is_live_match(h.get("sha256"), h.get("revoked_at"), digest):  # {} -> no sha256
            return None
        return cls._record(key_id, h)

    def verify(self, token: str) -> ApiKeyRecord | None:
        parsed = parse_token(token)
        if parsed is None:
            return None
        key_id, secret = parsed
        h: dict[str, str] = self.r.hgetall(self.k.api_key(key_id))  # type: ignore[assignment]
        return self.verify_fields(key_id, secret_digest(secret), h)

    def revoke(self, key_id: str) -> bool:
        if not is_valid_id(key_id, "apikey") or not self.r.exists(self.k.api_key(key_id)):
            return False
        self.r.hset(self.k.api_key(key_id), "revoked_at", repr(time.time()))
        return True

    def list(self, tenant: str | None = None) -> list[ApiKeyRecord]:
        out = []
        ids: list[str] = self.r.zrange(self.k.api_key_index(), 0, -1)  # type: ignore[assignment]
        for key_id in ids:
            rec = self.get(key_id)
            if rec and (tenant is None or rec.tenant == tenant):
                out.append(rec)
        return out
