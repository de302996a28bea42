"""Wire contract of the force model (CLI ``capstan evaluate`` and POST /v1/force-profiles).

Pydantic v2 models only; conversion to and from the domain types of
:mod:`services.forcemodel` lives here so routers and the CLI stay thin.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal, Self

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, StrictBool, field_validator, model_validator

from services.forcemodel import bounds
from services.forcemodel.evaluate import ForceEvaluation
from services.forcemodel.model import DEFAULT_KAPPA_MAX_PER_MM, FrictionModel
from services.forcemodel.path import SegmentPath
from services.forcemodel.tissues import (
    DEFAULT_TISSUE,
    MAX_TISSUES,
    TissueEvaluation,
    TissueInterval,
    TissueTable,
)

MAX_SEGMENTS = 10_000
MAX_PATH_LENGTH_MM = 5000.0
"""Longest path (and so segment) evaluated: the planner's longest needle (Needle.max_length_mm)."""
MAX_CURVATURE_PER_MM = 10.0
"""Tightest bend evaluated (radius 0.1 mm), the planner's bound on kappa_max_per_mm; real
steerable needles bend at most ~0.05 1/mm."""

MAX_TISSUE_INTERVALS = 10_000
TISSUE_NAME_PATTERN = r"^[a-z0-9][a-z0-9._-]{0,63}$"

PositiveFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegativeFloat = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
TissueName = Annotated[str, Field(pattern=TISSUE_NAME_PATTERN)]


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
        default=None,
        le=bounds.MU_MAX,
        description="Tissue friction coefficient override (single models), at most "
        f"{bounds.MU_MAX:g}.",
    )
    f_c_mN_per_mm: NonNegativeFloat | None = Field(
        default=None,
        le=bounds.F_C_MAX_MN_PER_MM,
        description="Tissue squeezing pressure override (single models); mu * f_c is 0 or "
        f"{bounds.MU_F_C_MIN_MN_PER_MM:g} to {bounds.MU_F_C_MAX_MN_PER_MM:g} mN/mm.",
    )
    spinning: StrictBool | None = Field(
        default=None, description="Commanded rotation state (robot runs)."
    )

    @model_validator(mode="after")
    def _plausible_product(self) -> Self:
        if self.mu is not None and self.f_c_mN_per_mm is not None:
            problem = bounds.mu_f_c_problem(self.mu, self.f_c_mN_per_mm)
            if problem:
                raise ValueError(problem)
        return self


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


_FP_RANGE = f"plausible range {bounds.PIERCE_FORCE_MIN_MN:g} to {bounds.PIERCE_FORCE_MAX_MN:g}"
_MU_RANGE = (
    f"0 to {bounds.MU_MAX:g}; mu * f_c is 0 or {bounds.MU_F_C_MIN_MN_PER_MM:g} to "
    f"{bounds.MU_F_C_MAX_MN_PER_MM:g} mN/mm"
)


