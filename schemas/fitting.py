"""Wire contract of the fitting service: datasets, fit jobs, parameter sets, aliases.

Pydantic v2 models (extra fields forbidden, finite numbers only) plus the conversions to
and from the domain types of :mod:`services.fitting` and
:mod:`services.stores.parameter_sets`, so routers, the worker and the CLI stay thin.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Sequence
from typing import Annotated, Any, Literal, Self

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, StrictBool, field_validator, model_validator

from schemas.forcemodel import FrictionParameters
from schemas.jobs import job_error_fields, with_rfc3339
from services.fitting.fit import (
    DataSizeOptions,
    FitJobOptions,
    FitMethod,
    FitOptions,
    FitReport,
)
from services.fitting.ranking import RankingResult
from services.fitting.runs import RunData, RunValidationError, ShearStatus
from services.forcemodel import bounds
from services.forcemodel.model import DEFAULT_KAPPA_MAX_PER_MM, FrictionModel
from services.forcemodel.tissues import DEFAULT_TISSUE, MAX_TISSUES

MAX_RUNS = 10_000
MAX_SEGMENTS_PER_RUN = 1_000
MAX_SAMPLES_PER_RUN = 200_000
RUN_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$"
NAME_PATTERN = r"^[a-z0-9][a-z0-9._-]{0,63}$"
TISSUE_PATTERN = NAME_PATTERN
"""Tissue names follow parameter-set names (services/forcemodel/tissues.py checks the same)."""
DEFAULT_F_SHEAR_MN_PER_MM = 17.6

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
PositiveFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegativeFloat = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
ShearStatusWire = Literal["sheared", "not_sheared", "unknown"]
TissueName = Annotated[str, Field(pattern=TISSUE_PATTERN)]
MethodWire = Literal["force-single", "force-double", "shear-single", "shear-double"]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


# ------------------------------------------------------------------------------- datasets


class RunSegmentIn(_Strict):
    """One commanded segment of a run (base -> tip order in the list)."""

    length_mm: PositiveFloat = Field(description="Arc length of the segment (mm), > 0.")
    curvature_per_mm: NonNegativeFloat = Field(
        description="Commanded curvature (1/mm): 0 while spinning, duty * kappa_max when "
        "duty-cycled."
    )
    spinning: StrictBool = Field(description="Commanded rotation state on this segment.")


class ForceSamplesIn(_Strict):
    """Axial insertion-force samples: parallel arrays, depths non-decreasing."""

    depth_mm: list[FiniteFloat] = Field(
        min_length=1, max_length=MAX_SAMPLES_PER_RUN, description="Insertion depth (mm)."
    )
    force_mN: list[FiniteFloat] = Field(
        min_length=1, max_length=MAX_SAMPLES_PER_RUN, description="Measured F_ins (mN)."
    )


class RunIn(_Strict):
    """One needle-robot run: commanded path, optional forces, shearing outcome."""

    run_id: str = Field(pattern=RUN_ID_PATTERN, description="Unique within the dataset.")
    segments: list[RunSegmentIn] = Field(min_length=1, max_length=MAX_SEGMENTS_PER_RUN)
    force_samples: ForceSamplesIn | None = None
    shear_status: ShearStatusWire | None = Field(
        default=None,
        description="'sheared' (shear_depth_mm required), 'not_sheared' (reached "
        "final_depth_mm intact) or 'unknown'. Default: 'sheared' if shear_depth_mm is given, "
        "else 'unknown'.",
    )
    shear_depth_mm: PositiveFloat | None = Field(default=None, description="Labelled depth.")
    final_depth_mm: PositiveFloat | None = Field(
        default=None,
        description="Depth where the run ended. Default: the shear depth, else the last "
        "force sample, else the path length.",
    )


class DatasetIn(_Strict):
    """A dataset upload (JSON). CSV uploads are converted into this form."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "name": "bench-gelatin-2026",
                    "description": "Two runs in 10 % gelatin",
                    "runs": [
                        {
                            "run_id": "r1",
                            "segments": [
                                {"length_mm": 30, "curvature_per_mm": 0, "spinning": True},
                                {"length_mm": 40, "curvature_per_mm": 0.01, "spinning": False},
                            ],
                            "force_samples": {
                                "depth_mm": [0, 20, 40, 60],
                                "force_mN": [0, 110, 260, 420],
                            },
                            "shear_status": "not_sheared",
                            "final_depth_mm": 70,
                        },
                        {
                            "run_id": "r2",
                            "segments": [
                                {"length_mm": 50, "curvature_per_mm": 0.02, "spinning": False}
                            ],
                            "shear_depth_mm": 35,
                        },
                    ],
                    "provenance": {"rig": "bench-2", "operator": "lab"},
                }
            ]
        }
    )

    name: str = Field(min_length=1, max_length=200)
    description: str | None = Field(default=None, max_length=4000)
    tissue: TissueName | None = Field(
        default=None,
        description="The tissue the runs were made in (e.g. 'tumour'), so that fits can be "
        "run per tissue and combined into a tissue table.",
    )
    runs: list[RunIn] = Field(min_length=1, max_length=MAX_RUNS)
    provenance: dict[str, Any] | None = Field(
        default=None, description="Free JSON describing how the data were obtained."
    )

    @field_validator("provenance")
    @classmethod
    def _small_provenance(cls, value: dict[str, Any] | None) -> dict[str, Any] | None:
        if value is not None and len(json.dumps(value, allow_nan=False)) > 64_000:
            raise ValueError("provenance must serialise to at most 64000 characters")
        return value


