"""Signed-distance grids: built once per anatomy (see prepared.py), looked up from numba code.

Conventions (mm):

* ``obstacle_mm``: signed distance to the obstacle surfaces, negative inside a closed
  obstacle (open obstacle surfaces only contribute their unsigned distance).
* ``boundary_mm``: signed distance to the boundary surface, positive inside it (e.g. the
  pleura).
* ``structure_mm[name]``: like ``obstacle_mm`` for a structure kept apart (an entry
  structure that may be exempt near the insertion site); it is then *not* in
  ``obstacle_mm``.

Every stored node value is a *lower bound* of the true field (exact within the narrow
band, rounded down to float32; a certified lower bound further out).  The true field is
1-Lipschitz, hence for any point p inside a cell:

* ``trilinear_lookup(p) - max_error_mm <= true(p)`` with ``max_error_mm = spacing*sqrt(3)/2``
  (the largest mean distance from a point of a cell to its corners), and
* ``grid_lower_bound_mm(p) = max_corner(value_c - |p - c|) <= true(p)``, which is never
  worse than the trilinear bound and exact at the nodes.  This is what the planner uses:
  it may reject a free edge, never accept a colliding one.

Build: exact point-triangle distances for every node within ``band_mm + h*sqrt(3)/2`` of a
triangle; inside/outside from signed ray-crossing counts along all three axes (majority
vote, so a ray grazing an edge cannot flip a whole line); far field from an exact
Euclidean distance transform of the band (Felzenszwalb-Huttenlocher), turned into
certified lower/upper bounds.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from numba import njit, prange

from services.anatomy.ingest import (
    GEOMETRY_ROLES,
    Anatomy,
    Part,
    Structure,
    enclosing_surfaces,
)
from services.anatomy.kernels import arc_point, point_triangle_dist2

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
Float32Grid = npt.NDArray[np.float32]
Bounds = tuple[tuple[float, float, float], tuple[float, float, float]]

GRID_FORMAT_VERSION = 1
DEFAULT_BAND_MM = 3.0
DEFAULT_PADDING_MM = 10.0
# Magnitude stored where no geometry bounds the value (keeps interpolation finite).
FAR_MM = 1.0e6
# Relative margin applied when rounding node values down to float32.
_ROUND_DOWN = 3.0e-7
# Ray offsets (fractions of a cell) so rays avoid vertices on grid-aligned meshes.
_RAY_OFFSET_B = 1.4159265e-4
_RAY_OFFSET_C = 0.7182818e-4
_INF32 = np.float32(1e30)
SQRT3_HALF = math.sqrt(3.0) / 2.0


# --------------------------------------------------------------------------------------
# build kernels


@njit(cache=True, nogil=True)
def _band_dist2(
    triangles: FloatArray,
    origin: FloatArray,
    h: float,
    nx: int,
    ny: int,
    nz: int,
    reach_mm: float,
    out: Float32Grid,
) -> None:
    """Min squared distance to the triangles for every node within ``reach_mm`` of one."""
    reach2 = reach_mm * reach_mm
    for t in range(triangles.shape[0]):
        ax, ay, az = triangles[t, 0, 0], triangles[t, 0, 1], triangles[t, 0, 2]
        bx, by, bz = triangles[t, 1, 0], triangles[t, 1, 1], triangles[t, 1, 2]
        cx, cy, cz = triangles[t, 2, 0], triangles[t, 2, 1], triangles[t, 2, 2]
        i0 = max(0, math.ceil((min(ax, bx, cx) - reach_mm - origin[0]) / h))
        i1 = min(nx - 1, math.floor((max(ax, bx, cx) + reach_mm - origin[0]) / h))
        j0 = max(0, math.ceil((min(ay, by, cy) - reach_mm - origin[1]) / h))
        j1 = min(ny - 1, math.floor((max(ay, by, cy) + reach_mm - origin[1]) / h))
        k0 = max(0, math.ceil((min(az, bz, cz) - reach_mm - origin[2]) / h))
        k1 = min(nz - 1, math.floor((max(az, bz, cz) + reach_mm - origin[2]) / h))
        for i in range(i0, i1 + 1):
            px = origin[0] + i * h
            for j in range(j0, j1 + 1):
                py = origin[1] + j * h
                for k in range(k0, k1 + 1):
                    pz = origin[2] + k * h
                    d2 = point_triangle_dist2(px, py, pz, ax, ay, az, bx, by, bz, cx, cy, cz)
                    if d2 <= reach2 and d2 < out[i, j, k]:
                        out[i, j, k] = d2


@njit(cache=True, nogil=True)
def _crossings(
    triangles: FloatArray,
    origin: FloatArray,
    h: float,
    shape: npt.NDArray[np.int64],
    axis: int,
    delta: npt.NDArray[np.int16],
) -> None:
    """Signed ray crossings along ``axis``: +1 entering, -1 leaving (outward winding).

    ``delta[node]`` gets the crossing if the node is the first one past the hit, so a
    prefix sum along the axis is the winding number of the nodes.
    """
    b_axis = (axis + 1) % 3
    c_axis = (axis + 2) % 3
    na, nb, nc = shape[axis], shape[b_axis], shape[c_axis]
    oa, ob, oc = origin[axis], origin[b_axis], origin[c_axis]
    db = _RAY_OFFSET_B * h
    dc = _RAY_OFFSET_C * h
    idx = np.zeros(3, dtype=np.int64)
    for t in range(triangles.shape[0]):
        a0 = triangles[t, 0, axis]
        a1 = triangles[t, 1, axis]
        a2 = triangles[t, 2, axis]
        b0 = triangles[t, 0, b_axis]
        b1 = triangles[t, 1, b_axis]
        b2 = triangles[t, 2, b_axis]
        c0 = triangles[t, 0, c_axis]
        c1 = triangles[t, 1, c_axis]
        c2 = triangles[t, 2, c_axis]
        area2 = (b1 - b0) * (c2 - c0) - (c1 - c0) * (b2 - b0)
        if area2 == 0.0:
            continue
        jlo = max(0, math.ceil((min(b0, b1, b2) - ob - db) / h))
        jhi = min(nb - 1, math.floor((max(b0, b1, b2) - ob - db) / h))
        klo = max(0, math.ceil((min(c0, c1, c2) - oc - dc) / h))
        khi = min(nc - 1, math.floor((max(c0, c1, c2) - oc - dc) / h))
        step = np.int16(1) if area2 < 0.0 else np.int16(-1)
        for j in range(jlo, jhi + 1):
            qb = ob + j * h + db
            for k in range(klo, khi + 1):
                qc = oc + k * h + dc
                e0 = (b1 - qb) * (c2 - qc) - (c1 - qc) * (b2 - qb)
                e1 = (b2 - qb) * (c0 - qc) - (c2 - qc) * (b0 - qb)
                e2 = (b0 - qb) * (c1 - qc) - (c0 - qc) * (b1 - qb)
                if area2 > 0.0:
                    if e0 < 0.0 or e1 < 0.0 or e2 < 0.0:
                        continue
                elif e0 > 0.0 or e1 > 0.0 or e2 > 0.0:
                    continue
                s = e0 + e1 + e2
                if s == 0.0:
                    continue
                hit = (e0 * a0 + e1 * a1 + e2 * a2) / s
                i = math.floor((hit - oa) / h) + 1
                if i >= na:
                    continue
                if i < 0:
                    i = 0
                idx[axis] = i
                idx[b_axis] = j
                idx[c_axis] = k
                delta[idx[0], idx[1], idx[2]] += step


@njit(cache=True, nogil=True)
def _accumulate_votes(
    delta: npt.NDArray[np.int16], axis: int, votes: npt.NDArray[np.uint8]
) -> None:
    """Prefix-sum ``delta`` along ``axis`` in place and add (winding > 0) to ``votes``."""
    nx, ny, nz = delta.shape
    if axis == 0:
        for i in range(1, nx):
            for j in range(ny):
                for k in range(nz):
                    delta[i, j, k] += delta[i - 1, j, k]
    elif axis == 1:
        for i in range(nx):
            for j in range(1, ny):
                for k in range(nz):
                    delta[i, j, k] += delta[i, j - 1, k]
    else:
        for i in range(nx):
            for j in range(ny):
                for k in range(1, nz):
                    delta[i, j, k] += delta[i, j, k - 1]
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                if delta[i, j, k] > 0:
                    votes[i, j, k] += 1


@njit(cache=True, nogil=True, inline="always")
def _edt_line(f: FloatArray, out: FloatArray, v: npt.NDArray[np.int64], z: FloatArray) -> None:
    """1-D squared distance transform of sampled function f (Felzenszwalb-Huttenlocher)."""
    n = f.shape[0]
    k = -1
    for q in range(n):
        fq = f[q]
        if fq >= 1e29:
            continue
        if k < 0:
            k = 0
            v[0] = q
            z[0] = -np.inf
            z[1] = np.inf
            continue
        while True:
            p = v[k]
            s = ((fq + q * q) - (f[p] + p * p)) / (2.0 * (q - p))
            if s <= z[k]:
                k -= 1
            else:
                break
        k += 1
        v[k] = q
        z[k] = s
        z[k + 1] = np.inf
    if k < 0:
        for q in range(n):
            out[q] = 1e30
        return
    k = 0
    for q in range(n):
        while z[k + 1] < q:
            k += 1
        p = v[k]
        out[q] = (q - p) * (q - p) + f[p]


@njit(cache=True, nogil=True, parallel=True)
def _edt_axis(g: Float32Grid, axis: int) -> None:
    """Squared EDT pass along one axis, in place (index units)."""
    nx, ny, nz = g.shape
    if axis == 0:
        n, m1, m2 = nx, ny, nz
    elif axis == 1:
        n, m1, m2 = ny, nx, nz
    else:
        n, m1, m2 = nz, nx, ny
    for line in prange(m1 * m2):
        a = line // m2
        b = line % m2
        f = np.empty(n)
        out = np.empty(n)
        v = np.empty(n, dtype=np.int64)
        z = np.empty(n + 1)
        for q in range(n):
            if axis == 0:
                f[q] = g[q, a, b]
            elif axis == 1:
                f[q] = g[a, q, b]
            else:
                f[q] = g[a, b, q]
        _edt_line(f, out, v, z)
        for q in range(n):
            val = out[q]
            if axis == 0:
                g[q, a, b] = val
            elif axis == 1:
                g[a, q, b] = val
            else:
                g[a, b, q] = val


@njit(cache=True, nogil=True, parallel=True)
def _compose_field(
    band2: Float32Grid,
    edt2: Float32Grid,
    votes: npt.NDArray[np.uint8],
    positive_inside: bool,
    band_mm: float,
    reach_mm: float,
    h: float,
    cap_by_box: bool,
    out: Float32Grid,
) -> None:
    """Turn band distances, EDT and inside votes into a rounded-down signed field.

    Non-band nodes: d >= reach (not seeded), d >= band + EDT - h*sqrt(3)/2 (the band's
    continuous edge lies within h*sqrt(3)/2 of a seed node), and when geometry extends
    past the grid d >= distance to the grid's faces; d <= EDT + reach.
    """
    nx, ny, nz = band2.shape
    slack = h * SQRT3_HALF
    for i in prange(nx):
        for j in range(ny):
            for k in range(nz):
                inside = votes[i, j, k] >= 2
                positive = inside if positive_inside else not inside
                d2 = band2[i, j, k]
                if d2 < 1e29:  # stored only within reach: exact
                    d = math.sqrt(d2)
                    lo = d
                    hi = d
                else:
                    e2 = edt2[i, j, k]
                    e = math.sqrt(e2) * h if e2 < 1e29 else np.inf
                    hi = e + reach_mm
                    lo = band_mm + e - slack
                    if cap_by_box:
                        face = min(i, j, k, nx - 1 - i, ny - 1 - j, nz - 1 - k) * h
                        lo = min(lo, face)
                    lo = max(lo, reach_mm)
                if positive:
                    val = min(lo * (1.0 - _ROUND_DOWN), FAR_MM)
                else:
                    val = -min(hi * (1.0 + _ROUND_DOWN), FAR_MM)
                out[i, j, k] = val


# --------------------------------------------------------------------------------------
# public lookups (numba; values are C-contiguous float32 grids)


@njit(cache=True, nogil=True, inline="always")
def _cell(
    values: Float32Grid, origin: FloatArray, spacing: float, point: FloatArray
) -> tuple[int, int, int, float, float, float, float]:
    nx, ny, nz = values.shape
    fx = (point[0] - origin[0]) / spacing
    fy = (point[1] - origin[1]) / spacing
    fz = (point[2] - origin[2]) / spacing
    qx = min(max(fx, 0.0), nx - 1.0)
    qy = min(max(fy, 0.0), ny - 1.0)
    qz = min(max(fz, 0.0), nz - 1.0)
    outside = spacing * math.sqrt((fx - qx) ** 2 + (fy - qy) ** 2 + (fz - qz) ** 2)
    i = min(int(qx), nx - 2)
    j = min(int(qy), ny - 2)
    k = min(int(qz), nz - 2)
    return i, j, k, qx - i, qy - j, qz - k, outside


@njit(cache=True, nogil=True)
def trilinear_lookup(
    values: Float32Grid, origin: FloatArray, spacing: float, point: FloatArray
) -> float:
    """Trilinear interpolation; subtract ``max_error_mm`` for a guaranteed lower bound.

    Points outside the grid are clamped to it and lose their distance to it (Lipschitz).
    """
    i, j, k, tx, ty, tz, outside = _cell(values, origin, spacing, point)
    c00 = values[i, j, k] * (1 - tx) + values[i + 1, j, k] * tx
    c10 = values[i, j + 1, k] * (1 - tx) + values[i + 1, j + 1, k] * tx
    c01 = values[i, j, k + 1] * (1 - tx) + values[i + 1, j, k + 1] * tx
    c11 = values[i, j + 1, k + 1] * (1 - tx) + values[i + 1, j + 1, k + 1] * tx
    c0 = c00 * (1 - ty) + c10 * ty
    c1 = c01 * (1 - ty) + c11 * ty
    return c0 * (1 - tz) + c1 * tz - outside


@njit(cache=True, nogil=True)
def grid_lower_bound_mm(
    values: Float32Grid, origin: FloatArray, spacing: float, point: FloatArray
) -> float:
    """Certified lower bound of the field at ``point``: max over cell corners of v - |p - c|.

    A corner whose value is not above the running best cannot raise it (its distance
    term is >= 0), so its square root is skipped.  Points outside the grid are clamped
    onto it and lose their distance to it.
    """
    nx, ny, nz = values.shape
    inv = 1.0 / spacing
    fx = (point[0] - origin[0]) * inv
    fy = (point[1] - origin[1]) * inv
    fz = (point[2] - origin[2]) * inv
    qx = min(max(fx, 0.0), nx - 1.0)
    qy = min(max(fy, 0.0), ny - 1.0)
    qz = min(max(fz, 0.0), nz - 1.0)
    out2 = (fx - qx) ** 2 + (fy - qy) ** 2 + (fz - qz) ** 2
    i = min(int(qx), nx - 2)
    j = min(int(qy), ny - 2)
    k = min(int(qz), nz - 2)
    tx = qx - i
    ty = qy - j
    tz = qz - k
    x0 = tx * tx
    x1 = (1.0 - tx) * (1.0 - tx)
    y0 = ty * ty
    y1 = (1.0 - ty) * (1.0 - ty)
    z0 = tz * tz
    z1 = (1.0 - tz) * (1.0 - tz)
    best = values[i, j, k] - spacing * math.sqrt(x0 + y0 + z0)
    v = values[i, j, k + 1]
    if v > best:
        best = max(best, v - spacing * math.sqrt(x0 + y0 + z1))
    v = values[i, j + 1, k]
    if v > best:
        best = max(best, v - spacing * math.sqrt(x0 + y1 + z0))
    v = values[i, j + 1, k + 1]
    if v > best:
        best = max(best, v - spacing * math.sqrt(x0 + y1 + z1))
    v = values[i + 1, j, k]
    if v > best:
        best = max(best, v - spacing * math.sqrt(x1 + y0 + z0))
    v = values[i + 1, j, k + 1]
    if v > best:
        best = max(best, v - spacing * math.sqrt(x1 + y0 + z1))
    v = values[i + 1, j + 1, k]
    if v > best:
        best = max(best, v - spacing * math.sqrt(x1 + y1 + z0))
    v = values[i + 1, j + 1, k + 1]
    if v > best:
        best = max(best, v - spacing * math.sqrt(x1 + y1 + z1))
    if out2 > 0.0:
        best -= spacing * math.sqrt(out2)
    return best


@njit(cache=True, nogil=True)
def grid_clearance_mm(
    grid_values: Float32Grid, origin: FloatArray, spacing: float, point: FloatArray
) -> float:
    """Lower bound of the distance from ``point`` to the nearest obstacle (negative inside)."""
    return grid_lower_bound_mm(grid_values, origin, spacing, point)


@njit(cache=True, nogil=True)
def grid_boundary_depth_mm(
    grid_values: Float32Grid, origin: FloatArray, spacing: float, point: FloatArray
) -> float:
    """Lower bound of how deep ``point`` is inside the boundary (negative outside it)."""
    return grid_lower_bound_mm(grid_values, origin, spacing, point)


@njit(cache=True, nogil=True, inline="always")
def _pair_bound(lb_a: float, lb_b: float, length_mm: float) -> float:
    """Lower bound on a path piece of given length joining points with bounds lb_a, lb_b."""
    if lb_a - lb_b >= length_mm:
        return lb_a - length_mm
    if lb_b - lb_a >= length_mm:
        return lb_b - length_mm
    return 0.5 * (lb_a + lb_b - length_mm)


@njit(cache=True, nogil=True)
def _polyline_bound(
    values: Float32Grid,
    origin: FloatArray,
    spacing: float,
    points: FloatArray,
    step_mm: float,
    stop_below: float,
) -> float:
    """:func:`polyline_min_clearance`, returning early the first bound below ``stop_below``."""
    n = points.shape[0]
    p = np.empty(3)
    prev = grid_lower_bound_mm(values, origin, spacing, points[0])
    if prev < stop_below:
        return prev
    best = prev
    for s in range(n - 1):
        a = points[s]
        b = points[s + 1]
        seg = math.sqrt((b[0] - a[0]) ** 2 + (b[1] - a[1]) ** 2 + (b[2] - a[2]) ** 2)
        m = max(1, math.ceil(seg / (step_mm if step_mm > 0.0 else spacing)))
        piece = seg / m
        for q in range(1, m + 1):
            t = q / m
            for d in range(3):
                p[d] = a[d] + (b[d] - a[d]) * t
            cur = grid_lower_bound_mm(values, origin, spacing, p)
            bound = _pair_bound(prev, cur, piece)
            if bound < stop_below:
                return bound
            if bound < best:
                best = bound
            prev = cur
    return best


@njit(cache=True, nogil=True)
def polyline_min_clearance(
    values: Float32Grid,
    origin: FloatArray,
    spacing: float,
    points: FloatArray,
    step_mm: float,
) -> float:
    """Lower bound of the field over the whole continuous polyline (N, 3).

    Segments are sampled every <= ``step_mm`` (the grid spacing if ``step_mm <= 0``);
    between samples the Lipschitz bound of the two neighbours applies, so the result holds
    for every point of the polyline.
    """
    return _polyline_bound(values, origin, spacing, points, step_mm, -math.inf)


@njit(cache=True, nogil=True)
def polyline_clear(
    values: Float32Grid,
    origin: FloatArray,
    spacing: float,
    points: FloatArray,
    required_mm: float,
    step_mm: float,
) -> bool:
    """True if the field is certainly >= ``required_mm`` along the polyline (early exit)."""
    return not _polyline_bound(values, origin, spacing, points, step_mm, required_mm) < required_mm


@njit(cache=True, nogil=True)
def _arc_bound(
    values: Float32Grid,
    origin: FloatArray,
    spacing: float,
    start: FloatArray,
    tangent: FloatArray,
    bend: FloatArray,
    curvature_per_mm: float,
    length_mm: float,
    step_mm: float,
    stop_below: float,
) -> float:
    """:func:`arc_min_clearance`, returning early the first bound below ``stop_below``."""
    m = max(1, math.ceil(length_mm / (step_mm if step_mm > 0.0 else spacing)))
    piece = length_mm / m
    p = np.empty(3)
    prev = grid_lower_bound_mm(values, origin, spacing, start)
    if prev < stop_below:
        return prev
    best = prev
    for q in range(1, m + 1):
        arc_point(start, tangent, bend, curvature_per_mm, q * piece, p)
        cur = grid_lower_bound_mm(values, origin, spacing, p)
        bound = _pair_bound(prev, cur, piece)
        if bound < stop_below:
            return bound
        if bound < best:
            best = bound
        prev = cur
    return best


@njit(cache=True, nogil=True)
def arc_min_clearance(
    values: Float32Grid,
    origin: FloatArray,
    spacing: float,
    start: FloatArray,
    tangent: FloatArray,
    bend: FloatArray,
    curvature_per_mm: float,
    length_mm: float,
    step_mm: float,
) -> float:
    """Lower bound of the field over a constant-curvature arc (see ``kernels.arc_point``).

    Chord length <= arc length, so the Lipschitz argument uses the arc-length step.
    """
    return _arc_bound(
        values, origin, spacing, start, tangent, bend, curvature_per_mm, length_mm, step_mm,
        -math.inf,
    )  # fmt: skip


@njit(cache=True, nogil=True)
def arc_clear(
    values: Float32Grid,
    origin: FloatArray,
    spacing: float,
    start: FloatArray,
    tangent: FloatArray,
    bend: FloatArray,
    curvature_per_mm: float,
    length_mm: float,
    required_mm: float,
    step_mm: float,
) -> bool:
    """True if the field is certainly >= ``required_mm`` along the arc (early exit)."""
    bound = _arc_bound(
        values, origin, spacing, start, tangent, bend, curvature_per_mm, length_mm, step_mm,
        required_mm,
    )  # fmt: skip
    return not bound < required_mm


# --------------------------------------------------------------------------------------
# the grid object


@dataclass(frozen=True, eq=False)
class DistanceGrid:
    """Signed-distance fields on one regular grid; node (i, j, k) is origin + h*(i, j, k)."""

    origin_mm: FloatArray
    spacing_mm: float
    obstacle_mm: Float32Grid
    boundary_mm: Float32Grid | None
    structure_mm: Mapping[str, Float32Grid]
    band_mm: float
    content_hash: str
    obstacle_names: tuple[str, ...]
    boundary_names: tuple[str, ...]
    build_seconds: float = 0.0
    notes: tuple[str, ...] = field(default=())

    @property
    def shape(self) -> tuple[int, int, int]:
        s = self.obstacle_mm.shape
        return (int(s[0]), int(s[1]), int(s[2]))

    @property
    def max_error_mm(self) -> float:
        """Bound with ``trilinear_lookup(p) - max_error_mm <= true(p)`` everywhere."""
        return self.spacing_mm * SQRT3_HALF

    @property
    def bounds_mm(self) -> Bounds:
        hi = self.origin_mm + self.spacing_mm * (np.asarray(self.shape) - 1)
        o = self.origin_mm
        return (
            (float(o[0]), float(o[1]), float(o[2])),
            (float(hi[0]), float(hi[1]), float(hi[2])),
        )

    def obstacle_fields(self, *, excluding: Sequence[str] = ()) -> list[Float32Grid]:
        """Obstacle fields to check: the merged one plus every kept-apart structure not excluded."""
        fields = [self.obstacle_mm]
        fields.extend(v for k, v in self.structure_mm.items() if k not in excluding)
        return fields

    def clearance_mm(self, points: FloatArray) -> FloatArray:
        """Lower bound of the obstacle distance at each point (all obstacle fields)."""
        pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
        out = np.full(len(pts), np.inf)
        for values in self.obstacle_fields():
            out = np.minimum(out, _lower_bounds(values, self.origin_mm, self.spacing_mm, pts))
        return out

    def boundary_depth_mm(self, points: FloatArray) -> FloatArray:
        """Lower bound of the depth inside the boundary at each point (+inf if none)."""
        pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
        if self.boundary_mm is None:
            return np.full(len(pts), np.inf)
        return _lower_bounds(self.boundary_mm, self.origin_mm, self.spacing_mm, pts)

    @property
    def nbytes(self) -> int:
        total = self.obstacle_mm.nbytes + sum(v.nbytes for v in self.structure_mm.values())
        return total + (self.boundary_mm.nbytes if self.boundary_mm is not None else 0)


@njit(cache=True, nogil=True, parallel=True)
def _lower_bounds(
    values: Float32Grid, origin: FloatArray, spacing: float, points: FloatArray
) -> FloatArray:
    out = np.empty(points.shape[0])
    for i in prange(points.shape[0]):
        out[i] = grid_lower_bound_mm(values, origin, spacing, points[i])
    return out


@njit(cache=True, nogil=True, parallel=True)
def trilinear_many(
    values: Float32Grid, origin: FloatArray, spacing: float, points: FloatArray
) -> FloatArray:
    """Vectorised ``trilinear_lookup`` (error measurement, diagnostics)."""
    out = np.empty(points.shape[0])
    for i in prange(points.shape[0]):
        out[i] = trilinear_lookup(values, origin, spacing, points[i])
    return out


def lower_bounds_many(
    values: Float32Grid, origin: FloatArray, spacing: float, points: FloatArray
) -> FloatArray:
    """Vectorised ``grid_lower_bound_mm``."""
    return _lower_bounds(values, origin, spacing, np.ascontiguousarray(points, dtype=np.float64))


# --------------------------------------------------------------------------------------
# building


def _grid_geometry(bounds_mm: Bounds, spacing_mm: float) -> tuple[FloatArray, tuple[int, int, int]]:
    lo = np.asarray(bounds_mm[0], dtype=np.float64)
    hi = np.asarray(bounds_mm[1], dtype=np.float64)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi > lo)):
        raise ValueError("grid bounds must be finite with max > min on every axis")
    if not (math.isfinite(spacing_mm) and spacing_mm > 0):
        raise ValueError("spacing_mm must be a positive number")
    counts = np.ceil((hi - lo) / spacing_mm - 1e-9).astype(np.int64) + 1
    counts = np.maximum(counts, 2)
    if int(np.prod(counts)) > 400_000_000:
        raise ValueError(
            f"grid of {counts.tolist()} nodes is too large; use a coarser spacing or smaller bounds"
        )
    return lo, (int(counts[0]), int(counts[1]), int(counts[2]))


def signed_field(
    triangles: FloatArray,
    closed_triangles: FloatArray,
    origin: FloatArray,
    spacing_mm: float,
    shape: tuple[int, int, int],
    *,
    band_mm: float,
    positive_inside: bool,
) -> Float32Grid:
    """One rounded-down signed field for a triangle set (see module docstring).

    ``triangles`` (M, 3, 3) give the distance; ``closed_triangles`` (subset, outward wound)
    give the inside.  ``positive_inside`` picks the sign convention (boundary vs obstacle).
    """
    h = float(spacing_mm)
    reach = band_mm + h * SQRT3_HALF
    nx, ny, nz = shape
    band2 = np.full(shape, _INF32, dtype=np.float32)
    if len(triangles):
        _band_dist2(triangles, origin, h, nx, ny, nz, reach, band2)
    votes = np.zeros(shape, dtype=np.uint8)
    if len(closed_triangles):
        delta = np.empty(shape, dtype=np.int16)
        shp = np.asarray(shape, dtype=np.int64)
        for axis in range(3):
            delta.fill(0)
            _crossings(closed_triangles, origin, h, shp, axis, delta)
            _accumulate_votes(delta, axis, votes)
        del delta
    edt2 = np.where(band2 < np.float32(1e29), np.float32(0.0), _INF32)
    for axis in range(3):
        _edt_axis(edt2, axis)
    hi = origin + h * (np.asarray(shape) - 1)
    cap_by_box = bool(
        len(triangles)
        and (
            np.any(triangles.reshape(-1, 3).min(axis=0) < origin)
            or np.any(triangles.reshape(-1, 3).max(axis=0) > hi)
        )
    )
    out = band2  # reuse the buffer: each node is read before it is written
    _compose_field(band2, edt2, votes, positive_inside, band_mm, reach, h, cap_by_box, out)
    return out


def _as_parts(anatomy_or_structures: Anatomy | Sequence[Structure]) -> tuple[str, list[Part]]:
    if isinstance(anatomy_or_structures, Anatomy):
        return anatomy_or_structures.content_hash, anatomy_or_structures.parts()
    anatomy = Anatomy.from_structures(anatomy_or_structures)
    return anatomy.content_hash, anatomy.parts()


def _stack(parts: Sequence[Part]) -> FloatArray:
    if not parts:
        return np.zeros((0, 3, 3), dtype=np.float64)
    return np.ascontiguousarray(np.concatenate([p.triangles for p in parts]), dtype=np.float64)


def _stack_insides(parts: Sequence[Part]) -> FloatArray:
    """Triangles that bound the parts' insides, each closed surface once."""
    surfaces = enclosing_surfaces(parts)
    if not surfaces:
        return np.zeros((0, 3, 3), dtype=np.float64)
    return np.ascontiguousarray(np.concatenate(surfaces), dtype=np.float64)


