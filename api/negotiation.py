"""``Accept`` header negotiation (RFC 9110, section 12.5.1) for routes offering several
representations of one resource."""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["choose_media_type"]


def _ranges(accept: str) -> list[tuple[str, float]]:
    """(media range, q) of each element of the header; malformed q counts as 0."""
    out = []
    for element in accept.split(","):
        parts = [p.strip() for p in element.split(";")]
        media_range = parts[0].lower()
        if not media_range:
            continue
        q = 1.0
        for param in parts[1:]:
            name, _, value = param.partition("=")
            if name.strip().lower() == "q":
                try:
                    q = float(value)
                except ValueError:
                    q = 0.0
                if not 0.0 <= q <= 1.0:
                    q = 0.0
        out.append((media_range, q))
    return out


def _quality(media_type: str, ranges: list[tuple[str, float]]) -> float:
    """q of the most specific range matching ``media_type`` (0 when none does)."""
    main = media_type.split("/", 1)[0]
    best: tuple[int, float] = (-1, 0.0)
    for media_range, q in ranges:
        if media_range == media_type:
            specificity = 2
        elif media_range == f"{main}/*":
            specificity = 1
        elif media_range == "*/*":
            specificity = 0
        else:
            continue
        if specificity > best[0]:
            best = (specificity, q)
    return best[1]


def choose_media_type(accept: str | None, offered: Sequence[str]) -> str | None:
    """The offered type the client prefers most (the first offered on a tie), the first one
    when the header is absent or empty, None when it accepts none of them."""
    if accept is None or not accept.strip():
        return offered[0] if offered else None
    ranges = _ranges(accept)
    scored = [(_quality(t, ranges), -i, t) for i, t in enumerate(offered)]
    q, _, best = max(scored, default=(0.0, 0, ""))
    return best if q > 0.0 else None


def accepts(accept: str | None, media_type: str) -> bool:
    """True when the header names ``media_type`` itself (not through a wildcard)."""
    return accept is not None and any(r == media_type for r, q in _ranges(accept) if q > 0)
