"""Faults across the whole stack (both APIs + a worker, real processes, private Redis):

* kill -9 of the planning process while a client follows the job over SSE: the client sees
  every stored event exactly once, each solution once, through the redelivery;
* Redis killed with SIGKILL (a crash, not a clean SHUTDOWN) mid-job, AOF ``everysec``:
  while it is down both APIs answer 503 + Retry-After (reads, writes, new SSE streams);
  afterwards every anatomy, dataset, parameter set, alias, finished plan and fit is
  byte-identical (DUMP), the running plan ends in a clear state with its solutions strictly
  improving, the fit accepted before the crash runs, and the SSE client resumes with
  Last-Event-ID without duplicates.

(tests/test_service_faults.py covers the clean Redis restart, SIGTERM hand-back, repeated
deaths and API restarts for planning jobs.)
"""

from __future__ import annotations

import io
import json
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import httpx
import psutil
import pytest
import redis
import trimesh

from schemas.fitting import DatasetIn, run_from_domain
from services.fitting.synthetic import SynthConfig, simulate_dataset
from services.forcemodel.presets import get_preset
from services.stores.embedded import EmbeddedRedis
from services.stores.keys import get_keys
from tests.badinput.support import (
    Follower,
    assert_problem,
    assert_strictly_improving,
    bearer,
    diff_snapshots,
    keyspace_snapshot,
    make_key,
    plan_solutions,
    sphere_scene,
    wait_for,
)

pytestmark = pytest.mark.slow

TENANT = "stackfaults"
SCOPES = "plans:read,plans:write,anatomies:write,models:read,models:write"


@dataclass
class Stack:
    redis: EmbeddedRedis
    planning: str
    fitting: str
    worker: Any
    env: dict[str, str]
    auth: dict[str, str]


@pytest.fixture(scope="module")
def stack(
    tmp_path_factory: pytest.TempPathFactory,
    start_api: Callable[..., Any],
    start_worker: Callable[..., Any],
) -> Iterator[Stack]:
    server = EmbeddedRedis(tmp_path_factory.mktemp("stack-faults-redis"))
    server.start()
    env = {"REDIS_URL": server.url}
    planning = start_api("api.planning_app:create_app", env=env)
    fitting = start_api("api.fitting_app:create_app", env=env)
    worker = start_worker(queues=("planning", "fitting"), env=env)
    yield Stack(server, planning.url, fitting.url, worker, env, bearer(make_key(server.url,
                TENANT, SCOPES)))  # fmt: skip
    worker.stop()
    planning.stop()
    fitting.stop()
    server.stop()


def _plan(st: Stack, plan_id: str) -> dict[str, Any]:
    r = httpx.get(f"{st.planning}/v1/plans/{plan_id}", headers=st.auth, timeout=10)
    assert r.status_code == 200, r.text
    return r.json()


def _final_plan(st: Stack, plan_id: str, timeout_s: float = 60) -> dict[str, Any]:
    return wait_for(
        lambda: (p := _plan(st, plan_id))["status"] not in ("queued", "running") and p,
        timeout_s,
        f"plan {plan_id} to finish",
        every_s=0.1,
    )


def _stored_events(st: Stack, plan_id: str) -> list[str]:
    client = redis.Redis.from_url(st.redis.url, decode_responses=True)
    try:
        entries: list[tuple[str, Any]] = client.xrange(  # type: ignore[assignment]
            get_keys().plan_events(TENANT, plan_id)
        )
        return [eid for eid, _ in entries]
    finally:
        client.close()


def test_kill_9_while_a_client_follows_sse_each_event_once(stack: Stack) -> None:
    r = httpx.post(
        stack.planning + "/v1/plans",
        json=sphere_scene("force", time_limit_s=4, seed=21),
        headers=stack.auth,
        timeout=30,
    )
    assert r.status_code == 202, r.text
    plan_id = r.json()["id"]
    follower = Follower(f"{stack.planning}/v1/plans/{plan_id}/events", stack.auth).start()
    wait_for(lambda: _plan(stack, plan_id)["solution_count"] >= 2, 30, "two solutions")
    child = psutil.Process(stack.worker.pid).children()[0]
    child.kill()  # SIGKILL of the process that is planning
    done = _final_plan(stack, plan_id)
    assert follower.done.wait(30), "the SSE client never got the final event"
    assert done["status"] == "succeeded" and done["attempts"] == 2, done
    ids = [e["id"] for e in follower.events]
    assert len(ids) == len(set(ids)) and ids == sorted(ids, key=_stream_key)
    # no gap, same order: a finished job keeps every event but its progress ones
    assert [e["id"] for e in follower.events if e["event"] != "progress"] == _stored_events(
        stack, plan_id
    )
    streamed = [json.loads(e["data"]) for e in follower.events if e["event"] == "solution"]
    stored = plan_solutions(httpx.Client(base_url=stack.planning), plan_id, stack.auth)
    assert streamed == stored
    assert_strictly_improving(stored, "force")
    running = [
        json.loads(e["data"])["message"]
        for e in follower.events
        if e["event"] == "status" and json.loads(e["data"])["status"] == "running"
    ]
    assert running == ["attempt 1", "attempt 2"], running


