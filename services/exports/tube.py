"""The needle as a closed surface: a tube of the needle's radius swept along its centreline,
and that tube cut by parallel planes (the contours of an RT structure set).

The rings of the tube lie in the planes normal to the centreline at each polyline point, and
each ring's frame is carried from the previous one (projected onto the new normal plane), so
the tube does not twist around the path. Two end caps close it: the mesh is watertight and
outward-facing by construction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["TubeMesh", "slice_mesh", "tube_mesh"]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

DEFAULT_SIDES = 24
"""Vertices per ring: the polygon's area is 99% of the circle's."""


@dataclass(frozen=True)
class TubeMesh:
    vertices_mm: FloatArray
    faces: IntArray
    sides: int
    """Ring ``i`` is ``vertices_mm[i * sides:(i + 1) * sides]``; the two cap centres follow."""


def _distinct(points: FloatArray) -> FloatArray:
    """The polyline without repeated points (a zero step has no tangent)."""
    keep = np.ones(points.shape[0], dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-9
    return points[keep]


def _tangents(points: FloatArray) -> FloatArray:
    t = np.empty_like(points)
    t[0] = points[1] - points[0]
    t[-1] = points[-1] - points[-2]
    t[1:-1] = points[2:] - points[:-2]
    return t / np.linalg.norm(t, axis=1)[:, None]


def _first_normal(t: FloatArray) -> FloatArray:
    axis = np.eye(3)[int(np.argmin(np.abs(t)))]
    u = axis - t * float(axis @ t)
    return u / np.linalg.norm(u)


def tube_mesh(points_mm: npt.ArrayLike, radius_mm: float, sides: int = DEFAULT_SIDES) -> TubeMesh:
    """Closed tube of ``radius_mm`` around the polyline ``points_mm`` (n >= 2 points)."""
    if not (math.isfinite(radius_mm) and radius_mm > 0.0):
        raise ValueError(f"radius_mm must be > 0, got {radius_mm!r}")
    if sides < 3:
        raise ValueError("a tube needs at least 3 sides")
    pts = _distinct(np.asarray(points_mm, dtype=np.float64).reshape(-1, 3))
    if pts.shape[0] < 2:
        raise ValueError("a tube needs a centreline of at least two distinct points")
    n = pts.shape[0]
    tangents = _tangents(pts)
    theta = 2.0 * np.pi * np.arange(sides) / sides
    cos, sin = np.cos(theta), np.sin(theta)
    rings = np.empty((n, sides, 3))
    u = _first_normal(tangents[0])
    for i in range(n):
        t = tangents[i]
        u = u - t * float(u @ t)
        norm = float(np.linalg.norm(u))
        u = u / norm if norm > 1e-9 else _first_normal(t)
        w = np.cross(t, u)
        rings[i] = pts[i] + radius_mm * (cos[:, None] * u + sin[:, None] * w)
    vertices = np.concatenate([rings.reshape(-1, 3), pts[:1], pts[-1:]])
    j = np.arange(sides)
    jn = (j + 1) % sides
    faces = []
    for i in range(n - 1):
        a, b = i * sides + j, i * sides + jn
        c, d = (i + 1) * sides + jn, (i + 1) * sides + j
        faces.append(np.stack([a, b, c], axis=1))
        faces.append(np.stack([a, c, d], axis=1))
    start, end = n * sides, n * sides + 1
    faces.append(np.stack([np.full(sides, start), jn, j], axis=1))
    last = (n - 1) * sides
    faces.append(np.stack([np.full(sides, end), last + j, last + jn], axis=1))
    return TubeMesh(vertices, np.concatenate(faces).astype(np.int64), sides)


def slice_mesh(
    vertices_mm: FloatArray, faces: IntArray, axis: int, offsets_mm: npt.ArrayLike
) -> list[tuple[float, list[FloatArray]]]:
    """Closed contours of a watertight mesh on the planes ``x[axis] = offset``.

    Returns, per plane that cuts the mesh, ``(offset, [loop, ...])`` where each loop is an
    (m, 3) array of points on the mesh's edges, in order, not repeating the first. A plane
    through a vertex is moved by 1e-7 mm so every cut edge has one end strictly on each side.
    """
    out: list[tuple[float, list[FloatArray]]] = []
    coord = vertices_mm[:, axis]
    for offset in np.asarray(offsets_mm, dtype=np.float64).reshape(-1):
        level = float(offset)
        while np.any(coord == level):
            level = math.nextafter(level, math.inf) + 1e-7
        above = coord > level
        side = above[faces]
        cut = side.any(axis=1) & ~side.all(axis=1)
        if not cut.any():
            continue
        # Each cut triangle crosses the plane on two of its edges; an edge is named by its
        # sorted vertex pair, so the two triangles sharing it agree on the crossing point.
        links: dict[tuple[int, int], list[tuple[int, int]]] = {}
        for tri in faces[cut]:
            crossed = []
            for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
                if above[a] != above[b]:
                    crossed.append((int(min(a, b)), int(max(a, b))))
            p, q = crossed
            links.setdefault(p, []).append(q)
            links.setdefault(q, []).append(p)
        loops: list[FloatArray] = []
        seen: set[tuple[int, int]] = set()
        for first in links:
            if first in seen:
                continue
            loop = [first]
            seen.add(first)
            prev, cur = first, links[first][0]
            while cur != first:
                loop.append(cur)
                seen.add(cur)
                nxt = links[cur][0] if links[cur][0] != prev else links[cur][1]
                prev, cur = cur, nxt
            edges = np.array(loop)
            va, vb = vertices_mm[edges[:, 0]], vertices_mm[edges[:, 1]]
            w = (level - va[:, axis]) / (vb[:, axis] - va[:, axis])
            pts = va + (vb - va) * w[:, None]
            pts[:, axis] = level
            loops.append(pts)
        out.append((level, loops))
    return out