def default_bounds(
    anatomy_or_structures: Anatomy | Sequence[Structure], padding_mm: float = DEFAULT_PADDING_MM
) -> Bounds:
    """Union of the obstacle and boundary bounds, padded (tissue regions add no geometry)."""
    given = (
        anatomy_or_structures.structures
        if isinstance(anatomy_or_structures, Anatomy)
        else anatomy_or_structures
    )
    structures = [s for s in given if s.role in GEOMETRY_ROLES] or list(given)
    lo = np.min([s.bounds_mm[0] for s in structures], axis=0) - padding_mm
    hi = np.max([s.bounds_mm[1] for s in structures], axis=0) + padding_mm
    return (
        (float(lo[0]), float(lo[1]), float(lo[2])),
        (float(hi[0]), float(hi[1]), float(hi[2])),
    )


def build_distance_grid(
    anatomy_or_meshes: Anatomy | Sequence[Structure],
    *,
    bounds_mm: Bounds | None = None,
    spacing_mm: float,
    band_mm: float = DEFAULT_BAND_MM,
    separate_structures: Sequence[str] = (),
) -> DistanceGrid:
    """Build the obstacle / boundary (/ kept-apart structure) fields of an anatomy.

    ``band_mm`` is the exact band: values there are exact up to float32 rounding, so the
    planner's clearance threshold (needle radius + clearance) should lie inside it.
    ``separate_structures`` names structures (or label parts) kept in their own field,
    e.g. a transbronchial entry structure that is exempt near the start.
    """
    if not (math.isfinite(band_mm) and band_mm > 0):
        raise ValueError("band_mm must be a positive number")
    started = time.perf_counter()
    content_hash, parts = _as_parts(anatomy_or_meshes)
    if bounds_mm is None:
        bounds_mm = default_bounds(anatomy_or_meshes)
    origin, shape = _grid_geometry(bounds_mm, spacing_mm)
    separate = set(separate_structures)
    known = {p.name for p in parts} | {p.structure for p in parts}
    missing = sorted(separate - known)
    if missing:
        raise ValueError(f"unknown structure(s) to keep apart: {missing}")

    def kept_apart(p: Part) -> bool:
        return p.name in separate or p.structure in separate

    obstacles = [p for p in parts if p.role == "obstacle" and not kept_apart(p)]
    boundaries = [p for p in parts if p.role == "boundary"]
    notes: list[str] = []
    open_names = [p.name for p in obstacles if not p.closed]
    if open_names:
        notes.append(f"open obstacle surfaces (distance only, no inside): {open_names}")
    obstacle_field = signed_field(
        _stack(obstacles),
        _stack_insides(obstacles),
        origin,
        spacing_mm,
        shape,
        band_mm=band_mm,
        positive_inside=False,
    )
    boundary_field = None
    if boundaries:
        tris = _stack(boundaries)
        boundary_field = signed_field(
            tris, tris, origin, spacing_mm, shape, band_mm=band_mm, positive_inside=True
        )
    structure_fields: dict[str, Float32Grid] = {}
    for name in sorted(separate):
        chosen = [
            p for p in parts if p.role == "obstacle" and (p.name == name or p.structure == name)
        ]
        if not chosen:
            continue
        structure_fields[name] = signed_field(
            _stack(chosen),
            _stack_insides(chosen),
            origin,
            spacing_mm,
            shape,
            band_mm=band_mm,
            positive_inside=False,
        )
    return DistanceGrid(
        origin_mm=origin,
        spacing_mm=float(spacing_mm),
        obstacle_mm=obstacle_field,
        boundary_mm=boundary_field,
        structure_mm=structure_fields,
        band_mm=float(band_mm),
        content_hash=content_hash,
        obstacle_names=tuple(p.name for p in obstacles),
        boundary_names=tuple(p.name for p in boundaries),
        build_seconds=time.perf_counter() - started,
        notes=tuple(notes),
    )


