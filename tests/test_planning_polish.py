"""Local polishing of found plans: improves by the objective's rule, breaks no planning rule.

Every polished plan is re-checked by the independent routine of the planner tests (curvature,
continuity, endpoints, clearance against the spheres, cost recomputed with the whole-path
force model) and its cost is recomputed from its segments here."""

from __future__ import annotations

import math

import numpy as np
import pytest

from schemas.planning import PlannerOptions, PlanningProblem, Solution, Target
from services.planning import rgrrt
from services.planning.geometry import segment_end
from services.planning.polish import polish_chain
from services.planning.problem import PreparedProblem, prepare
from services.planning.search import Chain, FoundPlan, RgRrtSearch
from services.planning.solution import build_solution
from services.planning.verify import certify_plan
from tests.test_planning_planner import FRICTION, _problem
from tests.test_planning_support import check_solution, force_cost


def _plain_plan(problem: PlanningProblem) -> tuple[RgRrtSearch, FoundPlan]:
    """A plan exactly as RG-RRT finds it (the scene blocks the one-arc plan)."""
    search = RgRrtSearch(prepare(problem), problem.seed)
    assert search.try_root() is None
    for _ in range(200):
        found = search.step(2000)
        if found is not None:
            return search, found
    raise AssertionError("no plan found")


def _chain(search: RgRrtSearch, found: FoundPlan) -> Chain:
    chain = search.chain_of(found)
    assert chain is not None and chain.waypoints_mm.shape[0] == len(found.segments) - 1
    return chain


def _solution(prep: PreparedProblem, found: FoundPlan) -> Solution:
    cert = certify_plan(prep, found.segments, claimed_cost=found.cost)
    assert cert.ok, cert.reasons
    return build_solution(
        index=0, found_at_s=0.0, iteration=0, objective=prep.objective.name,
        segments=found.segments, cert=cert,
        kappa_max_per_mm=prep.problem.needle.kappa_max_per_mm,
    )  # fmt: skip


def _length_and_force(found: FoundPlan, problem: PlanningProblem) -> tuple[float, float]:
    lengths = [s.length_mm for s in found.segments]
    curvatures = [s.curvature_per_mm for s in found.segments]
    fr = FRICTION.model_dump()
    return sum(lengths), force_cost(lengths, curvatures, fr, problem.needle.kappa_max_per_mm)


@pytest.mark.parametrize("objective", ["force", "length"])
@pytest.mark.parametrize("seed", [3, 11])
def test_polished_plan_improves_by_the_objectives_rule_and_breaks_no_rule(
    objective: str, seed: int
) -> None:
    problem = _problem(objective, seed=seed, options=PlannerOptions(polish_moves=0))
    search, found = _plain_plan(problem)
    length0, force0 = _length_and_force(found, problem)
    polished = search.polish(_chain(search, found), 4000, 2.0)
    assert polished is not None
    length1, force1 = _length_and_force(polished, problem)
    if objective == "force":
        assert math.isclose(polished.cost, force1, rel_tol=1e-9)
        assert force1 < force0 or (force1 <= force0 * (1 + 1e-12) and length1 < length0)
        assert force1 <= force0 * (1 + 1e-12)
    else:
        assert math.isclose(polished.cost, length1, rel_tol=1e-9)
        assert length1 < length0
    assert check_solution(_solution(search.prep, polished), problem) == []
    # the polished chain was adopted into the tree: its node leads back to the root
    j, hops = polished.node, 0
    while j != 0:
        j = int(search.parent[j])
        hops += 1
    assert hops == len(polished.segments) - 1


def test_polishing_from_a_free_tip_heading_keeps_that_heading_and_every_rule() -> None:
    """No approach direction: the chain keeps the found plan's tip heading (its first
    waypoint then lies exactly ahead of the tip, the straight-arc case)."""
    problem = _problem(
        "force", seed=11, target=Target(position_mm=(60.0, 55.0, 120.0)),
        options=PlannerOptions(polish_moves=0),
    )  # fmt: skip
    search, found = _plain_plan(problem)
    polished = search.polish(_chain(search, found), 4000, 2.0)
    assert polished is not None
    assert check_solution(_solution(search.prep, polished), problem) == []
    tip_heading = segment_end(found.segments[-1])[1]
    np.testing.assert_allclose(segment_end(polished.segments[-1])[1], tip_heading, atol=1e-9)


def test_polishing_is_deterministic_for_a_seed() -> None:
    problem = _problem("length", seed=5, options=PlannerOptions(polish_moves=0))
    plans = []
    for _ in range(2):
        search, found = _plain_plan(problem)
        polished = search.polish(_chain(search, found), 1500, 2.0)
        assert polished is not None
        plans.append(polished)
    a, b = plans
    assert len(a.segments) == len(b.segments)
    for x, y in zip(a.segments, b.segments, strict=True):
        assert np.array_equal(x.start_mm, y.start_mm) and x.length_mm == y.length_mm


def test_no_moves_or_an_invalid_chain_gives_nothing() -> None:
    problem = _problem("length", seed=3, options=PlannerOptions(polish_moves=0))
    search, found = _plain_plan(problem)
    assert search.polish(_chain(search, found), 0, 2.0) is None
    p = search.prep
    root = search.F[:, 0].copy()
    # a waypoint behind the tip: no forward arc of the needle reaches it
    behind = (p.root + 5.0 * p.approach)[None, :]
    args = dict(
        entries=p.entries, spheres=p.spheres_eff, mesh=p.mesh, prm=p.prm, fparams=p.fparams,
        rng=search.rng, n_moves=50,
        sigma_mm=2.0, by_force=False,
    )  # fmt: skip
    assert polish_chain(root, behind, **args) is None  # type: ignore[arg-type]
    # a waypoint inside a sphere obstacle
    centre = p.spheres_eff[0, :3]
    assert polish_chain(root, centre[None, :], **args) is None  # type: ignore[arg-type]


def test_a_straight_chain_in_free_space_only_gets_shorter_by_deleting_waypoints() -> None:
    """Target heading straight at the insertion point, no obstacles: the straight line is the
    shortest plan; polishing a straight chain with extra waypoints keeps it straight."""
    problem = _problem(
        "length", spheres=[], seed=1, options=PlannerOptions(polish_moves=0),
    )  # fmt: skip
    prep = prepare(problem)
    search = RgRrtSearch(prep, 1)
    root = search.F[:, 0].copy()
    root[rgrrt.UX : rgrrt.UZ + 1] = (prep.entries[0] - prep.root) / np.linalg.norm(
        prep.entries[0] - prep.root
    )
    line = prep.root[None, :] + np.linspace(0.2, 0.8, 4)[:, None] * (prep.entries[0] - prep.root)
    res = polish_chain(
        root, line, entries=prep.entries, spheres=prep.spheres_eff, mesh=prep.mesh, prm=prep.prm,
        fparams=prep.fparams,
        rng=search.rng, n_moves=500, sigma_mm=2.0, by_force=False,
    )  # fmt: skip
    # nothing is shorter than the straight line, so no move is ever accepted
    assert res is None
