"""Mesh anatomy: transbronchial start on an airway wall with an exemption (docs/geometry.md)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from schemas.forcemodel import FrictionParameters
from schemas.planning import InsertionSite, PlanningProblem, Target, Workspace
from services.anatomy.ingest import Anatomy, Structure, load_mesh
from services.forcemodel.presets import get_preset
from services.planning import warmup
from services.planning.anytime import run_anytime
from services.planning.problem import InvalidProblemError
from tests.test_planning_support import check_solution

AIRWAY_AXIS = (np.array([30.0, 50.0, 25.0]), np.array([30.0, 50.0, 75.0]))
AIRWAY_R = 5.0
VESSEL_AXIS = (np.array([58.0, 48.0, 25.0]), np.array([58.0, 48.0, 75.0]))
VESSEL_R = 3.0


def _cylinder(r: float, axis: tuple[np.ndarray, np.ndarray], name: str) -> Structure:
    mesh = trimesh.creation.cylinder(radius=r, segment=np.array(axis), sections=64)
    data = mesh.export(file_type="stl")
    return load_mesh(data, f"{name}.stl", role="obstacle", structure=name, max_triangles=100_000)


@pytest.fixture(scope="module")
def anatomy() -> Anatomy:
    warmup()
    pleura = trimesh.creation.icosphere(subdivisions=3, radius=42.0)
    pleura.apply_translation((58.0, 50.0, 50.0))
    boundary = load_mesh(
        pleura.export(file_type="stl"), "pleura.stl", role="boundary", structure="pleura",
        max_triangles=100_000,
    )  # fmt: skip
    return Anatomy.from_structures(
        [
            _cylinder(AIRWAY_R, AIRWAY_AXIS, "airway"),
            _cylinder(VESSEL_R, VESSEL_AXIS, "vessel"),
            boundary,
        ]
    )


def _problem(exemption_mm: float) -> PlanningProblem:
    return PlanningProblem(
        workspace=Workspace(min_mm=(20.0, 30.0, 30.0), max_mm=(95.0, 75.0, 70.0)),
        target=Target(position_mm=(80.0, 50.0, 50.0)),
        insertion=InsertionSite(
            position_mm=(35.0, 50.0, 50.0),  # on the airway wall
            direction=(1.0, 0.35, 0.0),
            max_angle_deg=30.0,
            entry_structure="airway",
            exemption_length_mm=exemption_mm,
        ),
        objective="force",
        friction=FrictionParameters.from_model(get_preset("shear-double")),
        time_limit_s=1.5,
        seed=2,
    )


def _axis_distance(points: np.ndarray, axis: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    a, b = axis
    u = (b - a) / np.linalg.norm(b - a)
    v = points - a
    return np.linalg.norm(v - np.outer(v @ u, u), axis=1)


def test_plan_leaves_the_airway_within_the_exemption_and_keeps_clear_of_the_vessel(
    anatomy: Anatomy, tmp_path: Path
) -> None:
    problem = _problem(5.0)
    out = run_anytime(problem, anatomy)
    assert out.status == "succeeded", out.message
    assert out.solutions
    assert out.progress.elapsed_s <= problem.time_limit_s + 0.1  # incl. the last certification
    req = problem.needle.required_centreline_distance_mm
    for sol in out.solutions:
        assert check_solution(sol, problem) == []
        pts = np.array(sol.points_mm)
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        # facet error of a 64-gon cylinder: surface within r (1 - cos(pi/64)) of the circle
        facet = VESSEL_R * (1 - np.cos(np.pi / 64)) + 1e-6
        assert np.all(_axis_distance(pts, VESSEL_AXIS) - VESSEL_R >= req - facet)
        after = pts[s > 5.0]
        assert np.all(_axis_distance(after, AIRWAY_AXIS) - AIRWAY_R >= req - 1e-6)
        # the straight line is blocked by the vessel, so the plan must bend
        assert sol.cost.max_normal_force_mN_per_mm is not None
        assert sol.cost.max_normal_force_mN_per_mm > 0.0
        names = {c.structure: c for c in sol.clearance_per_structure}
        assert names["airway"].min_clearance_mm < 0.0  # starts on (inside) the wall
        assert names["airway"].min_clearance_after_exemption_mm >= problem.needle.clearance_mm
        assert names["vessel"].min_clearance_mm >= problem.needle.clearance_mm
        assert names["vessel"].min_clearance_after_exemption_mm == names["vessel"].min_clearance_mm
        assert names["pleura"].role == "boundary" and names["pleura"].min_clearance_mm > 0.0
        assert sol.insertion_angle_deg is not None and sol.insertion_angle_deg <= 30.0 + 1e-9
        others = [c for c in sol.clearance_per_structure if c.role != "boundary"]
        nearest = min(others, key=lambda c: c.min_clearance_after_exemption_mm)
        assert sol.nearest_structure == nearest.structure


def test_without_exemption_the_wall_start_is_refused_clearly(
    anatomy: Anatomy, tmp_path: Path
) -> None:
    with pytest.raises(InvalidProblemError) as exc:
        run_anytime(_problem(0.0), anatomy)
    assert "insertion point" in exc.value.message and "airway" in exc.value.message


def test_target_inside_an_obstacle_mesh_is_refused(anatomy: Anatomy, tmp_path: Path) -> None:
    problem = _problem(5.0).model_copy(update={"target": Target(position_mm=(58.0, 48.0, 50.0))})
    with pytest.raises(InvalidProblemError) as exc:
        run_anytime(problem, anatomy)
    assert "target" in exc.value.message and "vessel" in exc.value.message


def test_unknown_entry_structure_is_refused(anatomy: Anatomy, tmp_path: Path) -> None:
    doc = _problem(5.0).model_dump()
    doc["insertion"]["entry_structure"] = "bronchus"
    with pytest.raises(InvalidProblemError) as exc:
        run_anytime(PlanningProblem.model_validate(doc), anatomy)
    assert "bronchus" in exc.value.message
