"""Benchmark: prepare a thorax-sized anatomy (300 mm cube, ~300k triangles).

Generates a procedural thorax (two pleural cavities as the boundary; branching vessel
and airway trees, heart and spine as obstacles), writes it as binary STL files, then in a
fresh child process ingests the files and prepares them as an upload is prepared (the
distance grid over the anatomy's extent and the exact triangle hierarchy; ``--grid-nodes 0``:
one grid at ``--spacing-mm`` instead), reporting wall time, cost per triangle and per grid
node, and the child's peak RSS (target: <= 5 s and <= 1.5 GB on one core).
Finally measures the grid against exact distances (python-fcl point distances, sign from
generalised winding numbers) on random points, and the lookup speed from compiled code.

    .venv/bin/python bench/anatomy_prep.py [--grid-nodes 8000000] [--triangles 300000]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

HALF_MM = 150.0  # the workspace is the cube [-150, 150]^3 mm


# --------------------------------------------------------------------------------------
# procedural thorax


def tube(
    p0: np.ndarray, p1: np.ndarray, radius: float, sections: int, ring_mm: float
) -> trimesh.Trimesh:
    """Closed tube from p0 to p1 with rings every ~ring_mm and fan caps."""
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    z = axis / length
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    rings = max(2, math.ceil(length / ring_mm) + 1)
    ang = np.linspace(0.0, 2.0 * math.pi, sections, endpoint=False)
    circle = np.cos(ang)[:, None] * x + np.sin(ang)[:, None] * y
    ts = np.linspace(0.0, 1.0, rings)
    verts = (p0 + ts[:, None, None] * axis + radius * circle[None]).reshape(-1, 3)
    faces = []
    for r in range(rings - 1):
        a = r * sections + np.arange(sections)
        b = r * sections + (np.arange(sections) + 1) % sections
        faces.append(np.column_stack([a, b, b + sections]))
        faces.append(np.column_stack([a, b + sections, a + sections]))
    c0 = len(verts)
    c1 = c0 + 1
    verts = np.vstack([verts, p0, p1])
    first = np.arange(sections)
    last = (rings - 1) * sections + np.arange(sections)
    faces.append(np.column_stack([np.full(sections, c0), (first + 1) % sections, first]))
    faces.append(
        np.column_stack(
            [
                np.full(sections, c1),
                last,
                (rings - 1) * sections + (np.arange(sections) + 1) % sections,
            ]
        )
    )
    mesh = trimesh.Trimesh(verts, np.vstack(faces), process=False)
    return mesh


def ellipsoid(
    centre: tuple[float, float, float], radii: tuple[float, float, float], subdiv: int
) -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=subdiv, radius=1.0)
    m.vertices = m.vertices * np.asarray(radii) + np.asarray(centre)
    return m


def tree(
    rng: np.random.Generator,
    root: np.ndarray,
    direction: np.ndarray,
    radius: float,
    length: float,
    depth: int,
    lung_centre: np.ndarray,
    lung_radii: np.ndarray,
    sections: int,
    ring_mm: float,
) -> list[trimesh.Trimesh]:
    """Recursive bifurcating tube tree kept inside an ellipsoid (lung)."""
    out: list[trimesh.Trimesh] = []
    stack = [(root, direction, radius, length, depth)]
    while stack:
        p, d, r, ln, k = stack.pop()
        q = p + d * ln
        rel = (q - lung_centre) / lung_radii
        if np.linalg.norm(rel) > 0.92:  # stay inside the cavity
            q = p + d * ln * 0.5
        out.append(tube(p - d * 0.3 * r, q, r, sections, ring_mm))
        if k == 0 or r < 0.8:
            continue
        for _ in range(2):
            nd = d + rng.normal(scale=0.55, size=3)
            nd /= np.linalg.norm(nd)
            stack.append((q, nd, r * 0.75, ln * 0.8, k - 1))
    return out


def make_thorax(target_triangles: int, seed: int = 7) -> dict[str, tuple[str, trimesh.Trimesh]]:
    """Structures name -> (role, mesh); triangle total close to ``target_triangles``."""
    rng = np.random.default_rng(seed)
    lungs = [((-60.0, 0.0, 0.0), (55.0, 80.0, 115.0)), ((60.0, 0.0, 0.0), (55.0, 80.0, 115.0))]
    pleura = trimesh.util.concatenate([ellipsoid(c, r, 6) for c, r in lungs])
    heart = ellipsoid((0.0, -40.0, -40.0), (35.0, 30.0, 40.0), 4)
    spine = tube(np.array([0.0, 90.0, -140.0]), np.array([0.0, 90.0, 140.0]), 14.0, 48, 2.0)
    budget = target_triangles - len(pleura.faces) - len(heart.faces) - len(spine.faces)
    sections, ring_mm = 16, 2.0
    vessels: list[trimesh.Trimesh] = []
    airways: list[trimesh.Trimesh] = []
    depth = 2
    while True:
        vessels, airways = [], []
        for c, r in lungs:
            centre = np.asarray(c)
            radii = np.asarray(r)
            hilum = centre * 0.35
            for _ in range(3):
                d = rng.normal(size=3) + np.sign(centre) * np.array([1.0, 0.0, 0.0])
                d /= np.linalg.norm(d)
                vessels += tree(rng, hilum, d, 6.0, 40.0, depth, centre, radii, sections, ring_mm)
            d = np.array([np.sign(centre[0]), 0.2, 0.6])
            d /= np.linalg.norm(d)
            airways += tree(
                rng,
                hilum + np.array([0.0, 10.0, 0.0]),
                d,
                8.0,
                45.0,
                depth,
                centre,
                radii,
                sections,
                ring_mm,
            )
        used = sum(len(m.faces) for m in vessels + airways)
        if used >= budget or depth > 9:
            break
        depth += 1
    # trim whole tubes to the budget
    vessel_mesh = trimesh.util.concatenate(vessels)
    airway_mesh = trimesh.util.concatenate(airways)
    while len(vessel_mesh.faces) + len(airway_mesh.faces) > budget and len(vessels) > 4:
        vessels = vessels[: int(len(vessels) * 0.97)]
        vessel_mesh = trimesh.util.concatenate(vessels)
    return {
        "pleura": ("boundary", pleura),
        "heart": ("obstacle", heart),
        "spine": ("obstacle", spine),
        "vessels": ("obstacle", vessel_mesh),
        "airways": ("obstacle", airway_mesh),
    }


# --------------------------------------------------------------------------------------
# child: ingest + grid build (measured), then error and lookup measurements


def child(
    folder: Path, spacing_mm: float, band_mm: float, samples: int, grid_nodes: int
) -> dict[str, object]:
    """``grid_nodes > 0``: the upload-time preparation (services.anatomy.prepared: the grid
    over the anatomy's extent plus the exact triangle hierarchy); else one grid at
    ``spacing_mm`` over the cube."""
    t_start = time.perf_counter()
    from services.anatomy.ingest import Anatomy, load_mesh
    from services.anatomy.prepared import PreparationParameters, prepare_anatomy, to_bytes
    from services.anatomy.sdf import build_distance_grid

    t_import = time.perf_counter()
    manifest = json.loads((folder / "manifest.json").read_text())
    structures = []
    for name, role in manifest.items():
        data = (folder / f"{name}.stl").read_bytes()
        structures.append(
            load_mesh(data, f"{name}.stl", role=role, structure=name, max_triangles=1_000_000)
        )
    anatomy = Anatomy.from_structures(structures)
    t_ingest = time.perf_counter()
    extra: dict[str, object] = {}
    if grid_nodes > 0:
        params = PreparationParameters(grid_nodes=grid_nodes, band_mm=band_mm)
        prepared = prepare_anatomy(anatomy, params)
        grid = prepared.grid
        spacing_mm = grid.spacing_mm
        t_grid = time.perf_counter()
        t_bytes = time.perf_counter()
        stored = len(to_bytes(prepared))
        nodes = int(np.prod(grid.shape))
        tris = int(prepared.index.triangles.shape[0])
        extra = {
            "mode": "prepared (grid over the anatomy + triangle BVH)",
            "grid_nodes_target": grid_nodes,
            "grid_only_s": grid.build_seconds,
            "bvh_s": prepared.build_seconds - grid.build_seconds,
            "stored_mb": stored / 2**20,
            "serialise_s": time.perf_counter() - t_bytes,
            "us_per_grid_node": grid.build_seconds / nodes * 1e6,
            "us_per_triangle_bvh": (prepared.build_seconds - grid.build_seconds) / tris * 1e6,
            "us_per_triangle_all": prepared.build_seconds / tris * 1e6,
        }
    else:
        bounds = ((-HALF_MM,) * 3, (HALF_MM,) * 3)
        grid = build_distance_grid(
            anatomy, bounds_mm=bounds, spacing_mm=spacing_mm, band_mm=band_mm
        )  # type: ignore[arg-type]
        t_grid = time.perf_counter()
        extra = {"mode": f"one grid at {spacing_mm} mm over the cube"}
    rss_prep_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    result: dict[str, object] = {
        **extra,
        "triangles": sum(s.triangle_count for s in structures),
        "structures": {s.name: s.triangle_count for s in structures},
        "grid_shape": list(grid.shape),
        "grid_mb": grid.nbytes / 2**20,
        "spacing_mm": spacing_mm,
        "band_mm": band_mm,
        "max_error_mm": grid.max_error_mm,
        "import_s": t_import - t_start,
        "ingest_s": t_ingest - t_import,
        "grid_build_s": t_grid - t_ingest,
        "prep_total_s": t_grid - t_start,
        "peak_rss_mb_after_prep": rss_prep_mb,
    }
    result["errors"] = measure_errors(anatomy, grid, samples)
    result["lookup"] = measure_lookup(grid)
    return result


def exact_fields(anatomy: object, points: np.ndarray) -> dict[str, np.ndarray]:
    """Exact signed fields at points: fcl point distance, winding-number inside test."""
    import fcl

    from services.anatomy.kernels import winding_numbers

    fields: dict[str, np.ndarray] = {}
    parts = anatomy.parts()  # type: ignore[attr-defined]
    for role in ("obstacle", "boundary"):
        chosen = [p for p in parts if p.role == role]
        dist = np.full(len(points), np.inf)
        inside = np.zeros(len(points), dtype=bool)
        for p in chosen:
            bvh = fcl.BVHModel()
            bvh.beginModel(len(p.vertices), len(p.faces))
            bvh.addSubModel(p.vertices, p.faces)
            bvh.endModel()
            obj = fcl.CollisionObject(bvh, fcl.Transform())
            req = fcl.DistanceRequest()
            d = np.array(
                [
                    fcl.distance(
                        fcl.CollisionObject(fcl.Sphere(0.0), fcl.Transform(np.eye(3), q)),
                        obj,
                        req,
                        fcl.DistanceResult(),
                    )
                    for q in points
                ]
            )
            dist = np.minimum(dist, d)
            if p.closed:
                inside |= winding_numbers(p.triangles, points) > 0.5
        sign = np.where(inside, 1.0, -1.0) if role == "boundary" else np.where(inside, -1.0, 1.0)
        fields[role] = sign * dist
    return fields


def sample_points(anatomy: object, n: int, rng: np.random.Generator) -> np.ndarray:
    """Half uniform in the workspace, half within a few mm of random surface points."""
    parts = anatomy.parts()  # type: ignore[attr-defined]
    tris = np.concatenate([p.triangles for p in parts])
    pick = rng.integers(0, len(tris), n - n // 2)
    w = rng.dirichlet(np.ones(3), len(pick))
    on = np.einsum("ij,ijk->ik", w, tris[pick])
    near = on + rng.normal(scale=2.0, size=on.shape)
    uniform = rng.uniform(-HALF_MM, HALF_MM, (n // 2, 3))
    return np.clip(np.vstack([uniform, near]), -HALF_MM, HALF_MM)


def _stats(x: np.ndarray) -> dict[str, float]:
    if len(x) == 0:
        return {"n": 0}
    return {
        "n": len(x),
        "median": float(np.median(x)),
        "p99": float(np.percentile(x, 99)),
        "max": float(np.max(x)),
    }


def measure_errors(anatomy: object, grid: object, samples: int) -> dict[str, object]:
    from services.anatomy.sdf import lower_bounds_many, trilinear_many

    rng = np.random.default_rng(11)
    pts = sample_points(anatomy, samples, rng)
    t0 = time.perf_counter()
    exact = exact_fields(anatomy, pts)
    t_exact = time.perf_counter() - t0
    out: dict[str, object] = {"exact_reference_s": t_exact, "points": len(pts)}
    for role, values in (("obstacle", grid.obstacle_mm), ("boundary", grid.boundary_mm)):  # type: ignore[attr-defined]
        if values is None:
            continue
        ex = exact[role]
        tri = trilinear_many(values, grid.origin_mm, grid.spacing_mm, pts)  # type: ignore[attr-defined]
        lb = lower_bounds_many(values, grid.origin_mm, grid.spacing_mm, pts)  # type: ignore[attr-defined]
        near = np.abs(ex) <= grid.band_mm  # type: ignore[attr-defined]
        out[role] = {
            "trilinear_abs_error_near": _stats(np.abs(tri - ex)[near]),
            "trilinear_abs_error_all": _stats(np.abs(tri - ex)),
            "lower_bound_pessimism_near": _stats((ex - lb)[near]),
            "lower_bound_pessimism_all": _stats(ex - lb),
            "violations_lower_bound": int(np.sum(lb > ex + 1e-9)),
            "violations_trilinear_minus_bound": int(
                np.sum(tri - grid.max_error_mm > ex + 1e-9)  # type: ignore[attr-defined]
            ),
            "sign_errors": int(
                np.sum((np.sign(tri) != np.sign(ex)) & (np.abs(ex) > 2 * grid.spacing_mm))
            ),  # type: ignore[attr-defined]
        }
    return out


def measure_lookup(grid: object) -> dict[str, float]:
    from numba import njit

    from services.anatomy.sdf import grid_clearance_mm

    @njit(cache=False)
    def hammer(values, origin, spacing, pts):  # type: ignore[no-untyped-def]
        total = 0.0
        for i in range(pts.shape[0]):
            total += grid_clearance_mm(values, origin, spacing, pts[i])
        return total

    rng = np.random.default_rng(3)
    pts = rng.uniform(-HALF_MM, HALF_MM, (2_000_000, 3))
    g = grid
    hammer(g.obstacle_mm, g.origin_mm, g.spacing_mm, pts[:10])  # type: ignore[attr-defined]
    t0 = time.perf_counter()
    hammer(g.obstacle_mm, g.origin_mm, g.spacing_mm, pts)  # type: ignore[attr-defined]
    dt = time.perf_counter() - t0
    return {"lookups_per_s": len(pts) / dt, "ns_per_lookup": dt / len(pts) * 1e9}


# --------------------------------------------------------------------------------------


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spacing-mm", type=float, default=1.0, help="with --grid-nodes 0 only")
    ap.add_argument(
        "--grid-nodes",
        type=int,
        default=8_000_000,
        help="upload-time preparation with this grid size (the default setting); 0 = one grid",
    )
    ap.add_argument("--band-mm", type=float, default=2.0, help="exact band (the preparation's 2)")
    ap.add_argument("--triangles", type=int, default=300_000)
    ap.add_argument("--samples", type=int, default=4000, help="points for the error measurement")
    ap.add_argument(
        "--cold-jit",
        action="store_true",
        help="give the child an empty numba cache, so prep includes JIT compilation",
    )
    ap.add_argument("--threads", type=int, default=1, help="numba threads of the child (1)")
    ap.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        out = child(args.child, args.spacing_mm, args.band_mm, args.samples, args.grid_nodes)
        print(json.dumps(out))
        return

    print("command:", shlex.join([sys.executable, *sys.argv]))
    t0 = time.perf_counter()
    thorax = make_thorax(args.triangles)
    with tempfile.TemporaryDirectory(prefix="capstan-thorax-") as tmp:
        folder = Path(tmp)
        manifest = {}
        for name, (role, mesh) in thorax.items():
            (folder / f"{name}.stl").write_bytes(mesh.export(file_type="stl"))
            manifest[name] = role
        (folder / "manifest.json").write_text(json.dumps(manifest))
        print(
            f"generated thorax in {time.perf_counter() - t0:.1f} s:",
            {k: len(m.faces) for k, (_, m) in thorax.items()},
        )
        cmd = [
            sys.executable, __file__, "--child", str(folder),
            "--spacing-mm", str(args.spacing_mm), "--band-mm", str(args.band_mm),
            "--samples", str(args.samples), "--grid-nodes", str(args.grid_nodes),
        ]  # fmt: skip
        env = dict(os.environ)
        env["NUMBA_NUM_THREADS"] = str(args.threads)
        if args.cold_jit:
            env["NUMBA_CACHE_DIR"] = str(folder / "numba-cache")
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False, cwd=ROOT, env=env)
        if proc.returncode != 0:
            print(proc.stderr, file=sys.stderr)
            raise SystemExit(proc.returncode)
        child_peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
        result = json.loads(proc.stdout.strip().splitlines()[-1])
    result["child_peak_rss_mb_total"] = child_peak_mb
    result["numba_cache"] = "cold (JIT included)" if args.cold_jit else "warm"
    print(json.dumps(result, indent=2))
    build_s = float(result["grid_build_s"])
    ok_time = build_s <= 5.0
    ok_mem = result["peak_rss_mb_after_prep"] <= 1536.0
    print(
        f"preparation {build_s:.1f} s (+ ingest {result['ingest_s']:.1f} s), peak RSS "
        f"{result['peak_rss_mb_after_prep']:.0f} MB for {result['triangles']} triangles at "
        f"{float(result['spacing_mm']):.3g} mm, numba cache {'cold' if args.cold_jit else 'warm'}"
        f" -> {'OK' if ok_time and ok_mem else 'OVER TARGET'} (<= 5 s, <= 1536 MB)"
    )


if __name__ == "__main__":
    main()
