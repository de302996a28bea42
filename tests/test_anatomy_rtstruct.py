"""DICOM RT Structure Sets in: a structure set built with pydicom (circular contours of
spheres every 2 mm) becomes closed surfaces within a slice of the analytic spheres."""

from __future__ import annotations

import io
import json
from collections.abc import Callable, Iterator

import numpy as np
import pytest
from fastapi.testclient import TestClient
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.sequence import Sequence
from pydicom.uid import ExplicitVRLittleEndian, generate_uid

from services.anatomy.volumes import (
    VolumeError,
    parse_label_table,
    read_header,
    structures_from_volume,
)

RT_STRUCTURE_SET_STORAGE = "1.2.840.10008.5.1.4.1.1.481.3"
CENTRE = np.array([10.0, -5.0, 30.0])
SLICE_MM = 2.0


def circle(centre: np.ndarray, radius: float, z: float, n: int = 96) -> list[float]:
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    pts = np.stack([centre[0] + radius * np.cos(t), centre[1] + radius * np.sin(t),
                    np.full(n, z)], axis=1)  # fmt: skip
    return [float(v) for v in pts.ravel()]


def sphere_contours(centre: np.ndarray, radius: float) -> list[list[float]]:
    out = []
    for k in range(-40, 41):
        z = centre[2] + SLICE_MM * k
        if abs(z - centre[2]) < radius:
            out.append(circle(centre, float(np.sqrt(radius**2 - (z - centre[2]) ** 2)), z))
    return out


def rtstruct(rois: list[tuple[int, str, list[list[float]]]], modality: str = "RTSTRUCT") -> bytes:
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = RT_STRUCTURE_SET_STORAGE
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = RT_STRUCTURE_SET_STORAGE
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.Modality = modality
    ds.StructureSetLabel = "test"
    frame = generate_uid()
    ssroi, contours = [], []
    for number, name, polys in rois:
        r = Dataset()
        r.ROINumber, r.ROIName, r.ReferencedFrameOfReferenceUID = number, name, frame
        ssroi.append(r)
        c = Dataset()
        c.ReferencedROINumber = number
        c.ContourSequence = Sequence()
        for poly in polys:
            item = Dataset()
            item.ContourGeometricType = "CLOSED_PLANAR"
            item.NumberOfContourPoints = len(poly) // 3
            item.ContourData = [f"{v:.6f}" for v in poly]
            c.ContourSequence.append(item)
        contours.append(c)
    ds.StructureSetROISequence = Sequence(ssroi)
    ds.ROIContourSequence = Sequence(contours)
    buf = io.BytesIO()
    ds.save_as(buf, enforce_file_format=True)
    return buf.getvalue()


LUNG_R = 20.0
INNER_R = 6.0
INNER = CENTRE + np.array([3.0, 0.0, 0.0])


def lung_rtstruct() -> bytes:
    return rtstruct([
        (1, "Lung_R", sphere_contours(CENTRE, LUNG_R)),
        (7, "Trachea", sphere_contours(INNER, INNER_R)),
        (9, "PTV", sphere_contours(CENTRE, 3.0)),
    ])  # fmt: skip


def test_sphere_contours_become_a_sphere_within_a_slice() -> None:
    data = lung_rtstruct()
    header = read_header(data, "rtstruct")
    assert header.source_frame == "LPS" and header.spacing_mm == pytest.approx((1.0, 1.0, 2.0))
    assert [(s.label, s.name) for s in header.segments] == [(1, "Lung_R"), (7, "Trachea"),
                                                           (9, "PTV")]  # fmt: skip
    table, strict = parse_label_table(None, header)  # the default: by ROI name
    assert not strict
    assert {k: (r.structure, r.role) for k, r in table.items()} == {
        1: ("lungs", "boundary"), 7: ("airways", "obstacle")}  # fmt: skip
    extracted, notes = structures_from_volume(
        data, "rtstruct", table, strict=False, triangle_budget=200_000, max_triangles=10**6
    )
    assert notes == ()  # the PTV is not in the table and not drawn: no hole in the lung
    by_name = {e.structure.name: e for e in extracted}
    assert set(by_name) == {"lungs", "airways"}
    lung_v = np.asarray(by_name["lungs"].structure.mesh.vertices)
    cavity = np.linalg.norm(lung_v - INNER, axis=1) < INNER_R + SLICE_MM
    airway_v = np.asarray(by_name["airways"].structure.mesh.vertices)
    for v, centre, radius in (
        (lung_v[~cavity], CENTRE, LUNG_R),  # the lungs' outer surface
        (lung_v[cavity], INNER, INNER_R),  # the lungs' cavity around the airway
        (airway_v, INNER, INNER_R),
    ):
        r = np.linalg.norm(v - centre, axis=1)
        # everywhere within one contour spacing of the sphere (the caps stop half a slice
        # beyond the last contour) ...
        assert np.abs(r - radius).max() <= SLICE_MM, radius
        # ... and, away from the caps, within half a pixel plus the surface path's own
        # half-voxel allowance of the circle drawn on that height
        dz = v[:, 2] - centre[2]
        mid = np.abs(dz) <= 0.7 * radius
        rxy = np.linalg.norm(v[mid, :2] - centre[:2], axis=1)
        assert np.abs(rxy - np.sqrt(radius**2 - dz[mid] ** 2)).max() <= 1.0, radius
    assert by_name["lungs"].structure.watertight and by_name["airways"].structure.watertight
    lungs = by_name["lungs"].structure
    # the obstacle's voxels carve the lung (one label per voxel): its volume is the
    # difference of the two spheres, to the resolution of the grid
    expected = 4 / 3 * np.pi * (LUNG_R**3 - INNER_R**3)
    assert lungs.mesh.volume == pytest.approx(expected, rel=0.05)


