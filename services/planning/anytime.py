"""Algorithm 1 (anytime bottleneck planner, docs/science.md, planner) around a bounded ALG.

    c_max = inf
    while time allows:
        path = ALG(c_max);  c_max = C(path) / (1 + eps);  report path

With ``options.max_detour`` (force objective) a length search runs first and the force
search then only accepts plans at most (1 + max_detour) times as long as its shortest plan
(:class:`_DetourCappedRun`).

ALG is the native backward RG-RRT (:class:`services.planning.search.RgRrtSearch`) or an OMPL
planner (:mod:`services.planning.ompl_alg`). Every path is certified independently
(:func:`services.planning.verify.certify_plan`) before it is reported; one that fails is
dropped from the tree and never reported. The search runs in short compiled batches so the
time limit (hard, honoured within ~100 ms), cancellation and progress callbacks stay live.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Literal, Protocol

import numpy as np

from schemas.planning import PlanningProblem, PlanOutcome, Progress, Solution
from services.anatomy.certify import Certifier
from services.anatomy.prepared import PreparedAnatomy
from services.planning import rgrrt
from services.planning.geometry import Segment
from services.planning.meshes import MeshFields
from services.planning.problem import InvalidProblemError, PreparedProblem, prepare
from services.planning.search import Chain, FoundPlan, RgRrtSearch
from services.planning.solution import build_solution
from services.planning.tissues import PlanTissues, plan_tissues
from services.planning.verify import certify_plan

if TYPE_CHECKING:
    from services.anatomy.ingest import Anatomy
    from services.planning.diagnose import MeshGeometry

__all__ = ["InvalidProblemError", "PreparationOverrunError", "run_anytime"]

log = logging.getLogger(__name__)

PROGRESS_INTERVAL_S = 0.2
BATCH_TARGET_S = 0.01
MIN_BATCH = 32
MAX_BATCH = 1 << 20
POLISH_SIGMA_MM = 2.0
POLISH_MAX_FACTOR = 8
REFERENCE_HEAD_S = 0.04
"""Detour cap: the length search runs alone at least this long before the force search
starts, then until it has settled (on the random-sphere scenes its first plan comes within
~3 ms; three in four have settled after 40 ms, nine in ten after 80 ms)."""
INCUMBENT_POLISH_ITERATIONS = 1 << 12
"""An earlier run's best plan is polished as hard as a plan that cost this many iterations."""
REFERENCE_SLICE_S = 0.02
"""Detour cap: the two searches then alternate in slices of this length."""


class Alg(Protocol):
    """What Algorithm 1 asks of its bounded search (the ALG of docs/science.md, planner)."""

    name: str
    iterations: int
    restarts: int
    n: int
    """Tree size (progress reports)."""
    work: int
    """Work units done so far (batches are sized by it); 0 for a search that does not count."""

    def try_root(self) -> FoundPlan | None:
        """The one-arc plan from the target straight to an insertion candidate, if valid."""
        ...

    def step(self, n_iterations: int, max_work: int = ...) -> FoundPlan | None:
        """Search up to ``n_iterations`` (or ``max_work``); a plan below the bound, if any."""
        ...

    def set_bound(self, c_max: float, reuse: bool) -> None:
        """Only plans costing less than ``c_max`` count from now on (``reuse``: prune the
        tree instead of starting a new one)."""
        ...

    def restart(self) -> None: ...
    def drop(self, node: int) -> None:
        """Forget a plan that failed certification so it is not found again."""
        ...

    def set_guide(self, points_mm: np.ndarray) -> None:
        """Bias later samples toward the best plan's polyline (a no-op where unsupported)."""
        ...

    def chain_of(self, found: FoundPlan) -> Chain | None:
        """The plan's waypoints for polishing; None where the search cannot polish."""
        ...

    def polish(self, chain: Chain, n_moves: int, sigma_mm: float) -> FoundPlan | None:
        """A locally improved plan through ``chain``, or None."""
        ...

    def close(self) -> None:
        """Release what the search holds (native objects); the search is not used again."""
        ...


