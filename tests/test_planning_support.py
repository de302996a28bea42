"""Independent re-check of reported plans, used by the planning tests.

Nothing here imports the planner's geometry, certification or the force model: arcs are
rebuilt with Rodrigues' rotation about the binormal, sphere clearance is bounded from dense
samples (distance is 1-Lipschitz along the arc), and the force cost is recomputed from the
the closed-form step (docs/science.md) with its own two-chain bookkeeping.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np

from schemas.planning import PlanningProblem, Solution

ROT_FRACTION = 0.9
NOROT_FRACTION = 0.1


def _rotate(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' rotation of v about the unit axis."""
    c, s = math.cos(angle), math.sin(angle)
    return v * c + np.cross(axis, v) * s + axis * float(np.dot(axis, v)) * (1.0 - c)


def arc_state(
    p: np.ndarray, t: np.ndarray, n: np.ndarray, k: float, s: float
) -> tuple[np.ndarray, np.ndarray]:
    """Point and tangent after arc length s: rotate about the centre of curvature."""
    if k == 0.0:
        return p + s * t, t.copy()
    b = np.cross(t, n)
    centre = p + n / k
    q = centre + _rotate(p - centre, b, k * s)
    return q, _rotate(t, b, k * s)


def force_cost(
    lengths: list[float], curvatures: list[float], fr: dict[str, Any], kmax: float
) -> float:
    """Peak k*n over a base->tip path, docs/science.md (two chains for double models)."""

    def step(n_end: float, length: float, k: float, mu: float, fc: float) -> float:
        if k == 0.0:
            return n_end + mu * fc * length
        return -fc / k + (n_end + fc / k) * math.exp(mu * k * length)

    double = fr["kind"] == "double"
    chains = [
        [fr["pierce_force_rot_mN"], fr["mu_rot"], fr["f_c_rot_mN_per_mm"], None],
        [fr["pierce_force_norot_mN"], fr["mu_norot"], fr["f_c_norot_mN_per_mm"], None],
    ]
    peak = 0.0
    for length, k in zip(reversed(lengths), reversed(curvatures), strict=True):
        for idx, chain in enumerate(chains):
            if not double and idx == 1:
                continue
            in_state = (k <= ROT_FRACTION * kmax) if idx == 0 else (k >= NOROT_FRACTION * kmax)
            if not double:
                in_state = True
            if chain[3] is None and not in_state:
                continue
            start = chain[0] if chain[3] is None else chain[3]
            chain[3] = step(start, length, k, chain[1], chain[2])
            peak = max(peak, k * chain[3])
    return peak


def _refine(segs: list[Any], at: tuple[int, float], c: np.ndarray, h: float) -> float:
    """Minimum distance to c near a sample (bounded scalar minimisation on the arc)."""
    from scipy.optimize import minimize_scalar

    best = math.inf
    i0, s0 = at
    for i in {i0, max(0, i0 - 1), min(len(segs) - 1, i0 + 1)}:
        seg = segs[i]
        L = seg.length_mm
        lo, hi = (max(0.0, s0 - h), min(L, s0 + h)) if i == i0 else (0.0, L)
        if i != i0 and not ((i < i0 and s0 <= h) or (i > i0 and s0 >= segs[i0].length_mm - h)):
            continue
        if i < i0:
            lo = max(0.0, L - h)
        elif i > i0:
            hi = min(L, h)
        args = (np.array(seg.start_position_mm), np.array(seg.start_tangent),
                np.array(seg.bend_direction), seg.curvature_per_mm)  # fmt: skip

        def f(s: float, a: tuple[Any, ...] = args) -> float:
            return float(np.linalg.norm(arc_state(a[0], a[1], a[2], a[3], s)[0] - c))

        r = minimize_scalar(f, bounds=(lo, hi), method="bounded", options={"xatol": 1e-10})
        best = min(best, float(r.fun), f(lo), f(hi))
    return best


def _check_bevel(sol: Solution) -> list[str]:
    """Replaying the bevel commands from the reference direction reproduces every bend."""
    bevel = np.array(sol.reference_bevel_direction)
    t0 = np.array(sol.segments[0].start_tangent)
    if abs(np.linalg.norm(bevel) - 1.0) > 1e-9 or abs(float(np.dot(bevel, t0))) > 1e-9:
        return ["reference bevel direction not a unit normal of the insertion direction"]
    for i, seg in enumerate(sol.segments):
        t = np.array(seg.start_tangent)
        bevel = bevel - float(np.dot(bevel, t)) * t
        bevel /= np.linalg.norm(bevel)
        bevel = _rotate(bevel, t, seg.commands.bevel_angle_change_rad)
        if seg.curvature_per_mm > 0.0:
            if np.linalg.norm(bevel - np.array(seg.bend_direction)) > 1e-6:
                return [f"bevel commands do not reproduce the bend of segment {i}"]
            # the bevel turns with the curve: rotate about the binormal by k L
            b = np.cross(t, bevel)
            bevel = _rotate(bevel, b, seg.curvature_per_mm * seg.length_mm)
        elif seg.commands.bevel_angle_change_rad != 0.0:
            return [f"straight segment {i} rotates the bevel"]
    return []


