"""``capstan export``: fetch a plan's solution from the planning API in an export format.

    capstan export PLAN_ID --format mrk|vtp|stl|csv|rtstruct|json [--solution N] \
        [--out FILE] --api URL --key KEY

The API renders the file (``GET /v1/plans/{id}/solutions/best`` or ``/solutions/{N}`` with
``?format=``); this command only names and writes it, atomically. Without ``--out`` the file
is ``PLAN_ID-solution-N`` plus the format's ending, in the current directory; the path is the
only line on stdout. ``--api`` and ``--key`` default to ``CAPSTAN_API_URL`` and
``CAPSTAN_API_KEY``.

Exit status: 0 written, 2 invalid input, 1 the API refused (its problem's detail on stderr)
or could not be reached.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated

import typer

from services.cli.errors import fail as _fail
from services.cli.files import write_atomic
from services.stores.keys import is_valid_id

EXIT_API = 1
FORMATS = ("json", "mrk", "vtp", "stl", "csv", "rtstruct")
_FILENAME = re.compile(r'filename="([A-Za-z0-9_.-]+)"')


def export_command(
    plan_id: Annotated[str, typer.Argument(help="plan ID (plan_...)")],
    fmt: Annotated[
        str, typer.Option("--format", help="mrk, vtp, stl, csv, rtstruct or json")
    ] = "mrk",
    solution: Annotated[
        int | None, typer.Option("--solution", help="solution index (default: the best)")
    ] = None,
    out: Annotated[Path | None, typer.Option("--out", help="file to write")] = None,
    api: Annotated[
        str, typer.Option("--api", envvar="CAPSTAN_API_URL", help="planning API base URL")
    ] = "http://127.0.0.1:8000",
    key: Annotated[
        str | None, typer.Option("--key", envvar="CAPSTAN_API_KEY", help="API key (plans:read)")
    ] = None,
) -> None:
    """Write a plan's best (or --solution N) solution in --format to a file."""
    import httpx

    if fmt not in FORMATS:
        _fail(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if solution is not None and solution < 0:
        _fail(f"--solution must be >= 0, got {solution}")
    if not is_valid_id(plan_id, "plan"):
        _fail(f"{plan_id!r} is not a plan ID (plan_...)")
    if not key:
        _fail("no API key: pass --key or set CAPSTAN_API_KEY")
    which = "best" if solution is None else str(solution)
    url = f"{api.rstrip('/')}/v1/plans/{plan_id}/solutions/{which}"
    try:
        r = httpx.get(
            url, params={"format": fmt}, headers={"Authorization": f"Bearer {key}"}, timeout=60
        )
    except httpx.HTTPError as exc:
        _fail(f"cannot reach {api}: {exc}", EXIT_API)
    if r.status_code != 200:
        detail = r.text[:500]
        if r.headers.get("content-type", "").startswith("application/problem+json"):
            body = r.json()
            detail = body.get("detail") or body.get("title") or detail
        _fail(f"{r.status_code} from the API: {detail}", EXIT_API)
    if out is None:
        match = _FILENAME.search(r.headers.get("content-disposition", ""))
        # The JSON answer names no file: it is the Solution itself, which knows its index.
        out = Path(match.group(1) if match else f"{plan_id}-solution-{r.json()['index']}.json")
    try:
        write_atomic(out, r.content)
    except OSError as exc:
        _fail(f"--out {out}: cannot write: {exc.strerror or exc}")
    typer.echo(str(out))


__all__ = ["export_command"]
