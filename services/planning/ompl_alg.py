"""OMPL as an alternative ALG inside Algorithm 1: control-based ``oc.RRT`` with a needle propagator.

The search is backward from the target pose, like the native planner. A state is
(tip position, backward direction, force-chain state, length) packed into one
``RealVectorStateSpace(12)``; the non-position entries are scaled by powers of two (exact) so
OMPL's Euclidean nearest-neighbour distance is, in effect, the position distance (RG-RRT's
metric without its reachability filter). A control is (curvature in [0, kappa_max], bend angle
about the direction) applied for a duration = arc length; each propagation step is one arc,
checked exactly with the native clearance kernel and extended with ``extend_chain_state``.
The validity checker rejects states whose cost exceeds c_max or whose length exceeds the
needle's; the goal is "one admissible arc reaches an insertion point" (the native connection
test). Each round of Algorithm 1 restarts OMPL cold: its tree cannot be pruned from Python.

Python callbacks (propagator, validity, goal) cost ~1 us each plus the kernel, which is why
this ALG is much slower per iteration than the compiled RG-RRT (see bench/planner_ompl.py).
Limitation: a free target heading is replaced by the heading toward the nearest entry.
"""

from __future__ import annotations

import gc
import math

import numpy as np
from numba import njit
from ompl import base as ob
from ompl import control as oc
from ompl import util as ou

from services.forcemodel.kernels import extend_chain_state
from services.geometry import perpendicular_frame_np
from services.planning import rgrrt
from services.planning.arcs import _offsets, perpendicular_frame
from services.planning.collision import MeshArrays
from services.planning.geometry import Segment
from services.planning.problem import PreparedProblem
from services.planning.search import Chain, FoundPlan, RgRrtSearch

__all__ = ["OmplRrtSearch"]

S_DIR = 2.0**-20
S_AUX = 2.0**-40
STEP_MM = 5.0
MAX_STEPS = 8
_DIM = 12


@njit(cache=True, nogil=True)
def _propagate_kernel(
    v: np.ndarray,
    k: float,
    psi: float,
    duration: float,
    spheres: np.ndarray,
    mesh: MeshArrays,
    prm: np.ndarray,
    fparams: np.ndarray,
) -> np.ndarray:
    """One propagation step on a packed state (see module docstring); returns the new state,
    with an infinite length if the arc violates clearance or leaves the workspace."""
    out = np.empty(_DIM)
    ux = v[3] / S_DIR
    uy = v[4] / S_DIR
    uz = v[5] / S_DIR
    inv = 1.0 / math.sqrt(ux * ux + uy * uy + uz * uz)
    ux *= inv
    uy *= inv
    uz *= inv
    # frame perpendicular to u with helper axis z (then x): axes relabelled (z, x, y)
    az, ax, ay, bz, bx, by = perpendicular_frame(uz, ux, uy)
    c = math.cos(psi)
    s = math.sin(psi)
    nx = ax * c + bx * s
    ny = ay * c + by * s
    nz = az * c + bz * s
    if k == 0.0:
        nx, ny, nz = 0.0, 0.0, 0.0
    sa, sb = _offsets(k, duration)
    qx = v[0] + ux * sa + nx * sb
    qy = v[1] + uy * sa + ny * sb
    qz = v[2] + uz * sa + nz * sb
    th = k * duration
    ct = math.cos(th)
    st = math.sin(th)
    free = rgrrt.arc_free(
        v[0], v[1], v[2], ux, uy, uz, nx, ny, nz, k, duration, qx, qy, qz, math.inf,
        spheres, mesh, prm,
    )  # fmt: skip
    if fparams.shape[0] > 0:
        nr, nn, sr, sn, pk = extend_chain_state(
            v[6] / S_AUX, v[7] / S_AUX, v[8] != 0.0, v[9] != 0.0, v[10] / S_AUX, duration, k,
            fparams,
        )  # fmt: skip
    else:
        nr, nn, sr, sn, pk = 0.0, 0.0, False, False, 0.0
    out[0] = qx
    out[1] = qy
    out[2] = qz
    out[3] = (ux * ct + nx * st) * S_DIR
    out[4] = (uy * ct + ny * st) * S_DIR
    out[5] = (uz * ct + nz * st) * S_DIR
    out[6] = nr * S_AUX
    out[7] = nn * S_AUX
    out[8] = S_AUX if sr else 0.0
    out[9] = S_AUX if sn else 0.0
    out[10] = pk * S_AUX
    out[11] = v[11] + duration * S_AUX if free else math.inf
    return out


