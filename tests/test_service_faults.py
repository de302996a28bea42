"""Injected faults with real processes: worker kill -9 / SIGTERM, Redis restart, API restart.

Runs against its own Redis (a module-private server) so killing workers cannot disturb the
session's shared planning service.
"""

from __future__ import annotations

import itertools
import json
import signal
import time
from collections.abc import Callable, Iterator
from typing import Any

import httpx
import psutil
import pytest
import redis

from services.stores.embedded import EmbeddedRedis
from services.stores.keys import get_keys
from tests.badinput.support import sphere_scene as scene
from tests.badinput.support import sse

pytestmark = pytest.mark.slow

TENANT = "faults"


@pytest.fixture(scope="module")
def fault_redis(tmp_path_factory: pytest.TempPathFactory) -> Iterator[EmbeddedRedis]:
    server = EmbeddedRedis(tmp_path_factory.mktemp("fault-redis"))
    server.start()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def fenv(fault_redis: EmbeddedRedis) -> dict[str, str]:
    return {"REDIS_URL": fault_redis.url, "CAPSTAN_MAX_JOB_ATTEMPTS": "3"}


@pytest.fixture(scope="module")
def fapi(start_api: Callable[..., Any], fenv: dict[str, str]) -> Any:
    return start_api("api.planning_app:create_app", env=fenv)


@pytest.fixture(scope="module")
def fauth(fault_redis: EmbeddedRedis) -> dict[str, str]:
    from services.stores.api_keys import ApiKeyStore

    client = redis.Redis.from_url(fault_redis.url, decode_responses=True)
    token, _ = ApiKeyStore(client).create(TENANT, {"plans:read", "plans:write"})
    client.close()
    return {"Authorization": f"Bearer {token}"}


def job_hash(url: str, plan_id: str) -> dict[str, str]:
    client = redis.Redis.from_url(url, decode_responses=True)
    try:
        return client.hgetall(get_keys().plan(TENANT, plan_id))  # type: ignore[return-value]
    finally:
        client.close()


def wait_for(pred: Callable[[], Any], timeout_s: float, what: str) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def status(c: httpx.Client, auth: dict[str, str], plan_id: str) -> dict[str, Any]:
    r = c.get(f"/v1/plans/{plan_id}", headers=auth)
    assert r.status_code == 200, r.text
    return r.json()


def final(c: httpx.Client, auth: dict[str, str], plan_id: str, timeout_s: float) -> dict[str, Any]:
    return wait_for(
        lambda: (s := status(c, auth, plan_id))["status"] not in ("queued", "running") and s,
        timeout_s,
        f"{plan_id} to finish",
    )


def assert_solutions_intact(
    c: httpx.Client, auth: dict[str, str], plan_id: str
) -> list[dict[str, Any]]:
    sols: list[dict[str, Any]] = c.get(
        f"/v1/plans/{plan_id}/solutions", params={"limit": 500}, headers=auth
    ).json()["items"]
    assert [s["index"] for s in sols] == list(range(len(sols)))
    costs = [s["cost"]["max_normal_force_mN_per_mm"] for s in sols]
    assert all(b < a for a, b in itertools.pairwise(costs)), costs
    return sols


def pool_child(worker: Any) -> psutil.Process:
    children = psutil.Process(worker.pid).children()
    assert children, "prefork pool child not found"
    return children[0]


def test_sse_heartbeats_while_queued_and_ends_on_cancel(
    start_api: Callable[..., Any], fenv: dict[str, str], fauth: dict[str, str]
) -> None:
    """Runs first in this module: no worker consumes this Redis yet, so the job stays queued
    and the stream is silent but for comment heartbeats until the job is cancelled."""
    api = start_api("api.planning_app:create_app", env={**fenv, "CAPSTAN_SSE_HEARTBEAT_S": "0.3"})
    with httpx.Client(base_url=api.url, timeout=10) as c:
        plan = c.post("/v1/plans", json=scene("force", time_limit_s=5), headers=fauth).json()
        lines: list[str] = []
        t0 = time.monotonic()
        with c.stream("GET", f"/v1/plans/{plan['id']}/events", headers=fauth) as r:
            for line in r.iter_lines():
                lines.append(line)
                if lines.count(": heartbeat") == 2 and len(lines) < 1000:
                    assert time.monotonic() - t0 < 3
                    c.post(f"/v1/plans/{plan['id']}/cancel", headers=fauth)
        data = [json.loads(x[6:]) for x in lines if x.startswith("data: ")]
        assert [d["status"] for d in data] == ["queued", "cancelled"]
        assert data[-1]["final"] is True
    api.stop()


