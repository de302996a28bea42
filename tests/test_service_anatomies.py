"""Anatomy upload -> worker preparation -> plan against meshes; validation; delete rules."""

from __future__ import annotations

import io
import json
import time
from collections.abc import Callable
from typing import Any

import httpx
import pytest
import trimesh

from api.problems import PROBLEM_BASE

pytestmark = pytest.mark.slow


def stl(mesh: trimesh.Trimesh) -> bytes:
    buf = io.BytesIO()
    mesh.export(buf, file_type="stl")
    return buf.getvalue()


def sphere(center: tuple[float, float, float], radius: float) -> bytes:
    m = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    m.apply_translation(center)
    return stl(m)


@pytest.fixture
def auth(tenant: str, api_key: Callable[..., str]) -> dict[str, str]:
    return {"Authorization": "Bearer " + api_key(tenant)}


def upload(
    c: httpx.Client, auth: dict[str, str], parts: list[tuple[str, bytes, str, str]]
) -> httpx.Response:
    files = [("files", (fname, data, "application/octet-stream")) for fname, data, _, _ in parts]
    data = {"roles": [r for _, _, r, _ in parts], "structures": [s for _, _, _, s in parts]}
    return c.post("/v1/anatomies", files=files, data=data, headers=auth)


def wait_ready(c: httpx.Client, auth: dict[str, str], anatomy_id: str) -> dict[str, Any]:
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        body: dict[str, Any] = c.get(f"/v1/anatomies/{anatomy_id}", headers=auth).json()
        if body["status"] != "processing":
            return body
        time.sleep(0.05)
    raise AssertionError("anatomy not prepared in 30 s")


def test_upload_plan_against_meshes_and_delete_rules(
    planning_service: Any, auth: dict[str, str]
) -> None:
    with httpx.Client(base_url=planning_service.api.url, timeout=30) as c:
        r = upload(
            c,
            auth,
            [
                ("vessel.stl", sphere((23, 20, 30), 4.0), "obstacle", "vessel"),
                ("nodule.stl", sphere((27, 15, 18), 3.0), "obstacle", "nodule"),
            ],
        )
        assert r.status_code == 201, r.text
        ana = r.json()
        assert r.headers["location"] == f"/v1/anatomies/{ana['id']}"
        assert [s["name"] for s in ana["structures"]] == ["vessel", "nodule"]
        v = ana["structures"][0]
        assert v["watertight"] is True and v["triangle_count"] == 1280
        assert v["bounds_mm"][0][2] == pytest.approx(26.0, abs=0.01)
        assert ana["status"] in ("processing", "ready")
        ana = wait_ready(c, auth, ana["id"])
        assert ana["status"] == "ready", ana

        listing = c.get("/v1/anatomies", headers=auth).json()
        assert [a["id"] for a in listing["items"]] == [ana["id"]]

        body = {
            "workspace": {"min_mm": [0, 0, 0], "max_mm": [40, 40, 60]},
            "target": {"position_mm": [20, 20, 55], "approach_direction": [0, 0, 1]},
            "insertion": {"position_mm": [20, 20, 2], "max_angle_deg": 40},
            "objective": "force",
            "parameter_set": "shear-double",
            "anatomy_id": ana["id"],
            "time_limit_s": 6.0,
            "seed": 1,
        }
        r = c.post("/v1/plans", json=body, headers=auth)
        assert r.status_code == 202, r.text
        plan = r.json()
        # in use: deletion refused with the plan named
        r = c.delete(f"/v1/anatomies/{ana['id']}", headers=auth)
        assert r.status_code == 409 and r.json()["type"] == PROBLEM_BASE + "conflict"
        assert plan["id"] in r.json()["active_plans"]
        deadline = time.monotonic() + 30
        while (st := c.get(f"/v1/plans/{plan['id']}", headers=auth).json())["status"] in (
            "queued",
            "running",
        ):
            assert time.monotonic() < deadline
            time.sleep(0.1)
        assert st["status"] == "succeeded", st
        best = c.get(f"/v1/plans/{plan['id']}/solutions/best", headers=auth).json()
        names = {x["structure"]: x for x in best["clearance_per_structure"]}
        # the straight path through the vessel is blocked: the plan keeps 1 mm + radius clear
        assert names["vessel"]["min_clearance_mm"] >= 1.0 - 1e-6
        assert best["cost"]["min_clearance_mm"] >= 1.0 - 1e-6

        assert c.delete(f"/v1/anatomies/{ana['id']}", headers=auth).status_code == 204
        assert c.get(f"/v1/anatomies/{ana['id']}", headers=auth).status_code == 404
        assert c.delete(f"/v1/anatomies/{ana['id']}", headers=auth).status_code == 404
        # a plan referencing the deleted anatomy is refused
        r = c.post("/v1/plans", json=body, headers=auth)
        assert r.status_code == 422 and r.json()["type"] == PROBLEM_BASE + "anatomy-not-usable"


BAD_UPLOADS = [
    ("garbage.stl", b"\x00\x01garbage" * 10, "obstacle", "files[0]"),
    ("empty.stl", b"", "obstacle", "files[0]"),
    ("truncated.stl", sphere((0, 0, 0), 1.0)[:300], "obstacle", "files[0]"),
]


@pytest.mark.parametrize(("fname", "data", "role", "field"), BAD_UPLOADS)
def test_bad_meshes_are_422_with_the_field(
    planning_service: Any, auth: dict[str, str], fname: str, data: bytes, role: str, field: str
) -> None:
    with httpx.Client(base_url=planning_service.api.url) as c:
        before = c.get("/v1/anatomies", headers=auth).json()["items"]
        r = upload(c, auth, [(fname, data, role, "lung")])
        assert r.status_code == 422, r.text
        body = r.json()
        assert r.headers["content-type"].startswith("application/problem+json")
        assert body["type"] == PROBLEM_BASE + "invalid-mesh"
        assert body["errors"][0]["field"] == f"body.{field}"
        assert c.get("/v1/anatomies", headers=auth).json()["items"] == before


