"""``/v1/datasets``: upload (JSON or CSV), list, read and delete fitting datasets (immutable)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, File, Form, Query, Request, Response, UploadFile
from fastapi.responses import JSONResponse

from api.auth import Principal, require
from api.problems import ProblemError, problem_responses, validation_problem
from api.response_headers import header_responses
from api.routers.fitting_common import (
    READ,
    WRITE,
    datasets,
    page_limit,
    record_write,
)
from schemas.fitting import (
    MAX_RUNS,
    TISSUE_PATTERN,
    DatasetIn,
    DatasetOut,
    DatasetPage,
    DatasetValidationError,
    canonical_runs_json,
    dataset_to_runs,
)
from services.fitting.csvio import CsvDatasetError, parse_csv_runs
from services.fitting.runs import RunData
from services.stores.datasets import StoreIntegrityError, StoreNotFoundError
from services.stores.pagination import InvalidCursorError

router = APIRouter(prefix="/v1/datasets", tags=["datasets"])

CSV_FORMAT = (
    "CSV: one long table with a `run` column, or one file per run (run ID = file stem). "
    "Columns: run, kind (segment|sample|outcome), length_mm, curvature_per_mm, spinning, "
    "depth_mm, force_mN, shear_status, shear_depth_mm, final_depth_mm. Segment rows in base "
    "-> tip order, sample rows in depth order, at most one outcome row per run. Errors name "
    "`file:row:column`."
)

CSV_EXAMPLE = (
    "run,kind,length_mm,curvature_per_mm,spinning,depth_mm,force_mN,shear_status,"
    "shear_depth_mm,final_depth_mm\n"
    "r1,segment,30,0,true,,,,,\n"
    "r1,segment,40,0.01,false,,,,,\n"
    "r1,sample,,,,20,110,,,\n"
    "r1,sample,,,,60,420,,,\n"
    "r1,outcome,,,,,,not_sheared,,70\n"
)
"""A one-run long-table CSV, the body example of ``POST /v1/datasets/csv``."""


def _store(
    request: Request,
    principal: Principal,
    *,
    name: str,
    description: str | None,
    runs: list[RunData],
    upload_format: str,
    provenance: dict[str, object] | None,
    tissue: str | None,
) -> Response:
    meta = datasets(request).create(
        principal.tenant,
        name=name,
        description=description,
        runs=runs,
        canonical_runs=canonical_runs_json(runs),
        upload_format=upload_format,
        provenance=provenance,
        created_by=principal.key_id,
        tissue=tissue,
    )
    record_write(request, principal, "dataset.create", meta.id)
    return JSONResponse(
        meta.model_dump(mode="json"),
        status_code=201,
        headers={"Location": f"/v1/datasets/{meta.id}"},
    )


@router.post(
    "",
    operation_id="createDataset",
    status_code=201,
    response_model=DatasetOut,
    summary="Upload a dataset as JSON",
    responses={**problem_responses(401, 403, 413, 422), **header_responses(201, "Location")},
)
def create_dataset(
    body: DatasetIn, request: Request, principal: Principal = Depends(require(WRITE))
) -> Response:
    """Runs are validated completely (monotone depths, finite values, labels within the
    path, unique run IDs); every error names its field, e.g.
    `body.runs[3].force_samples.depth_mm[17]`."""
    try:
        runs = dataset_to_runs(body)
    except DatasetValidationError as exc:
        return validation_problem(exc.errors, instance=request.url.path)
    return _store(
        request,
        principal,
        name=body.name,
        description=body.description,
        runs=runs,
        upload_format="json",
        provenance=body.provenance,
        tissue=body.tissue,
    )


@router.post(
    "/csv",
    operation_id="createDatasetFromCsv",
    status_code=201,
    response_model=DatasetOut,
    summary="Upload a dataset as CSV file(s)",
    description=CSV_FORMAT,
    openapi_extra={
        "requestBody": {
            "content": {
                "multipart/form-data": {
                    "examples": {
                        "long-table": {
                            "summary": "One CSV file holding every run",
                            "value": {"name": "bench-gelatin-2026", "files": [CSV_EXAMPLE]},
                        }
                    }
                }
            }
        }
    },
    responses={**problem_responses(401, 403, 413, 422), **header_responses(201, "Location")},
)
async def create_dataset_csv(
    request: Request,
    name: Annotated[str, Form(min_length=1, max_length=200)],
    files: Annotated[list[UploadFile], File(description="One or more CSV files.")],
    description: Annotated[str | None, Form(max_length=4000)] = None,
    tissue: Annotated[
        str | None,
        Form(pattern=TISSUE_PATTERN, description="The tissue the runs were made in."),
    ] = None,
    principal: Principal = Depends(require(WRITE)),
) -> Response:
    if len(files) > MAX_RUNS:
        raise ProblemError("limit-exceeded", f"at most {MAX_RUNS} files per upload")
    payload: list[tuple[str, bytes]] = []
    for i, f in enumerate(files):
        payload.append((f.filename or f"file{i}.csv", await f.read()))
    from starlette.concurrency import run_in_threadpool

    try:
        runs = await run_in_threadpool(parse_csv_runs, payload)
    except CsvDatasetError as exc:
        return validation_problem(exc.errors, instance=request.url.path)
    if len(runs) > MAX_RUNS:
        raise ProblemError("limit-exceeded", f"at most {MAX_RUNS} runs per dataset")
    return await run_in_threadpool(
        _store,
        request,
        principal,
        name=name,
        description=description,
        runs=runs,
        upload_format="csv",
        provenance=None,
        tissue=tissue,
    )


@router.get(
    "",
    operation_id="listDatasets",
    response_model=DatasetPage,
    summary="List datasets (newest first)",
    responses=problem_responses(401, 403, 422),
)
def list_datasets(
    request: Request,
    after: Annotated[
        str | None, Query(max_length=200, description="next_cursor of the previous page")
    ] = None,
    limit: Annotated[int | None, Query()] = None,
    principal: Principal = Depends(require(READ)),
) -> DatasetPage:
    n = page_limit(request, limit)
    try:
        items, nxt = datasets(request).list(principal.tenant, cursor=after, limit=n)
    except InvalidCursorError as exc:
        raise ProblemError("validation-error", f"query.after: {exc}") from None
    return DatasetPage(items=items, next_cursor=nxt)


@router.get(
    "/{dataset_id}",
    operation_id="getDataset",
    response_model=DatasetOut,
    summary="Dataset metadata",
    responses=problem_responses(401, 403, 404),
)
def get_dataset(
    dataset_id: str, request: Request, principal: Principal = Depends(require(READ))
) -> DatasetOut:
    try:
        return datasets(request).get(principal.tenant, dataset_id)
    except StoreNotFoundError as exc:
        raise ProblemError("not-found", str(exc)) from None


@router.get(
    "/{dataset_id}/content",
    operation_id="getDatasetContent",
    response_model=DatasetIn,
    summary="The dataset's runs in the JSON upload format (canonical form)",
    responses={**problem_responses(401, 403, 404), **header_responses(200, "ETag")},
)
def get_dataset_content(
    dataset_id: str, request: Request, principal: Principal = Depends(require(READ))
) -> Response:
    try:
        meta, runs_json = datasets(request).get_runs_json(principal.tenant, dataset_id)
    except StoreNotFoundError as exc:
        raise ProblemError("not-found", str(exc)) from None
    except StoreIntegrityError as exc:
        raise ProblemError("internal-error", str(exc)) from None
    import json

    head_fields: dict[str, object] = {
        "name": meta.name,
        "description": meta.description,
        "provenance": meta.provenance,
    }
    if meta.tissue is not None:
        head_fields["tissue"] = meta.tissue
    head = json.dumps(head_fields)
    body = head[:-1] + ', "runs": ' + runs_json + "}"
    return Response(
        body,
        media_type="application/json",
        headers={"ETag": f'"{meta.content_sha256}"'},
    )


@router.delete(
    "/{dataset_id}",
    operation_id="deleteDataset",
    status_code=204,
    summary="Delete a dataset (parameter sets fitted from it are kept)",
    description=(
        "Parameter sets fitted from the dataset keep their lineage (its ID and content "
        "sha256); a fit still queued on it fails with `dataset-not-found`. Deleting again "
        "answers 404."
    ),
    responses=problem_responses(401, 403, 404),
)
def delete_dataset(
    dataset_id: str, request: Request, principal: Principal = Depends(require(WRITE))
) -> Response:
    if not datasets(request).delete(principal.tenant, dataset_id):
        raise ProblemError("not-found", f"dataset {dataset_id!r} not found")
    record_write(request, principal, "dataset.delete", dataset_id)
    return Response(status_code=204)