class FrictionParameters(_Strict):
    """Wire form of :class:`services.forcemodel.model.FrictionModel` (same field names).

    Values outside the plausible ranges (docs/science.md) are refused with a message naming
    the likely unit mistake; the fits only produce values inside them."""

    kind: Literal["single", "double"]
    pierce_force_rot_mN: PositiveFloat = Field(description=f"F_p,rot (mN), {_FP_RANGE} mN.")
    pierce_force_norot_mN: PositiveFloat = Field(description=f"F_p,norot (mN), {_FP_RANGE} mN.")
    mu_rot: NonNegativeFloat = Field(description=f"Friction coefficient, {_MU_RANGE}.")
    mu_norot: NonNegativeFloat = Field(description=f"Friction coefficient, {_MU_RANGE}.")
    f_c_rot_mN_per_mm: NonNegativeFloat = Field(
        description=f"Squeezing pressure (mN/mm), at most {bounds.F_C_MAX_MN_PER_MM:g}."
    )
    f_c_norot_mN_per_mm: NonNegativeFloat = Field(
        description=f"Squeezing pressure (mN/mm), at most {bounds.F_C_MAX_MN_PER_MM:g}."
    )
    kappa_max_per_mm: PositiveFloat = Field(
        default=DEFAULT_KAPPA_MAX_PER_MM,
        le=MAX_CURVATURE_PER_MM,
        description=f"Needle maximum curvature (1/mm), at most {MAX_CURVATURE_PER_MM:g}.",
    )
    shear_force_mN_per_mm: PositiveFloat | None = Field(
        default=None,
        description=f"f_shear (mN/mm), plausible range {bounds.SHEAR_FORCE_MIN_MN_PER_MM:g} to "
        f"{bounds.SHEAR_FORCE_MAX_MN_PER_MM:g} mN/mm.",
    )

    @field_validator("pierce_force_rot_mN", "pierce_force_norot_mN")
    @classmethod
    def _plausible_pierce_force(cls, value: float) -> float:
        return _plausible(value, bounds.pierce_force_problem(value))

    @field_validator("mu_rot", "mu_norot")
    @classmethod
    def _plausible_mu(cls, value: float) -> float:
        return _plausible(value, bounds.mu_problem(value))

    @field_validator("f_c_rot_mN_per_mm", "f_c_norot_mN_per_mm")
    @classmethod
    def _plausible_f_c(cls, value: float) -> float:
        return _plausible(value, bounds.f_c_problem(value))

    @field_validator("shear_force_mN_per_mm")
    @classmethod
    def _plausible_shear_force(cls, value: float | None) -> float | None:
        return None if value is None else _plausible(value, bounds.shear_force_problem(value))

    @model_validator(mode="after")
    def _plausible_products(self) -> Self:
        for chain in ("rot", "norot"):
            mu = getattr(self, f"mu_{chain}")
            problem = bounds.mu_f_c_problem(mu, getattr(self, f"f_c_{chain}_mN_per_mm"))
            if problem:
                raise ValueError(f"{chain} chain: {problem}")
        return self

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
        """The wire form of a domain model, not re-checked against the plausible ranges: a
        parameter set stored before they existed must still be readable."""
        return cls.model_construct(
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


class TissueIntervalIn(_Strict):
    """The tissue on one stretch of arc length; a list of them covers the path base -> tip."""

    s_start_mm: NonNegativeFloat = Field(le=MAX_PATH_LENGTH_MM)
    s_end_mm: PositiveFloat = Field(le=MAX_PATH_LENGTH_MM)
    tissue: TissueName = Field(description="'default' or a named tissue of the table.")

    def to_domain(self) -> TissueInterval:
        return TissueInterval(self.s_start_mm, self.s_end_mm, self.tissue)


TissueIntervals = Annotated[
    list[TissueIntervalIn],
    Field(
        min_length=1,
        max_length=MAX_TISSUE_INTERVALS,
        description="Contiguous intervals from s = 0 to the path's length, each naming its "
        "tissue (docs/tissues.md).",
    ),
]
NamedTissues = Annotated[
    dict[TissueName, FrictionParameters],
    Field(max_length=MAX_TISSUES, description="Named tissues over the default parameters."),
]


def tissue_table(default: FrictionModel, tissues: dict[str, FrictionParameters]) -> TissueTable:
    """The domain table; ValueError (kind, kappa_max, 'default' as a name) as the core says."""
    if DEFAULT_TISSUE in tissues:
        raise ValueError(f"'{DEFAULT_TISSUE}' is the default entry, not a named tissue")
    return TissueTable(default=default, tissues={k: v.to_model() for k, v in tissues.items()})


class TissuesAlongIn(_Strict):
    """A tissue file for ``capstan evaluate --tissues``: named tissues over the chosen
    parameter set, and the intervals along the path."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "tissues": {
                        "tumour": {
                            "kind": "single",
                            "pierce_force_rot_mN": 400.0,
                            "pierce_force_norot_mN": 400.0,
                            "mu_rot": 0.3,
                            "mu_norot": 0.3,
                            "f_c_rot_mN_per_mm": 40.0,
                            "f_c_norot_mN_per_mm": 40.0,
                        }
                    },
                    "intervals": [
                        {"s_start_mm": 0, "s_end_mm": 55, "tissue": "default"},
                        {"s_start_mm": 55, "s_end_mm": 70, "tissue": "tumour"},
                    ],
                }
            ]
        }
    )

    tissues: NamedTissues = Field(default_factory=dict)
    intervals: TissueIntervals


def _plausible(value: float, problem: str | None) -> float:
    if problem:
        raise ValueError(problem)
    return value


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
    tissue: list[str] | None = Field(
        default=None,
        description="Tissue at each sample (a sample on a crossing appears once per side); "
        "only when tissue intervals were given.",
    )


class CurvatureWarningOut(BaseModel):
    """Segments bent tighter than the needle's kappa_max: the force model still evaluates
    them (it holds for any curvature), but the needle cannot follow such a path, so the
    profile describes a path it will not take. kappa_max also decides the double model's
    chains, which is why it is reported rather than refused."""

    model_config = ConfigDict(extra="forbid")

    code: Literal["curvature-above-kappa-max"] = "curvature-above-kappa-max"
    message: str
    kappa_max_per_mm: float
    segments: list[int] = Field(description="Indices (base -> tip, from 0) of the segments.")
    excess_per_mm: list[float] = Field(
        description="curvature_per_mm - kappa_max_per_mm of each listed segment."
    )


def curvature_warnings(path: PathIn, kappa_max_per_mm: float) -> list[CurvatureWarningOut]:
    """A warning listing every segment whose curvature exceeds kappa_max (none: [])."""
    above = [
        (i, seg.curvature_per_mm - kappa_max_per_mm)
        for i, seg in enumerate(path.segments)
        if seg.curvature_per_mm > kappa_max_per_mm
    ]
    if not above:
        return []
    worst_i, worst = max(above, key=lambda item: item[1])
    message = (
        f"{len(above)} segment{'s' if len(above) > 1 else ''} bend tighter than kappa_max "
        f"{kappa_max_per_mm:g} 1/mm (worst: segment {worst_i}, by {worst:g} 1/mm); the "
        "needle cannot follow this path"
    )
    return [
        CurvatureWarningOut(
            message=message,
            kappa_max_per_mm=kappa_max_per_mm,
            segments=[i for i, _ in above],
            excess_per_mm=[d for _, d in above],
        )
    ]


class ForceEvaluationOut(BaseModel):
    """Result of evaluating the force model on a path."""

    model_config = ConfigDict(extra="forbid")

    max_normal_force_mN_per_mm: float = Field(description="Peak f_perp, the planner's cost.")
    insertion_force_mN: float = Field(description="Axial force n(0) at the insertion site.")
    argmax_s_mm: float = Field(description="Smallest arc length where the peak is attained.")
    total_length_mm: float
    parameters: FrictionParameters
    profile: ForceProfileSamplesOut
    force_margin: float | None = Field(
        default=None,
        description="Peak over s of f_perp(s) / f_shear(tissue at s); above 1 the model "
        "predicts shearing. Null if a tissue on the path has no f_shear.",
    )
    tissues: dict[str, FrictionParameters] | None = Field(
        default=None,
        description="The named tissues used over `parameters` (the default tissue); only "
        "when tissue intervals were given.",
    )
    tip_tissue: str | None = Field(
        default=None, description="The tissue at the tip, whose F_p the evaluation used."
    )

    @classmethod
    def from_tissue_evaluation(
        cls, tev: TissueEvaluation, table: TissueTable, *, report_tissues: bool
    ) -> ForceEvaluationOut:
        """The evaluation's numbers, the margin and, with ``report_tissues``, the tissue
        along the profile and the table used."""
        out = cls.from_evaluation(tev.evaluation, table.default)
        out.force_margin = tev.force_margin
        if report_tissues:
            out.profile.tissue = tev.sample_tissue()
            out.tissues = {k: FrictionParameters.from_model(m) for k, m in table.tissues.items()}
            out.tip_tissue = tev.tip_tissue
        return out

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
