"""Turn a validated :class:`PlanningProblem` into the flat arrays the compiled planner reads.

Also the semantic checks the schema cannot do (target inside an obstacle, entry too close to
an obstacle, target out of reach...), raised as :class:`InvalidProblemError` with one clear
message so the CLI and the API can refuse the scene instead of searching forever.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from schemas.planning import PlanningProblem
from services.forcemodel.model import FrictionModel
from services.planning import rgrrt
from services.planning.collision import MeshArrays, empty_mesh_arrays
from services.planning.objective import Objective, objective_named

__all__ = [
    "PLANNER_MARGIN_MM",
    "InvalidProblemError",
    "ObstacleModel",
    "PreparedProblem",
    "StructureClearanceResult",
    "prepare",
]

PLANNER_MARGIN_MM = 1e-3
"""Extra clearance the search keeps beyond the required one, so that a plan built by the
compiled checks never fails the independent certification on round-off."""

GOAL_RADIUS_MM = 10.0
MIN_EDGE_MM = 0.05
GUIDE_SIGMA_MM = 4.0


class InvalidProblemError(ValueError):
    """The scene is well-formed but cannot be planned (message says why)."""

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


@dataclass(frozen=True)
class StructureClearanceResult:
    structure: str
    role: str
    min_clearance_mm: float
    min_clearance_after_exemption_mm: float


class ObstacleModel(Protocol):
    """Geometry beyond the problem's spheres (an anatomy's meshes: services.planning.meshes).

    The search reads :meth:`arrays`; submission checks use :meth:`check_endpoints`; every
    plan is certified by :meth:`certify` before it is reported.
    """

    def arrays(self, problem: PlanningProblem) -> MeshArrays:
        """The compiled search's view of the geometry for ``problem``."""
        ...

    def check_endpoints(
        self, root: np.ndarray, entries: np.ndarray, problem: PlanningProblem
    ) -> tuple[list[bool], list[str]]:
        """Usable mask over ``entries`` and the reasons for the unusable ones; raises
        :class:`InvalidProblemError` when the target or every entry is unusable."""
        ...

    def certify(
        self, pts: np.ndarray, s_mm: np.ndarray, problem: PlanningProblem
    ) -> tuple[bool, list[str], list[StructureClearanceResult]]:
        """Exact rules for a dense polyline base -> tip: (ok, reasons, clearances)."""
        ...


@dataclass
class PreparedProblem:
    problem: PlanningProblem
    friction: FrictionModel | None
    root: np.ndarray
    approach: np.ndarray | None
    entries: np.ndarray
    entry_ok: list[bool]
    spheres_eff: np.ndarray
    sphere_names: list[str]
    mesh: MeshArrays
    prm: np.ndarray
    fparams: np.ndarray
    required_mm: float
    notes: list[str] = field(default_factory=list)
    obstacles: ObstacleModel | None = None
    """The anatomy's geometry (exact certification included) when meshes are used."""

    @property
    def objective(self) -> Objective:
        return objective_named(self.problem.objective)

    def with_cmax(self, c_max: float) -> np.ndarray:
        self.prm[rgrrt.P_CMAX] = c_max
        return self.prm


def _point_mm(p: np.ndarray) -> str:
    """A point as plain numbers, ``(30.19, 1.5, 0)``: the repr of a tuple of numpy floats,
    ``(np.float64(30.19), ...)``, would reach users verbatim in CLI and HTTP messages."""
    return "(" + ", ".join(f"{float(v):g}" for v in p) + ")"


