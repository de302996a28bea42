"""Anytime planner behaviour: certified, strictly improving, deterministic, bounded in time."""

from __future__ import annotations

import itertools
import math
import re
import time
from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError

from bench.random_spheres import make_problem
from schemas.forcemodel import FrictionParameters
from schemas.planning import (
    InsertionSite,
    Needle,
    PlannerOptions,
    PlanningProblem,
    Progress,
    Solution,
    SphereObstacle,
    Target,
    Workspace,
)
from services.forcemodel.presets import get_preset
from services.planning import anytime, warmup
from services.planning.anytime import run_anytime
from services.planning.problem import InvalidProblemError
from tests.test_planning_support import check_solution, improvement_failures

FRICTION = FrictionParameters.from_model(get_preset("shear-double"))
WS = Workspace(min_mm=(0.0, 0.0, 0.0), max_mm=(100.0, 100.0, 150.0))


@pytest.fixture(scope="module", autouse=True)
def _warm() -> None:
    warmup()


def _clutter(seed: int = 7, count: int = 60) -> list[SphereObstacle]:
    """Random spheres that block the straight approach (like the benchmark's scenes)."""
    rng = np.random.default_rng(seed)
    out = [SphereObstacle(center_mm=(56.0, 53.0, 60.0), radius_mm=6.0)]
    start, goal = np.array([50.0, 50.0, 0.0]), np.array([60.0, 55.0, 120.0])
    while len(out) < count:
        c = rng.uniform([0, 0, 0], [100, 100, 150])
        r = float(rng.uniform(2, 10))
        if min(np.linalg.norm(c - start), np.linalg.norm(c - goal)) < r + 2.0:
            continue
        out.append(SphereObstacle(center_mm=(float(c[0]), float(c[1]), float(c[2])), radius_mm=r))
    return out


def _problem(objective: str = "force", time_limit_s: float = 0.6, **kw: object) -> PlanningProblem:
    base: dict[str, object] = {
        "workspace": WS,
        "spheres": _clutter(),
        "target": Target(position_mm=(60.0, 55.0, 120.0), approach_direction=(0.0, 0.0, 1.0)),
        "insertion": InsertionSite(position_mm=(50.0, 50.0, 0.0)),
        "objective": objective,
        "friction": FRICTION,
        "time_limit_s": time_limit_s,
        "seed": 11,
    }
    base.update(kw)
    return PlanningProblem.model_validate(base)


def _run(problem: PlanningProblem, **kw: object) -> tuple[object, list[Solution], list[Progress]]:
    sols: list[Solution] = []
    prog: list[Progress] = []
    out = run_anytime(problem, on_solution=sols.append, on_progress=prog.append, **kw)  # type: ignore[arg-type]
    return out, sols, prog


@pytest.mark.parametrize("objective", ["force", "length"])
def test_every_reported_plan_passes_the_independent_check_and_improves(objective: str) -> None:
    problem = _problem(objective)
    out, sols, prog = _run(problem)
    assert out.status == "succeeded"  # type: ignore[attr-defined]
    assert len(sols) >= 3
    assert [s.index for s in sols] == list(range(len(sols)))
    assert out.solutions == sols  # type: ignore[attr-defined]
    for s in sols:
        assert check_solution(s, problem) == [], s.index
    values = [
        float(s.cost.max_normal_force_mN_per_mm or 0.0)
        if objective == "force"
        else s.cost.length_mm
        for s in sols
    ]
    assert all(s.cost.max_normal_force_mN_per_mm is not None for s in sols)
    for a, b in itertools.pairwise(values):
        assert b <= a / (1 + problem.epsilon) * (1 + 1e-12)  # strict, by the eps factor
    times = [s.found_at_s for s in sols]
    assert times == sorted(times)
    its = [s.iteration for s in sols]
    assert its == sorted(its)
    assert prog and prog[-1].solution_count == len(sols)


def test_same_seed_gives_the_same_first_solution_for_both_objectives() -> None:
    a = run_anytime(_problem("force", 0.2))
    b = run_anytime(_problem("length", 0.2))
    assert a.solutions and b.solutions
    sa, sb = a.solutions[0], b.solutions[0]
    assert sa.segments == sb.segments
    assert sa.iteration == sb.iteration
    # and a different seed explores differently
    c = run_anytime(_problem("force", 0.2, seed=12))
    assert (c.solutions and c.solutions[0].segments != sa.segments) or c.solutions[
        0
    ].iteration != sa.iteration


