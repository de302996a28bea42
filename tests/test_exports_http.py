"""Export negotiation and markups input over HTTP: the planning app in-process on real Redis,
solutions stored the way a worker stores them (tests/viewer_data.py)."""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import jsonschema_rs
import numpy as np
import pytest
import redis
import trimesh
from fastapi.testclient import TestClient

from api.negotiation import choose_media_type
from api.problems import PROBLEM_BASE
from tests.test_exports import document, line, point_list
from tests.viewer_data import SeededPlan, sample_solutions

SCHEMA = json.loads(
    (Path(__file__).parent / "data" / "slicer-markups-schema-v1.0.3.json").read_text()
)
MRK = "application/vnd.slicer.markups+json"


@pytest.fixture
def client(service_settings: None) -> Iterator[TestClient]:
    from api.planning_app import create_app

    with TestClient(create_app()) as c:
        yield c


@pytest.fixture
def auth(tenant: str, api_key: Callable[..., str]) -> dict[str, str]:
    return {"Authorization": "Bearer " + api_key(tenant)}


@pytest.fixture
def plan(redis_client: redis.Redis, tenant: str) -> SeededPlan:
    seeded = SeededPlan(redis_client, tenant, None)
    for s in sample_solutions():
        seeded.add(s)
    seeded.finish()
    return seeded


def test_choose_media_type() -> None:
    offered = ["application/json", "model/stl", "text/csv"]
    assert choose_media_type(None, offered) == "application/json"
    assert choose_media_type("*/*", offered) == "application/json"
    assert choose_media_type("model/*", offered) == "model/stl"
    assert choose_media_type("application/json;q=0.2, text/csv", offered) == "text/csv"
    assert choose_media_type("text/csv;q=0, */*;q=0.1", offered) == "application/json"
    assert choose_media_type("text/html, image/png", offered) is None


def test_best_solution_in_each_format(
    client: TestClient, auth: dict[str, str], plan: SeededPlan
) -> None:
    best = sample_solutions()[-1]
    url = f"/v1/plans/{plan.id}/solutions/best"
    r = client.get(url, headers=auth)
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    assert r.json() == json.loads(best.model_dump_json())

    r = client.get(url, headers={**auth, "Accept": MRK})
    assert r.status_code == 200 and r.headers["content-type"] == MRK
    assert r.headers["cache-control"] == "no-store"
    assert r.headers["content-disposition"] == (
        f'attachment; filename="{plan.id}-solution-2.mrk.json"'
    )
    doc = r.json()
    jsonschema_rs.Draft7Validator(SCHEMA).validate(doc)
    got = np.array([cp["position"] for cp in doc["markups"][0]["controlPoints"]])
    np.testing.assert_allclose(got, np.asarray(best.points_mm), atol=1e-6, rtol=0)
    # the stored problem's sphere gives per-point clearance
    names = {m["name"] for m in doc["markups"][0]["measurements"]}
    assert "clearance_mm" in names

    r = client.get(url, headers={**auth, "Accept": "text/html;q=0.9, model/stl"})
    assert r.status_code == 200 and r.headers["content-type"] == "model/stl"
    mesh = trimesh.load(io.BytesIO(r.content), file_type="stl")
    assert isinstance(mesh, trimesh.Trimesh) and mesh.is_watertight


def test_the_query_wins_over_accept(
    client: TestClient, auth: dict[str, str], plan: SeededPlan
) -> None:
    url = f"/v1/plans/{plan.id}/solutions/1"
    first = sample_solutions()[1]
    r = client.get(url, params={"format": "csv"}, headers={**auth, "Accept": "application/json"})
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(r.text)))
    xyz = [[float(row[k]) for k in ("x_mm", "y_mm", "z_mm")] for row in rows]
    np.testing.assert_allclose(xyz, np.asarray(first.points_mm), atol=1e-6, rtol=0)
    # markups asked for as JSON by name come as application/json
    r = client.get(url, params={"format": "mrk"}, headers={**auth, "Accept": "application/json"})
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    assert r.json()["markups"][0]["type"] == "Curve"
    r = client.get(url, params={"format": "rtstruct"}, headers={**auth, "Accept": "text/html"})
    assert r.status_code == 200 and r.headers["content-type"] == "application/dicom"
    assert r.content[128:132] == b"DICM"


def problem_of(r: Any, status: int, kind: str) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == "application/problem+json"
    body = r.json()
    assert body["type"] == PROBLEM_BASE + kind
    return body


