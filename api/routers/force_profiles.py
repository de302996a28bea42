"""``POST /v1/force-profiles``: the force model's evaluation of a client's own path."""

from __future__ import annotations

import math

import numpy as np
from fastapi import APIRouter, Depends, Request
from pydantic import BaseModel, ConfigDict, Field, model_validator

from api.auth import Principal, require
from api.deps import in_thread, resolve_parameter_set
from api.problems import ProblemError, problem_responses
from schemas.forcemodel import (
    CurvatureWarningOut,
    ForceEvaluationOut,
    FrictionParameters,
    NamedTissues,
    PathIn,
    TissueIntervals,
    curvature_warnings,
    tissue_table,
)

router = APIRouter(prefix="/v1/force-profiles", tags=["force model"])


class ForceProfileRequest(BaseModel):
    """A path (segments base -> tip) and the parameters to evaluate it with: a registry
    ``parameter_set`` reference (ID, name/version, alias, name) or inline ``friction``.

    ``tissue_intervals`` name the tissue along the path; the tissues come from the
    parameter set's tissue table, or with inline ``friction`` (the default tissue) from
    ``tissues``."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "path": {
                        "segments": [
                            {"length_mm": 40, "curvature_per_mm": 0},
                            {"length_mm": 30, "curvature_per_mm": 0.01},
                        ]
                    },
                    "parameter_set": "default",
                }
            ]
        },
    )

    path: PathIn
    parameter_set: str | None = Field(default=None, min_length=1, max_length=200)
    friction: FrictionParameters | None = None
    tissues: NamedTissues | None = None
    tissue_intervals: TissueIntervals | None = None

    @model_validator(mode="after")
    def _one_source(self) -> ForceProfileRequest:
        if (self.parameter_set is None) == (self.friction is None):
            raise ValueError('give exactly one of parameter_set (e.g. "default") or friction')
        if self.tissues is not None and self.friction is None:
            raise ValueError(
                "tissues go with inline friction; a parameter set brings its own tissue table"
            )
        return self


class ForceProfileOut(ForceEvaluationOut):
    """The evaluation of the posted path and the parameters it used (the response body)."""

    parameter_set: dict[str, object] | None = None
    """The exact registry version used (None for inline friction)."""
    warnings: list[CurvatureWarningOut] = Field(
        default_factory=list,
        description="What the numbers do not say on their own: segments bent tighter than "
        "kappa_max (docs/integrating.md, force profiles). Empty when there is nothing to add.",
    )


def _field_problem(field: str, exc: ValueError) -> ProblemError:
    return ProblemError(
        "validation-error",
        f"{field}: {exc}",
        errors=[{"field": field, "message": str(exc), "code": "invalid"}],
    )


def _evaluate(
    req: ForceProfileRequest,
    friction: FrictionParameters,
    tissues: dict[str, FrictionParameters],
) -> ForceEvaluationOut:
    from services.forcemodel.evaluate import evaluate
    from services.forcemodel.tissues import evaluate_tissues

    model = friction.to_model()
    try:
        table = tissue_table(model, tissues)
    except ValueError as exc:
        raise _field_problem("body.tissues", exc) from None
    path = req.path.to_domain()
    intervals = req.tissue_intervals
    if path.heterogeneous:
        if intervals is not None:
            raise _field_problem(
                "body.tissue_intervals",
                ValueError(
                    "a path with per-segment mu/f_c cannot also take tissue intervals; "
                    "give one or the other"
                ),
            )
        try:
            ev = evaluate(path, model)
        except ValueError as exc:
            raise ProblemError("validation-error", f"body.path: {exc}") from None
        out = ForceEvaluationOut.from_evaluation(ev, model)
    else:
        try:
            tev = evaluate_tissues(
                path, table, None if intervals is None else [iv.to_domain() for iv in intervals]
            )
        except ValueError as exc:
            raise _field_problem("body.tissue_intervals", exc) from None
        ev = tev.evaluation
        out = ForceEvaluationOut.from_tissue_evaluation(
            tev, table, report_tissues=intervals is not None
        )
    # Friction grows exponentially with the angle the shaft turns through (capstan), so a
    # long, tightly bent path within the schema's bounds can still exceed the float range.
    if not (
        math.isfinite(ev.max_normal_force_mN_per_mm)
        and np.isfinite(ev.profile.n_mN).all()
        and np.isfinite(ev.profile.normal_force_mN_per_mm).all()
    ):
        msg = (
            "the modelled force overflows the floating-point range on this path (friction "
            "grows exponentially with the total bend); shorten the path or bend it less"
        )
        raise ProblemError(
            "validation-error",
            f"body.path: {msg}",
            errors=[{"field": "body.path", "message": msg, "code": "overflow"}],
        )
    return out


@router.post(
    "",
    operation_id="evaluateForceProfile",
    response_model=ForceProfileOut,
    summary="Evaluate the force model on a path (peak normal force, insertion force, profile)",
    responses=problem_responses(401, 403, 413, 422, 503),
)
async def force_profile(
    request: Request,
    body: ForceProfileRequest,
    principal: Principal = Depends(require("models:read")),
) -> ForceProfileOut:
    record = None
    friction = body.friction
    tissues = body.tissues or {}
    if body.parameter_set is not None:
        resolved = await in_thread(
            resolve_parameter_set,
            request,
            body.parameter_set,
            principal.tenant,
            "body.parameter_set",
        )
        friction, record = resolved.parameters, resolved.record
        tissues = resolved.tissues
    assert friction is not None
    out = await in_thread(_evaluate, body, friction, tissues)
    # Assembled from the validated parts without re-validating them: a stored parameter set
    # from before the plausible ranges must still evaluate.
    return ForceProfileOut.model_construct(
        **dict(out),
        parameter_set=record,
        warnings=curvature_warnings(body.path, friction.kappa_max_per_mm),
    )
