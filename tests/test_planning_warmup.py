"""After ``warmup()`` a planning job compiles nothing (JIT at worker start, never in a job).

Runs in a fresh process with an empty numba cache, so every kernel really compiles in
``warmup()``; a listener on numba's compile events then records any compilation during two
real jobs on spheres (force and length objectives, a scene whose one-arc plan is blocked, so
the search, polishing, pruning and certification all run) and one on the bundled lung phantom
(mesh parsing, distance grids, containment, certification against meshes)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = r"""
import json, sys
from numba.core import event
from services.planning import warmup
warmup()
compiled = []
class Listener(event.Listener):
    def on_start(self, ev):
        if ev.kind == "numba:compile":
            compiled.append(ev.data["dispatcher"].py_func.__qualname__)
    def on_end(self, ev):
        pass
event.register("numba:compile", Listener())
from schemas.planning import PlannerOptions
from bench.random_spheres import make_problem
from services.planning.anytime import run_anytime
counts = {}
for objective in ("force", "length"):
    out = run_anytime(make_problem(3, objective, 0.8, PlannerOptions()))
    counts[objective] = len(out.solutions)
# a mesh anatomy: parsing, distance grids, containment, certification against meshes
import tempfile
from pathlib import Path
from services.cli.plan import load_scene
problem, anatomy, _ = load_scene(
    Path("examples/lung/percutaneous.json"), time_limit_s=1.0, objective=None,
    parameter_set=None, seed=None,
)
with tempfile.TemporaryDirectory() as grids:
    counts["lung"] = len(run_anytime(problem, anatomy).solutions)
print(json.dumps({"compiled": compiled, "solutions": counts}))
"""


@pytest.mark.slow
@pytest.mark.timeout(900)  # compiles every kernel from an empty cache: minutes on 2 busy cores
def test_no_kernel_compiles_inside_a_job_after_warmup(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k != "CAPSTAN_NUMBA_CACHE_BASE"}
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "empty-cache")
    repo = Path(__file__).resolve().parents[1]
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT],
        cwd=repo,
        env={**env, "PYTHONPATH": str(repo)},
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
    )
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["solutions"]["force"] >= 2 and result["solutions"]["length"] >= 2
    assert result["solutions"]["lung"] >= 1
    assert result["compiled"] == []
