"""What every export is drawn from: the solution's polyline with a value per point.

Built once per request from the stored solution, the needle's radius and (for per-point
clearance) the scene's spheres, so the formats differ only in how they write it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from schemas.planning import Solution, SphereObstacle
from services.planning.track import point_arc_lengths_mm, profile_along

__all__ = ["NeedleTrack", "needle_track"]

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class NeedleTrack:
    name: str
    """Shown by the reading software (markup name, ROI name, file headers)."""
    points_mm: FloatArray
    """(n, 3) centreline base -> tip, the solution's ``points_mm`` as stored."""
    s_mm: FloatArray
    """Arc length of each point (0 at the entry, the path's length at the tip)."""
    radius_mm: float
    """Outer radius of the needle (the tube exports)."""
    normal_force_mN_per_mm: FloatArray | None
    """Modelled shaft-to-tissue normal force at each point; None without a force profile."""
    axial_force_mN: FloatArray | None
    """Axial force n(s) in the shaft at each point; None without a force profile."""
    clearance_mm: FloatArray | None
    """Needle surface to the nearest sphere at each point; None when not computed (scenes
    without spheres, and anatomy meshes, whose per-structure minimum is in the solution)."""
    length_mm: float
    max_normal_force_mN_per_mm: float | None
    min_clearance_mm: float | None
    """The solution's certified minimum over all obstacles."""


def _sphere_clearance_mm(
    points: FloatArray, spheres: Sequence[SphereObstacle], radius_mm: float
) -> FloatArray | None:
    if not spheres:
        return None
    centres = np.array([s.center_mm for s in spheres], dtype=np.float64)
    radii = np.array([s.radius_mm for s in spheres], dtype=np.float64)
    out = np.full(points.shape[0], np.inf)
    for start in range(0, centres.shape[0], 256):  # bounded memory for many spheres
        c, r = centres[start : start + 256], radii[start : start + 256]
        d = np.linalg.norm(points[:, None, :] - c[None, :, :], axis=2) - r[None, :]
        out = np.minimum(out, d.min(axis=1))
    return out - radius_mm


def needle_track(
    solution: Solution,
    *,
    name: str,
    outer_diameter_mm: float,
    spheres: Sequence[SphereObstacle] = (),
) -> NeedleTrack:
    points = np.asarray(solution.points_mm, dtype=np.float64).reshape(-1, 3)
    radius = 0.5 * outer_diameter_mm
    prof = solution.profile
    return NeedleTrack(
        name=name,
        points_mm=points,
        s_mm=point_arc_lengths_mm(solution),
        radius_mm=radius,
        normal_force_mN_per_mm=None
        if prof is None
        else profile_along(solution, prof.normal_force_mN_per_mm),
        axial_force_mN=None if prof is None else profile_along(solution, prof.n_mN),
        clearance_mm=_sphere_clearance_mm(points, spheres, radius),
        length_mm=solution.cost.length_mm,
        max_normal_force_mN_per_mm=solution.cost.max_normal_force_mN_per_mm,
        min_clearance_mm=solution.cost.min_clearance_mm,
    )