class DatasetValidationError(ValueError):
    """Every problem found in an upload, each with the field path (and row for CSV)."""

    def __init__(self, errors: list[dict[str, str]]) -> None:
        head = errors[0] if errors else {"field": "body", "message": "invalid"}
        super().__init__(f"{head['field']}: {head['message']}")
        self.errors = errors


def _domain_field(prefix: str, exc: RunValidationError) -> str:
    field = exc.field
    if exc.index is not None:
        head, _, rest = field.partition(".")
        if head == "segments" and rest:
            return f"{prefix}.segments[{exc.index}].{rest}"
        return f"{prefix}.{field}[{exc.index}]"
    return f"{prefix}.{field}"


def run_to_domain(run: RunIn) -> RunData:
    status = run.shear_status
    if status is None:
        status = "sheared" if run.shear_depth_mm is not None else "unknown"
    fs = run.force_samples
    return RunData(
        run_id=run.run_id,
        segment_length_mm=np.array([s.length_mm for s in run.segments]),
        segment_curvature_per_mm=np.array([s.curvature_per_mm for s in run.segments]),
        segment_spinning=np.array([s.spinning for s in run.segments], dtype=bool),
        force_depth_mm=None if fs is None else np.array(fs.depth_mm, dtype=np.float64),
        force_mN=None if fs is None else np.array(fs.force_mN, dtype=np.float64),
        shear_status=ShearStatus(status),
        shear_depth_mm=run.shear_depth_mm,
        final_depth_mm=math.nan if run.final_depth_mm is None else run.final_depth_mm,
    )


def dataset_to_runs(dataset: DatasetIn, *, prefix: str = "body.runs") -> list[RunData]:
    """Validate every run (all errors collected, each naming its field) -> domain runs."""
    errors: list[dict[str, str]] = []
    runs: list[RunData] = []
    seen: dict[str, int] = {}
    for i, run in enumerate(dataset.runs):
        where = f"{prefix}[{i}]"
        if run.run_id in seen:
            errors.append(
                {
                    "field": f"{where}.run_id",
                    "message": f"duplicate run_id '{run.run_id}' (also runs[{seen[run.run_id]}])",
                    "code": "duplicate",
                }
            )
            continue
        seen[run.run_id] = i
        try:
            runs.append(run_to_domain(run))
        except RunValidationError as exc:
            errors.append(
                {"field": _domain_field(where, exc), "message": exc.message, "code": "invalid"}
            )
        if len(errors) >= 100:
            break
    if errors:
        raise DatasetValidationError(errors)
    return runs


def run_from_domain(run: RunData) -> RunIn:
    fs = None
    if run.force_depth_mm is not None and run.force_mN is not None:
        fs = ForceSamplesIn(depth_mm=run.force_depth_mm.tolist(), force_mN=run.force_mN.tolist())
    return RunIn(
        run_id=run.run_id,
        segments=[
            RunSegmentIn(length_mm=float(ell), curvature_per_mm=float(k), spinning=bool(sp))
            for ell, k, sp in zip(
                run.segment_length_mm,
                run.segment_curvature_per_mm,
                run.segment_spinning,
                strict=True,
            )
        ],
        force_samples=fs,
        shear_status=run.shear_status.value,
        shear_depth_mm=run.shear_depth_mm,
        final_depth_mm=run.final_depth_mm,
    )


