"""Helpers for the hardening tests: a private stack, keyspace snapshots, problem checks.

Each hardening module runs on its OWN Redis server (``EmbeddedRedis``: a redis-server
subprocess on a free port, AOF in a tmp dir) so it can count keys, restart or kill Redis, and
configure small limits without disturbing the session's shared service.
"""

from __future__ import annotations

import fnmatch
import itertools
import json
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import httpx
import redis

from api.problems import PROBLEM_BASE
from services.stores.api_keys import ApiKeyStore
from services.stores.keys import RedisKeys

PROBLEM_JSON = "application/problem+json"
ALL_SCOPES = "plans:read,plans:write,anatomies:write,models:read,models:write"


def make_key(url: str, tenant: str, scopes: str = ALL_SCOPES, prefix: str = "capstan") -> str:
    """A real API key stored (hashed) in the Redis at ``url`` (a server or a Sentinel set)."""
    from services.stores.redis_conn import sync_client

    client = sync_client(url, decode_responses=True)
    try:
        token, _ = ApiKeyStore(client, RedisKeys(prefix)).create(tenant, set(scopes.split(",")))
    finally:
        client.close()
    return token


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def assert_problem(
    r: httpx.Response, status: int | None = None, kind: str | None = None
) -> dict[str, Any]:
    """An RFC 9457 problem: JSON body with type/title/status matching the HTTP status, a
    non-empty detail, and never a stack trace."""
    assert r.headers.get("content-type", "").startswith(PROBLEM_JSON), (r.status_code, r.text)
    body: dict[str, Any] = r.json()
    assert body["status"] == r.status_code, body
    assert body["type"].startswith(PROBLEM_BASE) and body["title"], body
    assert isinstance(body.get("detail"), str) and len(body["detail"]) >= 10, body
    assert "Traceback" not in r.text and 'File "' not in r.text, r.text
    if status is not None:
        assert r.status_code == status, (r.status_code, r.text)
    if kind is not None:
        assert body["type"] == PROBLEM_BASE + kind, body
    return body


def keyspace_snapshot(
    url: str, ignore: Iterable[str] = (), *, logical: bool = False
) -> dict[bytes, tuple[Any, int]]:
    """Every key -> (value, has-TTL flag), except glob patterns in ``ignore``.

    By default the value is DUMP, Redis's own byte-exact serialisation (type, content,
    stream IDs): equal snapshots mean no stored data changed. ``logical=True`` compares the
    content instead (hash fields, list items, stream entries with their IDs...), which is
    what must survive a restart: a reload may pick another internal encoding, changing DUMP.
    """
    patterns = [p.encode() for p in ignore]
    client = redis.Redis.from_url(url)
    out: dict[bytes, tuple[Any, int]] = {}
    try:
        for key in client.scan_iter(count=1000):
            if any(fnmatch.fnmatchcase(key, p) for p in patterns):
                continue
            value = _logical(client, key) if logical else client.dump(key)
            if value is None:  # expired between SCAN and read
                continue
            out[key] = (value, 1 if client.pttl(key) >= 0 else 0)
    finally:
        client.close()
    return out


def _logical(client: redis.Redis, key: bytes) -> Any:
    kind = client.type(key)
    if kind == b"string":
        return client.get(key)
    if kind == b"hash":
        return sorted(client.hgetall(key).items())
    if kind == b"list":
        return client.lrange(key, 0, -1)
    if kind == b"set":
        return sorted(client.smembers(key))
    if kind == b"zset":
        return client.zrange(key, 0, -1, withscores=True)
    if kind == b"stream":
        return client.xrange(key)
    return None if kind == b"none" else (kind, client.dump(key))


def diff_snapshots(
    before: dict[bytes, tuple[Any, int]], after: dict[bytes, tuple[Any, int]]
) -> list[str]:
    added = sorted(set(after) - set(before))
    removed = sorted(set(before) - set(after))
    changed = sorted(k for k in set(before) & set(after) if before[k] != after[k])
    return (
        [f"added {k!r}" for k in added]
        + [f"removed {k!r}" for k in removed]
        + [f"changed {k!r}" for k in changed]
    )


def wait_for(pred: Callable[[], Any], timeout_s: float, what: str, every_s: float = 0.05) -> Any:
    deadline = time.monotonic() + timeout_s
    last: Any = None
    while time.monotonic() < deadline:
        last = pred()
        if last:
            return last
        time.sleep(every_s)
    raise AssertionError(f"timed out after {timeout_s}s waiting for {what} (last: {last!r})")


