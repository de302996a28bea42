"""Viewer routes in-process (real Redis): pages, bundle, plan scene, display meshes."""

from __future__ import annotations

import hashlib
import io
import json
import re
from collections.abc import Callable, Iterator
from pathlib import Path
from urllib.parse import quote

import numpy as np
import pytest
import redis
import trimesh
from fastapi.testclient import TestClient

from api.routers.viewer import MANIFEST, STATIC_DIR
from services.stores.anatomies import AnatomyStore
from tests.viewer_data import SeededPlan, anatomy_files, problem, sample_solutions

VIEWER_SRC = Path(__file__).resolve().parents[1] / "viewer"


def load_stl(data: bytes) -> trimesh.Trimesh:
    mesh = trimesh.load(io.BytesIO(data), file_type="stl")
    assert isinstance(mesh, trimesh.Trimesh)
    return mesh


@pytest.fixture
def client(service_settings: None) -> Iterator[TestClient]:
    from api.planning_app import create_app

    with TestClient(create_app()) as c:
        yield c


@pytest.fixture
def auth(tenant: str, api_key: Callable[..., str]) -> dict[str, str]:
    return {"Authorization": "Bearer " + api_key(tenant)}


def source_hash() -> str:
    """Same digest as viewer/vite.config.ts sourceHash()."""
    root = VIEWER_SRC
    inputs = sorted(
        [p.relative_to(root).as_posix() for p in (root / "src").rglob("*") if p.is_file()]
        + ["package-lock.json", "vite.config.ts"]
    )
    h = hashlib.sha256()
    for rel in inputs:
        h.update(rel.encode() + b"\0" + (root / rel).read_bytes() + b"\0")
    return h.hexdigest()


def test_committed_bundle_is_built_from_the_committed_sources() -> None:
    recorded = (STATIC_DIR / "source-hash.txt").read_text().strip()
    assert recorded == source_hash(), (
        "api/static/viewer is stale: cd viewer && npm ci && npm run build"
    )
    entry = json.loads(MANIFEST.read_text())["src/main.ts"]
    assert (STATIC_DIR / entry["file"]).is_file()
    assert all((STATIC_DIR / c).is_file() for c in entry["css"])


def test_plan_page_shell_and_assets(client: TestClient) -> None:
    plan_id = "pln_" + "a" * 24
    r = client.get(f"/v1/plans/{plan_id}/viewer")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/html")
    csp = r.headers["content-security-policy"]
    assert "script-src 'self'" in csp and "unsafe-inline" not in csp
    assert f'data-plan-id="{plan_id}"' in r.text
    # Asset links are relative to the page and resolve to served files of the right type.
    srcs = re.findall(r'(?:src|href)="(\.\./[^"]+)"', r.text)
    assert any(s.endswith(".js") for s in srcs) and any(s.endswith(".css") for s in srcs)
    for rel in srcs:
        url = f"/v1/plans/{plan_id}/" + rel  # base of /v1/plans/ID/viewer
        parts: list[str] = []
        for seg in url.split("/"):
            if seg == "..":
                parts.pop()
            else:
                parts.append(seg)
        a = client.get("/".join(parts))
        assert a.status_code == 200, rel
        kind = "javascript" if rel.endswith(".js") else "css"
        assert kind in a.headers["content-type"]
        assert "immutable" in a.headers["cache-control"]
    f = client.get("/v1/force-profiles/viewer")
    assert f.status_code == 200 and 'data-page="force-profile"' in f.text
    assert re.search(r'src="\.\./viewer/assets/main-[^"]+\.js"', f.text)


@pytest.mark.parametrize(
    "path",
    [
        "/v1/plans/not-a-plan/viewer",
        "/v1/viewer/assets/nope.js",
        "/v1/viewer/assets/..%2F..%2Frouters%2Fviewer.py",
        "/v1/viewer/assets/.hidden",
    ],
)
def test_unknown_pages_and_assets_are_404_problems(client: TestClient, path: str) -> None:
    r = client.get(path)
    assert r.status_code == 404
    assert r.headers["content-type"].startswith("application/problem+json")