@njit(cache=True, nogil=True)
def _connect_kernel(
    v: np.ndarray,
    F: np.ndarray,
    entries: np.ndarray,
    spheres: np.ndarray,
    mesh: MeshArrays,
    prm: np.ndarray,
    fparams: np.ndarray,
) -> tuple[int, float]:
    """The native one-arc connection test for a packed state (node 1 of a scratch tree)."""
    F[rgrrt.PX, 1] = v[0]
    F[rgrrt.PY, 1] = v[1]
    F[rgrrt.PZ, 1] = v[2]
    ux = v[3] / S_DIR
    uy = v[4] / S_DIR
    uz = v[5] / S_DIR
    inv = 1.0 / math.sqrt(ux * ux + uy * uy + uz * uz)
    F[rgrrt.UX, 1] = ux * inv
    F[rgrrt.UY, 1] = uy * inv
    F[rgrrt.UZ, 1] = uz * inv
    for i in range(5):
        F[rgrrt.CH_NROT + i, 1] = v[6 + i] / S_AUX
    F[rgrrt.PLEN, 1] = v[11] / S_AUX
    return rgrrt.try_connect(F, 1, entries, spheres, mesh, prm, fparams, -1)


def warmup_kernels(prep: PreparedProblem) -> None:
    """Compile this module's kernels (called by services.planning.warmup)."""
    v = np.zeros(_DIM)
    v[2] = 1.0
    v[5] = S_DIR
    _propagate_kernel(v, 0.01, 0.3, 1.0, prep.spheres_eff, prep.mesh,
                      prep.prm, prep.fparams)  # fmt: skip
    _connect_kernel(v, np.zeros((rgrrt.N_ROWS, 2)), prep.entries, prep.spheres_eff, prep.mesh,
                    prep.prm, prep.fparams)  # fmt: skip