def test_a_seed_fixes_the_whole_solution_sequence() -> None:
    a = run_anytime(_problem("force", 0.4))
    b = run_anytime(_problem("force", 0.4))
    common = min(len(a.solutions), len(b.solutions))
    assert common >= 2
    for x, y in zip(a.solutions[:common], b.solutions[:common], strict=True):
        assert x.iteration == y.iteration
        assert x.segments == y.segments


def test_time_limit_is_honoured_within_100_ms() -> None:
    problem = _problem("force", 0.3)
    t = time.monotonic()
    out = run_anytime(problem)
    wall = time.monotonic() - t
    assert wall <= 0.3 + 0.1
    assert out.progress.elapsed_s <= 0.3 + 0.1


def test_cancel_stops_within_100_ms_and_keeps_the_solutions() -> None:
    calls = {"n": 0, "t": 0.0}
    sols: list[Solution] = []

    def cancel() -> bool:
        calls["n"] += 1
        if sols and not calls["t"]:
            calls["t"] = time.monotonic()
        return bool(sols)

    t0 = time.monotonic()
    out = run_anytime(_problem("force", 30.0), on_solution=sols.append, should_cancel=cancel)
    stopped = time.monotonic()
    assert out.status == "cancelled"
    assert out.solutions == sols and len(sols) >= 1
    assert stopped - calls["t"] <= 0.1
    assert stopped - t0 < 5.0


def test_initial_cost_bound_suppresses_solutions_that_do_not_beat_it() -> None:
    first = run_anytime(_problem("force", 0.3))
    assert first.solutions
    bound = first.solutions[2 if len(first.solutions) > 2 else -1].cost.max_normal_force_mN_per_mm
    assert bound is not None
    again = run_anytime(_problem("force", 0.3), initial_cost_bound=bound)
    for s in again.solutions:
        assert s.cost.max_normal_force_mN_per_mm is not None
        assert s.cost.max_normal_force_mN_per_mm < bound


def test_a_resumed_run_starts_from_the_stored_best_plan_and_only_improves_on_it() -> None:
    """A job resumed after its worker stopped gets the best stored plan: the new attempt
    reports a better version of it before searching at all, and nothing that is not better."""
    incumbent = run_anytime(_problem("force", 0.3)).solutions[0]  # as RG-RRT found it
    bound = incumbent.cost.max_normal_force_mN_per_mm
    assert bound is not None
    problem = _problem("force", 0.3, seed=12)
    again = run_anytime(problem, initial_cost_bound=bound, incumbent=incumbent)
    assert again.solutions
    assert again.solutions[0].iteration == 0  # from the incumbent, not from a new tree
    for s in again.solutions:
        assert check_solution(s, problem) == []
        assert s.cost.max_normal_force_mN_per_mm is not None
        assert s.cost.max_normal_force_mN_per_mm < bound
    assert improvement_failures(again.solutions, "force") == []


def test_infeasible_problem_ends_with_no_solution_not_a_hang() -> None:
    # the needle must leave the entry heading away from the target and a narrow workspace
    # leaves no room to turn around (radius of curvature 50 mm)
    problem = PlanningProblem(
        workspace=Workspace(min_mm=(40.0, 40.0, -5.0), max_mm=(60.0, 60.0, 110.0)),
        target=Target(position_mm=(50.0, 50.0, 100.0), approach_direction=(0.0, 0.0, 1.0)),
        insertion=InsertionSite(
            position_mm=(50.0, 50.0, 0.0), direction=(0.0, 0.0, -1.0), max_angle_deg=10.0
        ),
        objective="force",
        friction=FRICTION,
        time_limit_s=0.4,
    )
    t = time.monotonic()
    out = run_anytime(problem)
    assert time.monotonic() - t <= 0.5
    assert out.status == "no_solution"
    assert out.solutions == []
    assert "no plan found" in out.message


def test_too_short_needle_for_the_detour_gives_no_solution() -> None:
    # a wall of spheres forces a detour; the needle is only 2 mm longer than the straight line
    spheres = [SphereObstacle(center_mm=(50.0 + dx, 50.0 + dy, 50.0), radius_mm=6.0)
               for dx in range(-30, 31, 10) for dy in range(-30, 31, 10)]  # fmt: skip
    problem = PlanningProblem(
        workspace=WS,
        spheres=spheres,
        target=Target(position_mm=(50.0, 50.0, 100.0), approach_direction=(0.0, 0.0, 1.0)),
        insertion=InsertionSite(position_mm=(50.0, 50.0, 0.0)),
        needle=Needle(max_length_mm=102.0),
        objective="length",
        time_limit_s=0.3,
    )
    out = run_anytime(problem)
    assert out.status == "no_solution"