def test_kill_9_of_the_planning_process_redelivers_once(
    fapi: Any,
    fauth: dict[str, str],
    start_worker: Callable[..., Any],
    fenv: dict[str, str],
    fault_redis: EmbeddedRedis,
) -> None:
    worker = start_worker(queues=("planning",), env=fenv)
    with httpx.Client(base_url=fapi.url, timeout=10) as c:
        plan = c.post(
            "/v1/plans", json=scene("force", time_limit_s=6, seed=21), headers=fauth
        ).json()
        wait_for(lambda: status(c, fauth, plan["id"])["solution_count"] >= 2, 20, "2 solutions")
        before = status(c, fauth, plan["id"])["solution_count"]
        pool_child(worker).kill()  # SIGKILL mid-job
        done = final(c, fauth, plan["id"], 30)
        assert done["status"] == "succeeded", done
        assert done["attempts"] == 2 and done["worker_losses"] == 1
        sols = assert_solutions_intact(c, fauth, plan["id"])
        assert len(sols) >= before == len({json.dumps(s["points_mm"]) for s in sols[:before]})
        # the redelivered run continued the same budget instead of starting a fresh one
        assert done["progress"]["elapsed_s"] <= 6 + 1.5
    worker.stop()


def test_a_job_whose_worker_keeps_dying_fails_with_a_reason(
    fapi: Any,
    fauth: dict[str, str],
    start_worker: Callable[..., Any],
    fenv: dict[str, str],
    fault_redis: EmbeddedRedis,
) -> None:
    worker = start_worker(queues=("planning",), env=fenv)
    with httpx.Client(base_url=fapi.url, timeout=10) as c:
        plan = c.post(
            "/v1/plans", json=scene("force", time_limit_s=60, seed=8), headers=fauth
        ).json()
        for attempt in (1, 2, 3):

            def running(a: int = attempt) -> bool:
                return (
                    job_hash(fault_redis.url, plan["id"]).get("attempt") == str(a)
                    and status(c, fauth, plan["id"])["status"] == "running"
                )

            wait_for(
                running,
                30,
                f"attempt {attempt} running",
            )
            time.sleep(0.3)
            pool_child(worker).kill()
        done = final(c, fauth, plan["id"], 30)
        assert done["status"] == "failed" and "stopped unexpectedly 3 time(s)" in done["message"]
        assert done["worker_losses"] == 3
        assert_solutions_intact(c, fauth, plan["id"])
        # the worker itself survived and takes new work
        nxt = c.post(
            "/v1/plans", json=scene("force", time_limit_s=0.5, seed=2), headers=fauth
        ).json()
        assert final(c, fauth, nxt["id"], 30)["status"] == "succeeded"
    worker.stop()


def test_sigterm_hands_the_job_back_and_it_completes_elsewhere(
    fapi: Any,
    fauth: dict[str, str],
    start_worker: Callable[..., Any],
    fenv: dict[str, str],
    fault_redis: EmbeddedRedis,
) -> None:
    a = start_worker(queues=("planning",), env=fenv)
    b = start_worker(queues=("planning",), env=fenv)
    by_host = {a.extra["hostname"]: a, b.extra["hostname"]: b}
    with httpx.Client(base_url=fapi.url, timeout=10) as c:
        plan = c.post(
            "/v1/plans", json=scene("force", time_limit_s=5, seed=4), headers=fauth
        ).json()
        wait_for(lambda: status(c, fauth, plan["id"])["solution_count"] >= 1, 20, "a solution")
        first = by_host[job_hash(fault_redis.url, plan["id"])["worker"]]
        other = b if first is a else a
        t0 = time.monotonic()
        first.proc.send_signal(signal.SIGTERM)  # warm shutdown of the main process
        first.proc.wait(15)
        assert time.monotonic() - t0 < 10  # handed back, not waited out
        done = final(c, fauth, plan["id"], 30)
        assert done["status"] == "succeeded" and done["attempts"] == 2
        assert done["worker_losses"] == 0
        assert job_hash(fault_redis.url, plan["id"])["worker"] == other.extra["hostname"]
        assert_solutions_intact(c, fauth, plan["id"])
    other.stop()


