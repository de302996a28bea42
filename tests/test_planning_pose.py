"""A fixed insertion pose (``max_angle_deg: 0``), narrow cones and goal poses.

Independent expectations: the biarc's two arcs rebuilt by Rodrigues' rotation
(:func:`tests.test_planning_support.arc_state`) meet the end poses and each other; plans are
re-checked by :func:`check_solution` (first tangent within 1e-9 of the direction, clearance,
curvature, continuity, and the force recomputed over the whole path), and the search's own
incremental cost of a plan with connection pieces equals the whole-path force model.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from schemas.planning import (
    InsertionSite,
    PlannerOptions,
    PlanningProblem,
    SphereObstacle,
    Target,
)
from services.planning import rgrrt, warmup
from services.planning.anytime import run_anytime
from services.planning.arcs import arc_to_point_py
from services.planning.problem import InvalidProblemError, prepare
from services.planning.search import RgRrtSearch
from tests.test_planning_planner import FRICTION, WS
from tests.test_planning_support import arc_state, check_solution, force_cost

START = np.array([50.0, 50.0, 0.0])
UP = np.array([0.0, 0.0, 1.0])


@pytest.fixture(scope="module", autouse=True)
def _warm() -> None:
    warmup(meshes=False)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def test_biarc_meets_both_poses_with_one_common_tangent_and_the_closed_form_curvature() -> None:
    rng = np.random.default_rng(5)
    checked = 0
    for _ in range(400):
        e = rng.uniform(-50, 50, 3)
        q = rng.uniform(-50, 50, 3)
        d = _unit(rng.normal(size=3))
        t = _unit(rng.normal(size=3))
        if rng.uniform() < 0.2:  # nearly parallel end tangents: the stable branch
            t = _unit(d + 1e-7 * rng.normal(size=3))
        ratio = float(rng.choice([1.0, 0.05, 0.3, 3.0, 20.0]))
        ok, mx, my, mz = rgrrt.biarc_junction(*e, *d, *q, *t, ratio)
        if not ok:
            assert abs(float(np.dot(d, t)) - 1.0) < 1e-6
            continue
        m = np.array([mx, my, mz])
        arcs = []
        p, tan = e, d
        for goal in (m, q):
            a = arc_to_point_py(p, tan, goal)
            # the circle through p tangent to tan and through goal: k = 2 |c x tan| / |c|^2
            chord = goal - p
            k_closed = 2.0 * np.linalg.norm(np.cross(chord, tan)) / float(np.dot(chord, chord))
            assert a.curvature_per_mm == pytest.approx(k_closed, rel=1e-9, abs=1e-12)
            end, tan = arc_state(p, tan, a.bend_direction, a.curvature_per_mm, a.length_mm)
            assert np.linalg.norm(end - goal) < 1e-7 * max(1.0, np.linalg.norm(chord))
            arcs.append(a)
            p = goal
        # the second arc, started along the first one's end tangent, arrives along t
        assert np.linalg.norm(tan - t) < 1e-6
        # and the shape is the one asked for: the arcs' control legs b / a = ratio, where an
        # arc's leg is its chord / (2 cos(half its turning angle))
        halves = [math.cos(0.5 * a.curvature_per_mm * a.length_mm) for a in arcs]
        if min(halves) > 1e-3:  # legs of arcs turning nearly half a circle are ill-conditioned
            legs = [
                float(np.linalg.norm(c)) / (2.0 * h)
                for c, h in zip((m - e, q - m), halves, strict=True)
            ]
            assert legs[1] / legs[0] == pytest.approx(ratio, rel=1e-6)
        checked += 1
    assert checked > 300


def _fixed(
    max_angle_deg: float,
    spheres: list[SphereObstacle],
    target: np.ndarray,
    *,
    objective: str = "length",
    approach: tuple[float, float, float] | None = None,
    time_limit_s: float = 1.0,
    seed: int = 3,
    algorithm: str = "rg-rrt",
) -> PlanningProblem:
    return PlanningProblem(
        workspace=WS,
        spheres=spheres,
        target=Target(
            position_mm=tuple(target), approach_direction=approach, position_tolerance_mm=1.0
        ),
        insertion=InsertionSite(
            position_mm=tuple(START), direction=tuple(UP), max_angle_deg=max_angle_deg
        ),
        objective=objective,  # type: ignore[arg-type]
        friction=FRICTION,
        time_limit_s=time_limit_s,
        seed=seed,
        options=PlannerOptions(algorithm=algorithm),  # type: ignore[arg-type]
    )


def _witness_scene() -> tuple[np.ndarray, list[SphereObstacle], list[np.ndarray]]:
    """A target reached from the fixed pose by 40 mm straight then one arc (the witness), and a
    sphere that blocks the single arc from the pose to the target but clears the witness."""
    bend = np.array([1.0, 0.0, 0.0])
    knee = START + 40.0 * UP
    target, _t = arc_state(knee, UP, bend, 0.012, 70.0)
    witness = [START + s * UP for s in np.linspace(0, 40, 81)]
    witness += [arc_state(knee, UP, bend, 0.012, s)[0] for s in np.linspace(0, 70, 141)]
    direct = arc_to_point_py(START, UP, target)
    mid, _ = arc_state(
        START, UP, direct.bend_direction, direct.curvature_per_mm, 0.5 * direct.length_mm
    )
    centre = mid + 4.0 * direct.bend_direction  # pushed away from the witness (which bends later)
    req = 1.5  # 1 mm needle, 1 mm clearance
    gap_witness = min(float(np.linalg.norm(w - centre)) for w in witness)
    radius = gap_witness - req - 1.0  # 1 mm to spare around the witness
    assert float(np.linalg.norm(mid - centre)) < radius + req  # the direct arc is blocked
    return target, [SphereObstacle(center_mm=tuple(centre), radius_mm=radius)], witness


@pytest.mark.parametrize("objective", ["length", "force"])
def test_an_exact_pose_is_planned_past_a_blocked_direct_arc_and_honoured_in_every_plan(
    objective: str,
) -> None:
    target, spheres, _witness = _witness_scene()
    problem = _fixed(0.0, spheres, target, objective=objective)
    out = run_anytime(problem)
    assert out.status == "succeeded", out.message
    assert out.solutions
    for sol in out.solutions:
        assert check_solution(sol, problem) == [], sol.index
        gap = np.linalg.norm(np.array(sol.segments[0].start_tangent) - UP)
        assert gap <= 1e-9
        assert len(sol.segments) >= 2  # one arc cannot: it is blocked


@pytest.mark.parametrize(
    ("max_angle_deg", "approach"), [(2.0, None), (0.5, None), (0.0, (0.0, 0.0, 1.0))]
)
def test_narrow_cones_and_goal_poses_use_the_same_connections(
    max_angle_deg: float, approach: tuple[float, float, float] | None
) -> None:
    target, spheres, _ = _witness_scene()
    problem = _fixed(max_angle_deg, spheres, target, approach=approach)
    out = run_anytime(problem)
    assert out.status == "succeeded", out.message
    for sol in out.solutions:
        assert check_solution(sol, problem) == [], sol.index


def test_the_detour_capped_force_planner_honours_an_exact_pose() -> None:
    target, spheres, _ = _witness_scene()
    problem = _fixed(0.0, spheres, target, objective="force", time_limit_s=1.5)
    problem = problem.model_copy(update={"options": PlannerOptions(max_detour=0.001)})
    out = run_anytime(problem)
    assert out.status == "succeeded", out.message
    for sol in out.solutions:
        assert check_solution(sol, problem) == [], sol.index


def test_the_search_cost_of_a_plan_with_connection_pieces_is_the_whole_path_force() -> None:
    target, spheres, _ = _witness_scene()
    problem = _fixed(0.0, spheres, target, objective="force")
    prep = prepare(problem)
    search = RgRrtSearch(prep, seed=problem.seed)
    assert search.try_root() is None  # the direct arc is blocked
    found = None
    for _ in range(200):
        found = search.step(2000)
        if found is not None:
            break
    assert found is not None
    # the plan ends in a two-arc connection: its first two segments turn about different
    # centres or with different curvature, and the first starts exactly along the pose
    segs = found.segments
    assert np.linalg.norm(segs[0].tangent - UP) <= 1e-9
    fr = FRICTION.model_dump()
    whole = force_cost([s.length_mm for s in segs], [s.curvature_per_mm for s in segs], fr, 0.02)
    assert found.cost == pytest.approx(whole, rel=1e-9, abs=1e-12)


def test_the_single_arc_from_an_exact_pose_is_found_when_it_is_free() -> None:
    target = np.array([60.0, 55.0, 120.0])
    problem = _fixed(0.0, [], target, objective="length", time_limit_s=0.3)
    out = run_anytime(problem)
    assert out.status == "succeeded"
    direct = arc_to_point_py(START, UP, target)
    for sol in out.solutions:
        assert check_solution(sol, problem) == [], sol.index
    # the first plan is that arc (tried before any search), later ones only shorter
    assert out.solutions[0].cost.length_mm == pytest.approx(direct.length_mm, abs=1e-6)
    assert out.solutions[-1].cost.length_mm <= direct.length_mm + 1e-9


def test_a_single_arc_algorithm_is_refused_for_an_exact_pose_with_the_reason() -> None:
    target, spheres, _ = _witness_scene()
    with pytest.raises(InvalidProblemError, match="exact insertion pose"):
        prepare(_fixed(0.0, spheres, target, algorithm="ompl-rrt"))


def test_max_angle_zero_is_accepted_and_negative_refused() -> None:
    site = InsertionSite(position_mm=(0, 0, 0), direction=(0, 0, 2), max_angle_deg=0)
    assert site.max_angle_deg == 0.0
    assert site.direction == (0.0, 0.0, 1.0)
    with pytest.raises(ValueError):
        InsertionSite(position_mm=(0, 0, 0), direction=(0, 0, 1), max_angle_deg=-1)
    assert math.isclose(site.direction[2], 1.0)
