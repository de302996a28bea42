"""Planning service end to end: real Redis, real uvicorn and Celery worker processes."""

from __future__ import annotations

import itertools
import json
import time
from collections.abc import Callable
from typing import Any

import httpx
import pytest

from api.problems import PROBLEM_BASE
from tests.badinput.support import sphere_scene, sse

pytestmark = pytest.mark.slow

PROBLEM_JSON = "application/problem+json"


scene = sphere_scene  # the shared scene of tests/badinput/support.py


@pytest.fixture(scope="module")
def svc(planning_service: Any) -> Any:
    return planning_service


@pytest.fixture
def auth(tenant: str, api_key: Callable[..., str]) -> dict[str, str]:
    return {"Authorization": "Bearer " + api_key(tenant)}


def wait_final(
    client: httpx.Client, url: str, headers: dict[str, str], timeout_s: float
) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        body = client.get(url, headers=headers).json()
        if body["status"] in ("succeeded", "no_solution", "failed", "cancelled"):
            return body
        time.sleep(0.05)
    raise AssertionError(f"not final after {timeout_s}s: {body}")


@pytest.mark.parametrize("objective", ["force", "length"])
def test_plan_sse_to_final(svc: Any, auth: dict[str, str], objective: str) -> None:
    with httpx.Client(base_url=svc.api.url) as c:
        t0 = time.monotonic()
        r = c.post("/v1/plans", json=scene(objective), headers=auth)
        assert r.status_code == 202, r.text
        plan = r.json()
        assert r.headers["location"] == f"/v1/plans/{plan['id']}"
        if objective == "force":
            ps = plan["parameter_set"]
            assert ps["ref"] == "shear-double/1" and ps["requested"] == "default"
        events = list(sse(c, f"/v1/plans/{plan['id']}/events", auth))
        elapsed = time.monotonic() - t0
        kinds = [e["event"] for e in events]
        assert kinds[0] == "status" and kinds[-1] == "status"
        final = json.loads(events[-1]["data"])
        assert final["final"] is True and final["status"] == "succeeded"
        sols = [json.loads(e["data"]) for e in events if e["event"] == "solution"]
        assert sols and "progress" in kinds
        # strictly improving, numbered 0..n-1, event ids strictly increasing
        key = "max_normal_force_mN_per_mm" if objective == "force" else "length_mm"
        costs = [s["cost"][key] for s in sols]
        assert all(b < a for a, b in itertools.pairwise(costs))
        assert [s["index"] for s in sols] == list(range(len(sols)))
        ids = [tuple(map(int, e["id"].split("-"))) for e in events]
        assert ids == sorted(set(ids))
        assert elapsed < 2.0 + 4.0

        status = c.get(f"/v1/plans/{plan['id']}", headers=auth).json()
        assert status["status"] == "succeeded" and status["solution_count"] == len(sols)
        assert status["progress"]["solution_count"] == len(sols)
        assert status["best"][key] == pytest.approx(costs[-1])
        best = c.get(f"/v1/plans/{plan['id']}/solutions/best", headers=auth).json()
        assert best == sols[-1]

        # cursor pagination returns the same solutions in order, no gaps or repeats
        got: list[dict[str, Any]] = []
        cursor = None
        while True:
            params: dict[str, Any] = {"limit": 1}
            if cursor:
                params["after"] = cursor
            page = c.get(f"/v1/plans/{plan['id']}/solutions", params=params, headers=auth).json()
            got += page["items"]
            cursor = page["next_cursor"]
            if cursor is None:
                break
        assert got == sols

        # resume from the middle with Last-Event-ID: exactly the tail, no gap, no duplicate
        # (the job has finished, so its progress events are no longer kept)
        mid = len(events) // 2
        tail = list(
            sse(c, f"/v1/plans/{plan['id']}/events", {**auth, "Last-Event-ID": events[mid]["id"]})
        )
        kept = [e for e in events[mid + 1 :] if e["event"] != "progress"]
        assert tail == kept
        # resuming after the final event ends at once
        assert (
            list(
                sse(
                    c, f"/v1/plans/{plan['id']}/events", {**auth, "Last-Event-ID": events[-1]["id"]}
                )
            )
            == []
        )