def _make_alg(prep: PreparedProblem) -> Alg:
    algo = prep.problem.options.algorithm
    if algo == "rg-rrt":
        return RgRrtSearch(prep, prep.problem.seed)
    from services.planning.ompl_alg import OmplRrtSearch

    return OmplRrtSearch(prep, prep.problem.seed)


class PreparationOverrunError(RuntimeError):
    """The job's preparation took longer than its budget; the search did not start."""

    def __init__(self, step: str, spent_s: float, budget_s: float) -> None:
        self.message = (
            f"preparation took {spent_s:.1f} s (up to {step}), more than the budget of "
            f"{budget_s:g} s; simplify the scene (fewer spheres, a smaller anatomy)"
        )
        super().__init__(self.message)


def run_anytime(
    problem: PlanningProblem,
    anatomy: Anatomy | None = None,
    *,
    on_solution: Callable[[Solution], None] | None = None,
    on_progress: Callable[[Progress], None] | None = None,
    should_cancel: Callable[[], bool] | None = None,
    initial_cost_bound: float = math.inf,
    prepared: PreparedAnatomy | None = None,
    certifier: Certifier | None = None,
    incumbent: Solution | None = None,
    preparation_budget_s: float = math.inf,
) -> PlanOutcome:
    """Plan until the time limit; report each strictly improved certified solution.

    ``initial_cost_bound`` and ``incumbent``: where an earlier run of the same problem got to
    (a job resumed after its worker stopped). The search then only reports plans below that
    bound, and starts from the incumbent plan (the best one stored) rather than from nothing:
    it polishes it first and draws part of its samples near it, so a short remaining time
    still improves on it.

    The time limit (and ``found_at_s``) counts from the end of preparation: ``prepared`` is
    the anatomy's stored preparation (:mod:`services.anatomy.prepared`, built at upload); when
    it is not given it is built here first, which takes seconds and is not search time.
    ``certifier``: the anatomy's exact checker when the caller has built it already.
    ``preparation_budget_s`` bounds that preparation, so that a job's wall time stays within
    its time limit plus the budget: it is checked after each preparation step (the steps
    themselves are compiled code and cannot be interrupted), and an overrun raises
    :class:`PreparationOverrunError` before any search.
    Raises :class:`InvalidProblemError` for scenes that cannot be planned.
    """
    t_prep = time.monotonic()

    def check_budget(step: str) -> None:
        spent_s = time.monotonic() - t_prep
        if spent_s > preparation_budget_s:
            raise PreparationOverrunError(step, spent_s, preparation_budget_s)

    mesh_fields: MeshFields | None = None
    if anatomy is not None and anatomy.geometry_structures():
        mesh_fields = MeshFields.build(anatomy, problem, prepared=prepared, certifier=certifier)
        check_budget("the anatomy's mesh fields")
    prep = prepare(problem, mesh_fields)
    check_budget("the scene (obstacle arrays)")
    regions = anatomy.tissue_regions() if anatomy is not None else []
    tissues = plan_tissues(problem, prep.friction, regions)
    t0 = time.monotonic()
    if mesh_fields is not None:
        # the anatomy's preparation (stored at upload, or built once here): not search time
        prep.notes.append(f"anatomy prepared in {t0 - t_prep:.2f} s")
    if tissues is not None:
        prep.notes.append(
            "each solution is also evaluated along the anatomy's tissue regions "
            "(solution.tissues); the search optimised the default tissue's force"
        )
    elif problem.tissues:
        prep.notes.append("tissue table not used: the anatomy has no tissue regions")
    if problem.objective == "force" and problem.options.max_detour is not None:
        outcome = _DetourCappedRun(
            prep,
            mesh_fields,
            t0,
            on_solution,
            on_progress,
            should_cancel,
            initial_cost_bound,
            tissues,
        ).run()
    else:
        runner = _Runner(
            prep, t0, on_solution, on_progress, should_cancel, initial_cost_bound, tissues=tissues
        )
        runner.incumbent = incumbent
        outcome = runner.run()
    return _explained(outcome, prep, mesh_fields)


