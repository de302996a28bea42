"""Exact distances near the surfaces: a bounding-volume hierarchy over each field's triangles.

The conservative distance grid (:mod:`services.anatomy.sdf`) understates a distance by up
to about one grid spacing, so near a surface it cannot tell a needle passing with 0.2 mm to
spare from one that touches. Where the grid is not decisive, the planner asks this index
for the exact unsigned distance from a point to the triangles of one field (all obstacles,
or the boundary), optionally leaving out the parts exempt near the insertion site.

Layout (one owner: :class:`TriangleBvh`). Triangles are stored in leaf order, grouped by
field: field f owns triangles ``field_range[f, 0] .. field_range[f, 1]`` and its tree's
root is node ``field_root[f]`` (-1: no triangles). Node n has the box ``node_lo[n]`` ..
``node_hi[n]``; an inner node's children are ``node_a[n]`` and ``node_b[n]`` (``node_count
[n] == 0``), a leaf holds triangles ``node_a[n] .. node_a[n] + node_count[n]``.
``triangle_part`` names the part of each stored triangle.

A query descends nearest child first and skips every box farther than the best distance so
far, so it reads a handful of leaves; memory is linear in the triangles (unlike lists per
cell of every triangle within reach, which grow with the reach cubed).

Why unsigned is enough: the planner traces every path continuously from the target (whose
side of every closed surface is certified exactly at submission), each step no longer than
the clearance it just proved, so a traced path never crosses a surface and stays on the
target's side; only the distance has to be exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from numba import njit

from services.anatomy.kernels import point_to_triangle_dist2

__all__ = ["LEAF_SIZE", "TriangleBvh", "build_triangle_bvh", "exact_distance_mm"]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int32]

LEAF_SIZE = 4
"""Triangles per leaf at most."""
_STACK = 128


@dataclass(frozen=True, eq=False)
class TriangleBvh:
    """Triangles of an anatomy's fields with one tree per field (see the module docstring)."""

    triangles: FloatArray
    triangle_part: IntArray
    part_names: tuple[str, ...]
    part_structures: tuple[str, ...]
    field_range: IntArray
    field_root: IntArray
    node_lo: FloatArray
    node_hi: FloatArray
    node_a: IntArray
    node_b: IntArray
    node_count: IntArray

    @property
    def nbytes(self) -> int:
        arrays = (
            self.triangles, self.triangle_part, self.field_range, self.field_root, self.node_lo,
            self.node_hi, self.node_a, self.node_b, self.node_count,
        )  # fmt: skip
        return int(sum(a.nbytes for a in arrays))

    def parts_matching(self, name: str) -> npt.NDArray[np.uint8]:
        """Mask over parts: 1 for the parts called ``name`` or belonging to structure ``name``."""
        return np.array(
            [
                int(n == name or s == name)
                for n, s in zip(self.part_names, self.part_structures, strict=True)
            ],
            dtype=np.uint8,
        )


@njit(cache=True, nogil=True)
def _build(
    centroids: FloatArray,
    lo_t: FloatArray,
    hi_t: FloatArray,
    order: npt.NDArray[np.int64],
    first: int,
    last: int,
    node_lo: FloatArray,
    node_hi: FloatArray,
    node_a: IntArray,
    node_b: IntArray,
    node_count: IntArray,
    n_nodes: int,
) -> tuple[int, int]:
    """Build the tree over ``order[first:last]`` (reordered in place); returns (root, nodes)."""
    stack_node = np.empty(_STACK, dtype=np.int64)
    stack_first = np.empty(_STACK, dtype=np.int64)
    stack_last = np.empty(_STACK, dtype=np.int64)
    root = n_nodes
    n_nodes += 1
    top = 0
    stack_node[0] = root
    stack_first[0] = first
    stack_last[0] = last
    top = 1
    while top > 0:
        top -= 1
        node = stack_node[top]
        a = stack_first[top]
        b = stack_last[top]
        for d in range(3):
            node_lo[node, d] = np.inf
            node_hi[node, d] = -np.inf
        clo = np.full(3, np.inf)
        chi = np.full(3, -np.inf)
        for m in range(a, b):
            t = order[m]
            for d in range(3):
                node_lo[node, d] = min(node_lo[node, d], lo_t[t, d])
                node_hi[node, d] = max(node_hi[node, d], hi_t[t, d])
                clo[d] = min(clo[d], centroids[t, d])
                chi[d] = max(chi[d], centroids[t, d])
        if b - a <= LEAF_SIZE:
            node_a[node] = a
            node_b[node] = -1
            node_count[node] = b - a
            continue
        axis = 0
        if chi[1] - clo[1] > chi[axis] - clo[axis]:
            axis = 1
        if chi[2] - clo[2] > chi[axis] - clo[axis]:
            axis = 2
        keys = np.empty(b - a)
        for m in range(a, b):
            keys[m - a] = centroids[order[m], axis]
        perm = np.argsort(keys, kind="mergesort")
        chunk = order[a:b].copy()
        for m in range(b - a):
            order[a + m] = chunk[perm[m]]
        mid = (a + b) // 2
        left = n_nodes
        right = n_nodes + 1
        n_nodes += 2
        node_a[node] = left
        node_b[node] = right
        node_count[node] = 0
        stack_node[top] = left
        stack_first[top] = a
        stack_last[top] = mid
        stack_node[top + 1] = right
        stack_first[top + 1] = mid
        stack_last[top + 1] = b
        top += 2
    return root, n_nodes


