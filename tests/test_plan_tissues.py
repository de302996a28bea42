"""Tissue regions in anatomies, and plans evaluated along them (docs/tissues.md).

A tissue structure must leave the planner's geometry untouched (same grids, same
solutions for a seed) while each certified solution is re-evaluated with the tissue table
along the regions it crosses. The independent expectation for the tissue-aware numbers is the
force model's own evaluate_tissues, run here on the wire solution's segments.
"""

from __future__ import annotations

import dataclasses
import io
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from schemas.forcemodel import FrictionParameters
from schemas.planning import InsertionSite, PlanningProblem, Solution, Target, Workspace
from services.anatomy.ingest import Anatomy, MeshValidationError, Structure, load_mesh
from services.anatomy.prepared import PreparationParameters, PreparedAnatomy, prepare_anatomy
from services.anatomy.tissue_regions import PathArc, TissueRegion, tissue_intervals
from services.cli.evaluate import InputError
from services.cli.plan import load_scene
from services.forcemodel.path import SegmentPath
from services.forcemodel.presets import get_preset
from services.forcemodel.tissues import TissueTable, evaluate_tissues
from services.planning import warmup
from services.planning.anytime import run_anytime
from services.planning.geometry import Segment
from services.planning.tissues import plan_tissues

CENTRE = (58.0, 50.0, 50.0)
TARGET = (80.0, 50.0, 50.0)
TUMOUR_R = 8.0
DEFAULT = get_preset("shear-double").with_shear_force(20.0)
STIFF = dataclasses.replace(
    DEFAULT,
    pierce_force_rot_mN=3 * DEFAULT.pierce_force_rot_mN,
    pierce_force_norot_mN=3 * DEFAULT.pierce_force_norot_mN,
    mu_rot=3 * DEFAULT.mu_rot,
    mu_norot=3 * DEFAULT.mu_norot,
    f_c_rot_mN_per_mm=3 * DEFAULT.f_c_rot_mN_per_mm,
    f_c_norot_mN_per_mm=3 * DEFAULT.f_c_norot_mN_per_mm,
    shear_force_mN_per_mm=40.0,
)
"""Every friction parameter of the tumour three times the default's: the axial force, and
with it the normal force on every curved stretch, can only grow."""


def _stl(mesh: trimesh.Trimesh) -> bytes:
    data: bytes = mesh.export(file_type="stl")
    return data


def _tumour_mesh() -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=2, radius=TUMOUR_R)
    m.apply_translation(TARGET)
    return m


def _structures() -> tuple[Structure, Structure, Structure]:
    pleura = trimesh.creation.icosphere(subdivisions=3, radius=42.0)
    pleura.apply_translation(CENTRE)
    vessel = trimesh.creation.cylinder(
        radius=3.0, segment=np.array([[58.0, 48.0, 25.0], [58.0, 48.0, 75.0]]), sections=48
    )
    return (
        load_mesh(_stl(pleura), "p.stl", role="boundary", structure="pleura", max_triangles=10**5),
        load_mesh(_stl(vessel), "v.stl", role="obstacle", structure="vessel", max_triangles=10**5),
        load_mesh(
            _stl(_tumour_mesh()), "t.stl", role="tissue", structure="nodule", max_triangles=10**5,
            tissue="tumour",
        ),
    )  # fmt: skip


@pytest.fixture(scope="module")
def anatomies() -> tuple[Anatomy, Anatomy]:
    pleura, vessel, nodule = _structures()
    return (
        Anatomy.from_structures([pleura, vessel]),
        Anatomy.from_structures([pleura, vessel, nodule]),
    )


@pytest.fixture(scope="module")
def prepared(anatomies: tuple[Anatomy, Anatomy]) -> tuple[PreparedAnatomy, PreparedAnatomy]:
    params = PreparationParameters(grid_nodes=150_000)
    return prepare_anatomy(anatomies[0], params), prepare_anatomy(anatomies[1], params)


