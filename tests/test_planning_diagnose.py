"""Why a run found no plan: the diagnosis names what bound the search, on real geometry.

Every expectation is computed here independently of :mod:`services.planning.diagnose`:
ray-sphere intersections in closed form, a brute-force search over turn angles for the
shortest reach, and point-to-triangle distances from trimesh for the lung phantom.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
import trimesh
from trimesh.triangles import closest_point

from schemas.planning import (
    InsertionSite,
    Needle,
    PlanningProblem,
    SphereObstacle,
    Target,
    Workspace,
)
from services.anatomy.certify import Certifier
from services.cli.plan import load_scene
from services.planning import diagnose
from services.planning.anytime import run_anytime
from services.planning.diagnose import explain_no_plan, shortest_reach_mm
from services.planning.problem import prepare

LUNG = Path(__file__).resolve().parents[1] / "examples" / "lung"
WS = Workspace(min_mm=(0.0, 0.0, 0.0), max_mm=(100.0, 100.0, 150.0))
ENTRY = np.array([50.0, 50.0, 2.0])
BIG_RADIUS_MM = 30.0
BIG_CENTRE = ENTRY + np.array([0.0, 0.0, 2.0 + BIG_RADIUS_MM])  # surface 2 mm ahead
CONE_DEG = 30.0


def _blocked_cone_problem(time_limit_s: float = 1.0) -> PlanningProblem:
    return PlanningProblem(
        workspace=WS,
        spheres=[SphereObstacle(center_mm=tuple(BIG_CENTRE), radius_mm=BIG_RADIUS_MM, name="big")],
        target=Target(position_mm=(50.0, 50.0, 110.0)),
        insertion=InsertionSite(
            position_mm=tuple(ENTRY), direction=(0.0, 0.0, 1.0), max_angle_deg=CONE_DEG
        ),
        objective="length",
        time_limit_s=time_limit_s,
    )


def _ray_sphere_entry_mm(origin: np.ndarray, u: np.ndarray, c: np.ndarray, r: float) -> float:
    """Arc length at which the ray first comes within r of c (inf if never)."""
    w = c - origin
    b = float(u @ w)
    disc = b * b - (float(w @ w) - r * r)
    return math.inf if disc < 0.0 else b - math.sqrt(disc)


def _number_after(pattern: str, text: str) -> float:
    m = re.search(pattern, text)
    assert m is not None, f"{pattern!r} not in {text!r}"
    return float(m.group(1))


def test_sphere_in_front_of_the_insertion_point_is_named_with_its_depth() -> None:
    problem = _blocked_cone_problem()
    msg = explain_no_plan(prepare(problem))
    assert "the insertion is blocked" in msg and "'big'" in msg, msg
    # the needle centreline must keep radius + clearance from the sphere's surface
    r_eff = BIG_RADIUS_MM + problem.needle.required_centreline_distance_mm
    cone = math.radians(CONE_DEG)
    depths = [
        _ray_sphere_entry_mm(ENTRY, np.array([math.sin(a), 0.0, math.cos(a)]), BIG_CENTRE, r_eff)
        for a in np.linspace(0.0, cone, 31)
    ]
    deepest = max(depths)  # the rim reaches furthest before losing clearance (~0.58 mm)
    assert 0.5 < deepest < 0.7
    stated = _number_after(r"within its first ([0-9.]+) mm", msg)
    assert deepest <= stated <= deepest + 0.2, msg


def _shortest_turn_then_straight_mm(d_mm: float, phi: float, radius_mm: float) -> float:
    """Brute force over turn angles: turn on the circle, then go straight to the point."""
    x = np.array([d_mm * math.cos(phi), d_mm * math.sin(phi)])
    theta = np.linspace(0.0, 2.0 * math.pi, 2_000_001)
    p = radius_mm * np.stack([np.sin(theta), 1.0 - np.cos(theta)], axis=1)
    h = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    rest = x[None, :] - p
    along = np.einsum("ij,ij->i", rest, h)
    across = np.abs(rest[:, 0] * h[:, 1] - rest[:, 1] * h[:, 0])
    ok = (along > 0.0) & (across < 1e-3)
    i = int(np.flatnonzero(ok)[np.argmin((radius_mm * theta + along)[ok])])
    return float(radius_mm * theta[i] + along[i])


def test_target_beyond_the_needle_length_names_the_length() -> None:
    # 240 mm away (within 250 as the crow flies) but 90 deg off a 10 deg cone: the turn
    # toward it costs more than the remaining 10 mm
    problem = PlanningProblem(
        workspace=Workspace(min_mm=(-300.0, -300.0, -300.0), max_mm=(300.0, 300.0, 300.0)),
        target=Target(position_mm=(0.0, 240.0, 0.0)),
        insertion=InsertionSite(
            position_mm=(0.0, 0.0, 0.0), direction=(1.0, 0.0, 0.0), max_angle_deg=10.0
        ),
        needle=Needle(max_length_mm=250.0, kappa_max_per_mm=0.02),
        objective="length",
    )
    msg = explain_no_plan(prepare(problem))
    assert "max_length_mm is 250" in msg, msg
    expected = _shortest_turn_then_straight_mm(240.0, math.radians(80.0), 50.0)
    assert expected > 250.0
    stated = _number_after(r"at least ([0-9.]+) mm", msg)
    assert expected - 0.15 <= stated <= expected, msg


def test_a_target_inside_the_cone_is_reached_by_its_straight_distance() -> None:
    # turning needs nothing: the bound is the distance itself, for any curvature
    for d_mm in (5.0, 37.0, 108.0, 240.0):
        for kappa in (0.005, 0.02, 0.1):
            for lateral in (0.0, 0.05):  # straight ahead and 2.9 deg off, in a 5.7 deg cone
                target = np.array([lateral * d_mm, 0.0, d_mm])
                length, off = shortest_reach_mm(
                    np.zeros(3), np.array([0.0, 0.0, 1.0]), 0.1, target, kappa
                )
                assert off == 0.0
                assert length == pytest.approx(float(np.linalg.norm(target)))


def _near_triangles(mesh: trimesh.Trimesh, centre: np.ndarray, radius_mm: float) -> np.ndarray:
    """Triangles whose bounding box comes within ``radius_mm`` of ``centre`` (the box's
    distance bounds the triangle's from below, so no nearer triangle is dropped)."""
    tris = mesh.triangles
    gap = np.maximum(0.0, np.maximum(tris.min(axis=1) - centre, centre - tris.max(axis=1)))
    return tris[np.linalg.norm(gap, axis=1) < radius_mm]


def _distance_mm(tris: np.ndarray, p: np.ndarray) -> float:
    if len(tris) == 0:
        return math.inf
    q = closest_point(tris, np.repeat(p[None, :], len(tris), axis=0))
    return float(np.linalg.norm(q - p, axis=1).min())


def test_lung_vessel_in_front_of_a_moved_insertion_point_is_named() -> None:
    problem, anatomy, _ = load_scene(
        LUNG / "transbronchial.json",
        time_limit_s=1.0,
        objective=None,
        parameter_set=None,
        seed=None,
    )
    # 3 mm off a vein in the middle of the right lung, pointing at it (10 deg tolerance)
    entry = np.array([-79.0801, 19.99, 0.9827])
    direction = np.array([-0.4217, 0.5247, -0.7395])
    insertion = problem.insertion.model_copy(
        update={"position_mm": tuple(entry), "direction": tuple(direction)}
    )
    problem = problem.model_copy(update={"insertion": insertion})
    msg = explain_no_plan(
        prepare(problem),
        certifier=Certifier(anatomy),
        entry_structure="airways",
        budget_s=30.0,  # the claim, not the machine's speed, is under test
    )
    assert "the insertion is blocked" in msg, msg

    # independently: along the axis and the cone's rim, which vessel is the first to come
    # within needle radius + clearance of the centreline?
    meshes: dict[str, np.ndarray] = {}
    for name in ("arteries", "veins"):
        loaded = trimesh.load(LUNG / "meshes" / f"{name}.stl")
        assert isinstance(loaded, trimesh.Trimesh)
        meshes[name] = _near_triangles(loaded, entry, 8.0)  # probes reach 6 mm
    required = problem.needle.required_centreline_distance_mm
    u = direction / np.linalg.norm(direction)
    e2 = np.cross(u, [1.0, 0.0, 0.0])
    e2 /= np.linalg.norm(e2)
    e3 = np.cross(u, e2)
    cone = math.radians(problem.insertion.max_angle_deg)
    firsts = set()
    for az in (None, 0.0, 0.5 * math.pi, math.pi, 1.5 * math.pi):
        d = u if az is None else (
            math.cos(cone) * u + math.sin(cone) * (math.cos(az) * e2 + math.sin(az) * e3)
        )  # fmt: skip
        first = None
        for s in np.arange(0.0, 6.0, 0.1):
            p = entry + s * d
            close = [n for n, t in meshes.items() if _distance_mm(t, p) < required]
            if close:
                first = close[0]
                break
        firsts.add(first)
    assert len(firsts) == 1 and None not in firsts
    (expected,) = firsts
    assert f"first by '{expected}'" in msg, msg


def test_enclosed_target_is_reported() -> None:
    # a closed shell of overlapping spheres 5 mm around the target (each 2.5 mm away:
    # the target itself keeps the 1.5 mm it needs, but no direction leads out)
    target = np.array([50.0, 50.0, 100.0])
    n = 80
    golden = math.pi * (3.0 - math.sqrt(5.0))
    shell = []
    for i in range(n):
        z = 1.0 - 2.0 * (i + 0.5) / n
        r = math.sqrt(1.0 - z * z)
        d = np.array([r * math.cos(golden * i), r * math.sin(golden * i), z])
        shell.append(SphereObstacle(center_mm=tuple(target + 5.0 * d), radius_mm=2.5))
    problem = PlanningProblem(
        workspace=WS,
        spheres=shell,
        target=Target(position_mm=tuple(target)),
        insertion=InsertionSite(position_mm=(50.0, 50.0, 5.0), direction=(0.0, 0.0, 1.0)),
        objective="length",
    )
    msg = explain_no_plan(prepare(problem))
    assert msg.startswith("the target is enclosed"), msg
    # every probe leaves within the shell's outer radius (7.5 mm), never beyond 5 mm probed
    assert _number_after(r"within its first ([0-9.]+) mm", msg) <= 5.0


def test_open_scene_falls_back_to_the_neutral_sentence() -> None:
    problem = PlanningProblem(
        workspace=WS,
        target=Target(position_mm=(50.0, 50.0, 110.0)),
        insertion=InsertionSite(position_mm=(50.0, 50.0, 2.0), direction=(0.0, 0.0, 1.0)),
        objective="length",
    )
    msg = explain_no_plan(prepare(problem), iterations=1234, tree_size=99)
    assert msg.startswith("the search drew 1234 samples"), msg
    assert "longer time limit" in msg


def test_run_without_plans_says_why() -> None:
    out = run_anytime(_blocked_cone_problem(time_limit_s=0.05))
    assert out.status == "no_solution" and out.solutions == []
    assert out.message.startswith("no plan found: the insertion is blocked"), out.message
    assert "'big'" in out.message
    assert "solution(s) in" in out.message  # the run's summary is kept


def test_a_failing_diagnosis_keeps_the_plain_message(monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(*args: object, **kwargs: object) -> str:
        raise RuntimeError("diagnosis bug")

    monkeypatch.setattr(diagnose, "explain_no_plan", broken)
    out = run_anytime(_blocked_cone_problem(time_limit_s=0.05))
    assert out.status == "no_solution"
    assert out.message.startswith("no plan found: 0 solution(s) in"), out.message
