"""OpenAPI declarations of the response headers the services send, in one place.

Routes name the headers they set (``responses={**header_responses(201, "Location")}``) and the
app factory adds ``Retry-After`` to every 429 and 503, which the shared machinery always sends;
client generators read these to expose the new resource's URL, the ETag for ``If-Match`` and
the back-off delay.
"""

from __future__ import annotations

from typing import Any

RESPONSE_HEADERS: dict[str, dict[str, Any]] = {
    "Location": {
        "description": "Path of the created resource (for a job: the URL to poll).",
        "schema": {"type": "string", "format": "uri-reference"},
    },
    "ETag": {
        "description": "Strong entity tag of this representation (quoted); send it back in "
        "If-Match to change the resource only if nobody changed it since.",
        "schema": {"type": "string"},
    },
    "Retry-After": {
        "description": "Seconds to wait before retrying.",
        "schema": {"type": "integer", "minimum": 0},
    },
}


def header_responses(status: int, *names: str) -> dict[int | str, dict[str, Any]]:
    """``responses=`` entry declaring that ``status`` carries the named headers."""
    return {status: {"headers": {name: RESPONSE_HEADERS[name] for name in names}}}
