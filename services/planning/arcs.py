"""Constant-curvature arc geometry (docs/science.md, "The ALG: backward RG-RRT").

An arc is (p, t, n, k, L): start point p, unit start tangent t, unit bend direction n
(perpendicular to t, toward the centre of curvature; zero vector when k = 0), curvature
k >= 0 and length L. Points: p + t sin(ks)/k + n (1 - cos ks)/k, written with
sin(ks/2)^2 so that tiny curvatures lose no precision and k = 0 is the straight line.

From a position p with unit tangent t the circle tangent to t through x has curvature
k = 2 sin(phi)/|x - p| (phi = angle between t and x - p) and arc length 2 phi/k; x is
reachable by one forward arc iff k <= kappa_max and phi < pi/2.

All kernels are numba ``njit`` functions on float64 scalars / length-3 arrays, usable from
the planner's compiled loop; the ``*_py`` helpers wrap them for Python callers and tests.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

__all__ = [
    "ArcToPoint",
    "arc_frame_at",
    "arc_point_distance",
    "arc_point_distance_py",
    "arc_to_point",
    "arc_to_point_py",
    "end_bend_direction",
    "end_tangent",
    "end_tangent_of_chord",
    "is_reachable",
    "perpendicular_frame",
    "sample_arc",
]

_TINY = 1e-300
_STRAIGHT_REL = 1e-12
"""Offsets from the tangent line below this share of the distance are rounding noise."""


@njit(cache=True, nogil=True, fastmath=False)
def arc_to_point(
    px: float,
    py: float,
    pz: float,
    tx: float,
    ty: float,
    tz: float,
    xx: float,
    xy: float,
    xz: float,
) -> tuple[float, float, float, float, float, float, float]:
    """Arc from (p, t) through x: (k, length, phi, nx, ny, nz, dist).

    ``dist`` = |x - p|; phi in [0, pi]; n is the unit bend direction (zero if x lies on the
    tangent line, to within ``_STRAIGHT_REL * dist``). For x == p returns k = inf, length 0.
    Reachability is decided by the caller (:func:`is_reachable`) so the same numbers serve
    every test.
    """
    dx = xx - px
    dy = xy - py
    dz = xz - pz
    dist2 = dx * dx + dy * dy + dz * dz
    if dist2 <= _TINY:
        return math.inf, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    dist = math.sqrt(dist2)
    along = dx * tx + dy * ty + dz * tz
    ox = dx - along * tx
    oy = dy - along * ty
    oz = dz - along * tz
    perp = math.sqrt(ox * ox + oy * oy + oz * oz)
    if perp <= _STRAIGHT_REL * dist:
        # on the tangent line up to rounding: o is then rounding noise, not a bend direction
        # (seen: a polished chain whose first waypoint lies exactly ahead of a free tip)
        perp = 0.0
    phi = math.atan2(perp, along)
    k = 2.0 * perp / dist2
    if perp > 0.0:
        length = dist * (phi / (perp / dist))  # = 2 phi / k, stable as phi -> 0
        inv = 1.0 / perp
        return k, length, phi, ox * inv, oy * inv, oz * inv, dist
    if along > 0.0:
        return 0.0, dist, 0.0, 0.0, 0.0, 0.0, dist
    # x straight behind p: a half circle in any plane; no unique bend direction
    return math.inf, math.inf, math.pi, 0.0, 0.0, 0.0, dist


@njit(cache=True, nogil=True, inline="always")
def perpendicular_frame(
    ax: float, ay: float, az: float
) -> tuple[float, float, float, float, float, float]:
    """Unit e2, e3 with (a, e2, e3) right-handed, for unit a; deterministic in a.

    e2 = a x h normalised, e3 = a x e2, with helper axis h = x, or y when a is within
    ~26 degrees of x. Callers that must keep a frame built from z first (then x) pass the
    components relabelled (z, x, y) and read the results back in that order: the same
    operations on relabelled numbers, so that frame is reproduced bit for bit.
    """
    if abs(ax) < 0.9:
        hx, hy, hz = 1.0, 0.0, 0.0
    else:
        hx, hy, hz = 0.0, 1.0, 0.0
    e2x = ay * hz - az * hy
    e2y = az * hx - ax * hz
    e2z = ax * hy - ay * hx
    inv = 1.0 / math.sqrt(e2x * e2x + e2y * e2y + e2z * e2z)
    e2x *= inv
    e2y *= inv
    e2z *= inv
    e3x = ay * e2z - az * e2y
    e3y = az * e2x - ax * e2z
    e3z = ax * e2y - ay * e2x
    return e2x, e2y, e2z, e3x, e3y, e3z


@njit(cache=True, nogil=True)
def is_reachable(k: float, phi: float, kappa_max: float) -> bool:
    """One forward arc of curvature <= kappa_max reaches the point (phi < pi/2)."""
    return phi < 0.5 * math.pi and k <= kappa_max


@njit(cache=True, nogil=True)
def end_tangent_of_chord(
    tx: float, ty: float, tz: float, dx: float, dy: float, dz: float
) -> tuple[float, float, float]:
    """Tangent at the end of the arc with start tangent t and chord d: t reflected about d."""
    d2 = dx * dx + dy * dy + dz * dz
    c = 2.0 * (tx * dx + ty * dy + tz * dz) / d2
    ex = c * dx - tx
    ey = c * dy - ty
    ez = c * dz - tz
    inv = 1.0 / math.sqrt(ex * ex + ey * ey + ez * ez)
    return ex * inv, ey * inv, ez * inv


@njit(cache=True, nogil=True)
def end_tangent(
    tx: float,
    ty: float,
    tz: float,
    nx: float,
    ny: float,
    nz: float,
    theta: float,
) -> tuple[float, float, float]:
    """Tangent after turning by theta = k L: t cos(theta) + n sin(theta)."""
    c = math.cos(theta)
    s = math.sin(theta)
    return tx * c + nx * s, ty * c + ny * s, tz * c + nz * s


@njit(cache=True, nogil=True)
def end_bend_direction(
    tx: float,
    ty: float,
    tz: float,
    nx: float,
    ny: float,
    nz: float,
    theta: float,
) -> tuple[float, float, float]:
    """Bend direction after turning by theta = k L: n cos(theta) - t sin(theta)."""
    c = math.cos(theta)
    s = math.sin(theta)
    return nx * c - tx * s, ny * c - ty * s, nz * c - tz * s


@njit(cache=True, nogil=True)
def _offsets(k: float, s: float) -> tuple[float, float]:
    """(sin(ks)/k, (1 - cos ks)/k) without cancellation; (s, 0) for k = 0."""
    if k == 0.0:
        return s, 0.0
    h = 0.5 * k * s
    sh = math.sin(h)
    return math.sin(k * s) / k, 2.0 * sh * sh / k


@njit(cache=True, nogil=True)
def arc_frame_at(
    p: np.ndarray,
    t: np.ndarray,
    n: np.ndarray,
    k: float,
    s: float,
    out_p: np.ndarray,
    out_t: np.ndarray,
) -> None:
    """Point and unit tangent at arc length s, written into out_p, out_t."""
    a, b = _offsets(k, s)
    c = math.cos(k * s)
    sn = math.sin(k * s)
    for i in range(3):
        out_p[i] = p[i] + t[i] * a + n[i] * b
        out_t[i] = t[i] * c + n[i] * sn


@njit(cache=True, nogil=True)
def sample_arc(
    p: np.ndarray, t: np.ndarray, n: np.ndarray, k: float, length: float, max_spacing: float
) -> np.ndarray:
    """Points along the arc, both ends included, consecutive arc-length spacing <= max_spacing."""
    m = max(1, math.ceil(length / max_spacing))
    out = np.empty((m + 1, 3))
    for j in range(m + 1):
        s = length * j / m
        a, b = _offsets(k, s)
        for i in range(3):
            out[j, i] = p[i] + t[i] * a + n[i] * b
    return out


@njit(cache=True, nogil=True)
def arc_point_distance(
    px: float,
    py: float,
    pz: float,
    tx: float,
    ty: float,
    tz: float,
    nx: float,
    ny: float,
    nz: float,
    k: float,
    length: float,
    cx: float,
    cy: float,
    cz: float,
) -> float:
    """Exact distance from point c to the arc (closed form, stable for k -> 0).

    Along the arc |c - q(s)|^2 = const - 2 rho R cos(ks - theta_c), so the minimum over
    s in [0, L] is at theta_c = atan2(k v.t, 1 - k v.n) if that lies on the arc, else at
    the nearer endpoint (both endpoints are evaluated; taking the min is always correct).
    """
    vx = cx - px
    vy = cy - py
    vz = cz - pz
    vt = vx * tx + vy * ty + vz * tz
    vn = vx * nx + vy * ny + vz * nz
    v2 = vx * vx + vy * vy + vz * vz
    best = math.inf
    if k == 0.0:
        s_star = min(max(vt, 0.0), length)
        d2 = v2 - 2.0 * vt * s_star + s_star * s_star
        return math.sqrt(max(d2, 0.0))
    theta_c = math.atan2(k * vt, 1.0 - k * vn)
    theta_end = k * length
    # candidates: interior stationary point (if on the arc), and both endpoints
    for j in range(3):
        if j == 0:
            if theta_c < 0.0 or theta_c > theta_end:
                continue
            s = theta_c / k
        elif j == 1:
            s = 0.0
        else:
            s = length
        a, b = _offsets(k, s)
        # |v - (a t + b n)|^2 = v2 - 2 a vt - 2 b vn + a^2 + b^2  (t, n orthonormal)
        d2 = v2 - 2.0 * a * vt - 2.0 * b * vn + a * a + b * b
        if d2 < best:
            best = d2
    return math.sqrt(max(best, 0.0))


class ArcToPoint(NamedTuple):
    curvature_per_mm: float
    length_mm: float
    phi_rad: float
    bend_direction: np.ndarray
    distance_mm: float


def arc_to_point_py(p: np.ndarray, t: np.ndarray, x: np.ndarray) -> ArcToPoint:
    """Python wrapper of :func:`arc_to_point` (t must be a unit vector)."""
    k, length, phi, nx, ny, nz, dist = arc_to_point(
        float(p[0]), float(p[1]), float(p[2]), float(t[0]), float(t[1]), float(t[2]),
        float(x[0]), float(x[1]), float(x[2]),
    )  # fmt: skip
    return ArcToPoint(k, length, phi, np.array([nx, ny, nz]), dist)


def arc_point_distance_py(
    p: np.ndarray, t: np.ndarray, n: np.ndarray, k: float, length: float, c: np.ndarray
) -> float:
    """Python wrapper of :func:`arc_point_distance`."""
    return float(
        arc_point_distance(
            float(p[0]), float(p[1]), float(p[2]), float(t[0]), float(t[1]), float(t[2]),
            float(n[0]), float(n[1]), float(n[2]), float(k), float(length),
            float(c[0]), float(c[1]), float(c[2]),
        )
    )  # fmt: skip
