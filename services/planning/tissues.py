"""Tissue-aware evaluation of certified plans: the plan's tissue table along the anatomy's
tissue regions.

The search optimises one parameter set, the table's default entry, because its per-edge
force update (:mod:`services.planning.rgrrt`) has no notion of where a tissue boundary
falls. Each plan the search finds is then re-evaluated here, after certification: the
tissue along the path is found from the regions' closed surfaces
(:func:`services.anatomy.tissue_regions.tissue_intervals`) and the force model is run piece
by piece (:func:`services.forcemodel.tissues.evaluate_tissues`). The result is reported
beside the one-tissue cost, never instead of it, so the search's bound stays the quantity it
optimises.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from schemas.forcemodel import tissue_table
from schemas.planning import PlanningProblem, SolutionTissues, TissueIntervalOut
from services.anatomy.tissue_regions import PathArc, TissueRegion, tissue_intervals
from services.forcemodel.model import FrictionModel
from services.forcemodel.path import SegmentPath
from services.forcemodel.tissues import (
    TissueEvaluation,
    TissueInterval,
    TissueTable,
    evaluate_tissues,
)
from services.planning.geometry import Segment

__all__ = ["PlanTissues", "plan_arcs", "plan_tissues"]

CERTIFIED_SAMPLES_PER_MM = 1.0
"""Sampling of the certificate's force evaluation (:func:`services.planning.verify.certify_plan`):
the same here, so a path entirely in the default tissue reports the certified force exactly."""


@dataclass(frozen=True, eq=False)
class PlanTissues:
    """A plan's tissue table (entries at the needle's curvature limit) and the anatomy's
    tissue regions."""

    table: TissueTable
    regions: tuple[TissueRegion, ...]

    def evaluate(
        self, segments: Sequence[Segment]
    ) -> tuple[list[TissueInterval], TissueEvaluation]:
        """The tissue intervals of a certified path and its tissue-aware force evaluation."""
        intervals = tissue_intervals(plan_arcs(segments), self.regions)
        path = SegmentPath(
            length_mm=np.array([s.length_mm for s in segments]),
            curvature_per_mm=np.array([s.curvature_per_mm for s in segments]),
        )
        tev = evaluate_tissues(path, self.table, intervals, samples_per_mm=CERTIFIED_SAMPLES_PER_MM)
        return intervals, tev

    def report(self, segments: Sequence[Segment]) -> SolutionTissues:
        """The wire form of :meth:`evaluate` for a solution."""
        intervals, tev = self.evaluate(segments)
        return SolutionTissues(
            intervals=[
                TissueIntervalOut(s_start_mm=iv.s_start_mm, s_end_mm=iv.s_end_mm, tissue=iv.tissue)
                for iv in intervals
            ],
            max_normal_force_mN_per_mm=tev.evaluation.max_normal_force_mN_per_mm,
            force_margin=tev.force_margin,
            tip_tissue=tev.tip_tissue,
        )


def plan_tissues(
    problem: PlanningProblem,
    default: FrictionModel | None,
    regions: Sequence[TissueRegion],
) -> PlanTissues | None:
    """The plan's tissues when it has a table and the anatomy has regions, else None.

    ``default`` is the planner's own model (the problem's friction at the needle's curvature
    limit); every named tissue is brought to the same limit, which a table requires.
    """
    if default is None or not problem.tissues or not regions:
        return None
    kmax = default.kappa_max_per_mm
    named = {
        name: p.model_copy(update={"kappa_max_per_mm": kmax}) for name, p in problem.tissues.items()
    }
    return PlanTissues(tissue_table(default, named), tuple(regions))


def plan_arcs(segments: Sequence[Segment]) -> list[PathArc]:
    """The certified segments as arcs for the crossing search.

    A straight segment has no bend direction of its own; any unit normal serves (the crossing
    search ignores it at zero curvature). Tangent and bend are re-normalised to the arcs'
    tolerance: the planner keeps them unit only to its own, looser one.
    """
    out: list[PathArc] = []
    for seg in segments:
        t = np.asarray(seg.tangent, dtype=np.float64)
        t = t / np.linalg.norm(t)
        b = np.asarray(seg.bend, dtype=np.float64) if seg.curvature_per_mm > 0.0 else np.zeros(3)
        b = b - float(b @ t) * t
        if not np.linalg.norm(b) > 1e-6:
            axis = np.eye(3)[int(np.argmin(np.abs(t)))]
            b = axis - float(axis @ t) * t
        b = b / np.linalg.norm(b)
        out.append(
            PathArc(
                start_mm=(float(seg.start_mm[0]), float(seg.start_mm[1]), float(seg.start_mm[2])),
                tangent=(float(t[0]), float(t[1]), float(t[2])),
                bend=(float(b[0]), float(b[1]), float(b[2])),
                curvature_per_mm=float(seg.curvature_per_mm),
                length_mm=float(seg.length_mm),
            )
        )
    return out
