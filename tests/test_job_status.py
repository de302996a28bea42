"""Every response and every status event states the job's real state.

A plan is ``queued`` when POST answers; a queued plan or fit is ``cancelled`` by the cancel
call itself; a running one answers ``running`` with ``cancel_requested: true`` (and, for a
plan, a status event saying so) until its worker stops and writes ``cancelled``.

Plans run on the session's shared stack. The queued plan and the fits are written through
the stores without a broker message (the running fit is claimed as a worker would), so no
worker of the session can race the test; the fits' routes run in-process.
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

from tests.badinput.support import sphere_scene, sse

FINAL = ("succeeded", "no_solution", "failed", "cancelled")


@pytest.fixture
def auth(tenant: str, api_key: Callable[..., str]) -> dict[str, str]:
    return {
        "Authorization": "Bearer "
        + api_key(tenant, "plans:read,plans:write,models:read,models:write")
    }


def _wait(
    c: httpx.Client, url: str, auth: dict[str, str], ok: Callable[[dict[str, Any]], bool]
) -> dict[str, Any]:
    deadline = time.monotonic() + 60
    while True:
        body: dict[str, Any] = c.get(url, headers=auth).json()
        if ok(body):
            return body
        assert time.monotonic() < deadline, body
        time.sleep(0.05)


@pytest.mark.slow
def test_plan_responses_and_events_state_the_real_status(
    planning_service: Any, auth: dict[str, str], tenant: str, redis_url: str
) -> None:
    with httpx.Client(base_url=planning_service.api.url, timeout=30) as c:
        r = c.post("/v1/plans", json=sphere_scene("length", time_limit_s=60, seed=5), headers=auth)
        assert r.status_code == 202, r.text
        first = r.json()
        assert (first["status"], first["message"], first["done"]) == ("queued", "queued", False)
        assert first["cancel_requested"] is False and first["started_at"] is None
        url = f"/v1/plans/{first['id']}"
        running = _wait(c, url, auth, lambda b: b["status"] == "running")
        assert running["message"] == "attempt 1"  # the message moves with the status

        # a queued plan (stored without a broker message, so no worker of the session can
        # claim it) is cancelled by the cancel call itself
        from services.stores.keys import new_id
        from services.stores.plans import PlanStore

        store = PlanStore(redis.Redis.from_url(redis_url, decode_responses=True))
        queued_id = new_id("plan")
        assert store.submit(
            tenant, queued_id, problem_json=json.dumps(sphere_scene("length")), objective="length",
            time_limit_s=2.0, body_sha256="0" * 64, anatomy_id=None, parameter_set=None,
            max_active=100, idempotency_key_sha256=None, idempotency_ttl_s=60,
        ).outcome == "ok"  # fmt: skip
        r = c.post(f"/v1/plans/{queued_id}/cancel", headers=auth)
        assert r.status_code == 202
        assert (r.json()["status"], r.json()["done"], r.json()["cancel_requested"]) == (
            "cancelled",
            True,
            True,
        )
        events = list(sse(c, f"/v1/plans/{queued_id}/events", auth, timeout_s=10))
        assert [json.loads(e["data"]) for e in events] == [
            {"status": "queued", "message": "queued", "final": False, "cancel_requested": False},
            {
                "status": "cancelled",
                "message": "cancelled before the job started",
                "final": True,
                "cancel_requested": True,
            },
        ]

        # cancelling the running plan: `running` + cancel_requested until the worker stops
        r = c.post(url + "/cancel", headers=auth)
        assert r.status_code == 202
        asked = r.json()
        if asked["status"] == "running":  # (the worker may already have stopped)
            assert asked["cancel_requested"] is True and asked["done"] is False
            assert asked["message"] == "cancel requested; stopping"
        final = _wait(c, url, auth, lambda b: b["done"])
        assert final["status"] == "cancelled" and final["cancel_requested"] is True
        statuses = [
            json.loads(e["data"])
            for e in sse(c, url + "/events", auth, timeout_s=10)
            if e["event"] == "status"
        ]
        assert [(s["status"], s["cancel_requested"]) for s in statuses] == [
            ("queued", False),
            ("running", False),
            ("running", True),
            ("cancelled", True),
        ], statuses
        assert statuses[2]["message"] == "cancel requested; stopping"
        assert statuses[-1]["message"] == final["message"] and statuses[-1]["final"] is True


@pytest.fixture
def fitting(service_settings: None) -> Iterator[TestClient]:
    from api.fitting_app import create_app

    with TestClient(create_app()) as c:
        yield c


def _dataset(client: TestClient, auth: dict[str, str]) -> str:
    from schemas.fitting import DatasetIn, run_from_domain
    from services.fitting.synthetic import SynthConfig, simulate_dataset

    runs = simulate_dataset(SynthConfig(n_runs=4, seed=2))
    body = DatasetIn(name="status", runs=[run_from_domain(r) for r in runs])
    r = client.post(
        "/v1/datasets", json=body.model_dump(mode="json", exclude_none=True), headers=auth
    )
    assert r.status_code == 201, r.text
    return str(r.json()["id"])


def test_fit_responses_state_the_real_status(
    fitting: TestClient, auth: dict[str, str], tenant: str, redis_url: str
) -> None:
    from schemas.fitting import FitRequest
    from services.stores.datasets import FitJobStore

    request = {
        "dataset_id": _dataset(fitting, auth),
        "method": "force-single",
        "parameter_set_name": "st",
    }
    r = fitting.post("/v1/fits", json=request, headers=auth)
    assert r.status_code == 202, r.text
    assert (r.json()["status"], r.json()["done"], r.json()["cancel_requested"]) == (
        "queued",
        False,
        False,
    )

    # jobs created in the store only: no broker message, so only this test moves them
    store = FitJobStore(redis.Redis.from_url(redis_url, decode_responses=True))
    queued = store.create(tenant, FitRequest.model_validate(request), created_by="test")
    r = fitting.post(f"/v1/fits/{queued.id}/cancel", headers=auth)
    assert r.status_code == 200, r.text
    assert (r.json()["status"], r.json()["done"], r.json()["cancel_requested"]) == (
        "cancelled",
        True,
        True,
    )

    running = store.create(tenant, FitRequest.model_validate(request), created_by="test")
    outcome, attempt = store.start_attempt(tenant, running.id, max_attempts=3)
    assert outcome == "OK"
    r = fitting.post(f"/v1/fits/{running.id}/cancel", headers=auth)
    assert (r.json()["status"], r.json()["done"], r.json()["cancel_requested"]) == (
        "running",
        False,
        True,
    )
    got = fitting.get(f"/v1/fits/{running.id}", headers=auth).json()
    assert (got["status"], got["cancel_requested"]) == ("running", True)
    assert store.cancel_requested(tenant, running.id)  # what the worker polls
    assert store.finish(tenant, running.id, attempt, "cancelled") == "OK"
    got = fitting.get(f"/v1/fits/{running.id}", headers=auth).json()
    assert (got["status"], got["done"], got["cancel_requested"]) == ("cancelled", True, True)