def test_unsatisfiable_accept_and_bad_format(
    client: TestClient, auth: dict[str, str], plan: SeededPlan
) -> None:
    url = f"/v1/plans/{plan.id}/solutions/best"
    body = problem_of(
        client.get(url, headers={**auth, "Accept": "image/png"}), 406, "not-acceptable"
    )
    assert MRK in body["available"] and "application/dicom" in body["detail"]
    body = problem_of(
        client.get(url, params={"format": "pdf"}, headers=auth), 422, "validation-error"
    )
    assert body["errors"][0]["field"] == "query.format"
    problem_of(client.get(f"/v1/plans/{plan.id}/solutions/7", headers=auth), 404, "not-found")
    problem_of(
        client.get(f"/v1/plans/{plan.id}/solutions/-1", headers=auth), 422, "validation-error"
    )


one_point_line = line("insertion", [30, 30, 4], [30, 30, 9])
one_point_line["controlPoints"] = one_point_line["controlPoints"][:1]
SCENE: dict[str, Any] = {
    "workspace": {"min_mm": [0, 0, 0], "max_mm": [60, 60, 100]},
    "insertion": {"max_angle_deg": 45},
    "objective": "length",
    "time_limit_s": 1.0,
}


@pytest.mark.parametrize(
    ("body", "field", "text"),
    [
        (  # target given twice
            {**SCENE, "target": {"position_mm": [30, 30, 92]},
             "markups": {"documents": [document(point_list("t", [("target", [30, 30, 90])]))]}},
            "body.target.position_mm", "given both",
        ),
        (  # two points claim the target
            {**SCENE, "markups": {"documents": [document(
                point_list("a", [("target", [30, 30, 90])]),
                point_list("b", [("target", [30, 30, 91])]))]}},
            "body.markups", "2 points",
        ),
        (  # a direction line with one point
            {**SCENE, "target": {"position_mm": [30, 30, 92]},
             "markups": {"documents": [document(one_point_line)]}},
            "body.markups.documents[0].markups[0]", "2 placed points",
        ),
        (  # no target anywhere
            {**SCENE,
             "markups": {"documents": [document(point_list("e", [("entry", [30, 30, 4])]))]}},
            "body.target.position_mm", "Field required",
        ),
        (  # not a markups file
            {**SCENE, "target": {"position_mm": [30, 30, 92]},
             "markups": {"documents": [{"markups": []}]}},
            "body.markups.documents[0].@schema", "Field required",
        ),
    ],
)  # fmt: skip
def test_markups_that_cannot_make_a_problem_are_422(
    client: TestClient, auth: dict[str, str], body: dict[str, Any], field: str, text: str
) -> None:
    got = problem_of(client.post("/v1/plans", json=body, headers=auth), 422, "validation-error")
    assert got["errors"][0]["field"] == field and text in got["errors"][0]["message"], got
    assert client.get("/v1/plans", headers=auth).json()["items"] == []  # nothing stored


@pytest.mark.slow
def test_a_plan_from_markups_exported_by_the_cli(
    planning_service: Any, auth: dict[str, str], tmp_path: Path
) -> None:
    """Slicer points (RAS) in, a planned needle out as a Slicer curve through `capstan export`."""
    import httpx
    from typer.testing import CliRunner

    from services.cli.main import app
    from tests.badinput.support import sphere_scene
    from tests.test_service_plans import wait_final

    body = sphere_scene("length", time_limit_s=1.0)
    del body["target"]["position_mm"]
    del body["insertion"]["position_mm"]
    body["markups"] = {"documents": [document(
        point_list("plan points", [("Target", [-30.0, -30.0, 92.0])], system="RAS"),
        line("insertion", [-30.0, -30.0, 4.0], [-30.0, -30.0, 10.0], system="RAS"),
    )]}  # fmt: skip
    with httpx.Client(base_url=planning_service.api.url) as c:
        r = c.post("/v1/plans", json=body, headers=auth)
        assert r.status_code == 202, r.text
        plan_id = r.json()["id"]
        assert wait_final(c, f"/v1/plans/{plan_id}", auth, 120.0)["status"] == "succeeded"
        best = c.get(f"/v1/plans/{plan_id}/solutions/best", headers=auth).json()
    assert best["entry_point_mm"] == [30.0, 30.0, 4.0]  # the line's first point, in LPS
    assert np.linalg.norm(np.subtract(best["points_mm"][-1], [30.0, 30.0, 92.0])) <= 0.5

    out = tmp_path / "best.mrk.json"
    key = auth["Authorization"].removeprefix("Bearer ")
    args = ["export", plan_id, "--format", "mrk", "--out", str(out),
            "--api", planning_service.api.url, "--key", key]  # fmt: skip
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert result.stdout.strip() == str(out)
    doc = json.loads(out.read_text())
    jsonschema_rs.Draft7Validator(SCHEMA).validate(doc)
    got = np.array([cp["position"] for cp in doc["markups"][0]["controlPoints"]])
    np.testing.assert_allclose(got, np.asarray(best["points_mm"]), atol=1e-6, rtol=0)

    bad = CliRunner().invoke(app, [*args[:3], "stl", "--solution", "99", *args[4:]])
    assert bad.exit_code == 1 and "404" in bad.output and "no solution 99" in bad.output
