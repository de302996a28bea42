"""The native ALG of Algorithm 1: a backward RG-RRT tree that survives cost-bound changes.

Owns the tree arrays and the random state; :mod:`services.planning.anytime` drives it in
short batches. Between rounds the tree is either pruned to the nodes below the new bound
(``reuse_tree``, default: the bottleneck cost and the length are monotone along tree paths, so
the survivors form a valid subtree) or rebuilt from the root (the paper's cold restart).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.planning import rgrrt
from services.planning.arcs import arc_to_point
from services.planning.geometry import Segment, segment_end
from services.planning.polish import polish_chain
from services.planning.problem import PreparedProblem
from services.planning.rng import make_state

__all__ = ["Chain", "FoundPlan", "RgRrtSearch"]

INITIAL_CAPACITY = 4096
MAX_CAPACITY = 1 << 20
GRID_CELLS = 4096


@dataclass(frozen=True)
class Chain:
    """A plan as the tree encodes it: the root column (tip pose) and the waypoints, tip
    outward; each edge is the one arc from the previous node's pose to the next waypoint."""

    root: np.ndarray
    waypoints_mm: np.ndarray


@dataclass(frozen=True)
class FoundPlan:
    segments: list[Segment]
    cost: float
    node: int
    entry: int


class RgRrtSearch:
    """Backward RG-RRT state for one planning job (deterministic for a given seed)."""

    name = "rg-rrt"

    def __init__(self, prep: PreparedProblem, seed: int) -> None:
        self.prep = prep
        self.rng = make_state(seed)
        self.F = np.zeros((rgrrt.N_ROWS, INITIAL_CAPACITY))
        self.parent = np.zeros(INITIAL_CAPACITY, dtype=np.int64)
        # node grid for neighbour queries in large trees (see rgrrt.nearest_reachable)
        lo = prep.prm[rgrrt.P_WLO : rgrrt.P_WLO + 3]
        hi = prep.prm[rgrrt.P_WHI : rgrrt.P_WHI + 3]
        cell = max(2.0, float(np.prod(hi - lo) / GRID_CELLS) ** (1.0 / 3.0))
        prep.prm[rgrrt.P_CELL] = cell
        self.dims = np.maximum(1, np.ceil((hi - lo) / cell)).astype(np.int64)
        self.head = np.full(int(np.prod(self.dims)), -1, dtype=np.int64)
        self.nxt = np.full(INITIAL_CAPACITY, -1, dtype=np.int64)
        # float32 mirror of positions/directions and scratch keys of the linear scans
        self.mirror = np.zeros((rgrrt.MIRROR_ROWS, INITIAL_CAPACITY), dtype=np.float32)
        self.key = np.empty(INITIAL_CAPACITY, dtype=np.float32)
        self.guide = np.zeros((0, 3))
        self.n = 0
        self.out = np.zeros(6, dtype=np.int64)
        self.work = 0
        self.iterations = 0
        self.restarts = 0
        self.reset_tree()

    # ------------------------------------------------------------------ tree
    def reset_tree(self) -> None:
        """Tree = the root (target pose) only."""
        F = self.F
        F[:, 0] = 0.0
        F[rgrrt.PX : rgrrt.PZ + 1, 0] = self.prep.root
        if self.prep.approach is not None:
            F[rgrrt.UX : rgrrt.UZ + 1, 0] = -self.prep.approach
        self.parent[0] = -1
        self.n = 1
        self._rebuild_grid()

    def _rebuild_grid(self) -> None:
        rgrrt.grid_rebuild(self.F, self.n, self.prep.prm, self.dims, self.head, self.nxt)

    def restart(self) -> None:
        self.restarts += 1
        self.reset_tree()

    def _grow_capacity(self) -> bool:
        cap = self.F.shape[1]
        if cap >= MAX_CAPACITY:
            return False
        new_cap = min(MAX_CAPACITY, cap * 2)
        F = np.zeros((rgrrt.N_ROWS, new_cap))
        F[:, : self.n] = self.F[:, : self.n]
        parent = np.zeros(new_cap, dtype=np.int64)
        parent[: self.n] = self.parent[: self.n]
        nxt = np.full(new_cap, -1, dtype=np.int64)
        nxt[: self.n] = self.nxt[: self.n]
        self.F = F
        self.parent = parent
        self.nxt = nxt
        self.key = np.empty(new_cap, dtype=np.float32)
        self.mirror = np.zeros((rgrrt.MIRROR_ROWS, new_cap), dtype=np.float32)  # grow() fills it
        return True

    def set_bound(self, c_max: float, reuse: bool) -> None:
        """Apply a new cost bound: prune (reuse) or restart cold from the root."""
        self.prep.prm[rgrrt.P_CMAX] = c_max
        if not reuse:
            self.reset_tree()
            return
        lb = np.zeros(self.n)
        if self.prep.prm[rgrrt.P_LB_ENTRIES] != 0.0:
            pos = self.F[rgrrt.PX : rgrrt.PZ + 1, : self.n].T
            lb = np.min(
                np.linalg.norm(pos[:, None, :] - self.prep.entries[None, :, :], axis=2), axis=1
            )
        max_len = float(self.prep.prm[rgrrt.P_MAX_LEN])
        is_length = self.prep.prm[rgrrt.P_INFORMED] != 0.0  # set for the length objective only
        self.n = int(rgrrt.prune(self.F, self.parent, self.n, c_max, max_len, lb, is_length))
        self._rebuild_grid()

    def close(self) -> None:
        """Nothing to release: the tree is plain numpy arrays."""

    def set_guide(self, points_mm: np.ndarray) -> None:
        """Points of the best plan so far: a fraction of the samples are drawn near them."""
        self.guide = np.ascontiguousarray(points_mm, dtype=np.float64).reshape(-1, 3)

    def drop(self, node: int) -> None:
        """Remove a node whose plan failed certification, so it is not found again."""
        if node == 0:
            self.restart()
            return
        self.n = int(rgrrt.drop_subtree(self.F, self.parent, self.n, node))
        self._rebuild_grid()

    # ------------------------------------------------------------------ search
    def try_root(self) -> FoundPlan | None:
        """The trivial plan: one arc from the target pose to an insertion point."""
        p = self.prep
        e, cost = rgrrt.try_connect(
            self.F, 0, p.entries, p.spheres_eff, p.mesh, p.prm, p.fparams, -1
        )
        if e >= 0:
            return self._extract(0, int(e), float(cost))
        if p.prm[rgrrt.P_POSE_CONNECT] == 0.0 or self.n >= self.F.shape[1]:
            return None
        e, cost = rgrrt.pose_connect(
            self.F, 0, self.n, p.entries, p.spheres_eff, p.mesh, p.prm, p.fparams, self.rng, -1
        )
        if e < 0:
            return None
        node = self.n
        self.parent[node] = 0
        rgrrt.grid_insert(self.F, node, p.prm, self.dims, self.head, self.nxt)
        self.n += 1
        return self._extract(node, int(e), float(cost))

    def step(self, n_iterations: int, max_work: int = 1 << 62) -> FoundPlan | None:
        """Run up to n_iterations sampled tip positions (or max_work work units, see
        :func:`rgrrt.grow`); return a plan if one was found."""
        p = self.prep
        while True:
            rgrrt.grow(
                self.F, self.parent, self.n, p.entries, p.spheres_eff, p.mesh,
                p.prm, p.fparams, self.rng, n_iterations, max_work, self.out, self.dims, self.head,
                self.nxt, self.guide, self.key, self.mirror,
            )  # fmt: skip
            status, n, node, entry, done, work = (int(v) for v in self.out)
            self.n = n
            self.iterations += done
            self.work += work
            n_iterations -= done
            max_work -= work
            if status == rgrrt.ST_SOLUTION:
                cost = self._connection_cost(node, entry)
                return self._extract(node, entry, cost)
            if status == rgrrt.ST_FULL:
                if not self._grow_capacity():
                    self.restart()
                if n_iterations > 0 and max_work > 0:
                    continue
            return None

    def _connection_cost(self, node: int, entry: int) -> float:
        p = self.prep
        _e, cost = rgrrt.try_connect(
            self.F,
            node,
            p.entries,
            p.spheres_eff,
            p.mesh,
            p.prm,
            p.fparams,
            entry,
        )
        return float(cost)

    # ------------------------------------------------------------------ polishing
    def chain_of(self, found: FoundPlan) -> Chain | None:
        """The waypoints of a found plan (None for the one-arc plan), copied out of the tree so
        that they survive pruning."""
        F = self.F
        nodes: list[int] = []
        j = found.node
        while j != 0:
            nodes.append(j)
            j = int(self.parent[j])
        if not nodes:
            return None
        nodes.reverse()  # tip outward
        root = F[:, 0].copy()
        if self.prep.approach is None:
            # free tip heading: keep the found plan's (the end tangent of its last segment)
            first = nodes[0]
            last_segment = Segment(
                F[rgrrt.PX : rgrrt.PZ + 1, first].copy(),
                -F[rgrrt.UX : rgrrt.UZ + 1, first],
                F[rgrrt.ENX : rgrrt.ENZ + 1, first].copy(),
                float(F[rgrrt.EK, first]),
                float(F[rgrrt.EL, first]),
            )
            root[rgrrt.UX : rgrrt.UZ + 1] = -segment_end(last_segment)[1]
        return Chain(root, F[rgrrt.PX : rgrrt.PZ + 1, nodes].T.copy())

    def chain_through(self, segments: list[Segment]) -> Chain | None:
        """The chain of a plan for this problem that another run found (segments base -> tip,
        as reported), so that this search can polish it; None for a one-arc plan (nothing to
        move). Its junctions become the waypoints, tip outward, from this tree's root."""
        if len(segments) < 2:
            return None
        root = self.F[:, 0].copy()
        if self.prep.approach is None:
            root[rgrrt.UX : rgrrt.UZ + 1] = -segment_end(segments[-1])[1]
        waypoints_mm = np.array([seg.start_mm for seg in reversed(segments[1:])], dtype=float)
        return Chain(root, waypoints_mm)

    def polish(self, chain: Chain, n_moves: int, sigma_mm: float) -> FoundPlan | None:
        """A locally improved version of the plan through ``chain``
        (:mod:`services.planning.polish`), adopted into the tree as new nodes; None if no move
        improved it."""
        if n_moves <= 0:
            return None
        p = self.prep
        res = polish_chain(
            chain.root,
            chain.waypoints_mm,
            entries=p.entries, spheres=p.spheres_eff, mesh=p.mesh, prm=p.prm, fparams=p.fparams,
            rng=self.rng, n_moves=n_moves,
            sigma_mm=sigma_mm, by_force=p.objective.by_force,
        )  # fmt: skip
        if res is None:
            return None
        columns, entry, peak, length_mm = res
        while self.n + columns.shape[1] > self.F.shape[1]:
            if not self._grow_capacity():
                return None
        F = self.F
        node = 0
        for c in range(columns.shape[1]):
            F[:, self.n] = columns[:, c]
            self.parent[self.n] = node
            node = self.n
            rgrrt.grid_insert(F, node, p.prm, self.dims, self.head, self.nxt)
            self.n += 1
        cost = p.objective.cost(length_mm, peak)
        assert cost is not None
        return self._extract(node, entry, cost)

    # ------------------------------------------------------------------ paths
    def _extract(self, node: int, entry: int, cost: float) -> FoundPlan:
        """Reverse the tree path node -> root, prefixed by the connection arc, into segments
        base -> tip."""
        F = self.F
        e = self.prep.entries[entry]
        p = F[rgrrt.PX : rgrrt.PZ + 1, node].copy()
        if node == 0 and self.prep.approach is None:
            d = p - e
            L = float(np.linalg.norm(d))
            segs = [Segment(e.copy(), d / L, np.zeros(3), 0.0, L)]
        else:
            u = F[rgrrt.UX : rgrrt.UZ + 1, node].copy()
            k, L, _phi, nx, ny, nz, _dist = arc_to_point(
                float(p[0]), float(p[1]), float(p[2]), float(u[0]), float(u[1]), float(u[2]),
                float(e[0]), float(e[1]), float(e[2]),
            )  # fmt: skip
            nb = np.array([nx, ny, nz])
            th = k * L
            t_back = u * math.cos(th) + nb * math.sin(th)
            tangent = -t_back / np.linalg.norm(t_back)
            bend = nb * math.cos(th) - u * math.sin(th) if k > 0.0 else np.zeros(3)
            segs = [Segment(e.copy(), tangent, bend, float(k), float(L))]
        j = node
        while j != 0:
            segs.append(
                Segment(
                    F[rgrrt.PX : rgrrt.PZ + 1, j].copy(),
                    -F[rgrrt.UX : rgrrt.UZ + 1, j].copy(),
                    F[rgrrt.ENX : rgrrt.ENZ + 1, j].copy(),
                    float(F[rgrrt.EK, j]),
                    float(F[rgrrt.EL, j]),
                )
            )
            j = int(self.parent[j])
        return FoundPlan(segs, cost, node, entry)
