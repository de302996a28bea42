"""VTK surface models in: files written by the VTK library itself (a dev dependency) in every
legacy and XML layout, read back by Capstan's own reader and compared with what was written."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
import trimesh
import vtk
from fastapi.testclient import TestClient
from vtk.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray, vtk_to_numpy

from services.anatomy.ingest import MeshValidationError, load_mesh
from services.anatomy.vtk_models import VtkModelError, read_vtk_model

SPHERE = trimesh.creation.icosphere(subdivisions=2, radius=7.25)
SPHERE.apply_translation([10.125, -20.5, 30.0])


def polydata(
    verts: npt.NDArray[np.float64], polys: list[list[int]], strips: list[list[int]] = ()
) -> vtk.vtkPolyData:
    pts = vtk.vtkPoints()
    pts.SetData(numpy_to_vtk(np.ascontiguousarray(verts, dtype=np.float64), deep=True))
    pd = vtk.vtkPolyData()
    pd.SetPoints(pts)
    for cells, setter in ((polys, pd.SetPolys), (strips, pd.SetStrips)):
        if not cells:
            continue
        arr = vtk.vtkCellArray()
        offsets = np.concatenate([[0], np.cumsum([len(c) for c in cells])]).astype(np.int64)
        conn = np.concatenate([np.asarray(c) for c in cells]).astype(np.int64)
        arr.SetData(
            numpy_to_vtkIdTypeArray(offsets, deep=True), numpy_to_vtkIdTypeArray(conn, deep=True)
        )
        setter(arr)
    return pd


def sphere_polydata() -> vtk.vtkPolyData:
    return polydata(SPHERE.vertices, SPHERE.faces.tolist())


def box_of_quads() -> vtk.vtkPolyData:
    """A closed 4 x 6 x 8 mm box made of six outward quads (polygons to triangulate)."""
    v = np.array([[x, y, z] for z in (0, 8) for y in (0, 6) for x in (0, 4)], dtype=np.float64)
    quads = [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]]
    return polydata(v + np.array([1.5, 2.5, 3.5]), quads)


def legacy_bytes(
    pd: vtk.vtkPolyData, tmp: Path, *, binary: bool, version: int | None, header: str = "vtk output"
) -> bytes:
    w = vtk.vtkPolyDataWriter()
    w.SetInputData(pd)
    path = tmp / "m.vtk"
    w.SetFileName(str(path))
    w.SetHeader(header)
    if binary:
        w.SetFileTypeToBinary()
    if version is not None:
        w.SetFileVersion(version)
    assert w.Write() == 1
    return path.read_bytes()


def vtp_bytes(
    pd: vtk.vtkPolyData,
    tmp: Path,
    *,
    mode: str,
    zlib: bool = False,
    raw: bool = False,
    header64: bool = False,
    big: bool = False,
) -> bytes:
    w = vtk.vtkXMLPolyDataWriter()
    w.SetInputData(pd)
    path = tmp / "m.vtp"
    w.SetFileName(str(path))
    {
        "ascii": w.SetDataModeToAscii,
        "binary": w.SetDataModeToBinary,
        "appended": w.SetDataModeToAppended,
    }[mode]()
    w.SetEncodeAppendedData(not raw)
    if zlib:
        w.SetCompressorTypeToZLib()
        w.SetBlockSize(512)  # several blocks per array
    else:
        w.SetCompressorTypeToNone()
    if header64:
        w.SetHeaderTypeToUInt64()
    if big:
        w.SetByteOrderToBigEndian()
    assert w.Write() == 1
    return path.read_bytes()


def with_space(pd: vtk.vtkPolyData, space: str) -> vtk.vtkPolyData:
    s = vtk.vtkStringArray()
    s.SetName("SPACE")
    s.InsertNextValue(space)
    pd.GetFieldData().AddArray(s)
    return pd


def _sorted_rows(a: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """Rows in a fixed order (by coordinates rounded to 1e-6 mm, so values equal but for
    the last bits of a decimal round trip sort the same)."""
    a = np.asarray(a, dtype=np.float64)
    return a[np.lexsort(np.round(a, 6).T[::-1])]


def _canonical(faces: npt.NDArray[np.int64]) -> set[tuple[int, int, int]]:
    """Each triangle by its smallest index first, winding kept."""
    out = set()
    for f in faces.tolist():
        k = f.index(min(f))
        out.add(tuple(f[k:] + f[:k]))
    return out


def vtk_triangles(pd: vtk.vtkPolyData) -> npt.NDArray[np.int64]:
    """VTK's own triangulation of the same cells (the independent expectation)."""
    tf = vtk.vtkTriangleFilter()
    tf.SetInputData(pd)
    tf.PassVertsOff()
    tf.PassLinesOff()
    tf.Update()
    out = tf.GetOutput()
    cells = out.GetPolys()
    conn = vtk_to_numpy(cells.GetConnectivityArray()).astype(np.int64)
    assert np.all(np.diff(vtk_to_numpy(cells.GetOffsetsArray())) == 3)
    return conn.reshape(-1, 3)


