"""Algorithm 1 (anytime bottleneck planner, docs/science.md, planner) around a bounded ALG.

    c_max = inf
    while time allows:
        path = ALG(c_max);  c_max = C(path) / (1 + eps);  report path

With ``options.max_detour`` (force objective) a length search runs first and the force
search then only accepts plans at most (1 + max_detour) times as long as its shortest plan
(:func:`_run_detour_capped`).

ALG is the native backward RG-RRT (:class:`services.planning.search.RgRrtSearch`) or an OMPL
planner (:mod:`services.planning.ompl_alg`). Every path is certified independently
(:func:`services.planning.verify.certify_plan`) before it is reported; one that fails is
dropped from the tree and never reported. The search runs in short compiled batches so the
time limit (hard, honoured within ~100 ms), cancellation and progress callbacks stay live.
"""

from __future__ import annotations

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
from services.planning.meshes import MeshFields
from services.planning.problem import InvalidProblemError, PreparedProblem, prepare
from services.planning.search import Chain, FoundPlan, RgRrtSearch
from services.planning.solution import build_solution
from services.planning.tissues import PlanTissues, plan_tissues
from services.planning.verify import certify_plan

if TYPE_CHECKING:
    from services.anatomy.ingest import Anatomy
    from services.planning.diagnose import MeshGeometry

__all__ = ["InvalidProblemError", "run_anytime"]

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
REFERENCE_SLICE_S = 0.02
"""Detour cap: the two searches then alternate in slices of this length."""


class Alg(Protocol):
    name: str
    iterations: int
    restarts: int
    n: int

    def try_root(self) -> FoundPlan | None: ...
    def step(self, n_iterations: int, max_work: int = ...) -> FoundPlan | None: ...
    def set_bound(self, c_max: float, reuse: bool) -> None: ...
    def restart(self) -> None: ...
    def drop(self, node: int) -> None: ...


def _make_alg(prep: PreparedProblem) -> Alg:
    algo = prep.problem.options.algorithm
    if algo == "rg-rrt":
        return RgRrtSearch(prep, prep.problem.seed)
    from services.planning.ompl_alg import OmplRrtSearch

    return OmplRrtSearch(prep, prep.problem.seed)


def _objective_lower_bound(prep: PreparedProblem) -> float:
    """No plan can cost less (used to stop once the optimum is provably reached)."""
    if prep.objective == "force":
        return 0.0
    return float(np.min(np.linalg.norm(prep.entries - prep.root[None, :], axis=1)))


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
) -> PlanOutcome:
    """Plan until the time limit; report each strictly improved certified solution.

    The time limit (and ``found_at_s``) counts from the end of preparation: ``prepared`` is
    the anatomy's stored preparation (:mod:`services.anatomy.prepared`, built at upload); when
    it is not given it is built here first, which takes seconds and is not search time.
    ``certifier``: the anatomy's exact checker when the caller has built it already.
    Raises :class:`InvalidProblemError` for scenes that cannot be planned.
    """
    t_prep = time.monotonic()
    mesh_fields: MeshFields | None = None
    if anatomy is not None and anatomy.geometry_structures():
        mesh_fields = MeshFields.build(anatomy, problem, prepared=prepared, certifier=certifier)
    prep = prepare(problem, mesh_fields)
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
        outcome = _run_detour_capped(
            prep,
            mesh_fields,
            t0,
            on_solution,
            on_progress,
            should_cancel,
            initial_cost_bound,
            tissues,
        )
    else:
        runner = _Runner(
            prep, t0, on_solution, on_progress, should_cancel, initial_cost_bound, tissues=tissues
        )
        outcome = runner.run()
    return _explained(outcome, prep, mesh_fields)


