"""Plans as chains of constant-curvature segments, base -> tip (pure numpy, no numba).

A :class:`Segment` is the forward arc the needle tip follows: start point, unit start tangent,
unit bend direction (toward the centre of curvature; zero if straight), curvature, length.
This module turns segment chains into dense polylines and robot commands; it is deliberately
independent of the compiled tree code so that certification re-derives geometry on its own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "Segment",
    "bevel_commands",
    "dense_points",
    "segment_end",
    "segment_points",
]

DEFAULT_SPACING_MM = 0.5


@dataclass(frozen=True)
class Segment:
    start_mm: np.ndarray
    tangent: np.ndarray
    bend: np.ndarray
    curvature_per_mm: float
    length_mm: float


def _offsets(k: float, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if k == 0.0:
        return s, np.zeros_like(s)
    return np.sin(k * s) / k, 2.0 * np.sin(0.5 * k * s) ** 2 / k


def segment_points(seg: Segment, s_mm: np.ndarray) -> np.ndarray:
    """Points at arc lengths s (array) along the segment."""
    a, b = _offsets(seg.curvature_per_mm, np.asarray(s_mm, dtype=np.float64))
    return (
        seg.start_mm[None, :] + a[:, None] * seg.tangent[None, :] + b[:, None] * seg.bend[None, :]
    )


def segment_end(seg: Segment) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(end point, end tangent, end bend direction)."""
    k = seg.curvature_per_mm
    L = seg.length_mm
    p = segment_points(seg, np.array([L]))[0]
    th = k * L
    t = seg.tangent * math.cos(th) + seg.bend * math.sin(th)
    n = seg.bend * math.cos(th) - seg.tangent * math.sin(th) if k > 0.0 else seg.bend.copy()
    return p, t / np.linalg.norm(t), n


def dense_points(
    segments: list[Segment], spacing_mm: float = DEFAULT_SPACING_MM
) -> tuple[np.ndarray, np.ndarray]:
    """Polyline base -> tip with consecutive arc-length spacing <= spacing_mm.

    Returns (points (m, 3), arc length of each point from the base). Segment joints appear
    once.
    """
    pts: list[np.ndarray] = []
    ss: list[np.ndarray] = []
    s0 = 0.0
    for i, seg in enumerate(segments):
        m = max(1, math.ceil(seg.length_mm / spacing_mm - 1e-12))
        s = np.linspace(0.0, seg.length_mm, m + 1)
        if i > 0:
            s = s[1:]
        pts.append(segment_points(seg, s))
        ss.append(s0 + s)
        s0 += seg.length_mm
    return np.concatenate(pts, axis=0), np.concatenate(ss)


def _perpendicular_part(v: np.ndarray, t: np.ndarray) -> np.ndarray:
    """v with its component along the unit vector t removed, normalised."""
    w = v - np.dot(v, t) * t
    return w / np.linalg.norm(w)


def _perpendicular(t: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to t (deterministic)."""
    ref = np.array([0.0, 0.0, 1.0]) if abs(t[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    return _perpendicular_part(ref, t)


def bevel_commands(segments: list[Segment]) -> tuple[np.ndarray, list[float]]:
    """Reference bevel direction at insertion and the bevel rotation before each segment.

    The bevel faces the bend direction while the needle does not spin; along a curved
    segment it turns with the curve (it stays on the centre side), along a straight
    (spinning) segment it is carried unchanged. The change before a segment is the signed
    angle, about the segment's start tangent, from the carried bevel direction to the
    segment's bend direction (0 for straight segments). The reference is the first curved
    segment's bend direction carried back to the base, so the first change is 0.
    """
    first = next((s for s in segments if s.curvature_per_mm > 0.0), None)
    t0 = segments[0].tangent
    # straight segments before the first curved one keep the tangent, so its bend is
    # perpendicular to t0
    ref = _perpendicular(t0) if first is None else _perpendicular_part(first.bend, t0)
    bevel = ref.copy()
    changes: list[float] = []
    for seg in segments:
        t = seg.tangent
        bevel = _perpendicular_part(bevel, t)
        if seg.curvature_per_mm > 0.0:
            n = seg.bend
            ang = math.atan2(float(np.dot(np.cross(bevel, n), t)), float(np.dot(bevel, n)))
            changes.append(ang)
            bevel = segment_end(seg)[2]
        else:
            changes.append(0.0)
    return ref, changes
