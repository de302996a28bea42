"""Cursor pagination over a per-tenant index (sorted set, all scores 0, ordered by member).

Members are ``<created µs, zero-padded>:<id>``, so lexical order is creation order and a
cursor (the last member seen, base64url-encoded, opaque to clients) is exact: no gaps or
repeats when items are added or deleted between pages.

Also the parsing of the two other cursor kinds clients send back: list positions (a plan's
solutions) and stream entry IDs (SSE ``Last-Event-ID``, the audit trail). Both are checked
against the ranges Redis accepts, so a well-formed but out-of-range value is a client error
here instead of a Redis error mid-request.
"""

from __future__ import annotations

import base64
import binascii
import re

import redis

_MEMBER_RE = re.compile(r"^\d{16}:[a-z]{2,4}_[0-9a-f]{16,40}$")
_STREAM_ID_RE = re.compile(r"([0-9]{1,20})-([0-9]{1,20})")
_UINT64_MAX = 2**64 - 1
MAX_LIST_INDEX = 2**32 - 2
"""Highest position in a Redis list (a list holds at most 2^32 - 1 elements)."""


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


def parse_index_cursor(cursor: str) -> int:
    """A list-position cursor (decimal, as returned in ``next_cursor``) -> the position."""
    if not cursor.isascii() or not cursor.isdigit() or len(cursor) > 10:
        raise InvalidCursorError("cursor is not one this API returned")
    value = int(cursor)
    if value > MAX_LIST_INDEX:
        raise InvalidCursorError("cursor is not one this API returned")
    return value


def is_stream_entry_id(value: str) -> bool:
    """``<ms>-<seq>`` with both parts within Redis's unsigned 64-bit range."""
    m = _STREAM_ID_RE.fullmatch(value)
    return m is not None and int(m[1]) <= _UINT64_MAX and int(m[2]) <= _UINT64_MAX


def stream_range_after(entry_id: str) -> str | None:
    """The XRANGE start that excludes ``entry_id`` ("0-0": from the first entry), or None
    when no entry can follow it (the largest ID: Redis refuses an exclusive start there)."""
    if entry_id == "0-0":
        return "-"
    m = _STREAM_ID_RE.fullmatch(entry_id)
    if m is not None and int(m[1]) == int(m[2]) == _UINT64_MAX:
        return None
    return f"({entry_id}"


def page_ids(
    client: redis.Redis, index_key: str, *, after: str | None, limit: int, newest_first: bool = True
) -> tuple[list[str], str | None]:
    """IDs of one page and the cursor of the next page (None on the last page)."""
    members, nxt = page_members(
        client, index_key, after=after, limit=limit, newest_first=newest_first
    )
    return [member_id(m) for m in members], nxt


def page_members(
    client: redis.Redis, index_key: str, *, after: str | None, limit: int, newest_first: bool = True
) -> tuple[list[str], str | None]:
    """Index members of one page (``member_id`` gives the ID) and the next page's cursor."""
    if newest_first:
        hi = f"({decode_cursor(after)}" if after else "+"
        members: list[str] = client.zrevrangebylex(index_key, hi, "-", start=0, num=limit + 1)  # type: ignore[assignment]
    else:
        lo = f"({decode_cursor(after)}" if after else "-"
        members = client.zrangebylex(index_key, lo, "+", start=0, num=limit + 1)  # type: ignore[assignment]
    more = len(members) > limit
    members = members[:limit]
    nxt = encode_cursor(members[-1]) if more and members else None
    return members, nxt
