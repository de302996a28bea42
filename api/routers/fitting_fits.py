"""``/v1/fits``: start a fit (Celery task on queue ``fitting``), follow it, cancel it, delete
it once finished."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.responses import JSONResponse

from api.auth import Principal, require
from api.problems import ProblemError, is_outage, problem_responses
from api.response_headers import header_responses
from api.routers.fitting_common import (
    READ,
    WRITE,
    datasets,
    fit_jobs,
    page_limit,
    record_write,
    registry,
    settings_of,
)
from schemas.fitting import FitJobOut, FitJobPage, FitRequest
from services.fitting.fit import FitMethod
from services.stores.datasets import StoreNotFoundError
from services.stores.pagination import InvalidCursorError
from services.stores.parameter_sets import PRESET_NAMES

router = APIRouter(prefix="/v1/fits", tags=["fits"])


def _field_problem(kind: str, field: str, message: str) -> ProblemError:
    return ProblemError(
        kind, f"{field}: {message}", errors=[{"field": field, "message": message, "code": kind}]
    )


@router.post(
    "",
    operation_id="startFit",
    status_code=202,
    response_model=FitJobOut,
    summary="Start a fit",
    description="Queues a fit of one method on a stored dataset. On convergence the fitted "
    "parameters become the next version of `parameter_set_name`, with full lineage. Poll "
    "`GET /v1/fits/{id}` for progress and the result.",
    responses={
        **problem_responses(401, 403, 404, 409, 422, 503),
        **header_responses(202, "Location"),
    },
)
def start_fit(
    body: FitRequest, request: Request, principal: Principal = Depends(require(WRITE))
) -> Response:
    s = settings_of(request)
    if body.time_limit_s > s.fitting_max_time_s:
        raise _field_problem(
            "limit-exceeded",
            "body.time_limit_s",
            f"must be <= {s.fitting_max_time_s} s (CAPSTAN_FITTING_MAX_TIME_S)",
        )
    if body.parameter_set_name in PRESET_NAMES:
        raise _field_problem(
            "conflict",
            "body.parameter_set_name",
            f"'{body.parameter_set_name}' is a literature preset name; choose another",
        )
    try:
        meta = datasets(request).get(principal.tenant, body.dataset_id)
    except StoreNotFoundError as exc:
        raise _field_problem("not-found", "body.dataset_id", str(exc)) from None
    method = FitMethod(body.method)
    if method.objective == "force" and meta.n_force_samples == 0:
        raise _field_problem(
            "validation-error",
            "body.method",
            f"{method.value} needs force samples; the dataset has none",
        )
    if method.objective == "shear" and meta.n_sheared == 0:
        raise _field_problem(
            "validation-error",
            "body.method",
            f"{method.value} needs sheared runs; the dataset has none",
        )
    usable = meta.n_runs if method.objective == "force" else meta.n_sheared + meta.n_not_sheared
    if body.n_fit_runs is not None and body.n_fit_runs > usable:
        # Refused, not capped: a hold-out over no runs would still read as a result.
        raise _field_problem(
            "validation-error",
            "body.n_fit_runs",
            f"{body.n_fit_runs} fit runs asked for, but the dataset has only {usable} runs "
            f"{method.value} can use; give at most {usable} (or leave it out to fit all)",
        )
    registry(request).ensure_presets()
    job = fit_jobs(request).create(principal.tenant, body, created_by=principal.key_id)
    from worker.tasks_fitting import enqueue_fit

    try:
        enqueue_fit(principal.tenant, job.id, body.time_limit_s)
    except Exception as exc:
        fit_jobs(request).fail(
            principal.tenant, job.id, "queued", "queue-unavailable", "broker unreachable"
        )
        if is_outage(exc):
            raise ProblemError(
                "service-unavailable",
                "the job queue is unreachable; retry shortly",
                headers={"Retry-After": "2"},
            ) from None
        raise
    record_write(request, principal, "fit.create", job.id)
    return JSONResponse(
        job.model_dump(mode="json"), status_code=202, headers={"Location": f"/v1/fits/{job.id}"}
    )


@router.get(
    "",
    operation_id="listFits",
    response_model=FitJobPage,
    summary="List fits (newest first)",
    responses=problem_responses(401, 403, 422),
)
def list_fits(
    request: Request,
    after: Annotated[
        str | None, Query(max_length=200, description="next_cursor of the previous page")
    ] = None,
    limit: Annotated[int | None, Query()] = None,
    principal: Principal = Depends(require(READ)),
) -> FitJobPage:
    n = page_limit(request, limit)
    try:
        items, nxt = fit_jobs(request).list(principal.tenant, cursor=after, limit=n)
    except InvalidCursorError as exc:
        raise ProblemError("validation-error", f"query.after: {exc}") from None
    return FitJobPage(items=items, next_cursor=nxt)


@router.get(
    "/{fit_id}",
    operation_id="getFit",
    response_model=FitJobOut,
    summary="A fit: status, progress, result, created parameter set",
    responses=problem_responses(401, 403, 404),
)
def get_fit(
    fit_id: str, request: Request, principal: Principal = Depends(require(READ))
) -> FitJobOut:
    try:
        return fit_jobs(request).get(principal.tenant, fit_id)
    except StoreNotFoundError as exc:
        raise ProblemError("not-found", str(exc)) from None


@router.post(
    "/{fit_id}/cancel",
    operation_id="cancelFit",
    response_model=FitJobOut,
    summary="Cancel a queued or running fit (idempotent)",
    responses=problem_responses(401, 403, 404),
)
def cancel_fit(
    fit_id: str, request: Request, principal: Principal = Depends(require(WRITE))
) -> FitJobOut:
    try:
        job = fit_jobs(request).request_cancel(principal.tenant, fit_id)
    except StoreNotFoundError as exc:
        raise ProblemError("not-found", str(exc)) from None
    record_write(request, principal, "fit.cancel", fit_id)
    return job


@router.delete(
    "/{fit_id}",
    operation_id="deleteFit",
    status_code=204,
    summary="Delete a finished fit (409 while queued or running; its parameter set is kept)",
    description=(
        "Removes the fit's record (request, progress, result). The parameter set it published "
        "stays: versions are immutable and referenced by ID, and its lineage still names the "
        "dataset and the fit. A queued or running fit is refused with 409: cancel it first. "
        "Deleting again answers 404."
    ),
    responses=problem_responses(401, 403, 404, 409),
)
def delete_fit(
    fit_id: str, request: Request, principal: Principal = Depends(require(WRITE))
) -> Response:
    outcome, status = fit_jobs(request).delete(principal.tenant, fit_id)
    if outcome == "MISSING":
        raise ProblemError("not-found", f"fit {fit_id!r} not found")
    if outcome == "ACTIVE":
        raise ProblemError(
            "conflict",
            f"fit {fit_id} is {status}; cancel it (POST /v1/fits/{fit_id}/cancel) and delete it "
            "once it has finished",
            fit_status=status,
        )
    record_write(request, principal, "fit.delete", fit_id)
    return Response(status_code=204)
