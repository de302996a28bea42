"""Fixed insertion pose: time to the first plan and the length it reaches, on random spheres.

Scenes in the paper's style (see ``bench/random_spheres.py``): workspace 100 x 100 x 150 mm,
sphere radii uniform 2-10 mm, centres uniform, spheres holding the start or the goal (with the
needle's clearance) rejected; at least 4 spheres, then spheres are added until the single arc
from the fixed insertion pose to the goal is blocked (so no scene is solved by that arc).
Insertion at (50, 50, 0) along +z; goal (60, 55, 120), position only, 1 mm tolerance. Needle
1 mm OD, 1 mm clearance, kappa_max 0.02 /mm, length objective, one process per scene.

Variants: ``exact`` (max_angle_deg 0: the pose itself), ``cone1`` and ``cone2`` (1 and 2
degree cones, a bronchoscope's few degrees; ``cone1`` also runs on code without the exact
pose), ``goalpose`` (exact insertion pose and the target approached along +z), ``cone30``
(the wide cone, for reference).

Prints, per variant: scenes solved within 1 s and within the budget, the distribution of the
time to the first plan (from the end of preparation, as the job reports it), and the median
length at 0.1, 1 and 10 s; then the command line that made the figures.

Example:
    .venv/bin/python bench/fixed_pose.py --scenes 10 --budget 10 --workers 2
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import shlex
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.random_spheres import NEEDLE, WORKSPACE, spheres_blocking_arc
from schemas.planning import (
    InsertionSite,
    PlanningProblem,
    SphereObstacle,
    Target,
    Workspace,
)

START = (50.0, 50.0, 0.0)
DIRECTION = (0.0, 0.0, 1.0)
GOAL = (60.0, 55.0, 120.0)
VARIANTS = {
    "exact": {"max_angle_deg": 0.0, "approach": None},
    "cone1": {"max_angle_deg": 1.0, "approach": None},
    "cone2": {"max_angle_deg": 2.0, "approach": None},
    "goalpose": {"max_angle_deg": 0.0, "approach": (0.0, 0.0, 1.0)},
    "cone30": {"max_angle_deg": 30.0, "approach": None},
}
CHECKPOINTS_S = (0.1, 1.0, 10.0)


def make_scene(index: int) -> list[tuple[tuple[float, float, float], float]]:
    """Spheres of scene ``index`` (deterministic); the last one blocks the direct arc."""
    start = np.array(START)
    goal = np.array(GOAL)
    return spheres_blocking_arc(
        np.random.default_rng([20261220, index]), start, np.array(DIRECTION), goal, (start, goal)
    )


def make_problem(index: int, variant: str, budget_s: float) -> PlanningProblem:
    v = VARIANTS[variant]
    return PlanningProblem(
        workspace=Workspace(min_mm=WORKSPACE[0], max_mm=WORKSPACE[1]),
        spheres=[SphereObstacle(center_mm=c, radius_mm=r) for c, r in make_scene(index)],
        target=Target(
            position_mm=GOAL, approach_direction=v["approach"], position_tolerance_mm=1.0
        ),
        insertion=InsertionSite(
            position_mm=START, direction=DIRECTION, max_angle_deg=v["max_angle_deg"]
        ),
        needle=NEEDLE,
        objective="length",
        time_limit_s=budget_s,
        seed=index,
    )


def _init_worker() -> None:
    from services.planning import warmup

    warmup()


def _run_one(task: tuple[int, str, float]) -> dict[str, Any]:
    from services.planning.anytime import run_anytime

    index, variant, budget = task
    problem = make_problem(index, variant, budget)
    out = run_anytime(problem)
    first = out.solutions[0] if out.solutions else None
    angle = None
    if first is not None and problem.insertion.direction is not None:
        t0 = np.array(first.segments[0].start_tangent)
        angle = float(np.linalg.norm(t0 - np.array(problem.insertion.direction)))
    return {
        "scene": index,
        "variant": variant,
        "status": out.status,
        "timeline": [[s.found_at_s, s.cost.length_mm] for s in out.solutions],
        "first_tangent_gap": angle,
    }


def _length_at(timeline: list[list[float]], t: float) -> float | None:
    best = None
    for found, length in timeline:
        if found <= t:
            best = length if best is None else min(best, length)
    return best


def _dist(values: list[float]) -> str:
    if not values:
        return "-"
    q = np.percentile(values, [0, 25, 50, 75, 100])
    return "min {:.1f} / q1 {:.1f} / median {:.1f} / q3 {:.1f} / max {:.1f}".format(*q)


def summarize(rows: list[dict[str, Any]], budget_s: float) -> str:
    lines = []
    for variant in VARIANTS:
        rs = [r for r in rows if r["variant"] == variant]
        if not rs:
            continue
        firsts = [1000 * r["timeline"][0][0] for r in rs if r["timeline"]]
        within_1 = sum(1 for r in rs if r["timeline"] and r["timeline"][0][0] <= 1.0)
        gaps = [r["first_tangent_gap"] for r in rs if r["first_tangent_gap"] is not None]
        lines.append(f"[{variant}] {len(rs)} scenes")
        unsolved = sorted(r["scene"] for r in rs if not r["timeline"])
        if unsolved:
            lines.append(f"  unsolved scenes: {unsolved}")
        lines.append(
            f"  solved within 1 s: {within_1}/{len(rs)}; within {budget_s:g} s: "
            f"{sum(1 for r in rs if r['timeline'])}/{len(rs)}"
        )
        lines.append(f"  first plan (ms): {_dist(firsts)}")
        for t in CHECKPOINTS_S:
            if t > budget_s:
                continue
            ls = [x for x in (_length_at(r["timeline"], t) for r in rs) if x is not None]
            med = f"{statistics.median(ls):.3f} mm" if ls else "-"
            lines.append(f"  median length at {t:g} s: {med} ({len(ls)} scenes with a plan)")
        if gaps:
            lines.append(f"  largest |first tangent - direction|: {max(gaps):.2e}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=10)
    ap.add_argument("--first-scene", type=int, default=0)
    ap.add_argument("--budget", type=float, default=10.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--variants", default="exact,cone2,goalpose,cone30")
    args = ap.parse_args(argv)
    variants = [v for v in args.variants.split(",") if v]
    tasks = [
        (i, v, args.budget)
        for v in variants
        for i in range(args.first_scene, args.first_scene + args.scenes)
    ]
    t = time.monotonic()
    with mp.get_context("spawn").Pool(args.workers, initializer=_init_worker) as pool:
        rows = list(pool.imap_unordered(_run_one, tasks))
    print(summarize(rows, args.budget))
    print(f"({len(tasks)} runs in {time.monotonic() - t:.0f} s)")
    print("command: " + shlex.join([sys.executable, *sys.argv]))


if __name__ == "__main__":
    main()