def _setup_objects(st: Stack) -> dict[str, str]:
    """One of everything that must survive: anatomy, dataset, parameter set + alias,
    finished plan with solutions, finished fit."""
    ids: dict[str, str] = {}
    box = trimesh.creation.box(extents=(8, 8, 8))
    box.apply_translation((42, 22, 30))
    with httpx.Client(base_url=st.planning, timeout=30) as c:
        buf = io.BytesIO()
        box.export(buf, file_type="stl")
        r = c.post(
            "/v1/anatomies",
            files=[("files", ("vessel.stl", buf.getvalue(), "application/octet-stream"))],
            data={"roles": ["obstacle"], "structures": ["vessel"]},
            headers=st.auth,
        )
        assert r.status_code == 201, r.text
        ids["anatomy"] = r.json()["id"]
        wait_for(
            lambda: (
                c.get(f"/v1/anatomies/{ids['anatomy']}", headers=st.auth).json()["status"]
                == "ready"
            ),
            60,
            "anatomy ready",
        )
        r = c.post("/v1/plans", json=sphere_scene("length", 1.0, seed=5), headers=st.auth)
        ids["done_plan"] = r.json()["id"]
    runs = simulate_dataset(SynthConfig(n_runs=6, seed=3, model=get_preset("force-single")))
    ds = DatasetIn(name="runs", runs=[run_from_domain(x) for x in runs]).model_dump(
        mode="json", exclude_none=True
    )
    with httpx.Client(base_url=st.fitting, timeout=30) as c:
        ids["dataset"] = c.post("/v1/datasets", json=ds, headers=st.auth).json()["id"]
        fit = {"dataset_id": ids["dataset"], "method": "force-single", "parameter_set_name": "pre"}
        ids["done_fit"] = c.post("/v1/fits", json=fit, headers=st.auth).json()["id"]
        done = wait_for(
            lambda: (
                (j := c.get(f"/v1/fits/{ids['done_fit']}", headers=st.auth).json())["status"]
                not in ("queued", "running")
                and j
            ),
            60,
            "the first fit",
        )
        assert done["status"] == "succeeded", done
        ids["pset"] = done["parameter_set_id"]
        r = c.put(
            "/v1/aliases/ward",
            json={"target": ids["pset"]},
            headers={**st.auth, "If-None-Match": "*"},
        )
        assert r.status_code in (200, 201), r.text
    assert _final_plan(st, ids["done_plan"])["status"] == "succeeded"
    return ids


