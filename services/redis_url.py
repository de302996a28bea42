"""The Sentinel form of ``REDIS_URL``, parsed in one place.

``redis+sentinel://[user:password@]host1:26379,host2:26379/<master name>[/<db>]`` names a
set of sentinels and the primary they watch. The settings check it when they load and the
Redis clients (:mod:`services.stores.redis_conn`) connect through it; both use this parser,
which depends on nothing but the standard library.
"""

from __future__ import annotations

from dataclasses import dataclass
from urllib.parse import parse_qs, unquote, urlsplit

__all__ = [
    "DEFAULT_SENTINEL_PORT",
    "SENTINEL_SCHEME",
    "InvalidRedisUrlError",
    "SentinelTarget",
    "sentinel_target",
]

SENTINEL_SCHEME = "redis+sentinel"
DEFAULT_SENTINEL_PORT = 26379


class InvalidRedisUrlError(ValueError):
    """``REDIS_URL`` uses the Sentinel scheme but does not say which sentinels or master."""


@dataclass(frozen=True)
class SentinelTarget:
    """Where a Sentinel-managed primary is found: the sentinels to ask, the master's name
    (as in their ``sentinel monitor`` line), the database, and the credentials of the data
    servers. The sentinels get ``sentinel_password`` (the ``?sentinel_password=`` query
    parameter), or none: they are often configured without ``requirepass``."""

    sentinels: tuple[tuple[str, int], ...]
    master_name: str
    db: int = 0
    username: str | None = None
    password: str | None = None
    sentinel_password: str | None = None


def sentinel_target(url: str) -> SentinelTarget | None:
    """The Sentinel set ``url`` names, or None for a URL of a single server."""
    parts = urlsplit(url)
    if parts.scheme != SENTINEL_SCHEME:
        return None
    hosts_part = parts.netloc.rpartition("@")[2]
    creds = parts.netloc.rpartition("@")[0] if "@" in parts.netloc else ""
    username, _, password = creds.partition(":")
    sentinels: list[tuple[str, int]] = []
    for item in hosts_part.split(","):
        host, _, port = item.strip().rpartition(":") if ":" in item else (item.strip(), "", "")
        if not host:
            raise InvalidRedisUrlError(f"REDIS_URL: empty sentinel address in {hosts_part!r}")
        try:
            sentinels.append((host, int(port) if port else DEFAULT_SENTINEL_PORT))
        except ValueError:
            raise InvalidRedisUrlError(f"REDIS_URL: bad sentinel port in {item!r}") from None
    path = [p for p in parts.path.split("/") if p]
    if not path or len(path) > 2:
        raise InvalidRedisUrlError(
            "REDIS_URL: a Sentinel URL ends in /<master name> or /<master name>/<db>"
        )
    try:
        db = int(path[1]) if len(path) == 2 else 0
    except ValueError:
        raise InvalidRedisUrlError(f"REDIS_URL: database {path[1]!r} is not a number") from None
    query = parse_qs(parts.query)
    return SentinelTarget(
        sentinels=tuple(sentinels),
        master_name=unquote(path[0]),
        db=db,
        username=unquote(username) or None,
        password=unquote(password) or None,
        sentinel_password=next(iter(query.get("sentinel_password", [])), None),
    )