class OmplRrtSearch:
    """OMPL oc.RRT behind the same interface as :class:`RgRrtSearch` (one solve per step)."""

    name = "ompl-rrt"

    def __init__(self, prep: PreparedProblem, seed: int) -> None:
        ou.setLogLevel(ou.LogLevel.LOG_ERROR)
        ou.RNG.setSeed(int(seed % (2**31 - 1)) + 1)
        self.prep = prep
        self.iterations = 0
        self.restarts = 0
        self.n = 1
        self.work = 0  # OMPL does not report its effort; batches are sized by iterations
        self._c_max = math.inf
        # the native search provides the one-arc connection test and path extraction
        self._native = RgRrtSearch(prep, seed)
        self._scratch = np.zeros((rgrrt.N_ROWS, 2))
        lo = np.array(prep.problem.workspace.min_mm)
        hi = np.array(prep.problem.workspace.max_mm)
        space = ob.RealVectorStateSpace(_DIM)
        b = ob.RealVectorBounds(_DIM)
        for i in range(3):
            b.setLow(i, float(lo[i]))
            b.setHigh(i, float(hi[i]))
        for i in range(3, 6):
            b.setLow(i, -S_DIR)
            b.setHigh(i, S_DIR)
        for i in range(6, _DIM):
            b.setLow(i, 0.0)
            b.setHigh(i, 1e6 * S_AUX)
        space.setBounds(b)
        cspace = oc.RealVectorControlSpace(space, 2)
        cb = ob.RealVectorBounds(2)
        cb.setLow(0, 0.0)
        cb.setHigh(0, float(prep.problem.needle.kappa_max_per_mm))
        cb.setLow(1, -math.pi)
        cb.setHigh(1, math.pi)
        cspace.setBounds(cb)
        si = oc.SpaceInformation(space, cspace)
        si.setStateValidityChecker(self._valid)
        si.setStatePropagator(self._propagate)
        si.setPropagationStepSize(STEP_MM)
        si.setMinMaxControlDuration(1, MAX_STEPS)
        si.setup()
        self.space = space
        self.si = si
        # states are allocated once and never freed (freeing from Python crashes ompl 2.0.1)
        self._start = si.allocState()
        self._tmp = si.allocState()
        self._cur = si.allocState()
        root = prep.root
        if prep.approach is not None:
            u = -prep.approach
        else:
            d = prep.entries[np.argmin(np.linalg.norm(prep.entries - root, axis=1))] - root
            u = d / np.linalg.norm(d)
        st = self._start
        for i in range(3):
            st[i] = float(root[i])
            st[3 + i] = float(u[i]) * S_DIR
        for i in range(6, _DIM):
            st[i] = 0.0
        self._root_u = u
        self._new_planner()

    # ------------------------------------------------------------------ OMPL callbacks
    def _unpack(self, s: object) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        v = list(s[0:_DIM])  # type: ignore[index]
        p = np.array(v[0:3])
        u = np.array(v[3:6]) / S_DIR
        chain = np.array(v[6:11]) / S_AUX
        return p, u / np.linalg.norm(u), chain, v[11] / S_AUX

    def _valid(self, s: object) -> bool:
        v11 = s[11]  # type: ignore[index]
        length = v11 / S_AUX
        if not length <= self.prep.problem.needle.max_length_mm:
            return False
        cost = s[10] / S_AUX if self.prep.objective.by_force else length  # type: ignore[index]
        return bool(cost <= self._c_max)

    def _propagate(self, state: object, control: object, duration: float, result: object) -> None:
        self.iterations += 1
        prep = self.prep
        out = _propagate_kernel(
            np.array(state[0:_DIM]), float(control[0]), float(control[1]), float(duration),  # type: ignore[index]
            prep.spheres_eff, prep.mesh, prep.prm, prep.fparams,
        )  # fmt: skip
        result[0:_DIM] = out.tolist()  # type: ignore[index]

    def _connect(self, s: object) -> tuple[int, float]:
        prep = self.prep
        e, c = _connect_kernel(
            np.array(s[0:_DIM]), self._scratch, prep.entries, prep.spheres_eff, prep.mesh,  # type: ignore[index]
            prep.prm, prep.fparams,
        )  # fmt: skip
        return int(e), float(c)

    def _new_planner(self) -> None:
        outer = self

        class _Goal(ob.GoalRegion):
            def __init__(self, si: object) -> None:
                super().__init__(si)
                self.setThreshold(0.0)

            def distanceGoal(self, s: object) -> float:  # noqa: N802 (OMPL API)
                e, _c = outer._connect(s)
                if e >= 0:
                    return -1.0  # satisfied (ompl tests distance < threshold = 0)
                p = np.array([s[0], s[1], s[2]])  # type: ignore[index]
                return 1.0 + float(np.min(np.linalg.norm(outer.prep.entries - p, axis=1)))

        pdef = ob.ProblemDefinition(self.si)
        pdef.addStartState(self._start)
        self._goal = _Goal(self.si)
        pdef.setGoal(self._goal)
        planner = oc.RRT(self.si)
        planner.setGoalBias(0.0)
        planner.setProblemDefinition(pdef)
        planner.setup()
        self.pdef = pdef
        self.planner = planner

    def close(self) -> None:
        """Drop the OMPL objects (the Python goal/callbacks and OMPL hold each other)."""
        for name in ("planner", "pdef", "_goal", "_start", "_tmp", "_cur", "si", "space"):
            if hasattr(self, name):
                delattr(self, name)
        gc.collect()

    # ------------------------------------------------------------------ Alg interface
    def try_root(self) -> FoundPlan | None:
        return self._native.try_root() if self.prep.approach is not None else None

    def set_bound(self, c_max: float, reuse: bool) -> None:
        self._c_max = c_max
        self.prep.prm[rgrrt.P_CMAX] = c_max
        self._native.set_bound(c_max, reuse)
        self._new_planner()

    def restart(self) -> None:
        self.restarts += 1
        self._new_planner()

    def drop(self, node: int) -> None:
        self._new_planner()

    def set_guide(self, points_mm: np.ndarray) -> None:
        """OMPL's RRT samples its own way: no guide."""

    def chain_of(self, found: FoundPlan) -> Chain | None:
        """OMPL's plans are not polished: it keeps no tree of the native search's kind."""
        return None

    def polish(self, chain: Chain, n_moves: int, sigma_mm: float) -> FoundPlan | None:
        return None

    def step(self, n_iterations: int, max_work: int = 0) -> FoundPlan | None:
        """Run OMPL until about n_iterations propagations were made, or a solution."""
        stop_at = self.iterations + max(1, n_iterations)
        ptc = ob.PlannerTerminationCondition(lambda: self.iterations >= stop_at)
        status = self.planner.solve(ptc)
        if not self.pdef.hasExactSolution() or "Exact" not in str(status):
            return None
        path = self.pdef.getSolutionPath()
        return self._extract(path)

    def _extract(self, path: object) -> FoundPlan | None:
        """Replay the controls from the root into segments (tip -> base), add the connection."""
        states = [path.getState(i) for i in range(path.getStateCount())]  # type: ignore[attr-defined]
        controls = [path.getControl(i) for i in range(path.getControlCount())]  # type: ignore[attr-defined]
        durations = [path.getControlDuration(i) for i in range(path.getControlCount())]  # type: ignore[attr-defined]
        tmp = self._tmp
        cur = self._cur
        back: list[Segment] = []
        self.si.copyState(cur, self._start)
        for c, dur in zip(controls, durations, strict=True):
            steps = max(1, round(dur / STEP_MM))
            for _ in range(steps):
                p, u, _chain, _len = self._unpack(cur)
                k = float(c[0])
                psi = float(c[1])
                a, b = perpendicular_frame_np(u, first_axis=2)  # as in the kernel
                n = a * math.cos(psi) + b * math.sin(psi) if k > 0.0 else np.zeros(3)
                self._propagate(cur, c, STEP_MM, tmp)
                q, u_new, _c2, _l2 = self._unpack(tmp)
                th = k * STEP_MM
                n_fwd = n * math.cos(th) - u * math.sin(th) if k > 0.0 else np.zeros(3)
                back.append(Segment(q, -u_new, n_fwd, k, STEP_MM))
                self.si.copyState(cur, tmp)
        del states
        e, cost = self._connect(cur)
        if e < 0:
            return None
        # the connection arc, via a one-node scratch tree of the native search
        nat = self._native
        p, u, chain, length = self._unpack(cur)
        nat.reset_tree()
        F = nat.F
        F[rgrrt.PX : rgrrt.PZ + 1, 1] = p
        F[rgrrt.UX : rgrrt.UZ + 1, 1] = u
        F[rgrrt.CH_NROT : rgrrt.CH_PEAK + 1, 1] = chain
        F[rgrrt.PLEN, 1] = length
        nat.parent[1] = 0
        nat.n = 2
        first = nat._extract(1, e, cost).segments[0]
        segs = [first, *reversed(back)]
        self.n = len(segs)
        return FoundPlan(segs, cost, -1, e)
