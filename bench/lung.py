"""Lung-biopsy benchmark in the manner of the paper's section 4.3 (docs/science.md, experiments).

Protocol: for each procedural phantom (``services.anatomy.phantom``, seeds ``--phantoms``)
the scene of the chosen entry mode (percutaneous through the chest wall, as in the paper, or
transbronchial) is planned ``--runs`` times by the force planner and by the length planner,
``--time-limit`` seconds each (paper: 100 runs of 100 s), eps 1e-4, Shear-Double friction;
run i gives both planners the same seed, so their first solutions coincide.

Reported per phantom and pooled: success rate (a certified plan within the time limit), time
to the first solution, the force ratio (length planner's peak force / force planner's) and
the length ratio (force planner's length / length planner's) with median and quartiles, at
the end of the budget and at a few earlier checkpoints. The paper's lung case: force ratio
1.01 (quartiles 0.893-1.16), length ratio 1.0001 (0.997-1.003).

Rows stream to a JSON-lines file (``--out``) so a long run loses nothing; ``--summarize FILE``
re-prints the summary of such a file.

Tight cases: bench/narrow_slack.py plans examples/lung/narrow_slack.json, 20 transbronchial
scenes proven feasible with 0.05-0.5 mm of vessel slack near the entry.

Examples:
    .venv/bin/python bench/lung.py --runs 5 --time-limit 5
    .venv/bin/python bench/lung.py --runs 5 --time-limit 5 --scene examples/lung/transbronchial.json
    nohup .venv/bin/python bench/lung.py --out artifacts/lung.jsonl > artifacts/lung.log 2>&1 &
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import shlex
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

PAPER = {
    "force_ratio": (1.01, 0.893, 1.16),
    "length_ratio": (1.0001, 0.997, 1.003),
}

_WORKER: dict[str, Any] = {}


def phantom_scene(seed: int, detail: float, mode: str, work: Path) -> Path:
    """Generate (or reuse) the phantom of ``seed`` and return its scene file."""
    from services.anatomy.phantom import export_phantom, generate_lung_phantom

    out = work / f"phantom_s{seed}_d{detail:g}"
    scene = out / f"{mode}.json"
    manifest = out / "phantom.json"
    if scene.exists() and manifest.exists():
        meta = json.loads(manifest.read_text())
        if meta.get("seed") == seed and meta.get("detail") == detail:
            return scene
    t0 = time.monotonic()
    ph = generate_lung_phantom(seed, detail=detail)
    written = export_phantom(ph, out)
    print(
        f"# phantom seed {seed}: {ph.triangle_count} triangles, generated in "
        f"{time.monotonic() - t0:.1f} s -> {out}",
        flush=True,
    )
    if mode not in written.scene_files:
        raise SystemExit(f"phantom seed {seed} has no {mode} insertion")
    return scene


def _init_worker(scene_path: str, grid_cache: str) -> None:
    from services.cli.plan import load_scene
    from services.planning import warmup

    warmup()
    problem, anatomy, _ = load_scene(
        Path(scene_path), time_limit_s=None, objective=None, parameter_set=None, seed=None
    )
    import inspect

    from services.planning.anytime import run_anytime

    if "prepared" in inspect.signature(run_anytime).parameters:
        from services.stores.prepared import LocalPreparedCache

        prepared = LocalPreparedCache(grid_cache, 8 * 1024**3).get_or_prepare(anatomy)
        geometry = {"prepared": prepared}
    else:  # versions before the upload-time preparation: a grid cache directory
        geometry = {"grid_cache_dir": grid_cache}
    _WORKER.update(problem=problem, anatomy=anatomy, geometry=geometry, scene=scene_path)


def _run_one(task: tuple[int, int, str, float]) -> dict[str, Any]:
    phantom_seed, run, objective, time_limit = task
    from services.planning.anytime import run_anytime
    from services.planning.problem import InvalidProblemError

    problem = _WORKER["problem"].model_copy(
        update={"objective": objective, "seed": 1000 + run, "time_limit_s": time_limit}
    )
    t0 = time.monotonic()
    row: dict[str, Any] = {"phantom": phantom_seed, "run": run, "objective": objective}
    try:
        out = run_anytime(problem, _WORKER["anatomy"], **_WORKER["geometry"])
    except InvalidProblemError as exc:
        row.update(status="invalid", message=exc.message, solutions=[], wall_s=0.0)
        return row
    row.update(
        status=out.status,
        wall_s=time.monotonic() - t0,
        iterations=out.progress.iterations,
        search_s=out.progress.elapsed_s,
        restarts=out.progress.restarts,
        # timeline of improvements: (found_at_s, peak force mN/mm, length mm)
        solutions=[
            [s.found_at_s, s.cost.max_normal_force_mN_per_mm, s.cost.length_mm]
            for s in out.solutions
        ],
    )
    return row


def _best_at(sols: list[list[float]], t: float) -> tuple[float, float] | None:
    """(force, length) of the last solution found by time t."""
    best = None
    for found, force, length in sols:
        if found <= t:
            best = (force, length)
    return best


def _q(values: list[float], digits: int = 4) -> str:
    if not values:
        return "n/a"
    a = np.asarray(values)
    q1, med, q3 = np.percentile(a, [25, 50, 75])
    g = f".{digits}g"
    return f"median {med:{g}} (quartiles {q1:{g}}-{q3:{g}}, n={len(a)}, mean {a.mean():{g}})"


def summarize(rows: list[dict[str, Any]], time_limit: float) -> str:
    lines: list[str] = []
    by_key: dict[tuple[int, int], dict[str, dict[str, Any]]] = {}
    for r in rows:
        by_key.setdefault((r["phantom"], r["run"]), {})[r["objective"]] = r
    phantoms = sorted({k[0] for k in by_key})
    for label, keep in [*((f"phantom {p}", {p}) for p in phantoms), ("pooled", set(phantoms))]:
        if label == "pooled" and len(phantoms) < 2:
            continue
        pairs = [v for k, v in sorted(by_key.items()) if k[0] in keep]
        lines.append(f"== {label}: {len(pairs)} runs")
        for obj in ("force", "length"):
            got = [p[obj] for p in pairs if obj in p]
            ok = [r for r in got if r["solutions"]]
            first = [r["solutions"][0][0] for r in ok]
            lines.append(
                f"  {obj} planner: success {len(ok)}/{len(got)}; first solution {_q(first)} s"
            )
            rates = [r["iterations"] / r["search_s"] for r in got if r.get("search_s")]
            if rates:
                lines.append(f"    iterations/s per run: {_q(rates)}")
            finals = [r["solutions"][-1] for r in ok]
            if finals:
                if obj == "force" or all(f[1] is not None for f in finals):
                    lines.append(f"    final peak force mN/mm: {_q([f[1] for f in finals])}")
                lines.append(f"    final length mm: {_q([f[2] for f in finals])}")
        both = [p for p in pairs if all(p.get(o, {}).get("solutions") for o in ("force", "length"))]
        lines.append(f"  both planners solved: {len(both)}/{len(pairs)}")
        checkpoints = sorted({time_limit, time_limit / 2, time_limit / 10})
        for t in checkpoints:
            fr, lr = [], []
            for p in both:
                f_best = _best_at(p["force"]["solutions"], t)
                l_best = _best_at(p["length"]["solutions"], t)
                if f_best is None or l_best is None:
                    continue
                if f_best[0] and l_best[0] is not None and f_best[0] > 0:
                    fr.append(l_best[0] / f_best[0])
                lr.append(f_best[1] / l_best[1])
            lines.append(f"  t = {t:g} s: force ratio (length/force planner) {_q(fr)}")
            lines.append(f"  t = {t:g} s: length ratio (force/length planner) {_q(lr, 6)}")
    fr_p, lr_p = PAPER["force_ratio"], PAPER["length_ratio"]
    lines.append(
        f"paper (100 runs x 100 s, CT lung): force ratio {fr_p[0]} (quartiles {fr_p[1]}-{fr_p[2]}),"
        f" length ratio {lr_p[0]} (quartiles {lr_p[1]}-{lr_p[2]})"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--runs", type=int, default=100, help="runs per planner and phantom (100)")
    ap.add_argument("--time-limit", type=float, default=100.0, help="seconds per plan (100)")
    ap.add_argument("--phantoms", default="5", help="comma-separated phantom seeds (5)")
    ap.add_argument(
        "--detail",
        type=float,
        default=0.8,
        help="phantom tessellation (0.8: seed 5 is then the bundled examples/lung)",
    )
    ap.add_argument(
        "--scene",
        type=Path,
        default=None,
        help="plan this scene file instead of generating phantoms (e.g. examples/lung/...)",
    )
    ap.add_argument("--mode", choices=("percutaneous", "transbronchial"), default="percutaneous")
    ap.add_argument("--workers", type=int, default=1, help="parallel plans (2 cores: 1-2)")
    ap.add_argument("--work-dir", type=Path, default=None, help="phantoms and grid cache")
    ap.add_argument("--out", type=Path, default=None, help="JSON-lines results")
    ap.add_argument("--summarize", type=Path, default=None, help="re-print a results file")
    args = ap.parse_args(argv)
    print("# command: " + shlex.join([sys.executable, *sys.argv]), flush=True)
    if args.summarize is not None:
        rows = [json.loads(x) for x in args.summarize.read_text().splitlines() if x.strip()]
        print(summarize(rows, max(r.get("time_limit_s", 0.0) for r in rows)))
        return
    if args.runs < 1 or not args.time_limit > 0:
        raise SystemExit("--runs must be >= 1 and --time-limit > 0")
    work = args.work_dir or Path(tempfile.mkdtemp(prefix="capstan-lung-bench-"))
    grid_cache = work / "grids"
    grid_cache.mkdir(parents=True, exist_ok=True)
    seeds = [int(s) for s in args.phantoms.split(",") if s.strip()]
    out_fh = open(args.out, "a") if args.out else None  # noqa: SIM115 - streamed
    rows: list[dict[str, Any]] = []
    t_start = time.monotonic()
    if args.scene is not None:
        seeds = [-1]  # one given scene, reported as phantom -1
    for seed in seeds:
        if args.scene is not None:
            scene = args.scene.resolve()
        else:
            scene = phantom_scene(seed, args.detail, args.mode, work)
        tasks = [
            (seed, run, obj, args.time_limit)
            for run in range(args.runs)
            for obj in ("force", "length")
        ]
        init = (str(scene), str(grid_cache))
        if args.workers <= 1:
            _init_worker(*init)
            results = map(_run_one, tasks)
            pool = None
        else:
            # build the distance grid once before the workers start reading the cache
            _init_worker(*init)
            _run_one((seed, -1, "length", 0.01))
            pool = mp.get_context("spawn").Pool(args.workers, _init_worker, init)
            results = pool.imap(_run_one, tasks)
        for row in results:
            row["time_limit_s"] = args.time_limit
            row["mode"] = args.mode
            rows.append(row)
            if out_fh:
                out_fh.write(json.dumps(row) + "\n")
                out_fh.flush()
            sols = row["solutions"]
            best = sols[-1] if sols else None
            print(
                f"phantom {seed} run {row['run']:3d} {row['objective']:<6} {row['status']:<11} "
                + (
                    f"first {sols[0][0]:.3f} s, final force {best[1]:.4g} mN/mm, "
                    f"length {best[2]:.2f} mm, {len(sols)} solutions"
                    if best
                    else row.get("message", "no solution")
                ),
                flush=True,
            )
        if pool is not None:
            pool.close()
            pool.join()
    if out_fh:
        out_fh.close()
    print(f"# wall time {time.monotonic() - t_start:.0f} s; work dir {work}")
    print(summarize(rows, args.time_limit))


if __name__ == "__main__":
    main()
