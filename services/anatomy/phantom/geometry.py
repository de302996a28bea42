"""Geometry helpers of the phantom: vectors and frames, star-shaped surface meshing by ray
casting, conservative surface distances, exact distances through fcl.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
import trimesh
from numpy.typing import NDArray
from scipy.spatial import ConvexHull, cKDTree

from services.geometry import perpendicular_frame_np

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


# ---------------------------------------------------------------- geometry helpers


def unit(v: FloatArray) -> FloatArray:
    n = float(np.linalg.norm(v))
    if not n > 1e-12:
        raise ValueError("zero vector")
    return v / n


def perpendicular_frame(d: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Right-handed (u, v) with u x v = d; deterministic for a given d.

    u = unit(h x d), v = d x u with helper axis h = z (x if d is near z).
    """
    e2, e3 = perpendicular_frame_np(d, first_axis=2)
    return -e2, -e3


def rotate(v: FloatArray, axis: FloatArray, angle_rad: float) -> FloatArray:
    """Rodrigues rotation of v about the unit axis."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return v * c + np.cross(axis, v) * s + axis * float(axis @ v) * (1.0 - c)


def segment_segment_distance(
    p1: FloatArray, q1: FloatArray, p2: FloatArray, q2: FloatArray
) -> FloatArray:
    """Distances between segment [p1, q1] and each segment [p2[i], q2[i]] (vectorised).

    Closest points of two segments by clamped parameters (the standard construction);
    degenerate (zero-length) segments are handled, so a sphere is a segment with p = q.
    """
    p2 = np.atleast_2d(p2)
    q2 = np.atleast_2d(q2)
    d1 = q1 - p1
    d2 = q2 - p2
    r = p1 - p2
    a = float(d1 @ d1)
    e = np.einsum("ij,ij->i", d2, d2)
    f = np.einsum("ij,ij->i", d2, r)
    c = r @ d1
    b = d2 @ d1
    eps = 1e-12
    s = np.zeros(len(p2))
    t = np.zeros(len(p2))
    if a <= eps:
        t = np.where(e > eps, np.clip(f / np.maximum(e, eps), 0.0, 1.0), 0.0)
    else:
        denom = a * e - b * b
        s = np.where(denom > eps, np.clip((b * f - c * e) / np.maximum(denom, eps), 0.0, 1.0), 0.0)
        t = np.where(e > eps, (b * s + f) / np.maximum(e, eps), 0.0)
        low = t < 0.0
        high = t > 1.0
        s = np.where(low, np.clip(-c / a, 0.0, 1.0), s)
        s = np.where(high, np.clip((b - c) / a, 0.0, 1.0), s)
        t = np.clip(t, 0.0, 1.0)
        point2 = e <= eps  # second segment degenerate: closest point of segment 1 to it
        s = np.where(point2, np.clip(-c / a, 0.0, 1.0), s)
        t = np.where(point2, 0.0, t)
    c1 = p1[None, :] + s[:, None] * d1[None, :]
    c2 = p2 + t[:, None] * d2
    out: FloatArray = np.linalg.norm(c1 - c2, axis=1)
    return out


def smooth_max(values: Sequence[FloatArray], sharpness: float) -> FloatArray:
    """Log-sum-exp maximum (smooth union of 'outside' regions)."""
    stack = np.stack(values)
    m = stack.max(axis=0)
    out: FloatArray = m + np.log(np.exp((stack - m) * sharpness).sum(axis=0)) / sharpness
    return out


Implicit = Callable[[FloatArray], FloatArray]


def first_crossing(
    f: Implicit, centre: FloatArray, dirs: FloatArray, t_max_mm: float, step_mm: float = 2.0
) -> FloatArray:
    """Distance along each ray from ``centre`` to the first point where f >= 0.

    The meshes built on these radii are star-shaped about ``centre``, so they are closed and
    never self-intersect whatever the implicit function looks like.
    """
    if not f(centre[None, :])[0] < 0.0:
        raise ValueError("ray-casting centre lies outside the shape")
    ts = np.arange(step_mm, t_max_mm + step_mm, step_mm)
    out = np.empty(len(dirs))
    for lo in range(0, len(dirs), 2048):
        chunk = dirs[lo : lo + 2048]
        pts = centre[None, None, :] + ts[None, :, None] * chunk[:, None, :]
        vals = f(pts.reshape(-1, 3)).reshape(len(chunk), len(ts))
        outside = vals >= 0.0
        if not outside.any(axis=1).all():
            raise ValueError("shape is not bounded within t_max_mm")
        k = outside.argmax(axis=1)
        a = np.where(k > 0, ts[np.maximum(k - 1, 0)], 0.0)
        b = ts[k]
        for _ in range(28):
            mid = 0.5 * (a + b)
            v = f(centre[None, :] + mid[:, None] * chunk)
            inside = v < 0.0
            a = np.where(inside, mid, a)
            b = np.where(inside, b, mid)
        out[lo : lo + len(chunk)] = 0.5 * (a + b)
    return out


def _icosphere(subdivisions: int) -> tuple[FloatArray, IntArray]:
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    verts = np.asarray(sphere.vertices, dtype=np.float64)
    verts /= np.linalg.norm(verts, axis=1)[:, None]
    return verts, np.asarray(sphere.faces, dtype=np.int64)


def star_mesh(
    f: Implicit, centre: FloatArray, subdivisions: int, t_max_mm: float
) -> tuple[trimesh.Trimesh, FloatArray]:
    dirs, faces = _icosphere(subdivisions)
    radii = first_crossing(f, centre, dirs, t_max_mm)
    mesh = trimesh.Trimesh(centre[None, :] + radii[:, None] * dirs, faces, process=False)
    return mesh, radii


class SurfaceDistance:
    """Conservative (lower-bound) distance to a triangle mesh from dense surface samples.

    Every surface point lies within ``cover_mm`` of a sample, so ``kd_distance - cover_mm``
    never overestimates the true distance; used while growing trees (many small queries),
    where an exact query per candidate would be too slow.
    """

    def __init__(self, mesh: trimesh.Trimesh, spacing_mm: float = 1.2) -> None:
        tri = np.asarray(mesh.triangles, dtype=np.float64)
        edges = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2)
        m = max(1, math.ceil(float(edges.max()) / spacing_mm))
        bary = [(i / m, j / m) for i in range(m + 1) for j in range(m + 1 - i)]
        w = np.array([(1.0 - a - b, a, b) for a, b in bary])
        samples = np.einsum("kw,fwc->fkc", w, tri).reshape(-1, 3)
        self.tree = cKDTree(samples)
        self.cover_mm = float(edges.max()) / m / math.sqrt(3.0)
        # Far from a surface a nearest-sample search visits many leaves; a first pass over the
        # vertices alone (covering radius <= longest edge / sqrt(3)) settles those cheaply.
        self.coarse = cKDTree(np.asarray(mesh.vertices, dtype=np.float64))
        self.coarse_cover_mm = float(edges.max()) / math.sqrt(3.0)

    def lower_bound(self, points: FloatArray, cap_mm: float) -> FloatArray:
        """Lower bound of the distance, capped at ``cap_mm`` (keep the cap small: cost grows
        with it)."""
        points = np.atleast_2d(points)
        dc, _ = self.coarse.query(points)
        out: FloatArray = np.minimum(np.asarray(dc) - self.coarse_cover_mm, cap_mm)
        near = np.nonzero(out < cap_mm)[0]
        if len(near):
            d, _ = self.tree.query(points[near], distance_upper_bound=cap_mm + self.cover_mm)
            out[near] = np.minimum(np.asarray(d) - self.cover_mm, cap_mm)
        return out


def fcl_capsule(a: FloatArray, b: FloatArray, radius: float) -> object:
    import fcl

    axis = b - a
    length = float(np.linalg.norm(axis))
    if length < 1e-9:
        return fcl.CollisionObject(fcl.Sphere(radius), fcl.Transform(np.eye(3), a.copy()))
    z = axis / length
    u, v = perpendicular_frame(z)
    rot = np.stack([u, v, z], axis=1)
    return fcl.CollisionObject(fcl.Capsule(radius, length), fcl.Transform(rot, 0.5 * (a + b)))


def fcl_convex(points: FloatArray) -> object:
    import fcl

    hull = ConvexHull(points)
    faces = np.hstack([np.full((len(hull.simplices), 1), 3), hull.simplices]).ravel()
    return fcl.CollisionObject(
        fcl.Convex(np.asarray(points, dtype=np.float64), len(hull.simplices), faces),
        fcl.Transform(),
    )


def fcl_object(mesh: trimesh.Trimesh) -> object:
    import fcl

    bvh = fcl.BVHModel()
    bvh.beginModel(len(mesh.vertices), len(mesh.faces))
    bvh.addSubModel(
        np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int32)
    )
    bvh.endModel()
    return fcl.CollisionObject(bvh, fcl.Transform())


def fcl_mesh_distance(a: object, b: object) -> float:
    """Exact distance between two mesh surfaces (<= 0 if they touch)."""
    import fcl

    return float(fcl.distance(a, b, fcl.DistanceRequest(), fcl.DistanceResult()))


def fcl_segment_distance(obj: object, a: FloatArray, b: FloatArray, radius: float) -> float:
    """Exact distance from a capsule (segment a-b, radius) to a mesh surface (<= 0 if touching)."""
    import fcl

    cap = fcl_capsule(a, b, radius)
    return float(fcl.distance(cap, obj, fcl.DistanceRequest(), fcl.DistanceResult()))


def fibonacci_sphere(n: int) -> FloatArray:
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = math.pi * (1.0 + math.sqrt(5.0)) * i
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def ray_hits(mesh: trimesh.Trimesh, origin: FloatArray, direction: FloatArray) -> FloatArray:
    """Sorted distances t > 0 at which the ray crosses the mesh (Moller-Trumbore, all faces)."""
    tri = np.asarray(mesh.triangles, dtype=np.float64)
    v0 = tri[:, 0]
    e1 = tri[:, 1] - v0
    e2 = tri[:, 2] - v0
    pvec = np.cross(direction[None, :], e2)
    det = np.einsum("ij,ij->i", e1, pvec)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tvec = origin[None, :] - v0
    u = np.einsum("ij,ij->i", tvec, pvec) * inv
    qvec = np.cross(tvec, e1)
    v = (qvec @ direction) * inv
    t = np.einsum("ij,ij->i", e2, qvec) * inv
    hit = ok & (u >= 0.0) & (v >= 0.0) & (u + v <= 1.0) & (t > 1e-9)
    out: FloatArray = np.sort(t[hit])
    return out


def ray_exit(
    f: Implicit, origin: FloatArray, direction: FloatArray, t_max: float, step: float = 1.0
) -> float | None:
    """Largest t in (0, t_max] with f(origin + t d) < 0 (last exit), or None."""
    ts = np.arange(0.0, t_max + step, step)
    vals = f(origin[None, :] + ts[:, None] * direction[None, :])
    ins = np.nonzero(vals < 0.0)[0]
    if len(ins) == 0:
        return None
    k = int(ins[-1])
    lo = ts[k]
    hi = ts[min(k + 1, len(ts) - 1)]
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if f((origin + mid * direction)[None, :])[0] < 0.0:
            lo = mid
        else:
            hi = mid
    return float(lo)


def vec(v: FloatArray) -> list[float]:
    return [round(float(x), 4) for x in v]