LEGACY = [
    pytest.param(False, None, id="ascii-5.1"),
    pytest.param(True, None, id="binary-5.1"),
    pytest.param(False, 42, id="ascii-4.2"),
    pytest.param(True, 42, id="binary-4.2"),
]
XML = [
    pytest.param({"mode": "ascii"}, id="ascii"),
    pytest.param({"mode": "binary"}, id="base64"),
    pytest.param({"mode": "binary", "zlib": True}, id="base64-zlib"),
    pytest.param({"mode": "appended", "raw": True}, id="appended-raw"),
    pytest.param({"mode": "appended"}, id="appended-base64"),
    pytest.param(
        {"mode": "appended", "raw": True, "zlib": True, "header64": True},
        id="appended-raw-zlib-uint64",
    ),
    pytest.param({"mode": "appended", "zlib": True, "big": True}, id="appended-base64-zlib-be"),
    pytest.param({"mode": "binary", "header64": True, "big": True}, id="base64-uint64-be"),
]


@pytest.mark.parametrize(("binary", "version"), LEGACY)
def test_legacy_vtk_sphere_reads_back_exactly(
    tmp_path: Path, binary: bool, version: int | None
) -> None:
    data = legacy_bytes(sphere_polydata(), tmp_path, binary=binary, version=version)
    model = read_vtk_model(data, "vtk", 10_000)
    np.testing.assert_allclose(model.vertices_mm, SPHERE.vertices, atol=1e-9, rtol=0)
    assert _canonical(model.faces) == _canonical(SPHERE.faces)
    assert model.space is None
    s = load_mesh(data, "sphere.vtk", role="boundary", structure="s", max_triangles=10_000)
    assert s.watertight and s.triangle_count == len(SPHERE.faces) and s.source_frame == "LPS"
    np.testing.assert_allclose(
        _sorted_rows(s.mesh.vertices), _sorted_rows(SPHERE.vertices), atol=1e-9, rtol=0
    )


@pytest.mark.parametrize("opts", XML)
def test_vtp_sphere_reads_back_exactly(tmp_path: Path, opts: dict[str, Any]) -> None:
    data = vtp_bytes(sphere_polydata(), tmp_path, **opts)
    model = read_vtk_model(data, "vtp", 10_000)
    np.testing.assert_allclose(model.vertices_mm, SPHERE.vertices, atol=1e-9, rtol=0)
    assert _canonical(model.faces) == _canonical(SPHERE.faces)
    s = load_mesh(data, "sphere.vtp", role="boundary", structure="s", max_triangles=10_000)
    assert s.watertight and s.triangle_count == len(SPHERE.faces)


