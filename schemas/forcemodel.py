"""Wire contract of the force model (CLI ``capstan evaluate`` and POST /v1/force-profiles).

Pydantic v2 models only; conversion to and from the domain types of
:mod:`services.forcemodel` lives here so routers and the CLI stay thin.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal, Self

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, StrictBool, model_validator

from services.forcemodel.evaluate import ForceEvaluation
from services.forcemodel.model import DEFAULT_KAPPA_MAX_PER_MM, FrictionModel
from services.forcemodel.path import SegmentPath

MAX_SEGMENTS = 10_000
MAX_PATH_LENGTH_MM = 5000.0
"""Longest path (and so segment) evaluated: the planner's longest needle (Needle.max_length_mm)."""
MAX_CURVATURE_PER_MM = 10.0
"""Tightest bend evaluated (radius 0.1 mm), the planner's bound on kappa_max_per_mm; real
steerable needles bend at most ~0.05 1/mm."""

PositiveFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegativeFloat = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class SegmentIn(_Strict):
    """One constant-curvature segment; a path lists them from the base to the tip."""

    length_mm: PositiveFloat = Field(
        le=MAX_PATH_LENGTH_MM,
        description=f"Arc length of the segment (mm), > 0 and <= {MAX_PATH_LENGTH_MM:g}.",
    )
    curvature_per_mm: NonNegativeFloat = Field(
        le=MAX_CURVATURE_PER_MM,
        description=f"Curvature (1/mm), >= 0 and <= {MAX_CURVATURE_PER_MM:g}.",
    )
    mu: NonNegativeFloat | None = Field(
        default=None, description="Tissue friction coefficient override (single models)."
    )
    f_c_mN_per_mm: NonNegativeFloat | None = Field(
        default=None, description="Tissue squeezing pressure override (single models)."
    )
    spinning: StrictBool | None = Field(
        default=None, description="Commanded rotation state (robot runs)."
    )


class PathIn(_Strict):
    """A path as segments base -> tip. Optional per-segment fields: all segments or none.
    The segments' lengths add up to at most ``MAX_PATH_LENGTH_MM``."""

    segments: list[SegmentIn] = Field(
        min_length=1,
        max_length=MAX_SEGMENTS,
        description=f"1 to {MAX_SEGMENTS} segments, base -> tip, of total length at most "
        f"{MAX_PATH_LENGTH_MM:g} mm.",
    )

    @model_validator(mode="after")
    def _all_or_none(self) -> Self:
        total_mm = math.fsum(seg.length_mm for seg in self.segments)
        if total_mm > MAX_PATH_LENGTH_MM:
            raise ValueError(
                f"the segments' lengths add up to {total_mm:.6g} mm; a path may be at most "
                f"{MAX_PATH_LENGTH_MM:g} mm long"
            )
        for name in ("mu", "f_c_mN_per_mm", "spinning"):
            given = [getattr(seg, name) is not None for seg in self.segments]
            if any(given) and not all(given):
                missing = given.index(False)
                raise ValueError(
                    f"'{name}' must be given for every segment or for none "
                    f"(missing at segment {missing})"
                )
        return self

    def to_domain(self) -> SegmentPath:
        segs = self.segments

        def column(name: str) -> list[float] | None:
            if getattr(segs[0], name) is None:
                return None
            return [float(getattr(s, name)) for s in segs]

        spinning = None if segs[0].spinning is None else [bool(s.spinning) for s in segs]
        return SegmentPath(
            length_mm=np.array([s.length_mm for s in segs]),
            curvature_per_mm=np.array([s.curvature_per_mm for s in segs]),
            mu=None if (mu := column("mu")) is None else np.array(mu),
            f_c_mN_per_mm=None if (fc := column("f_c_mN_per_mm")) is None else np.array(fc),
            spinning=None if spinning is None else np.array(spinning, dtype=bool),
        )

    @classmethod
    def from_domain(cls, path: SegmentPath) -> PathIn:
        segs = []
        for i in range(path.n_segments):
            segs.append(
                SegmentIn(
                    length_mm=float(path.length_mm[i]),
                    curvature_per_mm=float(path.curvature_per_mm[i]),
                    mu=None if path.mu is None else float(path.mu[i]),
                    f_c_mN_per_mm=None
                    if path.f_c_mN_per_mm is None
                    else float(path.f_c_mN_per_mm[i]),
                    spinning=None if path.spinning is None else bool(path.spinning[i]),
                )
            )
        return cls(segments=segs)