def canonical_runs_json(runs: Sequence[RunData]) -> str:
    """Deterministic JSON of the runs' content (every default made explicit)."""
    payload = [run_from_domain(r).model_dump(mode="json") for r in runs]
    return json.dumps(payload, sort_keys=True, separators=(",", ":"), allow_nan=False)


def content_sha256(runs: Sequence[RunData]) -> str:
    """Hash of the data only (not name/description): a CSV and a JSON upload of the same
    runs hash the same."""
    return hashlib.sha256(canonical_runs_json(runs).encode()).hexdigest()


class DatasetOut(_Strict):
    id: str
    name: str
    description: str | None
    n_runs: int
    n_force_samples: int
    n_sheared: int
    n_not_sheared: int
    run_ids: list[str]
    content_sha256: str
    upload_format: Literal["json", "csv"]
    created_at: float = Field(description="Unix time (s).")
    created_by: str
    provenance: dict[str, Any] | None = None
    tissue: str | None = None


class DatasetPage(_Strict):
    items: list[DatasetOut]
    next_cursor: str | None


# -------------------------------------------------------------------------------- fitting


class DataSizeCurveIn(_Strict):
    """Paper Fig. 9: fit on d random runs (repeated), tau_D on the runs left out."""

    sizes: list[Annotated[int, Field(ge=1, le=MAX_RUNS)]] = Field(
        default=[2, 4, 6, 8, 12, 16, 20], min_length=1, max_length=50
    )
    repeats: int = Field(default=10, ge=1, le=100)


