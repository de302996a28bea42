"""An anatomy prepared for planning: built once at upload, shared by every plan and worker.

What planning needs of the geometry does not depend on the needle, the workspace or the
entry structure, so it is built once per anatomy (content hash) and stored:

* one conservative signed-distance grid over the anatomy's extent (all structures plus
  :data:`PADDING_MM`): every obstacle merged, and the boundary (:mod:`services.anatomy.sdf`);
* the exact triangle hierarchy of the same parts (:mod:`services.anatomy.triangle_bvh`).

A plan takes the grid's sub-box around its workspace (a view, never a rebuild), applies its
own required distances and exemption, and asks the index where the grid is not decisive.

:func:`to_bytes` / :func:`from_bytes` are the one storage format (an uncompressed ``.npz``
with a JSON header), so any store (local disk, Redis, an object store) can hold it.
"""

from __future__ import annotations

import io
import json
import math
import threading
import time
import zipfile
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from services.anatomy.ingest import Anatomy, Part
from services.anatomy.sdf import DistanceGrid, build_distance_grid, default_bounds
from services.anatomy.triangle_bvh import TriangleBvh, build_triangle_bvh

__all__ = [
    "FORMAT_VERSION",
    "PreparationParameters",
    "PreparedAnatomy",
    "from_bytes",
    "prepare_anatomy",
    "prepare_anatomy_memo",
    "to_bytes",
]

FORMAT_VERSION = 2
PADDING_MM = 10.0
"""Grid margin around the anatomy's structures."""
FIELD_OBSTACLES = 0
FIELD_BOUNDARY = 1


@dataclass(frozen=True)
class PreparationParameters:
    """What a preparation depends on besides the meshes (part of its storage key)."""

    grid_nodes: int = 8_000_000
    """About this many nodes over the anatomy's extent (4 bytes each per field)."""
    min_spacing_mm: float = 0.4
    band_mm: float = 2.0
    """Exact grid values within this distance of a surface, certified bounds beyond. Past
    the needle's required distance (1.5 mm for the usual needle) the exact triangle layer
    decides anyway, so a band just above it is enough; the build cost grows with its cube."""

    def spacing_mm(self, lo: np.ndarray, hi: np.ndarray) -> float:
        volume = float(np.prod(hi - lo))
        return max(self.min_spacing_mm, (volume / self.grid_nodes) ** (1.0 / 3.0))

    def key(self, content_hash: str) -> str:
        """Storage key: anatomy content + parameters + format version."""
        return (
            f"v{FORMAT_VERSION}-{content_hash[:32]}-n{self.grid_nodes}"
            f"-s{self.min_spacing_mm:g}-b{self.band_mm:g}"
        )


@dataclass(frozen=True, eq=False)
class PreparedAnatomy:
    content_hash: str
    grid: DistanceGrid
    index: TriangleBvh
    build_seconds: float

    @property
    def nbytes(self) -> int:
        return self.grid.nbytes + self.index.nbytes


def _index_of(parts: list[Part]) -> TriangleBvh:
    kept = [p for p in parts if p.role in ("obstacle", "boundary")]
    tris = [p.triangles for p in kept]
    triangle_part = [np.full(len(t), i, dtype=np.int32) for i, t in enumerate(tris)]
    part_field = np.array(
        [FIELD_OBSTACLES if p.role == "obstacle" else FIELD_BOUNDARY for p in kept], dtype=np.int32
    )
    return build_triangle_bvh(
        np.concatenate(tris) if tris else np.zeros((0, 3, 3)),
        np.concatenate(triangle_part) if triangle_part else np.zeros(0, dtype=np.int32),
        part_field,
        tuple(p.name for p in kept),
        tuple(p.structure for p in kept),
        n_fields=2,
    )


def prepare_anatomy(
    anatomy: Anatomy, parameters: PreparationParameters | None = None
) -> PreparedAnatomy:
    """Build the grid and the triangle index of ``anatomy`` (seconds for 10^5 triangles)."""
    params = parameters or PreparationParameters()
    started = time.perf_counter()
    bounds = default_bounds(anatomy, PADDING_MM)
    lo = np.asarray(bounds[0])
    hi = np.asarray(bounds[1])
    grid = build_distance_grid(
        anatomy, bounds_mm=bounds, spacing_mm=params.spacing_mm(lo, hi), band_mm=params.band_mm
    )
    index = _index_of(anatomy.parts())
    return PreparedAnatomy(anatomy.content_hash, grid, index, time.perf_counter() - started)


_MEMO: OrderedDict[str, PreparedAnatomy] = OrderedDict()
_MEMO_ENTRIES = 2
_MEMO_LOCK = threading.Lock()


