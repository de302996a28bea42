"""Triangle-mesh anatomy for the planner: conservative grids for the search, fcl for certification.

The search reads certified lower bounds of signed distances from one regular grid
(:mod:`services.anatomy.sdf`): it may reject a free edge, never accept a colliding one. Every
plan is then certified exactly against the meshes (:class:`services.anatomy.certify.Certifier`).

Fields and rules (issue 8): obstacles keep ``radius + clearance`` from the centreline
everywhere; the entry structure (kept in its own field) and the boundary (stay inside, e.g. the
pleura, centreline at least one needle radius inside) are ignored along the first
``exemption_length_mm`` of the path, when an entry structure is named.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass

import numpy as np

from schemas.planning import PlanningProblem
from services.anatomy.certify import Certifier
from services.anatomy.ingest import Anatomy
from services.anatomy.sdf import DistanceGrid, build_distance_grid, get_or_build_grid
from services.planning import rgrrt
from services.planning.problem import PLANNER_MARGIN_MM, InvalidProblemError
from services.planning.verify import StructureClearanceResult

__all__ = ["GRID_TARGET_NODES", "MeshFields", "choose_spacing_mm"]

GRID_TARGET_NODES = 16_000_000
"""Grid resolution: about this many nodes over the workspace (64 MB per float32 field)."""
MIN_SPACING_MM = 0.4
GRID_PAD_MM = 2.0


def choose_spacing_mm(lo: np.ndarray, hi: np.ndarray) -> float:
    volume = float(np.prod(hi - lo))
    return max(MIN_SPACING_MM, (volume / GRID_TARGET_NODES) ** (1.0 / 3.0))


@dataclass
class MeshFields:
    anatomy: Anatomy
    grid: DistanceGrid
    certifier: Certifier
    entry_structure: str | None
    build_seconds: float

    @staticmethod
    def build(
        anatomy: Anatomy, problem: PlanningProblem, *, cache_dir: str | os.PathLike[str] | None
    ) -> MeshFields:
        t0 = time.monotonic()
        entry = problem.insertion.entry_structure
        names = {s.name for s in anatomy.structures}
        if entry is not None and entry not in names:
            raise InvalidProblemError(
                f"insertion.entry_structure {entry!r} is not one of the anatomy's structures "
                f"({', '.join(sorted(names))})"
            )
        lo = np.array(problem.workspace.min_mm) - GRID_PAD_MM
        hi = np.array(problem.workspace.max_mm) + GRID_PAD_MM
        spacing = choose_spacing_mm(lo, hi)
        req = problem.needle.required_centreline_distance_mm
        band = max(3.0, req + 2.0 * spacing)
        bounds = (
            (float(lo[0]), float(lo[1]), float(lo[2])),
            (float(hi[0]), float(hi[1]), float(hi[2])),
        )
        separate = (entry,) if entry is not None else ()
        if cache_dir is not None:
            grid = get_or_build_grid(
                anatomy,
                cache_dir=cache_dir,
                spacing_mm=spacing,
                bounds_mm=bounds,
                band_mm=band,
                separate_structures=separate,
            )
        else:
            grid = build_distance_grid(
                anatomy,
                bounds_mm=bounds,
                spacing_mm=spacing,
                band_mm=band,
                separate_structures=separate,
            )
        certifier = Certifier(anatomy)
        return MeshFields(anatomy, grid, certifier, entry, time.monotonic() - t0)

    # ------------------------------------------------------------------ search arrays
    def arrays(self, problem: PlanningProblem) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
        """(gmeta, origin, spacing, stacked fields) for :func:`services.planning.rgrrt.arc_free`."""
        needle = problem.needle
        req = needle.required_centreline_distance_mm + PLANNER_MARGIN_MM
        exempt = problem.insertion.exemption_length_mm if self.entry_structure is not None else -1.0
        fields: list[np.ndarray] = [self.grid.obstacle_mm]
        meta: list[tuple[float, float]] = [(req, -1.0)]
        for name, values in self.grid.structure_mm.items():
            fields.append(values)
            meta.append((req, exempt if name == self.entry_structure else -1.0))
        if self.grid.boundary_mm is not None:
            fields.append(self.grid.boundary_mm)
            meta.append((0.5 * needle.outer_diameter_mm + PLANNER_MARGIN_MM, exempt))
        gvals = fields[0][None] if len(fields) == 1 else np.stack(fields)
        gvals = np.ascontiguousarray(gvals, dtype=np.float32)
        gmeta = np.array(meta, dtype=np.float64).reshape(-1, rgrrt.N_GMETA)
        return (
            gmeta,
            np.asarray(self.grid.origin_mm, dtype=np.float64),
            float(self.grid.spacing_mm),
            gvals,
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
