"""A solution's force profile placed on its polyline: the arc length of each point, and any
profile quantity at each point.

The profile is sampled on the path's own arc length (segment ends twice, where f_perp jumps);
the polyline (``Solution.points_mm``) is made of chords of the arcs, so each point's arc
length is recovered from the chords and the segments' curvatures before sampling. The plots
and the exports use this; the viewer (``viewer/src/profile.ts``) scales the chord lengths to
the path's length, which differs by less than 1e-5 of the length at the needle's curvatures.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from schemas.planning import Solution

__all__ = ["arc_lengths", "force_along", "point_arc_lengths_mm", "profile_along", "sample_profile"]

FloatArray = npt.NDArray[np.float64]

SNAP_MM = 1e-6
"""Points this close to a segment boundary are taken to lie on it (far below the spacing)."""


def sample_profile(s_mm: FloatArray, values: FloatArray, s: FloatArray) -> FloatArray:
    """Dense base->tip profile at arc lengths ``s``; where a segment boundary appears twice
    (f_perp jumps) the later sample, i.e. the next segment, wins; linear in between."""
    s_mm = np.asarray(s_mm, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    lo = np.clip(np.searchsorted(s_mm, s, side="right") - 1, 0, len(s_mm) - 1)
    hi = np.minimum(lo + 1, len(s_mm) - 1)
    ds = s_mm[hi] - s_mm[lo]
    w = np.where(ds > 0, (s - s_mm[lo]) / np.where(ds > 0, ds, 1.0), 1.0)
    out = values[lo] + (values[hi] - values[lo]) * np.clip(w, 0.0, 1.0)
    out = np.where(s <= s_mm[0], values[0], out)
    return np.where(s >= s_mm[-1], values[-1], out)


def arc_lengths(points: FloatArray) -> FloatArray:
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def point_arc_lengths_mm(solution: Solution) -> FloatArray:
    """Arc length of each polyline point, 0 at the entry and the path's length at the tip.

    Each chord of length c spans the arc 2 asin(k c / 2) / k of the segment it lies on
    (found by where the chord's middle falls), which removes the chords' shortfall (about
    k^2 c^2 / 24 of their length) instead of spreading it over the path; the remaining
    rounding is scaled away so the tip lands on the path's length."""
    chords = np.diff(np.asarray(solution.points_mm, dtype=np.float64), axis=0)
    c = np.linalg.norm(chords, axis=1)
    prof = solution.profile
    length = prof.s_mm[-1] if prof is not None and prof.s_mm else solution.cost.length_mm
    rough = np.concatenate([[0.0], np.cumsum(c)])
    if rough[-1] <= 0.0:
        return np.zeros_like(rough)
    rough *= length / rough[-1]
    ends = np.cumsum([seg.length_mm for seg in solution.segments])
    k = np.array([seg.curvature_per_mm for seg in solution.segments])
    if ends.size:
        mid = 0.5 * (rough[:-1] + rough[1:])
        k_chord = k[np.minimum(np.searchsorted(ends, mid), ends.size - 1)]
        half = np.clip(0.5 * k_chord * c, 0.0, 1.0)
        bent = half > 1e-12
        c = np.where(bent, 2.0 * np.arcsin(half) / np.where(bent, k_chord, 1.0), c)
    s = np.concatenate([[0.0], np.cumsum(c)])
    return s * (length / s[-1])


def profile_along(solution: Solution, values: Sequence[float]) -> FloatArray | None:
    """A quantity given on the profile's samples (``profile.n_mN``, ...), at each polyline
    point; None without a force profile."""
    prof = solution.profile
    if prof is None or not prof.s_mm:
        return None
    s_prof = np.asarray(prof.s_mm, dtype=np.float64)
    s = point_arc_lengths_mm(solution)
    # A point on a segment boundary takes the next segment's value (sample_profile); rounding
    # must not put it a hair before the boundary, so points within SNAP_MM of one are on it.
    jumps = s_prof[1:][s_prof[1:] == s_prof[:-1]]
    if jumps.size:
        nearest = jumps[np.clip(np.searchsorted(jumps, s), 0, jumps.size - 1)]
        before = jumps[np.clip(np.searchsorted(jumps, s) - 1, 0, jumps.size - 1)]
        s = np.where(np.abs(s - nearest) <= SNAP_MM, nearest, s)
        s = np.where(np.abs(s - before) <= SNAP_MM, before, s)
    return sample_profile(s_prof, np.asarray(values, dtype=np.float64), s)


def force_along(solution: Solution) -> FloatArray | None:
    """f_perp at each of the solution's polyline points (None without a force profile)."""
    prof = solution.profile
    return None if prof is None else profile_along(solution, prof.normal_force_mN_per_mm)