class FitRequest(_Strict):
    """Start a fit of one method on a stored dataset; success creates a parameter set."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "dataset_id": "dst_0123456789abcdef01234567",
                    "method": "shear-double",
                    "parameter_set_name": "gelatin-10",
                    "n_fit_runs": 20,
                    "seed": 0,
                }
            ]
        }
    )

    dataset_id: str
    method: MethodWire
    parameter_set_name: str = Field(
        pattern=NAME_PATTERN,
        description="The fitted parameters become the next version of this name.",
    )
    n_fit_runs: int | None = Field(
        default=None,
        ge=1,
        le=MAX_RUNS,
        description="Runs used for fitting (seeded random choice); the rest are held out. "
        "Default: all eligible runs.",
    )
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    f_shear_mN_per_mm: PositiveFloat = Field(
        default=DEFAULT_F_SHEAR_MN_PER_MM,
        description="Fixed f_shear of shear fits (mN/mm), plausible range "
        f"{bounds.SHEAR_FORCE_MIN_MN_PER_MM:g} to {bounds.SHEAR_FORCE_MAX_MN_PER_MM:g}.",
    )
    kappa_max_per_mm: PositiveFloat = Field(default=DEFAULT_KAPPA_MAX_PER_MM, le=1.0)
    time_limit_s: PositiveFloat = Field(default=120.0, description="Whole job, incl. curve.")
    n_starts: int | None = Field(default=None, ge=1, le=20)
    n_permutations: int = Field(default=10_000, ge=1, le=1_000_000)
    data_size_curve: DataSizeCurveIn | None = None
    note: str | None = Field(default=None, max_length=2000)

    @field_validator("f_shear_mN_per_mm")
    @classmethod
    def _plausible_f_shear(cls, value: float) -> float:
        problem = bounds.shear_force_problem(value)
        if problem:
            raise ValueError(problem)
        return value

    def to_job_options(self) -> FitJobOptions:
        curve = None
        if self.data_size_curve is not None:
            curve = DataSizeOptions(
                sizes=tuple(self.data_size_curve.sizes), repeats=self.data_size_curve.repeats
            )
        return FitJobOptions(
            method=FitMethod(self.method),
            fit=FitOptions(
                f_shear_mN_per_mm=self.f_shear_mN_per_mm,
                kappa_max_per_mm=self.kappa_max_per_mm,
                time_limit_s=self.time_limit_s,
                n_starts=self.n_starts,
            ),
            n_fit_runs=self.n_fit_runs,
            seed=self.seed,
            n_permutations=self.n_permutations,
            data_size=curve,
        )


class RankingOut(_Strict):
    tau_d: float | None
    p_value: float | None
    n: int
    exact: bool
    n_permutations: int

    @classmethod
    def from_domain(cls, r: RankingResult | None) -> RankingOut | None:
        if r is None:
            return None
        return cls(
            tau_d=None if math.isnan(r.tau_d) else r.tau_d,
            p_value=None if math.isnan(r.p_value) else r.p_value,
            n=r.n,
            exact=r.exact,
            n_permutations=r.n_permutations,
        )


class RunResidualOut(_Strict):
    run_id: str
    n: int
    mean: float
    rms: float
    max_abs: float


class RunPredictionOut(_Strict):
    run_id: str
    shear_status: ShearStatusWire
    actual_shear_depth_mm: float | None
    predicted_shear_depth_mm: float | None


class DataSizePointOut(_Strict):
    n_fit_runs: int
    repeats: int
    tau_d_median: float | None
    tau_d_q1: float | None
    tau_d_q3: float | None
    tau_d: list[float]


class FitResultOut(_Strict):
    """Outcome of a fit: parameters, optimiser report, residuals and ranking metrics."""

    method: MethodWire
    parameters: FrictionParameters
    parametrisation: str
    x: list[float]
    cost: float
    residual_units: Literal["mN", "mm"]
    n_residuals: int
    residual_mean: float
    residual_rms: float
    residual_max_abs: float
    optimality: float
    nfev: int
    njev: int
    status: int
    message: str
    success: bool
    stopped: Literal["converged", "max_nfev", "time_limit", "cancelled"]
    n_starts: int
    elapsed_s: float
    f_shear_estimated: bool
    active_constraints: list[str]
    per_run: list[RunResidualOut]
    fit_run_ids: list[str]
    holdout_run_ids: list[str]
    ranking_all: RankingOut | None
    ranking_holdout: RankingOut | None
    ranking_fit: RankingOut | None
    predictions: list[RunPredictionOut]
    data_size_curve: list[DataSizePointOut] | None
    data_size_complete: bool

    @classmethod
    def from_report(cls, rep: FitReport) -> FitResultOut:
        res = rep.result
        return cls(
            method=res.method.value,
            parameters=parameters_from_model(res.model),
            parametrisation=res.parametrisation,
            x=list(res.x),
            cost=res.cost,
            residual_units=res.residual_units,
            n_residuals=res.n_residuals,
            residual_mean=res.residual_mean,
            residual_rms=res.residual_rms,
            residual_max_abs=res.residual_max_abs,
            optimality=res.optimality,
            nfev=res.nfev,
            njev=res.njev,
            status=res.status,
            message=res.message,
            success=res.success,
            stopped=res.stopped.value,
            n_starts=res.n_starts,
            elapsed_s=res.elapsed_s,
            f_shear_estimated=res.f_shear_estimated,
            active_constraints=list(res.active_constraints),
            per_run=[RunResidualOut(**dataclasses.asdict(p)) for p in res.per_run],
            fit_run_ids=list(rep.fit_run_ids),
            holdout_run_ids=list(rep.holdout_run_ids),
            ranking_all=RankingOut.from_domain(rep.ranking_all),
            ranking_holdout=RankingOut.from_domain(rep.ranking_holdout),
            ranking_fit=RankingOut.from_domain(rep.ranking_fit),
            predictions=[RunPredictionOut(**dataclasses.asdict(p)) for p in rep.predictions],
            data_size_curve=None
            if rep.data_size_curve is None
            else [
                DataSizePointOut(
                    n_fit_runs=p.n_fit_runs,
                    repeats=p.repeats,
                    tau_d_median=p.tau_d_median,
                    tau_d_q1=p.tau_d_q1,
                    tau_d_q3=p.tau_d_q3,
                    tau_d=list(p.tau_d),
                )
                for p in rep.data_size_curve
            ],
            data_size_complete=rep.data_size_complete,
        )

    def metrics(self) -> dict[str, Any]:
        """The lineage metrics of the parameter set this fit creates."""

        def rank(r: RankingOut | None) -> dict[str, Any] | None:
            return None if r is None else r.model_dump(mode="json")

        return {
            "cost": self.cost,
            "residual_units": self.residual_units,
            "n_residuals": self.n_residuals,
            "residual_mean": self.residual_mean,
            "residual_rms": self.residual_rms,
            "residual_max_abs": self.residual_max_abs,
            "stopped": self.stopped,
            "nfev": self.nfev,
            "tau_d_all": rank(self.ranking_all),
            "tau_d_holdout": rank(self.ranking_holdout),
            "tau_d_fit": rank(self.ranking_fit),
            "fit_run_ids": self.fit_run_ids,
            "holdout_run_ids": self.holdout_run_ids,
        }


class FitProgressOut(_Strict):
    stage: str
    fraction: float
    elapsed_s: float
    nfev: int
    cost: float | None
    message: str


class FitErrorOut(_Strict):
    """Why a fit failed: ``kind`` and ``message`` as stored, and the same as an RFC 9457-shaped
    ``type``/``title``/``detail`` (derived on every validation, so the two never disagree)."""

    kind: str
    message: str
    type: str = ""
    title: str = ""
    detail: str = ""

    @model_validator(mode="before")
    @classmethod
    def _problem_fields(cls, data: Any) -> Any:
        if isinstance(data, dict) and "kind" in data and "message" in data:
            return {**data, **job_error_fields(str(data["kind"]), str(data["message"]))}
        return data


FIT_TERMINAL = ("succeeded", "failed", "cancelled")


class FitJobOut(_Strict):
    """A fit job. ``done``, the ``*_rfc3339`` timestamps and ``error``'s problem fields are
    derived from the other fields on every validation."""

    id: str
    status: Literal["queued", "running", "succeeded", "failed", "cancelled"]
    done: bool = Field(default=False, description="True once the status is final.")
    request: FitRequest
    created_at: float
    created_at_rfc3339: str = ""
    created_by: str
    started_at: float | None = None
    started_at_rfc3339: str | None = None
    finished_at: float | None = None
    finished_at_rfc3339: str | None = None
    attempts: int = 0
    cancel_requested: bool = Field(
        default=False,
        description="A cancel was requested; a running fit stays `running` until it stops.",
    )
    progress: FitProgressOut | None = None
    result: FitResultOut | None = None
    parameter_set_id: str | None = None
    error: FitErrorOut | None = None

    @model_validator(mode="before")
    @classmethod
    def _derived(cls, data: Any) -> Any:
        data = with_rfc3339(data, "created_at", "started_at", "finished_at")
        if isinstance(data, dict):
            data["done"] = data.get("status") in FIT_TERMINAL
        return data


class FitJobPage(_Strict):
    items: list[FitJobOut]
    next_cursor: str | None


# ------------------------------------------------------------------------- parameter sets


def parameters_from_model(model: FrictionModel) -> FrictionParameters:
    return FrictionParameters.from_model(model)


class ManualParameters(FrictionParameters):
    """Hand-entered parameters: FrictionParameters plus the fit's admissibility rules.

    Strictly positive values (no zero friction or pressure), the double-model ordering
    F_p,rot <= F_p,norot and mu_rot <= mu_norot, and plausibility caps that catch unit
    mistakes (N for mN, mm for m).
    """

    @model_validator(mode="after")
    def _admissible(self) -> Self:
        caps = {
            "pierce_force_rot_mN": 1e5,
            "pierce_force_norot_mN": 1e5,
            "mu_rot": 10.0,
            "mu_norot": 10.0,
            "f_c_rot_mN_per_mm": 1e7,
            "f_c_norot_mN_per_mm": 1e7,
            "kappa_max_per_mm": 1.0,
            "shear_force_mN_per_mm": 1e5,
        }
        for name, cap in caps.items():
            value = getattr(self, name)
            if value is None:
                continue
            if not value > 0.0:
                raise ValueError(f"{name} must be > 0 (all parameters are strictly positive)")
            if value > cap:
                raise ValueError(f"{name} = {value} exceeds the plausible maximum {cap}")
        if self.kind == "double":
            if self.pierce_force_rot_mN > self.pierce_force_norot_mN:
                raise ValueError(
                    "a double model needs pierce_force_rot_mN <= pierce_force_norot_mN"
                )
            if self.mu_rot > self.mu_norot:
                raise ValueError("a double model needs mu_rot <= mu_norot")
        return self


class ParameterSetCreate(_Strict):
    """A parameter set from hand-entered values (lineage source 'manual')."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "name": "liver-manual",
                    "parameters": {
                        "kind": "double",
                        "pierce_force_rot_mN": 80.0,
                        "pierce_force_norot_mN": 120.0,
                        "mu_rot": 0.2,
                        "mu_norot": 0.4,
                        "f_c_rot_mN_per_mm": 1.5,
                        "f_c_norot_mN_per_mm": 3.0,
                    },
                    "note": "from the 2026 bench series",
                }
            ]
        }
    )

    name: str = Field(pattern=NAME_PATTERN)
    parameters: ManualParameters
    tissues: dict[TissueName, ManualParameters] | None = Field(
        default=None,
        max_length=MAX_TISSUES,
        description="Optional named tissues over `parameters` (the default tissue): a "
        "tissue table. Same kind and kappa_max_per_mm as `parameters`.",
    )
    note: str | None = Field(default=None, max_length=2000)

    @model_validator(mode="after")
    def _tissue_table(self) -> Self:
        if self.tissues and DEFAULT_TISSUE in self.tissues:
            raise ValueError(
                f"'{DEFAULT_TISSUE}' is the table's default entry (`parameters`), not a named "
                "tissue"
            )
        return self


