"""Label volumes and coordinate frames over HTTP: a NIfTI upload prepared by the worker and
planned in RAS and LPS; 415 for other file types; label-table mistakes refused on upload."""

from __future__ import annotations

import gzip
import json
import time
from collections.abc import Callable, Iterator
from typing import Any

import httpx
import nibabel as nib
import numpy as np
import pytest
from fastapi.testclient import TestClient

from api.problems import PROBLEM_BASE

# RAS world of voxel (i, j, k): (-2 i - 6, 2 j - 30, 2 k - 40);
# so LPS = (2 i + 6, 30 - 2 j, 2 k - 40)
AFFINE_RAS = np.array(
    [[-2.0, 0.0, 0.0, -6.0], [0.0, 2.0, 0.0, -30.0], [0.0, 0.0, 2.0, -40.0], [0.0, 0.0, 0.0, 1.0]]
)


def lung_volume() -> bytes:
    """Two TotalSegmentator lobes (10, 11) making a box, a pulmonary vein (53) inside."""
    labels = np.zeros((30, 30, 40), dtype=np.uint8)
    labels[3:27, 3:27, 3:20] = 10
    labels[3:27, 3:27, 20:37] = 11
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in labels.shape], indexing="ij"), axis=-1)
    labels[np.linalg.norm(ijk - [14, 15, 20], axis=-1) < 4.0] = 53  # LPS (34, 0, 0), r 8 mm
    img = nib.Nifti1Image(labels, AFFINE_RAS)
    img.header.set_sform(AFFINE_RAS, code=1)
    return gzip.compress(img.to_bytes())


@pytest.fixture
def auth(tenant: str, api_key: Callable[..., str]) -> dict[str, str]:
    return {"Authorization": "Bearer " + api_key(tenant)}


def _upload_volume(
    c: httpx.Client | TestClient,
    auth: dict[str, str],
    data: bytes,
    fname: str = "seg.nii.gz",
    **form: Any,
) -> httpx.Response:
    files = [("files", (fname, data, "application/octet-stream"))]
    return c.post("/v1/anatomies", files=files, data=form, headers=auth)


def _wait(c: httpx.Client, auth: dict[str, str], path: str, done: Callable[[Any], bool]) -> Any:
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        body = c.get(path, headers=auth).json()
        if done(body):
            return body
        time.sleep(0.1)
    raise AssertionError(f"{path} not done in 120 s")


def _problem(frame: str, anatomy_id: str) -> dict[str, Any]:
    s = np.array([1.0, 1.0, 1.0]) if frame == "LPS" else np.array([-1.0, -1.0, 1.0])

    def v(*p: float) -> list[float]:
        return (s * np.array(p)).tolist()

    lo, hi = v(0, -30, -45), v(70, 30, 45)
    return {
        "workspace": {"min_mm": np.minimum(lo, hi).tolist(), "max_mm": np.maximum(lo, hi).tolist()},
        "target": {"position_mm": v(50, 0, 26), "approach_direction": [0, 0, 1]},
        "insertion": {"position_mm": v(50, 0, -28), "direction": v(0.02, 0.01, 1.0)},
        "objective": "length",
        "time_limit_s": 1.0,
        "seed": 5,
        "frame": frame,
        "anatomy_id": anatomy_id,
    }


@pytest.mark.slow
def test_nifti_upload_becomes_lps_surfaces_and_plans_the_same_in_ras_and_lps(
    planning_service: Any, auth: dict[str, str]
) -> None:
    with httpx.Client(base_url=planning_service.api.url, timeout=30) as c:
        r = _upload_volume(c, auth, lung_volume(), name="phantom seg")
        assert r.status_code == 201, r.text
        ana = r.json()
        assert ana["structures"] == [] and ana["source"]["format"] == "nii.gz"
        assert ana["source"]["default_table"] is True and ana["frame"] == "LPS"
        ana = _wait(c, auth, f"/v1/anatomies/{ana['id']}", lambda b: b["status"] != "processing")
        assert ana["status"] == "ready", ana
        by_name = {s["name"]: s for s in ana["structures"]}
        assert set(by_name) == {"lungs", "pulmonary_vein"}
        lungs, vein = by_name["lungs"], by_name["pulmonary_vein"]
        assert (lungs["role"], vein["role"]) == ("boundary", "obstacle")
        assert lungs["source_labels"] == [10, 11] and vein["source_labels"] == [53]
        assert lungs["watertight"] and vein["watertight"]
        # LPS box from the hand-computed matrix: voxel centres x 12..58, y -22..24, z -34..32,
        # the surface half a voxel (1 mm) outside them
        assert np.allclose(lungs["bounds_mm"], [[11, -23, -35], [59, 25, 33]], atol=1.0)
        assert 0 < ana["surface_deviation_mm"] <= 1.0  # half the 2 mm voxel
        assert any("absent from the volume" in n for n in ana["notes"])  # trachea (16)

        plans = {}
        for frame in ("LPS", "RAS"):
            r = c.post("/v1/plans", json=_problem(frame, ana["id"]), headers=auth)
            assert r.status_code == 202, r.text
            plans[frame] = r.json()["id"]
        firsts = {}
        for frame, plan_id in plans.items():
            plan = _wait(c, auth, f"/v1/plans/{plan_id}", lambda b: b["done"])
            assert plan["status"] == "succeeded" and plan["frame"] == "LPS", plan
            sols = c.get(f"/v1/plans/{plan_id}/solutions", headers=auth).json()["items"]
            firsts[frame] = sols[0]
        assert firsts["RAS"]["frame"] == "LPS"
        assert firsts["RAS"]["segments"] == firsts["LPS"]["segments"]
        assert firsts["RAS"]["entry_point_mm"] == pytest.approx([50.0, 0.0, -28.0])

        # a RAS target read as LPS lies outside the lungs: the pre-check sees converted points
        wrong = {**_problem("RAS", ana["id"]), "frame": "LPS"}
        r = c.post("/v1/plans", json=wrong, headers=auth)
        assert r.status_code == 422 and "outside the boundary" in r.json()["detail"], r.text

        # an explicit table whose label has no voxels: the preparation fails, saying which
        table = {
            "10": {"structure": "lungs", "role": "boundary"},
            "99": {"structure": "nodule", "role": "obstacle"},
        }
        r = _upload_volume(c, auth, lung_volume(), label_table=json.dumps(table))
        assert r.status_code == 201, r.text
        bad = _wait(
            c, auth, f"/v1/anatomies/{r.json()['id']}", lambda b: b["status"] != "processing"
        )
        assert bad["status"] == "failed" and "99 (nodule)" in bad["error"], bad


