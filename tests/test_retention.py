"""Deleting plans, datasets and fits; retention of finished plans; each solution stored once.

In-process apps (TestClient) and the stores against the session's private Redis; jobs are
driven through the store's own scripts the way a worker drives them, so no worker runs
(one slow test checks the same against a real worker).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from typing import Any

import httpx
import pytest
import redis
from fastapi.testclient import TestClient

from api.problems import PROBLEM_BASE
from schemas.planning import Progress
from services.settings import Settings
from services.stores import audit
from services.stores.keys import get_keys, new_id
from services.stores.plans import PlanStore, Retention, sweep_expired_plans

PROBLEM = "application/problem+json"
DAY_S = 24 * 3600


@pytest.fixture
def make_app(service_settings: None) -> Iterator[Callable[..., TestClient]]:
    clients: list[TestClient] = []

    def make(factory: str = "planning", **overrides: Any) -> TestClient:
        if factory == "planning":
            from api.planning_app import create_app
        else:
            from api.fitting_app import create_app  # type: ignore[assignment]
        c = TestClient(create_app(Settings(**overrides)), raise_server_exceptions=False)
        c.__enter__()
        clients.append(c)
        return c

    yield make
    for c in clients:
        c.__exit__(None, None, None)


def _auth(api_key: Callable[..., str], tenant: str, scopes: str) -> dict[str, str]:
    return {"Authorization": "Bearer " + api_key(tenant, scopes)}


def _problem(r: httpx.Response, status: int, kind: str) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM)
    body: dict[str, Any] = r.json()
    assert body["type"] == PROBLEM_BASE + kind
    return body


def _solution_body(index: int) -> str:
    """A solution-sized JSON body (a 400-point polyline): what the list stores verbatim."""
    points = [[float(index), 0.5 * j, 0.25 * j] for j in range(400)]
    return json.dumps({"index": index, "points_mm": points, "cost": {"length_mm": 90.0 - index}})


class Job:
    """A plan driven through PlanStore like a worker drives it: start, solutions, progress."""

    def __init__(
        self,
        client: redis.Redis,
        tenant: str,
        retention: Retention | None,
        idempotency_key_sha256: str | None = None,
    ) -> None:
        self.store = PlanStore(client)
        self.tenant = tenant
        self.id = new_id("plan")
        res = self.store.submit(
            tenant,
            self.id,
            problem_json="{}",
            objective="length",
            time_limit_s=1.0,
            body_sha256="0" * 64,
            anatomy_id=None,
            parameter_set=None,
            max_active=100,
            idempotency_key_sha256=idempotency_key_sha256,
            idempotency_ttl_s=DAY_S,
            retention=retention,
        )
        assert res.outcome == "ok", res
        self.attempt = 0
        self.bodies: list[str] = []

    def run(self, n_solutions: int = 3, n_progress_each: int = 4) -> None:
        started = self.store.start(self.tenant, self.id, None, "test@host:1", 3)
        assert started.outcome == "run", started
        self.attempt = started.attempt
        for i in range(n_solutions):
            body = _solution_body(i)
            code, _ = self.store.add_solution(
                self.tenant, self.id, self.attempt, i, 90.0 - i, body, None, 90.0 - i
            )
            assert code == 1
            self.bodies.append(body)
            for j in range(n_progress_each):
                p = Progress(
                    elapsed_s=0.2 * (i * n_progress_each + j),
                    iterations=100 * j,
                    restarts=0,
                    solution_count=i + 1,
                    best_max_normal_force_mN_per_mm=None,
                    best_length_mm=90.0 - i,
                )
                assert self.store.progress(
                    self.tenant, self.id, self.attempt, p.model_dump_json(), p.elapsed_s
                )

    def finish(self, status: str = "succeeded") -> None:
        assert self.store.finish(self.tenant, self.id, None, self.attempt, status, "done") == 1

    def redis_keys(self) -> list[str]:
        k = get_keys()
        return [
            k.plan(self.tenant, self.id),
            k.plan_events(self.tenant, self.id),
            k.plan_solutions(self.tenant, self.id),
        ]


def _events(client: redis.Redis, tenant: str, plan_id: str) -> list[tuple[str, dict[str, str]]]:
    entries: list[tuple[str, dict[str, str]]] = client.xrange(  # type: ignore[assignment]
        get_keys().plan_events(tenant, plan_id)
    )
    return entries


def _sse(c: TestClient, url: str, headers: dict[str, str]) -> list[dict[str, str]]:
    out: list[dict[str, str]] = []
    with c.stream("GET", url, headers=headers) as r:
        assert r.status_code == 200, r.read()
        ev: dict[str, str] = {}
        for line in r.iter_lines():
            if line == "":
                if "data" in ev:
                    out.append(ev)
                ev = {}
            elif not line.startswith(":"):
                name, _, value = line.partition(":")
                ev[name] = value[1:] if value.startswith(" ") else value
    return out


# ------------------------------------------------------------------------ stored once, TTL


def test_a_solution_body_is_stored_once_and_the_final_transition_sets_the_ttl(
    redis_client: redis.Redis, tenant: str
) -> None:
    job = Job(redis_client, tenant, Retention(3600, "full", keep_progress_events=False), "ab" * 8)
    job.run()
    running = _events(redis_client, tenant, job.id)
    assert sum(1 for _, f in running if f["type"] == "progress") == 12
    job.finish()
    events = _events(redis_client, tenant, job.id)
    # one copy of each body: in the list; the stream's entries hold its sequence number only
    assert redis_client.lrange(get_keys().plan_solutions(tenant, job.id), 0, -1) == job.bodies
    stream_bytes = sum(len(v) for _, f in events for v in f.values())
    assert stream_bytes < len(job.bodies[0])
    assert [f.get("seq") for _, f in events if f["type"] == "solution"] == ["0", "1", "2"]
    # progress dropped at the end; the status events remain, in their original order and IDs
    assert [f["type"] for _, f in events] == ["status", "status"] + ["solution"] * 3 + ["status"]
    assert [eid for eid, _ in events] == [eid for eid, f in running if f["type"] != "progress"] + [
        events[-1][0]
    ]
    assert json.loads(events[-1][1]["data"])["final"] is True
    for key in job.redis_keys():
        assert 0 < redis_client.ttl(key) <= 3600, key
    idem = get_keys().idempotency(tenant, "ab" * 8)
    assert 0 < redis_client.ttl(idem) <= 3600  # shortened to the plan's: it outlived it


def test_without_retention_nothing_expires_and_progress_stays(
    redis_client: redis.Redis, tenant: str
) -> None:
    job = Job(redis_client, tenant, Retention(0, "full", keep_progress_events=True))
    job.run(n_solutions=1, n_progress_each=2)
    job.finish()
    assert [redis_client.ttl(key) for key in job.redis_keys()] == [-1, -1, -1]
    assert sum(1 for _, f in _events(redis_client, tenant, job.id) if f["type"] == "progress") == 2


def test_final_mode_keeps_the_best_solution_and_the_statuses(
    make_app: Callable[..., TestClient],
    redis_client: redis.Redis,
    tenant: str,
    api_key: Callable[..., str],
) -> None:
    job = Job(redis_client, tenant, Retention(3600, "final", keep_progress_events=False))
    job.run(n_solutions=4)
    job.finish()
    assert redis_client.lrange(get_keys().plan_solutions(tenant, job.id), 0, -1) == [job.bodies[-1]]
    c = make_app()
    auth = _auth(api_key, tenant, "plans:read")
    base = f"/v1/plans/{job.id}"
    assert c.get(base + "/solutions/best", headers=auth).text == job.bodies[-1]
    page = c.get(base + "/solutions", headers=auth).json()
    assert page["items"] == [json.loads(job.bodies[-1])] and page["next_cursor"] is None
    events = _sse(c, base + "/events", auth)
    assert [e["event"] for e in events] == ["status", "status", "solution", "status"]
    assert events[2]["data"] == job.bodies[-1]
    assert c.get(base, headers=auth).json()["solution_count"] == 4


# ------------------------------------------------------------------------------- SSE replay


def test_sse_replay_of_a_finished_plan_resolves_solutions_and_ends(
    make_app: Callable[..., TestClient],
    redis_client: redis.Redis,
    tenant: str,
    api_key: Callable[..., str],
) -> None:
    job = Job(redis_client, tenant, Retention(3600, "full", keep_progress_events=False))
    job.run()
    running = _events(redis_client, tenant, job.id)
    last_progress = [eid for eid, f in running if f["type"] == "progress"][-1]
    first_progress = next(eid for eid, f in running if f["type"] == "progress")
    job.finish()
    c = make_app()
    auth = _auth(api_key, tenant, "plans:read")
    url = f"/v1/plans/{job.id}/events"
    full = _sse(c, url, auth)
    assert [e["event"] for e in full] == ["status"] * 2 + ["solution"] * 3 + ["status"]
    assert [e["data"] for e in full if e["event"] == "solution"] == job.bodies
    assert json.loads(full[-1]["data"]) == {
        "status": "succeeded",
        "message": "done",
        "final": True,
        "cancel_requested": False,
    }
    assert c.get(f"/v1/plans/{job.id}/solutions", headers=auth).json()["items"] == [
        json.loads(b) for b in job.bodies
    ]
    # a client that last saw a progress event (dropped since) resumes after it, in order
    after_first = _sse(c, url, {**auth, "Last-Event-ID": first_progress})
    assert [e["data"] for e in after_first if e["event"] == "solution"] == job.bodies[1:]
    after_last = _sse(c, url, {**auth, "Last-Event-ID": last_progress})
    assert [e["event"] for e in after_last] == ["status"]
    assert json.loads(after_last[0]["data"])["final"] is True


# ---------------------------------------------------------------------------- DELETE plans


def test_delete_plan_removes_every_key_and_index_entry_and_is_audited(
    make_app: Callable[..., TestClient],
    redis_client: redis.Redis,
    tenant: str,
    api_key: Callable[..., str],
) -> None:
    k = get_keys()
    c = make_app()
    writer = _auth(api_key, tenant, "plans:read,plans:write")
    reader = _auth(api_key, tenant, "plans:read")
    other = _auth(api_key, tenant + "x", "plans:read,plans:write")
    job = Job(redis_client, tenant, Retention(3600, "full", False), "cd" * 8)
    job.run(n_solutions=2, n_progress_each=1)
    kept = Job(redis_client, tenant, None)  # a second plan of the tenant, queued

    # running: refused, nothing lost
    r = c.delete(f"/v1/plans/{job.id}", headers=writer)
    assert _problem(r, 409, "conflict")["plan_status"] == "running"
    assert "cancel" in r.json()["detail"]
    assert redis_client.llen(k.plan_solutions(tenant, job.id)) == 2
    job.finish()

    _problem(c.delete(f"/v1/plans/{job.id}", headers=reader), 403, "forbidden")
    _problem(c.delete(f"/v1/plans/{job.id}", headers=other), 404, "not-found")
    assert redis_client.exists(k.plan(tenant, job.id))  # another tenant cannot touch it
    _problem(c.delete("/v1/plans/not-a-plan-id", headers=writer), 404, "not-found")

    r = c.delete(f"/v1/plans/{job.id}", headers=writer)
    assert r.status_code == 204 and r.content == b""
    prefix = k.plan(tenant, job.id)
    assert list(redis_client.scan_iter(match=prefix + "*")) == []
    assert redis_client.get(k.idempotency(tenant, "cd" * 8)) is None
    listed = redis_client.zrange(k.plan_index(tenant), 0, -1)
    assert [m.split(":", 1)[1] for m in listed] == [kept.id]
    members = {f"{tenant} {job.id}"}
    assert not members & set(redis_client.smembers(k.running_jobs()))
    assert not redis_client.sismember(k.active_plans(tenant), job.id)
    _problem(c.get(f"/v1/plans/{job.id}", headers=reader), 404, "not-found")
    # deleting again: the plan is gone
    _problem(c.delete(f"/v1/plans/{job.id}", headers=writer), 404, "not-found")
    trail = [
        e for e in audit.read(redis_client, tenant=tenant, count=100_000) if e["resource"] == job.id
    ]
    assert [(e["action"], e["outcome"]) for e in trail] == [("plan.delete", "ok")]
    assert redis_client.exists(k.plan(tenant, kept.id))  # the other plan is untouched


# ------------------------------------------------------------------------------- expiry


def test_an_expired_plan_leaves_the_listing(
    make_app: Callable[..., TestClient],
    redis_client: redis.Redis,
    tenant: str,
    api_key: Callable[..., str],
) -> None:
    k = get_keys()
    short = [Job(redis_client, tenant, Retention(1, "full", False)) for _ in range(3)]
    for job in short:
        job.run(n_solutions=1, n_progress_each=1)
        job.finish()
    kept = Job(redis_client, tenant, Retention(3600, "full", False))
    deadline = time.monotonic() + 10
    while any(redis_client.exists(key) for job in short for key in job.redis_keys()):
        assert time.monotonic() < deadline, "the TTL of 1 s never expired the plans"
        time.sleep(0.2)
    assert redis_client.zcard(k.plan_index(tenant)) == 4  # the listing still names them
    # the listing drops what it finds expired on the page it reads...
    c = make_app()
    page = c.get("/v1/plans?limit=2", headers=_auth(api_key, tenant, "plans:read")).json()
    assert [p["id"] for p in page["items"]] == [kept.id]
    assert redis_client.zcard(k.plan_index(tenant)) == 3
    # ...and the worker's sweep the rest, oldest first, chunk after chunk up to a live plan
    swept = sweep_expired_plans(redis_client, k, chunk=1)
    assert swept >= 2  # other tests' tenants may have expired plans too
    listed = redis_client.zrange(k.plan_index(tenant), 0, -1)
    assert [m.split(":", 1)[1] for m in listed] == [kept.id]


# ---------------------------------------------------------------------- datasets and fits


def _dataset() -> dict[str, Any]:
    run = {
        "run_id": "r1",
        "segments": [
            {"length_mm": 30, "curvature_per_mm": 0, "spinning": True},
            {"length_mm": 40, "curvature_per_mm": 0.01, "spinning": False},
        ],
        "force_samples": {"depth_mm": [20, 60], "force_mN": [110, 420]},
        "shear_status": "not_sheared",
        "final_depth_mm": 70,
    }
    return {"name": "bench", "runs": [run]}


def test_delete_dataset_over_http(
    make_app: Callable[..., TestClient],
    redis_client: redis.Redis,
    tenant: str,
    api_key: Callable[..., str],
) -> None:
    c = make_app("fitting")
    auth = _auth(api_key, tenant, "models:read,models:write")
    r = c.post("/v1/datasets", json=_dataset(), headers=auth)
    assert r.status_code == 201, r.text
    ds = r.json()["id"]
    _problem(
        c.delete(f"/v1/datasets/{ds}", headers=_auth(api_key, tenant, "models:read")),
        403,
        "forbidden",
    )
    other = _auth(api_key, tenant + "x", "models:read,models:write")
    _problem(c.delete(f"/v1/datasets/{ds}", headers=other), 404, "not-found")
    assert c.get(f"/v1/datasets/{ds}", headers=auth).status_code == 200
    assert c.delete(f"/v1/datasets/{ds}", headers=auth).status_code == 204
    _problem(c.get(f"/v1/datasets/{ds}", headers=auth), 404, "not-found")
    assert c.get("/v1/datasets", headers=auth).json()["items"] == []
    assert redis_client.zcard(get_keys().dataset_index(tenant)) == 0
    _problem(c.delete(f"/v1/datasets/{ds}", headers=auth), 404, "not-found")
    trail = audit.read(redis_client, tenant=tenant, count=100_000)
    assert [e["action"] for e in trail if e["resource"] == ds] == [
        "dataset.create",
        "dataset.delete",
    ]


def test_delete_fit_keeps_its_parameter_set(
    make_app: Callable[..., TestClient],
    redis_client: redis.Redis,
    tenant: str,
    api_key: Callable[..., str],
) -> None:
    from schemas.fitting import FitRequest
    from services.forcemodel.presets import get_preset
    from services.stores.datasets import FitJobStore
    from services.stores.parameter_sets import Lineage, ParameterSetRegistry

    c = make_app("fitting")
    auth = _auth(api_key, tenant, "models:read,models:write")
    ds = c.post("/v1/datasets", json=_dataset(), headers=auth).json()["id"]
    jobs = FitJobStore(redis_client)
    req = FitRequest.model_validate(
        {"dataset_id": ds, "method": "force-single", "parameter_set_name": "bench-fit"}
    )
    fit = jobs.create(tenant, req, created_by="test")
    # queued: refused (cancel first), kept
    r = c.delete(f"/v1/fits/{fit.id}", headers=auth)
    assert _problem(r, 409, "conflict")["fit_status"] == "queued"
    status, attempt = jobs.start_attempt(tenant, fit.id, 3)
    assert status == "OK"
    pset = ParameterSetRegistry(redis_client).create(
        tenant,
        "bench-fit",
        get_preset("shear-double"),
        Lineage(source="fit", dataset_id=ds, method="force-single", fit_job_id=fit.id),
        created_by="test",
        idempotency_token=f"fit.{fit.id}",
    )
    assert jobs.finish(tenant, fit.id, attempt, "succeeded", parameter_set_id=pset.id) == "OK"

    other = _auth(api_key, tenant + "x", "models:read,models:write")
    _problem(c.delete(f"/v1/fits/{fit.id}", headers=other), 404, "not-found")
    assert c.delete(f"/v1/fits/{fit.id}", headers=auth).status_code == 204
    _problem(c.get(f"/v1/fits/{fit.id}", headers=auth), 404, "not-found")
    assert all(f["id"] != fit.id for f in c.get("/v1/fits", headers=auth).json()["items"])
    assert redis_client.zcard(get_keys().fit_index(tenant)) == 0
    assert list(redis_client.scan_iter(match=get_keys().fit_job(tenant, fit.id) + "*")) == []
    _problem(c.delete(f"/v1/fits/{fit.id}", headers=auth), 404, "not-found")
    # the published version is untouched and still names the fit in its lineage
    got = c.get(f"/v1/parameter-sets/{pset.id}", headers=auth)
    assert got.status_code == 200, got.text
    assert got.json()["lineage"]["fit_job_id"] == fit.id
    trail = audit.read(redis_client, tenant=tenant, count=100_000)
    assert [e["action"] for e in trail if e["resource"] == fit.id] == ["fit.delete"]


# ---------------------------------------------------------------------- with a real worker


@pytest.mark.slow
def test_a_real_plan_gets_its_ttl_and_replays_after_trimming(
    planning_service: Any, tenant: str, api_key: Callable[..., str], redis_client: redis.Redis
) -> None:
    from tests.badinput.support import sphere_scene, sse

    auth = _auth(api_key, tenant, "plans:read,plans:write")
    with httpx.Client(base_url=planning_service.api.url, timeout=30) as c:
        r = c.post("/v1/plans", json=sphere_scene("length", time_limit_s=0.5), headers=auth)
        assert r.status_code == 202, r.text
        pid = r.json()["id"]
        live = list(sse(c, f"{planning_service.api.url}/v1/plans/{pid}/events", auth))
        replay = list(sse(c, f"{planning_service.api.url}/v1/plans/{pid}/events", auth))
        kept = [e for e in live if e["event"] != "progress"]
        assert replay == kept and json.loads(replay[-1]["data"])["final"] is True
        solutions = c.get(f"/v1/plans/{pid}/solutions", headers=auth).json()["items"]
        assert [json.loads(e["data"]) for e in replay if e["event"] == "solution"] == solutions
        default_s = Settings().plan_retention_s
        for key in (get_keys().plan(tenant, pid), get_keys().plan_events(tenant, pid)):
            assert 0 < redis_client.ttl(key) <= default_s
        assert c.delete(f"/v1/plans/{pid}", headers=auth).status_code == 204
        assert c.get(f"/v1/plans/{pid}", headers=auth).status_code == 404