def test_redis_crash_mid_job_loses_nothing_committed_and_answers_503(stack: Stack) -> None:
    ids = _setup_objects(stack)
    done_solutions = plan_solutions(httpx.Client(base_url=stack.planning), ids["done_plan"],
                                    stack.auth)  # fmt: skip
    assert done_solutions
    # a long plan starts; a fit is accepted behind it (one worker process: it waits queued)
    r = httpx.post(
        stack.planning + "/v1/plans",
        json=sphere_scene("force", time_limit_s=8, seed=3),
        headers=stack.auth,
        timeout=30,
    )
    running_id = r.json()["id"]
    follower = Follower(f"{stack.planning}/v1/plans/{running_id}/events", stack.auth).start()
    fit = {"dataset_id": ids["dataset"], "method": "force-single", "parameter_set_name": "post"}
    r = httpx.post(stack.fitting + "/v1/fits", json=fit, headers=stack.auth, timeout=30)
    assert r.status_code == 202, r.text
    queued_fit = r.json()["id"]
    wait_for(lambda: _plan(stack, running_id)["solution_count"] >= 1, 30, "a first solution")
    time.sleep(1.5)  # AOF everysec: what was written before this point is on disk
    committed = plan_solutions(httpx.Client(base_url=stack.planning), running_id, stack.auth)
    ignore = (
        "capstan:rate:*",
        f"*:plan:{running_id}*",  # the running job may lose its last second of writes
        f"*:fit:{queued_fit}*",  # starts after the restart
        "*:plans:active",
        "*:fits",
        "capstan:celery*",
        "capstan:worker*",
        "capstan:workers",
        "capstan:audit",  # append-only: compared as a prefix below
        "capstan:plans:running",
        "capstan:plans:unenqueued",
    )
    before = keyspace_snapshot(stack.redis.url, ignore, logical=True)
    client = redis.Redis.from_url(stack.redis.url, decode_responses=True)
    audit_before: list[Any] = client.xrange(get_keys().audit())  # type: ignore[assignment]
    client.close()
    assert _plan(stack, running_id)["status"] == "running"

    stack.redis.kill()  # SIGKILL: a crash
    down_at = time.monotonic()
    with (
        httpx.Client(base_url=stack.planning, timeout=10) as p,
        httpx.Client(base_url=stack.fitting, timeout=10) as f,
    ):
        during = [
            p.get(f"/v1/plans/{ids['done_plan']}", headers=stack.auth),
            p.get(f"/v1/plans/{running_id}/solutions", headers=stack.auth),
            p.get(f"/v1/plans/{running_id}/events", headers=stack.auth),
            p.post("/v1/plans", json=sphere_scene("length", 1), headers=stack.auth),
            p.get("/readyz"),
            f.get("/v1/parameter-sets", headers=stack.auth),
            f.get(f"/v1/datasets/{ids['dataset']}", headers=stack.auth),
            f.post("/v1/fits", json=fit, headers=stack.auth),
            f.get("/readyz"),
        ]
        for resp in during:
            body = assert_problem(resp, 503, "service-unavailable")
            assert 1 <= int(resp.headers["retry-after"]) <= 30, resp.headers
            assert "Traceback" not in json.dumps(body)
        assert p.get("/healthz").status_code == 200  # the process itself is fine
        time.sleep(max(0.0, 2.0 - (time.monotonic() - down_at)))
    stack.redis.start()  # same port, same AOF

    wait_for(
        lambda: (
            httpx.get(
                f"{stack.planning}/v1/plans/{ids['done_plan']}", headers=stack.auth
            ).status_code
            == 200
        ),
        20,
        "the planning API to answer again",
    )
    after = keyspace_snapshot(stack.redis.url, ignore, logical=True)
    assert len(before) > 20 and diff_snapshots(before, after) == []
    client = redis.Redis.from_url(stack.redis.url, decode_responses=True)
    audit_after: list[Any] = client.xrange(get_keys().audit())  # type: ignore[assignment]
    assert audit_after[: len(audit_before)] == audit_before
    client.close()
    with httpx.Client(base_url=stack.planning) as c:
        assert plan_solutions(c, ids["done_plan"], stack.auth) == done_solutions

    # the running job ends in a clear state, keeping what was committed
    end = _final_plan(stack, running_id, timeout_s=60)
    assert end["status"] in ("succeeded", "failed"), end
    assert end["message"], end
    with httpx.Client(base_url=stack.planning) as c:
        final = plan_solutions(c, running_id, stack.auth)
    assert final[: len(committed)] == committed
    assert_strictly_improving(final, "force")
    # the follower resumed after the outage without duplicates and saw the end
    assert follower.done.wait(30), (follower.refused, len(follower.events))
    seen = [e["id"] for e in follower.events]
    assert len(seen) == len(set(seen)) and seen == sorted(seen, key=_stream_key)
    kept = [e["id"] for e in follower.events if e["event"] != "progress"]
    assert set(kept[-5:]) <= set(_stored_events(stack, running_id))
    assert follower.connections >= 2  # it really had to reconnect
    # the fit accepted before the crash runs after it
    with httpx.Client(base_url=stack.fitting) as c:
        fit_done = wait_for(
            lambda: (
                (j := c.get(f"/v1/fits/{queued_fit}", headers=stack.auth).json())["status"]
                not in ("queued", "running")
                and j
            ),
            90,
            "the queued fit",
        )
    assert fit_done["status"] == "succeeded", fit_done
    wait_for(lambda: httpx.get(stack.planning + "/readyz").status_code == 200, 30, "ready")


def _stream_key(entry_id: str) -> tuple[int, int]:
    ms, _, seq = entry_id.partition("-")
    return int(ms), int(seq)