class FrictionParameters(_Strict):
    """Wire form of :class:`services.forcemodel.model.FrictionModel` (same field names)."""

    kind: Literal["single", "double"]
    pierce_force_rot_mN: PositiveFloat
    pierce_force_norot_mN: PositiveFloat
    mu_rot: NonNegativeFloat
    mu_norot: NonNegativeFloat
    f_c_rot_mN_per_mm: NonNegativeFloat
    f_c_norot_mN_per_mm: NonNegativeFloat
    kappa_max_per_mm: PositiveFloat = DEFAULT_KAPPA_MAX_PER_MM
    shear_force_mN_per_mm: PositiveFloat | None = None

    @model_validator(mode="after")
    def _single_is_consistent(self) -> Self:
        # Reuse the domain validation so the two can never disagree.
        self.to_model()
        return self

    def to_model(self) -> FrictionModel:
        return FrictionModel(
            kind=self.kind,
            pierce_force_rot_mN=self.pierce_force_rot_mN,
            pierce_force_norot_mN=self.pierce_force_norot_mN,
            mu_rot=self.mu_rot,
            mu_norot=self.mu_norot,
            f_c_rot_mN_per_mm=self.f_c_rot_mN_per_mm,
            f_c_norot_mN_per_mm=self.f_c_norot_mN_per_mm,
            kappa_max_per_mm=self.kappa_max_per_mm,
            shear_force_mN_per_mm=self.shear_force_mN_per_mm,
        )

    @classmethod
    def from_model(cls, model: FrictionModel) -> FrictionParameters:
        return cls(
            kind=model.kind,
            pierce_force_rot_mN=model.pierce_force_rot_mN,
            pierce_force_norot_mN=model.pierce_force_norot_mN,
            mu_rot=model.mu_rot,
            mu_norot=model.mu_norot,
            f_c_rot_mN_per_mm=model.f_c_rot_mN_per_mm,
            f_c_norot_mN_per_mm=model.f_c_norot_mN_per_mm,
            kappa_max_per_mm=model.kappa_max_per_mm,
            shear_force_mN_per_mm=model.shear_force_mN_per_mm,
        )


def _nan_to_none(values: np.ndarray) -> list[float | None]:
    return [None if math.isnan(v) else v for v in values.tolist()]


class ForceProfileSamplesOut(BaseModel):
    """Dense samples base -> tip; each segment boundary appears twice (f_perp may jump).

    ``n_mN`` for a double model is the larger active chain, so
    ``normal_force_mN_per_mm = kappa * n_mN`` is the cost density; ``n_rot_mN`` /
    ``n_norot_mN`` are the chains (null where not started), double models only.
    """

    model_config = ConfigDict(extra="forbid")

    s_mm: list[float]
    n_mN: list[float]
    normal_force_mN_per_mm: list[float]
    n_rot_mN: list[float | None] | None = None
    n_norot_mN: list[float | None] | None = None


class ForceEvaluationOut(BaseModel):
    """Result of evaluating the force model on a path."""

    model_config = ConfigDict(extra="forbid")

    max_normal_force_mN_per_mm: float = Field(description="Peak f_perp, the planner's cost.")
    insertion_force_mN: float = Field(description="Axial force n(0) at the insertion site.")
    argmax_s_mm: float = Field(description="Smallest arc length where the peak is attained.")
    total_length_mm: float
    parameters: FrictionParameters
    profile: ForceProfileSamplesOut

    @classmethod
    def from_evaluation(cls, ev: ForceEvaluation, model: FrictionModel) -> ForceEvaluationOut:
        prof = ev.profile
        return cls(
            max_normal_force_mN_per_mm=ev.max_normal_force_mN_per_mm,
            insertion_force_mN=ev.insertion_force_mN,
            argmax_s_mm=ev.argmax_s_mm,
            total_length_mm=ev.total_length_mm,
            parameters=FrictionParameters.from_model(model),
            profile=ForceProfileSamplesOut(
                s_mm=prof.s_mm.tolist(),
                n_mN=prof.n_mN.tolist(),
                normal_force_mN_per_mm=prof.normal_force_mN_per_mm.tolist(),
                n_rot_mN=None if prof.n_rot_mN is None else _nan_to_none(prof.n_rot_mN),
                n_norot_mN=None if prof.n_norot_mN is None else _nan_to_none(prof.n_norot_mN),
            ),
        )