@pytest.fixture
def client(service_settings: None) -> Iterator[TestClient]:
    from api.planning_app import create_app

    with TestClient(create_app(), raise_server_exceptions=False) as c:
        yield c


def _anatomy_ids(c: TestClient, auth: dict[str, str]) -> list[str]:
    return [a["id"] for a in c.get("/v1/anatomies", headers=auth).json()["items"]]


@pytest.mark.parametrize("fname", ["scan.mha", "model.step", "notes.txt", "noextension"])
def test_unsupported_file_types_are_415_naming_the_accepted_ones(
    client: TestClient, auth: dict[str, str], fname: str
) -> None:
    r = client.post(
        "/v1/anatomies",
        files=[("files", (fname, b"solid x\nendsolid x\n", "application/octet-stream"))],
        data={"roles": ["obstacle"], "structures": ["x"]},
        headers=auth,
    )
    assert r.status_code == 415, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    body = r.json()
    assert body["type"] == PROBLEM_BASE + "unsupported-media-type"
    assert ".nii.gz" in body["detail"] and ".stl" in body["detail"]
    assert ".seg.nrrd" in body["accepted"] and body["errors"][0]["field"] == "body.files[0]"
    assert _anatomy_ids(client, auth) == []


@pytest.mark.parametrize(
    ("form", "fname", "data", "field", "needle"),
    [
        ({"label_table": "{nope"}, "seg.nii.gz", None, "body.label_table", "not valid JSON"),
        (
            {"label_table": '{"16": {"structure": "trachea", "role": "obstacle"}}'},
            "seg.nii.gz",
            None,
            "body.label_table",
            "no boundary",
        ),
        ({"roles": ["boundary"]}, "seg.nii.gz", None, "body.roles", "from label_table"),
        ({"frame": "LPS"}, "seg.nii.gz", None, "body.frame", "header puts it in RAS"),
        ({}, "seg.nii.gz", b"\x1f\x8b\x08\x00broken", "body.files[0]", "gzip"),
        ({}, "seg.nrrd", b"NRRD0004\nsizes: 2\n\n", "body.files[0]", "3D label volume"),
    ],
)
def test_label_volume_upload_mistakes_are_4xx_and_store_nothing(
    client: TestClient,
    auth: dict[str, str],
    form: dict[str, Any],
    fname: str,
    data: bytes | None,
    field: str,
    needle: str,
) -> None:
    r = _upload_volume(client, auth, lung_volume() if data is None else data, fname, **form)
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["errors"][0]["field"] == field and needle in body["detail"], body
    assert _anatomy_ids(client, auth) == []


def test_a_volume_with_meshes_or_a_table_with_meshes_is_refused(
    client: TestClient, auth: dict[str, str]
) -> None:
    files = [
        ("files", ("seg.nii.gz", lung_volume(), "application/octet-stream")),
        ("files", ("b.stl", b"solid b\nendsolid b\n", "application/octet-stream")),
    ]
    r = client.post("/v1/anatomies", files=files, headers=auth)
    assert r.status_code == 422 and "uploaded alone" in r.json()["detail"], r.text
    r = client.post(
        "/v1/anatomies",
        files=[files[1]],
        data={"roles": ["obstacle"], "structures": ["b"], "label_table": "{}"},
        headers=auth,
    )
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "body.label_table"
    assert _anatomy_ids(client, auth) == []


def test_a_mesh_uploaded_with_frame_ras_is_stored_in_lps(
    client: TestClient, auth: dict[str, str]
) -> None:
    import trimesh

    box = trimesh.creation.box(extents=(4.0, 6.0, 8.0))
    box.apply_translation([10.0, 20.0, 30.0])
    files = [("files", ("lung.stl", box.export(file_type="stl"), "application/octet-stream"))]
    form = {"roles": ["boundary"], "structures": ["lung"], "frame": "RAS"}
    r = client.post("/v1/anatomies", files=files, data=form, headers=auth)
    assert r.status_code == 201, r.text
    ana = r.json()
    assert ana["frame"] == "LPS" and ana["source"] is None
    assert np.allclose(ana["structures"][0]["bounds_mm"], [[-12, -23, 26], [-8, -17, 34]])
    r = client.post("/v1/anatomies", files=files, data={**form, "frame": "XYZ"}, headers=auth)
    assert r.status_code == 422 and r.json()["errors"][0]["field"].startswith("body.frame")