def test_obstacle_free_straight_problem_stops_early_at_the_optimum() -> None:
    for objective in ("force", "length"):
        problem = PlanningProblem(
            workspace=WS,
            target=Target(position_mm=(50.0, 50.0, 100.0), approach_direction=(0.0, 0.0, 1.0)),
            insertion=InsertionSite(position_mm=(50.0, 50.0, 0.0)),
            objective=objective,
            friction=FRICTION,
            time_limit_s=5.0,
        )
        t = time.monotonic()
        out = run_anytime(problem)
        assert time.monotonic() - t < 1.0
        assert out.status == "succeeded" and len(out.solutions) == 1
        sol = out.solutions[0]
        assert sol.cost.length_mm == pytest.approx(100.0)
        assert sol.cost.max_normal_force_mN_per_mm == 0.0
        assert sol.segments[0].commands.spinning and sol.segments[0].commands.duty_cycle == 0.0
        assert "no plan can cost less" in out.message


def test_free_target_heading_direction_tolerance_and_candidate_entries() -> None:
    problem = PlanningProblem(
        workspace=WS,
        spheres=_clutter(3, 40),
        target=Target(
            position_mm=(60.0, 55.0, 120.0), approach_direction=None, position_tolerance_mm=0.5
        ),
        insertion=InsertionSite(
            position_mm=(50.0, 50.0, 0.0),
            direction=(0.2, 0.0, 1.0),
            max_angle_deg=12.0,
            candidates_mm=[(45.0, 50.0, 0.0), (55.0, 52.0, 0.0), (50.0, 60.0, 0.0)],
        ),
        objective="force",
        friction=FRICTION,
        time_limit_s=0.5,
        seed=3,
    )
    out = run_anytime(problem)
    assert out.solutions
    for s in out.solutions:
        assert check_solution(s, problem) == []
        assert s.insertion_angle_deg is not None and s.insertion_angle_deg <= 12.0 + 1e-9
        assert s.entry_point_mm in problem.insertion.entry_points_mm()


def test_cold_restart_mode_also_gives_certified_improving_plans() -> None:
    problem = _problem("force", 0.4, options=PlannerOptions(reuse_tree=False))
    out = run_anytime(problem)
    assert len(out.solutions) >= 2
    for s in out.solutions:
        assert check_solution(s, problem) == []


def test_length_objective_with_single_friction_model_reports_force_too() -> None:
    fr = FrictionParameters.from_model(get_preset("force-single"))
    problem = _problem("length", 0.3, friction=fr)
    out = run_anytime(problem)
    assert out.solutions
    for s in out.solutions:
        assert check_solution(s, problem) == []
        assert s.profile is not None and s.profile.s_mm[0] == 0.0


@pytest.mark.parametrize(
    ("change", "fragment"),
    [
        ({"spheres": [SphereObstacle(center_mm=(60.0, 55.0, 118.0), radius_mm=4.0)]}, "target"),
        (
            {"spheres": [SphereObstacle(center_mm=(50.0, 50.0, 1.0), radius_mm=2.0)]},
            "insertion point",
        ),
        ({"needle": Needle(max_length_mm=50.0)}, "max_length_mm"),
    ],
)
def test_unplannable_scenes_are_refused_with_a_clear_message(
    change: dict[str, object], fragment: str
) -> None:
    with pytest.raises(InvalidProblemError) as exc:
        run_anytime(_problem("force", 0.2, **change))
    assert fragment in exc.value.message


@pytest.mark.parametrize(
    "bad",
    [
        {"needle": {"kappa_max_per_mm": 0.0}},
        {"target": {"position_mm": [60.0, math.nan, 120.0]}},
        {"target": {"position_mm": [60.0, 55.0, 120.0], "approach_direction": [0.0, 0.0, 0.0]}},
        {"objective": "force", "friction": None},
        {"insertion": {"position_mm": [500.0, 50.0, 0.0]}},
        {"workspace": {"min_mm": [0, 0, 0], "max_mm": [0, 100, 150]}},
        {"unknown_field": 1},
    ],
)
def test_schema_rejects_malformed_problems(bad: dict[str, object]) -> None:
    doc = _problem().model_dump(mode="json")
    doc.update(bad)
    with pytest.raises(ValidationError):
        PlanningProblem.model_validate(doc)


# ---------------------------------------------------------------- detour cap (max_detour)
_CAP_RE = re.compile(r"shortest plan ([0-9.]+) mm after [0-9.]+ s .*plans limited to ([0-9.]+) mm")