def check_solution(
    sol: Solution, problem: PlanningProblem, *, sample_mm: float = 0.05
) -> list[str]:
    """All violated rules of a reported plan (empty list = plan is valid)."""
    bad: list[str] = []
    needle = problem.needle
    kmax = needle.kappa_max_per_mm
    segs = sol.segments
    if not segs:
        return ["no segments"]
    entries = [np.array(e) for e in problem.insertion.entry_points_mm()]
    start = np.array(segs[0].start_position_mm)
    if min(float(np.linalg.norm(start - e)) for e in entries) > 1e-6:
        bad.append("does not start at an insertion point")
    if problem.insertion.direction is not None and problem.insertion.max_angle_deg == 0.0:
        gap = float(np.linalg.norm(np.array(segs[0].start_tangent) - problem.insertion.direction))
        if gap > 1e-9:
            bad.append(f"first tangent {gap:.3g} off the fixed insertion direction")
    elif problem.insertion.direction is not None:
        ang = math.degrees(
            math.acos(min(1.0, float(np.dot(segs[0].start_tangent, problem.insertion.direction))))
        )
        if ang > problem.insertion.max_angle_deg + 1e-6:
            bad.append(f"insertion angle {ang}")
        if sol.insertion_angle_deg is None or abs(sol.insertion_angle_deg - ang) > 1e-6:
            bad.append("reported insertion angle wrong")
    samples: list[np.ndarray] = []
    where: list[tuple[int, float]] = []
    p = start
    t = np.array(segs[0].start_tangent)
    total = 0.0
    for i, seg in enumerate(segs):
        sp = np.array(seg.start_position_mm)
        st = np.array(seg.start_tangent)
        n = np.array(seg.bend_direction)
        k = seg.curvature_per_mm
        if np.linalg.norm(sp - p) > 1e-6 or np.linalg.norm(st - t) > 1e-6:
            bad.append(f"discontinuity before segment {i}")
        if k > kmax * (1 + 1e-12) or k < 0:
            bad.append(f"segment {i} curvature {k}")
        if k > 0 and (abs(np.linalg.norm(n) - 1) > 1e-9 or abs(np.dot(n, st)) > 1e-9):
            bad.append(f"segment {i} bend direction")
        if abs(seg.commands.duty_cycle - k / kmax) > 1e-9:
            bad.append(f"segment {i} duty cycle")
        m = max(1, math.ceil(seg.length_mm / sample_mm))
        for j in range(m + 1):
            samples.append(arc_state(sp, st, n, k, seg.length_mm * j / m)[0])
            where.append((i, seg.length_mm * j / m))
        p, t = arc_state(sp, st, n, k, seg.length_mm)
        total += seg.length_mm
    bad.extend(_check_bevel(sol))
    target = np.array(problem.target.position_mm)
    if np.linalg.norm(p - target) > problem.target.position_tolerance_mm + 1e-6:
        bad.append(f"tip misses target by {np.linalg.norm(p - target)}")
    approach = problem.target.approach_direction
    if approach is not None and np.linalg.norm(t - np.array(approach)) > 1e-5:
        bad.append("tip heading differs from the approach direction")
    if total > needle.max_length_mm + 1e-9:
        bad.append("too long")
    if abs(total - sol.cost.length_mm) > 1e-6:
        bad.append("reported length wrong")
    pts = np.array(sol.points_mm)
    if np.linalg.norm(pts[0] - start) > 1e-6 or np.linalg.norm(pts[-1] - p) > 1e-6:
        bad.append("polyline endpoints")
    if np.max(np.linalg.norm(np.diff(pts, axis=0), axis=1)) > 0.5 + 1e-9:
        bad.append("polyline spacing > 0.5 mm")
    dense = np.array(samples)
    # every polyline point lies on the path
    d_on = np.min(np.linalg.norm(pts[:, None, :] - dense[None, ::1, :], axis=2), axis=1)
    if d_on.max() > sample_mm:
        bad.append("polyline off the arcs")
    lo = np.array(problem.workspace.min_mm) - 1e-6
    hi = np.array(problem.workspace.max_mm) + 1e-6
    if np.any(dense < lo) or np.any(dense > hi):
        bad.append("leaves the workspace")
    req = needle.required_centreline_distance_mm
    worst = math.inf
    for sph in problem.spheres:
        c = np.array(sph.center_mm)
        dists = np.linalg.norm(dense - c, axis=1)
        best = int(np.argmin(dists))
        d = float(dists[best]) - 0.5 * sample_mm  # 1-Lipschitz bound between samples
        if d - sph.radius_mm < req + sample_mm:
            d = _refine(segs, where[best], c, sample_mm)
        clear = d - sph.radius_mm
        worst = min(worst, float(dists[best]) - sph.radius_mm)
        if clear < req - 1e-9:
            bad.append(f"too close to sphere at {sph.center_mm}: {clear - req}")
    reported = sol.cost.min_clearance_mm
    # reported clearance is the needle surface's: centreline distance minus the radius
    if (
        problem.spheres
        and reported is not None
        and abs(reported - (worst - 0.5 * needle.outer_diameter_mm)) > sample_mm
    ):
        bad.append("reported clearance inconsistent")
    if problem.friction is not None:
        f = force_cost(
            [s.length_mm for s in segs],
            [s.curvature_per_mm for s in segs],
            problem.friction.model_dump(),
            kmax,
        )
        rep = sol.cost.max_normal_force_mN_per_mm
        if rep is None or abs(f - rep) > 1e-9 * max(1.0, f):
            bad.append(f"force {rep} != recomputed {f}")
    return bad


def improvement_failures(solutions: list[Solution], objective: str, eps: float = 0.0) -> list[str]:
    """Consecutive solutions whose objective value is not lower by the factor 1 + eps (the
    anytime contract); empty = every solution improves."""
    values = [
        float(s.cost.max_normal_force_mN_per_mm or math.inf)
        if objective == "force"
        else s.cost.length_mm
        for s in solutions
    ]
    return [
        f"solution {i}: {b!r} after {a!r}"
        for i, (a, b) in enumerate(itertools.pairwise(values), start=1)
        if not (b < a and b <= a / (1.0 + eps) * (1.0 + 1e-12))
    ]