def test_roi_names_in_an_explicit_table() -> None:
    header = read_header(lung_rtstruct(), "rtstruct")
    text = json.dumps({"Lung_R": {"structure": "lung", "role": "boundary"},
                       "PTV": {"structure": "tumour", "role": "tissue"}})  # fmt: skip
    table, strict = parse_label_table(text, header)
    assert strict and {k: r.structure for k, r in table.items()} == {1: "lung", 9: "tumour"}
    with pytest.raises(VolumeError, match="neither a label number nor a segment name"):
        parse_label_table(json.dumps({"GTV": {"structure": "t", "role": "boundary"}}), header)
    no_lung = read_header(rtstruct([(1, "Liver", sphere_contours(CENTRE, 5.0))]), "rtstruct")
    with pytest.raises(VolumeError, match="no ROI is named like a lung") as exc:
        parse_label_table(None, no_lung)
    assert exc.value.field == "label_table"


# ------------------------------------------------------------------ the upload over HTTP


@pytest.fixture
def client(service_settings: None) -> Iterator[TestClient]:
    from api.planning_app import create_app

    with TestClient(create_app()) as c:
        yield c


@pytest.fixture
def auth(tenant: str, api_key: Callable[..., str]) -> dict[str, str]:
    return {"Authorization": "Bearer " + api_key(tenant)}


def _tilted() -> bytes:
    poly = circle(CENTRE, 5.0, 0.0)
    pts = np.asarray(poly).reshape(-1, 3)
    pts[:, 2] = pts[:, 0] * 0.5  # a contour that is not axial
    return rtstruct([(1, "Lung_L", [list(pts.ravel()), circle(CENTRE, 5.0, 4.0)])])


@pytest.mark.parametrize(
    ("data", "needle"),
    [
        (b"\x00" * 300, "not readable DICOM"),
        (rtstruct([(1, "Lung_L", sphere_contours(CENTRE, 5.0))], modality="CT"),
         "not an RT Structure Set"),
        (_tilted(), "not in an axial plane"),
        (rtstruct([(1, "Lung_L", [circle(CENTRE, 5.0, 0.0)])]), "one plane"),
        (rtstruct([(1, "Lung_L", [circle(CENTRE, 5.0, 0.0), circle(CENTRE, 5.0, 2.0),
                                  circle(CENTRE, 5.0, 5.0)])]), "evenly spaced"),
    ],
)  # fmt: skip
def test_malformed_structure_sets_are_422_and_store_nothing(
    client: TestClient, auth: dict[str, str], data: bytes, needle: str
) -> None:
    files = [("files", ("rs.dcm", data, "application/dicom"))]
    r = client.post("/v1/anatomies", files=files, headers=auth)
    assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json"
    body = r.json()
    assert body["errors"][0]["field"] == "body.files[0]" and needle in body["detail"], body
    assert client.get("/v1/anatomies", headers=auth).json()["items"] == []


def test_a_structure_set_upload_is_accepted_for_the_worker(
    client: TestClient, auth: dict[str, str]
) -> None:
    r = client.post("/v1/anatomies", files=[("files", ("rs.dcm", lung_rtstruct(),
                    "application/dicom"))], headers=auth)  # fmt: skip
    assert r.status_code == 201, r.text
    ana = r.json()
    assert ana["status"] == "processing" and ana["source"]["format"] == "rtstruct"
    assert ana["source"]["default_table"] is True
    assert ana["source"]["label_table"] == {
        "1": {"structure": "lungs", "role": "boundary"},
        "7": {"structure": "airways", "role": "obstacle"},
    }
    assert [s["name"] for s in ana["source"]["segments"]] == ["Lung_R", "Trachea", "PTV"]