class TissueTableCreate(_Strict):
    """A tissue table built from existing versions (lineage source 'tissue-table')."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "name": "lung-biopsy",
                    "default": "lung-parenchyma/3",
                    "tissues": {"chest-wall": "chest-wall-fit/1", "tumour": "tumour-fit/2"},
                    "note": "per-tissue fits of the 2026 ex-vivo series",
                }
            ]
        }
    )

    name: str = Field(pattern=NAME_PATTERN)
    default: str = Field(
        min_length=1,
        max_length=200,
        description="Reference (ID, 'name/version', alias or name) of the version whose "
        "numbers are the default tissue.",
    )
    tissues: dict[TissueName, Annotated[str, Field(min_length=1, max_length=200)]] = Field(
        min_length=1,
        max_length=MAX_TISSUES,
        description="Tissue name -> reference of the version whose numbers it uses.",
    )
    note: str | None = Field(default=None, max_length=2000)


class LineageOut(_Strict):
    source: Literal["literature", "fit", "manual", "tissue-table"]
    dataset_id: str | None
    dataset_sha256: str | None
    method: str | None
    fit_job_id: str | None
    fit_options: dict[str, Any] | None
    metrics: dict[str, Any] | None
    reference: str | None
    note: str | None
    sources: dict[str, str] | None = Field(
        default=None,
        description="Tissue tables: tissue name ('default' included) -> ID of the version "
        "the entry's numbers come from.",
    )
    tissue: str | None = Field(
        default=None, description="Fits: the tissue tag of the dataset fitted."
    )


class DeprecationOut(_Strict):
    deprecated_at: float
    deprecated_by: str
    reason: str | None


class ParameterSetOut(_Strict):
    """One immutable version. ``scope`` 'literature': shared preset readable by all."""

    id: str
    name: str
    version: int
    ref: str = Field(description="'name/version'")
    scope: Literal["literature", "tenant"]
    parameters: FrictionParameters
    tissues: dict[str, FrictionParameters] | None = Field(
        default=None,
        description="Named tissues over `parameters` (the default tissue); null for a "
        "one-tissue set.",
    )
    lineage: LineageOut
    created_at: float
    created_by: str
    content_sha256: str
    deprecated: bool
    deprecation: DeprecationOut | None


class ParameterSetPage(_Strict):
    items: list[ParameterSetOut]
    next_cursor: str | None


class AliasOut(_Strict):
    alias: str
    target_id: str
    target_ref: str
    scope: Literal["literature", "tenant"] = Field(
        description="'literature': the shared alias, seen until the tenant sets its own."
    )


class AliasPut(_Strict):
    model_config = ConfigDict(json_schema_extra={"examples": [{"target": "liver-manual/2"}]})

    target: str = Field(
        min_length=1, max_length=200, description="Reference: ID, 'name/version' or name."
    )


class DeprecateIn(_Strict):
    model_config = ConfigDict(
        json_schema_extra={"examples": [{"reason": "superseded by liver-manual/3"}]}
    )

    reason: str | None = Field(default=None, max_length=2000)
