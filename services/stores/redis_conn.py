"""Redis client factories (sync for workers/CLI/stores, asyncio for the API's hot paths).

One pool per process and URL; text clients decode to ``str``, the binary client is only for
mesh bytes.
"""

from __future__ import annotations

from functools import lru_cache

import redis
import redis.asyncio as aredis

from services.settings import Settings, get_settings


class RedisNotConfiguredError(RuntimeError):
    """No REDIS_URL and no embedded server started in this process tree."""


STORAGE_FULL_MARK = "OOM command not allowed"
"""How Redis words its refusal of a write under ``maxmemory`` + ``noeviction``. redis-py raises
:class:`redis.exceptions.OutOfMemoryError` for a plain command, but a refused write inside a
Lua script comes back as a generic ``ResponseError`` that quotes the server's reply."""


def is_storage_full(exc: BaseException) -> bool:
    """Redis refused a write because it reached ``maxmemory`` (policy ``noeviction``).

    Reads and deletions still work in that state; only commands that may grow memory are
    refused, and a Lua script is refused at its first such command, so it has written nothing.
    """
    if isinstance(exc, redis.exceptions.OutOfMemoryError):
        return True
    return isinstance(exc, redis.exceptions.ResponseError) and STORAGE_FULL_MARK in str(exc)


def redis_url(settings: Settings | None = None) -> str:
    url = (settings or get_settings()).redis_url
    if not url:
        raise RedisNotConfiguredError(
            "REDIS_URL is not set; run `capstan serve` (embedded Redis) or export REDIS_URL"
        )
    return url


@lru_cache(maxsize=8)
def _sync_pool(url: str, decode: bool, timeout_s: float, max_conn: int) -> redis.ConnectionPool:
    return redis.ConnectionPool.from_url(
        url,
        decode_responses=decode,
        socket_timeout=timeout_s,
        socket_connect_timeout=timeout_s,
        health_check_interval=30,
        max_connections=max_conn,
    )


def get_redis(settings: Settings | None = None, *, binary: bool = False) -> redis.Redis:
    """Process-wide sync client; ``binary=True`` returns bytes (mesh files)."""
    s = settings or get_settings()
    pool = _sync_pool(redis_url(s), not binary, s.redis_socket_timeout_s, s.redis_max_connections)
    return redis.Redis(connection_pool=pool)


POOL_WAIT_S = 20.0
"""How long a command of the API's asyncio client waits for a pooled connection: a burst of
requests queues for the pool (each command holds a connection for one round trip) rather than
failing."""


def make_async_redis(settings: Settings | None = None, *, binary: bool = False) -> aredis.Redis:
    """New asyncio client with its own pool; owned (and closed) by the app lifespan.

    The pool is a blocking one of ``api_redis_max_connections``: under a burst a command waits
    for a free connection (at most ``POOL_WAIT_S``, then a ConnectionError, i.e. a 503) instead
    of opening one more, so the connections an API holds stay bounded however many requests and
    streams it serves. Blocking reads (the event reader's XREAD) must use
    ``block`` below ``redis_socket_timeout_s``.
    """
    s = settings or get_settings()
    pool = aredis.BlockingConnectionPool.from_url(
        redis_url(s),
        decode_responses=not binary,
        socket_timeout=s.redis_socket_timeout_s,
        socket_connect_timeout=s.redis_socket_timeout_s,
        health_check_interval=30,
        max_connections=s.api_redis_max_connections,
        timeout=max(POOL_WAIT_S, s.redis_socket_timeout_s),
    )
    return aredis.Redis.from_pool(pool)


STREAM_READER_CLIENT_NAME = "capstan-event-reader"
"""CLIENT LIST name of an API's event reader connection, so an operator can tell it apart."""


def make_async_stream_reader(settings: Settings | None = None) -> aredis.Redis:
    """An asyncio client with one connection of its own, for a reader that blocks in XREAD:
    kept out of the shared pool, so the block never takes a connection from requests, and
    closed (connection and all) when the reader stops."""
    s = settings or get_settings()
    return aredis.Redis.from_url(
        redis_url(s),
        decode_responses=True,
        socket_timeout=s.redis_socket_timeout_s,
        socket_connect_timeout=s.redis_socket_timeout_s,
        single_connection_client=True,
        client_name=STREAM_READER_CLIENT_NAME,
    )
