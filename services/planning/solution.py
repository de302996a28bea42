"""Build the wire :class:`Solution` from certified segments (base -> tip)."""

from __future__ import annotations

import math

import numpy as np

from schemas.planning import (
    Cost,
    ForceProfile,
    SegmentCommands,
    SegmentOut,
    Solution,
    SolutionTissues,
    StructureClearance,
)
from services.planning.geometry import Segment, bevel_commands
from services.planning.verify import Certificate

__all__ = ["MAX_REPORTED_SPHERES", "build_solution"]

MAX_REPORTED_SPHERES = 50
"""Sphere clearances reported per plan: all if at most this many, else the nearest ones
(every sphere is still certified)."""


def _vec(a: np.ndarray) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))


def build_solution(
    *,
    index: int,
    found_at_s: float,
    iteration: int,
    objective: str,
    segments: list[Segment],
    cert: Certificate,
    kappa_max_per_mm: float,
    tissues: SolutionTissues | None = None,
) -> Solution:
    ref, changes = bevel_commands(segments)
    segs_out: list[SegmentOut] = []
    for seg, change in zip(segments, changes, strict=True):
        duty = min(1.0, max(0.0, seg.curvature_per_mm / kappa_max_per_mm))
        segs_out.append(
            SegmentOut(
                start_position_mm=_vec(seg.start_mm),
                start_tangent=_vec(seg.tangent),
                bend_direction=_vec(seg.bend) if seg.curvature_per_mm > 0.0 else (0.0, 0.0, 0.0),
                length_mm=seg.length_mm,
                curvature_per_mm=seg.curvature_per_mm,
                commands=SegmentCommands(
                    bevel_angle_change_rad=change,
                    duty_cycle=duty,
                    spinning=duty < 1.0 - 1e-12,
                ),
            )
        )
    profile = None
    if cert.evaluation is not None:
        prof = cert.evaluation.profile
        profile = ForceProfile(
            s_mm=[float(v) for v in prof.s_mm],
            n_mN=[float(v) for v in prof.n_mN],
            normal_force_mN_per_mm=[float(v) for v in prof.normal_force_mN_per_mm],
        )
    spheres = [c for c in cert.clearances if c.role == "sphere"]
    others = [c for c in cert.clearances if c.role != "sphere"]
    if len(spheres) > MAX_REPORTED_SPHERES:
        spheres = sorted(spheres, key=lambda c: c.min_clearance_mm)[:MAX_REPORTED_SPHERES]
    clearances = [
        StructureClearance(
            structure=c.structure,
            role=c.role,  # type: ignore[arg-type]
            min_clearance_mm=c.min_clearance_mm,
            min_clearance_after_exemption_mm=c.min_clearance_after_exemption_mm,
        )
        for c in [*others, *spheres]
    ]
    candidates = [
        (c.min_clearance_after_exemption_mm, c.structure)
        for c in cert.clearances
        if c.role != "boundary" and math.isfinite(c.min_clearance_after_exemption_mm)
    ]
    nearest = min(candidates)[1] if candidates else None
    return Solution(
        index=index,
        found_at_s=found_at_s,
        iteration=iteration,
        objective=objective,  # type: ignore[arg-type]
        segments=segs_out,
        points_mm=[_vec(p) for p in cert.points_mm],
        cost=Cost(
            max_normal_force_mN_per_mm=cert.max_normal_force_mN_per_mm,
            length_mm=cert.length_mm,
            min_clearance_mm=cert.min_clearance_mm
            if math.isfinite(cert.min_clearance_mm)
            else None,
        ),
        profile=profile,
        clearance_per_structure=clearances,
        nearest_structure=nearest,
        entry_point_mm=_vec(segments[0].start_mm),
        insertion_direction=_vec(segments[0].tangent),
        insertion_angle_deg=cert.insertion_angle_deg,
        reference_bevel_direction=_vec(ref),
        tissues=tissues,
    )