def test_api_restart_while_following_sse_resumes_without_gap_or_duplicate(
    fapi: Any,
    fauth: dict[str, str],
    start_api: Callable[..., Any],
    start_worker: Callable[..., Any],
    fenv: dict[str, str],
    fault_redis: EmbeddedRedis,
) -> None:
    worker = start_worker(queues=("planning",), env=fenv)
    api = start_api("api.planning_app:create_app", env=fenv)
    with httpx.Client(timeout=10) as c:
        plan = c.post(
            api.url + "/v1/plans", json=scene("force", time_limit_s=4, seed=9), headers=fauth
        ).json()
        url = f"/v1/plans/{plan['id']}/events"
        seen: list[dict[str, str]] = []
        for ev in sse(c, api.url + url, fauth):
            seen.append(ev)
            if len(seen) >= 5:
                api.signal(signal.SIGKILL)  # the API dies under the client
                break
        api2 = start_api("api.planning_app:create_app", env=fenv)
        rest = list(sse(c, api2.url + url, {**fauth, "Last-Event-ID": seen[-1]["id"]}))
        ids = [e["id"] for e in seen + rest if e["event"] != "progress"]
        client = redis.Redis.from_url(fault_redis.url, decode_responses=True)
        stored = [eid for eid, _ in client.xrange(get_keys().plan_events(TENANT, plan["id"]))]  # type: ignore[union-attr]
        client.close()
        # every kept event once, in order (a finished job drops only its progress events)
        assert ids == stored and json.loads(rest[-1]["data"])["final"] is True
    api2.stop()
    worker.stop()


def test_redis_restart_mid_job_keeps_data_and_answers_503_while_down(
    fapi: Any,
    fauth: dict[str, str],
    start_worker: Callable[..., Any],
    fenv: dict[str, str],
    fault_redis: EmbeddedRedis,
) -> None:
    worker = start_worker(queues=("planning",), env=fenv)
    with httpx.Client(base_url=fapi.url, timeout=10) as c:
        done = c.post(
            "/v1/plans", json=scene("force", time_limit_s=0.5, seed=1), headers=fauth
        ).json()
        finished = final(c, fauth, done["id"], 20)
        sols_before = assert_solutions_intact(c, fauth, done["id"])
        running = c.post(
            "/v1/plans", json=scene("force", time_limit_s=6, seed=3), headers=fauth
        ).json()
        wait_for(lambda: status(c, fauth, running["id"])["solution_count"] >= 1, 20, "a solution")
        time.sleep(1.2)  # let everysec fsync what was written so far

        fault_redis.stop()
        r = c.get(f"/v1/plans/{done['id']}", headers=fauth)
        assert r.status_code == 503 and int(r.headers["retry-after"]) >= 1
        assert r.headers["content-type"].startswith("application/problem+json")
        assert c.get("/readyz").status_code == 503
        time.sleep(1.0)
        fault_redis.start()

        again = wait_for(
            lambda: (
                (x := c.get(f"/v1/plans/{done['id']}", headers=fauth)).status_code == 200
                and x.json()
            ),
            15,
            "API to answer again",
        )
        assert (
            again["status"] == finished["status"]
            and again["solution_count"] == finished["solution_count"]
        )
        assert assert_solutions_intact(c, fauth, done["id"]) == sols_before
        end = final(c, fauth, running["id"], 40)
        assert end["status"] in ("succeeded", "failed"), end
        assert end["solution_count"] >= 1
        assert_solutions_intact(c, fauth, running["id"])
    worker.stop()


def test_kill_9_of_the_whole_worker_is_reaped_and_resumed_elsewhere(
    fapi: Any,
    fauth: dict[str, str],
    start_worker: Callable[..., Any],
    fenv: dict[str, str],
    fault_redis: EmbeddedRedis,
) -> None:
    """Main process and pool child die together (machine loss): no prefork parent requeues the
    message, so a surviving worker's reaper must bring the job back (not the 1 h visibility
    timeout)."""
    doomed = start_worker(queues=("planning",), env=fenv)
    with httpx.Client(base_url=fapi.url, timeout=10) as c:
        plan = c.post(
            "/v1/plans", json=scene("force", time_limit_s=5, seed=13), headers=fauth
        ).json()
        wait_for(lambda: status(c, fauth, plan["id"])["solution_count"] >= 1, 20, "a solution")
        # Freeze the doomed worker first: a survivor takes seconds to start on a loaded machine,
        # and the 5 s job must not finish on the doomed worker meanwhile (CI saw that race).
        doomed.signal(signal.SIGSTOP)
        assert status(c, fauth, plan["id"])["status"] == "running"
        survivor = start_worker(queues=("planning",), env=fenv)
        doomed.signal(signal.SIGKILL)  # the whole process group at once
        done = final(c, fauth, plan["id"], 60)
        assert done["status"] == "succeeded", done
        assert done["worker_losses"] == 1 and done["attempts"] == 2
        assert job_hash(fault_redis.url, plan["id"])["worker"] == survivor.extra["hostname"]
        assert_solutions_intact(c, fauth, plan["id"])
    survivor.stop()