def test_time_limit_and_cancel(svc: Any, auth: dict[str, str]) -> None:
    with httpx.Client(base_url=svc.api.url) as c:
        # time limit honoured: final within time_limit + 2 s of submission
        t0 = time.monotonic()
        plan = c.post(
            "/v1/plans", json=scene("force", time_limit_s=1.5, seed=11), headers=auth
        ).json()
        final = wait_final(c, f"/v1/plans/{plan['id']}", auth, 10)
        assert time.monotonic() - t0 <= 1.5 + 2.0
        assert final["finished_at"] - final["created_at"] <= 1.5 + 2.0

        # cancel: stops within 1 s, keeps solutions
        plan = c.post(
            "/v1/plans", json=scene("force", time_limit_s=60, seed=5), headers=auth
        ).json()
        url = f"/v1/plans/{plan['id']}"
        deadline = time.monotonic() + 20
        while c.get(url, headers=auth).json()["solution_count"] == 0:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        t_cancel = time.monotonic()
        r = c.post(url + "/cancel", headers=auth)
        assert r.status_code == 202 and r.json()["cancel_requested"] is True
        final = wait_final(c, url, auth, 5)
        assert time.monotonic() - t_cancel <= 1.0
        assert final["status"] == "cancelled" and final["solution_count"] >= 1
        sols = c.get(url + "/solutions", headers=auth).json()["items"]
        assert len(sols) == final["solution_count"]
        assert c.post(url + "/cancel", headers=auth).status_code == 202  # idempotent


def test_idempotent_submission(svc: Any, auth: dict[str, str]) -> None:
    with httpx.Client(base_url=svc.api.url) as c:
        h = {**auth, "Idempotency-Key": "order-42"}
        a = c.post("/v1/plans", json=scene("length", time_limit_s=0.5), headers=h)
        b = c.post("/v1/plans", json=scene("length", time_limit_s=0.5), headers=h)
        assert a.status_code == b.status_code == 202
        assert a.json()["id"] == b.json()["id"] and b.headers["idempotent-replayed"] == "true"
        other = c.post("/v1/plans", json=scene("length", time_limit_s=0.7), headers=h)
        assert other.status_code == 422
        assert other.json()["type"] == PROBLEM_BASE + "idempotency-key-reused"
        listed = c.get("/v1/plans", headers=auth).json()["items"]
        assert [p["id"] for p in listed] == [a.json()["id"]]


def test_unknown_ids_and_bad_parameter_sets(
    svc: Any, auth: dict[str, str], tenant: str, api_key: Callable[..., str], redis_url: str
) -> None:
    with httpx.Client(base_url=svc.api.url) as c:
        for path in (
            "/v1/plans/pln_000000000000000000000000",
            "/v1/plans/not-an-id",
            "/v1/plans/pln_000000000000000000000000/solutions",
            "/v1/plans/pln_000000000000000000000000/events",
            "/v1/anatomies/ana_000000000000000000000000",
        ):
            r = c.get(path, headers=auth)
            assert r.status_code == 404, path
            assert r.headers["content-type"].startswith(PROBLEM_JSON)
            assert r.json()["type"] == PROBLEM_BASE + "not-found"
        r = c.post("/v1/plans/pln_000000000000000000000000/cancel", headers=auth)
        assert r.status_code == 404

        # another tenant's plan is simply not found
        mine = c.post("/v1/plans", json=scene("length", time_limit_s=0.3), headers=auth).json()
        other = {"Authorization": "Bearer " + api_key(tenant + "x")}
        assert c.get(f"/v1/plans/{mine['id']}", headers=other).status_code == 404

        r = c.post("/v1/plans", json=scene(parameter_set="no-such-set"), headers=auth)
        assert (
            r.status_code == 422 and r.json()["type"] == PROBLEM_BASE + "parameter-set-not-usable"
        )

        dep = _deprecated_set(redis_url, tenant)
        r = c.post("/v1/plans", json=scene(parameter_set=dep), headers=auth)
        assert r.status_code == 422, r.text
        assert r.json()["type"] == PROBLEM_BASE + "parameter-set-not-usable"
        assert "deprecated" in r.json()["detail"]
        # the live version of the same name still works
        r = c.post(
            "/v1/plans", json=scene(parameter_set="clinic-a/2", time_limit_s=0.3), headers=auth
        )
        assert r.status_code == 202, r.text
        assert r.json()["parameter_set"]["version"] == 2


def _deprecated_set(redis_url: str, tenant: str) -> str:
    """clinic-a/1 deprecated, clinic-a/2 live; returns the deprecated one's ID."""
    import redis as redis_lib

    from services.forcemodel.presets import get_preset
    from services.stores.parameter_sets import Lineage, ParameterSetRegistry

    reg = ParameterSetRegistry(redis_lib.Redis.from_url(redis_url, decode_responses=True))
    model = get_preset("shear-double")
    v1 = reg.create(tenant, "clinic-a", model, Lineage(source="manual"), created_by="test")
    reg.create(tenant, "clinic-a", model, Lineage(source="manual"), created_by="test")
    reg.deprecate(tenant, v1.id, actor="test", reason="bad calibration")
    return v1.id
