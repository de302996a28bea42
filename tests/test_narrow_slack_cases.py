"""The narrow-slack lung cases (examples/lung/narrow_slack.json) stay proven.

The file claims every case is feasible with a known, small slack; planning tests rely on that
claim ("a plan exists, the planner must find it"). Here two of the cases (the first straight
and the first arc) are re-proven from the data alone, without the generator
(bench/narrow_slack.py): the witness polyline is rebuilt from its closed form and certified
by the exact mesh checker, the slack is re-measured (and cross-checked by brute force, with
no fcl), and the entry is checked to lie on an airway wall pointing out of it. If the meshes,
the schema or the certifier change under the file, this fails instead of the file rotting.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from schemas.planning import PlanningScene
from services.anatomy.certify import Certifier
from services.anatomy.ingest import Anatomy, load_mesh
from services.anatomy.kernels import segments_mesh_distances, winding_number

CASES_FILE = Path(__file__).resolve().parents[1] / "examples" / "lung" / "narrow_slack.json"
SPACING_MM = 0.1
SLACK_RANGE_MM = (0.05, 0.5)
VESSELS = ("arteries", "veins")


@pytest.fixture(scope="module")
def cases() -> list[dict[str, Any]]:
    return json.loads(CASES_FILE.read_text())


@pytest.fixture(scope="module")
def anatomy(cases: list[dict[str, Any]]) -> Anatomy:
    structures = []
    for ref in cases[0]["problem"]["meshes"]:
        path = CASES_FILE.parent / ref["path"]
        structures.append(
            load_mesh(
                path.read_bytes(),
                path.name,
                role=ref["role"],
                structure=ref["structure"],
                max_triangles=10**6,
            )
        )
    return Anatomy.from_structures(structures)


@pytest.fixture(scope="module")
def certifier(anatomy: Anatomy) -> Certifier:
    return Certifier(anatomy)


def witness_polyline(w: dict[str, Any]) -> np.ndarray:
    """Points every <= 0.1 mm along the witness: a line, or an arc in its (t, b) plane."""
    p = np.array(w["start_mm"], dtype=float)
    t = np.array(w["tangent"], dtype=float)
    b = np.array(w["bend_direction"], dtype=float)
    k = float(w["curvature_per_mm"])
    length = float(w["length_mm"])
    s = np.linspace(0.0, length, math.ceil(length / SPACING_MM) + 1)
    if k == 0.0:
        return p + s[:, None] * t
    return p + (np.sin(k * s) / k)[:, None] * t + ((1.0 - np.cos(k * s)) / k)[:, None] * b


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def test_file_holds_twenty_valid_scenes(cases: list[dict[str, Any]]) -> None:
    assert len(cases) == 20
    assert len({c["name"] for c in cases}) == 20
    kinds = [c["kind"] for c in cases]
    assert kinds.count("straight") == kinds.count("arc") == 10
    for c in cases:
        scene = PlanningScene.model_validate(c["problem"])
        assert SLACK_RANGE_MM[0] <= c["slack_mm"] <= SLACK_RANGE_MM[1]
        assert scene.insertion.entry_structure == "airways"
        assert {m.structure for m in scene.meshes} == {"pleura_right", "airways", *VESSELS}
        assert all(not Path(m.path).is_absolute() for m in scene.meshes)
        assert scene.needle.required_centreline_distance_mm == 1.5
        assert scene.needle.kappa_max_per_mm == 0.02


@pytest.mark.parametrize("kind", ["straight", "arc"])
def test_case_is_proven(
    cases: list[dict[str, Any]], anatomy: Anatomy, certifier: Certifier, kind: str
) -> None:
    case = next(c for c in cases if c["kind"] == kind)
    scene = PlanningScene.model_validate(case["problem"])
    w = case["witness"]
    ins, needle = scene.insertion, scene.needle
    start = np.array(ins.position_mm)
    target = np.array(scene.target.position_mm)
    pts = witness_polyline(w)

    # the witness is a plan the scene admits: starts at the entry, ends at the target,
    # curvature within kappa_max, start tangent inside the insertion cone, in the workspace
    assert np.linalg.norm(pts[0] - start) < 1e-9
    assert np.linalg.norm(pts[-1] - target) < 1e-5
    assert 0.0 <= w["curvature_per_mm"] <= needle.kappa_max_per_mm
    assert (w["curvature_per_mm"] == 0.0) == (kind == "straight")
    offset = angle_deg(np.array(w["tangent"]), np.array(ins.direction))
    assert offset <= ins.max_angle_deg
    if kind == "arc":
        assert 4.0 <= offset <= 11.0
    assert np.all(pts >= np.array(scene.workspace.min_mm))
    assert np.all(pts <= np.array(scene.workspace.max_mm))

    # exact proof: the witness keeps every rule of the scene
    cert = certifier.certify(
        pts,
        needle_outer_diameter_mm=needle.outer_diameter_mm,
        required_clearance_mm=needle.clearance_mm,
        entry_structure=ins.entry_structure,
        exemption_length_mm=ins.exemption_length_mm,
        chord_tolerance_mm=w["curvature_per_mm"] * SPACING_MM**2 / 8.0,
    )
    assert cert.ok, cert.reasons
    vessels = [c for c in cert.clearances if c.structure in VESSELS]
    tight = min(vessels, key=lambda c: c.min_clearance_mm)
    slack = tight.min_clearance_mm - needle.clearance_mm
    assert SLACK_RANGE_MM[0] <= slack <= SLACK_RANGE_MM[1]
    assert slack == pytest.approx(case["slack_mm"], abs=1e-4)
    past = tight.at_arc_length_mm - ins.exemption_length_mm
    assert 2.5 <= past <= 8.5  # the tight spot is near the entry, past the exemption

    # the same slack without fcl: brute-force segment-triangle distances near the entry, over
    # the vessel triangles that can be within 3 mm of it (centroid distance - circumradius,
    # less 0.5 mm for sampling the polyline every 0.5 mm)
    near = pts[: int((ins.exemption_length_mm + 12.0) / SPACING_MM)]
    tri = np.concatenate([anatomy.structure(v).mesh.triangles for v in VESSELS])
    centroid = tri.mean(axis=1)
    spread = np.linalg.norm(tri - centroid[:, None, :], axis=2).max(axis=1)
    gap = np.min(np.linalg.norm(centroid[:, None, :] - near[None, ::5, :], axis=2), axis=1)
    close = np.ascontiguousarray(tri[gap - spread < 2.5], dtype=float)  # 0.5 mm sampling
    centreline = float(segments_mesh_distances(close, near).min())
    assert centreline - needle.required_centreline_distance_mm == pytest.approx(slack, abs=1e-4)

    # the entry lies on an airway wall (within 0.05 mm, lumen side) and the needle leaves it
    airway = np.ascontiguousarray(anatomy.structure("airways").mesh.triangles, dtype=float)
    wall = float(segments_mesh_distances(airway, np.array([start, start]))[0])
    assert wall <= 0.05
    assert winding_number(airway, start) > 0.5
    assert winding_number(airway, start + 0.5 * np.array(ins.direction)) < 0.5

    # the target passes on its own: clear of every obstacle, inside the pleura
    tip = np.array([target, target + np.array([1e-4, 0.0, 0.0])])
    tcert = certifier.certify(
        tip,
        needle_outer_diameter_mm=needle.outer_diameter_mm,
        required_clearance_mm=needle.clearance_mm,
    )
    assert tcert.ok, tcert.reasons

    if kind == "arc":
        # the straight line to the target is outside the cone or blocked
        chord = target - start
        if angle_deg(chord, np.array(ins.direction)) <= ins.max_angle_deg:
            n = math.ceil(float(np.linalg.norm(chord)) / SPACING_MM)
            line = start + np.linspace(0.0, 1.0, n + 1)[:, None] * chord
            blocked = certifier.certify(
                line,
                needle_outer_diameter_mm=needle.outer_diameter_mm,
                required_clearance_mm=needle.clearance_mm,
                entry_structure=ins.entry_structure,
                exemption_length_mm=ins.exemption_length_mm,
            )
            assert not blocked.ok


@pytest.mark.parametrize("name", ["straight-00", "arc-08"])
def test_the_planner_finds_a_plan_within_1_s_in_the_whole_segmentation(
    cases: list[dict[str, Any]], anatomy: Anatomy, name: str
) -> None:
    """Planned in the whole segmentation's box (a ~1 mm grid, as a hospital that does not crop
    the workspace gets): the least slack of the straight cases, and the arc case the grid-only
    checker missed at 1 s. The plan must exist within the 1 s limit and be certified."""
    from schemas.planning import PlanningProblem
    from services.anatomy.prepared import prepare_anatomy
    from services.planning import warmup
    from services.planning.anytime import run_anytime

    warmup()
    case = next(c for c in cases if c["name"] == name)
    data = {k: v for k, v in case["problem"].items() if k != "meshes"}
    lo = np.min([s.bounds_mm[0] for s in anatomy.structures], axis=0) - 5.0
    hi = np.max([s.bounds_mm[1] for s in anatomy.structures], axis=0) + 5.0
    data["workspace"] = {"min_mm": lo.tolist(), "max_mm": hi.tolist()}
    data["time_limit_s"] = 1.0
    problem = PlanningProblem.model_validate(data)
    out = run_anytime(problem, anatomy, prepared=_prepared(anatomy, prepare_anatomy))
    assert out.status == "succeeded", out.message
    first = out.solutions[0]
    assert first.found_at_s <= 1.0
    assert first.cost.min_clearance_mm >= problem.needle.clearance_mm - 1e-9


_PREPARED: dict[str, Any] = {}


def _prepared(anatomy: Anatomy, prepare: Any) -> Any:
    if anatomy.content_hash not in _PREPARED:
        _PREPARED[anatomy.content_hash] = prepare(anatomy)
    return _PREPARED[anatomy.content_hash]