class _DetourCappedRun:
    """Force objective under a detour cap: plans at most (1 + max_detour) x the shortest plan
    that a length search (the reference) has found.

    The reference searches alone for at least :data:`REFERENCE_HEAD_S`, until its shortest
    plan gained less than max_detour over the last half of its time, then alternates with
    the force search in slices until it has used ``detour_reference_share`` of the time
    limit. Until then the cap is the reference's shortest plan so far, so a plan reported
    early ends above the final cap by at most what the reference gained later; when it
    ends, the cap becomes (1 + max_detour) x its shortest plan. Plans already reported stay.
    Whenever the cap changes, the gentlest reference plan within it is reported if it beats
    the best so far (the first is the run's first solution). Without any reference plan the
    force search runs uncapped.
    """

    def __init__(
        self,
        prep: PreparedProblem,
        mesh_fields: MeshFields | None,
        t0: float,
        on_solution: Callable[[Solution], None] | None,
        on_progress: Callable[[Progress], None] | None,
        should_cancel: Callable[[], bool] | None,
        initial_cost_bound: float,
        tissues: PlanTissues | None = None,
    ) -> None:
        problem = prep.problem
        assert problem.options.max_detour is not None
        self.prep = prep
        self.problem = problem
        self.detour = problem.options.max_detour
        self.ref_budget_s = problem.options.detour_reference_share * problem.time_limit_s
        self.ref_used_s = 0.0
        self.on_solution = on_solution
        self.on_progress = on_progress
        self.shortest_mm = math.inf
        self.cap_mm = problem.needle.max_length_mm
        self.reported: list[Solution] = []
        self.ref = _Runner(
            prepare(problem.model_copy(update={"objective": "length"}), mesh_fields),
            t0,
            None,
            self._reference_progress if on_progress is not None else None,
            should_cancel,
            math.inf,
            time_limit_s=problem.time_limit_s,
            tissues=tissues,
        )
        self.force = _Runner(
            prep,
            t0,
            self._forward,
            self._forward_progress if on_progress is not None else None,
            should_cancel,
            initial_cost_bound,
            tissues=tissues,
        )

    # ------------------------------------------------------------------ callbacks
    def _reference_progress(self, p: Progress) -> None:
        """The reference's progress while it runs alone: no plan is reported yet."""
        assert self.on_progress is not None
        self.on_progress(
            p.model_copy(
                update={
                    "solution_count": 0,
                    "best_max_normal_force_mN_per_mm": None,
                    "best_length_mm": None,
                }
            )
        )

    def _forward(self, s: Solution) -> None:
        self.reported.append(s)
        if self.on_solution is not None:
            self.on_solution(s)

    def _forward_progress(self, p: Progress) -> None:
        assert self.on_progress is not None
        self.on_progress(_merged_progress(p, self.ref.progress(), self.reported))

    # ------------------------------------------------------------------ reference
    def _run_reference(self, until_s: float) -> None:
        ref = self.ref
        started = ref.elapsed()
        ref.advance(min(until_s, started + self.ref_budget_s - self.ref_used_s))
        self.ref_used_s += ref.elapsed() - started

    def _reference_done(self) -> bool:
        return self.ref.over or self.ref_used_s >= self.ref_budget_s

    def _reference_settled(self) -> bool:
        """Its shortest plan gained less than ``max_detour`` over the last half of its time
        (it runs alone until then: a plan reported before it settles can be left above the
        final cap, where no capped plan has to beat it)."""
        sols = self.ref.solutions
        if not sols:
            return False
        half_s = 0.5 * self.ref.elapsed()
        earlier = [s for s in sols if s.found_at_s <= half_s]
        return bool(earlier) and (
            sols[-1].cost.length_mm >= earlier[-1].cost.length_mm * (1.0 - self.detour)
        )

    def _take_reference(self, n_seen: int, final: bool) -> int:
        """Set the cap from the reference's plans so far; offer the gentlest within it."""
        sols = self.ref.solutions
        new = sols[n_seen:]
        if not new and not (final and sols):
            return n_seen
        self.shortest_mm = min(self.shortest_mm, sols[-1].cost.length_mm)
        # while the reference may still shorten, plans may be no longer than its shortest one
        # (a plan reported now and later left above the final cap would be a detour that no
        # capped plan has to beat); the detour allowance is granted once the reference ends
        allowance = self.detour if final else 0.0
        new_cap = min(self.problem.needle.max_length_mm, self.shortest_mm * (1.0 + allowance))
        if new_cap != self.cap_mm:
            self.cap_mm = new_cap
            self.force.limit_length(self.cap_mm)
        within = [s for s in sols if s.cost.length_mm <= self.cap_mm]
        if within:
            self.force.adopt(
                min(within, key=lambda s: float(s.cost.max_normal_force_mN_per_mm or math.inf))
            )
        return len(sols)

    # ------------------------------------------------------------------ run
    def run(self) -> PlanOutcome:
        ref, force = self.ref, self.force
        ref.start()
        self._run_reference(min(REFERENCE_HEAD_S, self.ref_budget_s))
        while not self._reference_done() and not self._reference_settled():
            self._run_reference(ref.elapsed() + REFERENCE_SLICE_S)
        ref.on_progress = None
        if ref.cancelled:
            ref.finish()
            notes = ["during the detour cap's reference length search", *self.prep.notes]
            return _outcome([], _merged_progress(ref.progress(), None, []), True, notes)

        notes = list(self.prep.notes)
        seen = self._take_reference(0, self._reference_done())
        force.start()
        while not force.over:
            if self._reference_done():
                force.advance(math.inf)
                break
            force.advance(force.elapsed() + REFERENCE_SLICE_S)
            if force.over:
                break
            self._run_reference(ref.elapsed() + REFERENCE_SLICE_S)
            seen = self._take_reference(seen, self._reference_done())
        ref.finish()
        if math.isinf(self.shortest_mm):
            notes.append("detour cap not applied: the reference length search found no plan")
        else:
            notes.append(
                f"detour cap: shortest plan {self.shortest_mm:.3f} mm after "
                f"{self.ref_used_s:.2f} s of length search, plans limited to "
                f"{self.cap_mm:.3f} mm (max_detour {self.detour:g})"
            )
        out = force.finish()
        progress = _merged_progress(out.progress, ref.progress(), self.reported)
        notes += [n for n in force.notes if n not in notes]
        return _outcome(self.reported, progress, out.status == "cancelled", notes)