def test_detour_cap_keeps_every_plan_near_the_shortest_plan_found_so_far(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Benchmark scene 335: RG-RRT's first plan already takes the gentle route, ~3% longer
    than the shortest one. Under max_detour = 0.001 no reported plan is longer than the cap in
    force when it was reported (the reference length search's shortest plan so far, +0.1% once
    that search has ended); the plain force planner keeps the detour and, in exchange, a lower
    peak force."""
    capped = make_problem(
        335, "force", 2.0, PlannerOptions(max_detour=0.001, detour_reference_share=0.4)
    )
    caps: list[tuple[float, float]] = []  # (when, new maximum insertion length)
    limit_length = anytime._Runner.limit_length

    def spy(runner: Any, max_length_mm: float) -> None:
        caps.append((runner.elapsed(), max_length_mm))
        limit_length(runner, max_length_mm)

    monkeypatch.setattr(anytime._Runner, "limit_length", spy)
    prog: list[Progress] = []
    t = time.monotonic()
    out = run_anytime(capped, on_progress=prog.append)
    wall = time.monotonic() - t
    assert wall <= 2.0 + 0.1 and out.progress.elapsed_s <= 2.0 + 0.1
    m = _CAP_RE.search(out.message)
    assert m, out.message
    shortest_mm, cap_mm = float(m[1]), float(m[2])
    assert cap_mm == pytest.approx(shortest_mm * 1.001, abs=2e-3)
    # while the reference runs the cap is its shortest plan so far (it only tightens); when it
    # ends, the detour allowance is added once
    assert caps and caps[-1][1] == pytest.approx(cap_mm, abs=1e-3)
    assert all(b[1] < a[1] for a, b in itertools.pairwise(caps[:-1]))
    assert len(caps) == 1 or caps[-1][1] <= caps[-2][1] * 1.001 * (1 + 1e-12)
    assert out.status == "succeeded" and out.solutions
    assert [s.index for s in out.solutions] == list(range(len(out.solutions)))
    for s in out.solutions:
        assert check_solution(s, capped) == [], s.index
        assert s.objective == "force"
        in_force = [c for when, c in caps if when <= s.found_at_s]
        assert in_force, "a plan was reported before the first cap was set"
        assert s.cost.length_mm <= in_force[-1] * (1 + 1e-9)
    assert improvement_failures(out.solutions, "force", capped.epsilon) == []
    # nothing is reported while the reference search runs alone
    assert out.solutions[0].found_at_s >= anytime.REFERENCE_HEAD_S
    assert all(p.solution_count == 0 for p in prog if p.elapsed_s < anytime.REFERENCE_HEAD_S)
    assert prog[-1].solution_count == len(out.solutions)
    for p in prog:  # once a plan is out, progress shows the best one reported so far
        shown = [s for s in out.solutions if s.found_at_s <= p.elapsed_s]
        assert p.solution_count >= len(shown)
        if p.solution_count:
            best = out.solutions[p.solution_count - 1].cost
            assert p.best_max_normal_force_mN_per_mm == best.max_normal_force_mN_per_mm
            assert p.best_length_mm == best.length_mm

    # the reference is a real length search from the same seed: the first plan of any search
    # of this scene (shared by both objectives) is the detour, which the cap excludes
    first = run_anytime(make_problem(335, "length", 0.05, PlannerOptions())).solutions[0]
    assert shortest_mm <= first.cost.length_mm
    assert first.cost.length_mm > cap_mm
    plain = run_anytime(make_problem(335, "force", 2.0, PlannerOptions()))
    assert plain.solutions[0].segments == first.segments
    best_plain, best_capped = plain.solutions[-1].cost, out.solutions[-1].cost
    assert best_plain.length_mm > cap_mm
    assert best_plain.max_normal_force_mN_per_mm is not None
    assert best_capped.max_normal_force_mN_per_mm is not None
    assert best_plain.max_normal_force_mN_per_mm < best_capped.max_normal_force_mN_per_mm


def test_detour_cap_is_refused_for_the_length_objective() -> None:
    with pytest.raises(ValidationError, match="max_detour applies to the force objective"):
        _problem("length", options=PlannerOptions(max_detour=0.01))


def test_detour_cap_cancelled_during_its_reference_search_reports_nothing() -> None:
    out = run_anytime(
        _problem("force", 5.0, options=PlannerOptions(max_detour=0.01)), should_cancel=lambda: True
    )
    assert out.status == "cancelled" and out.solutions == []
    assert "reference length search" in out.message