def _problem(tumour: FrictionParameters, seed: int = 3) -> PlanningProblem:
    return PlanningProblem(
        workspace=Workspace(min_mm=(20.0, 30.0, 30.0), max_mm=(95.0, 75.0, 70.0)),
        target=Target(position_mm=TARGET),
        insertion=InsertionSite(position_mm=(26.0, 50.0, 50.0), direction=(1.0, 0.0, 0.0),
                                max_angle_deg=30.0),
        objective="force",
        friction=FrictionParameters.from_model(DEFAULT),
        tissues={"tumour": tumour},
        time_limit_s=0.6,
        seed=seed,
    )  # fmt: skip


@pytest.fixture(scope="module")
def runs(
    anatomies: tuple[Anatomy, Anatomy], prepared: tuple[PreparedAnatomy, PreparedAnatomy]
) -> tuple[list[Solution], list[Solution], str]:
    warmup()
    problem = _problem(FrictionParameters.from_model(STIFF))
    plain = run_anytime(problem, anatomies[0], prepared=prepared[0])
    tissue = run_anytime(problem, anatomies[1], prepared=prepared[1])
    assert plain.status == tissue.status == "succeeded", (plain.message, tissue.message)
    assert "tissue table not used" in plain.message
    return plain.solutions, tissue.solutions, tissue.message


def _segments(sol: Solution) -> list[Segment]:
    return [
        Segment(np.array(s.start_position_mm), np.array(s.start_tangent),
                np.array(s.bend_direction), s.curvature_per_mm, s.length_mm)
        for s in sol.segments
    ]  # fmt: skip


# ------------------------------------------------------------------------------- upload


def test_a_tissue_structure_must_be_closed_and_properly_named() -> None:
    open_cap = trimesh.creation.icosphere(subdivisions=1, radius=5.0)
    open_cap.update_faces(np.arange(len(open_cap.faces)) != 0)
    with pytest.raises(MeshValidationError, match="tissue region must be a closed surface"):
        load_mesh(_stl(open_cap), "t.stl", role="tissue", structure="nodule", max_triangles=1000)
    ball = _stl(trimesh.creation.icosphere(subdivisions=1, radius=5.0))
    for kwargs in ({"structure": "Left Nodule"}, {"structure": "n", "tissue": "default"}):
        with pytest.raises(MeshValidationError, match="is not a tissue name") as exc:
            load_mesh(ball, "t.stl", role="tissue", max_triangles=1000, **kwargs)  # type: ignore[arg-type]
        assert exc.value.field == "tissue"
    with pytest.raises(MeshValidationError, match="only a structure with role 'tissue'"):
        load_mesh(
            ball, "t.stl", role="obstacle", structure="n", tissue="tumour", max_triangles=1000
        )
    with pytest.raises(MeshValidationError, match="is not a tissue name") as exc:
        load_mesh(ball, "t.stl", role="tissue", structure="n", tissue="x" * 5000, max_triangles=9)
    assert len(exc.value.message) < 400  # a long name is not echoed whole
    s = load_mesh(ball, "t.stl", role="tissue", structure="nodule", max_triangles=1000)
    assert s.tissue == "nodule"  # the structure name, when it is a tissue name


