"""Triangle-mesh anatomy for the planner: a prepared anatomy for the search, fcl for certification.

The search checks arcs against the anatomy's prepared fields (:mod:`services.anatomy.prepared`):
a conservative grid where it is decisive, exact triangle distances near the surfaces
(:mod:`services.planning.collision`). Every plan is then certified exactly against the
meshes (:class:`services.anatomy.certify.Certifier`).

Rules: obstacles keep ``radius + clearance`` from the centreline everywhere; when an entry
structure is named, it and the boundary (stay inside, e.g. the pleura, centreline at least
one needle radius inside) are ignored along the first ``exemption_length_mm`` of the path.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from schemas.planning import PlanningProblem
from services.anatomy.certify import Certifier
from services.anatomy.ingest import Anatomy
from services.anatomy.prepared import PreparedAnatomy, prepare_anatomy_memo
from services.planning.collision import (
    EXEMPT_EXACT,
    EXEMPT_SKIP,
    N_META,
    MeshArrays,
)
from services.planning.problem import (
    PLANNER_MARGIN_MM,
    InvalidProblemError,
    StructureClearanceResult,
)

__all__ = ["CLIP_PAD_MM", "MeshFields"]

CLIP_PAD_MM = 2.0
"""The grid is clipped to the workspace plus this margin (points beyond it stay certified:
a lookup outside the grid loses its distance to the grid)."""


def _clip_range(lo_mm: float, hi_mm: float, origin_mm: float, spacing_mm: float, n: int) -> slice:
    i0 = math.floor((lo_mm - origin_mm) / spacing_mm)
    i1 = math.ceil((hi_mm - origin_mm) / spacing_mm)
    i0 = min(max(i0, 0), n - 2)
    i1 = min(max(i1, i0 + 1), n - 1)
    return slice(i0, i1 + 1)


@dataclass
class MeshFields:
    """One anatomy's obstacle model for one problem (implements ``problem.ObstacleModel``)."""

    anatomy: Anatomy
    prepared: PreparedAnatomy
    certifier: Certifier
    entry_structure: str | None
    build_seconds: float

    @staticmethod
    def build(
        anatomy: Anatomy,
        problem: PlanningProblem,
        *,
        prepared: PreparedAnatomy | None = None,
        certifier: Certifier | None = None,
    ) -> MeshFields:
        """``prepared``: the anatomy's stored preparation (built here when not given);
        ``certifier``: its exact checker, when the caller built it already (e.g. while the
        preparation was being fetched)."""
        t0 = time.monotonic()
        entry = problem.insertion.entry_structure
        names = set(anatomy.part_names())
        if entry is not None and entry not in names:
            raise InvalidProblemError(
                f"insertion.entry_structure {entry!r} is not one of the anatomy's structures "
                f"or labels ({', '.join(sorted(names))})"
            )
        if prepared is None:
            prepared = prepare_anatomy_memo(anatomy)
        elif prepared.content_hash != anatomy.content_hash:
            raise ValueError("the prepared fields belong to another anatomy")
        if certifier is None:
            certifier = Certifier(anatomy)
        return MeshFields(anatomy, prepared, certifier, entry, time.monotonic() - t0)

    # ------------------------------------------------------------------ search arrays
    def arrays(self, problem: PlanningProblem) -> MeshArrays:
        """The search's view of the anatomy for ``problem`` (see services.planning.collision)."""
        needle = problem.needle
        grid = self.prepared.grid
        index = self.prepared.index
        exempt = problem.insertion.exemption_length_mm if self.entry_structure is not None else -1.0
        req_obstacles = needle.required_centreline_distance_mm + PLANNER_MARGIN_MM
        req_boundary = 0.5 * needle.outer_diameter_mm + PLANNER_MARGIN_MM
        ws_lo = np.asarray(problem.workspace.min_mm) - CLIP_PAD_MM
        ws_hi = np.asarray(problem.workspace.max_mm) + CLIP_PAD_MM
        h = grid.spacing_mm
        box = tuple(
            _clip_range(ws_lo[d], ws_hi[d], grid.origin_mm[d], h, grid.shape[d]) for d in range(3)
        )
        origin = grid.origin_mm + h * np.array([sl.start for sl in box], dtype=np.float64)
        fields = [grid.obstacle_mm[box]]
        meta = [(req_obstacles, exempt, EXEMPT_EXACT)]
        if grid.boundary_mm is not None:
            fields.append(grid.boundary_mm[box])
            meta.append((req_boundary, exempt, EXEMPT_SKIP))
        values = np.ascontiguousarray(np.stack(fields), dtype=np.float32)
        skip = (
            index.parts_matching(self.entry_structure)
            if self.entry_structure is not None
            else np.zeros(len(index.part_names), dtype=np.uint8)
        )
        return MeshArrays(
            meta=np.array(meta, dtype=np.float64).reshape(-1, N_META),
            origin_mm=origin,
            spacing_mm=float(h),
            values=values,
            triangles=index.triangles,
            triangle_part=index.triangle_part,
            part_skip=skip,
            field_range=index.field_range,
            field_root=index.field_root,
            node_lo=index.node_lo,
            node_hi=index.node_hi,
            node_a=index.node_a,
            node_b=index.node_b,
            node_count=index.node_count,
        )

    # ------------------------------------------------------------------ exact checks
    def _certify(
        self, pts: np.ndarray, problem: PlanningProblem, entry_structure: str | None
    ) -> tuple[bool, list[str], list[StructureClearanceResult]]:
        needle = problem.needle
        k = needle.kappa_max_per_mm
        spacing = (
            float(np.max(np.linalg.norm(np.diff(pts, axis=0), axis=1))) if len(pts) > 1 else 0.0
        )
        cert = self.certifier.certify(
            pts,
            needle_outer_diameter_mm=needle.outer_diameter_mm,
            required_clearance_mm=needle.clearance_mm,
            entry_structure=entry_structure,
            exemption_length_mm=problem.insertion.exemption_length_mm,
            boundary_clearance_mm=0.0,
            chord_tolerance_mm=k * spacing * spacing / 8.0,
        )
        out = [
            StructureClearanceResult(
                structure=c.name,
                role="obstacle",
                min_clearance_mm=c.min_clearance_mm,
                min_clearance_after_exemption_mm=c.after_exemption_mm,
            )
            for c in cert.clearances
        ]
        if cert.boundary is not None:
            d = cert.boundary.min_depth_mm
            out.append(
                StructureClearanceResult(
                    structure=", ".join(cert.boundary.names),
                    role="boundary",
                    min_clearance_mm=d if math.isfinite(d) else 0.0,
                    min_clearance_after_exemption_mm=d if math.isfinite(d) else 0.0,
                )
            )
        return cert.ok, list(cert.reasons), out

    def certify(
        self, pts: np.ndarray, s_mm: np.ndarray, problem: PlanningProblem
    ) -> tuple[bool, list[str], list[StructureClearanceResult]]:
        """Exact mesh rules for a dense polyline base -> tip."""
        return self._certify(pts, problem, self.entry_structure)

    def check_endpoints(
        self, root: np.ndarray, entries: np.ndarray, problem: PlanningProblem
    ) -> tuple[list[bool], list[str]]:
        """Refuse a target inside / too close to an obstacle or outside the boundary, and an
        anatomy in which no insertion point keeps clearance from the non-exempt structures.
        Returns (usable mask over entries, reasons for the unusable ones)."""
        tiny = np.array([root, root + np.array([1e-4, 0.0, 0.0])])
        ok, reasons, _ = self._certify(tiny, problem, None)
        if not ok:
            raise InvalidProblemError("target cannot be reached: " + reasons[0])
        bad: list[str] = []
        mask: list[bool] = []
        for e in entries:
            seg = np.array([e, e + np.array([1e-4, 0.0, 0.0])])
            ok_e, reasons_e, _ = self._certify(seg, problem, self.entry_structure)
            mask.append(ok_e)
            if not ok_e:
                bad.append(f"entry {tuple(float(v) for v in e)}: {reasons_e[0]}")
        if not any(mask):
            raise InvalidProblemError("no usable insertion point: " + "; ".join(bad))
        return mask, bad
