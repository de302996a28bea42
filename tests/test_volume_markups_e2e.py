"""The hospital round trip over HTTP: a NIfTI label volume and Slicer markups in, a plan, the
best needle out as a Slicer markups curve, every coordinate in LPS."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import jsonschema_rs
import numpy as np
import pytest

from tests.test_exports import document, line, point_list
from tests.test_service_plans import wait_final
from tests.test_service_volumes import _upload_volume, _wait, lung_volume

SCHEMA = json.loads(
    (Path(__file__).parent / "data" / "slicer-markups-schema-v1.0.3.json").read_text()
)
MRK = "application/vnd.slicer.markups+json"


@pytest.fixture
def auth(tenant: str, api_key: Callable[..., str]) -> dict[str, str]:
    return {"Authorization": "Bearer " + api_key(tenant)}


@pytest.mark.slow
def test_nifti_and_markups_in_markups_curve_out(
    planning_service: Any, auth: dict[str, str]
) -> None:
    # the target in RAS (Slicer's display frame), the insertion line in LPS: both are read
    # into LPS, where the volume's lungs span x 11..59, y -23..25, z -35..33
    target_lps = np.array([50.0, 0.0, 26.0])
    entry_lps = np.array([50.0, 0.0, -28.0])
    markups = {"documents": [document(
        point_list("plan points", [("Target", [-50.0, -0.0, 26.0])], system="RAS"),
        line("insertion", entry_lps.tolist(), [50.02, 0.01, -27.0]),
    )]}  # fmt: skip
    with httpx.Client(base_url=planning_service.api.url, timeout=30) as c:
        r = _upload_volume(c, auth, lung_volume(), name="volume and markups")
        assert r.status_code == 201, r.text
        ana = _wait(
            c, auth, f"/v1/anatomies/{r.json()['id']}", lambda b: b["status"] != "processing"
        )
        assert ana["status"] == "ready", ana
        body = {
            "workspace": {"min_mm": [0, -30, -45], "max_mm": [70, 30, 45]},
            "target": {"approach_direction": [0, 0, 1]},
            "insertion": {},
            "objective": "length",
            "time_limit_s": 1.0,
            "seed": 5,
            "anatomy_id": ana["id"],
            "markups": markups,
        }
        r = c.post("/v1/plans", json=body, headers=auth)
        assert r.status_code == 202, r.text
        plan_id = r.json()["id"]
        plan = wait_final(c, f"/v1/plans/{plan_id}", auth, 120.0)
        assert plan["status"] == "succeeded" and plan["frame"] == "LPS", plan
        url = f"/v1/plans/{plan_id}/solutions/best"
        best = c.get(url, headers=auth).json()
        r = c.get(url, headers={**auth, "Accept": MRK})
    assert best["frame"] == "LPS"
    assert best["entry_point_mm"] == pytest.approx(entry_lps.tolist(), abs=1e-9)
    assert np.linalg.norm(np.subtract(best["points_mm"][-1], target_lps)) <= 0.5

    assert r.status_code == 200 and r.headers["content-type"] == MRK, r.text
    doc = r.json()
    jsonschema_rs.Draft7Validator(SCHEMA).validate(doc)
    curve = doc["markups"][0]
    assert curve["type"] == "Curve" and curve["coordinateSystem"] == "LPS"
    got = np.array([cp["position"] for cp in curve["controlPoints"]])
    np.testing.assert_allclose(got, np.asarray(best["points_mm"]), atol=1e-6, rtol=0)


def test_the_bundled_markups_give_the_transbronchial_pose() -> None:
    """examples/lung/points.mrk.json is the transbronchial scene's target and insertion pose,
    so the volume demo plans the same case as the mesh scene."""
    from schemas.markups import PlanMarkups
    from services.cli.demo_volume import EXAMPLE_DIR, volume_problem
    from services.planning.markups import read_markups

    scene = json.loads((EXAMPLE_DIR / "transbronchial.json").read_text())
    body = volume_problem("ana-1", 3.0, "force")
    assert body["anatomy_id"] == "ana-1" and "meshes" not in body
    assert "position_mm" not in body["target"] and "direction" not in body["insertion"]
    jsonschema_rs.Draft7Validator(SCHEMA).validate(body["markups"]["documents"][0])
    points = read_markups(PlanMarkups.model_validate(body["markups"]))
    assert points.target_mm == tuple(scene["target"]["position_mm"])
    assert points.insertion_mm == tuple(scene["insertion"]["position_mm"])
    direction = np.asarray(scene["insertion"]["direction"], dtype=np.float64)
    np.testing.assert_allclose(
        points.insertion_direction, direction / np.linalg.norm(direction), atol=1e-4
    )