def test_upload_form_mistakes(planning_service: Any, auth: dict[str, str]) -> None:
    with httpx.Client(base_url=planning_service.api.url) as c:
        good = sphere((0, 0, 0), 2.0)
        r = upload(c, auth, [("a.stl", good, "obstacle", "a"), ("b.stl", good, "obstacle", "a")])
        assert r.status_code == 422 and "used twice" in r.json()["detail"]
        r = upload(c, auth, [("a.stl", good, "organ", "a")])
        assert r.status_code == 422 and r.json()["errors"][0]["field"].startswith("body.roles")
        files = [("files", ("a.stl", good, "application/octet-stream"))]
        r = c.post("/v1/anatomies", files=files, data={"roles": ["obstacle"]}, headers=auth)
        assert r.status_code == 422
        open_box = trimesh.creation.box(extents=(5, 5, 5))
        open_box.faces = open_box.faces[:-2]
        r = upload(c, auth, [("skin.stl", stl(open_box), "boundary", "skin")])
        assert r.status_code == 422 and r.json()["type"] == PROBLEM_BASE + "invalid-mesh"


def test_labelled_single_mesh_upload_and_plan_from_the_airway_label(
    planning_service: Any, auth: dict[str, str]
) -> None:
    from tests.labelled_tube import LABEL_NAMES, VESSEL, binary_stl, tube_triangles

    tris, attrs = tube_triangles()
    data = binary_stl(tris, attrs)
    names = json.dumps({str(k): v for k, v in LABEL_NAMES.items()})
    files = [("files", ("tree.stl", data, "application/octet-stream"))]
    form = {"roles": ["obstacle"], "structures": ["tree"], "label_names": [names]}
    with httpx.Client(base_url=planning_service.api.url, timeout=30) as c:
        r = c.post("/v1/anatomies", files=files, data=form, headers=auth)
        assert r.status_code == 201, r.text
        labels = {x["name"]: x for x in r.json()["structures"][0]["labels"]}
        assert set(labels) == {"vessels", "airways"}
        assert labels["vessels"]["label"] == VESSEL
        assert labels["vessels"]["triangle_count"] == int((attrs == VESSEL).sum())
        assert not labels["vessels"]["closed_alone"] and not labels["airways"]["closed_alone"]
        ana = wait_ready(c, auth, r.json()["id"])
        assert ana["status"] == "ready", ana
        body = {
            "workspace": {"min_mm": [-15, -15, 15], "max_mm": [40, 15, 85]},
            "target": {"position_mm": [30, 0, 56]},
            "insertion": {
                "position_mm": [4.8, 0, 44],
                "direction": [1, 0, 0],
                "max_angle_deg": 30,
                "entry_structure": "airways",
                "exemption_length_mm": 5,
            },
            "objective": "force",
            "parameter_set": "shear-double",
            "anatomy_id": ana["id"],
            "time_limit_s": 2.0,
            "seed": 1,
        }
        r = c.post("/v1/plans", json=body, headers=auth)
        assert r.status_code == 202, r.text
        plan = r.json()
        deadline = time.monotonic() + 30
        while (st := c.get(f"/v1/plans/{plan['id']}", headers=auth).json())["status"] in (
            "queued",
            "running",
        ):
            assert time.monotonic() < deadline
            time.sleep(0.1)
        assert st["status"] == "succeeded", st
        best = c.get(f"/v1/plans/{plan['id']}/solutions/best", headers=auth).json()
        got = {x["structure"]: x for x in best["clearance_per_structure"]}
        assert got["vessels"]["min_clearance_mm"] >= 1.0
        assert got["airways"]["min_clearance_mm"] < 0.0
        assert got["airways"]["min_clearance_after_exemption_mm"] >= 1.0
        # the insertion point lies inside the union: refused at submission without the label
        body["insertion"]["entry_structure"] = None  # type: ignore[index]
        r = c.post("/v1/plans", json=body, headers=auth)
        assert r.status_code == 422 and r.json()["errors"][0]["field"] == "body.insertion"


def test_labelled_uploads_that_cannot_be_planned_safely_are_422(
    planning_service: Any, auth: dict[str, str]
) -> None:
    import numpy as np

    from tests.labelled_tube import binary_stl, tube_triangles

    tris, attrs = tube_triangles()
    top_cap = np.isclose(tris[:, :, 2], tris[:, :, 2].max()).all(axis=1)
    cases = [
        (binary_stl(tris, attrs), '{"1": "vessels"}', "[2]"),
        (
            binary_stl(tris[~top_cap], attrs[~top_cap]),
            '{"1": "vessels", "2": "airways"}',
            "vessels",
        ),
        (binary_stl(tris, attrs), '{"1": "vessels", "two": "airways"}', "JSON object"),
    ]
    with httpx.Client(base_url=planning_service.api.url, timeout=30) as c:
        before = c.get("/v1/anatomies", headers=auth).json()["items"]
        for data, names, needle in cases:
            files = [("files", ("tree.stl", data, "application/octet-stream"))]
            form = {"roles": ["obstacle"], "structures": ["tree"], "label_names": [names]}
            r = c.post("/v1/anatomies", files=files, data=form, headers=auth)
            assert r.status_code == 422, r.text
            assert r.headers["content-type"].startswith("application/problem+json")
            assert needle in r.json()["detail"]
            assert r.json()["errors"][0]["field"] == "body.label_names[0]"
        assert c.get("/v1/anatomies", headers=auth).json()["items"] == before
