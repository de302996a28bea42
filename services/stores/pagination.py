"""Cursor pagination over a per-tenant index (sorted set, all scores 0, ordered by member).

Members are ``<created µs, zero-padded>:<id>``, so lexical order is creation order and a
cursor (the last member seen, base64url-encoded, opaque to clients) is exact: no gaps or
repeats when items are added or deleted between pages.
"""

from __future__ import annotations

import base64
import binascii
import re

import redis

_MEMBER_RE = re.compile(r"^\d{16}:[a-z]{2,4}_[0-9a-f]{16,40}$")


class InvalidCursorError(ValueError):
    pass


def index_member(created_at_s: float, resource_id: str) -> str:
    return f"{int(created_at_s * 1e6):016d}:{resource_id}"


def member_id(member: str) -> str:
    return member.split(":", 1)[1]


def encode_cursor(member: str) -> str:
    return base64.urlsafe_b64encode(member.encode()).decode().rstrip("=")


def decode_cursor(cursor: str) -> str:
    try:
        pad = "=" * (-len(cursor) % 4)
        member = base64.urlsafe_b64decode(cursor + pad).decode()
    except (binascii.Error, UnicodeDecodeError, ValueError):
        raise InvalidCursorError("cursor is not one this API returned") from None
    if not _MEMBER_RE.match(member):
        raise InvalidCursorError("cursor is not one this API returned")
    return member


def page_ids(
    client: redis.Redis, index_key: str, *, after: str | None, limit: int, newest_first: bool = True
) -> tuple[list[str], str | None]:
    """IDs of one page and the cursor of the next page (None on the last page)."""
    if newest_first:
        hi = f"({decode_cursor(after)}" if after else "+"
        members: list[str] = client.zrevrangebylex(index_key, hi, "-", start=0, num=limit + 1)  # type: ignore[assignment]
    else:
        lo = f"({decode_cursor(after)}" if after else "-"
        members = client.zrangebylex(index_key, lo, "+", start=0, num=limit + 1)  # type: ignore[assignment]
    more = len(members) > limit
    members = members[:limit]
    nxt = encode_cursor(members[-1]) if more and members else None
    return [member_id(m) for m in members], nxt
