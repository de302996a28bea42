"""``capstan submit|watch|get``: the planning API from a shell, over HTTP.

These commands are a client of a running service (``capstan serve``, docker-compose or a
remote deployment), not of the numerical core: they need only the API's URL and a key
(``--api-url`` / ``CAPSTAN_API_URL``, ``--api-key`` / ``CAPSTAN_API_KEY``, read through
:class:`services.settings.ClientSettings`).

Output goes to stdout, diagnostics to stderr, and the exit status says what happened, so the
commands compose in scripts (``ID=$(capstan submit p.json) && capstan watch "$ID"``):

* 0: success (``watch``: the plan ended ``succeeded``);
* 1: the job did not succeed (``watch``: ``no_solution``, ``failed`` or ``cancelled``);
* 2: usage error: bad option, unreadable problem file, or a request the API refused (4xx);
* 3: server or network error: API unreachable, 5xx, or a stream that could not be resumed.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any, NoReturn, TypeVar

import httpx
import typer

from services.settings import get_client_settings
from services.stores.keys import is_valid_id

T = TypeVar("T")

EXIT_OK = 0
EXIT_JOB_FAILED = 1
EXIT_USAGE = 2
EXIT_SERVER = 3

TERMINAL = frozenset({"succeeded", "no_solution", "failed", "cancelled"})
STREAM_RESUMES = 5
"""Reconnections ``watch`` makes (with Last-Event-ID) before it gives up with exit 3."""


class Output(StrEnum):
    text = "text"
    json = "json"


ApiUrl = Annotated[
    str | None,
    typer.Option(
        "--api-url",
        help="Planning API base URL [env CAPSTAN_API_URL; default http://127.0.0.1:8000].",
        show_default=False,
    ),
]
ApiKey = Annotated[
    str | None,
    typer.Option("--api-key", help="Bearer API key [env CAPSTAN_API_KEY].", show_default=False),
]
OutputOpt = Annotated[
    Output, typer.Option("--output", "-o", help="text (for people) or json (for programs).")
]


class ClientError(Exception):
    """Ends the command with ``exit_code`` and one line on stderr."""

    def __init__(self, message: str, exit_code: int) -> None:
        super().__init__(message)
        self.exit_code = exit_code


def _fail(message: str, code: int) -> NoReturn:
    typer.echo(f"Error: {' '.join(message.split())}", err=True)
    raise typer.Exit(code)


@dataclass(frozen=True)
class Api:
    """The planning API as these commands see it: a base URL and a bearer key."""

    url: str
    key: str | None
    timeout_s: float

    @staticmethod
    def from_options(api_url: str | None, api_key: str | None) -> Api:
        s = get_client_settings()
        url = (api_url or s.api_url).rstrip("/")
        if not url.startswith(("http://", "https://")):
            _fail(f"--api-url must be an http:// or https:// URL, not {url!r}", EXIT_USAGE)
        key = api_key or (s.api_key.get_secret_value() if s.api_key else None)
        return Api(url, key, s.request_timeout_s)

    def client(self, read_timeout_s: float | None = None) -> httpx.Client:
        headers = {"Accept": "application/json"}
        if self.key:
            headers["Authorization"] = f"Bearer {self.key}"
        timeout = httpx.Timeout(self.timeout_s, read=read_timeout_s or self.timeout_s)
        return httpx.Client(base_url=self.url, headers=headers, timeout=timeout)


def _refusal(r: httpx.Response) -> ClientError:
    """A 4xx is the caller's to fix (exit 2), a 5xx the server's (exit 3); the problem's
    ``detail`` (RFC 9457) is the most useful single line either way."""
    try:
        body = r.json()
        detail = body.get("detail") or body.get("title") or r.reason_phrase
    except (ValueError, AttributeError):
        detail = r.reason_phrase
    hint = " (give --api-key or set CAPSTAN_API_KEY)" if r.status_code == 401 else ""
    code = EXIT_USAGE if r.status_code < 500 else EXIT_SERVER
    return ClientError(f"HTTP {r.status_code}: {detail}{hint}", code)


def _call(api: Api, method: str, path: str, **kwargs: Any) -> Any:
    with api.client() as c:
        try:
            r = c.request(method, path, **kwargs)
        except httpx.HTTPError as exc:
            raise ClientError(
                f"cannot reach {api.url} ({type(exc).__name__})", EXIT_SERVER
            ) from None
    if r.is_error:
        raise _refusal(r)
    try:
        return r.json()
    except ValueError:
        raise ClientError(
            f"{api.url}{path} did not answer JSON; is --api-url the planning API?", EXIT_SERVER
        ) from None


def _print_json(value: Any) -> None:
    sys.stdout.write(json.dumps(value, indent=2) + "\n")


def _run(func: Callable[..., T], *args: Any) -> T:
    try:
        return func(*args)
    except ClientError as exc:
        _fail(str(exc), exc.exit_code)


def _plan_id(value: str) -> str:
    """Checked before it becomes part of a URL path."""
    if not is_valid_id(value, "plan"):
        _fail(f"{value!r} is not a plan ID (pln_ followed by hex digits)", EXIT_USAGE)
    return value


# ------------------------------------------------------------------------------- submit


def _submit(
    api: Api, problem: Path, time_limit_s: float | None, idempotency_key: str | None
) -> dict[str, Any]:
    try:
        body = json.loads(problem.read_text())
    except OSError as exc:
        raise ClientError(f"cannot read {problem}: {exc.strerror}", EXIT_USAGE) from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise ClientError(f"{problem} is not JSON: {exc}", EXIT_USAGE) from None
    if not isinstance(body, dict):
        raise ClientError(f"{problem} must hold one JSON object (a planning problem)", EXIT_USAGE)
    if time_limit_s is not None:
        body["time_limit_s"] = time_limit_s
    headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
    plan: dict[str, Any] = _call(api, "POST", "/v1/plans", json=body, headers=headers)
    return plan


def submit_command(
    problem: Annotated[
        Path, typer.Argument(help="Planning problem JSON: the body of POST /v1/plans.")
    ],
    time_limit: Annotated[
        float | None, typer.Option("--time-limit", help="Seconds (overrides the file's).")
    ] = None,
    idempotency_key: Annotated[
        str | None,
        typer.Option("--idempotency-key", help="Retrying with the same key never submits twice."),
    ] = None,
    api_url: ApiUrl = None,
    api_key: ApiKey = None,
    output: OutputOpt = Output.text,
) -> None:
    """Submit a planning problem; prints the new plan's ID (text) or the plan (json).

    \b
    Examples:
      capstan submit problem.json --time-limit 5
      ID=$(capstan submit problem.json) && capstan watch "$ID"
      capstan submit problem.json --idempotency-key order-42 -o json
    """
    api = Api.from_options(api_url, api_key)
    plan = _run(_submit, api, problem, time_limit, idempotency_key)
    if output is Output.json:
        _print_json(plan)
    else:
        typer.echo(f"submitted {plan['id']} (status {plan['status']})", err=True)
        sys.stdout.write(plan["id"] + "\n")


# -------------------------------------------------------------------------------- watch


@dataclass(frozen=True)
class Event:
    """One Server-Sent Event of GET /v1/plans/{id}/events."""

    id: str
    event: str
    data: dict[str, Any]


def _sse_events(lines: Iterator[str]) -> Iterator[Event]:
    """WHATWG event-stream framing: fields up to a blank line; ``:`` lines are heartbeats;
    ``retry`` lines carry no event."""
    fields: dict[str, list[str]] = {}
    for line in lines:
        if not line:
            if "data" in fields:
                try:
                    data = json.loads("\n".join(fields["data"]))
                except ValueError:
                    raise ClientError(
                        "the event stream sent an event that is not JSON", EXIT_SERVER
                    ) from None
                yield Event(
                    "".join(fields.get("id", [""])),
                    "".join(fields.get("event", ["message"])),
                    data if isinstance(data, dict) else {"value": data},
                )
            fields = {}
            continue
        if line.startswith(":"):
            continue
        name, _, value = line.partition(":")
        fields.setdefault(name, []).append(value.removeprefix(" "))


def _follow(api: Api, plan_id: str, last_event_id: str | None) -> Iterator[Event]:
    """The plan's events up to the final status, resuming after a dropped connection from
    the last event seen (the server's stream has no gaps and no duplicates across that)."""
    resumes = 0
    with api.client(read_timeout_s=60.0) as c:
        while True:
            headers = {"Accept": "text/event-stream"}
            if last_event_id:
                headers["Last-Event-ID"] = last_event_id
            try:
                with c.stream("GET", f"/v1/plans/{plan_id}/events", headers=headers) as r:
                    if r.is_error:
                        r.read()
                        raise _refusal(r)
                    if not r.headers.get("content-type", "").startswith("text/event-stream"):
                        raise ClientError(
                            f"{api.url} did not answer an event stream; is --api-url the "
                            "planning API?",
                            EXIT_SERVER,
                        )
                    for ev in _sse_events(r.iter_lines()):
                        last_event_id = ev.id or last_event_id
                        yield ev
                        if ev.event == "status" and ev.data.get("final"):
                            return
            except httpx.HTTPError as exc:
                resumes += 1
                if resumes > STREAM_RESUMES:
                    raise ClientError(
                        f"event stream of {plan_id} lost {resumes} times ({type(exc).__name__})",
                        EXIT_SERVER,
                    ) from None
                time.sleep(1.0)
                continue
            # The server ended the stream without a final event (e.g. its Redis went away).
            resumes += 1
            if resumes > STREAM_RESUMES:
                raise ClientError(f"event stream of {plan_id} ended early", EXIT_SERVER)
            time.sleep(1.0)


def _num(v: Any, unit: str) -> str:
    return "-" if v is None else f"{v:.4g} {unit}"


def event_line(ev: Event) -> str:
    """One human line per event."""
    d = ev.data
    if ev.event == "status":
        cancel = " (cancel requested)" if d.get("cancel_requested") else ""
        final = " [final]" if d.get("final") else ""
        return f"status {d.get('status')}{cancel}: {d.get('message', '')}{final}"
    if ev.event == "progress":
        return (
            f"progress {d.get('elapsed_s', 0):.1f} s: {d.get('iterations')} iterations, "
            f"{d.get('solution_count')} solutions, best force "
            f"{_num(d.get('best_max_normal_force_mN_per_mm'), 'mN/mm')}, best length "
            f"{_num(d.get('best_length_mm'), 'mm')}"
        )
    if ev.event == "solution":
        cost = d.get("cost") or {}
        return (
            f"solution {d.get('index')} at {d.get('found_at_s', 0):.2f} s: force "
            f"{_num(cost.get('max_normal_force_mN_per_mm'), 'mN/mm')}, length "
            f"{_num(cost.get('length_mm'), 'mm')}, clearance "
            f"{_num(cost.get('min_clearance_mm'), 'mm')}"
        )
    return f"{ev.event} {json.dumps(d)}"


def _watch(api: Api, plan_id: str, last_event_id: str | None, output: Output) -> str:
    final = ""
    for ev in _follow(api, plan_id, last_event_id):
        if output is Output.json:
            line = json.dumps({"id": ev.id, "event": ev.event, "data": ev.data})
        else:
            line = event_line(ev)
        sys.stdout.write(line + "\n")
        sys.stdout.flush()
        if ev.event == "status" and ev.data.get("final"):
            final = str(ev.data.get("status"))
    return final


def watch_command(
    plan_id: Annotated[str, typer.Argument(help="Plan ID (pln_...).")],
    last_event_id: Annotated[
        str | None,
        typer.Option("--last-event-id", help="Resume after this event ID (from an earlier run)."),
    ] = None,
    api_url: ApiUrl = None,
    api_key: ApiKey = None,
    output: OutputOpt = Output.text,
) -> None:
    """Follow a plan's events until it ends: one line per event (status, progress,
    solution). Exits 0 if the plan succeeded, 1 if it ended otherwise.

    \b
    Examples:
      capstan watch pln_f1169f74d30250d6c9b3d596
      capstan watch "$ID" -o json | jq -c 'select(.event == "solution") | .data.cost'
    """
    api = Api.from_options(api_url, api_key)
    plan_id = _plan_id(plan_id)
    final = _run(_watch, api, plan_id, last_event_id, output)
    typer.echo(f"{plan_id} ended {final}", err=True)
    raise typer.Exit(EXIT_OK if final == "succeeded" else EXIT_JOB_FAILED)


# ---------------------------------------------------------------------------------- get


def _plan_text(plan: dict[str, Any]) -> str:
    best = plan.get("best") or {}
    lines = [
        f"id: {plan['id']}",
        f"status: {plan['status']}" + (" (cancel requested)" if plan["cancel_requested"] else ""),
        f"message: {plan['message']}",
        f"objective: {plan['objective']}",
        f"created: {plan['created_at_rfc3339']}",
        f"finished: {plan.get('finished_at_rfc3339') or '-'}",
        f"solutions: {plan['solution_count']}",
        f"best force: {_num(best.get('max_normal_force_mN_per_mm'), 'mN/mm')}",
        f"best length: {_num(best.get('length_mm'), 'mm')}",
    ]
    if plan.get("error"):
        lines.append(f"error: {plan['error']['detail']}")
    return "\n".join(lines)


def _solution_text(sol: dict[str, Any]) -> str:
    cost = sol["cost"]
    return "\n".join(
        [
            f"solution: {sol['index']} (found at {sol['found_at_s']:.2f} s)",
            f"max normal force: {_num(cost.get('max_normal_force_mN_per_mm'), 'mN/mm')}",
            f"length: {_num(cost.get('length_mm'), 'mm')}",
            f"min clearance: {_num(cost.get('min_clearance_mm'), 'mm')}",
            f"segments: {len(sol['segments'])}",
            f"entry point: {', '.join(f'{v:.3f}' for v in sol['entry_point_mm'])} mm",
        ]
    )


def get_command(
    plan_id: Annotated[str, typer.Argument(help="Plan ID (pln_...).")],
    best: Annotated[
        bool, typer.Option("--best", help="The best solution so far instead of the plan.")
    ] = False,
    api_url: ApiUrl = None,
    api_key: ApiKey = None,
    output: OutputOpt = Output.json,
) -> None:
    """Print a plan (status, timestamps, best costs) or, with --best, its best solution.

    \b
    Examples:
      capstan get pln_f1169f74d30250d6c9b3d596
      capstan get "$ID" --best > best.json
      capstan get "$ID" -o text
    """
    api = Api.from_options(api_url, api_key)
    path = f"/v1/plans/{_plan_id(plan_id)}" + ("/solutions/best" if best else "")
    value = _run(_call, api, "GET", path)
    if output is Output.json:
        _print_json(value)
    else:
        typer.echo(_solution_text(value) if best else _plan_text(value))


EXIT_STATUS_HELP = (
    "Exit status: 0 success (watch: the plan succeeded), 1 the job did not succeed, "
    "2 usage error or a request the API refused (4xx), 3 server or network error."
)


def register(app: typer.Typer) -> None:
    """Called from services/cli/main.py (one line)."""
    app.command(name="submit", epilog=EXIT_STATUS_HELP)(submit_command)
    app.command(name="watch", epilog=EXIT_STATUS_HELP)(watch_command)
    app.command(name="get", epilog=EXIT_STATUS_HELP)(get_command)
