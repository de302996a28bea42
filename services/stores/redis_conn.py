"""Redis client factories (sync for workers/CLI/stores, asyncio for the API's hot paths).

One pool per process and URL; text clients decode to ``str``, the binary client is only for
mesh bytes.

``REDIS_URL`` names either one server (``redis://``, ``rediss://``, ``unix://``) or a Sentinel
set (``redis+sentinel://[:password@]host1:26379,host2:26379/<master name>[/<db>]``, see
docs/operations.md). Every client of the service, the Celery broker's included, is made here
from that one URL, so a deployment that fails over is configured by that variable alone.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any
from urllib.parse import quote

import redis
import redis.asyncio as aredis
import redis.asyncio.sentinel as asentinel
import redis.sentinel as sentinel
from redis.commands.core import Script

from services.redis_url import (
    SentinelTarget,
    sentinel_target,
)
from services.settings import Settings, get_settings

log = logging.getLogger("capstan.stores.redis")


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


def _sentinel_kwargs(target: SentinelTarget, timeout_s: float) -> dict[str, Any]:
    kw: dict[str, Any] = {"socket_timeout": timeout_s, "socket_connect_timeout": timeout_s}
    if target.sentinel_password:
        kw["password"] = target.sentinel_password
    return kw


def _server_kwargs(target: SentinelTarget) -> dict[str, Any]:
    kw: dict[str, Any] = {"db": target.db}
    if target.username:
        kw["username"] = target.username
    if target.password:
        kw["password"] = target.password
    return kw


def sync_client(url: str, **kwargs: Any) -> redis.Redis:
    """A sync client of ``url`` (a server or a Sentinel set's current primary) with its own
    pool; ``kwargs`` are redis-py's connection options (``decode_responses``, timeouts, retry).

    Through Sentinel, a connection asks the sentinels for the primary when it (re)connects and
    drops itself when the server it talks to has become a replica, so a command that fails
    during a failover succeeds on retry against the new primary."""
    target = sentinel_target(url)
    if target is None:
        return redis.Redis.from_url(url, **kwargs)
    timeout_s = float(kwargs.get("socket_timeout") or 5.0)
    manager = sentinel.Sentinel(
        list(target.sentinels), sentinel_kwargs=_sentinel_kwargs(target, timeout_s)
    )
    return manager.master_for(target.master_name, **_server_kwargs(target), **kwargs)


@lru_cache(maxsize=8)
def _sync_client(url: str, decode: bool, timeout_s: float, max_conn: int) -> redis.Redis:
    return sync_client(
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
    return _sync_client(redis_url(s), not binary, s.redis_socket_timeout_s, s.redis_max_connections)


class _BlockingSentinelPool(asentinel.SentinelConnectionPool, aredis.BlockingConnectionPool):
    """Sentinel's primary-following pool with the blocking pool's wait for a free connection
    (``make_async_redis``)."""


def _async_sentinel_pool(
    target: SentinelTarget,
    timeout_s: float,
    pool_class: type[asentinel.SentinelConnectionPool],
    **kwargs: Any,
) -> asentinel.SentinelConnectionPool:
    manager = asentinel.Sentinel(
        list(target.sentinels), sentinel_kwargs=_sentinel_kwargs(target, timeout_s)
    )
    return pool_class(
        target.master_name, manager, is_master=True, **_server_kwargs(target), **kwargs
    )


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
    url = redis_url(s)
    options: dict[str, Any] = {
        "decode_responses": not binary,
        "socket_timeout": s.redis_socket_timeout_s,
        "socket_connect_timeout": s.redis_socket_timeout_s,
        "health_check_interval": 30,
        "max_connections": s.api_redis_max_connections,
        "timeout": max(POOL_WAIT_S, s.redis_socket_timeout_s),
    }
    target = sentinel_target(url)
    pool: aredis.ConnectionPool
    if target is None:
        pool = aredis.BlockingConnectionPool.from_url(url, **options)
    else:
        pool = _async_sentinel_pool(
            target, s.redis_socket_timeout_s, _BlockingSentinelPool, **options
        )
    return aredis.Redis.from_pool(pool)


STREAM_READER_CLIENT_NAME = "capstan-event-reader"
"""CLIENT LIST name of an API's event reader connection, so an operator can tell it apart."""


def make_async_stream_reader(settings: Settings | None = None) -> aredis.Redis:
    """An asyncio client with one connection of its own, for a reader that blocks in XREAD:
    kept out of the shared pool, so the block never takes a connection from requests, and
    closed (connection and all) when the reader stops."""
    s = settings or get_settings()
    url = redis_url(s)
    options: dict[str, Any] = {
        "decode_responses": True,
        "socket_timeout": s.redis_socket_timeout_s,
        "socket_connect_timeout": s.redis_socket_timeout_s,
        "client_name": STREAM_READER_CLIENT_NAME,
    }
    target = sentinel_target(url)
    if target is None:
        return aredis.Redis.from_url(url, single_connection_client=True, **options)
    pool = _async_sentinel_pool(
        target, s.redis_socket_timeout_s, asentinel.SentinelConnectionPool, **options
    )
    client = aredis.Redis(connection_pool=pool, single_connection_client=True)
    client.auto_close_connection_pool = True  # the pool is this client's alone
    return client


def celery_broker(url: str) -> tuple[str, dict[str, Any]]:
    """The Celery broker URL and the transport options ``url`` implies.

    A Sentinel set becomes kombu's ``sentinel://h1:p1;sentinel://h2:p2/<db>`` with the master's
    name (and the data servers' password) in the transport options: kombu's Sentinel channel
    then follows the primary the same way the stores' clients do."""
    target = sentinel_target(url)
    if target is None:
        return url, {}
    cred = ""
    if target.password:
        cred = f"{quote(target.username or '')}:{quote(target.password)}@"
    # kombu reads the credentials and the database from the first address of the list;
    # every address carries them so the order of the sentinels does not matter
    broker = ";".join(
        f"sentinel://{cred}{host}:{port}/{target.db}" for host, port in target.sentinels
    )
    options: dict[str, Any] = {"master_name": target.master_name}
    if target.sentinel_password:
        options["sentinel_kwargs"] = {"password": target.sentinel_password}
    return broker, options


@dataclass(frozen=True)
class ReplicaWait:
    """Redis WAIT after the writes that must outlive a failover (a job's acceptance, a
    parameter set's creation). Replication is asynchronous: without it, a write the primary
    acknowledged just before it died may never have reached the replica that replaces it."""

    replicas: int
    timeout_ms: int

    @staticmethod
    def from_settings(s: Settings) -> ReplicaWait | None:
        if s.redis_wait_replicas <= 0:
            return None
        return ReplicaWait(s.redis_wait_replicas, s.redis_wait_timeout_ms)


def run_script(
    client: redis.Redis,
    script: Script,
    keys: Sequence[str],
    args: Sequence[Any],
    wait: ReplicaWait | None,
    what: str,
) -> Any:
    """``script(keys, args)``, followed by ``WAIT`` on the same connection when ``wait`` is set.

    WAIT only counts the writes of the connection it runs on, so both go in one pipeline.
    When fewer replicas confirm in time the script's result is still returned (the write is
    on the primary and cannot be taken back) and a warning names what was not confirmed."""
    if wait is None:
        return script(keys=list(keys), args=list(args))
    with client.pipeline(transaction=False) as pipe:
        script(keys=list(keys), args=list(args), client=pipe)
        pipe.wait(wait.replicas, wait.timeout_ms)
        result, acked = pipe.execute()
    if int(acked) < wait.replicas:
        log.warning(
            "%s: %d of %d replica(s) confirmed within %d ms; a failover now could lose it",
            what,
            int(acked),
            wait.replicas,
            wait.timeout_ms,
        )
    return result