def _upload(
    client: TestClient, auth: dict[str, str], redis_client: redis.Redis, tenant: str
) -> str:
    files = anatomy_files()
    r = client.post(
        "/v1/anatomies",
        headers=auth,
        files=[("files", (n, d, "application/octet-stream")) for n, d, _, _ in files],
        data={"roles": [f[2] for f in files], "structures": [f[3] for f in files]},
    )
    assert r.status_code == 201, r.text
    anatomy_id = str(r.json()["id"])
    assert AnatomyStore(redis_client, redis_client).set_status(tenant, anatomy_id, "ready")
    return anatomy_id


def test_scene_of_a_plan(
    client: TestClient,
    auth: dict[str, str],
    redis_client: redis.Redis,
    tenant: str,
    api_key: Callable[..., str],
) -> None:
    anatomy_id = _upload(client, auth, redis_client, tenant)
    plan = SeededPlan(redis_client, tenant, anatomy_id)
    assert client.get(f"/v1/plans/{plan.id}/scene").status_code == 401
    r = client.get(f"/v1/plans/{plan.id}/scene", headers=auth)
    assert r.status_code == 200, r.text
    body = r.json()
    prob = problem()
    assert body["workspace"]["max_mm"] == list(prob.workspace.max_mm)
    assert body["spheres"][0]["radius_mm"] == prob.spheres[0].radius_mm
    assert body["target"]["position_mm"] == list(prob.target.position_mm)
    assert prob.friction is not None
    assert body["shear_force_mN_per_mm"] == prob.friction.shear_force_mN_per_mm
    names = {s["name"]: s for s in body["anatomy"]["structures"]}
    assert set(names) == {"vessel", "lung surface"}
    assert names["lung surface"]["mesh"] == f"/v1/anatomies/{anatomy_id}/meshes/lung%20surface"
    # Another hospital's key does not see it.
    other = {"Authorization": "Bearer " + api_key("t" + tenant[1:][::-1])}
    assert client.get(f"/v1/plans/{plan.id}/scene", headers=other).status_code == 404


def test_display_meshes(
    client: TestClient, auth: dict[str, str], redis_client: redis.Redis, tenant: str
) -> None:
    anatomy_id = _upload(client, auth, redis_client, tenant)
    uploaded = {s: load_stl(d) for _, d, _, s in anatomy_files()}
    for name, original in uploaded.items():
        r = client.get(f"/v1/anatomies/{anatomy_id}/meshes/{quote(name, safe='')}", headers=auth)
        assert r.status_code == 200, r.text
        assert r.headers["content-type"] == "model/stl"
        got = load_stl(r.content)
        assert len(got.faces) == len(original.faces) == int(r.headers["x-capstan-triangles"])
        assert r.headers["x-capstan-simplified"] == "false"
        assert np.allclose(got.bounds, original.bounds, atol=1e-4)
        again = client.get(
            f"/v1/anatomies/{anatomy_id}/meshes/{quote(name, safe='')}",
            headers={**auth, "If-None-Match": r.headers["etag"]},
        )
        assert again.status_code == 304
    vessel = uploaded["vessel"]
    r = client.get(f"/v1/anatomies/{anatomy_id}/meshes/vessel?max_triangles=100", headers=auth)
    assert r.status_code == 200
    small = load_stl(r.content)
    assert r.headers["x-capstan-simplified"] == "true"
    assert 0 < len(small.faces) <= 100 < len(vessel.faces)
    assert np.all(small.bounds[0] >= vessel.bounds[0] - 1e-6)
    assert np.all(small.bounds[1] <= vessel.bounds[1] + 1e-6)
    assert client.get(f"/v1/anatomies/{anatomy_id}/meshes/liver", headers=auth).status_code == 404
    assert client.get(f"/v1/anatomies/{anatomy_id}/meshes/vessel").status_code == 401


def test_solutions_for_the_page_round_trip(
    client: TestClient, auth: dict[str, str], redis_client: redis.Redis, tenant: str
) -> None:
    """The stored sample solutions are what the page reads (schema-valid, in order)."""
    plan = SeededPlan(redis_client, tenant, None)
    sols = sample_solutions()
    for s in sols:
        plan.add(s)
    r = client.get(f"/v1/plans/{plan.id}/solutions", headers=auth)
    assert r.status_code == 200
    items = r.json()["items"]
    assert [i["index"] for i in items] == [0, 1, 2]
    assert items[2]["cost"]["max_normal_force_mN_per_mm"] == sols[2].cost.max_normal_force_mN_per_mm
