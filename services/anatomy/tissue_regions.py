"""Which tissue a needle path runs through: crossings of arcs with closed tissue surfaces.

A tissue region is a closed, outward-wound triangle surface with a tissue name (a lobe, a
tumour). Everywhere outside every region is the default tissue (the boundary's interior).
Regions may nest; where they do the innermost one wins, found as the smallest enclosed
volume among the regions that contain a point (for properly nested surfaces the innermost
is the smallest).

Crossings are solved in closed form per triangle: a straight segment meets a triangle's
plane at one arc length, a circular arc (p(s) = p0 + t sin(ks)/k + b (1 - cos(ks))/k) where
a sin(theta) + b cos(theta) = c, so no sampling can miss a thin region. Each stretch between
consecutive crossings is then classified once, at its midpoint, by the generalised winding
number (exact away from the surface), so a crossing counted twice on a shared edge or a
grazing touch only adds a cut that merges away; the classification never depends on the
parity of crossings.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from services.anatomy.kernels import FloatArray, winding_number
from services.forcemodel.tissues import DEFAULT_TISSUE, TissueInterval, is_valid_tissue_name

STRAIGHT_CURVATURE_PER_MM = 1e-12
"""Below this curvature an arc is treated as a straight segment."""
BARYCENTRIC_SLACK = 1e-12
"""A crossing this close (in barycentric units) outside a triangle still counts: a hit on
a shared edge must not fall between both triangles."""
MERGE_MM = 1e-9
"""Crossings closer than this along the path are one crossing."""


@dataclass(frozen=True, eq=False)
class TissueRegion:
    """A named closed surface, triangles (m, 3, 3) in mm, wound outward."""

    tissue: str
    triangles: FloatArray

    def __post_init__(self) -> None:
        if not is_valid_tissue_name(self.tissue) or self.tissue == DEFAULT_TISSUE:
            raise ValueError(
                f"tissue region name {self.tissue!r} must be a tissue name other than "
                f"'{DEFAULT_TISSUE}'"
            )
        tri = np.ascontiguousarray(self.triangles, dtype=np.float64)
        if tri.ndim != 3 or tri.shape[1:] != (3, 3) or tri.shape[0] < 4:
            raise ValueError("a tissue region needs at least 4 triangles of shape (3, 3)")
        if not np.all(np.isfinite(tri)):
            raise ValueError("tissue region vertices must be finite")
        if not self._volume(tri) > 0.0:
            raise ValueError(
                f"tissue region {self.tissue!r} encloses no positive volume (open or wound inward)"
            )
        tri.setflags(write=False)
        object.__setattr__(self, "triangles", tri)

    @staticmethod
    def _volume(tri: FloatArray) -> float:
        return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)

    @classmethod
    def from_mesh(cls, tissue: str, vertices_mm: FloatArray, faces: np.ndarray) -> TissueRegion:
        v = np.asarray(vertices_mm, dtype=np.float64)
        f = np.asarray(faces, dtype=np.int64)
        return cls(tissue, v[f])

    @property
    def volume_mm3(self) -> float:
        """Enclosed volume (divergence theorem): ranks nested regions, innermost smallest."""
        return self._volume(self.triangles)

    def contains(self, point_mm: FloatArray) -> bool:
        return bool(winding_number(self.triangles, np.asarray(point_mm, dtype=np.float64)) > 0.5)


@dataclass(frozen=True)
class PathArc:
    """One constant-curvature arc of a needle path: start point, unit tangent, unit bend
    direction perpendicular to it (toward which the needle curves), curvature, length."""

    start_mm: tuple[float, float, float]
    tangent: tuple[float, float, float]
    bend: tuple[float, float, float]
    curvature_per_mm: float
    length_mm: float

    def __post_init__(self) -> None:
        t = np.asarray(self.tangent, dtype=np.float64)
        b = np.asarray(self.bend, dtype=np.float64)
        if not (
            np.all(np.isfinite(self.start_mm)) and np.all(np.isfinite(t)) and np.all(np.isfinite(b))
        ):
            raise ValueError("arc start, tangent and bend must be finite")
        if abs(np.linalg.norm(t) - 1.0) > 1e-9 or abs(np.linalg.norm(b) - 1.0) > 1e-9:
            raise ValueError("arc tangent and bend must be unit vectors")
        if abs(float(t @ b)) > 1e-9:
            raise ValueError("arc bend must be perpendicular to its tangent")
        if not (math.isfinite(self.curvature_per_mm) and self.curvature_per_mm >= 0.0):
            raise ValueError("arc curvature must be finite and >= 0")
        if not (math.isfinite(self.length_mm) and self.length_mm > 0.0):
            raise ValueError("arc length must be finite and > 0")

    def point(self, s_mm: float) -> FloatArray:
        k = self.curvature_per_mm
        if k < STRAIGHT_CURVATURE_PER_MM:
            a, b = s_mm, 0.0
        else:
            a, b = math.sin(k * s_mm) / k, (1.0 - math.cos(k * s_mm)) / k
        return (
            np.asarray(self.start_mm, dtype=np.float64)
            + a * np.asarray(self.tangent, dtype=np.float64)
            + b * np.asarray(self.bend, dtype=np.float64)
        )


def arc_crossings(arc: PathArc, triangles: FloatArray) -> np.ndarray:
    """Sorted arc lengths in [0, length] where ``arc`` meets any of ``triangles``."""
    tri = np.asarray(triangles, dtype=np.float64)
    p0 = np.asarray(arc.start_mm, dtype=np.float64)
    t = np.asarray(arc.tangent, dtype=np.float64)
    b = np.asarray(arc.bend, dtype=np.float64)
    v0 = tri[:, 0]
    e1 = tri[:, 1] - v0
    e2 = tri[:, 2] - v0
    n = np.cross(e1, e2)
    d0 = np.einsum("ij,ij->i", n, p0[None, :] - v0)
    nt = n @ t
    nb = n @ b
    k = arc.curvature_per_mm
    length = arc.length_mm
    if k < STRAIGHT_CURVATURE_PER_MM:
        with np.errstate(divide="ignore", invalid="ignore"):
            s = -d0 / nt
        tri_index = np.arange(tri.shape[0])
        ok = np.isfinite(s)
        s, tri_index = s[ok], tri_index[ok]
    else:
        # n.(p(theta) - v0) = c0 + A sin(theta) + B cos(theta) = 0 with theta = k s.
        c0 = d0 + nb / k
        big_a = nt / k
        big_b = -nb / k
        r = np.hypot(big_a, big_b)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = -c0 / r
        ok = np.isfinite(ratio) & (np.abs(ratio) <= 1.0)
        idx = np.flatnonzero(ok)
        alpha = np.arcsin(ratio[idx])
        psi = np.arctan2(big_b[idx], big_a[idx])
        base = np.concatenate(((alpha - psi) % (2 * np.pi), (np.pi - alpha - psi) % (2 * np.pi)))
        tri_base = np.concatenate((idx, idx))
        turns = math.floor(k * length / (2 * np.pi)) + 1
        theta = np.concatenate([base + 2 * np.pi * m for m in range(turns + 1)])
        tri_index = np.concatenate([tri_base] * (turns + 1))
        s = theta / k
    keep = (s >= 0.0) & (s <= length)
    s, tri_index = s[keep], tri_index[keep]
    if s.size == 0:
        return s
    if k < STRAIGHT_CURVATURE_PER_MM:
        q = p0[None, :] + s[:, None] * t[None, :]
    else:
        q = (
            p0[None, :]
            + (np.sin(k * s) / k)[:, None] * t[None, :]
            + ((1.0 - np.cos(k * s)) / k)[:, None] * b[None, :]
        )
    w = q - v0[tri_index]
    a1, a2 = e1[tri_index], e2[tri_index]
    d11 = np.einsum("ij,ij->i", a1, a1)
    d12 = np.einsum("ij,ij->i", a1, a2)
    d22 = np.einsum("ij,ij->i", a2, a2)
    w1 = np.einsum("ij,ij->i", w, a1)
    w2 = np.einsum("ij,ij->i", w, a2)
    den = d11 * d22 - d12 * d12
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (d22 * w1 - d12 * w2) / den
        v = (d11 * w2 - d12 * w1) / den
    inside = (
        np.isfinite(u)
        & (u >= -BARYCENTRIC_SLACK)
        & (v >= -BARYCENTRIC_SLACK)
        & (u + v <= 1.0 + BARYCENTRIC_SLACK)
    )
    return np.sort(s[inside])


def tissue_at(point_mm: FloatArray, regions: Sequence[TissueRegion]) -> str:
    """The innermost region containing the point, else the default tissue."""
    best: TissueRegion | None = None
    for region in regions:
        if region.contains(point_mm) and (best is None or region.volume_mm3 < best.volume_mm3):
            best = region
    return DEFAULT_TISSUE if best is None else best.tissue


def tissue_intervals(
    arcs: Sequence[PathArc], regions: Sequence[TissueRegion]
) -> list[TissueInterval]:
    """The tissue along a path of consecutive arcs (base -> tip), as contiguous intervals of
    the path's arc length for :func:`services.forcemodel.tissues.evaluate_tissues`.

    Each arc starts where the caller says (normally the previous arc's end pose).
    """
    if not arcs:
        raise ValueError("a path needs at least one arc")
    names = [r.tissue for r in regions]
    if len(set(names)) != len(names):
        raise ValueError("tissue region names must be distinct")
    out: list[TissueInterval] = []
    offset = 0.0
    for arc in arcs:
        cuts = [0.0, arc.length_mm]
        for region in regions:
            cuts.extend(arc_crossings(arc, region.triangles).tolist())
        cuts.sort()
        merged = [cuts[0]]
        for c in cuts[1:]:
            if c - merged[-1] > MERGE_MM:
                merged.append(c)
        if len(merged) == 1:
            merged.append(arc.length_mm)
        merged[-1] = arc.length_mm
        for a, b in itertools.pairwise(merged):
            name = tissue_at(arc.point(0.5 * (a + b)), regions)
            end = offset + b
            if out and out[-1].tissue == name:
                out[-1] = TissueInterval(out[-1].s_start_mm, end, name)
            else:
                out.append(TissueInterval(out[-1].s_end_mm if out else 0.0, end, name))
        offset += arc.length_mm
    return out