def _area_vector(
    v: npt.NDArray[np.float64], faces: npt.NDArray[np.int64]
) -> npt.NDArray[np.float64]:
    """Sum of the triangles' area vectors: a planar polygon's area times its normal, whatever
    the triangulation."""
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    return 0.5 * np.cross(b - a, c - a).sum(axis=0)


@pytest.mark.parametrize("fmt", ["vtk", "vtp"])
def test_polygons_and_strips_are_triangulated_like_vtk(tmp_path: Path, fmt: str) -> None:
    rng = np.random.default_rng(3)
    angles = np.linspace(0, 2 * np.pi, 6)[:-1]
    pentagon = np.stack([3 * np.cos(angles), 3 * np.sin(angles), np.full(5, 2.0)], axis=1)
    v = np.vstack([pentagon, rng.normal(size=(7, 3))])
    write = (
        (lambda pd: legacy_bytes(pd, tmp_path, binary=True, version=None))
        if fmt == "vtk"
        else (lambda pd: vtp_bytes(pd, tmp_path, mode="appended", raw=True))
    )
    strips = polydata(v, [], strips=[[4, 5, 6, 7, 8, 9, 10], [0, 2, 11]])
    got = read_vtk_model(write(strips), fmt, 100).faces
    assert _canonical(got) == _canonical(vtk_triangles(strips))  # winding alternates
    polygon = polydata(v, [[0, 1, 2, 3, 4], [5, 6, 7]])
    got = read_vtk_model(write(polygon), fmt, 100).faces
    assert len(got) == 3 + 1
    np.testing.assert_allclose(
        _area_vector(v, got), _area_vector(v, vtk_triangles(polygon)), atol=1e-12, rtol=0
    )

    box = box_of_quads()
    s = load_mesh(
        vtp_bytes(box, tmp_path, mode="ascii")
        if fmt == "vtp"
        else legacy_bytes(box, tmp_path, binary=False, version=42),
        f"box.{fmt}",
        role="boundary",
        structure="box",
        max_triangles=100,
    )
    assert s.watertight and s.triangle_count == 12
    assert s.mesh.volume == pytest.approx(4 * 6 * 8, rel=1e-12)  # outward: positive volume


def test_the_file_states_its_frame(tmp_path: Path) -> None:
    ras = legacy_bytes(
        sphere_polydata(), tmp_path, binary=True, version=None, header="3D Slicer output. SPACE=RAS"
    )
    s = load_mesh(ras, "s.vtk", role="obstacle", structure="s", max_triangles=10_000)
    assert s.source_frame == "RAS"
    expected_lps = SPHERE.vertices * [-1.0, -1.0, 1.0]
    np.testing.assert_allclose(
        _sorted_rows(s.mesh.vertices), _sorted_rows(expected_lps), atol=1e-9, rtol=0
    )
    assert s.mesh.volume > 0  # a half turn keeps the winding outward
    lps = vtp_bytes(with_space(sphere_polydata(), "LPS"), tmp_path, mode="binary", zlib=True)
    assert read_vtk_model(lps, "vtp", 10_000).space == "LPS"
    with pytest.raises(MeshValidationError, match="states SPACE=LPS, not RAS") as exc:
        load_mesh(lps, "s.vtp", role="obstacle", structure="s", max_triangles=10_000, frame="RAS")
    assert exc.value.field == "frame"
    ras_vtp = vtp_bytes(with_space(sphere_polydata(), "RAS"), tmp_path, mode="ascii")
    s = load_mesh(
        ras_vtp, "s.vtp", role="obstacle", structure="s", max_triangles=10_000, frame="RAS"
    )
    np.testing.assert_allclose(
        _sorted_rows(s.mesh.vertices), _sorted_rows(expected_lps), atol=1e-9, rtol=0
    )


