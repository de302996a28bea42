"""Benchmark: the search's collision verdicts against exact clearance near the phantom's surfaces.

Random short arcs (0.3-6 mm, curvature 0-0.02 /mm) start 0.02-1.2 mm beyond the required
distance from a random point of the bundled phantom's airway and vessel surfaces, from valid
poses only (outside every closed surface, clear by the requirement), as the search extends
its tree. Each is judged by the planner's own arc check, exactly as a plan on the whole
segmentation (workspace = the anatomy's box, needle 1 mm, clearance 1 mm) uses it, and by an
independent exact reference (brute-force segment-to-triangle distances over a 0.2 mm polyline
of the arc). Reported: false rejections (exact clearance more than 0.01 mm above the
requirement, yet rejected), false acceptances (below it, yet accepted; must be 0), and the
check's speed.

The same file runs on older versions of the planner (the arc check's signature is detected),
so before and after can be measured side by side from two checkouts:

    .venv/bin/python bench/collision_agreement.py --edges 10000
    cd OLD_CHECKOUT && PYTHONPATH=. .venv/bin/python NEW/bench/collision_agreement.py
"""

from __future__ import annotations

import argparse
import inspect
import json
import math
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
LUNG = ROOT / "examples" / "lung"
OBSTACLES = ("airways", "arteries", "veins")
BAND_MM = 0.01
SPACING_MM = 0.2


def _revision() -> str:
    import services

    code = Path(services.__file__).resolve().parents[1]
    try:
        rev = subprocess.run(
            ["git", "-C", str(code), "rev-parse", "--short", "HEAD"],
            capture_output=True, text=True, check=False,
        ).stdout.strip()  # fmt: skip
    except OSError:
        rev = "?"
    return f"code {code} at {rev or '?'}"


def _anatomy() -> Any:
    from services.anatomy.ingest import Anatomy, load_mesh

    return Anatomy.from_structures(
        load_mesh(
            (LUNG / "meshes" / f"{n}.stl").read_bytes(),
            f"{n}.stl",
            role="obstacle",
            structure=n,
            max_triangles=1_000_000,
        )
        for n in OBSTACLES
    )


def _checker(anatomy: Any) -> tuple[Any, str]:
    """(arc check taking the usual 15 pose arguments, description) for this code version."""
    from schemas.planning import InsertionSite, PlanningProblem, Target, Workspace
    from services.planning import rgrrt
    from services.planning.problem import prepare

    lo = np.min([s.bounds_mm[0] for s in anatomy.structures], axis=0) - 20.0
    hi = np.max([s.bounds_mm[1] for s in anatomy.structures], axis=0) + 20.0
    problem = PlanningProblem(  # target and entry in the empty margin: only the arrays matter
        workspace=Workspace(min_mm=tuple(lo), max_mm=tuple(hi)),
        target=Target(position_mm=tuple(lo + 5.0)),
        insertion=InsertionSite(position_mm=tuple(lo + 10.0)),
        objective="length",
    )
    from services.planning import meshes

    params = inspect.signature(meshes.MeshFields.build).parameters
    if "prepared" in params:  # exact near the surfaces
        fields = meshes.MeshFields.build(anatomy, problem)
        prep = prepare(problem, fields)
        spacing = fields.prepared.grid.spacing_mm
        tail: tuple[Any, ...] = (np.zeros((0, 4)), prep.mesh, prep.prm)
    else:  # the conservative grid alone, over the plan's workspace
        import tempfile

        fields = meshes.MeshFields.build(anatomy, problem, cache_dir=tempfile.mkdtemp())
        prep = prepare(problem, fields)
        spacing = fields.grid.spacing_mm
        tail = (np.zeros((0, 4)), prep.gmeta, prep.gorigin, prep.gvals, prep.prm)

    def check(*pose: float) -> bool:
        return bool(rgrrt.arc_free(*pose, *tail))

    req = problem.needle.required_centreline_distance_mm
    return check, f"grid spacing {spacing:.3f} mm, required {req} mm from the centreline"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--edges", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=11)
    args = ap.parse_args()
    print("# command:", shlex.join([sys.executable, *sys.argv]))
    print("#", _revision())
    from services.anatomy.kernels import segments_mesh_distances, winding_number
    from services.planning import warmup

    warmup()
    anatomy = _anatomy()
    check, what = _checker(anatomy)
    print("#", what)
    req = 1.5 + 1e-3  # radius + clearance + the planner's margin
    parts = anatomy.parts()
    tris = np.concatenate([p.triangles for p in parts])
    closed = [p.triangles for p in parts if p.closed]
    centres = tris.mean(axis=1)
    radius = np.sqrt(((tris - centres[:, None, :]) ** 2).sum(axis=2)).max(axis=1)
    normals = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    rng = np.random.default_rng(args.seed)
    rows = {"accepted": 0, "rejected": 0, "in_band": 0, "false_reject": 0, "false_accept": 0}
    check_s = 0.0
    n = 0
    while n < args.edges:
        t = int(rng.integers(len(tris)))
        p = rng.dirichlet((1.0, 1.0, 1.0)) @ tris[t] + normals[t] * rng.uniform(
            req + 0.02, req + 1.2
        )
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        nb = np.cross(u, rng.normal(size=3))
        nb /= np.linalg.norm(nb)
        k = rng.uniform(0.0, 0.02)
        length = rng.uniform(0.3, 6.0)
        m = max(2, math.ceil(length / SPACING_MM) + 1)
        s = np.linspace(0.0, length, m)
        a, b = (s, 0 * s) if k < 1e-12 else (np.sin(k * s) / k, (1 - np.cos(k * s)) / k)
        pts = p + a[:, None] * u + b[:, None] * nb
        mid = 0.5 * (p + pts[-1])
        near = np.linalg.norm(centres - mid, axis=1) <= (
            0.5 * length + k * length**2 / 8 + req + 1.5 + radius
        )
        if segments_mesh_distances(tris[near], np.array([p, p]))[0] < req + 0.02:
            continue
        if any(winding_number(c, p) > 0.5 for c in closed):
            continue
        exact = float(segments_mesh_distances(tris[near], pts).min())
        e = pts[-1]
        t0 = time.perf_counter()
        ok = check(p[0], p[1], p[2], u[0], u[1], u[2], nb[0], nb[1], nb[2], k, length,
                   e[0], e[1], e[2], math.inf)  # fmt: skip
        check_s += time.perf_counter() - t0
        n += 1
        rows["accepted" if ok else "rejected"] += 1
        if ok and exact - k * SPACING_MM**2 / 8 < req - 1e-9:
            rows["false_accept"] += 1
        if abs(exact - req) <= BAND_MM:
            rows["in_band"] += 1
        elif not ok and exact > req:
            rows["false_reject"] += 1
    decided = n - rows["in_band"]
    out = {
        **rows,
        "edges": n,
        "false_reject_share_of_feasible": rows["false_reject"]
        / max(1, decided - (rows["rejected"] - rows["false_reject"])),
        "check_us_mean": check_s / n * 1e6,
    }
    print(json.dumps(out))
    print(
        f"{n} edges: {rows['false_accept']} accepted below the requirement, "
        f"{rows['false_reject']} feasible ones (> 0.01 mm above it) rejected "
        f"({100 * out['false_reject_share_of_feasible']:.1f}% of the feasible), "
        f"{out['check_us_mean']:.1f} us per check"
    )


if __name__ == "__main__":
    main()
