"""Backward reachability-guided RRT (RG-RRT) with a bottleneck-cost bound, compiled with numba.

The tree is rooted at the target pose and grows toward the insertion site (docs/science.md):
each new edge is a *proximal* segment of the eventual insertion, so the force-model chain
state of a new node follows from its parent's in O(1) (``extend_chain_state``). The path
found is reversed into an insertion plan base -> tip.

Direction conventions. Every node stores ``u`` = the *backward* direction (pointing from the
tip toward the base, i.e. minus the needle's forward tangent). An edge from node q toward a
point x is the arc leaving q along ``u_q`` and reaching x; the forward segment of the plan is
the same arc traversed from x to q. The node at x stores the forward segment's data: its
curvature, length and forward bend direction (toward the centre of curvature).

Storage is struct-of-arrays in one float64 matrix ``F[row, node]`` so the nearest-reachable
scan streams contiguous rows. Python (``services.planning.anytime``) owns the arrays, calls
:func:`grow` in short batches (so callbacks, cancellation and the time limit stay responsive)
and reallocates when the tree is full.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from services.forcemodel.kernels import extend_chain_state
from services.planning.arcs import (
    _offsets,
    arc_point_distance,
    arc_to_point,
    end_bend_direction,
    end_tangent,
    perpendicular_frame,
)
from services.planning.collision import MeshArrays, mesh_arc_clear
from services.planning.rng import normal, uniform

# ---- rows of F
PX, PY, PZ = 0, 1, 2
UX, UY, UZ = 3, 4, 5  # backward unit direction at the node (= - forward tangent)
PLEN = 6  # path length node -> root (tip)
COST = 7  # objective value of the path node -> root (peak force or length)
CH_NROT, CH_NNOROT, CH_SROT, CH_SNOROT, CH_PEAK = 8, 9, 10, 11, 12
EK = 13  # curvature of the forward segment node -> parent
EL = 14  # its length
ENX, ENY, ENZ = 15, 16, 17  # its forward bend direction at the node (zero if straight)
N_ROWS = 18

WS_TOL_MM = 1e-9

# ---- problem scalars (prm)
P_KMAX = 0
P_MAX_LEN = 1
P_CMAX = 2
P_OBJECTIVE = 3  # 0 force, 1 length
P_GOAL_BIAS = 4
P_MAX_STEP = 5  # 0: extend to the sample
P_WLO = 6  # 6, 7, 8
P_WHI = 9  # 9, 10, 11
P_HAS_DIR = 12
P_DIR = 13  # 13, 14, 15 insertion direction (forward)
P_COS_MAX = 16
P_ROOT_FREE = 17  # 1: target heading free (root edges are straight in any direction)
P_GOAL_RADIUS = 18  # radius of the near-entry sampling ball used by half the goal samples
P_INFORMED = 19  # 1: sample the ellipsoid |x-root| + |x-e| <= c_max (length objective)
P_MIN_EDGE = 20  # shortest edge added (mm)
P_LB_ENTRIES = 21  # 1: use min_e |x - e| as an admissible completion bound
P_POSE_CONNECT = 22  # 1: also join nodes to the insertion pose by two arcs (see pose_connect)
P_EXACT_DIR = 23  # 1: the insertion tangent must equal the direction (max_angle_deg = 0)
P_PARENT_RADIUS = 24  # choose-parent radius (mm) once a cost bound exists; 0 = off
P_CELL = 25  # cell size (mm) of the node grid used for neighbour queries in large trees
P_GUIDE_BIAS = 26  # fraction of samples drawn near the best plan so far (after the first one)
P_GUIDE_SIGMA = 27  # their spread (mm, per axis)
N_PRM = 32

EXACT_DIR_TOL = 5e-10
"""An exact insertion pose is met when the plan's first tangent is within this many radians
of the direction: half the 1e-9 the certifier allows, so that rounding in the path's
reconstruction never turns an accepted connection into a refused plan."""
POSE_CONNECT_MAX_DEG = 10.0
"""Direction cones up to this half-angle (and the exact pose) also try two-arc connections
to the insertion pose: a single arc from a node meets a narrow cone only by chance, a wide
one often enough that the extra collision checks would cost more than they find."""
POSE_CONNECT_ENTRY_SAMPLE = 16
"""With more insertion candidates than this, a two-arc connection considers this many drawn
at random (each costs one biarc construction per new node)."""
POSE_CONNECT_TRIES = 4
"""Collision-checked two-arc connections per node, cheapest first."""
POSE_RATIOS = (1.0, 4.0, 0.25, 16.0, 0.0625)
"""Biarc shapes tried per node and entry (second arc's share over the first's, see
:func:`biarc_junction`); the cheapest admissible one is kept. Near-optimal plans from a fixed
pose turn first and then run nearly straight, which only the lopsided shapes can follow."""

GRID_MIN_NODES = 1500
"""Below this tree size a linear scan beats walking grid cells (the same node up to float32
rounding of the distances)."""
LINEAR_SCAN_SHARE = 0.1
"""Grid queries visiting more than this share of the nodes: scan linearly instead. A node
visited through the cell lists costs ~11 ns, one of the float32 linear scan ~0.6 ns (measured
inside grow() on saved 10,000-node trees), so node for node the grid pays only below ~1/18;
end to end 0.05 and 0.1 measured the same (bench/random_spheres.py, 20 environments, 5 s:
length-planner median per run 220k vs 241k iterations/s), so 0.1 stays."""
GRID_PROBE_EVERY = 128  # while scanning linearly, every this-many-th query re-probes the grid

OBJ_FORCE = 0.0
OBJ_LENGTH = 1.0

# ---- grow() status
ST_BUDGET = 0
ST_SOLUTION = 1
ST_FULL = 2


@njit(cache=True, nogil=True)
def arc_free(
    px: float,
    py: float,
    pz: float,
    ux: float,
    uy: float,
    uz: float,
    nx: float,
    ny: float,
    nz: float,
    k: float,
    length: float,
    ex: float,
    ey: float,
    ez: float,
    s_from_entry_at_end: float,
    spheres: np.ndarray,
    mesh: MeshArrays,
    prm: np.ndarray,
) -> bool:
    """True if the backward arc (p, u, n, k, L) ending at e keeps clearance everywhere.

    Spheres: exact arc-point distance against (radius + required distance), after a bounding
    sphere cull (an arc with central angle <= pi lies in the ball on its chord). Meshes:
    sphere tracing on conservative grids, exact near the surfaces. Workspace: the chord ball
    or samples every 2 mm.
    ``s_from_entry_at_end``: arc length from the entry to e (the arc's end), used for the
    entry-structure exemption; the arc's start is then at s_from_entry_at_end + length.
    """
    mx = 0.5 * (px + ex)
    my = 0.5 * (py + ey)
    mz = 0.5 * (pz + ez)
    hx = ex - px
    hy = ey - py
    hz = ez - pz
    half = 0.5 * math.sqrt(hx * hx + hy * hy + hz * hz)
    # workspace
    lo0 = prm[P_WLO]
    lo1 = prm[P_WLO + 1]
    lo2 = prm[P_WLO + 2]
    hi0 = prm[P_WHI]
    hi1 = prm[P_WHI + 1]
    hi2 = prm[P_WHI + 2]
    if not (
        mx - half >= lo0
        and my - half >= lo1
        and mz - half >= lo2
        and mx + half <= hi0
        and my + half <= hi1
        and mz + half <= hi2
    ):
        m = max(1, math.ceil(length / 2.0))
        for j in range(m + 1):
            s = length * j / m
            a, b = _offsets(k, s)
            qx = px + ux * a + nx * b
            qy = py + uy * a + ny * b
            qz = pz + uz * a + nz * b
            # rounding tolerance: an insertion point on the workspace boundary is inside
            if (
                qx < lo0 - WS_TOL_MM
                or qy < lo1 - WS_TOL_MM
                or qz < lo2 - WS_TOL_MM
                or qx > hi0 + WS_TOL_MM
                or qy > hi1 + WS_TOL_MM
                or qz > hi2 + WS_TOL_MM
            ):
                return False
    # spheres
    for i in range(spheres.shape[0]):
        cx = spheres[i, 0]
        cy = spheres[i, 1]
        cz = spheres[i, 2]
        r = spheres[i, 3]
        dx = cx - mx
        dy = cy - my
        dz = cz - mz
        lim = r + half
        if dx * dx + dy * dy + dz * dz > lim * lim:
            continue
        d = arc_point_distance(px, py, pz, ux, uy, uz, nx, ny, nz, k, length, cx, cy, cz)
        if d < r:
            return False
    # meshes: sphere tracing, grid first and exact near the surfaces (services.planning.collision)
    if mesh.meta.shape[0] == 0:
        return True
    return mesh_arc_clear(mesh, px, py, pz, ux, uy, uz, nx, ny, nz, k, length, s_from_entry_at_end)


@njit(cache=True, nogil=True)
def _sample(
    rng: np.ndarray,
    prm: np.ndarray,
    entries: np.ndarray,
    root: np.ndarray,
    out: np.ndarray,
    guide: np.ndarray,
) -> int:
    """Draw a tip position into ``out``; returns the entry index for exact goal samples, -1
    for a near-entry goal sample or an ordinary one. ``guide`` (points of the best plan so
    far, possibly empty) attracts a fraction of the samples: the search keeps refining
    around the incumbent while the rest of the samples keep exploring."""
    gb = prm[P_GOAL_BIAS]
    ne = entries.shape[0]
    ng = guide.shape[0]
    if ng > 0 and uniform(rng) < prm[P_GUIDE_BIAS]:
        g = min(ng - 1, int(uniform(rng) * ng))
        sg = prm[P_GUIDE_SIGMA]
        out[0] = guide[g, 0] + sg * normal(rng)
        out[1] = guide[g, 1] + sg * normal(rng)
        out[2] = guide[g, 2] + sg * normal(rng)
        return -1
    if gb > 0.0 and uniform(rng) < gb:
        e = min(ne - 1, int(uniform(rng) * ne))
        if uniform(rng) < 0.5:
            out[0] = entries[e, 0]
            out[1] = entries[e, 1]
            out[2] = entries[e, 2]
            return e
        r = prm[P_GOAL_RADIUS]
        out[0] = entries[e, 0] + r * normal(rng)
        out[1] = entries[e, 1] + r * normal(rng)
        out[2] = entries[e, 2] + r * normal(rng)
        return -1
    c = prm[P_CMAX]
    if prm[P_INFORMED] != 0.0 and math.isfinite(c):
        # prolate spheroid with foci root and a random entry, sum of focal distances c
        e = min(ne - 1, int(uniform(rng) * ne))
        fx = entries[e, 0] - root[0]
        fy = entries[e, 1] - root[1]
        fz = entries[e, 2] - root[2]
        dfoc = math.sqrt(fx * fx + fy * fy + fz * fz)
        if c > dfoc and dfoc > 0.0:
            a = 0.5 * c
            b = 0.5 * math.sqrt(c * c - dfoc * dfoc)
            # orthonormal frame with e1 along the focal axis
            e1x = fx / dfoc
            e1y = fy / dfoc
            e1z = fz / dfoc
            e2x, e2y, e2z, e3x, e3y, e3z = perpendicular_frame(e1x, e1y, e1z)
            for _ in range(64):
                bx = 2.0 * uniform(rng) - 1.0
                by = 2.0 * uniform(rng) - 1.0
                bz = 2.0 * uniform(rng) - 1.0
                if bx * bx + by * by + bz * bz <= 1.0:
                    break
            cx = 0.5 * (root[0] + entries[e, 0])
            cy = 0.5 * (root[1] + entries[e, 1])
            cz = 0.5 * (root[2] + entries[e, 2])
            out[0] = cx + a * bx * e1x + b * by * e2x + b * bz * e3x
            out[1] = cy + a * bx * e1y + b * by * e2y + b * bz * e3y
            out[2] = cz + a * bx * e1z + b * by * e2z + b * bz * e3z
            return -1
    for i in range(3):
        lo = prm[P_WLO + i]
        out[i] = lo + (prm[P_WHI + i] - lo) * uniform(rng)
    return -1


@njit(cache=True, nogil=True)
def _entry_bound(prm: np.ndarray, entries: np.ndarray, x: float, y: float, z: float) -> float:
    """Admissible lower bound on the remaining length from x to an entry (0 if disabled)."""
    if prm[P_LB_ENTRIES] == 0.0:
        return 0.0
    best = math.inf
    for e in range(entries.shape[0]):
        dx = entries[e, 0] - x
        dy = entries[e, 1] - y
        dz = entries[e, 2] - z
        d2 = dx * dx + dy * dy + dz * dz
        if d2 < best:
            best = d2
    return math.sqrt(best)


@njit(cache=True, nogil=True)
def _cell_of(
    prm: np.ndarray, dims: np.ndarray, x: float, y: float, z: float
) -> tuple[int, int, int]:
    """Cell of the point's projection onto the workspace box (nodes all lie in it)."""
    c = prm[P_CELL]
    ix = min(dims[0] - 1, max(0, int((x - prm[P_WLO]) / c)))
    iy = min(dims[1] - 1, max(0, int((y - prm[P_WLO + 1]) / c)))
    iz = min(dims[2] - 1, max(0, int((z - prm[P_WLO + 2]) / c)))
    return ix, iy, iz


@njit(cache=True, nogil=True)
def grid_insert(
    F: np.ndarray, j: int, prm: np.ndarray, dims: np.ndarray, head: np.ndarray, nxt: np.ndarray
) -> None:
    ix, iy, iz = _cell_of(prm, dims, F[PX, j], F[PY, j], F[PZ, j])
    cell = (ix * dims[1] + iy) * dims[2] + iz
    nxt[j] = head[cell]
    head[cell] = j


@njit(cache=True, nogil=True)
def grid_rebuild(
    F: np.ndarray, n: int, prm: np.ndarray, dims: np.ndarray, head: np.ndarray, nxt: np.ndarray
) -> None:
    head[:] = -1
    for j in range(n):
        grid_insert(F, j, prm, dims, head, nxt)


@njit(cache=True, nogil=True, inline="always")
def _reach_d2(F: np.ndarray, j: int, x: float, y: float, z: float, k2: float) -> float:
    """|x - p_j|^2 if node j reaches x with one forward arc of curvature <= kmax (u.d > 0 and
    2|d_perp| <= kmax |d|^2), else inf: the float64 reach test of every scalar query."""
    dx = x - F[PX, j]
    dy = y - F[PY, j]
    dz = z - F[PZ, j]
    d2 = dx * dx + dy * dy + dz * dz
    along = dx * F[UX, j] + dy * F[UY, j] + dz * F[UZ, j]
    if along > 0.0 and 4.0 * (d2 - along * along) <= k2 * d2 * d2:
        return d2
    return math.inf


@njit(cache=True, nogil=True, inline="always")
def _reach_test(
    F: np.ndarray, j: int, x: float, y: float, z: float, k2: float, best: int, bestd: float
) -> tuple[int, float]:
    """(j, its squared distance) if node j reaches x and beats (best, bestd), else the latter."""
    d2 = _reach_d2(F, j, x, y, z, k2)
    if d2 < bestd or (d2 == bestd and d2 < math.inf and j < best):
        return j, d2
    return best, bestd


MIRROR_ROWS = 6
"""Rows PX..UZ of F, mirrored in float32 (``G``) for the linear scans: half the memory traffic
of float64 and twice the SIMD lanes (measured 0.40 vs 0.77 ns per node for the reach test on a
10,000-node informed tree). Distances in float32 carry ~1e-7 relative rounding, so the scans
find the nearest node up to that rounding; every node a scan returns is re-checked in float64
(:func:`_reach_d2`), and every edge is computed in float64 before it is used."""
KEY_INF_BITS = 0x7F800000  # bit pattern of float32 +inf


@njit(cache=True, nogil=True)
def sync_mirror(F: np.ndarray, n: int, G: np.ndarray) -> None:
    """G[:, :n] = float32(F[PX..UZ, :n]): :func:`grow` calls it on entry, so whatever Python
    did to the tree in between (prune, polish, drop, reallocation) is reflected; ~2 ns per node,
    well under 1% of a 10 ms batch."""
    for r in range(MIRROR_ROWS):
        for j in range(n):
            G[r, j] = F[r, j]


@njit(cache=True, nogil=True)
def _reach_keys(
    G: np.ndarray, start: int, n: int, x: float, y: float, z: float, k2: float, key: np.ndarray
) -> None:
    """key[j] = |x - p_j|^2 if node j reaches x with one forward arc (u.d > 0 and
    2|d_perp| <= kmax |d|^2), else inf, for j in start..n-1, in float32 on the mirror ``G``.
    Branch-free so that it vectorises: the reachability outcomes are random, so every branch on
    them is mispredicted half the time (measured 2x slower node by node)."""
    # slices from ``start`` so the loop index runs from 0: with a variable start numba's
    # negative-index wraparound is not provably dead and LLVM falls back to one-lane loads
    # (measured 5x slower inside grow())
    px = G[PX, start:n]
    py = G[PY, start:n]
    pz = G[PZ, start:n]
    ux = G[UX, start:n]
    uy = G[UY, start:n]
    uz = G[UZ, start:n]
    out = key[start:n]
    xf = np.float32(x)
    yf = np.float32(y)
    zf = np.float32(z)
    k2f = np.float32(k2)
    zero = np.float32(0.0)
    four = np.float32(4.0)
    inf = np.float32(math.inf)
    for i in range(px.shape[0]):
        dx = xf - px[i]
        dy = yf - py[i]
        dz = zf - pz[i]
        d2 = dx * dx + dy * dy + dz * dz
        along = dx * ux[i] + dy * uy[i] + dz * uz[i]
        ok = (along > zero) & (four * (d2 - along * along) <= k2f * d2 * d2)
        out[i] = d2 if ok else inf


@njit(cache=True, nogil=True)
def _argmin_key(key: np.ndarray, start: int, n: int) -> int:
    """Index of the smallest key in start..n-1 (first of equals), -1 if all are inf. Non-negative
    float32 values order like their bit patterns, so (bits << 32 | index) packs key and index
    into one int64 whose minimum is the answer: an integer reduction, which vectorises (a float
    argmin with its branch does not; measured 0.2 vs 0.6 ns per node)."""
    bits = key[start:n].view(np.int32)  # index from 0: see _reach_keys
    none = np.int64(KEY_INF_BITS) << 32
    m = none
    for i in range(bits.shape[0]):
        v = (np.int64(bits[i]) << 32) | i
        m = v if v < m else m
    if m >= none:
        return -1
    return start + int(m & 0xFFFFFFFF)


@njit(cache=True, nogil=True)
def _nearest_linear(
    F: np.ndarray,
    G: np.ndarray,
    start: int,
    n: int,
    x: float,
    y: float,
    z: float,
    k2: float,
    best: int,
    bestd: float,
    key: np.ndarray,
) -> int:
    """Scan of nodes start..n-1: :func:`_reach_keys`, then the argmin; ``best`` (lower index,
    squared distance ``bestd``) wins unless a scanned node is strictly nearer. The winner is
    re-checked in float64 (a float32 rounding at the reach boundary then costs one more argmin,
    never a wrong node). Leaves the keys in ``key`` (choose-parent reuses them when the new node
    lands on the sample)."""
    _reach_keys(G, start, n, x, y, z, k2, key)
    while True:
        j = _argmin_key(key, start, n)
        if j < 0 or not key[j] < bestd:
            return best
        if _reach_d2(F, j, x, y, z, k2) < math.inf:
            return j
        key[j] = math.inf


@njit(cache=True, nogil=True)
def _nearest_grid(
    F: np.ndarray,
    start: int,
    x: float,
    y: float,
    z: float,
    k2: float,
    best: int,
    bestd: float,
    prm: np.ndarray,
    dims: np.ndarray,
    head: np.ndarray,
    nxt: np.ndarray,
) -> tuple[int, int]:
    """Cells in shells of growing Chebyshev radius r around x's cell, stopping once
    ((r - 1) * cell)^2 exceeds the best distance found (every node of shell r is at least
    (r - 1) * cell away). Returns (best, nodes visited)."""
    c = prm[P_CELL]
    nx = dims[0]
    ny = dims[1]
    nz = dims[2]
    ix, iy, iz = _cell_of(prm, dims, x, y, z)
    rmax = max(nx, max(ny, nz))
    visited = 0
    for r in range(rmax + 1):
        if r >= 1:
            lim = (r - 1) * c
            if lim * lim > bestd:
                break
        for di in range(-r, r + 1):
            cx = ix + di
            if cx < 0 or cx >= nx:
                continue
            for dj in range(-r, r + 1):
                cy = iy + dj
                if cy < 0 or cy >= ny:
                    continue
                full = r == 0 or abs(di) == r or abs(dj) == r
                dk = -r
                while dk <= r:
                    cz = iz + dk
                    if 0 <= cz < nz:
                        j = head[(cx * ny + cy) * nz + cz]
                        while j >= 0:
                            if j >= start:
                                best, bestd = _reach_test(F, j, x, y, z, k2, best, bestd)
                                visited += 1
                            j = nxt[j]
                    dk += 1 if full else 2 * r
    return best, visited


@njit(cache=True, nogil=True, inline="always")
def _nearest_seed(
    F: np.ndarray, x: float, y: float, z: float, root_free: bool
) -> tuple[int, float, int]:
    """(best, best squared distance, first node to scan): a free-heading root reaches
    everything (straight), so it is the candidate to beat."""
    if not root_free:
        return -1, math.inf, 0
    return 0, _root_d2(F, x, y, z), 1


@njit(cache=True, nogil=True, inline="always")
def _root_d2(F: np.ndarray, x: float, y: float, z: float) -> float:
    """Squared distance from the root (node 0) to x."""
    dx = x - F[PX, 0]
    dy = y - F[PY, 0]
    dz = z - F[PZ, 0]
    return dx * dx + dy * dy + dz * dz


@njit(cache=True, nogil=True)
def nearest_reachable(
    F: np.ndarray,
    n: int,
    x: float,
    y: float,
    z: float,
    kmax: float,
    root_free: bool,
    prm: np.ndarray,
    dims: np.ndarray,
    head: np.ndarray,
    nxt: np.ndarray,
    key: np.ndarray,
    G: np.ndarray,
) -> int:
    """Index of the nearest node (Euclidean; ties: lowest index) that reaches x with one arc
    of curvature <= kmax and phi < pi/2, or -1. Reachability: u.d > 0 and
    2|d_perp| <= kmax |d|^2. A free-heading root reaches everything (straight).

    Small trees: linear scan on the float32 mirror ``G`` (``key``: float32 scratch of at least
    n), which finds the nearest up to float32 rounding of the distances. Large trees: the node
    grid (:func:`_nearest_grid`, float64), far fewer nodes visited when a reachable node is
    near. :func:`grow` also switches to the linear scan for large trees whose grid queries
    visit most nodes anyway (thin informed trees)."""
    k2 = kmax * kmax
    best, bestd, start = _nearest_seed(F, x, y, z, root_free)
    if n < GRID_MIN_NODES:
        return _nearest_linear(F, G, start, n, x, y, z, k2, best, bestd, key)
    return _nearest_grid(F, start, x, y, z, k2, best, bestd, prm, dims, head, nxt)[0]


@njit(cache=True, nogil=True)
def _edge(
    F: np.ndarray, j: int, x: float, y: float, z: float, root_free: bool
) -> tuple[float, float, float, float, float, float, float, float]:
    """Backward arc from node j toward x: (k, L, ux, uy, uz, nx, ny, nz), u being the
    direction the arc leaves node j along. k = inf if x is not reachable (phi >= pi/2).
    From a free-heading root the arc is straight (see :func:`_root_arc` for curved ones)."""
    if root_free and j == 0:
        dx = x - F[PX, 0]
        dy = y - F[PY, 0]
        dz = z - F[PZ, 0]
        d = math.sqrt(dx * dx + dy * dy + dz * dz)
        if d == 0.0:
            return math.inf, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        return 0.0, d, dx / d, dy / d, dz / d, 0.0, 0.0, 0.0
    ux = F[UX, j]
    uy = F[UY, j]
    uz = F[UZ, j]
    k, length, phi, nx, ny, nz, _dist = arc_to_point(
        F[PX, j], F[PY, j], F[PZ, j], ux, uy, uz, x, y, z
    )
    if not phi < 0.5 * math.pi:
        return math.inf, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    return k, length, ux, uy, uz, nx, ny, nz


@njit(cache=True, nogil=True)
def _root_arc(
    F: np.ndarray, x: float, y: float, z: float, kmax: float, rng: np.ndarray
) -> tuple[float, float, float, float, float, float, float, float]:
    """A random arc of curvature <= kmax from a free-heading root through x: the root's
    backward tangent is drawn in the cone around x - root that keeps k <= kmax (uniform
    over the cone's solid angle), so the tip heading is explored, not fixed to straight."""
    dx = x - F[PX, 0]
    dy = y - F[PY, 0]
    dz = z - F[PZ, 0]
    d = math.sqrt(dx * dx + dy * dy + dz * dz)
    if d == 0.0:
        return math.inf, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    ax = dx / d
    ay = dy / d
    az = dz / d
    phi_max = math.asin(min(0.999, 0.5 * kmax * d))
    cos_phi = 1.0 - uniform(rng) * (1.0 - math.cos(phi_max))
    sin_phi = math.sqrt(max(0.0, 1.0 - cos_phi * cos_phi))
    psi = 2.0 * math.pi * uniform(rng)
    e2x, e2y, e2z, e3x, e3y, e3z = perpendicular_frame(ax, ay, az)
    c = math.cos(psi) * sin_phi
    s = math.sin(psi) * sin_phi
    ux = ax * cos_phi + e2x * c + e3x * s
    uy = ay * cos_phi + e2y * c + e3y * s
    uz = az * cos_phi + e2z * c + e3z * s
    k, length, phi, nx, ny, nz, _dist = arc_to_point(
        F[PX, 0], F[PY, 0], F[PZ, 0], ux, uy, uz, x, y, z
    )
    if not (phi < 0.5 * math.pi and k <= kmax):
        return 0.0, d, ax, ay, az, 0.0, 0.0, 0.0
    return k, length, ux, uy, uz, nx, ny, nz


@njit(cache=True, nogil=True)
def _chain_cost(
    F: np.ndarray, j: int, k: float, length: float, fparams: np.ndarray, prm: np.ndarray
) -> tuple[float, float, float, float, float, float]:
    """(n_rot, n_norot, s_rot, s_norot, peak, cost) after adding the proximal segment
    (k, L) to node j."""
    if fparams.shape[0] > 0:
        nr, nn, sr, sn, pk = extend_chain_state(
            F[CH_NROT, j],
            F[CH_NNOROT, j],
            F[CH_SROT, j] != 0.0,
            F[CH_SNOROT, j] != 0.0,
            F[CH_PEAK, j],
            length,
            k,
            fparams,
        )
        fsr = 1.0 if sr else 0.0
        fsn = 1.0 if sn else 0.0
    else:
        nr, nn, fsr, fsn, pk = 0.0, 0.0, 0.0, 0.0, 0.0
    cost = pk if prm[P_OBJECTIVE] == OBJ_FORCE else F[PLEN, j] + length
    return nr, nn, fsr, fsn, pk, cost


@njit(cache=True, nogil=True, inline="always")
def direction_ok(tx: float, ty: float, tz: float, prm: np.ndarray) -> bool:
    """The forward tangent t at an insertion point meets the insertion direction rule: within
    the cone, or (exact pose) parallel to the direction to within :data:`EXACT_DIR_TOL`."""
    dx = prm[P_DIR]
    dy = prm[P_DIR + 1]
    dz = prm[P_DIR + 2]
    dot = tx * dx + ty * dy + tz * dz
    if prm[P_EXACT_DIR] != 0.0:
        cx = ty * dz - tz * dy
        cy = tz * dx - tx * dz
        cz = tx * dy - ty * dx
        return dot > 0.0 and cx * cx + cy * cy + cz * cz <= EXACT_DIR_TOL * EXACT_DIR_TOL
    return dot >= prm[P_COS_MAX]


@njit(cache=True, nogil=True)
def try_connect(
    F: np.ndarray,
    j: int,
    entries: np.ndarray,
    spheres: np.ndarray,
    mesh: MeshArrays,
    prm: np.ndarray,
    fparams: np.ndarray,
    only_entry: int,
) -> tuple[int, float]:
    """Connect node j to an entry point by one arc (curvature, direction tolerance, length,
    cost <= c_max, clearance). Among admissible entries the cheapest collision-free one wins.
    Returns (entry index or -1, cost)."""
    root_free = prm[P_ROOT_FREE] != 0.0
    kmax = prm[P_KMAX]
    cmax = prm[P_CMAX]
    max_len = prm[P_MAX_LEN]
    ne = entries.shape[0]
    tried = 0
    best_e = -1
    best_c = math.inf
    # cheapest-first without allocation: repeatedly pick the cheapest untried admissible entry
    # (ne is small in practice; for large candidate patches this is O(ne^2) only on success paths)
    last_c = -math.inf
    last_e = -1
    while True:
        cand_e = -1
        cand_c = math.inf
        for e in range(ne):
            if only_entry >= 0 and e != only_entry:
                continue
            ex = entries[e, 0]
            ey = entries[e, 1]
            ez = entries[e, 2]
            k, length, ux, uy, uz, nx, ny, nz = _edge(F, j, ex, ey, ez, root_free)
            if not k <= kmax or length <= 0.0:
                continue
            if F[PLEN, j] + length > max_len:
                continue
            if prm[P_HAS_DIR] != 0.0:
                # forward tangent at the entry = -(backward tangent at arc end)
                bx, by, bz = end_tangent(ux, uy, uz, nx, ny, nz, k * length)
                if not direction_ok(-bx, -by, -bz, prm):
                    continue
            cost = _chain_cost(F, j, k, length, fparams, prm)[5]
            if cost > cmax:
                continue
            # order: (cost, index) strictly after the last tried one
            if cost < last_c or (cost == last_c and e <= last_e):
                continue
            if cost < cand_c:
                cand_c = cost
                cand_e = e
        if cand_e < 0:
            return best_e, best_c
        tried += 1
        last_c = cand_c
        last_e = cand_e
        ex = entries[cand_e, 0]
        ey = entries[cand_e, 1]
        ez = entries[cand_e, 2]
        k, length, ux, uy, uz, nx, ny, nz = _edge(F, j, ex, ey, ez, root_free)
        if arc_free(
            F[PX, j], F[PY, j], F[PZ, j], ux, uy, uz, nx, ny, nz, k, length, ex, ey, ez, 0.0,
            spheres, mesh, prm,
        ):  # fmt: skip
            return cand_e, cand_c
        if tried >= 16:
            return best_e, best_c


@njit(cache=True, nogil=True, inline="always")
def biarc_junction(
    ex: float,
    ey: float,
    ez: float,
    dx: float,
    dy: float,
    dz: float,
    qx: float,
    qy: float,
    qz: float,
    tx: float,
    ty: float,
    tz: float,
    ratio: float,
) -> tuple[bool, float, float, float]:
    """Junction m of a biarc from (e, d) to (q, t) (forward unit tangents); ``ratio`` = b / a.

    With control points c0 = e + a d and c1 = q - b t, |c1 - c0| = a + b and m the point of
    the segment c0 c1 at distance a from c0, the triangles (e, c0, m) and (m, c1, q) are
    isosceles, so the arc leaving e along d through m arrives along c1 - c0, and the arc
    through m and q tangent to t at q leaves m along that same direction: two arcs with one
    common tangent at m. ``a`` is the positive root of
    2 r (1 - d.t) a^2 + 2 v.(d + r t) a - v.v = 0 (v = q - e, r = ratio), written in the form
    that stays finite as d -> t. A large ratio makes the first arc short and the second long
    and flat (turn, then run nearly straight); ratio 1 is the symmetric biarc. False when no
    positive root exists (d = t, both pointing away from q).
    """
    vx = qx - ex
    vy = qy - ey
    vz = qz - ez
    vv = vx * vx + vy * vy + vz * vz
    vs = vx * (dx + ratio * tx) + vy * (dy + ratio * ty) + vz * (dz + ratio * tz)
    one_minus_c = max(0.0, 1.0 - (dx * tx + dy * ty + dz * tz))
    den = vs + math.sqrt(vs * vs + 2.0 * ratio * one_minus_c * vv)
    if not (den > 0.0 and vv > 0.0):
        return False, 0.0, 0.0, 0.0
    a = vv / den
    b = ratio * a
    c0x = ex + a * dx
    c0y = ey + a * dy
    c0z = ez + a * dz
    w = 1.0 / (1.0 + ratio)
    mx = c0x + w * ((qx - b * tx) - c0x)
    my = c0y + w * ((qy - b * ty) - c0y)
    mz = c0z + w * ((qz - b * tz) - c0z)
    return True, mx, my, mz


@njit(cache=True, nogil=True)
def _pose_direction(
    F: np.ndarray, j: int, ex: float, ey: float, ez: float, root_free: bool, prm: np.ndarray
) -> tuple[bool, float, float, float]:
    """The insertion tangent a two-arc connection from entry e toward node j starts along: the
    direction itself for an exact pose; for a cone, the point of the cone's rim nearest to the
    tangent a single arc from node j would arrive with (a tangent inside the cone needs no
    second arc: :func:`try_connect` serves it). The rim is approached from inside by 1e-9 rad
    so that rounding never puts the tangent outside."""
    Dx = prm[P_DIR]
    Dy = prm[P_DIR + 1]
    Dz = prm[P_DIR + 2]
    if prm[P_EXACT_DIR] != 0.0:
        return True, Dx, Dy, Dz
    k, length, ux, uy, uz, nx, ny, nz = _edge(F, j, ex, ey, ez, root_free)
    if math.isfinite(k):
        bx, by, bz = end_tangent(ux, uy, uz, nx, ny, nz, k * length)
        sx, sy, sz = -bx, -by, -bz
    else:  # no single arc at all: lean toward the node
        sx = F[PX, j] - ex
        sy = F[PY, j] - ey
        sz = F[PZ, j] - ez
    norm = math.sqrt(sx * sx + sy * sy + sz * sz)
    if norm == 0.0:
        return False, 0.0, 0.0, 0.0
    sx /= norm
    sy /= norm
    sz /= norm
    along = sx * Dx + sy * Dy + sz * Dz
    if along >= prm[P_COS_MAX]:
        return False, 0.0, 0.0, 0.0
    wx = sx - along * Dx
    wy = sy - along * Dy
    wz = sz - along * Dz
    w = math.sqrt(wx * wx + wy * wy + wz * wz)
    if w < 1e-12:  # straight behind: no nearest rim point
        return False, 0.0, 0.0, 0.0
    half = max(0.0, math.acos(min(1.0, prm[P_COS_MAX])) - 1e-9)
    c = math.cos(half)
    s = math.sin(half) / w
    return True, Dx * c + wx * s, Dy * c + wy * s, Dz * c + wz * s


@njit(cache=True, nogil=True)
def _pose_candidate(
    F: np.ndarray,
    j: int,
    n: int,
    e: int,
    ratio: float,
    entries: np.ndarray,
    prm: np.ndarray,
    fparams: np.ndarray,
) -> tuple[float, float, float, float, float, float, float, float, float, float, float]:
    """Two arcs from entry e to node j: writes their junction into column n as a node whose
    parent is j and returns (cost of the whole connection; the backward arc j -> junction as
    k, length, u, nb; the junction -> entry arc's length and curvature). Cost inf if a rule of
    growth (curvature, reachability, length, direction, cost bound) fails.

    From a free-heading root the connection is the single arc from (e, d) to the target, split
    at its middle: its first half is then the root's own edge (curved, like
    :func:`_root_arc`'s)."""
    inf = math.inf
    root_free = prm[P_ROOT_FREE] != 0.0
    kmax = prm[P_KMAX]
    ex = entries[e, 0]
    ey = entries[e, 1]
    ez = entries[e, 2]
    ok, dx, dy, dz = _pose_direction(F, j, ex, ey, ez, root_free, prm)
    if not ok:
        return inf, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    qx = F[PX, j]
    qy = F[PY, j]
    qz = F[PZ, j]
    if root_free and j == 0:
        k, length, phi, nx, ny, nz, _dist = arc_to_point(ex, ey, ez, dx, dy, dz, qx, qy, qz)
        if not (phi < 0.5 * math.pi and k <= kmax):
            return inf, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        # backward tangent at the target, and the bend toward the same centre of curvature
        tx, ty, tz = end_tangent(dx, dy, dz, nx, ny, nz, k * length)
        ux, uy, uz = -tx, -ty, -tz
        nbx, nby, nbz = end_bend_direction(dx, dy, dz, nx, ny, nz, k * length)
        k2 = k
        l2 = 0.5 * length
    else:
        ok, mx, my, mz = biarc_junction(
            ex, ey, ez, dx, dy, dz, qx, qy, qz, -F[UX, j], -F[UY, j], -F[UZ, j], ratio
        )
        if not ok:
            return inf, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
        k2, l2, ux, uy, uz, nbx, nby, nbz = _edge(F, j, mx, my, mz, False)
    if not (k2 <= kmax and l2 > 1e-9):
        return inf, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    a, b = _offsets(k2, l2)
    plen = F[PLEN, j] + l2
    nr, nn, fsr, fsn, pk, cost2 = _chain_cost(F, j, k2, l2, fparams, prm)
    write_node(
        F, n, qx + ux * a + nbx * b, qy + uy * a + nby * b, qz + uz * a + nbz * b,
        ux, uy, uz, nbx, nby, nbz, k2, l2, plen, cost2, nr, nn, fsr, fsn, pk,
    )  # fmt: skip
    k1, l1, u1x, u1y, u1z, n1x, n1y, n1z = _edge(F, n, ex, ey, ez, False)
    if not (k1 <= kmax and l1 > 0.0) or plen + l1 > prm[P_MAX_LEN]:
        return inf, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    bx, by, bz = end_tangent(u1x, u1y, u1z, n1x, n1y, n1z, k1 * l1)
    if not direction_ok(-bx, -by, -bz, prm):
        return inf, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    cost = _chain_cost(F, n, k1, l1, fparams, prm)[5]
    if cost > prm[P_CMAX]:
        return inf, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    return cost, k2, l2, ux, uy, uz, nbx, nby, nbz, l1, k1


@njit(cache=True, nogil=True)
def pose_connect(
    F: np.ndarray,
    j: int,
    n: int,
    entries: np.ndarray,
    spheres: np.ndarray,
    mesh: MeshArrays,
    prm: np.ndarray,
    fparams: np.ndarray,
    rng: np.ndarray,
    only_entry: int,
) -> tuple[int, float]:
    """Join node j to an insertion point by two arcs whose first tangent meets the direction
    rule (:func:`direction_ok`): the connection a fixed insertion pose or a narrow cone needs,
    since one arc from a node fixes the tangent it arrives with.

    The second arc ends at node j along j's own tangent, so the pieces extend the backward
    chain like any edge (force state O(1) each). Each entry takes its cheapest biarc shape
    (:data:`POSE_RATIOS`); cheapest admissible entry first, at most
    :data:`POSE_CONNECT_TRIES` collision checks. On success column n holds the junction (a node
    whose parent is j; the caller links it into the tree) and the result is (entry, cost);
    otherwise (-1, inf) and column n is scratch. Needs n < capacity.
    """
    ne = entries.shape[0]
    m = 1 if only_entry >= 0 else min(ne, POSE_CONNECT_ENTRY_SAMPLE)
    single = prm[P_ROOT_FREE] != 0.0 and j == 0  # one arc: the biarc's shape does not matter
    cand = np.empty(m, dtype=np.int64)
    shape = np.empty(m)
    costs = np.empty(m)
    for i in range(m):
        if only_entry >= 0:
            e = only_entry
        elif ne > POSE_CONNECT_ENTRY_SAMPLE:
            e = min(ne - 1, int(uniform(rng) * ne))
        else:
            e = i
        cand[i] = e
        costs[i] = math.inf
        shape[i] = 1.0
        for ratio in POSE_RATIOS:
            c = _pose_candidate(F, j, n, e, ratio, entries, prm, fparams)[0]
            if c < costs[i]:
                costs[i] = c
                shape[i] = ratio
            if single:
                break
    for _try in range(min(m, POSE_CONNECT_TRIES)):
        i = int(np.argmin(costs))
        if not math.isfinite(costs[i]):
            break
        costs[i] = math.inf
        e = cand[i]
        cost, k2, l2, ux, uy, uz, nbx, nby, nbz, l1, _k1 = _pose_candidate(
            F, j, n, e, shape[i], entries, prm, fparams
        )
        ex = entries[e, 0]
        ey = entries[e, 1]
        ez = entries[e, 2]
        # the junction -> entry arc again, for its directions (_pose_candidate returns k, L)
        k1, _l1, u1x, u1y, u1z, n1x, n1y, n1z = _edge(F, n, ex, ey, ez, False)
        if arc_free(
            F[PX, n], F[PY, n], F[PZ, n], u1x, u1y, u1z, n1x, n1y, n1z, k1, l1, ex, ey, ez, 0.0,
            spheres, mesh, prm,
        ) and arc_free(
            F[PX, j], F[PY, j], F[PZ, j], ux, uy, uz, nbx, nby, nbz, k2, l2,
            F[PX, n], F[PY, n], F[PZ, n], l1, spheres, mesh, prm,
        ):  # fmt: skip
            return e, cost
    return -1, math.inf


MAX_PARENT_CANDIDATES = 8
PARENT_SCAN_CAP = 48
"""Large trees: choose-parent looks at (about) the nearest this-many reachable nodes."""


@njit(cache=True, nogil=True)
def _near_reachable_grid(
    F: np.ndarray,
    qx: float,
    qy: float,
    qz: float,
    radius: float,
    kmax: float,
    root_free: bool,
    prm: np.ndarray,
    dims: np.ndarray,
    head: np.ndarray,
    nxt: np.ndarray,
    buf: np.ndarray,
) -> int:
    """Large spread trees: nodes within ``radius`` of q that reach it with one arc (k <= kmax,
    phi < pi/2), by cell shells outward from q until ``buf`` is full (then the current shell is
    finished only as far as it fits), so dense trees cost a bounded number of evaluations,
    nearest first (k-nearest choose-parent)."""
    r2 = radius * radius
    k2 = kmax * kmax
    count = 0
    cap = buf.shape[0]
    c = prm[P_CELL]
    nx = dims[0]
    ny = dims[1]
    nz = dims[2]
    ix, iy, iz = _cell_of(prm, dims, qx, qy, qz)
    span = math.ceil(radius / c)
    for rr in range(span + 1):
        for di in range(-rr, rr + 1):
            cx = ix + di
            if cx < 0 or cx >= nx:
                continue
            for dj in range(-rr, rr + 1):
                cy = iy + dj
                if cy < 0 or cy >= ny:
                    continue
                full = rr == 0 or abs(di) == rr or abs(dj) == rr
                dk = -rr
                while dk <= rr:
                    cz = iz + dk
                    if 0 <= cz < nz:
                        j = head[(cx * ny + cy) * nz + cz]
                        while j >= 0:
                            if root_free and j == 0:
                                d2 = _root_d2(F, qx, qy, qz)
                            else:
                                d2 = _reach_d2(F, j, qx, qy, qz, k2)
                            if 0.0 < d2 <= r2:
                                buf[count] = j
                                count += 1
                                if count >= cap:
                                    return count
                            j = nxt[j]
                    dk += 1 if full else 2 * rr
    return count


@njit(cache=True, nogil=True)
def _collect_near(key: np.ndarray, n: int, r2: float, buf: np.ndarray) -> int:
    """Nodes j < n with 0 < key[j] <= r2 (key: :func:`_reach_keys` of q): all of them in index
    order if ``buf`` holds n, else the ``buf.shape[0]`` nearest, nearest first."""
    cap = buf.shape[0]
    count = 0
    if n <= cap:
        for j in range(n):
            kj = key[j]
            if 0.0 < kj <= r2:
                buf[count] = j
                count += 1
        return count
    worst = r2  # key of the last kept node once the list is full
    for j in range(n):
        kj = key[j]
        if not (0.0 < kj <= worst) or (count == cap and kj == worst):
            continue
        pos = count if count < cap else cap - 1
        while pos > 0 and key[buf[pos - 1]] > kj:
            if pos < cap:
                buf[pos] = buf[pos - 1]
            pos -= 1
        buf[pos] = j
        if count < cap:
            count += 1
        if count == cap:
            worst = key[buf[cap - 1]]
    return count


@njit(cache=True, nogil=True)
def _near_reachable_linear(
    F: np.ndarray,
    G: np.ndarray,
    n: int,
    qx: float,
    qy: float,
    qz: float,
    radius: float,
    kmax: float,
    root_free: bool,
    key: np.ndarray,
    buf: np.ndarray,
) -> int:
    """Nodes within ``radius`` of q that reach it with one arc (k <= kmax, phi < pi/2; a
    free-heading root reaches everything): all of them in index order if ``buf`` holds n,
    else the ``buf.shape[0]`` nearest, nearest first. For small trees and thin large ones
    (where the cell shells of :func:`_near_reachable_grid` visit most nodes anyway): the
    branch-free :func:`_reach_keys` pass, then one collecting pass; measured 2x faster than
    the shell scan on a 12,600-node informed tree (the shells chase linked lists through
    memory)."""
    _reach_keys(G, 0, n, qx, qy, qz, kmax * kmax, key)
    if root_free:
        _root_key(F, qx, qy, qz, key)
    return _collect_near(key, n, radius * radius, buf)


@njit(cache=True, nogil=True, inline="always")
def _root_key(F: np.ndarray, qx: float, qy: float, qz: float, key: np.ndarray) -> None:
    """A free-heading root reaches every point (straight): its key is its squared distance."""
    key[0] = _root_d2(F, qx, qy, qz)


@njit(cache=True, nogil=True)
def _choose_parent(
    F: np.ndarray,
    n: int,
    qx: float,
    qy: float,
    qz: float,
    root_free: bool,
    spheres: np.ndarray,
    mesh: MeshArrays,
    prm: np.ndarray,
    fparams: np.ndarray,
    lb: float,
    out: np.ndarray,
    dims: np.ndarray,
    head: np.ndarray,
    nxt: np.ndarray,
    pbuf: np.ndarray,
    linear: bool,
    key: np.ndarray,
    keys_fresh: bool,
    G: np.ndarray,
) -> int:
    """Among nodes within the parent radius that reach q with one admissible arc, the one
    giving q the lowest cost (ties: lower axial force, which keeps later segments cheap),
    whose arc is collision-free. Writes (k, L, ux, uy, uz, nx, ny, nz, n_rot, n_norot, s_rot,
    s_norot, peak, cost) into out and returns the parent index, or -1.

    Only used once a solution bounds the cost (round 1 stays plain RG-RRT, so both objectives
    share their first solution for a given seed). ``linear``: the tree is thin (see
    :func:`grow`), so large trees too find their candidates by the linear scan (``key``:
    scratch of at least n floats) instead of the cell shells; ``keys_fresh``: ``key`` already
    holds :func:`_reach_keys` of q for all n nodes (but the root's, if its heading is free)."""
    kmax = prm[P_KMAX]
    cmax = prm[P_CMAX]
    max_len = prm[P_MAX_LEN]
    r = prm[P_PARENT_RADIUS]
    is_length = prm[P_OBJECTIVE] == OBJ_LENGTH and prm[P_INFORMED] != 0.0  # completion bound
    m = MAX_PARENT_CANDIDATES
    cj = np.full(m, -1, dtype=np.int64)
    ck = np.full(m, math.inf)
    ck2 = np.full(m, math.inf)
    count = 0
    buf = pbuf if n < GRID_MIN_NODES else pbuf[:PARENT_SCAN_CAP]
    if keys_fresh:
        # the nearest-node scan just wrote the reach keys of this very point
        if root_free:
            _root_key(F, qx, qy, qz, key)
        found = _collect_near(key, n, r * r, buf)
    elif linear or n < GRID_MIN_NODES:
        found = _near_reachable_linear(F, G, n, qx, qy, qz, r, kmax, root_free, key, buf)
    else:
        found = _near_reachable_grid(F, qx, qy, qz, r, kmax, root_free, prm, dims, head, nxt, buf)
    by_length = prm[P_OBJECTIVE] == OBJ_LENGTH
    lb_cost = lb if is_length else 0.0  # informed length search: the rest is at least lb long
    for b in range(found):
        cur = buf[b]
        # a lower bound on the cost through cur (length: the chord; force: the peak so far)
        # skips the arc and force-chain evaluation of candidates that cannot make the list or
        # cannot stay under the bound (measured: 3 in 4 candidates in small informed trees)
        if by_length:
            dx = qx - F[PX, cur]
            dy = qy - F[PY, cur]
            dz = qz - F[PZ, cur]
            low = F[PLEN, cur] + math.sqrt(dx * dx + dy * dy + dz * dz)
        else:
            low = F[COST, cur]
        if low + lb_cost > cmax * (1.0 + 1e-12) or (count == m and low > ck[m - 1] * (1.0 + 1e-12)):
            continue
        k, length, ux, uy, uz, nx, ny, nz = _edge(F, cur, qx, qy, qz, root_free)
        if not k <= kmax or length < prm[P_MIN_EDGE]:
            continue
        plen = F[PLEN, cur] + length
        if plen + lb > max_len:
            continue
        nr, nn, fsr, fsn, pk, cost = _chain_cost(F, cur, k, length, fparams, prm)
        if cost > cmax or (is_length and cost + lb > cmax):
            continue
        key2 = max(nr, nn)
        # insert into the small sorted candidate list (by cost, then axial force)
        pos = count if count < m else m
        while pos > 0 and (
            ck[pos - 1] > cost * (1.0 + 1e-12)
            or (abs(ck[pos - 1] - cost) <= 1e-12 * cost and ck2[pos - 1] > key2)
        ):
            pos -= 1
        if pos >= m:
            continue
        for t in range(min(count, m - 1), pos, -1):
            cj[t] = cj[t - 1]
            ck[t] = ck[t - 1]
            ck2[t] = ck2[t - 1]
        cj[pos] = cur
        ck[pos] = cost
        ck2[pos] = key2
        if count < m:
            count += 1
    for t in range(count):
        i = cj[t]
        k, length, ux, uy, uz, nx, ny, nz = _edge(F, i, qx, qy, qz, root_free)
        if not arc_free(
            F[PX, i], F[PY, i], F[PZ, i], ux, uy, uz, nx, ny, nz, k, length, qx, qy, qz, math.inf,
            spheres, mesh, prm,
        ):  # fmt: skip
            continue
        nr, nn, fsr, fsn, pk, cost = _chain_cost(F, i, k, length, fparams, prm)
        out[0] = k
        out[1] = length
        out[2] = ux
        out[3] = uy
        out[4] = uz
        out[5] = nx
        out[6] = ny
        out[7] = nz
        out[8] = nr
        out[9] = nn
        out[10] = fsr
        out[11] = fsn
        out[12] = pk
        out[13] = cost
        return i
    return -1


@njit(cache=True, nogil=True, inline="always")
def write_node(
    F: np.ndarray,
    n: int,
    qx: float,
    qy: float,
    qz: float,
    ux: float,
    uy: float,
    uz: float,
    nbx: float,
    nby: float,
    nbz: float,
    k: float,
    length: float,
    plen: float,
    cost: float,
    nr: float,
    nn: float,
    fsr: float,
    fsn: float,
    pk: float,
) -> None:
    """Store node n at q, reached by the backward arc (u, nb, k, length) from its parent, with
    its path length, cost and force-chain state (arrival tangent and forward bend derived)."""
    th = k * length
    c = math.cos(th)
    s = math.sin(th)
    vx = ux * c + nbx * s
    vy = uy * c + nby * s
    vz = uz * c + nbz * s
    inv = 1.0 / math.sqrt(vx * vx + vy * vy + vz * vz)
    F[PX, n] = qx
    F[PY, n] = qy
    F[PZ, n] = qz
    F[UX, n] = vx * inv
    F[UY, n] = vy * inv
    F[UZ, n] = vz * inv
    F[PLEN, n] = plen
    F[COST, n] = cost
    F[CH_NROT, n] = nr
    F[CH_NNOROT, n] = nn
    F[CH_SROT, n] = fsr
    F[CH_SNOROT, n] = fsn
    F[CH_PEAK, n] = pk
    F[EK, n] = k
    F[EL, n] = length
    if k > 0.0:
        F[ENX, n] = nbx * c - ux * s
        F[ENY, n] = nby * c - uy * s
        F[ENZ, n] = nbz * c - uz * s
    else:
        F[ENX, n] = 0.0
        F[ENY, n] = 0.0
        F[ENZ, n] = 0.0


@njit(cache=True, nogil=True, inline="always")
def _link(
    F: np.ndarray,
    parent: np.ndarray,
    n: int,
    j: int,
    prm: np.ndarray,
    dims: np.ndarray,
    head: np.ndarray,
    nxt: np.ndarray,
    G: np.ndarray,
) -> None:
    """Make the node written in column n a child of j: parent link, scan mirror, cell list."""
    parent[n] = j
    for r in range(MIRROR_ROWS):
        G[r, n] = F[r, n]
    grid_insert(F, n, prm, dims, head, nxt)


@njit(cache=True, nogil=True)
def grow(
    F: np.ndarray,
    parent: np.ndarray,
    n_nodes: int,
    entries: np.ndarray,
    spheres: np.ndarray,
    mesh: MeshArrays,
    prm: np.ndarray,
    fparams: np.ndarray,
    rng: np.ndarray,
    n_iterations: int,
    max_work: int,
    out: np.ndarray,
    dims: np.ndarray,
    head: np.ndarray,
    nxt: np.ndarray,
    guide: np.ndarray,
    key: np.ndarray,
    G: np.ndarray,
) -> None:
    """Run up to n_iterations RG-RRT iterations (sampled tip positions) or ``max_work`` work
    units (nodes scanned + a collision-check estimate), whichever comes first: the caller
    calibrates work units to wall time, so a batch stays short even as the tree grows.

    Writes out = [status, n_nodes, solution node, solution entry, iterations done, work] and
    stops early on a solution (a node connected to an entry with cost <= c_max) or a full tree.
    ``G`` (float32, MIRROR_ROWS x capacity) and ``key`` (float32, capacity) are the linear
    scans' mirror and scratch; the mirror is rebuilt from F on entry.
    """
    cap = F.shape[1]
    kmax = prm[P_KMAX]
    cmax = prm[P_CMAX]
    max_len = prm[P_MAX_LEN]
    max_step = prm[P_MAX_STEP]
    min_edge = prm[P_MIN_EDGE]
    root_free = prm[P_ROOT_FREE] != 0.0
    pose = prm[P_POSE_CONNECT] != 0.0
    is_length = prm[P_OBJECTIVE] == OBJ_LENGTH and prm[P_INFORMED] != 0.0  # completion bound
    root = np.empty(3)
    root[0] = F[PX, 0]
    root[1] = F[PY, 0]
    root[2] = F[PZ, 0]
    x = np.empty(3)
    cp = np.empty(14)
    pbuf = np.empty(max(GRID_MIN_NODES, PARENT_SCAN_CAP), dtype=np.int64)
    use_cp = prm[P_PARENT_RADIUS] > 0.0 and math.isfinite(cmax)
    n = n_nodes
    it = 0
    out[0] = ST_BUDGET
    work = 0
    check_work = 16 + spheres.shape[0] + 200 * mesh.meta.shape[0]
    big = GRID_MIN_NODES
    k2 = kmax * kmax
    linear = False
    visited_share = 0.0
    sync_mirror(F, n, G)
    while it < n_iterations and work < max_work:
        if n >= cap:
            out[0] = ST_FULL
            break
        it += 1
        goal_e = _sample(rng, prm, entries, root, x, guide)
        best0, bestd0, start0 = _nearest_seed(F, x[0], x[1], x[2], root_free)
        keys_of_x = False  # key holds _reach_keys of the sample x (a linear scan ran)
        # the grid pays only if its queries visit a minority of the nodes (spread trees); thin
        # trees (informed length search) are scanned linearly, re-probing the grid now and then
        if n >= big and (not linear or it % GRID_PROBE_EVERY == 0):
            j, visited = _nearest_grid(
                F, start0, x[0], x[1], x[2], k2, best0, bestd0, prm, dims, head, nxt
            )
            visited_share = 0.9 * visited_share + 0.1 * visited / n
            linear = visited_share > LINEAR_SCAN_SHARE
            work += visited + 8
        else:
            j = _nearest_linear(F, G, start0, n, x[0], x[1], x[2], k2, best0, bestd0, key)
            work += n + 8
            keys_of_x = True
        if j < 0:
            continue
        if goal_e >= 0:
            e, _c = try_connect(F, j, entries, spheres, mesh, prm, fparams, goal_e)
            node = j
            if e < 0 and pose and n < cap:
                work += check_work
                e, _c = pose_connect(F, j, n, entries, spheres, mesh, prm, fparams, rng, goal_e)
                if e >= 0:
                    _link(F, parent, n, j, prm, dims, head, nxt, G)
                    node = n
                    n += 1
            if e >= 0:
                out[0] = ST_SOLUTION
                out[2] = node
                out[3] = e
                break
            continue
        if root_free and j == 0 and uniform(rng) < 0.5:
            k, length, ux, uy, uz, nbx, nby, nbz = _root_arc(F, x[0], x[1], x[2], kmax, rng)
            keys_of_x = False  # the new node is not at the sample
        else:
            k, length, ux, uy, uz, nbx, nby, nbz = _edge(F, j, x[0], x[1], x[2], root_free)
        if not k <= kmax:
            continue
        if max_step > 0.0 and length > max_step:
            length = max_step
            keys_of_x = False
        if length < min_edge:
            continue
        plen = F[PLEN, j] + length
        if plen > max_len:
            continue
        nr, nn, fsr, fsn, pk, cost = _chain_cost(F, j, k, length, fparams, prm)
        if cost > cmax:
            continue
        a, b = _offsets(k, length)
        qx = F[PX, j] + ux * a + nbx * b
        qy = F[PY, j] + uy * a + nby * b
        qz = F[PZ, j] + uz * a + nbz * b
        lb = _entry_bound(prm, entries, qx, qy, qz)
        if plen + lb > max_len:
            continue
        if is_length and cost + lb > cmax:
            continue
        work += check_work
        if use_cp:
            work += n if n < big else 600
            j = _choose_parent(
                F, n, qx, qy, qz, root_free, spheres, mesh, prm, fparams, lb, cp,
                dims, head, nxt, pbuf, linear, key, keys_of_x, G,
            )  # fmt: skip
            if j < 0:
                continue
            k, length = cp[0], cp[1]
            ux, uy, uz, nbx, nby, nbz = cp[2], cp[3], cp[4], cp[5], cp[6], cp[7]
            nr, nn, fsr, fsn, pk, cost = cp[8], cp[9], cp[10], cp[11], cp[12], cp[13]
            plen = F[PLEN, j] + length
        elif not arc_free(
            F[PX, j], F[PY, j], F[PZ, j], ux, uy, uz, nbx, nby, nbz, k, length, qx, qy, qz,
            # arc length from the entry is unknown during growth: never inside an exemption
            math.inf, spheres, mesh, prm,
        ):  # fmt: skip
            continue
        write_node(
            F, n, qx, qy, qz, ux, uy, uz, nbx, nby, nbz, k, length, plen, cost, nr, nn, fsr,
            fsn, pk,
        )  # fmt: skip
        _link(F, parent, n, j, prm, dims, head, nxt, G)
        n += 1
        e, _c = try_connect(F, n - 1, entries, spheres, mesh, prm, fparams, -1)
        if e < 0 and pose and n < cap:
            work += check_work
            e, _c = pose_connect(F, n - 1, n, entries, spheres, mesh, prm, fparams, rng, -1)
            if e >= 0:
                _link(F, parent, n, n - 1, prm, dims, head, nxt, G)
                n += 1
        if e >= 0:
            out[0] = ST_SOLUTION
            out[2] = n - 1
            out[3] = e
            break
    out[1] = n
    out[4] = it
    out[5] = work


@njit(cache=True, nogil=True)
def prune(
    F: np.ndarray,
    parent: np.ndarray,
    n_nodes: int,
    cmax: float,
    max_len: float,
    lb: np.ndarray,
    lb_in_cost: bool,
) -> int:
    """Keep the root and every node with cost <= cmax and length + lb <= max_len (with
    ``lb_in_cost``, the length objective, also cost + lb <= cmax), compacting in place.
    Parents precede children and both tests are monotone along tree paths, so the kept
    nodes form a subtree; indices are remapped. Returns the new node count."""
    remap = np.full(n_nodes, -1, dtype=np.int64)
    remap[0] = 0
    m = 1
    for j in range(1, n_nodes):
        pj = parent[j]
        if remap[pj] < 0:
            continue
        extra = lb[j] if lb_in_cost else 0.0
        if F[COST, j] + extra > cmax or F[PLEN, j] + lb[j] > max_len:
            continue
        remap[j] = m
        if m != j:
            for r in range(N_ROWS):
                F[r, m] = F[r, j]
        parent[m] = remap[pj]
        m += 1
    return m


@njit(cache=True, nogil=True)
def drop_subtree(F: np.ndarray, parent: np.ndarray, n_nodes: int, victim: int) -> int:
    """Remove node ``victim`` and its descendants (used if a found plan fails certification)."""
    remap = np.full(n_nodes, -1, dtype=np.int64)
    remap[0] = 0
    m = 1
    for j in range(1, n_nodes):
        pj = parent[j]
        if j == victim or remap[pj] < 0:
            continue
        remap[j] = m
        if m != j:
            for r in range(N_ROWS):
                F[r, m] = F[r, j]
        parent[m] = remap[pj]
        m += 1
    return m
