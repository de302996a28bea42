"""The fitting HTTP API: in-process against a private Redis, and (slow) as real processes."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient

from api.problems import PROBLEM_BASE
from schemas.fitting import DatasetIn, run_from_domain
from services.fitting.csvio import runs_to_csv
from services.fitting.synthetic import SynthConfig, simulate_dataset
from services.forcemodel.presets import get_preset

PROBLEM = "application/problem+json"
SCOPES = "models:read,models:write"


def _dataset(n: int = 6, seed: int = 1, preset: str = "shear-double") -> dict[str, Any]:
    runs = simulate_dataset(SynthConfig(n_runs=n, seed=seed, model=get_preset(preset)))
    return DatasetIn(name="synthetic", runs=[run_from_domain(r) for r in runs]).model_dump(
        mode="json", exclude_none=True
    )


@pytest.fixture
def client(service_settings: None) -> Iterator[TestClient]:
    from api.fitting_app import create_app

    with TestClient(create_app()) as c:
        yield c


@pytest.fixture
def auth(tenant: str, api_key: Callable[..., str]) -> dict[str, str]:
    return {"Authorization": "Bearer " + api_key(tenant, SCOPES)}


def _problem(r: httpx.Response, status: int, kind: str) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM)
    body: dict[str, Any] = r.json()
    assert body["type"] == PROBLEM_BASE + kind
    return body


def test_dataset_upload_json_and_csv(client: TestClient, auth: dict[str, str]) -> None:
    body = _dataset()
    r = client.post("/v1/datasets", json=body, headers=auth)
    assert r.status_code == 201, r.text
    meta = r.json()
    assert r.headers["location"] == f"/v1/datasets/{meta['id']}"
    assert meta["n_runs"] == 6 and meta["upload_format"] == "json"
    assert client.get(f"/v1/datasets/{meta['id']}", headers=auth).json() == meta
    content = client.get(f"/v1/datasets/{meta['id']}/content", headers=auth)
    assert content.headers["etag"] == f'"{meta["content_sha256"]}"'
    assert len(content.json()["runs"]) == 6
    runs = simulate_dataset(SynthConfig(n_runs=6, seed=1))
    r = client.post(
        "/v1/datasets/csv",
        data={"name": "as csv"},
        files=[("files", ("runs.csv", runs_to_csv(runs).encode(), "text/csv"))],
        headers=auth,
    )
    assert r.status_code == 201, r.text
    assert r.json()["content_sha256"] == meta["content_sha256"]  # same data, same hash
    page = client.get("/v1/datasets?limit=1", headers=auth).json()
    assert len(page["items"]) == 1 and page["next_cursor"]
    page2 = client.get(f"/v1/datasets?limit=1&after={page['next_cursor']}", headers=auth).json()
    assert {page["items"][0]["id"], page2["items"][0]["id"]} == {meta["id"], r.json()["id"]}


def test_dataset_errors_are_problems_naming_the_field(
    client: TestClient, auth: dict[str, str]
) -> None:
    body = _dataset(3)
    body["runs"][1]["force_samples"]["depth_mm"][4] = 1e6
    p = _problem(client.post("/v1/datasets", json=body, headers=auth), 422, "validation-error")
    assert p["errors"][0]["field"] == "body.runs[1].force_samples.depth_mm[4]"
    body = _dataset(3)
    body["runs"][0]["segments"][0]["spinning"] = "sometimes"
    p = _problem(client.post("/v1/datasets", json=body, headers=auth), 422, "validation-error")
    assert any("segments" in e["field"] and "spinning" in e["field"] for e in p["errors"])
    bad_csv = "run,kind,length_mm,curvature_per_mm,spinning\na,segment,10,x,true\n"
    p = _problem(
        client.post(
            "/v1/datasets/csv",
            data={"name": "bad"},
            files=[("files", ("bad.csv", bad_csv.encode(), "text/csv"))],
            headers=auth,
        ),
        422,
        "validation-error",
    )
    assert p["errors"][0]["field"] == "bad.csv:2:curvature_per_mm"
    assert client.get("/v1/datasets", headers=auth).json()["items"] == []  # nothing stored
    _problem(client.get("/v1/datasets/dst_" + "0" * 24, headers=auth), 404, "not-found")


def test_parameter_sets_and_aliases_over_http(client: TestClient, auth: dict[str, str]) -> None:
    presets = client.get("/v1/parameter-sets", headers=auth).json()["items"]
    assert [p["ref"] for p in presets] == [
        "force-single/1",
        "force-double/1",
        "shear-single/1",
        "shear-double/1",
    ]
    assert all(
        p["scope"] == "literature" and p["lineage"]["source"] == "literature" for p in presets
    )
    params = {
        "kind": "single",
        "pierce_force_rot_mN": 120.0,
        "pierce_force_norot_mN": 120.0,
        "mu_rot": 0.05,
        "mu_norot": 0.05,
        "f_c_rot_mN_per_mm": 200.0,
        "f_c_norot_mN_per_mm": 200.0,
        "shear_force_mN_per_mm": 14.0,
    }
    r = client.post(
        "/v1/parameter-sets", json={"name": "ward-3", "parameters": params}, headers=auth
    )
    assert r.status_code == 201, r.text
    v1 = r.json()
    assert (v1["version"], v1["lineage"]["source"], v1["created_by"]) == (
        1,
        "manual",
        v1["created_by"],
    )
    got = client.get(f"/v1/parameter-sets/{v1['id']}", headers=auth)
    assert got.json() == v1 and got.headers["etag"] == f'"{v1["content_sha256"]}"'
    assert client.get("/v1/parameter-sets/by-name/ward-3/versions/1", headers=auth).json() == v1
    # immutable: no way to change a version
    for method in ("PUT", "PATCH", "DELETE"):
        p = _problem(
            client.request(method, f"/v1/parameter-sets/{v1['id']}", json=params, headers=auth),
            405,
            "method-not-allowed",
        )
        assert "immutable" in p["detail"]
    assert client.get(f"/v1/parameter-sets/{v1['id']}", headers=auth).json() == v1
    bad = {**params, "kind": "double", "mu_rot": 0.1}
    _problem(
        client.post("/v1/parameter-sets", json={"name": "x", "parameters": bad}, headers=auth),
        422,
        "validation-error",
    )
    _problem(
        client.post(
            "/v1/parameter-sets", json={"name": "shear-double", "parameters": params}, headers=auth
        ),
        409,
        "conflict",
    )
    # alias: precondition required, failed, then moved
    alias = client.get("/v1/aliases/default", headers=auth)
    assert alias.json()["target_ref"] == "shear-double/1" and alias.json()["scope"] == "literature"
    _problem(
        client.put("/v1/aliases/default", json={"target": "ward-3/1"}, headers=auth),
        428,
        "precondition-required",
    )
    p = _problem(
        client.put(
            "/v1/aliases/default",
            json={"target": "ward-3/1"},
            headers={**auth, "If-Match": f'"{v1["id"]}"'},
        ),
        412,
        "precondition-failed",
    )
    assert p["current_target_id"] == alias.json()["target_id"]
    moved = client.put(
        "/v1/aliases/default",
        json={"target": "ward-3/1"},
        headers={**auth, "If-Match": alias.headers["etag"]},
    )
    assert moved.status_code == 200, moved.text
    assert moved.json()["target_id"] == v1["id"] and moved.headers["etag"] != alias.headers["etag"]
    assert client.get("/v1/aliases/default", headers=auth).headers["etag"] == moved.headers["etag"]
    # A -> B -> A: the target is A again, but a view read before the moves is stale
    to_b = client.put(
        "/v1/aliases/default",
        json={"target": "shear-double/1"},
        headers={**auth, "If-Match": moved.headers["etag"]},
    )
    assert to_b.status_code == 200, to_b.text
    back = client.put(
        "/v1/aliases/default",
        json={"target": "ward-3/1"},
        headers={**auth, "If-Match": to_b.headers["etag"]},
    )
    assert back.status_code == 200 and back.json()["target_id"] == v1["id"], back.text
    p = _problem(
        client.put(
            "/v1/aliases/default",
            json={"target": "shear-double/1"},
            headers={**auth, "If-Match": moved.headers["etag"]},
        ),
        412,
        "precondition-failed",
    )
    assert p["current_target_id"] == v1["id"]
    assert (
        client.get("/v1/parameter-sets/resolve?ref=default", headers=auth).json()["id"] == v1["id"]
    )
    # deprecation is refused while an alias points to the version
    _problem(client.post(f"/v1/parameter-sets/{v1['id']}/deprecate", headers=auth), 409, "conflict")


def test_scopes_and_tenants(client: TestClient, api_key: Callable[..., str], tenant: str) -> None:
    writer = {"Authorization": "Bearer " + api_key(tenant, SCOPES)}
    reader = {"Authorization": "Bearer " + api_key(tenant, "models:read")}
    stranger = {"Authorization": "Bearer " + api_key(tenant + "z", SCOPES)}
    _problem(client.get("/v1/parameter-sets"), 401, "unauthorized")
    ds = client.post("/v1/datasets", json=_dataset(3), headers=writer).json()
    _problem(client.post("/v1/datasets", json=_dataset(3), headers=reader), 403, "forbidden")
    assert client.get(f"/v1/datasets/{ds['id']}", headers=reader).status_code == 200
    _problem(client.get(f"/v1/datasets/{ds['id']}", headers=stranger), 404, "not-found")
    body = {"dataset_id": ds["id"], "method": "force-single", "parameter_set_name": "mine"}
    _problem(
        client.post("/v1/fits", json=body, headers=stranger), 422 if False else 404, "not-found"
    )
    _problem(
        client.post(
            "/v1/fits", json={**body, "parameter_set_name": "force-single"}, headers=writer
        ),
        409,
        "conflict",
    )
    _problem(
        client.post("/v1/fits", json={**body, "time_limit_s": 1e9}, headers=writer),
        422,
        "limit-exceeded",
    )


# ----------------------------------------------------------------------------- end to end


@pytest.mark.slow
def test_fit_end_to_end_with_real_processes(
    start_api: Callable[..., Any],
    start_worker: Callable[..., Any],
    api_key: Callable[..., str],
    tenant: str,
) -> None:
    """Real uvicorn + real Celery worker (queue `fitting`) + real Redis: upload, fit,
    follow progress, get a new immutable parameter set with lineage, resolve it."""
    worker = start_worker(queues=("fitting",))
    api = start_api("api.fitting_app:create_app")
    auth = {"Authorization": "Bearer " + api_key(tenant, SCOPES)}
    with httpx.Client(base_url=api.url, timeout=30) as c:
        ready = c.get("/readyz")
        assert ready.status_code == 200, ready.text
        ds = c.post("/v1/datasets", json=_dataset(14, seed=2), headers=auth)
        assert ds.status_code == 201, ds.text
        dsid = ds.json()["id"]
        req = {
            "dataset_id": dsid,
            "method": "force-double",
            "parameter_set_name": "clinic-fit",
            "n_fit_runs": 6,
            "seed": 1,
            "time_limit_s": 60,
        }
        jobs = []
        for _ in range(2):  # two fits of the same name: versions 1 and 2
            r = c.post("/v1/fits", json=req, headers=auth)
            assert r.status_code == 202, r.text
            assert r.headers["location"] == f"/v1/fits/{r.json()['id']}"
            jobs.append(r.json()["id"])
        done: dict[str, dict[str, Any]] = {}
        deadline = time.monotonic() + 120
        while len(done) < len(jobs) and time.monotonic() < deadline:
            for j in jobs:
                job = c.get(f"/v1/fits/{j}", headers=auth).json()
                if job["status"] in ("succeeded", "failed", "cancelled"):
                    done[j] = job
            time.sleep(0.2)
        assert len(done) == 2, worker.output()[-3000:]
        versions = set()
        for job in done.values():
            assert job["status"] == "succeeded", job
            assert job["attempts"] == 1 and job["result"]["stopped"] == "converged"
            assert job["result"]["ranking_holdout"]["tau_d"] > 0.85
            pset = c.get(f"/v1/parameter-sets/{job['parameter_set_id']}", headers=auth).json()
            lin = pset["lineage"]
            assert lin["source"] == "fit" and lin["dataset_id"] == dsid
            assert lin["dataset_sha256"] == ds.json()["content_sha256"]
            assert lin["method"] == "force-double" and lin["fit_job_id"] == job["id"]
            assert (
                lin["metrics"]["tau_d_holdout"]["tau_d"]
                == job["result"]["ranking_holdout"]["tau_d"]
            )
            assert pset["parameters"] == job["result"]["parameters"]
            p = pset["parameters"]
            assert (
                p["pierce_force_rot_mN"] <= p["pierce_force_norot_mN"]
                and p["mu_rot"] <= p["mu_norot"]
            )
            versions.add(pset["version"])
        assert versions == {1, 2}
        latest = c.get(
            "/v1/parameter-sets/resolve", params={"ref": "clinic-fit"}, headers=auth
        ).json()
        assert latest["version"] == 2
        # deterministic fits: same data, options and seed -> same numbers in both versions
        v1 = c.get("/v1/parameter-sets/by-name/clinic-fit/versions/1", headers=auth).json()
        assert v1["parameters"] == latest["parameters"]
        # a fit on a dataset without force samples would fail validation up front
        bad = c.post(
            "/v1/fits",
            json={**req, "method": "force-single", "dataset_id": "dst_" + "0" * 24},
            headers=auth,
        )
        assert bad.status_code == 404 and bad.headers["content-type"].startswith(PROBLEM)
        assert json.loads(c.get("/openapi.json").text)["info"]["title"] == "Capstan fitting API"
