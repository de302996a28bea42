"""Local improvement of a found plan by moving and deleting its waypoints (beyond the paper).

RG-RRT plans are random: their waypoints zig-zag as far as the curvature limit lets them, so
a plan found by the force planner is often a few tenths of a percent longer than it needs to
be, and its force a little higher. A plan is fixed by the target pose, the sequence of
waypoints the backward tree went through and the insertion point (each edge is the one arc
from the previous node's pose to the next waypoint), so it can be improved locally: move one
waypoint by a random step (scales from ``sigma_mm`` down to 1/256 of it) or delete one, and
keep the change only if every rule of growth still holds -- curvature <= kappa_max, forward
arcs, clearance by the same conservative collision kernels, maximum length, a one-arc
connection to an insertion point within the direction tolerance -- and the plan improves:

* ``force``: lexicographic (peak normal force, then length): lower peak force, or the same
  peak force and a shorter path. The peak is the bottleneck of Algorithm 1; the length is the
  tie-break a clinician would choose among equally gentle plans.
* ``length``: shorter.

The improved chain is adopted into the search tree (so later rounds grow from it) and the plan
is certified exactly like any other before it is reported. Deterministic: moves are drawn from
the planner's own random state and their number is fixed by the caller, never by the clock.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from services.planning import rgrrt
from services.planning.collision import MeshArrays
from services.planning.rng import normal, uniform

__all__ = ["polish_chain"]

DELETE_PROBABILITY = 0.2
SCALE_OCTAVES = 8.0


@njit(cache=True, nogil=True)
def _extend(
    Fp: np.ndarray,
    first: int,
    m: int,
    W: np.ndarray,
    spheres: np.ndarray,
    mesh: MeshArrays,
    prm: np.ndarray,
    fparams: np.ndarray,
) -> bool:
    """Recompute chain nodes first..m (node i is reached from node i-1 by the arc to W[i-1]);
    False as soon as one edge breaks a rule of growth."""
    kmax = prm[rgrrt.P_KMAX]
    max_len = prm[rgrrt.P_MAX_LEN]
    for i in range(first, m + 1):
        x = W[i - 1, 0]
        y = W[i - 1, 1]
        z = W[i - 1, 2]
        k, length, ux, uy, uz, nx, ny, nz = rgrrt._edge(Fp, i - 1, x, y, z, False)
        if not k <= kmax or not length > 1e-9:
            return False
        plen = Fp[rgrrt.PLEN, i - 1] + length
        if plen > max_len:
            return False
        if not rgrrt.arc_free(
            Fp[rgrrt.PX, i - 1], Fp[rgrrt.PY, i - 1], Fp[rgrrt.PZ, i - 1], ux, uy, uz, nx, ny,
            nz, k, length, x, y, z, math.inf, spheres, mesh, prm,
        ):  # fmt: skip
            return False
        nr, nn, fsr, fsn, pk, cost = rgrrt._chain_cost(Fp, i - 1, k, length, fparams, prm)
        rgrrt.write_node(
            Fp, i, x, y, z, ux, uy, uz, nx, ny, nz, k, length, plen, cost, nr, nn, fsr, fsn, pk
        )
    return True


@njit(cache=True, nogil=True)
def _close(
    Fp: np.ndarray,
    m: int,
    entries: np.ndarray,
    spheres: np.ndarray,
    mesh: MeshArrays,
    prm: np.ndarray,
    fparams: np.ndarray,
) -> tuple[int, float, float]:
    """Connect chain node m to its cheapest admissible insertion point: (entry, peak force,
    total length), entry -1 if none."""
    e, _cost = rgrrt.try_connect(Fp, m, entries, spheres, mesh, prm, fparams, -1)
    if e < 0:
        return -1, math.inf, math.inf
    k, length, _ux, _uy, _uz, _nx, _ny, _nz = rgrrt._edge(
        Fp, m, entries[e, 0], entries[e, 1], entries[e, 2], False
    )
    pk = rgrrt._chain_cost(Fp, m, k, length, fparams, prm)[4]
    return e, pk, Fp[rgrrt.PLEN, m] + length


@njit(cache=True, nogil=True)
def _polish(
    Fa: np.ndarray,
    W: np.ndarray,
    m: int,
    entries: np.ndarray,
    spheres: np.ndarray,
    mesh: MeshArrays,
    prm: np.ndarray,
    fparams: np.ndarray,
    rng: np.ndarray,
    n_moves: int,
    sigma_mm: float,
    by_force: bool,
    out: np.ndarray,
) -> int:
    """Hill-climb over waypoint moves/deletions; returns the new waypoint count (-1 if the
    given chain itself is not valid) and writes out = [entry, peak force, length, accepted
    moves]."""
    Ft = np.empty_like(Fa)
    Wt = np.empty_like(W)
    if not _extend(Fa, 1, m, W, spheres, mesh, prm, fparams):
        return -1
    best_e, best_pk, best_len = _close(Fa, m, entries, spheres, mesh, prm, fparams)
    if best_e < 0:
        return -1
    accepted = 0
    for _move in range(n_moves):
        i = min(m - 1, int(uniform(rng) * m))
        if m > 1 and uniform(rng) < DELETE_PROBABILITY:
            mt = m - 1
            for r in range(i):
                Wt[r] = W[r]
            for r in range(i, mt):
                Wt[r] = W[r + 1]
        else:
            mt = m
            for r in range(m):
                Wt[r] = W[r]
            scale = sigma_mm * 0.5 ** (uniform(rng) * SCALE_OCTAVES)
            for c in range(3):
                Wt[i, c] += scale * normal(rng)
        for c in range(i + 1):  # nodes up to i do not depend on waypoint i
            Ft[:, c] = Fa[:, c]
        if not _extend(Ft, i + 1, mt, Wt, spheres, mesh, prm, fparams):
            continue
        e, pk, length = _close(Ft, mt, entries, spheres, mesh, prm, fparams)
        if e < 0:
            continue
        if by_force:
            better = pk < best_pk or (pk <= best_pk and length < best_len - 1e-9)
        else:
            better = length < best_len - 1e-9
        if not better:
            continue
        for c in range(mt + 1):
            Fa[:, c] = Ft[:, c]
        for r in range(mt):
            W[r] = Wt[r]
        m = mt
        best_e, best_pk, best_len = e, pk, length
        accepted += 1
    out[0] = best_e
    out[1] = best_pk
    out[2] = best_len
    out[3] = accepted
    return m


def polish_chain(
    root_column: np.ndarray,
    waypoints_mm: np.ndarray,
    *,
    entries: np.ndarray,
    spheres: np.ndarray,
    mesh: MeshArrays,
    prm: np.ndarray,
    fparams: np.ndarray,
    rng: np.ndarray,
    n_moves: int,
    sigma_mm: float,
    by_force: bool,
) -> tuple[np.ndarray, int, float, float] | None:
    """Improve the chain root -> waypoints (tip outward) -> insertion point.

    ``root_column``: the tree's root column with a fixed backward heading. ``prm``: the
    problem scalars (the cost bound and free-root flag are ignored: the caller compares).
    Returns (chain columns 1..m of the improved chain, entry, peak force, length), or None if
    no move improved it (or the input chain is not valid under the growth rules).
    """
    m = int(waypoints_mm.shape[0])
    if m == 0:
        return None
    Fa = np.zeros((rgrrt.N_ROWS, m + 1))
    Fa[:, 0] = root_column
    W = np.ascontiguousarray(waypoints_mm, dtype=np.float64).copy()
    open_prm = prm.copy()
    open_prm[rgrrt.P_CMAX] = math.inf
    open_prm[rgrrt.P_ROOT_FREE] = 0.0
    out = np.zeros(4)
    m_new = _polish(
        Fa, W, m, entries, spheres, mesh, open_prm, fparams, rng,
        n_moves, sigma_mm, by_force, out,
    )  # fmt: skip
    if m_new < 0 or out[3] == 0:
        return None
    return Fa[:, 1 : m_new + 1].copy(), int(out[0]), float(out[1]), float(out[2])