def sse(
    client: httpx.Client, url: str, headers: dict[str, str], timeout_s: float = 30.0
) -> Iterator[dict[str, str]]:
    """SSE events as {'id','event','data'} (comments and retry lines skipped)."""
    with client.stream("GET", url, headers=headers, timeout=timeout_s) as r:
        assert r.status_code == 200, r.read()
        assert r.headers["content-type"].startswith("text/event-stream")
        ev: dict[str, str] = {}
        for line in r.iter_lines():
            if line == "":
                if "data" in ev:
                    yield ev
                ev = {}
            elif line.startswith(":"):
                continue
            else:
                name, _, value = line.partition(":")
                ev[name] = value[1:] if value.startswith(" ") else value


def sphere_scene(
    objective: str = "force", time_limit_s: float = 2.0, seed: int = 3, **extra: Any
) -> dict[str, Any]:
    """A scene whose straight single arc is blocked: the planner must bend around a sphere."""
    body: dict[str, Any] = {
        "workspace": {"min_mm": [0, 0, 0], "max_mm": [60, 60, 100]},
        "spheres": [
            {"center_mm": [30, 30, 50], "radius_mm": 6.0},
            {"center_mm": [42, 22, 30], "radius_mm": 4.0},
        ],
        "target": {"position_mm": [30, 30, 92], "approach_direction": [0, 0, 1]},
        "insertion": {"position_mm": [30, 30, 4], "max_angle_deg": 45},
        "objective": objective,
        "time_limit_s": time_limit_s,
        "seed": seed,
    }
    if objective == "force":
        body["parameter_set"] = "default"
    body.update(extra)
    return body


def plan_solutions(
    client: httpx.Client, plan_id: str, auth: dict[str, str]
) -> list[dict[str, Any]]:
    """Every stored solution of a plan, following the cursor."""
    out: list[dict[str, Any]] = []
    after: str | None = None
    while True:
        params: dict[str, Any] = {"limit": 200}
        if after is not None:
            params["after"] = after
        r = client.get(f"/v1/plans/{plan_id}/solutions", params=params, headers=auth)
        assert r.status_code == 200, r.text
        page = r.json()
        out += page["items"]
        after = page["next_cursor"]
        if after is None:
            return out


def assert_strictly_improving(solutions: list[dict[str, Any]], objective: str) -> None:
    """Indices 0..n-1 in order, each cost strictly below the previous, no repeated path."""
    assert [s["index"] for s in solutions] == list(range(len(solutions)))
    field = "max_normal_force_mN_per_mm" if objective == "force" else "length_mm"
    costs = [s["cost"][field] for s in solutions]
    assert all(b < a for a, b in itertools.pairwise(costs)), costs
    paths = [json.dumps(s["points_mm"]) for s in solutions]
    assert len(set(paths)) == len(paths), "a solution was stored twice"


@dataclass
class Follower:
    """An SSE client in a thread that reconnects with Last-Event-ID until the final event."""

    url: str
    auth: dict[str, str]
    events: list[dict[str, str]] = field(default_factory=list)
    """Every stream entry received (``reconnect`` events are kept apart: they have no id)."""
    reconnects: list[dict[str, str]] = field(default_factory=list)
    connections: int = 0
    refused: list[int] = field(default_factory=list)
    done: threading.Event = field(default_factory=threading.Event)

    def start(self, deadline_s: float = 90) -> Follower:
        threading.Thread(target=self._run, args=(deadline_s,), daemon=True).start()
        return self

    def _run(self, deadline_s: float) -> None:
        end = time.monotonic() + deadline_s
        with httpx.Client(timeout=httpx.Timeout(10, read=30)) as c:
            while time.monotonic() < end:
                headers = dict(self.auth)
                if self.events:
                    headers["Last-Event-ID"] = self.events[-1]["id"]
                try:
                    with c.stream("GET", self.url, headers=headers) as r:
                        if r.status_code != 200:
                            self.refused.append(r.status_code)
                            time.sleep(0.3)
                            continue
                        self.connections += 1
                        ev: dict[str, str] = {}
                        for line in r.iter_lines():
                            if line == "":
                                if ev.get("event") == "reconnect":
                                    self.reconnects.append(ev)
                                elif "data" in ev:
                                    self.events.append(ev)
                                    if (
                                        ev.get("event") == "status"
                                        and json.loads(ev["data"])["final"]
                                    ):
                                        self.done.set()
                                        return
                                ev = {}
                            elif not line.startswith(":"):
                                name, _, value = line.partition(": ")
                                ev[name] = value
                except httpx.HTTPError:
                    time.sleep(0.3)