def test_tissue_structures_are_no_geometry_but_regions(anatomies: tuple[Anatomy, Anatomy]) -> None:
    plain, with_tissue = anatomies
    assert [p.name for p in with_tissue.parts()] == [p.name for p in plain.parts()]
    assert "nodule" not in with_tissue.part_names()
    assert plain.tissue_regions() == []
    (region,) = with_tissue.tissue_regions()
    assert region.tissue == "tumour"
    # two structures of one tissue are one region: the union of both surfaces
    a, b = _tumour_mesh(), _tumour_mesh()
    b.apply_translation((0.0, 20.0, 0.0))
    twins = Anatomy.from_structures(
        [load_mesh(_stl(m), f"{i}.stl", role="tissue", structure=f"n{i}", tissue="tumour",
                   max_triangles=1000) for i, m in enumerate((a, b))]
    )  # fmt: skip
    (union,) = twins.tissue_regions()
    assert union.contains(np.array(TARGET)) and union.contains(
        np.array(TARGET) + np.array((0.0, 20.0, 0.0))
    )
    # (STL stores float32 corners: the shifted copy's volume differs in the 8th digit)
    assert union.volume_mm3 == pytest.approx(2 * region.volume_mm3, rel=1e-6)
    assert twins.content_hash != Anatomy.from_structures(
        [load_mesh(_stl(m), f"{i}.stl", role="tissue", structure=f"n{i}", tissue="lesion",
                   max_triangles=1000) for i, m in enumerate((a, b))]
    ).content_hash  # fmt: skip


# ------------------------------------------------------------------------- geometry


def test_the_preparation_is_the_same_bit_for_bit(
    prepared: tuple[PreparedAnatomy, PreparedAnatomy],
) -> None:
    a, b = prepared[0].grid, prepared[1].grid
    assert a.shape == b.shape and a.spacing_mm == b.spacing_mm
    assert np.array_equal(a.origin_mm, b.origin_mm)
    assert np.array_equal(a.obstacle_mm, b.obstacle_mm)
    assert a.boundary_mm is not None and b.boundary_mm is not None
    assert np.array_equal(a.boundary_mm, b.boundary_mm)
    assert a.obstacle_names == b.obstacle_names and a.boundary_names == b.boundary_names
    assert prepared[0].index.part_names == prepared[1].index.part_names


def test_a_tissue_sphere_leaves_the_solutions_unchanged(
    runs: tuple[list[Solution], list[Solution], str],
) -> None:
    plain, tissue, message = runs
    common = min(len(plain), len(tissue))
    assert common >= 1
    for x, y in zip(plain[:common], tissue[:common], strict=True):
        assert x.iteration == y.iteration
        assert x.segments == y.segments
        assert x.cost == y.cost and x.clearance_per_structure == y.clearance_per_structure
        assert x.tissues is None and y.tissues is not None
    assert "search optimised the default tissue's force" in message


# -------------------------------------------------------------------------- tissues


def test_tissue_aware_force_is_evaluate_tissues_on_the_solution(
    runs: tuple[list[Solution], list[Solution], str],
) -> None:
    _, solutions, _ = runs
    mesh = _tumour_mesh()
    # the region as uploaded: the STL's float32 corners, read back by trimesh
    stored = trimesh.load(io.BytesIO(_stl(mesh)), file_type="stl")
    region = TissueRegion.from_mesh("tumour", stored.vertices, stored.faces)
    kmax = _problem(FrictionParameters.from_model(STIFF)).needle.kappa_max_per_mm
    table = TissueTable(DEFAULT.with_kappa_max(kmax), {"tumour": STIFF.with_kappa_max(kmax)})
    centre = np.array(TARGET)
    normals = mesh.face_normals
    inradius = float(np.min(np.einsum("ij,ij->i", normals, mesh.triangles[:, 0] - centre)))
    # the vessel blocks the straight line: every plan bends, so the tumour's stiffer
    # parameters reach the normal force
    assert all(any(s.curvature_per_mm > 0 for s in sol.segments) for sol in solutions)
    for sol in solutions:
        assert sol.tissues is not None
        arcs = []
        for s in sol.segments:
            t = np.array(s.start_tangent) / np.linalg.norm(s.start_tangent)
            b = np.array(s.bend_direction) if s.curvature_per_mm > 0 else np.cross(t, (0, 0, 1.0))
            b = b - (b @ t) * t
            b = b / np.linalg.norm(b)
            arcs.append(PathArc(s.start_position_mm, tuple(t), tuple(b), s.curvature_per_mm,
                                s.length_mm))  # fmt: skip
        intervals = tissue_intervals(arcs, [region])
        path = SegmentPath([s.length_mm for s in sol.segments],
                           [s.curvature_per_mm for s in sol.segments])  # fmt: skip
        expected = evaluate_tissues(path, table, intervals, samples_per_mm=1.0)
        rep = sol.tissues
        assert rep.max_normal_force_mN_per_mm == pytest.approx(
            expected.evaluation.max_normal_force_mN_per_mm, rel=1e-12, abs=1e-12
        )
        assert rep.force_margin == pytest.approx(expected.force_margin, rel=1e-12)
        assert [(i.tissue, i.s_start_mm, i.s_end_mm) for i in rep.intervals] == [
            (i.tissue, pytest.approx(i.s_start_mm, abs=1e-9), pytest.approx(i.s_end_mm, abs=1e-9))
            for i in intervals
        ]
        # the target lies in the tumour: the path ends in it, after one crossing of its
        # surface, which lies between the polyhedron's in- and circumradius
        assert rep.tip_tissue == "tumour"
        assert [i.tissue for i in rep.intervals] == ["default", "tumour"]
        s_in = rep.intervals[1].s_start_mm
        ends = np.cumsum([0.0] + [a.length_mm for a in arcs])
        j = int(np.searchsorted(ends, s_in, side="right") - 1)
        j = min(j, len(arcs) - 1)
        r = float(np.linalg.norm(arcs[j].point(s_in - ends[j]) - centre))
        assert inradius - 1e-6 <= r <= TUMOUR_R + 1e-6
        # a stiffer tumour can only raise the force
        single = sol.cost.max_normal_force_mN_per_mm
        assert single is not None
        assert rep.max_normal_force_mN_per_mm > single


