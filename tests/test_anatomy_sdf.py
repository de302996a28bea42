"""Distance grid: exact in the band, conservative everywhere, correct signs, cached."""

from __future__ import annotations

import math

import fcl
import numpy as np
import pytest
import scipy.ndimage
import trimesh
from numba import njit

from services.anatomy import sdf
from services.anatomy.ingest import Structure, load_mesh
from services.anatomy.kernels import (
    arc_point,
    spheres_arc_min_clearance,
    spheres_point_clearance,
    spheres_polyline_min_clearance,
    spheres_segment_clearance,
)


def structure(mesh: trimesh.Trimesh, name: str, role: str = "obstacle") -> Structure:
    data = mesh.export(file_type="stl")
    return load_mesh(data, f"{name}.stl", role=role, structure=name, max_triangles=10**6)  # type: ignore[arg-type]


# binary STL stores float32 vertices: closed forms agree with the loaded mesh to ~3e-7 mm
STL_TOL = 1e-6


def box_sdf(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Closed-form signed distance to an axis-aligned box (negative inside)."""
    c = 0.5 * (lo + hi)
    e = 0.5 * (hi - lo)
    q = np.abs(p - c) - e
    return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)


def grid_nodes(g: sdf.DistanceGrid) -> np.ndarray:
    axes = [g.origin_mm[i] + g.spacing_mm * np.arange(g.shape[i]) for i in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def fcl_distances(mesh: trimesh.Trimesh, pts: np.ndarray) -> np.ndarray:
    bvh = fcl.BVHModel()
    bvh.beginModel(len(mesh.vertices), len(mesh.faces))
    bvh.addSubModel(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    bvh.endModel()
    obj = fcl.CollisionObject(bvh, fcl.Transform())
    out = []
    for p in pts:
        point = fcl.CollisionObject(fcl.Sphere(0.0), fcl.Transform(np.eye(3), p))
        out.append(fcl.distance(point, obj, fcl.DistanceRequest(), fcl.DistanceResult()))
    return np.asarray(out)


CENTRE = np.array([1.3, -0.7, 2.1])
RADIUS = 10.0


@pytest.fixture(scope="module")
def ball() -> tuple[trimesh.Trimesh, sdf.DistanceGrid, float]:
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=RADIUS)
    mesh.apply_translation(CENTRE)
    # the mesh lies between its inscribed sphere and the true sphere
    inradius = float(
        np.min(np.abs(np.einsum("ij,ij->i", mesh.face_normals, mesh.triangles[:, 0] - CENTRE)))
    )
    grid = sdf.build_distance_grid(
        [structure(mesh, "ball")],
        bounds_mm=(tuple(CENTRE - 16), tuple(CENTRE + 16)),  # type: ignore[arg-type]
        spacing_mm=1.0,
    )
    return mesh, grid, RADIUS - inradius


def test_sphere_grid_against_closed_form(
    ball: tuple[trimesh.Trimesh, sdf.DistanceGrid, float],
) -> None:
    _, g, sag = ball
    assert 0 < sag < 0.05
    rng = np.random.default_rng(1)
    pts = CENTRE + rng.uniform(-15.5, 15.5, (4000, 3))
    closed = np.linalg.norm(pts - CENTRE, axis=1) - RADIUS
    tri = sdf.trilinear_many(g.obstacle_mm, g.origin_mm, g.spacing_mm, pts)
    lb = sdf.lower_bounds_many(g.obstacle_mm, g.origin_mm, g.spacing_mm, pts)
    # the mesh's signed distance lies in [closed, closed + sag]
    assert np.all(lb <= closed + sag + 1e-9)
    assert np.all(tri - g.max_error_mm <= closed + sag + 1e-9)
    near = np.abs(closed) < g.band_mm
    assert np.max(np.abs(tri - closed)[near]) < sag + 0.1
    assert np.all((closed - lb)[near] <= g.max_error_mm + sag)
    # signs: clearly outside stays positive, inside stays negative
    assert np.all(lb[closed > 1.0 + g.max_error_mm] > 0)
    assert np.all(lb[closed < 0] < 0)
    assert np.all(tri[closed < -0.2] < 0)  # trilinear is accurate near the surface


def test_sphere_grid_conservative_against_fcl(
    ball: tuple[trimesh.Trimesh, sdf.DistanceGrid, float],
) -> None:
    mesh, g, sag = ball
    rng = np.random.default_rng(2)
    pts = CENTRE + rng.uniform(-15.5, 15.5, (1500, 3))
    r = np.linalg.norm(pts - CENTRE, axis=1)
    keep = (r < RADIUS - sag - 1e-6) | (r > RADIUS)  # sign known from the closed form
    pts, r = pts[keep], r[keep]
    exact = np.where(r < RADIUS, -1.0, 1.0) * fcl_distances(mesh, pts)
    lb = sdf.lower_bounds_many(g.obstacle_mm, g.origin_mm, g.spacing_mm, pts)
    tri = sdf.trilinear_many(g.obstacle_mm, g.origin_mm, g.spacing_mm, pts)
    assert np.all(lb <= exact + 1e-9)
    assert np.all(tri - g.max_error_mm <= exact + 1e-9)


def test_trilinear_bound_constant_is_the_worst_mean_corner_distance() -> None:
    rng = np.random.default_rng(3)
    t = rng.uniform(0, 1, (20000, 3))
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], float)
    w = np.prod(np.where(corners[None] == 1, t[:, None], 1 - t[:, None]), axis=2)
    mean_dist = np.sum(w * np.linalg.norm(t[:, None] - corners[None], axis=2), axis=1)
    assert mean_dist.max() <= math.sqrt(3) / 2 + 1e-12
    centre_value = np.sum(np.full(8, 1 / 8) * np.linalg.norm(0.5 - corners, axis=1))
    assert centre_value == pytest.approx(math.sqrt(3) / 2)


def test_grid_aligned_box_nodes_exact_with_correct_sign() -> None:
    lo, hi = np.zeros(3), np.full(3, 10.0)
    mesh = trimesh.creation.box(bounds=[lo, hi])
    g = sdf.build_distance_grid(
        [structure(mesh, "box")], bounds_mm=((-6,) * 3, (16,) * 3), spacing_mm=1.0
    )
    nodes = grid_nodes(g)
    v = g.obstacle_mm.reshape(-1).astype(np.float64)
    exact = box_sdf(nodes, lo, hi)
    assert np.all(v <= exact + 1e-12)
    band = np.abs(exact) <= g.band_mm
    np.testing.assert_allclose(v[band], exact[band], atol=1e-5)
    assert np.all(v[exact > 1e-9] > 0)
    assert np.all(v[exact < -1e-9] < 0)
    # far field: a lower bound within the documented slack
    far = ~band
    assert np.all(exact[far] - v[far] <= 2 * math.sqrt(3) * g.spacing_mm + 1e-6)


def test_rotated_box_signs_and_values() -> None:
    rot = trimesh.transformations.random_rotation_matrix(np.random.default_rng(4).random(3))
    lo, hi = np.array([-4.0, -3.0, -6.0]), np.array([5.0, 3.5, 6.0])
    mesh = trimesh.creation.box(bounds=[lo, hi])
    mesh.apply_transform(rot)
    g = sdf.build_distance_grid(
        [structure(mesh, "box")], bounds_mm=((-12,) * 3, (12,) * 3), spacing_mm=0.8
    )
    nodes = grid_nodes(g)
    local = nodes @ rot[:3, :3]  # inverse rotation (orthonormal)
    exact = box_sdf(local, lo, hi)
    v = g.obstacle_mm.reshape(-1).astype(np.float64)
    assert np.all(v <= exact + STL_TOL)
    band = np.abs(exact) <= g.band_mm
    np.testing.assert_allclose(v[band], exact[band], atol=1e-5)
    clear = np.abs(exact) > STL_TOL
    assert np.all(np.sign(v[clear]) == np.sign(exact[clear]))


def test_overlapping_obstacles_union_and_open_sheet_unsigned() -> None:
    a = trimesh.creation.box(bounds=[[0, 0, 0], [10, 10, 10]])
    b = trimesh.creation.box(bounds=[[5, 5, 5], [15, 12, 11]])
    sheet = trimesh.Trimesh(
        [[20, 0, 0], [26, 0, 0], [26, 6, 0], [20, 6, 0]], [[0, 1, 2], [0, 2, 3]], process=False
    )
    parts = [structure(a, "a"), structure(b, "b"), structure(sheet, "sheet")]
    assert not parts[2].watertight
    g = sdf.build_distance_grid(parts, bounds_mm=((-4, -4, -4), (30, 16, 15)), spacing_mm=1.0)
    assert any("sheet" in n for n in g.notes)
    nodes = grid_nodes(g)
    v = g.obstacle_mm.reshape(-1).astype(np.float64)
    in_a = box_sdf(nodes, np.zeros(3), np.full(3, 10.0)) < -1e-9
    in_b = box_sdf(nodes, np.full(3, 5.0), np.array([15, 12, 11.0])) < -1e-9
    assert np.all(v[in_a | in_b] <= 0)  # including the overlap (winding number 2)
    # distance to the open square sheet (z = 0 plane patch), never negative
    q = nodes - np.array([23.0, 3.0, 0.0])
    d_sheet = np.linalg.norm(np.maximum(np.abs(q) - np.array([3.0, 3.0, 0.0]), 0.0), axis=1)
    outside_boxes = ~(in_a | in_b)
    d_boxes = np.minimum(
        box_sdf(nodes, np.zeros(3), np.full(3, 10.0)),
        box_sdf(nodes, np.full(3, 5.0), np.array([15, 12, 11.0])),
    )
    exact = np.minimum(d_sheet, d_boxes)
    band = outside_boxes & (exact <= g.band_mm)
    np.testing.assert_allclose(v[band], exact[band], atol=1e-5)
    assert np.all(v[outside_boxes] >= -1e-9)
    # strictly inside (away from every face, internal ones included): negative
    a_gap = np.abs(box_sdf(nodes, np.zeros(3), np.full(3, 10.0)))
    b_gap = np.abs(box_sdf(nodes, np.full(3, 5.0), np.array([15, 12, 11.0])))
    deep = (in_a | in_b) & (np.minimum(a_gap, b_gap) > 1e-6)
    assert deep.sum() > 500 and np.all(v[deep] < 0)


def test_boundary_field_positive_inside() -> None:
    pleura = trimesh.creation.box(bounds=[[-20, -20, -20], [20, 20, 20]])
    ball = trimesh.creation.icosphere(subdivisions=2, radius=4.0)
    g = sdf.build_distance_grid(
        [structure(pleura, "pleura", "boundary"), structure(ball, "ball")],
        bounds_mm=((-25,) * 3, (25,) * 3),
        spacing_mm=1.0,
    )
    assert g.boundary_mm is not None
    assert g.boundary_names == ("pleura",) and g.obstacle_names == ("ball",)
    nodes = grid_nodes(g)
    depth = -box_sdf(nodes, np.full(3, -20.0), np.full(3, 20.0))
    v = g.boundary_mm.reshape(-1).astype(np.float64)
    assert np.all(v <= depth + 1e-9)
    band = np.abs(depth) <= g.band_mm
    np.testing.assert_allclose(v[band], depth[band], atol=1e-5)
    assert np.all(v[depth > 1e-9] > 0) and np.all(v[depth < -1e-9] < 0)
    assert g.boundary_depth_mm(np.array([[0.0, 0.0, 0.0]]))[0] <= 20.0
    assert g.boundary_depth_mm(np.array([[19.0, 0.0, 0.0]]))[0] == pytest.approx(1.0, abs=1e-4)


def test_conservative_outside_grid_and_geometry_beyond_it() -> None:
    lo, hi = np.array([-3.0, -3.0, -3.0]), np.array([30.0, 3.0, 3.0])  # sticks out of the grid
    mesh = trimesh.creation.box(bounds=[lo, hi])
    g = sdf.build_distance_grid(
        [structure(mesh, "rod")], bounds_mm=((-10,) * 3, (10,) * 3), spacing_mm=1.0
    )
    rng = np.random.default_rng(5)
    pts = rng.uniform(-25, 25, (20000, 3))
    exact = box_sdf(pts, lo, hi)
    lb = sdf.lower_bounds_many(g.obstacle_mm, g.origin_mm, g.spacing_mm, pts)
    tri = sdf.trilinear_many(g.obstacle_mm, g.origin_mm, g.spacing_mm, pts)
    assert np.all(lb <= exact + 1e-9)
    assert np.all(tri - g.max_error_mm <= exact + 1e-9)
    inside_grid = np.all(np.abs(pts) <= 10, axis=1)
    assert np.all(lb[inside_grid & (exact < 0)] < 0)


def test_empty_obstacle_set_is_far_everywhere() -> None:
    pleura = trimesh.creation.box(bounds=[[-5, -5, -5], [5, 5, 5]])
    g = sdf.build_distance_grid(
        [structure(pleura, "pleura", "boundary")], bounds_mm=((-6,) * 3, (6,) * 3), spacing_mm=1.0
    )
    assert g.obstacle_names == ()
    assert np.all(g.obstacle_mm >= 1e5)


def test_polyline_and_arc_bounds_are_conservative_and_tight() -> None:
    lo, hi = np.zeros(3), np.full(3, 10.0)
    mesh = trimesh.creation.box(bounds=[lo, hi])
    g = sdf.build_distance_grid(
        [structure(mesh, "box")], bounds_mm=((-8,) * 3, (18,) * 3), spacing_mm=0.5
    )
    v, o, h = g.obstacle_mm, g.origin_mm, g.spacing_mm
    # straight line 2.2 mm above the top face, sampled coarsely (1.7 mm steps)
    xs = np.arange(-3.0, 13.0, 1.7)
    line = np.column_stack([xs, np.full_like(xs, 5.3), np.full_like(xs, 12.2)])
    got = sdf.polyline_min_clearance(v, o, h, line, 0.25)
    assert got <= 2.2 + 1e-9
    assert got >= 2.2 - g.max_error_mm
    assert sdf.polyline_clear(v, o, h, line, 1.5, 0.25)
    assert not sdf.polyline_clear(v, o, h, line, 2.3, 0.25)
    # a polyline whose straight middle cuts a corner the samples do not see
    corner = np.array([[14.0, 5.0, 3.0], [5.0, 5.0, 12.0]])  # passes 0.707 mm... from edge
    dense = corner[0] + np.linspace(0, 1, 20001)[:, None] * (corner[1] - corner[0])
    exact_min = float(box_sdf(dense, lo, hi).min())
    got = sdf.polyline_min_clearance(v, o, h, corner, 0.1)
    assert got <= exact_min + 1e-9
    assert got >= exact_min - g.max_error_mm
    # an arc over the box: compare with dense exact sampling
    start = np.array([-4.0, 5.0, 11.0])
    tangent = np.array([1.0, 0.0, 0.0])
    bend = np.array([0.0, 0.0, -1.0])
    k, length = 0.05, 18.0
    p = np.empty(3)
    samples = []
    for s in np.linspace(0.0, length, 4001):
        arc_point(start, tangent, bend, k, s, p)
        samples.append(p.copy())
    exact_arc = float(box_sdf(np.array(samples), lo, hi).min())
    got = sdf.arc_min_clearance(v, o, h, start, tangent, bend, k, length, 0.25)
    assert got <= exact_arc + 1e-9
    assert got >= exact_arc - g.max_error_mm
    assert sdf.arc_clear(
        v, o, h, start, tangent, bend, k, length, exact_arc - g.max_error_mm - 0.2, 0.25
    )
    assert not sdf.arc_clear(v, o, h, start, tangent, bend, k, length, exact_arc + 0.01, 0.25)


def test_lookups_compile_inside_user_numba_code(
    ball: tuple[trimesh.Trimesh, sdf.DistanceGrid, float],
) -> None:
    _, g, _ = ball

    @njit
    def first_free(values, origin, spacing, pts, need):  # type: ignore[no-untyped-def]
        for i in range(pts.shape[0]):
            if sdf.grid_clearance_mm(values, origin, spacing, pts[i]) >= need:
                return i
        return -1

    pts = CENTRE + np.array([[0.0, 0, 0], [10.5, 0, 0], [14.0, 0, 0]])
    assert first_free(g.obstacle_mm, g.origin_mm, g.spacing_mm, pts, 2.5) == 2


def test_fh_distance_transform_matches_scipy() -> None:
    rng = np.random.default_rng(6)
    seeds = rng.random((23, 17, 29)) < 0.01
    grid = np.where(seeds, np.float32(0), np.float32(1e30)).astype(np.float32)
    for axis in range(3):
        sdf._edt_axis(grid, axis)
    ref = scipy.ndimage.distance_transform_edt(~seeds) ** 2
    np.testing.assert_allclose(grid, ref, atol=1e-3)


def test_kept_apart_entry_structure_has_its_own_field() -> None:
    airway = trimesh.creation.box(bounds=[[0, 0, 0], [4, 4, 20]])
    vessel = trimesh.creation.box(bounds=[[8, 0, 0], [10, 4, 20]])
    parts = [structure(airway, "airway"), structure(vessel, "vessel")]
    g = sdf.build_distance_grid(
        parts, bounds_mm=((-5,) * 3, (15, 10, 25)), spacing_mm=1.0, separate_structures=["airway"]
    )
    assert g.obstacle_names == ("vessel",)
    inside_airway = np.array([[2.0, 2.0, 10.0]])
    assert sdf.lower_bounds_many(g.obstacle_mm, g.origin_mm, g.spacing_mm, inside_airway)[0] > 0
    assert (
        sdf.lower_bounds_many(g.structure_mm["airway"], g.origin_mm, g.spacing_mm, inside_airway)[0]
        < 0
    )
    assert g.clearance_mm(inside_airway)[0] < 0  # all obstacle fields together
    assert len(g.obstacle_fields(excluding=["airway"])) == 1
    with pytest.raises(ValueError, match="unknown"):
        sdf.build_distance_grid(parts, spacing_mm=1.0, separate_structures=["bronchi"])


def test_bad_grid_parameters() -> None:
    parts = [structure(trimesh.creation.box(bounds=[[0, 0, 0], [1, 1, 1]]), "b")]
    with pytest.raises(ValueError):
        sdf.build_distance_grid(parts, spacing_mm=0.0)
    with pytest.raises(ValueError):
        sdf.build_distance_grid(parts, spacing_mm=1.0, bounds_mm=((0, 0, 0), (0, 1, 1)))
    with pytest.raises(ValueError, match="too large"):
        sdf.build_distance_grid(parts, spacing_mm=0.001)


# --- analytic spheres ------------------------------------------------------------------


def test_sphere_point_and_segment_closed_forms() -> None:
    centres = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    radii = np.array([2.0, 3.0])
    assert spheres_point_clearance(centres, radii, np.array([5.0, 4.0, 0.0])) == pytest.approx(
        min(math.hypot(5, 4) - 2, math.hypot(5, 4) - 3)
    )
    assert spheres_point_clearance(centres, radii, np.array([0.5, 0.0, 0.0])) == pytest.approx(-1.5)
    a, b = np.array([-5.0, 6.0, 0.0]), np.array([15.0, 6.0, 0.0])
    assert spheres_segment_clearance(centres, radii, a, b) == pytest.approx(3.0)
    # segment ending before the perpendicular foot
    a, b = np.array([-5.0, 6.0, 0.0]), np.array([-4.0, 6.0, 0.0])
    assert spheres_segment_clearance(centres, radii, a, b) == pytest.approx(math.hypot(4, 6) - 2)
    poly = np.array([[-5.0, 6.0, 0.0], [5.0, 6.0, 0.0], [5.0, -6.0, 0.0]])
    assert spheres_polyline_min_clearance(centres, radii, poly) == pytest.approx(
        math.hypot(5, 0) - 3
    )


@pytest.mark.parametrize("curvature", [0.02, -0.05, 0.2, 0.0, 1e-12])
def test_sphere_arc_clearance_matches_dense_sampling(curvature: float) -> None:
    rng = np.random.default_rng(8)
    centres = rng.uniform(-30, 30, (40, 3))
    radii = rng.uniform(2, 10, 40)
    start = np.array([0.0, 0.0, -40.0])
    tangent = np.array([0.0, 0.0, 1.0])
    bend = np.array([0.6, 0.8, 0.0])
    length = 80.0
    exact = spheres_arc_min_clearance(centres, radii, start, tangent, bend, curvature, length)
    p = np.empty(3)
    sampled = np.inf
    pts = []
    for s in np.linspace(0, length, 40001):
        arc_point(start, tangent, bend, curvature, s, p)
        pts.append(p.copy())
    pts_arr = np.array(pts)
    dist = np.linalg.norm(pts_arr[:, None, :] - centres[None], axis=2) - radii[None]
    sampled = float(dist.min())
    assert exact <= sampled + 1e-9
    assert exact >= sampled - 1e-3


def test_sphere_arc_on_axis_and_full_circle() -> None:
    # sphere centred on the arc's circle centre: every arc point is equidistant
    k = 0.1
    start = np.array([0.0, 0.0, 0.0])
    tangent = np.array([1.0, 0.0, 0.0])
    bend = np.array([0.0, 1.0, 0.0])
    centre = np.array([[0.0, 10.0, 3.0]])
    got = spheres_arc_min_clearance(centre, np.array([1.0]), start, tangent, bend, k, 20.0)
    assert got == pytest.approx(math.hypot(10, 3) - 1.0)
    # more than a full turn covers the nearest point
    far = np.array([[0.0, 30.0, 0.0]])
    got = spheres_arc_min_clearance(far, np.array([1.0]), start, tangent, bend, k, 70.0)
    assert got == pytest.approx(10.0 - 1.0)


def test_hollow_obstacle_cavity_is_outside() -> None:
    outer = trimesh.creation.box(bounds=[[-8, -8, -8], [8, 8, 8]])
    inner = trimesh.creation.box(bounds=[[-4, -4, -4], [4, 4, 4]])
    tris = np.concatenate([outer.triangles, inner.triangles[:, ::-1, :]])
    hollow = trimesh.Trimesh(tris.reshape(-1, 3), np.arange(len(tris) * 3).reshape(-1, 3))
    g = sdf.build_distance_grid(
        [structure(hollow, "shell")], bounds_mm=((-12,) * 3, (12,) * 3), spacing_mm=1.0
    )
    nodes = grid_nodes(g)
    v = g.obstacle_mm.reshape(-1).astype(np.float64)
    d_outer = box_sdf(nodes, np.full(3, -8.0), np.full(3, 8.0))
    d_inner = box_sdf(nodes, np.full(3, -4.0), np.full(3, 4.0))
    exact = np.maximum(d_outer, -d_inner)  # solid shell = outer minus inner
    assert np.all(v <= exact + 1e-9)
    band = np.abs(exact) <= g.band_mm
    np.testing.assert_allclose(v[band], exact[band], atol=1e-5)
    assert np.all(v[d_inner < -1e-9] > 0)  # the cavity is free space


def test_warm_up_compiles_every_kernel() -> None:
    assert sdf.warm_up() >= 0.0
    for fn in (sdf.grid_clearance_mm, sdf.arc_clear, sdf._band_dist2, sdf._compose_field):
        assert fn.signatures  # type: ignore[attr-defined]
