"""Bounded preparation and upload memory: the sphere cap (422 naming the field and the
setting, nothing stored), the preparation budget (a job ends before searching), the mesh-parse
gate of an API process (parses never overlap past its size; a full queue is 503 + Retry-After),
and the plan request's containment pre-check read from the artefact the preparing worker
stored (no mesh parse in the API) with the parse as the fallback for anatomies without one.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
import redis
import trimesh
from fastapi.testclient import TestClient

import services.anatomy.ingest as ingest
from services.anatomy.containment import ContainmentFormatError, ContainmentIndex
from services.anatomy.ingest import Anatomy, load_mesh
from services.settings import get_settings
from services.stores.keys import RedisKeys

OBSTACLE = trimesh.creation.box(
    extents=(20, 20, 20), transform=trimesh.transformations.translation_matrix((30, 30, 50))
)
BOUNDARY = trimesh.creation.box(
    extents=(50, 50, 90), transform=trimesh.transformations.translation_matrix((30, 30, 50))
)


def _stl(mesh: trimesh.Trimesh) -> bytes:
    data = mesh.export(file_type="stl")
    assert isinstance(data, bytes)
    return data


def _scene(target: list[float], **extra: Any) -> dict[str, Any]:
    return {
        "workspace": {"min_mm": [0, 0, 0], "max_mm": [60, 60, 100]},
        "target": {"position_mm": target},
        "insertion": {"position_mm": [30, 30, 8], "max_angle_deg": 45},
        "objective": "length",
        "time_limit_s": 1,
        "seed": 1,
        **extra,
    }


def _upload(c: TestClient, headers: dict[str, str]) -> Any:
    return c.post(
        "/v1/anatomies",
        headers=headers,
        files=[
            ("files", ("wall.stl", _stl(OBSTACLE), "model/stl")),
            ("files", ("pleura.stl", _stl(BOUNDARY), "model/stl")),
        ],
        data={"roles": ["obstacle", "boundary"], "structures": ["wall", "pleura"]},
    )


@pytest.fixture
def make_client(
    service_settings: None, monkeypatch: pytest.MonkeyPatch
) -> Iterator[Callable[..., TestClient]]:
    """An in-process planning API with the given CAPSTAN_* settings."""
    from api.planning_app import create_app

    opened: list[TestClient] = []

    def make(**env: str) -> TestClient:
        for k, v in env.items():
            monkeypatch.setenv(f"CAPSTAN_{k.upper()}", v)
        get_settings.cache_clear()
        c = TestClient(create_app())
        c.__enter__()
        opened.append(c)
        return c

    yield make
    for c in opened:
        c.__exit__(None, None, None)


def test_sphere_cap_is_a_422_naming_the_field_and_the_setting_and_stores_nothing(
    make_client: Callable[..., TestClient],
    tenant: str,
    api_key: Callable[..., str],
    redis_client: redis.Redis,
) -> None:
    c = make_client(max_spheres="3")
    headers = {"Authorization": f"Bearer {api_key(tenant)}"}
    spheres = [{"center_mm": [10 + 10 * i, 30, 50], "radius_mm": 2.0} for i in range(4)]
    r = c.post("/v1/plans", json=_scene([30, 30, 92], spheres=spheres), headers=headers)
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    problem = r.json()
    assert problem["errors"][0]["field"] == "body.spheres"
    assert "CAPSTAN_MAX_SPHERES" in problem["detail"] and "got 4" in problem["detail"]
    assert redis_client.keys(f"*{tenant}*") == []
    ok = c.post("/v1/plans", json=_scene([30, 30, 92], spheres=spheres[:3]), headers=headers)
    assert ok.status_code == 202, ok.text


def test_a_preparation_over_its_budget_ends_the_job_before_the_search() -> None:
    from schemas.planning import PlanningProblem
    from services.planning.anytime import PreparationOverrunError, run_anytime

    problem = PlanningProblem.model_validate(
        _scene([30, 30, 92], spheres=[{"center_mm": [30, 30, 50], "radius_mm": 4.0}])
    )
    found: list[object] = []
    with pytest.raises(PreparationOverrunError) as err:
        run_anytime(problem, on_solution=found.append, preparation_budget_s=1e-9)
    assert "more than the budget" in err.value.message and found == []


def test_the_containment_artefact_answers_as_the_parsed_anatomy() -> None:
    structures = [
        load_mesh(
            _stl(OBSTACLE), "wall.stl", role="obstacle", structure="wall", max_triangles=1000
        ),
        load_mesh(
            _stl(BOUNDARY), "pleura.stl", role="boundary", structure="pleura", max_triangles=1000
        ),
    ]
    index = ContainmentIndex.from_bytes(
        ContainmentIndex.from_anatomy(Anatomy.from_structures(structures)).to_bytes()
    )
    rng = np.random.default_rng(5)
    points = rng.uniform([0, 0, 0], [60, 60, 100], size=(200, 3))
    # independent expectation: both meshes are axis-aligned boxes
    in_wall = np.all((points > [20, 20, 40]) & (points < [40, 40, 60]), axis=1)
    in_pleura = np.all((points > [5, 5, 5]) & (points < [55, 55, 95]), axis=1)
    for p, w, b in zip(points, in_wall, in_pleura, strict=True):
        msg = index.target_problem(p.tolist())
        assert (msg is None) == (b and not w), (p, msg)
    with pytest.raises(ContainmentFormatError):
        ContainmentIndex.from_bytes(b"not an npz")


class _Overlap:
    """Counts mesh parses running at the same time in this process."""

    def __init__(self, real: Callable[..., Any]) -> None:
        self.real = real
        self.lock = threading.Lock()
        self.now = 0
        self.most = 0
        self.calls = 0

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        with self.lock:
            self.now += 1
            self.calls += 1
            self.most = max(self.most, self.now)
        try:
            time.sleep(0.05)  # widen the window in which an unbounded parse would overlap
            return self.real(*args, **kwargs)
        finally:
            with self.lock:
                self.now -= 1


def test_parses_never_overlap_past_the_gate_and_a_full_queue_is_503(
    make_client: Callable[..., TestClient],
    tenant: str,
    api_key: Callable[..., str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from api.parse_gate import ParseGate

    c = make_client(mesh_parse_concurrency="1", mesh_parse_queue="8")
    headers = {"Authorization": f"Bearer {api_key(tenant)}"}
    counter = _Overlap(ingest.load_mesh)
    monkeypatch.setattr(ingest, "load_mesh", counter)
    codes: list[int] = []
    threads = [
        threading.Thread(target=lambda: codes.append(_upload(c, headers).status_code))
        for _ in range(4)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert codes == [201] * 4
    assert counter.calls == 8 and counter.most == 1

    # no slot and no room to wait: 503 + Retry-After, nothing stored
    gate = c.app.state.parse_gate  # type: ignore[attr-defined]
    assert isinstance(gate, ParseGate)
    gate.queue = 0
    before = c.get("/v1/anatomies", headers=headers).json()["items"]
    with gate.hold():
        r = _upload(c, headers)
    assert r.status_code == 503, r.text
    assert r.headers["retry-after"] == "2" and "CAPSTAN_MESH_PARSE_QUEUE" in r.json()["detail"]
    assert c.get("/v1/anatomies", headers=headers).json()["items"] == before
    gate.queue = 8
    assert _upload(c, headers).status_code == 201


def _ready(c: TestClient, headers: dict[str, str], anatomy_id: str) -> None:
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline:
        status = c.get(f"/v1/anatomies/{anatomy_id}", headers=headers).json()["status"]
        if status != "processing":
            assert status == "ready"
            return
        time.sleep(0.2)
    raise AssertionError("anatomy not prepared in time")


@pytest.mark.slow
def test_the_plan_request_reads_the_containment_artefact_and_never_parses_meshes(
    planning_service: Any,
    make_client: Callable[..., TestClient],
    tenant: str,
    api_key: Callable[..., str],
    monkeypatch: pytest.MonkeyPatch,
    redis_client: redis.Redis,
) -> None:
    c = make_client()
    headers = {"Authorization": f"Bearer {api_key(tenant)}"}
    r = _upload(c, headers)
    assert r.status_code == 201, r.text
    anatomy_id = r.json()["id"]
    _ready(c, headers, anatomy_id)  # prepared by the session's worker process

    def no_parse(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("the plan request parsed a mesh")

    monkeypatch.setattr(ingest, "load_mesh", no_parse)
    inside = c.post(
        "/v1/plans", json={**_scene([30, 30, 50]), "anatomy_id": anatomy_id}, headers=headers
    )
    assert inside.status_code == 422, inside.text
    assert "'wall'" in inside.json()["detail"]
    outside = c.post(
        "/v1/plans", json={**_scene([30, 30, 98]), "anatomy_id": anatomy_id}, headers=headers
    )
    assert outside.status_code == 422 and "outside the boundary" in outside.json()["detail"]

    # an anatomy prepared without the artefact: a fresh API process parses, once
    shared = RedisKeys("capstan").anatomy_prepared(tenant, anatomy_id)
    for field in redis_client.hkeys(shared):
        if field.startswith("containment-"):
            redis_client.hdel(shared, field)
    counter = _Overlap(load_mesh)
    monkeypatch.setattr(ingest, "load_mesh", counter)
    fresh = make_client()
    again = fresh.post(
        "/v1/plans", json={**_scene([30, 30, 50]), "anatomy_id": anatomy_id}, headers=headers
    )
    assert again.status_code == 422 and "'wall'" in again.json()["detail"]
    assert counter.calls == 2
