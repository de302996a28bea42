"""Planning API in-process (TestClient) against a private real Redis: validation, limits,
force profiles, audit, OpenAPI. No worker needed: jobs stay queued and are cancelled."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient

from api.planning_app import create_app
from api.problems import PROBLEM_BASE
from services.forcemodel.presets import get_preset
from services.settings import Settings
from tests.test_service_plans import scene


@pytest.fixture
def make_client(service_settings: None) -> Iterator[Callable[..., TestClient]]:
    clients: list[TestClient] = []

    def make(**overrides: Any) -> TestClient:
        c = TestClient(create_app(Settings(**overrides)), raise_server_exceptions=False)
        c.__enter__()
        clients.append(c)
        return c

    yield make
    for c in clients:
        c.__exit__(None, None, None)


@pytest.fixture
def auth(tenant: str, api_key: Callable[..., str]) -> dict[str, str]:
    return {"Authorization": "Bearer " + api_key(tenant)}


def test_openapi_lists_every_route(make_client: Callable[..., TestClient]) -> None:
    spec = make_client().get("/openapi.json").json()
    for path in (
        "/v1/anatomies",
        "/v1/anatomies/{anatomy_id}",
        "/v1/plans",
        "/v1/plans/{plan_id}",
        "/v1/plans/{plan_id}/solutions",
        "/v1/plans/{plan_id}/solutions/best",
        "/v1/plans/{plan_id}/events",
        "/v1/plans/{plan_id}/cancel",
        "/v1/force-profiles",
        "/v1/audit",
        "/healthz",
        "/readyz",
    ):
        assert path in spec["paths"], path


BAD_BODIES = [
    ({"time_limit_s": -1}, "body.time_limit_s"),
    ({"epsilon": -0.1}, "body.epsilon"),
    ({"needle": {"kappa_max_per_mm": 0}}, "body.needle.kappa_max_per_mm"),
    ({"surprise": 1}, "body.surprise"),
    ({"target": {"position_mm": [1, "a", 3]}}, "body.target.position_mm[1]"),
    ({"parameter_set": None}, "body"),
    ({"anatomy_id": "nope"}, "body"),
]


@pytest.mark.parametrize(("patch", "field"), BAD_BODIES)
def test_bad_plan_bodies_name_the_field(
    make_client: Callable[..., TestClient], auth: dict[str, str], patch: dict[str, Any], field: str
) -> None:
    c = make_client()
    r = c.post("/v1/plans", json={**scene("force"), **patch}, headers=auth)
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["type"] == PROBLEM_BASE + "validation-error"
    assert body["errors"][0]["field"] == field
    assert c.get("/v1/plans", headers=auth).json()["items"] == []


def test_semantic_and_limit_refusals(
    make_client: Callable[..., TestClient], auth: dict[str, str]
) -> None:
    c = make_client(max_time_limit_s=5.0, max_queued_jobs_per_tenant=1)
    inside = scene("length", spheres=[{"center_mm": [30, 30, 90], "radius_mm": 5}])
    r = c.post("/v1/plans", json=inside, headers=auth)
    assert r.status_code == 422 and r.json()["type"] == PROBLEM_BASE + "invalid-problem"
    assert "target" in r.json()["detail"]

    r = c.post("/v1/plans", json=scene("length", time_limit_s=6), headers=auth)
    assert r.status_code == 422 and r.json()["type"] == PROBLEM_BASE + "limit-exceeded"
    assert r.json()["errors"][0]["field"] == "body.time_limit_s"

    first = c.post("/v1/plans", json=scene("length", time_limit_s=5), headers=auth)
    assert first.status_code == 202
    r = c.post("/v1/plans", json=scene("length", time_limit_s=4), headers=auth)
    assert r.status_code == 429 and r.json()["type"] == PROBLEM_BASE + "too-many-jobs"
    assert r.headers["retry-after"].isdigit()
    c.post(f"/v1/plans/{first.json()['id']}/cancel", headers=auth)
    assert c.post("/v1/plans", json=scene("length", time_limit_s=4), headers=auth).status_code in (
        202,
        429,
    )

    r = c.get("/v1/plans", params={"after": "garbage!"}, headers=auth)
    assert r.status_code == 422
    r = c.get(f"/v1/plans/{first.json()['id']}/events", headers={**auth, "Last-Event-ID": "x"})
    assert r.status_code == 422


def test_force_profile_matches_closed_form(
    make_client: Callable[..., TestClient], auth: dict[str, str]
) -> None:
    c = make_client()
    # straight 40 mm then a 30 mm arc of curvature 0.01 /mm at the tip (single-parameter model)
    body = {
        "path": {
            "segments": [
                {"length_mm": 40, "curvature_per_mm": 0},
                {"length_mm": 30, "curvature_per_mm": 0.01},
            ]
        },
        "parameter_set": "force-single",
    }
    r = c.post("/v1/force-profiles", json=body, headers=auth)
    assert r.status_code == 200, r.text
    out = r.json()
    m = get_preset("force-single")
    mu, fc, fp, k, length = m.mu_rot, m.f_c_rot_mN_per_mm, m.pierce_force_rot_mN, 0.01, 30.0
    n_arc_base = -fc / k + (fp + fc / k) * math.exp(mu * k * length)  # docs/science.md, closed form
    assert out["max_normal_force_mN_per_mm"] == pytest.approx(k * n_arc_base, rel=1e-9)
    assert out["insertion_force_mN"] == pytest.approx(n_arc_base + mu * fc * 40.0, rel=1e-9)
    assert out["parameter_set"]["ref"] == "force-single/1"

    inline = {"path": body["path"], "friction": out["parameters"]}
    r2 = c.post("/v1/force-profiles", json=inline, headers=auth)
    assert r2.status_code == 200 and r2.json()["parameter_set"] is None
    assert r2.json()["max_normal_force_mN_per_mm"] == pytest.approx(
        out["max_normal_force_mN_per_mm"]
    )

    for bad in (
        {**body, "friction": out["parameters"]},
        {"path": body["path"]},
        {**body, "parameter_set": "nope"},
    ):
        r = c.post("/v1/force-profiles", json=bad, headers=auth)
        assert r.status_code == 422, r.text


def read_all(c: TestClient, headers: dict[str, str]) -> list[dict[str, Any]]:
    """Every audit entry visible to ``headers`` (pages over the shared trail)."""
    out: list[dict[str, Any]] = []
    params: dict[str, Any] = {"limit": 500}
    for _ in range(1000):
        page = c.get("/v1/audit", params=params, headers=headers).json()
        out += page["items"]
        if page["next_cursor"] is None:
            return out
        params["after"] = page["next_cursor"]
    raise AssertionError("audit paging did not end")


def test_audit_trail_is_admin_only_and_tenant_scoped(
    make_client: Callable[..., TestClient], tenant: str, api_key: Callable[..., str]
) -> None:
    c = make_client()
    writer = {"Authorization": "Bearer " + api_key(tenant, "plans:write,plans:read")}
    admin = {"Authorization": "Bearer " + api_key(tenant, "admin")}
    other_admin = {"Authorization": "Bearer " + api_key(tenant + "z", "admin")}
    plan = c.post("/v1/plans", json=scene("length", time_limit_s=1), headers=writer).json()
    c.post(f"/v1/plans/{plan['id']}/cancel", headers=writer)
    assert c.get("/v1/audit", headers=writer).status_code == 403
    entries = read_all(c, admin)
    mine = [(e["action"], e["resource"]) for e in entries]
    assert ("plan.create", plan["id"]) in mine and ("plan.cancel", plan["id"]) in mine
    assert all(e["tenant"] == tenant for e in entries)
    writer_key_id = (
        writer["Authorization"].split("_")[1] + "_" + writer["Authorization"].split("_")[2]
    )
    assert {e["actor"] for e in entries} == {writer_key_id}
    theirs = read_all(c, other_admin)
    assert all(e["tenant"] == tenant + "z" for e in theirs)
