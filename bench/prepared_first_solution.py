"""Benchmark: from a worker claiming a plan to its first solution, on a ready anatomy.

The bundled transbronchial lung anatomy is stored and prepared as an upload is (the worker's
``prepare_anatomy`` task against a private Redis), then each repeat runs in a fresh process
with an empty local cache, warmed up as a worker is at start: it loads the anatomy and its
stored preparation exactly as a plan job does (``load_geometry``) and plans the scene until
the first solution. Reported per phase (load, obstacle model, search to the first solution)
and in total, medians over the repeats; the product's target is a first solution within 1 s
of the job starting.

    .venv/bin/python bench/prepared_first_solution.py [--repeats 5] [--grid-nodes 8000000]
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
LUNG = ROOT / "examples" / "lung"


def _setup() -> str:
    from services.anatomy.ingest import Anatomy, load_mesh
    from services.stores.anatomies import AnatomyStore, MeshUpload
    from worker import tasks_planning
    from worker.celery_app import worker_redis

    scene = json.loads((LUNG / "transbronchial.json").read_text())
    uploads = [
        MeshUpload((LUNG / m["path"]).read_bytes(), Path(m["path"]).name, m["role"], m["structure"])
        for m in scene["meshes"]
    ]
    anatomy = Anatomy.from_structures(
        load_mesh(u.data, u.filename, role=u.role, structure=u.structure, max_triangles=10**6)  # type: ignore[arg-type]
        for u in uploads
    )
    store = AnatomyStore(worker_redis(), worker_redis(binary=True))
    rec = store.create("default", uploads, [], anatomy.content_hash).record
    assert rec is not None
    t0 = time.perf_counter()
    assert tasks_planning.prepare_anatomy("default", rec.id) == "ready"
    print(f"# prepared at upload in {time.perf_counter() - t0:.2f} s (worker task)", flush=True)
    return rec.id


def _child(anatomy_id: str) -> dict[str, float]:
    from schemas.planning import PlanningProblem
    from services.planning import warmup, warmup_meshes
    from services.planning.anytime import run_anytime
    from worker import tasks_planning

    warmup()
    warmup_meshes()
    data = json.loads((LUNG / "transbronchial.json").read_text())
    data.pop("meshes")
    problem = PlanningProblem.model_validate({**data, "time_limit_s": 2.0})
    first: list[float] = []
    t0 = time.perf_counter()
    anatomy, prepared, certifier, source = tasks_planning.load_geometry("default", anatomy_id)
    t_load = time.perf_counter()
    assert source == "stored", source

    def on_solution(_sol: object) -> None:
        if not first:
            first.append(time.perf_counter())

    out = run_anytime(
        problem, anatomy, prepared=prepared, certifier=certifier, on_solution=on_solution
    )
    assert first, out.message
    found = out.solutions[0].found_at_s
    return {
        "load_s": t_load - t0,
        "model_s": (first[0] - t_load) - found,
        "search_to_first_s": found,
        "total_s": first[0] - t0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--grid-nodes", type=int, default=8_000_000)
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--setup", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.setup:
        print(_setup())
        return
    if args.child:
        print(json.dumps(_child(args.child)))
        return
    print("# command:", shlex.join([sys.executable, *sys.argv]), flush=True)
    from services.stores.embedded import EmbeddedRedis

    with tempfile.TemporaryDirectory(prefix="capstan-bench-first-") as tmp:
        server = EmbeddedRedis(Path(tmp) / "redis")
        redis_url = server.start()
        env = {
            **os.environ,
            "REDIS_URL": redis_url,
            "CAPSTAN_ANATOMY_GRID_NODES": str(args.grid_nodes),
            "PYTHONPATH": str(ROOT),
        }
        setup_env = {**env, "CAPSTAN_DATA_DIR": os.path.join(tmp, "setup")}
        out = subprocess.run(
            [sys.executable, __file__, "--setup"],
            env=setup_env, capture_output=True, text=True, check=True,
        )  # fmt: skip
        lines = out.stdout.strip().splitlines()
        print("\n".join(lines[:-1]))
        anatomy_id = lines[-1]
        rows = []
        for i in range(args.repeats):
            child_env = {**env, "CAPSTAN_DATA_DIR": os.path.join(tmp, f"worker-{i}")}
            res = subprocess.run(
                [sys.executable, __file__, "--child", anatomy_id],
                env=child_env, capture_output=True, text=True, check=False,
            )  # fmt: skip
            if res.returncode != 0:
                print(res.stderr[-3000:], file=sys.stderr)
                raise SystemExit(res.returncode)
            row = json.loads(res.stdout.strip().splitlines()[-1])
            rows.append(row)
            print(json.dumps(row), flush=True)
        server.stop()
    med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    print(
        f"median over {len(rows)} fresh workers (empty local cache, grid nodes {args.grid_nodes}):"
        f" load {med['load_s']:.3f} s + obstacle model {med['model_s']:.3f} s + search to the"
        f" first solution {med['search_to_first_s']:.3f} s = {med['total_s']:.3f} s"
        f" (target <= 1 s: {'met' if med['total_s'] <= 1.0 else 'MISSED'})"
    )


if __name__ == "__main__":
    main()
