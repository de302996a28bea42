"""The OMPL ALG (oc.RRT with the needle propagator) inside Algorithm 1."""

from __future__ import annotations

import itertools

import pytest

from schemas.planning import PlannerOptions
from services.planning import warmup
from services.planning.anytime import run_anytime
from tests.test_planning_planner import _problem
from tests.test_planning_support import check_solution


@pytest.mark.slow
@pytest.mark.parametrize("objective", ["force", "length"])
def test_ompl_alg_reports_certified_strictly_improving_plans(objective: str) -> None:
    warmup()
    problem = _problem(objective, 1.5, options=PlannerOptions(algorithm="ompl-rrt"))
    out = run_anytime(problem)
    assert out.status == "succeeded", out.message
    assert len(out.solutions) >= 2
    for s in out.solutions:
        assert check_solution(s, problem) == []
    values = [
        float(s.cost.max_normal_force_mN_per_mm or 0.0)
        if objective == "force"
        else s.cost.length_mm
        for s in out.solutions
    ]
    assert all(b < a for a, b in itertools.pairwise(values))
    assert out.progress.elapsed_s <= 1.5 + 0.1