def build_triangle_bvh(
    triangles: FloatArray,
    triangle_part: IntArray,
    part_field: IntArray,
    part_names: tuple[str, ...],
    part_structures: tuple[str, ...],
    n_fields: int,
) -> TriangleBvh:
    """One tree per field over ``triangles`` (T, 3, 3); ``part_field[part]`` is a part's field."""
    tris = np.ascontiguousarray(triangles, dtype=np.float64).reshape(-1, 3, 3)
    parts = np.ascontiguousarray(triangle_part, dtype=np.int32)
    fields = np.asarray(part_field, dtype=np.int32)[parts] if len(parts) else parts
    by_field = np.argsort(fields, kind="stable").astype(np.int64)
    n = len(tris)
    capacity = max(1, 2 * n)
    node_lo = np.empty((capacity, 3))
    node_hi = np.empty((capacity, 3))
    node_a = np.empty(capacity, dtype=np.int32)
    node_b = np.empty(capacity, dtype=np.int32)
    node_count = np.empty(capacity, dtype=np.int32)
    centroids = tris.mean(axis=1) if n else np.zeros((0, 3))
    lo_t = tris.min(axis=1) if n else np.zeros((0, 3))
    hi_t = tris.max(axis=1) if n else np.zeros((0, 3))
    field_range = np.zeros((n_fields, 2), dtype=np.int32)
    field_root = np.full(n_fields, -1, dtype=np.int32)
    n_nodes = 0
    sorted_fields = fields[by_field]
    for f in range(n_fields):
        first = int(np.searchsorted(sorted_fields, f, side="left"))
        last = int(np.searchsorted(sorted_fields, f, side="right"))
        field_range[f] = (first, last)
        if last > first:
            root, n_nodes = _build(
                centroids, lo_t, hi_t, by_field, first, last, node_lo, node_hi, node_a, node_b,
                node_count, n_nodes,
            )  # fmt: skip
            field_root[f] = root
    return TriangleBvh(
        triangles=np.ascontiguousarray(tris[by_field]),
        triangle_part=np.ascontiguousarray(parts[by_field]),
        part_names=tuple(part_names),
        part_structures=tuple(part_structures),
        field_range=field_range,
        field_root=field_root,
        node_lo=np.ascontiguousarray(node_lo[:n_nodes]),
        node_hi=np.ascontiguousarray(node_hi[:n_nodes]),
        node_a=np.ascontiguousarray(node_a[:n_nodes]),
        node_b=np.ascontiguousarray(node_b[:n_nodes]),
        node_count=np.ascontiguousarray(node_count[:n_nodes]),
    )


@njit(cache=True, nogil=True, inline="always")
def _box_d2(lo: FloatArray, hi: FloatArray, n: int, x: float, y: float, z: float) -> float:
    dx = max(lo[n, 0] - x, 0.0, x - hi[n, 0])
    dy = max(lo[n, 1] - y, 0.0, y - hi[n, 1])
    dz = max(lo[n, 2] - z, 0.0, z - hi[n, 2])
    return dx * dx + dy * dy + dz * dz


@njit(cache=True, nogil=True)
def exact_distance_mm(
    triangles: FloatArray,
    triangle_part: IntArray,
    part_skip: npt.NDArray[np.uint8],
    apply_skip: bool,
    field_range: IntArray,
    field_root: IntArray,
    node_lo: FloatArray,
    node_hi: FloatArray,
    node_a: IntArray,
    node_b: IntArray,
    node_count: IntArray,
    field: int,
    x: float,
    y: float,
    z: float,
    cap_mm: float,
    hint: int,
) -> tuple[float, int]:
    """(exact distance from (x, y, z) to the nearest triangle of ``field``, that triangle), or
    (``cap_mm``, -1) if none is closer. With ``apply_skip``, parts with ``part_skip[part] != 0``
    are left out (the exempt entry structure). ``hint``: a triangle of ``field`` likely to be
    near (the previous query's along a path; -1 if none): its distance starts the search, so
    the descent skips more of the tree."""
    best = cap_mm * cap_mm
    nearest = -1
    root = field_root[field]
    if root < 0:
        return cap_mm, -1
    usable = field_range[field, 0] <= hint < field_range[field, 1]
    if usable and not (apply_skip and part_skip[triangle_part[hint]] != 0):
        d2 = point_to_triangle_dist2(triangles, hint, x, y, z)
        if d2 < best:
            best = d2
            nearest = hint
    stack = np.empty(_STACK, dtype=np.int32)
    stack_d2 = np.empty(_STACK)
    stack[0] = root
    stack_d2[0] = _box_d2(node_lo, node_hi, root, x, y, z)
    top = 1
    while top > 0:
        top -= 1
        node = stack[top]
        if stack_d2[top] >= best:
            continue
        count = node_count[node]
        if count > 0:
            first = node_a[node]
            for t in range(first, first + count):
                if apply_skip and part_skip[triangle_part[t]] != 0:
                    continue
                d2 = point_to_triangle_dist2(triangles, t, x, y, z)
                if d2 < best:
                    best = d2
                    nearest = t
            continue
        a = node_a[node]
        b = node_b[node]
        da = _box_d2(node_lo, node_hi, a, x, y, z)
        db = _box_d2(node_lo, node_hi, b, x, y, z)
        # push the farther child first so the nearer one is searched next
        if da > db:
            a, b = b, a
            da, db = db, da
        if db < best:
            stack[top] = b
            stack_d2[top] = db
            top += 1
        if da < best:
            stack[top] = a
            stack_d2[top] = da
            top += 1
    if nearest < 0:
        return cap_mm, -1
    return min(math.sqrt(best), cap_mm), nearest
