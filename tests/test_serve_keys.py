"""The keys an embedded stack hands out: an admin key whenever none is live, and a demo that
revokes its own key (real Redis; no stack started)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import redis

from services.cli.serve import BOOTSTRAP_KEY_FILE, Stack, _revoke_demo_key
from services.stores.api_keys import ApiKeyStore
from services.stores.embedded import EmbeddedRedis


@dataclass
class _Settings:
    data_dir: Path
    default_tenant: str = "default"


@dataclass
class _EmbeddedStack:
    """What ensure_bootstrap_key and the demo's revocation read of a running stack."""

    settings: _Settings
    redis_url: str
    embedded: Any = True


def _fresh_store(tmp_path: Path) -> tuple[EmbeddedRedis, ApiKeyStore, redis.Redis]:
    server = EmbeddedRedis(tmp_path / "redis")
    server.start()
    client = redis.Redis.from_url(server.url, decode_responses=True)
    return server, ApiKeyStore(client), client


def test_an_admin_key_is_made_whenever_none_is_live(tmp_path: Path) -> None:
    server, store, client = _fresh_store(tmp_path)
    try:
        stack = _EmbeddedStack(_Settings(tmp_path), server.url)
        # a demo (or any tenant) key exists, but no admin key: one is still made
        store.create("demo", {"plans:read", "plans:write"}, label="demo")
        path = Stack.ensure_bootstrap_key(stack)  # type: ignore[arg-type]
        assert path == tmp_path / BOOTSTRAP_KEY_FILE
        rec = store.verify(path.read_text().strip())
        assert rec is not None and "admin" in rec.scopes and rec.tenant == "default"
        assert oct(path.stat().st_mode & 0o777) == "0o600"
        # the file is kept: a second start points to it and makes no second key
        assert Stack.ensure_bootstrap_key(stack) == path  # type: ignore[arg-type]
        assert sum("admin" in r.scopes for r in store.list()) == 1
        # the file is gone but its key is live: nothing new, the caller says what to do
        path.unlink()
        assert Stack.ensure_bootstrap_key(stack) is None  # type: ignore[arg-type]
        # once that key is revoked, the next start makes a new one
        store.revoke(rec.key_id)
        again = Stack.ensure_bootstrap_key(stack)  # type: ignore[arg-type]
        assert again is not None and store.verify(again.read_text().strip()) is not None
    finally:
        client.close()
        server.stop()


def test_the_demo_revokes_its_own_key(tmp_path: Path) -> None:
    server, store, client = _fresh_store(tmp_path)
    try:
        token, rec = store.create("demo", {"plans:read", "plans:write"}, label="demo")
        other, _ = store.create("demo", {"plans:read"}, label="someone else's")
        _revoke_demo_key(_EmbeddedStack(_Settings(tmp_path), server.url), rec)  # type: ignore[arg-type]
        assert store.verify(token) is None
        assert store.verify(other) is not None  # only its own
        _revoke_demo_key(_EmbeddedStack(_Settings(tmp_path), "redis://127.0.0.1:1/0"), rec)  # type: ignore[arg-type]
    finally:
        client.close()
        server.stop()
