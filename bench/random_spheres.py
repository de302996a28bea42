"""Random-sphere benchmark: the paper's experiment (docs/science.md, experiments).

Protocol: start position (50, 50, 0) (insertion direction free), goal pose (60, 55, 120)
heading +z, workspace 100 x 100 x 150 mm; sphere radii uniform 2-10 mm, centres uniform in the
workspace, spheres containing the start or the goal (with the needle's clearance) rejected; at
least 4 spheres, then spheres are added while the trivial single-arc plan stays free (the last
sphere, which blocks it, is kept). Needle 1 mm OD, clearance 1 mm, kappa_max 0.02 /mm;
Shear-Double friction; eps 1e-4. For each environment the force planner and the length
planner run with the same seed (so their first solutions coincide).

Reported: environments solved, force ratio (length planner's force / force planner's force)
and length ratio (force planner's length / length planner's length) at checkpoints, time to
first solution, iterations per second. Results stream to a JSON-lines file so long runs lose
nothing; ``--summarize FILE`` re-prints a summary.

Examples:
    .venv/bin/python bench/random_spheres.py --envs 20 --budget 2 --workers 2
    nohup .venv/bin/python bench/random_spheres.py --envs 400 --budget 10 --workers 2 \
        --out artifacts/bench_full.jsonl > artifacts/bench_full.log 2>&1 &
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import shlex
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from schemas.forcemodel import FrictionParameters
from schemas.planning import (
    InsertionSite,
    Needle,
    PlannerOptions,
    PlanningProblem,
    SphereObstacle,
    Target,
    Workspace,
)
from services.forcemodel.presets import get_preset
from services.planning.arcs import arc_point_distance_py, arc_to_point_py

START = (50.0, 50.0, 0.0)
GOAL = (60.0, 55.0, 120.0)
HEADING = (0.0, 0.0, 1.0)
WORKSPACE = ((0.0, 0.0, 0.0), (100.0, 100.0, 150.0))
NEEDLE = Needle(kappa_max_per_mm=0.02, outer_diameter_mm=1.0, clearance_mm=1.0, max_length_mm=300.0)


def spheres_blocking_arc(
    rng: np.random.Generator,
    arc_start: np.ndarray,
    arc_tangent: np.ndarray,
    arc_end: np.ndarray,
    keep_clear: tuple[np.ndarray, ...],
) -> list[tuple[tuple[float, float, float], float]]:
    """Spheres in the paper's style: radii uniform 2-10 mm, centres uniform in the workspace,
    none holding a point of ``keep_clear`` (with the needle's clearance); at least 4, then
    added until the last one blocks the single arc from (arc_start, arc_tangent) to arc_end."""
    req = NEEDLE.required_centreline_distance_mm
    arc = arc_to_point_py(arc_start, arc_tangent, arc_end)
    lo = np.array(WORKSPACE[0])
    hi = np.array(WORKSPACE[1])
    spheres: list[tuple[tuple[float, float, float], float]] = []
    while True:
        c = rng.uniform(lo, hi)
        r = float(rng.uniform(2.0, 10.0))
        if any(np.linalg.norm(c - p) < r + req for p in keep_clear):
            continue
        spheres.append(((float(c[0]), float(c[1]), float(c[2])), r))
        d = arc_point_distance_py(
            arc_start, arc_tangent, arc.bend_direction, arc.curvature_per_mm, arc.length_mm, c
        )
        if len(spheres) >= 4 and d < r + req:
            return spheres


def make_environment(index: int) -> list[tuple[tuple[float, float, float], float]]:
    """Spheres of environment ``index`` (deterministic): the trivial plan, one arc back from
    the goal pose to the start, is blocked."""
    start = np.array(START)
    goal = np.array(GOAL)
    return spheres_blocking_arc(
        np.random.default_rng([20220101, index]), goal, -np.array(HEADING), start, (start, goal)
    )


def make_problem(
    index: int, objective: str, budget_s: float, options: PlannerOptions
) -> PlanningProblem:
    return PlanningProblem(
        workspace=Workspace(min_mm=WORKSPACE[0], max_mm=WORKSPACE[1]),
        spheres=[SphereObstacle(center_mm=c, radius_mm=r) for c, r in make_environment(index)],
        target=Target(position_mm=GOAL, approach_direction=HEADING),
        insertion=InsertionSite(position_mm=START),
        needle=NEEDLE,
        objective=objective,  # type: ignore[arg-type]
        friction=FrictionParameters.from_model(get_preset("shear-double")),
        time_limit_s=budget_s,
        epsilon=1e-4,
        seed=index,
        # the detour cap belongs to the force planner; the length planner is the reference
        options=options
        if objective == "force"
        else options.model_copy(update={"max_detour": None}),
    )


def _init_worker() -> None:
    from services.planning import warmup

    warmup()


def _run_one(task: tuple[int, str, float, dict[str, Any]]) -> dict[str, Any]:
    from services.planning.anytime import run_anytime

    index, objective, budget, opts = task
    problem = make_problem(index, objective, budget, PlannerOptions(**opts))
    t = time.monotonic()
    out = run_anytime(problem)
    wall = time.monotonic() - t
    return {
        "env": index,
        "objective": objective,
        "spheres": len(problem.spheres),
        "status": out.status,
        "wall_s": wall,
        "iterations": out.progress.iterations,
        "restarts": out.progress.restarts,
        "message": out.message,
        "timeline": [
            [s.found_at_s, s.cost.max_normal_force_mN_per_mm, s.cost.length_mm]
            for s in out.solutions
        ],
        "options": opts,
    }


def _best_at(timeline: list[list[float]], t: float) -> tuple[float, float] | None:
    best = None
    for found, force, length in timeline:
        if found <= t:
            best = (force, length)
    return best


def _fmt(values: list[float]) -> str:
    if not values:
        return "n/a"
    sd = statistics.stdev(values) if len(values) > 1 else 0.0
    return (
        f"mean {statistics.fmean(values):.4f} +- {sd:.4f}, median {statistics.median(values):.4f} "
        f"(n={len(values)})"
    )


def summarize(rows: list[dict[str, Any]], checkpoints: list[float]) -> str:
    by_env: dict[int, dict[str, dict[str, Any]]] = {}
    for r in rows:
        by_env.setdefault(r["env"], {})[r["objective"]] = r
    envs = sorted(by_env)
    complete = [e for e in envs if {"force", "length"} <= set(by_env[e])]
    lines = [f"environments: {len(envs)} ({len(complete)} with both planners)"]
    solved_f = sum(1 for e in envs if "force" in by_env[e] and by_env[e]["force"]["timeline"])
    solved_l = sum(1 for e in envs if "length" in by_env[e] and by_env[e]["length"]["timeline"])
    lines.append(
        f"solved: force planner {solved_f}/{len(envs)}, length planner {solved_l}/{len(envs)}"
    )
    for label, objectives in (("", ("force", "length")), (" (force planner)", ("force",))):
        firsts = [
            r["timeline"][0][0]
            for e in envs
            for obj, r in by_env[e].items()
            if obj in objectives and r["timeline"]
        ]
        if firsts:
            lines.append(
                f"time to first solution{label}: median {1000 * statistics.median(firsts):.2f} "
                f"ms, p90 {1000 * float(np.percentile(firsts, 90)):.2f} ms, "
                f"max {1000 * max(firsts):.1f} ms"
            )
    same_first = sum(
        1
        for e in complete
        if by_env[e]["force"]["timeline"]
        and by_env[e]["length"]["timeline"]
        and by_env[e]["force"]["timeline"][0][1:] == by_env[e]["length"]["timeline"][0][1:]
    )
    lines.append(
        f"identical first solution (force vs length planner): {same_first}/{len(complete)}"
    )
    for obj in ("force", "length"):
        its = [by_env[e][obj]["iterations"] for e in envs if obj in by_env[e]]
        wall = [by_env[e][obj]["wall_s"] for e in envs if obj in by_env[e]]
        if its:
            per_run = statistics.median([i / w for i, w in zip(its, wall, strict=True)])
            restarts = statistics.median(
                [by_env[e][obj]["restarts"] for e in envs if obj in by_env[e]]
            )
            lines.append(
                f"iterations/s ({obj} planner): {sum(its) / sum(wall):,.0f} "
                f"(median per run {per_run:,.0f}); restarts median {restarts}"
            )
    for t in checkpoints:
        fr: list[float] = []
        lr: list[float] = []
        worse = 0
        for e in complete:
            bf = _best_at(by_env[e]["force"]["timeline"], t)
            bl = _best_at(by_env[e]["length"]["timeline"], t)
            if bf is None or bl is None:
                continue
            if bf[0] > 0.0:
                fr.append(bl[0] / bf[0])
            lr.append(bf[1] / bl[1])
            if bl[0] > bf[0]:
                worse += 1
        lines.append(f"t = {t:g} s: force ratio {_fmt(fr)}")
        lines.append(f"t = {t:g} s: length ratio {_fmt(lr)}")
        if lr:
            lines.append(f"t = {t:g} s: length-planner force higher in {worse}/{len(lr)}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--envs", type=int, default=20)
    ap.add_argument("--first-env", type=int, default=0)
    ap.add_argument("--budget", type=float, default=2.0, help="seconds per plan")
    ap.add_argument("--workers", type=int, default=1, help="parallel processes (one per core)")
    ap.add_argument("--checkpoints", default="1,3,10")
    ap.add_argument("--algorithm", default="rg-rrt", choices=["rg-rrt", "ompl-rrt"])
    ap.add_argument("--no-reuse", action="store_true", help="restart the tree cold each round")
    ap.add_argument("--max-step", type=float, default=None, help="PlannerOptions.max_step_mm")
    ap.add_argument("--goal-bias", type=float, default=None)
    ap.add_argument("--objectives", default="force,length")
    ap.add_argument(
        "--max-detour",
        type=float,
        default=None,
        help="force planner: PlannerOptions.max_detour (e.g. 0.001 = at most 0.1%% longer than "
        "the shortest plan of a length search run first)",
    )
    ap.add_argument(
        "--polish-moves", type=int, default=None, help="PlannerOptions.polish_moves (0 = off)"
    )
    ap.add_argument(
        "--paper-alg",
        action="store_true",
        help="plain RG-RRT as in the paper: no choose-parent, no incumbent-guided or informed "
        "sampling (tree reuse per --no-reuse)",
    )
    ap.add_argument(
        "--length-from",
        default=None,
        help="with --summarize: take the length-planner rows from this other results file",
    )
    ap.add_argument("--out", default=None, help="JSON-lines results file (appended)")
    ap.add_argument("--summarize", default=None, help="only summarise an existing results file")
    args = ap.parse_args(argv)
    checkpoints = [float(x) for x in args.checkpoints.split(",") if x]
    print("command:", " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv]), flush=True)
    if args.summarize:
        saved = [json.loads(line) for line in Path(args.summarize).read_text().splitlines() if line]
        if args.length_from:
            other = Path(args.length_from).read_text().splitlines()
            lengths = [json.loads(line) for line in other if line]
            envs = {r["env"] for r in lengths}
            saved = [r for r in saved if r["objective"] == "force" and r["env"] in envs]
            saved += [r for r in lengths if r["objective"] == "length"]
        print(summarize(saved, checkpoints))
        return
    opts: dict[str, Any] = {"algorithm": args.algorithm, "reuse_tree": not args.no_reuse}
    if args.max_step is not None:
        opts["max_step_mm"] = args.max_step
    if args.goal_bias is not None:
        opts["goal_bias"] = args.goal_bias
    if args.max_detour is not None:
        opts["max_detour"] = args.max_detour
    if args.polish_moves is not None:
        opts["polish_moves"] = args.polish_moves
    if args.paper_alg:
        opts.update(parent_radius_mm=0.0, guide_bias=0.0, informed_sampling=False)
    objectives = [o for o in args.objectives.split(",") if o]
    tasks = [
        (i, obj, args.budget, opts)
        for i in range(args.first_env, args.first_env + args.envs)
        for obj in objectives
    ]
    out_f = None
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        out_f = open(args.out, "a")  # noqa: SIM115
    rows: list[dict[str, Any]] = []
    t0 = time.monotonic()
    print(
        f"{len(tasks)} plans of {args.budget:g} s on {args.workers} process(es), "
        f"options {opts}, cpu count {os.cpu_count()}",
        flush=True,
    )
    ctx = mp.get_context("spawn")
    with ctx.Pool(args.workers, initializer=_init_worker) as pool:
        for r in pool.imap_unordered(_run_one, tasks):
            rows.append(r)
            if out_f is not None:
                out_f.write(json.dumps(r) + "\n")
                out_f.flush()
            best = r["timeline"][-1] if r["timeline"] else None
            print(
                f"[{len(rows)}/{len(tasks)} {time.monotonic() - t0:.0f}s] env {r['env']} "
                f"{r['objective']}: {len(r['timeline'])} solutions, best "
                f"{'none' if best is None else f'force {best[1]:.3f} length {best[2]:.3f}'}",
                flush=True,
            )
    if out_f is not None:
        out_f.close()
    print(summarize(rows, [c for c in checkpoints if c <= args.budget + 1e-9] or checkpoints))


if __name__ == "__main__":
    main()
