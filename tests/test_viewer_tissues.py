"""The plan viewer's scene leaves tissue regions out: it draws obstacles and boundaries."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest
import redis
import trimesh
from fastapi.testclient import TestClient

from services.stores.anatomies import AnatomyStore
from tests.viewer_data import SeededPlan, anatomy_files, stl_bytes


@pytest.fixture
def client(service_settings: None) -> Iterator[TestClient]:
    from api.planning_app import create_app

    with TestClient(create_app()) as c:
        yield c


def test_the_viewer_scene_lists_no_tissue_region(
    client: TestClient, api_key: Callable[..., str], redis_client: redis.Redis, tenant: str
) -> None:
    auth = {"Authorization": "Bearer " + api_key(tenant)}
    nodule = trimesh.creation.icosphere(subdivisions=2, radius=4.0)
    nodule.apply_translation([30.0, 30.0, 80.0])
    files = [*anatomy_files(), ("nodule.stl", stl_bytes(nodule), "tissue", "nodule")]
    r = client.post(
        "/v1/anatomies",
        headers=auth,
        files=[("files", (n, d, "application/octet-stream")) for n, d, _, _ in files],
        data={"roles": [f[2] for f in files], "structures": [f[3] for f in files]},
    )
    assert r.status_code == 201, r.text
    assert r.json()["tissue_regions"] == [{"tissue": "nodule", "structures": ["nodule"]}]
    anatomy_id = str(r.json()["id"])
    assert AnatomyStore(redis_client, redis_client).set_status(tenant, anatomy_id, "ready")
    plan = SeededPlan(redis_client, tenant, anatomy_id)
    body = client.get(f"/v1/plans/{plan.id}/scene", headers=auth).json()
    assert {s["name"] for s in body["anatomy"]["structures"]} == {"vessel", "lung surface"}
