"""Compiled geometry kernels shared by the distance grid, certification and benchmarks.

Everything here is numba ``njit`` on plain arrays (mm), so the planner's compiled code can
call the public ones directly.  ``cache=True`` keeps JIT cost out of worker start-up after
the first run.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from numba import njit, prange

FloatArray = npt.NDArray[np.float64]

# Arcs with |curvature| below this are treated as straight lines (radius > 1e9 mm).
STRAIGHT_CURVATURE_PER_MM = 1e-9


@njit(cache=True, nogil=True, inline="always")
def point_triangle_dist2(
    px: float,
    py: float,
    pz: float,
    ax: float,
    ay: float,
    az: float,
    bx: float,
    by: float,
    bz: float,
    cx: float,
    cy: float,
    cz: float,
) -> float:
    """Squared exact distance from a point to a solid triangle (Voronoi-region method)."""
    abx, aby, abz = bx - ax, by - ay, bz - az
    acx, acy, acz = cx - ax, cy - ay, cz - az
    apx, apy, apz = px - ax, py - ay, pz - az
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        return apx * apx + apy * apy + apz * apz
    bpx, bpy, bpz = px - bx, py - by, pz - bz
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:
        return bpx * bpx + bpy * bpy + bpz * bpz
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = d1 / (d1 - d3)
        qx, qy, qz = apx - v * abx, apy - v * aby, apz - v * abz
        return qx * qx + qy * qy + qz * qz
    cpx, cpy, cpz = px - cx, py - cy, pz - cz
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0.0 and d5 <= d6:
        return cpx * cpx + cpy * cpy + cpz * cpz
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / (d2 - d6)
        qx, qy, qz = apx - w * acx, apy - w * acy, apz - w * acz
        return qx * qx + qy * qy + qz * qz
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        qx = bpx - w * (cx - bx)
        qy = bpy - w * (cy - by)
        qz = bpz - w * (cz - bz)
        return qx * qx + qy * qy + qz * qz
    # interior of the face: distance to the plane (more accurate than reconstructing q)
    nx = aby * acz - abz * acy
    ny = abz * acx - abx * acz
    nz = abx * acy - aby * acx
    nn = nx * nx + ny * ny + nz * nz
    h = apx * nx + apy * ny + apz * nz
    return h * h / nn


@njit(cache=True, nogil=True, inline="always")
def point_to_triangle_dist2(
    triangles: FloatArray, t: int, px: float, py: float, pz: float
) -> float:
    """:func:`point_triangle_dist2` against triangle ``t`` of a (T, 3, 3) array."""
    return point_triangle_dist2(
        px, py, pz,
        triangles[t, 0, 0], triangles[t, 0, 1], triangles[t, 0, 2],
        triangles[t, 1, 0], triangles[t, 1, 1], triangles[t, 1, 2],
        triangles[t, 2, 0], triangles[t, 2, 1], triangles[t, 2, 2],
    )  # fmt: skip


@njit(cache=True, nogil=True, parallel=True)
def unsigned_distances(triangles: FloatArray, points: FloatArray) -> FloatArray:
    """Brute-force exact distance from each point to the nearest triangle (tests, small M)."""
    n = points.shape[0]
    out = np.empty(n)
    for i in prange(n):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        best = np.inf
        for t in range(triangles.shape[0]):
            d2 = point_to_triangle_dist2(triangles, t, px, py, pz)
            if d2 < best:
                best = d2
        out[i] = math.sqrt(best)
    return out


@njit(cache=True, nogil=True)
def winding_number(triangles: FloatArray, point: FloatArray) -> float:
    """Generalised winding number of a closed, outward-wound mesh around one point.

    ~1 inside, ~0 outside (sum of signed solid angles, Van Oosterom-Strackee); robust
    away from the surface, with no ray/edge degeneracies, which is why containment for
    certification uses it rather than ray parity.  Serial: for one point the thread-pool
    start-up of a parallel loop costs more than the sum itself.
    """
    px, py, pz = point[0], point[1], point[2]
    total = 0.0
    for t in range(triangles.shape[0]):
        ax = triangles[t, 0, 0] - px
        ay = triangles[t, 0, 1] - py
        az = triangles[t, 0, 2] - pz
        bx = triangles[t, 1, 0] - px
        by = triangles[t, 1, 1] - py
        bz = triangles[t, 1, 2] - pz
        cx = triangles[t, 2, 0] - px
        cy = triangles[t, 2, 1] - py
        cz = triangles[t, 2, 2] - pz
        la = math.sqrt(ax * ax + ay * ay + az * az)
        lb = math.sqrt(bx * bx + by * by + bz * bz)
        lc = math.sqrt(cx * cx + cy * cy + cz * cz)
        det = ax * (by * cz - bz * cy) - ay * (bx * cz - bz * cx) + az * (bx * cy - by * cx)
        div = (
            la * lb * lc
            + (ax * bx + ay * by + az * bz) * lc
            + (ax * cx + ay * cy + az * cz) * lb
            + (bx * cx + by * cy + bz * cz) * la
        )
        total += 2.0 * math.atan2(det, div)
    return total / (4.0 * math.pi)


@njit(cache=True, nogil=True, parallel=True)
def winding_numbers(triangles: FloatArray, points: FloatArray) -> FloatArray:
    """``winding_number`` for many points (parallel over points)."""
    n = points.shape[0]
    out = np.empty(n)
    for i in prange(n):
        out[i] = winding_number(triangles, points[i])
    return out


@njit(cache=True, nogil=True, inline="always")
def arc_point(
    start: FloatArray,
    tangent: FloatArray,
    bend: FloatArray,
    curvature_per_mm: float,
    s_mm: float,
    out: FloatArray,
) -> None:
    """Point at arc length ``s_mm`` of a constant-curvature arc.

    p(s) = start + tangent sin(ks)/k + bend (1 - cos(ks))/k with unit ``tangent`` and unit
    ``bend`` perpendicular to it (the direction the needle curves toward).
    """
    k = curvature_per_mm
    if abs(k) < STRAIGHT_CURVATURE_PER_MM:
        a = s_mm
        b = 0.0
    else:
        a = math.sin(k * s_mm) / k
        b = (1.0 - math.cos(k * s_mm)) / k
    for d in range(3):
        out[d] = start[d] + tangent[d] * a + bend[d] * b


# --------------------------------------------------------------------------------------
# analytic spheres (the random-sphere benchmark): exact and cheap


@njit(cache=True, nogil=True)
def spheres_point_clearance(centres: FloatArray, radii: FloatArray, point: FloatArray) -> float:
    """Exact signed distance from a point to the nearest sphere surface (negative inside)."""
    best = np.inf
    for j in range(centres.shape[0]):
        dx = point[0] - centres[j, 0]
        dy = point[1] - centres[j, 1]
        dz = point[2] - centres[j, 2]
        d = math.sqrt(dx * dx + dy * dy + dz * dz) - radii[j]
        if d < best:
            best = d
    return best


@njit(cache=True, nogil=True, inline="always")
def _point_segment_dist(
    cx: float,
    cy: float,
    cz: float,
    ax: float,
    ay: float,
    az: float,
    bx: float,
    by: float,
    bz: float,
) -> float:
    ux, uy, uz = bx - ax, by - ay, bz - az
    wx, wy, wz = cx - ax, cy - ay, cz - az
    uu = ux * ux + uy * uy + uz * uz
    t = 0.0
    if uu > 0.0:
        t = (wx * ux + wy * uy + wz * uz) / uu
        t = min(max(t, 0.0), 1.0)
    dx, dy, dz = wx - t * ux, wy - t * uy, wz - t * uz
    return math.sqrt(dx * dx + dy * dy + dz * dz)


@njit(cache=True, nogil=True)
def spheres_segment_clearance(
    centres: FloatArray, radii: FloatArray, a: FloatArray, b: FloatArray
) -> float:
    """Exact minimum signed distance from segment ab to the spheres."""
    best = np.inf
    for j in range(centres.shape[0]):
        d = (
            _point_segment_dist(
                centres[j, 0], centres[j, 1], centres[j, 2], a[0], a[1], a[2], b[0], b[1], b[2]
            )
            - radii[j]
        )
        if d < best:
            best = d
    return best


@njit(cache=True, nogil=True)
def spheres_polyline_min_clearance(
    centres: FloatArray, radii: FloatArray, points: FloatArray
) -> float:
    """Exact minimum signed distance from a polyline (N, 3) to the spheres."""
    best = np.inf
    if points.shape[0] == 1:
        return spheres_point_clearance(centres, radii, points[0])
    for i in range(points.shape[0] - 1):
        d = spheres_segment_clearance(centres, radii, points[i], points[i + 1])
        if d < best:
            best = d
    return best


@njit(cache=True, nogil=True)
def spheres_arc_min_clearance(
    centres: FloatArray,
    radii: FloatArray,
    start: FloatArray,
    tangent: FloatArray,
    bend: FloatArray,
    curvature_per_mm: float,
    length_mm: float,
) -> float:
    """Exact minimum signed distance from a constant-curvature arc to the spheres.

    The squared distance from a fixed point to a circle point at angle t is
    c - 2 R rho cos(t - t_c): minimal at t_c if the arc covers it, else at an end.
    """
    k = curvature_per_mm
    end = np.empty(3)
    arc_point(start, tangent, bend, k, length_mm, end)
    if abs(k) < STRAIGHT_CURVATURE_PER_MM:
        return spheres_segment_clearance(centres, radii, start, end)
    radius = 1.0 / abs(k)
    sign = 1.0 if k > 0 else -1.0
    # circle centre O = start + bend/k; u = start - O direction, v = tangent
    ox = start[0] + bend[0] / k
    oy = start[1] + bend[1] / k
    oz = start[2] + bend[2] / k
    ux, uy, uz = -sign * bend[0], -sign * bend[1], -sign * bend[2]
    vx, vy, vz = tangent[0], tangent[1], tangent[2]
    nx = uy * vz - uz * vy
    ny = uz * vx - ux * vz
    nz = ux * vy - uy * vx
    sweep = abs(k) * length_mm
    best = np.inf
    for j in range(centres.shape[0]):
        wx = centres[j, 0] - ox
        wy = centres[j, 1] - oy
        wz = centres[j, 2] - oz
        a = wx * ux + wy * uy + wz * uz
        b = wx * vx + wy * vy + wz * vz
        h = wx * nx + wy * ny + wz * nz
        rho = math.sqrt(a * a + b * b)
        theta = math.atan2(b, a)
        if theta < 0.0:
            theta += 2.0 * math.pi
        if sweep >= 2.0 * math.pi or (rho > 0.0 and theta <= sweep):
            dr = rho - radius
            d = math.sqrt(h * h + dr * dr)
        else:
            d0 = math.sqrt(
                (centres[j, 0] - start[0]) ** 2
                + (centres[j, 1] - start[1]) ** 2
                + (centres[j, 2] - start[2]) ** 2
            )
            d1 = math.sqrt(
                (centres[j, 0] - end[0]) ** 2
                + (centres[j, 1] - end[1]) ** 2
                + (centres[j, 2] - end[2]) ** 2
            )
            d = min(d0, d1)
        d -= radii[j]
        if d < best:
            best = d
    return best


@njit(cache=True, nogil=True, inline="always")
def _clamp01(x: float) -> float:
    return min(max(x, 0.0), 1.0)


@njit(cache=True, nogil=True, inline="always")
def _dot(u: FloatArray, v: FloatArray) -> float:
    return float(u[0] * v[0] + u[1] * v[1] + u[2] * v[2])


@njit(cache=True, nogil=True)
def segment_segment_dist2(p1: FloatArray, q1: FloatArray, p2: FloatArray, q2: FloatArray) -> float:
    """Squared distance between segments p1q1 and p2q2 (closest-point parametrisation)."""
    d1 = q1 - p1
    d2 = q2 - p2
    r = p1 - p2
    a = _dot(d1, d1)
    e = _dot(d2, d2)
    f = _dot(d2, r)
    if a <= 1e-300 and e <= 1e-300:
        return _dot(r, r)
    if a <= 1e-300:
        s = 0.0
        t = _clamp01(f / e)
    else:
        c = _dot(d1, r)
        if e <= 1e-300:
            t = 0.0
            s = _clamp01(-c / a)
        else:
            b = _dot(d1, d2)
            denom = a * e - b * b
            s = _clamp01((b * f - c * e) / denom) if denom > 0.0 else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                t = 0.0
                s = _clamp01(-c / a)
            elif t > 1.0:
                t = 1.0
                s = _clamp01((b - c) / a)
    diff = p1 + d1 * s - (p2 + d2 * t)
    return _dot(diff, diff)


@njit(cache=True, nogil=True)
def segment_triangle_dist2(a: FloatArray, b: FloatArray, tri: FloatArray) -> float:
    """Exact squared distance between segment ab and a solid triangle (0 if they cross)."""
    v0 = tri[0]
    v1 = tri[1]
    v2 = tri[2]
    n = np.cross(v1 - v0, v2 - v0)
    da = _dot(n, a - v0)
    db = _dot(n, b - v0)
    if (da <= 0.0 <= db) or (db <= 0.0 <= da):
        denom = da - db
        t = 0.5 if denom == 0.0 else da / denom
        x = a + (b - a) * t
        # inside test by same-side of the three edges
        c0 = _dot(np.cross(v1 - v0, x - v0), n)
        c1 = _dot(np.cross(v2 - v1, x - v1), n)
        c2 = _dot(np.cross(v0 - v2, x - v2), n)
        if c0 >= 0.0 and c1 >= 0.0 and c2 >= 0.0:
            return 0.0
    best = point_triangle_dist2(
        a[0], a[1], a[2], v0[0], v0[1], v0[2], v1[0], v1[1], v1[2], v2[0], v2[1], v2[2]
    )
    best = min(
        best,
        point_triangle_dist2(
            b[0], b[1], b[2], v0[0], v0[1], v0[2], v1[0], v1[1], v1[2], v2[0], v2[1], v2[2]
        ),
    )
    best = min(best, segment_segment_dist2(a, b, v0, v1))
    best = min(best, segment_segment_dist2(a, b, v1, v2))
    best = min(best, segment_segment_dist2(a, b, v2, v0))
    return best


@njit(cache=True, nogil=True, parallel=True)
def segments_mesh_distances(triangles: FloatArray, points: FloatArray) -> FloatArray:
    """Brute-force exact distance of each polyline segment to a triangle soup (tests)."""
    n = points.shape[0] - 1
    out = np.empty(n)
    for i in prange(n):
        a = points[i].copy()
        b = points[i + 1].copy()
        best = np.inf
        for t in range(triangles.shape[0]):
            d2 = segment_triangle_dist2(a, b, triangles[t])
            if d2 < best:
                best = d2
        out[i] = math.sqrt(best)
    return out
