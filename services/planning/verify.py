"""Independent certification of a plan before it is reported.

Nothing here reuses the compiled search code: geometry is re-derived from the segments with
numpy (:mod:`services.planning.geometry`), sphere clearance uses its own closed form, the
force cost is recomputed over the whole path with the force model's ``evaluate``, and meshes
are checked exactly by the anatomy layer (python-fcl) when present. A plan that fails any
check is never reported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.forcemodel.evaluate import ForceEvaluation, evaluate
from services.forcemodel.path import SegmentPath
from services.planning.geometry import DEFAULT_SPACING_MM, Segment, dense_points, segment_end
from services.planning.problem import PreparedProblem, StructureClearanceResult

__all__ = ["Certificate", "StructureClearanceResult", "certify_plan", "sphere_arc_distances"]

POS_TOL_MM = 1e-6
DIR_TOL = 1e-6
EXACT_POSE_TOL = 1e-9
"""A fixed insertion pose (max_angle_deg 0): largest |first tangent - direction| certified."""
REL_COST_TOL = 1e-9


@dataclass
class Certificate:
    ok: bool
    reasons: list[str]
    length_mm: float
    max_normal_force_mN_per_mm: float | None
    min_clearance_mm: float
    clearances: list[StructureClearanceResult]
    points_mm: np.ndarray
    s_mm: np.ndarray
    evaluation: ForceEvaluation | None
    insertion_angle_deg: float | None
    entry_index: int
    notes: list[str] = field(default_factory=list)


def sphere_arc_distances(seg: Segment, centres: np.ndarray) -> np.ndarray:
    """Exact distance from each centre (m, 3) to the segment's arc, vectorised.

    In the arc's own frame (t, n, b = t x n) with v = c - p: the circle's closest point has
    angle theta = atan2(k v.t, 1 - k v.n); the distance to the full circle is
    sqrt((v.b)^2 + delta^2) with delta = rho - R written as
    (k (vt^2 + vn^2) - 2 vn) / (1 + k rho), which stays exact as k -> 0. Outside the arc's
    angular range the nearer endpoint is the answer.
    """
    p = seg.start_mm
    t = seg.tangent
    k = seg.curvature_per_mm
    L = seg.length_mm
    v = centres - p[None, :]
    end = segment_end(seg)[0]
    d_start = np.linalg.norm(v, axis=1)
    d_end = np.linalg.norm(centres - end[None, :], axis=1)
    ends = np.minimum(d_start, d_end)
    vt = v @ t
    if k == 0.0:
        s = np.clip(vt, 0.0, L)
        q = p[None, :] + s[:, None] * t[None, :]
        return np.linalg.norm(centres - q, axis=1)
    n = seg.bend
    b = np.cross(t, n)
    vn = v @ n
    vb = v @ b
    k_rho = np.hypot(1.0 - k * vn, k * vt)
    delta = (k * (vt * vt + vn * vn) - 2.0 * vn) / (1.0 + k_rho)
    inner = np.sqrt(vb * vb + delta * delta)
    theta = np.arctan2(k * vt, 1.0 - k * vn)
    on_arc = (theta >= 0.0) & (theta <= k * L)
    return np.where(on_arc, np.minimum(inner, ends), ends)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(np.clip(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)), -1.0, 1.0))
    return math.degrees(math.acos(c))


def certify_plan(
    prep: PreparedProblem,
    segments: list[Segment],
    *,
    claimed_cost: float | None = None,
    cost_bound: float = math.inf,
    spacing_mm: float = DEFAULT_SPACING_MM,
) -> Certificate:
    """Re-check every rule a reported plan must satisfy; ``ok`` is False with reasons if not.

    ``cost_bound``: the plan's objective value must be strictly below it (strict improvement).
    """
    problem = prep.problem
    needle = problem.needle
    reasons: list[str] = []
    kmax = needle.kappa_max_per_mm
    if not segments:
        reasons.append("plan has no segments")
        return Certificate(False, reasons, 0.0, None, -math.inf, [], np.zeros((0, 3)), np.zeros(0),
                           None, None, -1)  # fmt: skip
    for i, seg in enumerate(segments):
        if not (seg.length_mm > 0.0 and math.isfinite(seg.length_mm)):
            reasons.append(f"segment {i}: length {seg.length_mm!r} not positive")
        if not (0.0 <= seg.curvature_per_mm <= kmax * (1.0 + 1e-12)):
            reasons.append(
                f"segment {i}: curvature {seg.curvature_per_mm!r} exceeds kappa_max {kmax}"
            )
        if abs(np.linalg.norm(seg.tangent) - 1.0) > DIR_TOL:
            reasons.append(f"segment {i}: tangent not unit")
        if seg.curvature_per_mm > 0.0 and (
            abs(np.linalg.norm(seg.bend) - 1.0) > DIR_TOL
            or abs(np.dot(seg.bend, seg.tangent)) > DIR_TOL
        ):
            reasons.append(f"segment {i}: bend direction not a unit normal")
    for i in range(len(segments) - 1):
        p, t, _ = segment_end(segments[i])
        nxt = segments[i + 1]
        if np.linalg.norm(p - nxt.start_mm) > POS_TOL_MM:
            reasons.append(
                f"position jump {np.linalg.norm(p - nxt.start_mm):.3g} mm after segment {i}"
            )
        if np.linalg.norm(t - nxt.tangent) > DIR_TOL:
            reasons.append(f"tangent jump {np.linalg.norm(t - nxt.tangent):.3g} after segment {i}")
    start = segments[0].start_mm
    dists = np.linalg.norm(prep.entries - start[None, :], axis=1)
    entry_index = int(np.argmin(dists))
    if dists[entry_index] > POS_TOL_MM:
        reasons.append(f"plan starts {dists[entry_index]:.3g} mm away from every insertion point")
    ins = problem.insertion
    angle: float | None = None
    if ins.direction is not None:
        angle = _angle_deg(segments[0].tangent, np.array(ins.direction))
        if ins.max_angle_deg == 0.0:
            gap = float(np.linalg.norm(segments[0].tangent - np.array(ins.direction)))
            if gap > EXACT_POSE_TOL:
                reasons.append(
                    f"first tangent differs from the fixed insertion direction by {gap:.3g} "
                    f"(allowed {EXACT_POSE_TOL:g})"
                )
        elif angle > ins.max_angle_deg + 1e-9:
            reasons.append(
                f"insertion angle {angle:.3f} deg exceeds max_angle_deg {ins.max_angle_deg:g}"
            )
    tip, tip_t, _ = segment_end(segments[-1])
    tip_err = float(np.linalg.norm(tip - prep.root))
    if tip_err > problem.target.position_tolerance_mm + POS_TOL_MM:
        reasons.append(f"tip ends {tip_err:.3g} mm from the target")
    if prep.approach is not None and np.linalg.norm(tip_t - prep.approach) > 1e-5:
        reasons.append(
            f"tip heading off the approach direction by {_angle_deg(tip_t, prep.approach):.4f} deg"
        )
    length = float(sum(s.length_mm for s in segments))
    if length > needle.max_length_mm * (1.0 + 1e-12):
        reasons.append(f"length {length:.3f} mm exceeds max_length_mm {needle.max_length_mm:g}")

    pts, s_mm = dense_points(segments, spacing_mm)
    gaps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    if gaps.size and gaps.max() > spacing_mm + 1e-9:
        reasons.append(f"polyline spacing {gaps.max():.4f} mm exceeds {spacing_mm}")
    lo = np.array(problem.workspace.min_mm)
    hi = np.array(problem.workspace.max_mm)
    if np.any(pts < lo[None, :] - 1e-9) or np.any(pts > hi[None, :] + 1e-9):
        reasons.append("plan leaves the workspace")

    radius = 0.5 * needle.outer_diameter_mm
    req_surface = needle.clearance_mm
    clearances: list[StructureClearanceResult] = []
    min_clear = math.inf
    if problem.spheres:
        centres = np.array([s.center_mm for s in problem.spheres])
        radii = np.array([s.radius_mm for s in problem.spheres])
        d = np.full(len(problem.spheres), math.inf)
        for seg in segments:
            d = np.minimum(d, sphere_arc_distances(seg, centres))
        clear = d - radii - radius
        for i in (int(v) for v in np.flatnonzero(clear < req_surface)):
            reasons.append(
                f"{prep.sphere_names[i]}: clearance {clear[i]:.4f} mm "
                f"below the required {req_surface:g} mm"
            )
        for i, c in enumerate(clear):
            clearances.append(
                StructureClearanceResult(prep.sphere_names[i], "sphere", float(c), float(c))
            )
        min_clear = min(min_clear, float(clear.min()))
    if prep.obstacles is not None:
        mesh_ok, mesh_reasons, mesh_clear = prep.obstacles.certify(pts, s_mm, problem)
        if not mesh_ok:
            reasons.extend(mesh_reasons)
        for c in mesh_clear:
            clearances.append(c)
            if c.role == "obstacle":
                min_clear = min(min_clear, c.min_clearance_after_exemption_mm)

    evaluation: ForceEvaluation | None = None
    force: float | None = None
    if prep.friction is not None:
        path = SegmentPath(
            length_mm=np.array([s.length_mm for s in segments]),
            curvature_per_mm=np.array([s.curvature_per_mm for s in segments]),
        )
        evaluation = evaluate(path, prep.friction, samples_per_mm=1.0)
        force = evaluation.max_normal_force_mN_per_mm
    value = prep.objective.cost(length, force)
    if value is None:
        reasons.append("force objective without friction parameters")
    else:
        if claimed_cost is not None and abs(value - claimed_cost) > REL_COST_TOL * max(
            1.0, abs(value)
        ):
            reasons.append(f"recomputed cost {value!r} differs from the planner's {claimed_cost!r}")
        if not value < cost_bound:
            reasons.append(f"cost {value!r} does not improve on the bound {cost_bound!r}")
    return Certificate(
        ok=not reasons,
        reasons=reasons,
        length_mm=length,
        max_normal_force_mN_per_mm=force,
        min_clearance_mm=min_clear,
        clearances=clearances,
        points_mm=pts,
        s_mm=s_mm,
        evaluation=evaluation,
        insertion_angle_deg=angle,
        entry_index=entry_index,
    )
