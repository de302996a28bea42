"""The search's collision verdicts against exact geometry, on the bundled lung phantom.

The search (``rgrrt.arc_free`` through ``services.planning.collision``) must never accept an
arc closer to an obstacle than required, and may reject one only where its exact clearance
is within 0.01 mm of the requirement. The reference here is independent of the search's
code: brute-force exact segment-to-triangle distances (``kernels.segments_mesh_distances``)
over a dense polyline of each arc, restricted to the triangles near it.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest

from schemas.planning import InsertionSite, PlanningProblem, Target, Workspace
from services.anatomy.ingest import Anatomy, load_mesh
from services.anatomy.kernels import segments_mesh_distances, winding_number
from services.anatomy.prepared import PreparationParameters, from_bytes, prepare_anatomy, to_bytes
from services.anatomy.triangle_bvh import build_triangle_bvh, exact_distance_mm
from services.planning import rgrrt
from services.planning.collision import EXACT_TOLERANCE_MM, empty_mesh_arrays
from services.planning.meshes import MeshFields
from services.planning.problem import PLANNER_MARGIN_MM

LUNG = Path(__file__).resolve().parents[1] / "examples" / "lung"
OBSTACLES = ("airways", "arteries", "veins")
N_EDGES = int(os.environ.get("CAPSTAN_COLLISION_EDGES", "1500"))
"""The suite checks 1,500 edges; CAPSTAN_COLLISION_EDGES=10000 is the full check (minutes)."""
BAND_MM = 0.01
SPACING_MM = 0.2
"""Reference polyline spacing: its chords lie within k * 0.2^2 / 8 = 1e-4 mm of the arc."""


@pytest.fixture(scope="module")
def phantom() -> Anatomy:
    structures = [
        load_mesh(
            (LUNG / "meshes" / f"{name}.stl").read_bytes(),
            f"{name}.stl",
            role="obstacle",
            structure=name,
            max_triangles=1_000_000,
        )
        for name in OBSTACLES
    ]
    return Anatomy.from_structures(structures)


def _problem(anatomy: Anatomy) -> PlanningProblem:
    lo = np.min([s.bounds_mm[0] for s in anatomy.structures], axis=0) - 20.0
    hi = np.max([s.bounds_mm[1] for s in anatomy.structures], axis=0) + 20.0
    mid = 0.5 * (lo + hi)
    return PlanningProblem(
        workspace=Workspace(min_mm=tuple(lo), max_mm=tuple(hi)),
        target=Target(position_mm=tuple(mid)),
        insertion=InsertionSite(position_mm=tuple(mid + 1.0)),
        objective="length",
    )


def _arc_points(p, u, n, k, length, spacing_mm):  # type: ignore[no-untyped-def]
    m = max(2, math.ceil(length / spacing_mm) + 1)
    s = np.linspace(0.0, length, m)
    if abs(k) < 1e-12:
        a, b = s, np.zeros_like(s)
    else:
        a, b = np.sin(k * s) / k, (1.0 - np.cos(k * s)) / k
    return p[None, :] + a[:, None] * u[None, :] + b[:, None] * n[None, :]


def test_bvh_distances_equal_brute_force_with_and_without_the_skipped_part(
    phantom: Anatomy,
) -> None:
    parts = phantom.parts()
    tris = np.concatenate([p.triangles for p in parts])
    part_of = np.concatenate([np.full(len(p.triangles), i, np.int32) for i, p in enumerate(parts)])
    # two fields: field 1 holds the veins only
    part_field = np.array([1 if p.name == "veins" else 0 for p in parts], dtype=np.int32)
    bvh = build_triangle_bvh(
        tris,
        part_of,
        part_field,
        tuple(p.name for p in parts),
        tuple(p.structure for p in parts),
        2,
    )
    rng = np.random.default_rng(4)
    pick = tris[rng.integers(0, len(tris), 400)].mean(axis=1)
    pts = (pick + rng.normal(scale=2.0, size=pick.shape))[:30]
    skip = bvh.parts_matching("airways")
    field0 = tris[part_field[part_of] == 0]
    airways = [p.name for p in parts].index("airways")
    no_airways = tris[(part_field[part_of] == 0) & (part_of != airways)]
    veins = tris[part_field[part_of] == 1]
    cap = 4.0
    for tri_set, field, apply_skip in (
        (field0, 0, False),
        (no_airways, 0, True),
        (veins, 1, False),
    ):
        for q in pts:
            brute = segments_mesh_distances(tri_set, np.array([q, q]))[0]
            # a hint (any triangle, even a far or skipped one) never changes the answer
            for hint in (-1, int(rng.integers(len(bvh.triangles)))):
                got, nearest = exact_distance_mm(
                    bvh.triangles, bvh.triangle_part, skip, apply_skip, bvh.field_range,
                    bvh.field_root,
                    bvh.node_lo, bvh.node_hi, bvh.node_a, bvh.node_b, bvh.node_count, field,
                    q[0], q[1], q[2], cap, hint,
                )  # fmt: skip
                assert got == pytest.approx(min(brute, cap), abs=1e-9)
                assert (nearest >= 0) == (brute < cap)


def test_prepared_anatomy_survives_its_storage_format(phantom: Anatomy) -> None:
    prepared = prepare_anatomy(phantom, PreparationParameters(grid_nodes=300_000))
    back = from_bytes(to_bytes(prepared))
    assert back.content_hash == phantom.content_hash
    assert np.array_equal(back.grid.obstacle_mm, prepared.grid.obstacle_mm)
    assert np.array_equal(back.index.node_lo, prepared.index.node_lo)
    assert back.index.part_names == prepared.index.part_names


def test_search_verdicts_agree_with_exact_clearance_near_the_surfaces(phantom: Anatomy) -> None:
    # a coarse grid (about 2 mm) puts most edges inside the grid's uncertainty
    prepared = prepare_anatomy(phantom, PreparationParameters(grid_nodes=1_000_000))
    problem = _problem(phantom)
    mesh = MeshFields.build(phantom, problem, prepared=prepared).arrays(problem)
    assert prepared.grid.spacing_mm > 1.5
    req = problem.needle.required_centreline_distance_mm
    prm = np.zeros(rgrrt.N_PRM)
    prm[rgrrt.P_WLO : rgrrt.P_WLO + 3] = -1e6
    prm[rgrrt.P_WHI : rgrrt.P_WHI + 3] = 1e6
    spheres = np.zeros((0, 4))
    tris = np.concatenate([p.triangles for p in phantom.parts()])
    closed = [p.triangles for p in phantom.parts() if p.closed]
    centres = tris.mean(axis=1)
    radius = np.sqrt(((tris - centres[:, None, :]) ** 2).sum(axis=2)).max(axis=1)
    normals = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    rng = np.random.default_rng(11)
    counts = {"accepted": 0, "rejected": 0, "in_band": 0}
    checked = 0
    while checked < N_EDGES:
        t = int(rng.integers(len(tris)))
        w = rng.dirichlet((1.0, 1.0, 1.0))
        p = w @ tris[t] + normals[t] * rng.uniform(req + 0.02, req + 1.2)
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        n = np.cross(u, rng.normal(size=3))
        n /= np.linalg.norm(n)
        k = rng.uniform(0.0, 0.02)
        length = rng.uniform(0.3, 6.0)
        pts = _arc_points(p, u, n, k, length, SPACING_MM)
        mid = 0.5 * (p + pts[-1])
        ball = 0.5 * length + k * length**2 / 8.0 + req + 1.5
        near = np.linalg.norm(centres - mid, axis=1) <= ball + radius
        start = segments_mesh_distances(tris[near], np.array([p, p]))[0]
        if start < req + 0.02 or any(winding_number(c, p) > 0.5 for c in closed):
            continue  # the search only ever extends from valid poses
        exact = float(segments_mesh_distances(tris[near], pts).min())
        # the polyline's chords lie within k * ds^2 / 8 of the arc
        exact_lo = exact - k * SPACING_MM**2 / 8.0
        e = pts[-1]
        ok = rgrrt.arc_free(
            p[0], p[1], p[2], u[0], u[1], u[2], n[0], n[1], n[2], k, length, e[0], e[1], e[2],
            math.inf, spheres, mesh, prm,
        )  # fmt: skip
        checked += 1
        required = req + PLANNER_MARGIN_MM
        if ok:
            counts["accepted"] += 1
            assert exact_lo >= required - 1e-9, (p, u, n, k, length, exact)
        else:
            counts["rejected"] += 1
        if abs(exact - required) <= BAND_MM:
            counts["in_band"] += 1
            continue
        assert ok == (exact > required), (p, u, n, k, length, exact, ok)
    # both verdicts are exercised in numbers
    assert counts["accepted"] > N_EDGES // 10 and counts["rejected"] > N_EDGES // 10, counts
    assert EXACT_TOLERANCE_MM < BAND_MM


def test_a_scene_without_meshes_checks_spheres_only() -> None:
    mesh = empty_mesh_arrays()
    prm = np.zeros(rgrrt.N_PRM)
    prm[rgrrt.P_WLO : rgrrt.P_WLO + 3] = -100.0
    prm[rgrrt.P_WHI : rgrrt.P_WHI + 3] = 100.0
    sphere = np.array([[0.0, 5.0, 0.0, 2.0]])
    args = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 10.0, 10.0, 0.0, 0.0, math.inf)
    assert rgrrt.arc_free(*args, np.zeros((0, 4)), mesh, prm)
    assert rgrrt.arc_free(*args, sphere, mesh, prm)  # the line passes 5 mm from its centre
    assert not rgrrt.arc_free(*args, np.array([[5.0, 1.0, 0.0, 2.0]]), mesh, prm)