def test_a_tumour_with_the_default_parameters_reports_the_certified_force(
    runs: tuple[list[Solution], list[Solution], str], anatomies: tuple[Anatomy, Anatomy]
) -> None:
    _, solutions, _ = runs
    same = _problem(FrictionParameters.from_model(DEFAULT))
    kmax = same.needle.kappa_max_per_mm
    tissues = plan_tissues(same, DEFAULT.with_kappa_max(kmax), anatomies[1].tissue_regions())
    assert tissues is not None
    for sol in solutions:
        rep = tissues.report(_segments(sol))
        assert rep.tip_tissue == "tumour"
        # the path is cut at the crossing, so equal up to the rounding of the extra piece
        assert rep.max_normal_force_mN_per_mm == pytest.approx(
            sol.cost.max_normal_force_mN_per_mm, rel=1e-12
        )
    assert plan_tissues(same, DEFAULT, []) is None


def test_a_cli_scene_declares_tissue_regions_and_an_inline_table(tmp_path: Path) -> None:
    pleura, _, _ = _structures()
    (tmp_path / "nodule.stl").write_bytes(_stl(_tumour_mesh()))
    (tmp_path / "pleura.stl").write_bytes(_stl(pleura.mesh))
    scene = _problem(FrictionParameters.from_model(STIFF)).model_dump(mode="json")
    scene["meshes"] = [
        {"path": "pleura.stl", "role": "boundary", "structure": "pleura"},
        {"path": "nodule.stl", "role": "tissue", "structure": "nodule", "tissue": "tumour"},
    ]
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(scene))
    problem, anatomy, _ = load_scene(
        path, time_limit_s=None, objective=None, parameter_set=None, seed=None
    )
    assert problem.tissues is not None and set(problem.tissues) == {"tumour"}
    assert [r.tissue for r in anatomy.tissue_regions()] == ["tumour"]
    assert [p.name for p in anatomy.parts()] == ["pleura"]
    scene["meshes"][1]["tissue"] = "Tumour"
    path.write_text(json.dumps(scene))
    with pytest.raises(InputError, match=r"meshes\.1 \(nodule\.stl\): the tissue name 'Tumour'"):
        load_scene(path, time_limit_s=None, objective=None, parameter_set=None, seed=None)
