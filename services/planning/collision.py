"""Mesh validity checking for the compiled search: a conservative grid first, exact near surfaces.

The search asks one question of the anatomy: does this arc keep the required distance from
every obstacle and stay inside the boundary? :func:`mesh_arc_clear` answers it by sphere
tracing along the arc: at each point it takes the certified lower bound of the signed
distance from the field's grid (:mod:`services.anatomy.sdf`), steps forward by the margin it
proves, and where that bound is not decisive (within a grid cell of the surface) asks the
exact triangle hierarchy (:mod:`services.anatomy.triangle_bvh`) instead. Hence:

* an arc is never accepted if some point of it is closer than required (every step is
  covered by a certified or exact clearance, 1-Lipschitz along the arc);
* an arc is rejected only where the exact clearance is below the requirement plus
  :data:`EXACT_TOLERANCE_MM`.

Fields (one per row of ``MeshArrays.meta`` and ``MeshArrays.values``): ``FIELD_OBSTACLES``
(every obstacle, merged) and, when the anatomy has one, ``FIELD_BOUNDARY`` (distance inside
the boundary surface). Near the insertion site (arc length from the entry below the row's
exemption length) the boundary is not checked, and where the merged grid is not decisive the
obstacles are checked exactly without the exempt entry structure (``MeshArrays.part_skip``).

:class:`MeshArrays` is the one layout of these arrays; :mod:`services.planning.meshes` fills
it, the kernels in :mod:`services.planning.rgrrt` and :mod:`services.planning.polish` read it.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from services.anatomy.prepared import FIELD_BOUNDARY, FIELD_OBSTACLES
from services.anatomy.sdf import grid_lower_bound_mm
from services.anatomy.triangle_bvh import exact_distance_mm
from services.planning.arcs import _offsets

__all__ = [
    "EXACT_TOLERANCE_MM",
    "FIELD_BOUNDARY",
    "FIELD_OBSTACLES",
    "MeshArrays",
    "empty_mesh_arrays",
    "mesh_arc_clear",
]

# ---- rows of MeshArrays.meta
M_REQUIRED = 0  # required distance from the centreline (mm)
M_EXEMPT = 1  # arc length from the entry within which the field is exempt (-1: never)
M_EXEMPT_MODE = 2  # what exemption means for the field (EXEMPT_*)
N_META = 3

EXEMPT_SKIP = 0.0  # not checked at all (the boundary near the insertion site)
EXEMPT_EXACT = 1.0  # checked exactly without the exempt parts (the obstacles)


GRID_STEP_MIN_MM = 0.02
"""Below this certified grid margin the exact distance is asked instead."""
EXACT_TOLERANCE_MM = 0.005
"""An arc is rejected where its exact margin is below this (the search's promise: rejected
only within 0.01 mm of the requirement)."""
EXACT_REACH_MM = 1.0
"""Exact queries look this far beyond the required distance (the step they can prove)."""


class MeshArrays(NamedTuple):
    """Everything the compiled search needs of an anatomy (empty arrays: no meshes)."""

    meta: np.ndarray  # (F, N_META) float64
    origin_mm: np.ndarray  # (3,) float64, node (0, 0, 0) of every field's grid
    spacing_mm: float
    values: np.ndarray  # (F, nx, ny, nz) float32, certified lower bounds (positive = free)
    triangles: np.ndarray  # (T, 3, 3) float64, in the hierarchy's leaf order
    triangle_part: np.ndarray  # (T,) int32
    part_skip: np.ndarray  # (P,) uint8: 1 = exempt near the insertion site
    field_range: np.ndarray  # (F, 2) int32, see services.anatomy.triangle_bvh
    field_root: np.ndarray  # (F,) int32
    node_lo: np.ndarray  # (N, 3) float64
    node_hi: np.ndarray  # (N, 3) float64
    node_a: np.ndarray  # (N,) int32
    node_b: np.ndarray  # (N,) int32
    node_count: np.ndarray  # (N,) int32


def empty_mesh_arrays() -> MeshArrays:
    """The layout for a scene without meshes (same types, so no second compilation)."""
    return MeshArrays(
        meta=np.zeros((0, N_META)),
        origin_mm=np.zeros(3),
        spacing_mm=1.0,
        values=np.zeros((0, 2, 2, 2), dtype=np.float32),
        triangles=np.zeros((0, 3, 3)),
        triangle_part=np.zeros(0, dtype=np.int32),
        part_skip=np.zeros(0, dtype=np.uint8),
        field_range=np.zeros((0, 2), dtype=np.int32),
        field_root=np.zeros(0, dtype=np.int32),
        node_lo=np.zeros((0, 3)),
        node_hi=np.zeros((0, 3)),
        node_a=np.zeros(0, dtype=np.int32),
        node_b=np.zeros(0, dtype=np.int32),
        node_count=np.zeros(0, dtype=np.int32),
    )


@njit(cache=True, nogil=True)
def exact_margin_mm(
    mesh: MeshArrays,
    field: int,
    x: float,
    y: float,
    z: float,
    required_mm: float,
    skip: bool,
    hint: int,
) -> tuple[float, int]:
    """(exact distance minus ``required_mm``, capped at :data:`EXACT_REACH_MM`; the nearest
    triangle, the next query's hint)."""
    d, nearest = exact_distance_mm(
        mesh.triangles, mesh.triangle_part, mesh.part_skip, skip, mesh.field_range,
        mesh.field_root, mesh.node_lo,
        mesh.node_hi, mesh.node_a, mesh.node_b, mesh.node_count, field, x, y, z,
        required_mm + EXACT_REACH_MM, hint,
    )  # fmt: skip
    return d - required_mm, nearest


@njit(cache=True, nogil=True)
def mesh_arc_clear(
    mesh: MeshArrays,
    px: float,
    py: float,
    pz: float,
    ux: float,
    uy: float,
    uz: float,
    nx: float,
    ny: float,
    nz: float,
    k: float,
    length: float,
    s_from_entry_at_end: float,
) -> bool:
    """True if the arc from p along u bending toward n (curvature k, ``length`` mm) keeps every
    field's required distance (see the module docstring; the arc's end is
    ``s_from_entry_at_end`` mm of arc length from the entry)."""
    spacing = mesh.spacing_mm
    q = np.empty(3)
    for g in range(mesh.meta.shape[0]):
        req = mesh.meta[g, M_REQUIRED]
        exempt = mesh.meta[g, M_EXEMPT]
        exact_in_exemption = mesh.meta[g, M_EXEMPT_MODE] == EXEMPT_EXACT
        values = mesh.values[g]
        hint = -1
        s = 0.0
        while True:
            s_entry = s_from_entry_at_end + length - s
            exempt_here = exempt >= 0.0 and s_entry < exempt
            if exempt_here and not exact_in_exemption:
                break  # the rest of the arc, toward the entry, is not checked for this field
            a, b = _offsets(k, s)
            q[0] = px + ux * a + nx * b
            q[1] = py + uy * a + ny * b
            q[2] = pz + uz * a + nz * b
            # the grid bounds the distance to every part of the field, the exempt ones
            # included, so where it is decisive it is decisive without them too
            v = grid_lower_bound_mm(values, mesh.origin_mm, spacing, q) - req
            if v < GRID_STEP_MIN_MM:
                v, hint = exact_margin_mm(mesh, g, q[0], q[1], q[2], req, exempt_here, hint)
                if v < EXACT_TOLERANCE_MM:
                    return False
            if s >= length:
                break
            s = min(length, s + v)
    return True
