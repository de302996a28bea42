"""Plan exports and Slicer markups input in the core: each file read back by its own reader.

The solutions are exact arcs with the force model's own profile (tests/viewer_data.py), so
every coordinate a reader returns can be compared with the solution's to 1e-6 mm (STL stores
float32: there the bound is float32's resolution).
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any

import jsonschema_rs
import numpy as np
import pydicom
import pytest
import trimesh
import vtk
from vtk.util.numpy_support import vtk_to_numpy

from schemas.markups import PlanMarkups
from schemas.planning import PlanningProblem, Solution, SphereObstacle
from services.anatomy.frames import from_lps, to_lps
from services.exports import EXPORT_FORMATS, NeedleTrack, needle_track, render
from services.exports.formats import SLICER_MARKUPS_SCHEMA
from services.exports.rtstruct import RT_STRUCTURE_SET_STORAGE
from services.exports.tube import DEFAULT_SIDES, tube_mesh
from services.planning.markups import MarkupsError, apply_markups, read_markups
from tests.viewer_data import arc_solution

SCHEMA = json.loads(
    (Path(__file__).parent / "data" / "slicer-markups-schema-v1.0.3.json").read_text()
)
SPHERE = SphereObstacle(center_mm=(45.0, 30.0, 40.0), radius_mm=5.0)
DIAMETER_MM = 1.2


@pytest.fixture(scope="module")
def solution() -> Solution:
    # straight, a 0.02 1/mm arc (radius 50 mm), straight: 60 mm from (30, 30, 4) along +z
    return arc_solution(0, 0.5, [(20.0, 0.0), (30.0, 0.02), (10.0, 0.0)])


@pytest.fixture(scope="module")
def track(solution: Solution) -> NeedleTrack:
    return needle_track(solution, name="plan-t-solution-0", outer_diameter_mm=DIAMETER_MM,
                        spheres=[SPHERE])  # fmt: skip


def closed_form_s_mm(solution: Solution) -> np.ndarray:
    """Arc length of each stored point: arc_solution samples every segment uniformly."""
    out = [0.0]
    start = 0.0
    for seg in solution.segments:
        n = max(1, math.ceil(seg.length_mm / 0.5))
        out.extend(start + seg.length_mm * j / n for j in range(1, n + 1))
        start += seg.length_mm
    return np.array(out)


def test_track_values_follow_the_path_and_the_profile(
    solution: Solution, track: NeedleTrack
) -> None:
    pts = np.asarray(solution.points_mm)
    np.testing.assert_array_equal(track.points_mm, pts)
    np.testing.assert_allclose(track.s_mm, closed_form_s_mm(solution), atol=1e-6)
    assert solution.profile is not None
    prof_s = np.asarray(solution.profile.s_mm)
    f = np.asarray(solution.profile.normal_force_mN_per_mm)
    assert track.normal_force_mN_per_mm is not None
    # straight segments carry no normal force; the arc does (kappa * n > 0)
    straight = (track.s_mm < 20.0 - 1e-6) | (track.s_mm > 50.0 + 1e-6)
    assert np.all(track.normal_force_mN_per_mm[straight] == 0.0)
    inside = (track.s_mm > 20.0 + 1e-6) & (track.s_mm < 50.0 - 1e-6)
    assert np.all(track.normal_force_mN_per_mm[inside] > 0.0)
    arc = (prof_s > 20.0) & (prof_s < 50.0)
    np.testing.assert_allclose(
        track.normal_force_mN_per_mm[inside],
        np.interp(track.s_mm[inside], prof_s[arc], f[arc]),
        rtol=1e-6,
    )
    assert track.clearance_mm is not None
    expected = np.linalg.norm(pts - np.array(SPHERE.center_mm), axis=1) - 5.0 - DIAMETER_MM / 2
    np.testing.assert_allclose(track.clearance_mm, expected, atol=1e-9)


def test_slicer_curve_validates_against_slicers_schema(
    solution: Solution, track: NeedleTrack
) -> None:
    doc = json.loads(render(track, "mrk"))
    jsonschema_rs.Draft7Validator(SCHEMA).validate(doc)
    (curve,) = doc["markups"]
    assert curve["type"] == "Curve" and curve["coordinateSystem"] == "LPS"
    got = np.array([cp["position"] for cp in curve["controlPoints"]])
    np.testing.assert_allclose(got, np.asarray(solution.points_mm), atol=1e-6, rtol=0)
    per_point = {m["name"]: m for m in curve["measurements"] if "controlPointValues" in m}
    assert set(per_point) == {"s_mm", "normal_force_mN_per_mm", "axial_force_mN", "clearance_mm"}
    for name, m in per_point.items():
        np.testing.assert_allclose(m["controlPointValues"], getattr(track, name), atol=1e-9)
    assert {m["name"]: m.get("value") for m in curve["measurements"]}["length"] == pytest.approx(
        60.0
    )


def read_vtp(data: bytes) -> Any:
    reader = vtk.vtkXMLPolyDataReader()
    reader.ReadFromInputStringOn()
    reader.SetInputString(data.decode())
    reader.Update()
    return reader.GetOutput()


def test_vtp_read_by_vtk(solution: Solution, track: NeedleTrack) -> None:
    poly = read_vtp(render(track, "vtp"))
    pts = vtk_to_numpy(poly.GetPoints().GetData())
    np.testing.assert_allclose(pts, np.asarray(solution.points_mm), atol=1e-6, rtol=0)
    assert poly.GetNumberOfLines() == 1 and poly.GetNumberOfCells() == 1
    ids = poly.GetCell(0).GetPointIds()
    assert [ids.GetId(i) for i in range(ids.GetNumberOfIds())] == list(range(len(pts)))
    data = poly.GetPointData()
    for name in ("s_mm", "normal_force_mN_per_mm", "axial_force_mN", "clearance_mm"):
        np.testing.assert_allclose(
            vtk_to_numpy(data.GetArray(name)), getattr(track, name), atol=1e-9
        )
    assert data.GetScalars().GetName() == "normal_force_mN_per_mm"
    assert poly.GetFieldData().GetAbstractArray("SPACE").GetValue(0) == "LPS"


def distance_to_polyline(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.einsum("pij,ij->pi", points[:, None, :] - a[None], ab) / np.einsum("ij,ij->i", ab, ab)
    closest = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=2).min(axis=1)


def test_stl_tube_is_watertight_with_the_needle_radius(
    solution: Solution, track: NeedleTrack
) -> None:
    data = render(track, "stl")
    assert data[:80].startswith(b"SPACE=LPS")
    mesh = trimesh.load(io.BytesIO(data), file_type="stl")
    assert isinstance(mesh, trimesh.Trimesh)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    line = np.asarray(solution.points_mm)
    d = distance_to_polyline(np.asarray(mesh.vertices), line)
    caps = d < 0.1
    assert caps.sum() == 2  # the two cap centres, on the centreline
    np.testing.assert_allclose(d[~caps], DIAMETER_MM / 2, atol=1e-4)  # float32 coordinates
    polygon_area = (
        0.5 * DEFAULT_SIDES * (DIAMETER_MM / 2) ** 2 * math.sin(2 * math.pi / DEFAULT_SIDES)
    )
    assert mesh.volume == pytest.approx(polygon_area * 60.0, rel=1e-3)


def test_csv_read_by_the_csv_module(solution: Solution, track: NeedleTrack) -> None:
    rows = list(csv.DictReader(io.StringIO(render(track, "csv").decode())))
    assert list(rows[0]) == ["s_mm", "x_mm", "y_mm", "z_mm", "normal_force_mN_per_mm",
                             "axial_force_mN", "clearance_mm"]  # fmt: skip
    xyz = np.array([[float(r["x_mm"]), float(r["y_mm"]), float(r["z_mm"])] for r in rows])
    np.testing.assert_allclose(xyz, np.asarray(solution.points_mm), atol=1e-6, rtol=0)
    for name in ("s_mm", "normal_force_mN_per_mm", "axial_force_mN", "clearance_mm"):
        np.testing.assert_array_equal([float(r[name]) for r in rows], getattr(track, name))


def test_csv_without_a_profile_or_spheres_leaves_those_cells_empty(solution: Solution) -> None:
    bare = needle_track(
        solution.model_copy(update={"profile": None}), name="n", outer_diameter_mm=1.0
    )
    rows = list(csv.DictReader(io.StringIO(render(bare, "csv").decode())))
    assert {r["normal_force_mN_per_mm"] for r in rows} == {""} and {
        r["clearance_mm"] for r in rows
    } == {""}
    poly = read_vtp(render(bare, "vtp"))
    assert poly.GetPointData().GetNumberOfArrays() == 1  # s_mm only


def test_rtstruct_read_by_pydicom(solution: Solution, track: NeedleTrack) -> None:
    data = render(track, "rtstruct")
    assert render(track, "rtstruct") == data  # UIDs derive from the solution: same file again
    ds = pydicom.dcmread(io.BytesIO(data))
    assert ds.file_meta.TransferSyntaxUID == pydicom.uid.ExplicitVRLittleEndian
    assert ds.SOPClassUID == RT_STRUCTURE_SET_STORAGE == ds.file_meta.MediaStorageSOPClassUID
    assert ds.Modality == "RTSTRUCT"
    for uid in (ds.SOPInstanceUID, ds.StudyInstanceUID, ds.SeriesInstanceUID):
        assert pydicom.uid.UID(uid).is_valid
    frame = ds.ReferencedFrameOfReferenceSequence[0].FrameOfReferenceUID
    (roi,) = ds.StructureSetROISequence
    assert roi.ReferencedFrameOfReferenceUID == frame and roi.ROIName == "needle"
    (roi_contour,) = ds.ROIContourSequence
    assert roi_contour.ReferencedROINumber == roi.ROINumber
    assert ds.RTROIObservationsSequence[0].ReferencedROINumber == roi.ROINumber
    contours = roi_contour.ContourSequence
    # one contour per 1 mm plane across the needle's z extent (z from 4 - r to ~64)
    tube = tube_mesh(np.asarray(solution.points_mm), DIAMETER_MM / 2)
    zs = tube.vertices_mm[:, 2]
    assert len(contours) == len(np.arange(math.floor(zs.min()) + 0.5, zs.max(), 1.0))
    reference = trimesh.Trimesh(tube.vertices_mm, tube.faces, process=False)
    line = np.asarray(solution.points_mm)
    for c in contours:
        assert c.ContourGeometricType == "CLOSED_PLANAR"
        pts = np.array(c.ContourData, dtype=float).reshape(-1, 3)
        assert len(pts) == c.NumberOfContourPoints >= 3
        z = pts[0, 2]
        assert np.all(pts[:, 2] == z) and (z - 0.5) % 1.0 == pytest.approx(0.0, abs=1e-6)
        # the same plane cut by trimesh's own slicer gives the same points
        segments = trimesh.intersections.mesh_plane(reference, [0, 0, 1], [0, 0, z])
        ends = segments.reshape(-1, 3)
        nearest = np.linalg.norm(pts[:, None, :] - ends[None], axis=2).min(axis=1)
        assert nearest.max() < 1e-6
        assert distance_to_polyline(pts, line).max() <= DIAMETER_MM / 2 + 1e-6


def test_every_format_is_registered_with_its_media_type() -> None:
    assert {f.name: f.media_type for f in EXPORT_FORMATS.values()} == {
        "mrk": "application/vnd.slicer.markups+json",
        "vtp": "application/vnd.vtk.vtp+xml",
        "stl": "model/stl",
        "csv": "text/csv",
        "rtstruct": "application/dicom",
    }


# ------------------------------------------------------------------------- markups in


def point_list(name: str, points: list[tuple[str, list[float]]], system: str = "LPS",
               units: Any = "mm") -> dict[str, Any]:  # fmt: skip
    return {
        "type": "Fiducial",
        "name": name,
        "coordinateSystem": system,
        "coordinateUnits": units,
        "controlPoints": [
            {"id": str(i), "label": label, "position": p, "positionStatus": "defined"}
            for i, (label, p) in enumerate(points)
        ],
        "display": {"visibility": True, "color": [1.0, 0.5, 0.5]},
    }


def line(name: str, a: list[float], b: list[float], system: str = "LPS") -> dict[str, Any]:
    doc = point_list(name, [("", a), ("", b)], system)
    doc["type"] = "Line"
    return doc


def document(*markups: dict[str, Any]) -> dict[str, Any]:
    doc = {"@schema": SLICER_MARKUPS_SCHEMA, "markups": list(markups)}
    jsonschema_rs.Draft7Validator(SCHEMA).validate(doc)  # a file Slicer could have written
    return doc


def test_frames_convert_ras_to_lps_and_back() -> None:
    p = np.array([[12.5, -3.0, 40.0], [0.0, 7.0, -1.0]])
    np.testing.assert_array_equal(to_lps(p, "RAS"), [[-12.5, 3.0, 40.0], [-0.0, -7.0, -1.0]])
    np.testing.assert_array_equal(from_lps(to_lps(p, "RAS"), "RAS"), p)
    np.testing.assert_array_equal(to_lps(p, "LPS"), p)


def test_markups_fill_the_problem_in_lps() -> None:
    markups = PlanMarkups.model_validate({"documents": [
        document(point_list("F", [("target", [-30.0, -30.0, 92.0]), ("other", [1.0, 2.0, 3.0])],
                            system="RAS")),
        document(line("insertion", [30.0, 30.0, 4.0], [30.0, 30.0, 14.0]),
                 point_list("candidates", [("c1", [31000.0, 30000.0, 4000.0]),
                                           ("c2", [29000.0, 30000.0, 4000.0])], units="um")),
    ]})  # fmt: skip
    points = read_markups(markups)
    assert points.target_mm == (30.0, 30.0, 92.0)  # RAS (-30, -30) is LPS (30, 30)
    assert points.insertion_mm == (30.0, 30.0, 4.0)  # the line's first point
    assert points.insertion_direction == (0.0, 0.0, 1.0)
    assert points.candidates_mm == [(31.0, 30.0, 4.0), (29.0, 30.0, 4.0)]
    fields = {"workspace": {"min_mm": [0, 0, 0], "max_mm": [60, 60, 100]}, "objective": "length",
              "insertion": {"max_angle_deg": 20.0}}  # fmt: skip
    problem = PlanningProblem.model_validate(apply_markups(fields, points, override=False))
    assert problem.target.position_mm == (30.0, 30.0, 92.0)
    assert problem.insertion.position_mm == (30.0, 30.0, 4.0)
    assert problem.insertion.direction == (0.0, 0.0, 1.0)
    assert problem.insertion.max_angle_deg == 20.0
    assert len(problem.insertion.candidates_mm) == 2


def test_a_point_list_named_for_a_role_and_an_entry_label() -> None:
    markups = PlanMarkups.model_validate({"documents": [document(
        point_list("Target", [("F-1", [1.0, 2.0, 3.0])]),
        point_list("points", [("ENTRY ", [4.0, 5.0, 6.0])]),
        line("insertion", [0.0, 0.0, 0.0], [3.0, 4.0, 0.0]),
    )]})  # fmt: skip
    points = read_markups(markups)
    assert points.target_mm == (1.0, 2.0, 3.0)
    assert points.insertion_mm == (4.0, 5.0, 6.0)  # a labelled point wins over the line's start
    assert points.insertion_direction == pytest.approx((0.6, 0.8, 0.0))


@pytest.mark.parametrize(
    ("markups", "where", "text"),
    [
        ([point_list("a", [("target", [0, 0, 1]), ("target", [0, 0, 2])])], "markups", "2 points"),
        ([line("insertion", [1, 1, 1], [1, 1, 1])], "markups.documents[0].markups[0]", "coincide"),
        ([point_list("a", [("nothing", [0, 0, 1])])], "markups", "no control point"),
        ([point_list("a", [("target", [0, 0, 1])], units=["cm", "UCUM", "centimeter"])],
         "markups.documents[0].markups[0].coordinateUnits", "cm"),
    ],
)  # fmt: skip
def test_markups_that_cannot_fill_the_problem(markups: list[Any], where: str, text: str) -> None:
    with pytest.raises(MarkupsError) as err:
        read_markups(PlanMarkups.model_validate({"documents": [document(*markups)]}))
    assert err.value.field == where and text in err.value.message


def test_a_value_given_twice_is_refused_unless_overriding() -> None:
    points = read_markups(PlanMarkups.model_validate(
        {"documents": [document(point_list("x", [("target", [1.0, 2.0, 3.0])]))]}))  # fmt: skip
    fields = {"target": {"position_mm": [9.0, 9.0, 9.0]}}
    with pytest.raises(MarkupsError) as err:
        apply_markups(fields, points, override=False, prefix="body.")
    assert err.value.field == "body.target.position_mm"
    assert apply_markups(fields, points, override=True)["target"]["position_mm"] == [1.0, 2.0, 3.0]
    assert fields == {"target": {"position_mm": [9.0, 9.0, 9.0]}}  # the input is not changed


def test_capstan_plan_markups_override_the_scene(tmp_path: Path) -> None:
    from services.cli.evaluate import InputError
    from services.cli.plan import load_scene

    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps({
        "workspace": {"min_mm": [0, 0, 0], "max_mm": [60, 60, 100]},
        "target": {"position_mm": [30, 30, 92]},
        "insertion": {"position_mm": [30, 30, 4], "max_angle_deg": 45},
        "objective": "length",
    }))  # fmt: skip
    points = tmp_path / "points.mrk.json"
    points.write_text(json.dumps(document(
        point_list("F", [("target", [-20.0, -31.0, 90.0]), ("entry", [-29.0, -30.0, 5.0])],
                   system="RAS"))))  # fmt: skip
    problem, _, _ = load_scene(
        scene, time_limit_s=None, objective=None, parameter_set=None, seed=None, markups=[points]
    )
    assert problem.target.position_mm == (20.0, 31.0, 90.0)
    assert problem.insertion.position_mm == (29.0, 30.0, 5.0)
    assert problem.insertion.max_angle_deg == 45.0
    points.write_text(json.dumps({"markups": []}))
    with pytest.raises(InputError, match="invalid markups"):
        load_scene(scene, time_limit_s=None, objective=None, parameter_set=None, seed=None,
                   markups=[points])  # fmt: skip