def prepare_anatomy_memo(
    anatomy: Anatomy, parameters: PreparationParameters | None = None
) -> PreparedAnatomy:
    """:func:`prepare_anatomy`, remembered for the last two anatomies of this process (by
    content hash and parameters: a preparation is a pure function of both). For callers that
    plan one anatomy repeatedly without a stored preparation (tests, scripts)."""
    params = parameters or PreparationParameters()
    key = params.key(anatomy.content_hash)
    with _MEMO_LOCK:
        hit = _MEMO.get(key)
        if hit is not None:
            _MEMO.move_to_end(key)
            return hit
    prepared = prepare_anatomy(anatomy, params)
    with _MEMO_LOCK:
        _MEMO[key] = prepared
        while len(_MEMO) > _MEMO_ENTRIES:
            _MEMO.popitem(last=False)
    return prepared


# --------------------------------------------------------------------------------------
# storage format


def to_bytes(prepared: PreparedAnatomy) -> bytes:
    g = prepared.grid
    ix = prepared.index
    header = {
        "v": FORMAT_VERSION,
        "content_hash": prepared.content_hash,
        "build_seconds": prepared.build_seconds,
        "spacing_mm": g.spacing_mm,
        "band_mm": g.band_mm,
        "obstacle_names": list(g.obstacle_names),
        "boundary_names": list(g.boundary_names),
        "notes": list(g.notes),
        "grid_build_seconds": g.build_seconds,
        "part_names": list(ix.part_names),
        "part_structures": list(ix.part_structures),
    }
    arrays: dict[str, np.ndarray] = {
        "header": np.frombuffer(json.dumps(header).encode(), dtype=np.uint8),
        "origin_mm": g.origin_mm,
        "obstacle_mm": g.obstacle_mm,
        "triangles": ix.triangles,
        "triangle_part": ix.triangle_part,
        "field_range": ix.field_range,
        "field_root": ix.field_root,
        "node_lo": ix.node_lo,
        "node_hi": ix.node_hi,
        "node_a": ix.node_a,
        "node_b": ix.node_b,
        "node_count": ix.node_count,
    }
    if g.boundary_mm is not None:
        arrays["boundary_mm"] = g.boundary_mm
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    return buf.getvalue()


class PreparedFormatError(ValueError):
    """Stored bytes are not a prepared anatomy of this format version."""


def from_bytes(data: bytes) -> PreparedAnatomy:
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            header = json.loads(bytes(z["header"]).decode())
            if header.get("v") != FORMAT_VERSION:
                raise PreparedFormatError(f"prepared-anatomy format {header.get('v')!r}")
            boundary = (
                np.ascontiguousarray(z["boundary_mm"], dtype=np.float32)
                if "boundary_mm" in z.files
                else None
            )
            grid = DistanceGrid(
                origin_mm=np.asarray(z["origin_mm"], dtype=np.float64),
                spacing_mm=float(header["spacing_mm"]),
                obstacle_mm=np.ascontiguousarray(z["obstacle_mm"], dtype=np.float32),
                boundary_mm=boundary,
                structure_mm={},
                band_mm=float(header["band_mm"]),
                content_hash=str(header["content_hash"]),
                obstacle_names=tuple(header["obstacle_names"]),
                boundary_names=tuple(header["boundary_names"]),
                build_seconds=float(header["grid_build_seconds"]),
                notes=tuple(header["notes"]),
            )
            index = TriangleBvh(
                triangles=np.ascontiguousarray(z["triangles"], dtype=np.float64),
                triangle_part=np.ascontiguousarray(z["triangle_part"], dtype=np.int32),
                part_names=tuple(header["part_names"]),
                part_structures=tuple(header["part_structures"]),
                field_range=np.ascontiguousarray(z["field_range"], dtype=np.int32),
                field_root=np.ascontiguousarray(z["field_root"], dtype=np.int32),
                node_lo=np.ascontiguousarray(z["node_lo"], dtype=np.float64),
                node_hi=np.ascontiguousarray(z["node_hi"], dtype=np.float64),
                node_a=np.ascontiguousarray(z["node_a"], dtype=np.int32),
                node_b=np.ascontiguousarray(z["node_b"], dtype=np.int32),
                node_count=np.ascontiguousarray(z["node_count"], dtype=np.int32),
            )
    except (OSError, KeyError, ValueError, zipfile.BadZipFile, json.JSONDecodeError) as exc:
        if isinstance(exc, PreparedFormatError):
            raise
        raise PreparedFormatError(f"unreadable prepared anatomy ({type(exc).__name__})") from exc
    if not math.isfinite(grid.spacing_mm) or grid.spacing_mm <= 0:
        raise PreparedFormatError("prepared anatomy with an invalid grid spacing")
    return PreparedAnatomy(str(header["content_hash"]), grid, index, float(header["build_seconds"]))