def _merged_progress(p: Progress, ref: Progress | None, solutions: list[Solution]) -> Progress:
    """Progress of a capped run: both searches' iterations, the best costs those of the last
    reported plan (reference plans are not reported as such)."""
    best = solutions[-1].cost if solutions else None
    return p.model_copy(
        update={
            "iterations": p.iterations + (0 if ref is None else ref.iterations),
            "restarts": p.restarts + (0 if ref is None else ref.restarts),
            "solution_count": len(solutions),
            "best_max_normal_force_mN_per_mm": None
            if best is None
            else best.max_normal_force_mN_per_mm,
            "best_length_mm": None if best is None else best.length_mm,
        }
    )


class _Runner:
    def __init__(
        self,
        prep: PreparedProblem,
        t0: float,
        on_solution: Callable[[Solution], None] | None,
        on_progress: Callable[[Progress], None] | None,
        should_cancel: Callable[[], bool] | None,
        initial_cost_bound: float,
        time_limit_s: float | None = None,
        tissues: PlanTissues | None = None,
    ) -> None:
        self.tissues = tissues
        """Evaluated on each certified plan for its report; the search never sees it."""
        # a run owns its problem and parameter vector: the detour cap lowers the length limit
        # of the force run (limit_length) without touching the caller's or the other run's
        self.prep = dataclasses.replace(prep, prm=prep.prm.copy())
        self.problem = prep.problem
        self.t0 = t0
        self.time_limit_s = prep.problem.time_limit_s if time_limit_s is None else time_limit_s
        """Search time from ``t0`` (the problem's own limit unless a caller splits it)."""
        self.on_solution = on_solution
        self.on_progress = on_progress
        self.should_cancel = should_cancel
        self.best_cost = initial_cost_bound
        self.solutions: list[Solution] = []
        self.rejected = 0
        self.rounds = 0
        self.alg = _make_alg(prep)
        self.best_force: float | None = None
        self.best_length: float | None = None
        opts = self.problem.options
        self.restart_base = opts.restart_iterations
        self.restart_limit = float(opts.restart_iterations)
        self.since = 0
        self.cert_reserve_s = 0.0
        self.last_found_iteration = 0
        self.polish_s = 0.0
        self.notes: list[str] = []
        """Remarks for the outcome's message (set when the run ends)."""
        self.incumbent: Solution | None = None
        """The best plan of an earlier run of this problem, to start from (see run_anytime)."""
        # loop state (kept here so that :meth:`advance` can resume)
        # no plan can cost less: the run stops once the optimum is provably reached
        self.lower = prep.objective.lower_bound(prep.root, prep.entries)
        self.cancelled = False
        self.optimal = False
        self.over = False
        self.root_tried = False
        self.batch = 256
        self.work_rate = 2e8  # work units per second, re-measured every batch
        self.next_progress = 0.0

    # ------------------------------------------------------------------ helpers
    def elapsed(self) -> float:
        return time.monotonic() - self.t0

    def c_max(self) -> float:
        return self.prep.objective.next_bound(self.best_cost, self.problem.epsilon)

    def progress(self) -> Progress:
        return Progress(
            elapsed_s=self.elapsed(),
            iterations=self.alg.iterations,
            restarts=self.alg.restarts,
            solution_count=len(self.solutions),
            best_max_normal_force_mN_per_mm=self.best_force,
            best_length_mm=self.best_length,
            tree_size=self.alg.n,
            round=self.rounds,
        )

    def handle(self, found: FoundPlan) -> None:
        """A plan below the bound: polish it locally, then certify and report it.

        The first plan is reported at once, as RG-RRT found it (so both objectives share it
        for a given seed), and its polished version follows if that meets the new bound."""
        t_start = time.monotonic()
        iterations_since = self.alg.iterations - self.last_found_iteration
        self.last_found_iteration = self.alg.iterations
        chain = self.alg.chain_of(found)
        if not self.solutions:
            if self.report(found) and chain is not None:
                polished = self.polished(chain, iterations_since)
                if polished is not None and polished.cost <= self.c_max():
                    self.report(polished)
        else:
            polished = self.polished(chain, iterations_since) if chain is not None else None
            if polished is None or not self.report(polished):
                self.report(found)
        # the search stops early enough that a last plan can still be polished and certified
        self.cert_reserve_s = max(self.cert_reserve_s, 1.5 * (time.monotonic() - t_start))

    def polished(self, chain: Chain, iterations_since: int) -> FoundPlan | None:
        """Local waypoint moves (:mod:`services.planning.polish`); their number grows with the
        search effort the plan cost, so late, hard-won plans get polished hardest."""
        moves = self.problem.options.polish_moves
        if moves <= 0:
            return None
        n_moves = min(POLISH_MAX_FACTOR * moves, moves + iterations_since // 16)
        t_start = time.monotonic()
        out = self.alg.polish(chain, n_moves, POLISH_SIGMA_MM)
        self.polish_s += time.monotonic() - t_start
        return out

    def report(self, found: FoundPlan) -> bool:
        """Certify and report one plan; False (and dropped from the tree) if it fails."""
        t_cert = time.monotonic()
        cert = certify_plan(
            self.prep, found.segments, claimed_cost=found.cost, cost_bound=self.best_cost
        )
        tissues = None
        if cert.ok and self.tissues is not None:
            tissues = self.tissues.report(found.segments)
        # the search stops early enough that a last plan can still be certified (and
        # evaluated along its tissues) in time
        self.cert_reserve_s = max(self.cert_reserve_s, 1.5 * (time.monotonic() - t_cert))
        if not cert.ok:
            self.rejected += 1
            log.warning("plan rejected by certification: %s", "; ".join(cert.reasons))
            self.alg.drop(found.node)
            return False
        value = self.prep.objective.cost(cert.length_mm, cert.max_normal_force_mN_per_mm)
        assert value is not None  # certification fails a force plan without a force model
        sol = build_solution(
            tissues=tissues,
            index=len(self.solutions),
            found_at_s=self.elapsed(),
            iteration=self.alg.iterations,
            objective=self.prep.objective.name,
            segments=found.segments,
            cert=cert,
            kappa_max_per_mm=self.problem.needle.kappa_max_per_mm,
        )
        self._accept(sol, value, cert.points_mm)
        return True

    def _accept(self, sol: Solution, value: float, points_mm: np.ndarray) -> None:
        """Report a certified plan and make it the bound the search must beat."""
        self.solutions.append(sol)
        self.best_cost = value
        self.best_force = sol.cost.max_normal_force_mN_per_mm
        self.best_length = sol.cost.length_mm
        if self.on_solution is not None:
            self.on_solution(sol)
        self.rounds += 1
        self.guide_along(points_mm)
        self.alg.set_bound(self.c_max(), self.problem.options.reuse_tree)
        self.since = 0
        self.restart_limit = float(self.restart_base)

    def guide_along(self, points_mm: np.ndarray) -> None:
        """Bias later samples toward this plan's polyline."""
        self.alg.set_guide(points_mm[::4])  # ~2 mm apart

    def adopt(self, sol: Solution) -> bool:
        """Report a plan certified elsewhere (the detour cap's length search) if it meets this
        run's bound and limits; the search then has to beat it. False if it does not."""
        value = self.prep.objective.cost(sol.cost.length_mm, sol.cost.max_normal_force_mN_per_mm)
        if value is None or not value <= self.c_max():
            return False
        if sol.cost.length_mm > self.problem.needle.max_length_mm:
            return False
        adopted = sol.model_copy(
            update={
                "index": len(self.solutions),
                "objective": self.prep.objective.name,
                "found_at_s": self.elapsed(),
            }
        )
        self._accept(adopted, value, np.asarray(adopted.points_mm))
        return True

    def limit_length(self, max_length_mm: float) -> None:
        """Lower the maximum insertion length from now on (search, pruning, certification) of
        this run only; plans already reported stay as they are."""
        needle = self.problem.needle.model_copy(update={"max_length_mm": max_length_mm})
        self.problem = self.problem.model_copy(update={"needle": needle})
        self.prep.problem = self.problem
        self.prep.prm[rgrrt.P_MAX_LEN] = max_length_mm
        self.alg.set_bound(self.c_max(), True)

    # ------------------------------------------------------------------ loop
    def run(self) -> PlanOutcome:
        self.start()
        self.advance(math.inf)
        return self.finish()

    def start(self) -> None:
        self.alg.set_bound(self.c_max(), True)
        if self.incumbent is not None:
            self.start_from(self.incumbent)
        self.next_progress = self.elapsed() + PROGRESS_INTERVAL_S

    def start_from(self, incumbent: Solution) -> None:
        """Continue from an earlier run's best plan: sample near it and polish it once (the
        polished plan is reported only if it beats the bound and passes certification)."""
        self.guide_along(np.asarray(incumbent.points_mm, dtype=float))
        if not isinstance(self.alg, RgRrtSearch):
            return
        chain = self.alg.chain_through(
            [
                Segment(
                    np.asarray(s.start_position_mm, dtype=float),
                    np.asarray(s.start_tangent, dtype=float),
                    np.asarray(s.bend_direction, dtype=float),
                    s.curvature_per_mm,
                    s.length_mm,
                )
                for s in incumbent.segments
            ]
        )
        if chain is None:
            return
        polished = self.polished(chain, INCUMBENT_POLISH_ITERATIONS)
        if polished is not None and polished.cost <= self.c_max():
            self.report(polished)

    def advance(self, until_s: float) -> bool:
        """Search until ``until_s`` (from ``t0``) or the end of the run; True once it has ended
        (time limit, cancel, or provably optimal). Resumable, so two searches can alternate."""
        alg = self.alg
        while not self.over and self.elapsed() < until_s:
            now = self.elapsed()
            if now >= self.time_limit_s - min(self.cert_reserve_s, 0.5 * self.time_limit_s):
                self.over = True
                break
            if self.should_cancel is not None and self.should_cancel():
                self.cancelled = self.over = True
                break
            if self.best_cost <= self.lower:
                self.optimal = self.over = True
                break
            if not self.root_tried:
                self.root_tried = True
                found = alg.try_root()
                if found is not None:
                    self.handle(found)
                continue
            it0 = alg.iterations
            w0 = alg.work
            t_batch = time.monotonic()
            remaining = min(self.time_limit_s, until_s) - now
            target = min(BATCH_TARGET_S, max(0.001, 0.5 * remaining))
            # restarts fall on exact iteration counts, so a seed fixes the whole sequence of
            # solutions (only where the time limit cuts it depends on the machine); the work
            # budget only splits batches, it never changes what the search does
            until_restart = max(1, math.ceil(self.restart_limit) - self.since)
            max_work = max(1000, int(self.work_rate * target))
            found = alg.step(min(self.batch, until_restart), max_work)
            dt = time.monotonic() - t_batch
            done = alg.iterations - it0
            dw = alg.work - w0
            if dw > 0 and dt > 0.0:
                self.work_rate = max(1e6, 0.5 * self.work_rate + 0.5 * dw / dt)
            self.since += done
            if found is not None:
                self.handle(found)
            elif self.since >= math.ceil(self.restart_limit):
                alg.restart()
                self.since = 0
                self.restart_limit *= 1.0 + self.problem.options.restart_growth
            if done > 0 and dt > 0.0:
                self.batch = int(min(MAX_BATCH, max(MIN_BATCH, done / dt * target)))
            if self.on_progress is not None and self.elapsed() >= self.next_progress:
                self.on_progress(self.progress())
                self.next_progress = self.elapsed() + PROGRESS_INTERVAL_S
        return self.over

    def finish(self) -> PlanOutcome:
        progress = self.progress()
        self.alg.close()
        if self.on_progress is not None:
            self.on_progress(progress)
        self.notes = []
        if self.polish_s > 0.0:
            self.notes.append(f"{1000 * self.polish_s:.0f} ms polishing plans")
        if self.rejected:
            self.notes.append(f"{self.rejected} plan(s) rejected by certification")
        if self.optimal:
            self.notes.append("stopped early: no plan can cost less")
        self.notes.extend(self.prep.notes)
        return _outcome(self.solutions, progress, self.cancelled, self.notes)


def _explained(
    outcome: PlanOutcome, prep: PreparedProblem, meshes: MeshGeometry | None
) -> PlanOutcome:
    """A run without plans says what bound the search (:mod:`services.planning.diagnose`,
    exact probes, ~0.1 s); if the diagnosis itself fails the message stays as it was."""
    if outcome.status != "no_solution":
        return outcome
    try:
        from services.planning.diagnose import explain_no_plan

        why = explain_no_plan(
            prep,
            certifier=None if meshes is None else meshes.certifier,
            entry_structure=None if meshes is None else meshes.entry_structure,
            iterations=outcome.progress.iterations,
            tree_size=outcome.progress.tree_size,
        )
    except Exception:
        log.exception("could not diagnose the run without plans")
        return outcome
    rest = outcome.message.removeprefix("no plan found: ")
    return outcome.model_copy(update={"message": f"no plan found: {why}; {rest}"})


def _outcome(
    solutions: list[Solution], progress: Progress, cancelled: bool, notes: list[str]
) -> PlanOutcome:
    n = len(solutions)
    summary = "; ".join(
        [
            f"{n} solution(s) in {progress.elapsed_s:.2f} s, {progress.iterations} iterations, "
            f"{progress.restarts} restart(s)",
            *notes,
        ]
    )
    status: Literal["succeeded", "no_solution", "cancelled"]
    if cancelled:
        status = "cancelled"
        message = "cancelled: " + summary
    elif n:
        status = "succeeded"
        message = summary
    else:
        status = "no_solution"
        message = "no plan found: " + summary
    return PlanOutcome(status=status, message=message, solutions=solutions, progress=progress)