def test_a_job_stored_but_never_sent_to_the_broker_is_recovered(
    fapi: Any,
    fauth: dict[str, str],
    start_worker: Callable[..., Any],
    fenv: dict[str, str],
    fault_redis: EmbeddedRedis,
) -> None:
    """The API process dies right after the submit script stored the job (202 never sent or
    the Celery message never published): a worker's reaper sends it after the grace period."""
    from schemas.planning import PlanningProblem
    from services.stores.keys import new_id
    from services.stores.plans import PlanStore
    from worker.celery_app import UNENQUEUED_GRACE_S

    client = redis.Redis.from_url(fault_redis.url, decode_responses=True)
    problem = PlanningProblem.model_validate(
        {**scene("length", time_limit_s=0.5), "friction": None}
    )
    plan_id = new_id("plan")
    store = PlanStore(client)
    res = store.submit(
        TENANT,
        plan_id,
        problem_json=problem.model_dump_json(),
        objective="length",
        time_limit_s=0.5,
        body_sha256="x",
        anatomy_id=None,
        parameter_set=None,
        max_active=100,
        idempotency_key_sha256=None,
        idempotency_ttl_s=60,
    )
    assert res.outcome == "ok"
    # pretend the submit happened before the grace period
    member = f"{TENANT} {plan_id}"
    client.zadd(get_keys().unenqueued_plans(), {member: time.time() - UNENQUEUED_GRACE_S - 1})
    worker = start_worker(queues=("planning",), env=fenv)
    with httpx.Client(base_url=fapi.url, timeout=10) as c:
        done = final(c, fauth, plan_id, 30)
        assert done["status"] == "succeeded" and done["attempts"] == 1
    assert client.zscore(get_keys().unenqueued_plans(), member) is None
    client.close()
    worker.stop()


def test_a_running_job_whose_lease_lapsed_is_resent_while_workers_live(
    fapi: Any,
    fauth: dict[str, str],
    start_worker: Callable[..., Any],
    fenv: dict[str, str],
    fault_redis: EmbeddedRedis,
) -> None:
    """A job left ``running`` with nobody renewing its lease (its task ended while Redis was
    unreachable, so neither the final state nor the ack was recorded) is re-sent by a live
    worker's reaper and finishes, counted as one worker loss."""
    from schemas.planning import PlanningProblem
    from services.stores.keys import new_id
    from services.stores.plans import PlanStore

    client = redis.Redis.from_url(fault_redis.url, decode_responses=True)
    problem = PlanningProblem.model_validate(
        {**scene("length", time_limit_s=0.5), "friction": None}
    )
    plan_id = new_id("plan")
    store = PlanStore(client)
    store.submit(
        TENANT,
        plan_id,
        problem_json=problem.model_dump_json(),
        objective="length",
        time_limit_s=0.5,
        body_sha256="x",
        anatomy_id=None,
        parameter_set=None,
        max_active=100,
        idempotency_key_sha256=None,
        idempotency_ttl_s=60,
    )
    store.mark_enqueued(TENANT, plan_id)
    k = get_keys()
    client.hset(
        k.plan(TENANT, plan_id), mapping={"status": "running", "attempt": "1", "worker": "gone@x:1"}
    )
    client.sadd(k.running_jobs(), f"{TENANT} {plan_id}")
    worker = start_worker(queues=("planning",), env=fenv)
    with httpx.Client(base_url=fapi.url, timeout=10) as c:
        done = final(c, fauth, plan_id, 30)
        assert done["status"] == "succeeded" and done["worker_losses"] == 1
    assert not client.sismember(k.running_jobs(), f"{TENANT} {plan_id}")
    assert not client.exists(k.plan_lease(TENANT, plan_id))
    client.close()
    worker.stop()