def _sphere_clearances(spheres: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Centre distance minus (radius + required): negative = violates clearance."""
    if spheres.shape[0] == 0:
        return np.zeros(0)
    return np.linalg.norm(spheres[:, :3] - p[None, :], axis=1) - spheres[:, 3]


def prepare(problem: PlanningProblem, obstacles: ObstacleModel | None = None) -> PreparedProblem:
    """Validate semantics and build the planner's arrays (meshes: see services.planning.meshes).

    The planner works in LPS only; a problem in another frame must have been converted at
    the edge (services.anatomy.frames.problem_to_lps), never silently planned as LPS.
    """
    if problem.frame != "LPS":
        raise InvalidProblemError(
            f"the problem is in {problem.frame}; convert it to LPS first "
            "(services.anatomy.frames.problem_to_lps)"
        )
    needle = problem.needle
    ins = problem.insertion
    if (
        ins.direction is not None
        and ins.max_angle_deg == 0.0
        and (problem.options.algorithm != "rg-rrt")
    ):
        raise InvalidProblemError(
            f"algorithm {problem.options.algorithm!r} joins insertion points by single arcs and "
            "cannot meet an exact insertion pose (insertion.max_angle_deg 0); use 'rg-rrt'"
        )
    req = needle.required_centreline_distance_mm
    kmax = needle.kappa_max_per_mm
    root = np.array(problem.target.position_mm, dtype=np.float64)
    approach = (
        None
        if problem.target.approach_direction is None
        else np.array(problem.target.approach_direction, dtype=np.float64)
    )
    spheres = np.array(
        [[*s.center_mm, s.radius_mm + req + PLANNER_MARGIN_MM] for s in problem.spheres],
        dtype=np.float64,
    ).reshape(-1, 4)
    names = [s.name or f"sphere[{i}]" for i, s in enumerate(problem.spheres)]
    notes: list[str] = []

    clear_t = _sphere_clearances(spheres, root)
    if clear_t.size and clear_t.min() < 0.0:
        i = int(np.argmin(clear_t))
        raise InvalidProblemError(
            f"target {_point_mm(root)} is inside {names[i]} or closer to it than the required "
            f"{req:g} mm (needle radius + clearance)"
        )
    entries_all = np.array(problem.insertion.entry_points_mm(), dtype=np.float64).reshape(-1, 3)
    ok: list[bool] = []
    reasons: list[str] = []
    lo = np.array(problem.workspace.min_mm)
    hi = np.array(problem.workspace.max_mm)
    for e in entries_all:
        c = _sphere_clearances(spheres, e)
        if c.size and c.min() < 0.0:
            ok.append(False)
            reasons.append(
                f"entry {_point_mm(e)} is inside or too close to {names[int(np.argmin(c))]}"
            )
        elif not (np.all(e >= lo) and np.all(e <= hi)):
            ok.append(False)
            reasons.append(f"entry {_point_mm(e)} lies outside the workspace")
        elif np.linalg.norm(e - root) < 1e-6:
            ok.append(False)
            reasons.append(f"entry {_point_mm(e)} coincides with the target")
        elif np.linalg.norm(e - root) > needle.max_length_mm:
            ok.append(False)
            reasons.append(
                f"entry {_point_mm(e)} is {np.linalg.norm(e - root):.1f} mm from the target, "
                f"beyond max_length_mm {needle.max_length_mm:g}"
            )
        else:
            ok.append(True)
    if not any(ok):
        raise InvalidProblemError("no usable insertion point: " + "; ".join(reasons))
    if not all(ok):
        notes.append(f"{ok.count(False)} insertion candidate(s) unusable: " + "; ".join(reasons))
    entries = entries_all[np.array(ok)]

    friction: FrictionModel | None = None
    if problem.friction is not None:
        friction = problem.friction.to_model().with_kappa_max(kmax)
    fparams = friction.kernel_params() if friction is not None else np.zeros(0)

    if obstacles is None:
        mesh = empty_mesh_arrays()
    else:
        mesh = obstacles.arrays(problem)
        mask, bad = obstacles.check_endpoints(root, entries, problem)
        if not all(mask):
            notes.append(f"{len(bad)} insertion candidate(s) unusable: " + "; ".join(bad))
            entries = entries[np.array(mask)]

    prm = np.zeros(rgrrt.N_PRM)
    prm[rgrrt.P_KMAX] = kmax
    prm[rgrrt.P_MAX_LEN] = needle.max_length_mm
    prm[rgrrt.P_CMAX] = math.inf
    objective = objective_named(problem.objective)
    prm[rgrrt.P_OBJECTIVE] = objective.kernel_code
    prm[rgrrt.P_GOAL_BIAS] = problem.options.goal_bias
    prm[rgrrt.P_MAX_STEP] = problem.options.max_step_mm
    prm[rgrrt.P_WLO : rgrrt.P_WLO + 3] = lo
    prm[rgrrt.P_WHI : rgrrt.P_WHI + 3] = hi
    if ins.direction is not None:
        prm[rgrrt.P_HAS_DIR] = 1.0
        prm[rgrrt.P_DIR : rgrrt.P_DIR + 3] = ins.direction
        prm[rgrrt.P_COS_MAX] = math.cos(math.radians(ins.max_angle_deg))
        prm[rgrrt.P_EXACT_DIR] = 1.0 if ins.max_angle_deg == 0.0 else 0.0
        narrow = ins.max_angle_deg <= rgrrt.POSE_CONNECT_MAX_DEG
        prm[rgrrt.P_POSE_CONNECT] = 1.0 if narrow else 0.0
    prm[rgrrt.P_ROOT_FREE] = 1.0 if approach is None else 0.0
    prm[rgrrt.P_GOAL_RADIUS] = GOAL_RADIUS_MM
    informed = objective.informed_sampling and problem.options.informed_sampling
    prm[rgrrt.P_INFORMED] = 1.0 if informed else 0.0
    prm[rgrrt.P_MIN_EDGE] = MIN_EDGE_MM
    prm[rgrrt.P_LB_ENTRIES] = 1.0 if entries.shape[0] <= 64 else 0.0
    prm[rgrrt.P_PARENT_RADIUS] = problem.options.parent_radius_mm
    prm[rgrrt.P_GUIDE_BIAS] = problem.options.guide_bias
    prm[rgrrt.P_GUIDE_SIGMA] = GUIDE_SIGMA_MM
    return PreparedProblem(
        problem=problem,
        friction=friction,
        root=root,
        approach=approach,
        entries=entries,
        entry_ok=ok,
        spheres_eff=spheres,
        sphere_names=names,
        mesh=mesh,
        prm=prm,
        fparams=fparams,
        required_mm=req,
        notes=notes,
        obstacles=obstacles,
    )