def _run_detour_capped(
    prep: PreparedProblem,
    mesh_fields: MeshFields | None,
    t0: float,
    on_solution: Callable[[Solution], None] | None,
    on_progress: Callable[[Progress], None] | None,
    should_cancel: Callable[[], bool] | None,
    initial_cost_bound: float,
    tissues: PlanTissues | None = None,
) -> PlanOutcome:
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
    problem = prep.problem
    opts = problem.options
    assert opts.max_detour is not None
    detour = opts.max_detour
    ref_budget_s = opts.detour_reference_share * problem.time_limit_s

    def reference_progress(p: Progress) -> None:
        assert on_progress is not None  # no plan is reported yet: none is shown
        on_progress(
            p.model_copy(
                update={
                    "solution_count": 0,
                    "best_max_normal_force_mN_per_mm": None,
                    "best_length_mm": None,
                }
            )
        )

    ref = _Runner(
        prepare(problem.model_copy(update={"objective": "length"}), mesh_fields),
        t0,
        None,
        reference_progress if on_progress is not None else None,
        should_cancel,
        math.inf,
        time_limit_s=problem.time_limit_s,
        tissues=tissues,
    )
    ref.start()
    ref_used_s = 0.0

    def run_reference(until_s: float) -> None:
        nonlocal ref_used_s
        started = ref.elapsed()
        ref.advance(min(until_s, started + ref_budget_s - ref_used_s))
        ref_used_s += ref.elapsed() - started

    def reference_done() -> bool:
        return ref.over or ref_used_s >= ref_budget_s

    def reference_settled() -> bool:
        """Its shortest plan gained less than ``max_detour`` over the last half of its time
        (it runs alone until then: a plan reported before it settles can be left above the
        final cap, where no capped plan has to beat it)."""
        if not ref.solutions:
            return False
        half_s = 0.5 * ref.elapsed()
        earlier = [s for s in ref.solutions if s.found_at_s <= half_s]
        return bool(earlier) and (
            ref.solutions[-1].cost.length_mm >= earlier[-1].cost.length_mm * (1.0 - detour)
        )

    run_reference(min(REFERENCE_HEAD_S, ref_budget_s))
    while not reference_done() and not reference_settled():
        run_reference(ref.elapsed() + REFERENCE_SLICE_S)
    ref.on_progress = None
    if ref.cancelled:
        ref.finish()
        notes = ["during the detour cap's reference length search", *prep.notes]
        return _outcome([], _merged_progress(ref.progress(), None, []), True, notes)

    notes = list(prep.notes)
    shortest_mm = math.inf
    cap_mm = problem.needle.max_length_mm
    reported: list[Solution] = []

    def forward(s: Solution) -> None:
        reported.append(s)
        if on_solution is not None:
            on_solution(s)

    def forward_progress(p: Progress) -> None:
        assert on_progress is not None
        on_progress(_merged_progress(p, ref.progress(), reported))

    force = _Runner(
        prep,
        t0,
        forward,
        forward_progress if on_progress is not None else None,
        should_cancel,
        initial_cost_bound,
        tissues=tissues,
    )

    def take_reference(n_seen: int, final: bool) -> int:
        """Set the cap from the reference's plans so far; offer the gentlest within it."""
        nonlocal shortest_mm, cap_mm
        new = ref.solutions[n_seen:]
        if not new and not (final and ref.solutions):
            return n_seen
        shortest_mm = min(shortest_mm, ref.solutions[-1].cost.length_mm)
        # while the reference may still shorten, plans may be no longer than its shortest one
        # (a plan reported now and later left above the final cap would be a detour that no
        # capped plan has to beat); the detour allowance is granted once the reference ends
        allowance = detour if final else 0.0
        new_cap = min(problem.needle.max_length_mm, shortest_mm * (1.0 + allowance))
        if new_cap != cap_mm:
            cap_mm = new_cap
            force.limit_length(cap_mm)
        within = [s for s in ref.solutions if s.cost.length_mm <= cap_mm]
        if within:
            force.adopt(
                min(within, key=lambda s: float(s.cost.max_normal_force_mN_per_mm or math.inf))
            )
        return len(ref.solutions)

    seen = take_reference(0, reference_done())
    force.start()
    while not force.over:
        if reference_done():
            force.advance(math.inf)
            break
        force.advance(force.elapsed() + REFERENCE_SLICE_S)
        if force.over:
            break
        run_reference(ref.elapsed() + REFERENCE_SLICE_S)
        seen = take_reference(seen, reference_done())
    ref.finish()
    if math.isinf(shortest_mm):
        notes.append("detour cap not applied: the reference length search found no plan")
    else:
        notes.append(
            f"detour cap: shortest plan {shortest_mm:.3f} mm after {ref_used_s:.2f} s of "
            f"length search, plans limited to {cap_mm:.3f} mm (max_detour {detour:g})"
        )
    out = force.finish()
    progress = _merged_progress(out.progress, ref.progress(), reported)
    notes += [n for n in force.notes if n not in notes]
    return _outcome(reported, progress, out.status == "cancelled", notes)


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
        self.prep = prep
        self.tissues = tissues
        """Evaluated on each certified plan for its report; the search never sees it."""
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
        # loop state (kept here so that :meth:`advance` can resume)
        self.lower = _objective_lower_bound(prep)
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
        if math.isinf(self.best_cost):
            return math.inf
        return self.best_cost / (1.0 + self.problem.epsilon)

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
        # only the native search can polish (the OMPL ALG keeps no tree of its own kind)
        chain = self.alg.chain_of(found) if isinstance(self.alg, RgRrtSearch) else None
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
        assert isinstance(self.alg, RgRrtSearch)  # chains come only from the native search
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
        value = (
            cert.max_normal_force_mN_per_mm if self.prep.objective == "force" else cert.length_mm
        )
        assert value is not None
        sol = build_solution(
            tissues=tissues,
            index=len(self.solutions),
            found_at_s=self.elapsed(),
            iteration=self.alg.iterations,
            objective=self.prep.objective,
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
        """Bias later samples toward this plan's polyline (if the ALG supports a guide)."""
        set_guide = getattr(self.alg, "set_guide", None)
        if set_guide is not None:
            set_guide(points_mm[::4])  # ~2 mm apart

    def adopt(self, sol: Solution) -> bool:
        """Report a plan certified elsewhere (the detour cap's length search) if it meets this
        run's bound and limits; the search then has to beat it. False if it does not."""
        value = (
            sol.cost.max_normal_force_mN_per_mm
            if self.prep.objective == "force"
            else sol.cost.length_mm
        )
        if value is None or not value <= self.c_max():
            return False
        if sol.cost.length_mm > self.problem.needle.max_length_mm:
            return False
        adopted = sol.model_copy(
            update={
                "index": len(self.solutions),
                "objective": self.prep.objective,
                "found_at_s": self.elapsed(),
            }
        )
        self._accept(adopted, value, np.asarray(adopted.points_mm))
        return True

    def limit_length(self, max_length_mm: float) -> None:
        """Lower the maximum insertion length from now on (search, pruning, certification);
        plans already reported stay as they are."""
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
        self.next_progress = self.elapsed() + PROGRESS_INTERVAL_S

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
            w0 = getattr(alg, "work", 0)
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
            dw = getattr(alg, "work", 0) - w0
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
        close = getattr(self.alg, "close", None)
        if close is not None:
            close()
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
