"""Compare ALGs inside Algorithm 1 on the random-sphere scenes (force objective).

Variants: ``rg-rrt`` (native, tree kept across rounds), ``rg-rrt-cold`` (native, tree rebuilt
each round as in the paper), ``ompl-rrt`` (OMPL oc.RRT with the needle propagator). Same
environments and seeds for every variant. Prints per variant: solved, time to first solution,
best force at checkpoints (median, and the median ratio to the first variant on the same
scene), iterations per second.

    .venv/bin/python bench/planner_compare.py --envs 20 --budget 3 --workers 2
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

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from random_spheres import _init_worker, make_problem

from schemas.planning import PlannerOptions

VARIANTS: dict[str, dict[str, Any]] = {
    "rg-rrt": {"algorithm": "rg-rrt", "reuse_tree": True},
    "rg-rrt-cold": {"algorithm": "rg-rrt", "reuse_tree": False},
    "ompl-rrt": {"algorithm": "ompl-rrt"},
    "rg-rrt-plain": {"algorithm": "rg-rrt", "parent_radius_mm": 0.0, "guide_bias": 0.0},
    "rg-rrt-noguide": {"algorithm": "rg-rrt", "guide_bias": 0.0},
    "rg-rrt-guide0.15": {"algorithm": "rg-rrt", "guide_bias": 0.15},
    "rg-rrt-guide0.5": {"algorithm": "rg-rrt", "guide_bias": 0.5},
    "rg-rrt-r100k": {"algorithm": "rg-rrt", "restart_iterations": 100_000},
    "rg-rrt-r1m": {"algorithm": "rg-rrt", "restart_iterations": 1_000_000},
}


def _run(task: tuple[int, str, float]) -> dict[str, Any]:
    from services.planning.anytime import run_anytime

    env, variant, budget = task
    problem = make_problem(env, "force", budget, PlannerOptions(**VARIANTS[variant]))
    t = time.monotonic()
    out = run_anytime(problem)
    return {
        "env": env,
        "variant": variant,
        "wall": time.monotonic() - t,
        "iterations": out.progress.iterations,
        "timeline": [[s.found_at_s, s.cost.max_normal_force_mN_per_mm] for s in out.solutions],
    }


def _med(values: list[float]) -> float:
    return statistics.median(values) if values else float("nan")


def _mean(values: list[float]) -> float:
    return statistics.fmean(values) if values else float("nan")


def _best(tl: list[list[float]], t: float) -> float | None:
    vals = [f for found, f in tl if found <= t]
    return vals[-1] if vals else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--envs", type=int, default=20)
    ap.add_argument("--first-env", type=int, default=0)
    ap.add_argument("--budget", type=float, default=3.0)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--variants", default="rg-rrt,rg-rrt-cold,ompl-rrt")
    ap.add_argument("--checkpoints", default="0.1,1,3")
    args = ap.parse_args()
    print("command:", " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv]), flush=True)
    variants = args.variants.split(",")
    cps = [float(c) for c in args.checkpoints.split(",")]
    tasks = [
        (e, v, args.budget)
        for e in range(args.first_env, args.first_env + args.envs)
        for v in variants
    ]
    with mp.get_context("spawn").Pool(args.workers, initializer=_init_worker) as pool:
        rows = list(pool.imap_unordered(_run, tasks))
    by = {(r["env"], r["variant"]): r for r in rows}
    envs = sorted({r["env"] for r in rows})
    ref = variants[0]
    for v in variants:
        rs = [by[(e, v)] for e in envs]
        solved = [r for r in rs if r["timeline"]]
        firsts = [r["timeline"][0][0] for r in solved]
        rate = sum(r["iterations"] for r in rs) / sum(r["wall"] for r in rs)
        print(
            f"{v}: solved {len(solved)}/{len(rs)}, first solution median "
            f"{1000 * statistics.median(firsts) if firsts else float('nan'):.1f} ms, "
            f"iterations/s {rate:,.0f}"
        )
        for t in cps:
            best = [b for r in rs if (b := _best(r["timeline"], t)) is not None]
            ratios = []
            for e in envs:
                a = _best(by[(e, v)]["timeline"], t)
                b = _best(by[(e, ref)]["timeline"], t)
                if a is not None and b is not None and b > 0:
                    ratios.append(a / b)
            print(
                f"   t={t:g} s: solved {len(best)}, median best force "
                f"{statistics.median(best) if best else float('nan'):.3f} mN/mm, "
                f"median force / {ref} {_med(ratios):.3f} "
                f"(mean {_mean(ratios):.3f}, n={len(ratios)})"
            )


if __name__ == "__main__":
    main()