def warm_up() -> float:
    """Compile (or load from numba's cache) every anatomy kernel on a tiny problem.

    Call at worker start so no job pays JIT time; returns the seconds it took.
    """
    from services.anatomy import kernels

    started = time.perf_counter()
    s = 5.0
    verts = np.array(
        [[0, 0, 0], [s, 0, 0], [s, s, 0], [0, s, 0], [0, 0, s], [s, 0, s], [s, s, s], [0, s, s]],
        dtype=np.float64,
    )
    faces = np.array(
        [[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
         [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]],
        dtype=np.int64,
    )  # fmt: skip
    tris = np.ascontiguousarray(verts[faces])
    origin = np.full(3, -2.0)
    shape = (6, 6, 6)
    values = signed_field(tris, tris, origin, 2.0, shape, band_mm=2.0, positive_inside=False)
    pts = np.array([[1.0, 1.0, 1.0], [9.0, 2.0, 3.0]])
    t = np.array([1.0, 0.0, 0.0])
    b = np.array([0.0, 1.0, 0.0])
    trilinear_many(values, origin, 2.0, pts)
    lower_bounds_many(values, origin, 2.0, pts)
    grid_clearance_mm(values, origin, 2.0, pts[0])
    grid_boundary_depth_mm(values, origin, 2.0, pts[0])
    polyline_min_clearance(values, origin, 2.0, pts, 0.5)
    polyline_clear(values, origin, 2.0, pts, 1.0, 0.5)
    arc_min_clearance(values, origin, 2.0, pts[1], t, b, 0.02, 3.0, 0.5)
    arc_clear(values, origin, 2.0, pts[1], t, b, 0.02, 3.0, 1.0, 0.5)
    centres = np.array([[0.0, 0.0, 0.0]])
    radii = np.array([1.0])
    kernels.spheres_point_clearance(centres, radii, pts[0])
    kernels.spheres_segment_clearance(centres, radii, pts[0], pts[1])
    kernels.spheres_polyline_min_clearance(centres, radii, pts)
    kernels.spheres_arc_min_clearance(centres, radii, pts[1], t, b, 0.02, 3.0)
    kernels.winding_number(tris, pts[0])
    kernels.winding_numbers(tris, pts)
    return time.perf_counter() - started
