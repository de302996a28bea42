"""Tissue regions over HTTP: upload with role 'tissue', the anatomy lists its regions, and a
plan whose parameter set is a tissue table reports each solution's tissues (real stack)."""

from __future__ import annotations

import dataclasses
import io
import time
from collections.abc import Callable
from typing import Any

import httpx
import pytest
import redis
import trimesh

from api.problems import PROBLEM_BASE
from schemas.forcemodel import FrictionParameters
from services.forcemodel.presets import get_preset
from services.stores.keys import RedisKeys
from services.stores.parameter_sets import Lineage, ParameterSetRegistry, TissueEntry

pytestmark = pytest.mark.slow

DEFAULT = get_preset("shear-double").with_shear_force(20.0)
STIFF = dataclasses.replace(
    DEFAULT, f_c_rot_mN_per_mm=3 * DEFAULT.f_c_rot_mN_per_mm,
    f_c_norot_mN_per_mm=3 * DEFAULT.f_c_norot_mN_per_mm, shear_force_mN_per_mm=40.0,
)  # fmt: skip


def sphere(center: tuple[float, float, float], radius: float, *, holed: bool = False) -> bytes:
    m = trimesh.creation.icosphere(subdivisions=2, radius=radius)
    m.apply_translation(center)
    if holed:
        m.update_faces([i != 0 for i in range(len(m.faces))])
    buf = io.BytesIO()
    m.export(buf, file_type="stl")
    return buf.getvalue()


@pytest.fixture
def auth(tenant: str, api_key: Callable[..., str]) -> dict[str, str]:
    return {"Authorization": "Bearer " + api_key(tenant)}


def _upload(
    c: httpx.Client, auth: dict[str, str], tumour: bytes, tissues: list[str]
) -> httpx.Response:
    files = [
        ("files", ("vessel.stl", sphere((23, 20, 30), 4.0), "application/octet-stream")),
        ("files", ("nodule.stl", tumour, "application/octet-stream")),
    ]
    data = {"roles": ["obstacle", "tissue"], "structures": ["vessel", "nodule"]}
    if tissues:
        data["tissues"] = tissues
    return c.post("/v1/anatomies", files=files, data=data, headers=auth)


def test_tissue_regions_upload_and_plan(
    planning_service: Any, auth: dict[str, str], tenant: str, redis_client: redis.Redis
) -> None:
    table = ParameterSetRegistry(redis_client, RedisKeys("capstan")).create(
        tenant, "biopsy-table", DEFAULT, Lineage(source="manual"), created_by="test",
        tissues=[TissueEntry("tumour", STIFF)],
    )  # fmt: skip
    with httpx.Client(base_url=planning_service.api.url, timeout=30) as c:
        bad = [
            (sphere((20, 20, 55), 5.0, holed=True), ["", "tumour"], "body.files[1]"),
            (sphere((20, 20, 55), 5.0), ["", "Tumour!"], "body.tissues[1]"),
            (sphere((20, 20, 55), 5.0), ["tumour", ""], "body.tissues[0]"),
            (sphere((20, 20, 55), 5.0), ["tumour"], "body.tissues"),
        ]
        for data, tissues, field in bad:
            r = _upload(c, auth, data, tissues)
            assert r.status_code == 422, r.text
            assert r.headers["content-type"].startswith("application/problem+json")
            assert r.json()["errors"][0]["field"] == field, r.text
        assert c.get("/v1/anatomies", headers=auth).json()["items"] == []  # nothing stored

        r = _upload(c, auth, sphere((20, 20, 55), 5.0), ["", "tumour"])
        assert r.status_code == 201, r.text
        ana = r.json()
        assert ana["tissue_regions"] == [{"tissue": "tumour", "structures": ["nodule"]}]
        nodule = ana["structures"][1]
        assert nodule["role"] == "tissue" and nodule["tissue"] == "tumour"
        deadline = time.monotonic() + 30
        while (ana := c.get(f"/v1/anatomies/{ana['id']}", headers=auth).json())[
            "status"
        ] == "processing":
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert ana["status"] == "ready", ana
        assert ana["tissue_regions"] == [{"tissue": "tumour", "structures": ["nodule"]}]

        body: dict[str, Any] = {
            "workspace": {"min_mm": [0, 0, 0], "max_mm": [40, 40, 60]},
            "target": {"position_mm": [20, 20, 55]},
            "insertion": {"position_mm": [20, 20, 2], "max_angle_deg": 40},
            "objective": "force",
            "parameter_set": table.id,
            "anatomy_id": ana["id"],
            "time_limit_s": 1.0,
            "seed": 1,
        }
        inline = {"tumour": FrictionParameters.from_model(STIFF).model_dump()}
        r = c.post("/v1/plans", json={**body, "tissues": inline}, headers=auth)
        assert r.status_code == 422 and r.json()["type"] == PROBLEM_BASE + "validation-error"
        assert "a parameter set brings its own tissue table" in r.json()["detail"]
        r = c.post("/v1/plans", json=body, headers=auth)
        assert r.status_code == 202, r.text
        plan_id = r.json()["id"]
        deadline = time.monotonic() + 30
        while (st := c.get(f"/v1/plans/{plan_id}", headers=auth).json())["status"] in (
            "queued",
            "running",
        ):
            assert time.monotonic() < deadline
            time.sleep(0.1)
        assert st["status"] == "succeeded", st
        best = c.get(f"/v1/plans/{plan_id}/solutions/best", headers=auth).json()
        tissues = best["tissues"]
        assert tissues is not None and tissues["tip_tissue"] == "tumour"
        assert [i["tissue"] for i in tissues["intervals"]] == ["default", "tumour"]
        assert tissues["intervals"][-1]["s_end_mm"] == pytest.approx(best["cost"]["length_mm"])
        assert tissues["max_normal_force_mN_per_mm"] > best["cost"]["max_normal_force_mN_per_mm"]
        assert tissues["force_margin"] is not None
        # the vessel is still an obstacle, the tumour is not
        names = {x["structure"] for x in best["clearance_per_structure"]}
        assert names == {"vessel"}
