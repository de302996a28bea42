"""A target inside a mesh obstacle (or outside the boundary mesh), and an insertion site inside
a non-entry obstacle, are refused at submission: 422 invalid-problem saying what to fix, with
the Redis keyspace unchanged. Plus the exact inside test itself against the boxes' analytic inside.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import httpx
import numpy as np
import pytest
import redis
import trimesh

from services.anatomy.containment import ContainmentCache
from services.anatomy.ingest import Anatomy, load_mesh
from services.stores.anatomies import AnatomyStore
from services.stores.embedded import EmbeddedRedis
from services.stores.keys import RedisKeys
from tests.badinput.support import (
    assert_problem,
    bearer,
    diff_snapshots,
    keyspace_snapshot,
    make_key,
)

TENANT = "meshtarget"
IGNORE = ("capstan:rate:*",)
# Obstacle: cube 40..60 in z around the axis; boundary: box 5..55 x 5..55 x 5..95 (mm).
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


def _scene(target: list[float], insertion: list[float], **ins: Any) -> dict[str, Any]:
    return {
        "workspace": {"min_mm": [0, 0, 0], "max_mm": [60, 60, 100]},
        "target": {"position_mm": target},
        "insertion": {"position_mm": insertion, "max_angle_deg": 45, **ins},
        "objective": "length",
        "time_limit_s": 1,
        "seed": 1,
    }


@dataclass
class Stack:
    url: str
    redis_url: str
    auth: dict[str, str]
    anatomy_id: str


@pytest.fixture(scope="module")
def stack(
    tmp_path_factory: pytest.TempPathFactory, start_api: Callable[..., Any]
) -> Iterator[Stack]:
    server = EmbeddedRedis(tmp_path_factory.mktemp("mesh-target-redis"))
    server.start()
    api = start_api("api.planning_app:create_app", env={"REDIS_URL": server.url})
    auth = bearer(make_key(server.url, TENANT, "plans:read,plans:write,anatomies:write"))
    r = httpx.post(
        api.url + "/v1/anatomies",
        files=[
            ("files", ("wall.stl", _stl(OBSTACLE), "application/octet-stream")),
            ("files", ("pleura.stl", _stl(BOUNDARY), "application/octet-stream")),
        ],
        data={"roles": ["obstacle", "boundary"], "structures": ["wall", "pleura"]},
        headers=auth,
        timeout=60,
    )
    assert r.status_code == 201, r.text
    anatomy_id = r.json()["id"]
    # No worker here: mark it prepared as the prepare_anatomy task would (grid not needed).
    client = redis.Redis.from_url(server.url, decode_responses=True)
    binary = redis.Redis.from_url(server.url)
    assert AnatomyStore(client, binary, RedisKeys("capstan")).set_status(
        TENANT, anatomy_id, "ready"
    )
    client.close()
    binary.close()
    yield Stack(api.url, server.url, auth, anatomy_id)
    api.stop()
    server.stop()


REFUSED = [
    (
        "target-in-obstacle",
        [30, 30, 50],
        [30, 30, 10],
        {},
        "body.target.position_mm",
        "inside the obstacle structure 'wall'",
    ),
    (
        "target-outside-boundary",
        [30, 30, 98],
        [30, 30, 10],
        {},
        "body.target.position_mm",
        "outside the boundary ('pleura')",
    ),
    (
        "entry-in-obstacle",
        [30, 30, 85],
        [30, 30, 45],
        {},
        "body.insertion",
        "inside the obstacle structure 'wall'",
    ),
    (
        "all-candidates-in-obstacle",
        [30, 30, 85],
        [30, 30, 45],
        {"candidates_mm": [[35, 35, 55], [25, 25, 42]]},
        "body.insertion",
        "no usable insertion point",
    ),
]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "target", "entry", "ins", "field", "detail"), REFUSED, ids=[c[0] for c in REFUSED]
)
def test_a_target_or_entry_inside_a_mesh_is_refused_and_changes_nothing(
    stack: Stack,
    name: str,
    target: list[float],
    entry: list[float],
    ins: dict[str, Any],
    field: str,
    detail: str,
) -> None:
    body = {**_scene(target, entry, **ins), "anatomy_id": stack.anatomy_id}
    before = keyspace_snapshot(stack.redis_url, IGNORE)
    r = httpx.post(stack.url + "/v1/plans", json=body, headers=stack.auth, timeout=60)
    problem = assert_problem(r, 422, "invalid-problem")
    assert detail in problem["detail"], problem
    assert [e["field"] for e in problem["errors"]] == [field], problem
    assert diff_snapshots(before, keyspace_snapshot(stack.redis_url, IGNORE)) == []


@pytest.mark.slow
def test_usable_scenes_on_the_same_anatomy_are_still_accepted(stack: Stack) -> None:
    """Controls: a free target and entry, one free candidate among blocked ones, and an entry
    inside the structure named as the entry structure are all queued (202)."""
    ok = [
        _scene([30, 30, 85], [30, 30, 10]),
        _scene([30, 30, 85], [30, 30, 45], candidates_mm=[[30, 30, 10]]),
        _scene([30, 30, 85], [30, 30, 45], entry_structure="wall"),
    ]
    for body in ok:
        r = httpx.post(
            stack.url + "/v1/plans",
            json={**body, "anatomy_id": stack.anatomy_id},
            headers=stack.auth,
            timeout=60,
        )
        assert r.status_code == 202, r.text


def test_winding_inside_test_agrees_with_trimesh_and_parses_once() -> None:
    structures = [
        load_mesh(
            _stl(OBSTACLE), "wall.stl", role="obstacle", structure="wall", max_triangles=1000
        ),
        load_mesh(
            _stl(BOUNDARY), "pleura.stl", role="boundary", structure="pleura", max_triangles=1000
        ),
    ]
    anatomy = Anatomy.from_structures(structures)
    loads: list[int] = []

    def load() -> Anatomy:
        loads.append(1)
        return anatomy

    cache = ContainmentCache()
    index = cache.get(anatomy.content_hash, load)
    assert cache.get(anatomy.content_hash, load) is index and len(loads) == 1
    with pytest.raises(RuntimeError):
        cache.get("0" * 64, load)  # bytes that do not hash to the record's hash
    rng = np.random.default_rng(4)
    points = rng.uniform([0, 0, 0], [60, 60, 100], size=(300, 3))
    # independent expectation: both meshes are axis-aligned boxes
    in_wall = np.all((points > [20, 20, 40]) & (points < [40, 40, 60]), axis=1)
    in_pleura = np.all((points > [5, 5, 5]) & (points < [55, 55, 95]), axis=1)
    assert in_wall.any() and not in_pleura.all()
    for p, w, b in zip(points, in_wall, in_pleura, strict=True):
        msg = index.target_problem(p.tolist())
        if w:
            assert msg is not None and "'wall'" in msg
        elif not b:
            assert msg is not None and "outside the boundary" in msg
        else:
            assert msg is None, (p, msg)
        entry_msg = index.entries_problem([p.tolist()], None)
        assert (entry_msg is not None) == bool(w), (p, entry_msg)
        assert index.entries_problem([p.tolist()], "wall") is None