def _damaged(tmp_path: Path) -> list[tuple[str, bytes, str]]:
    good_vtk = legacy_bytes(sphere_polydata(), tmp_path, binary=True, version=None)
    good_vtp = vtp_bytes(sphere_polydata(), tmp_path, mode="appended", raw=True, zlib=True)
    lines_only = polydata(SPHERE.vertices, [])
    return [
        ("vtk", b"hello", "first line must be"),
        ("vtk", good_vtk[: len(good_vtk) // 2], "truncated"),
        ("vtk", good_vtk.replace(b"POLYDATA", b"UNSTRUCTURED_GRID", 1), "not POLYDATA"),
        ("vtk", legacy_bytes(lines_only, tmp_path, binary=False, version=None), "no triangles"),
        ("vtp", b"<VTKFile type='PolyData'><PolyData>", "not well-formed XML"),
        ("vtp", good_vtp[: len(good_vtp) - 200] + b"</AppendedData></VTKFile>", "truncated"),
        ("vtp", b'<!DOCTYPE x [<!ENTITY a "aa">]><VTKFile/>', "DOCTYPE"),
        ("vtp", b"solid x\nendsolid x\n", "not a VTK XML file"),
        ("vtp", good_vtp.replace(b"vtkZLibDataCompressor", b"vtkLZ4DataCompressor"), "zlib"),
    ]


def test_damaged_files_are_refused_with_a_reason(tmp_path: Path) -> None:
    for fmt, data, needle in _damaged(tmp_path):
        with pytest.raises(MeshValidationError) as exc:
            load_mesh(data, f"m.{fmt}", role="obstacle", structure="m", max_triangles=10_000)
        assert needle in exc.value.message, (fmt, needle, exc.value.message)
    with pytest.raises(VtkModelError, match="more than the allowed 100"):
        read_vtk_model(vtp_bytes(sphere_polydata(), tmp_path, mode="ascii"), "vtp", 100)


# ------------------------------------------------------------------ the upload over HTTP


@pytest.fixture
def client(service_settings: None) -> Iterator[TestClient]:
    from api.planning_app import create_app

    with TestClient(create_app()) as c:
        yield c


@pytest.fixture
def auth(tenant: str, api_key: Callable[..., str]) -> dict[str, str]:
    return {"Authorization": "Bearer " + api_key(tenant)}


def test_vtk_models_upload_in_lps_and_bad_ones_are_422(
    client: TestClient, auth: dict[str, str], tmp_path: Path
) -> None:
    ras = vtp_bytes(with_space(sphere_polydata(), "RAS"), tmp_path, mode="appended")
    box = legacy_bytes(box_of_quads(), tmp_path, binary=True, version=None)
    files = [
        ("files", ("lung.vtp", ras, "application/octet-stream")),
        ("files", ("box.vtk", box, "application/octet-stream")),
    ]
    form = {"roles": ["boundary", "obstacle"], "structures": ["lung", "box"]}
    r = client.post("/v1/anatomies", files=files, data=form, headers=auth)
    assert r.status_code == 201, r.text
    by_name = {s["name"]: s for s in r.json()["structures"]}
    lo, hi = SPHERE.bounds * [-1.0, -1.0, 1.0]
    assert np.allclose(by_name["lung"]["bounds_mm"], [np.minimum(lo, hi), np.maximum(lo, hi)])
    assert by_name["lung"]["format"] == "vtp" and by_name["box"]["triangle_count"] == 12
    assert np.allclose(by_name["box"]["bounds_mm"], [[1.5, 2.5, 3.5], [5.5, 8.5, 11.5]])

    before = client.get("/v1/anatomies", headers=auth).json()["items"]
    bad = [("files", ("lung.vtp", ras[:-300], "application/octet-stream"))]
    r = client.post(
        "/v1/anatomies",
        files=bad,
        data={"roles": ["boundary"], "structures": ["lung"]},
        headers=auth,
    )
    assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json"
    assert r.json()["errors"][0]["field"] == "body.files[0]", r.text
    assert client.get("/v1/anatomies", headers=auth).json()["items"] == before
