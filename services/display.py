"""Display-only mesh simplification and binary STL encoding (viewer route and plots).

Anatomy meshes from segmentations can hold millions of triangles; a browser or a PNG needs a
few tens of thousands. Vertex clustering (snap vertices to a grid, merge each cell, drop the
triangles that collapse) is fast, deterministic and keeps the silhouette to within one cell.
The result is for *looking at* only: planning and certification always use the full mesh.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

_STL_RECORD = np.dtype([("normal", "<f4", (3,)), ("vertices", "<f4", (3, 3)), ("attr", "<u2")])


@dataclass(frozen=True)
class DisplayMesh:
    vertices_mm: FloatArray
    faces: IntArray
    original_triangle_count: int
    cell_mm: float
    """Clustering cell edge (0 when the mesh was small enough to keep as it is)."""

    @property
    def triangle_count(self) -> int:
        return int(self.faces.shape[0])

    @property
    def decimated(self) -> bool:
        return self.cell_mm > 0.0


def _cluster(vertices: FloatArray, faces: IntArray, cell_mm: float) -> tuple[FloatArray, IntArray]:
    origin = vertices.min(axis=0)
    cells = np.floor((vertices - origin) / cell_mm).astype(np.int64)
    _, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((counts.shape[0], 3))
    np.add.at(sums, inverse, vertices)
    merged = sums / counts[:, None]
    f = inverse[faces]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = f[keep]
    # Two triangles collapsing onto the same three cells render as one (either orientation).
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    f = f[np.sort(first)]
    used = np.unique(f)
    remap = np.full(merged.shape[0], -1, dtype=np.int64)
    remap[used] = np.arange(used.shape[0])
    return merged[used], remap[f]


def simplify_for_display(
    vertices_mm: npt.ArrayLike, faces: npt.ArrayLike, max_triangles: int
) -> DisplayMesh:
    """At most ``max_triangles`` triangles (unchanged if already within budget)."""
    if max_triangles < 1:
        raise ValueError("max_triangles must be >= 1")
    v = np.asarray(vertices_mm, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    n0 = int(f.shape[0])
    if n0 <= max_triangles:
        return DisplayMesh(v, f, n0, 0.0)
    tri = v[f]
    area = float(
        0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    )
    extent = float(np.max(v.max(axis=0) - v.min(axis=0)))
    # A closed surface clustered on a grid of edge h has about 2 * area / h^2 triangles.
    cell = max(math.sqrt(2.0 * area / max_triangles), extent * 1e-6, 1e-9)
    for _ in range(40):
        nv, nf = _cluster(v, f, cell)
        if nf.shape[0] <= max_triangles:
            return DisplayMesh(nv, nf, n0, cell)
        cell *= 1.25
    raise ValueError("could not simplify the mesh to the triangle budget")  # pragma: no cover


def binary_stl(
    vertices_mm: FloatArray, faces: IntArray, header: str = "capstan display mesh"
) -> bytes:
    """Binary STL (little endian float32), facet normals from the winding."""
    tri = vertices_mm[faces]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    lengths = np.linalg.norm(normals, axis=1)
    lengths[lengths == 0.0] = 1.0
    rec = np.zeros(faces.shape[0], dtype=_STL_RECORD)
    rec["normal"] = normals / lengths[:, None]
    rec["vertices"] = tri
    head = header.encode("ascii", "replace")[:80].ljust(80, b" ")
    return head + np.uint32(faces.shape[0]).tobytes() + rec.tobytes()
