"""``/v1/anatomies``: upload meshes (validated on the request, grid built by a worker), read,
list, delete (refused while an active plan uses the anatomy)."""

from __future__ import annotations

import hashlib
import json
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, File, Form, Header, Query, Request, Response, UploadFile
from pydantic import BaseModel, Field, ValidationError

from api.auth import Principal, audit_write, require
from api.deps import anatomy_store, in_thread, settings_of
from api.idempotency import key_sha256, replayed_id
from api.problems import ProblemError, problem_responses
from api.response_headers import header_responses
from schemas.planning import MeshRef
from services.stores.anatomies import AnatomyInUseError, AnatomyRecord, MeshUpload
from services.stores.pagination import InvalidCursorError

router = APIRouter(prefix="/v1/anatomies", tags=["anatomies"])


class LabelOut(BaseModel):
    """One labelled piece of a file, planned as a structure of its own."""

    label: int
    """The binary STL attribute word of its triangles."""
    name: str
    triangle_count: int
    closed_alone: bool
    """False for a piece that is open on its own: its inside is that of the closed union
    of the file's open pieces."""


class StructureOut(BaseModel):
    name: str
    role: Literal["obstacle", "boundary", "tissue"]
    """``tissue``: a closed surface that only says which tissue is inside it; the planner
    neither avoids it nor keeps inside it."""
    triangle_count: int
    bounds_mm: tuple[tuple[float, float, float], tuple[float, float, float]]
    watertight: bool
    content_sha256: str
    format: str
    notes: list[str] = Field(default_factory=list)
    labels: list[LabelOut] = Field(default_factory=list)
    """The file's named labels (empty when it was uploaded without ``label_names``)."""
    tissue: str | None = None
    """The tissue inside a ``tissue`` structure; None for obstacles and boundaries."""


class TissueRegionOut(BaseModel):
    """Where a tissue of the plan's tissue table applies: inside these structures."""

    tissue: str
    structures: list[str]


class AnatomyOut(BaseModel):
    id: str
    name: str
    status: Literal["processing", "ready", "failed"]
    """``ready`` once a worker has prepared it for planning; plans may reference it then."""
    created_at: float
    updated_at: float
    content_hash: str
    structures: list[StructureOut]
    tissue_regions: list[TissueRegionOut] = Field(default_factory=list)
    """The anatomy's tissue regions; everywhere else (the boundary's interior) is the
    ``default`` tissue. Planned with a tissue table, each solution reports its tissues."""
    triangle_count: int
    error: str | None = None
    active_plans: list[str] = Field(default_factory=list)
    grid: dict[str, Any] | None = None
    links: dict[str, str]


class AnatomyPage(BaseModel):
    items: list[AnatomyOut]
    next_cursor: str | None


def anatomy_out(rec: AnatomyRecord) -> AnatomyOut:
    structures = [StructureOut(**s) for s in rec.structures]
    regions: dict[str, list[str]] = {}
    for st in structures:
        if st.role == "tissue" and st.tissue is not None:
            regions.setdefault(st.tissue, []).append(st.name)
    return AnatomyOut(
        id=rec.id,
        name=rec.name,
        status=rec.status,  # type: ignore[arg-type]
        created_at=rec.created_at,
        updated_at=rec.updated_at,
        content_hash=rec.content_hash,
        structures=structures,
        tissue_regions=[TissueRegionOut(tissue=t, structures=n) for t, n in regions.items()],
        triangle_count=sum(s.triangle_count for s in structures),
        error=rec.error,
        active_plans=rec.active_plans,
        grid=rec.grid,
        links={"self": f"/v1/anatomies/{rec.id}"},
    )


def _mesh_problem(index: int, field: str, message: str) -> ProblemError:
    part = {
        "file": "files",
        "filename": "files",
        "role": "roles",
        "structure": "structures",
        "tissue": "tissues",
    }.get(field, field)
    indexed = ("files", "roles", "structures", "label_names", "tissues")
    loc = f"body.{part}[{index}]" if part in indexed else f"body.{part}"
    return ProblemError(
        "invalid-mesh",
        f"{loc}: {message}",
        errors=[{"field": loc, "message": message, "code": "invalid_mesh"}],
    )


def _ingest(uploads: list[MeshUpload], max_triangles: int) -> tuple[list[dict[str, Any]], str]:
    """Parse + validate every file (CPU: runs in the thread pool); raises ProblemError."""
    from services.anatomy.ingest import Anatomy, MeshValidationError, load_mesh

    structures = []
    budget = max_triangles
    for i, u in enumerate(uploads):
        try:
            s = load_mesh(
                u.data,
                u.filename,
                role=u.role,  # type: ignore[arg-type]
                structure=u.structure,
                max_triangles=max(1, budget),
                label_names=u.label_names,
                tissue=u.tissue,
            )
        except MeshValidationError as exc:
            if exc.field == "max_triangles" or "triangles, more than" in exc.message:
                raise ProblemError(
                    "limit-exceeded",
                    f"the anatomy would exceed {max_triangles} triangles in total "
                    f"(CAPSTAN_MAX_TRIANGLES_PER_ANATOMY); simplify the meshes (file {i})",
                    errors=[
                        {
                            "field": f"body.files[{i}]",
                            "message": exc.message,
                            "code": "too_many_triangles",
                        }
                    ],
                ) from None
            raise _mesh_problem(i, exc.field, exc.message) from None
        budget -= s.triangle_count
        structures.append(s)
    try:
        anatomy = Anatomy.from_structures(structures)
    except MeshValidationError as exc:
        raise _mesh_problem(0, exc.field, exc.message) from None
    meta = [
        {
            "name": s.name,
            "role": s.role,
            "triangle_count": s.triangle_count,
            "bounds_mm": [list(s.bounds_mm[0]), list(s.bounds_mm[1])],
            "watertight": s.watertight,
            "content_sha256": s.content_sha256,
            "format": s.source_format,
            "notes": list(s.notes),
            "labels": _labels_out(s),
            **({"tissue": s.tissue} if s.tissue is not None else {}),
        }
        for s in structures
    ]
    return meta, anatomy.content_hash


def _labels_out(s: Any) -> list[dict[str, Any]]:
    if not s.label_names or s.face_labels is None:
        return []
    from services.anatomy.ingest import structure_parts

    parts = {p.name: p for p in structure_parts(s)}
    return [
        {
            "label": value,
            "name": name,
            "triangle_count": int((s.face_labels == value).sum()),
            "closed_alone": bool(name in parts and parts[name].enclosure_faces is None),
        }
        for value, name in s.label_names
    ]


MAX_LABEL_NAMES_CHARS = 65_536
"""Longest ``label_names`` entry read (64 labels of 200-character names fit easily)."""


def _parse_label_names(texts: list[str] | None, n_files: int) -> list[dict[int, str] | None]:
    """One JSON object per file (``""`` for a file without labels), keys attribute words."""
    if not texts:
        return [None] * n_files
    if len(texts) != n_files:
        raise ProblemError(
            "validation-error",
            f"send one label_names entry per file ('' for a file without labels; got "
            f"{len(texts)} for {n_files} files)",
            errors=[
                {
                    "field": "body.label_names",
                    "message": "count must equal the number of files",
                    "code": "count",
                }
            ],
        )
    out: list[dict[int, str] | None] = []
    for i, text in enumerate(texts):
        if not text.strip():
            out.append(None)
            continue
        try:
            if len(text) > MAX_LABEL_NAMES_CHARS:
                raise ValueError("too long")
            names = MeshRef.model_validate(
                {"path": "-", "structure": "-", "label_names": json.loads(text)}
            ).label_names
        except (ValueError, RecursionError, ValidationError):
            msg = (
                'must be a JSON object from attribute words to names, e.g. {"1": "vessels", '
                f'"2": "airways"}} (at most 64 labels, {MAX_LABEL_NAMES_CHARS} characters)'
            )
            raise ProblemError(
                "validation-error",
                f"body.label_names[{i}]: {msg}",
                errors=[{"field": f"body.label_names[{i}]", "message": msg, "code": "json"}],
            ) from None
        out.append({int(k): v for k, v in (names or {}).items()} or None)
    return out


def _parse_tissues(texts: list[str] | None, n_files: int) -> list[str | None]:
    """One entry per file ('' for none); the names themselves are checked at ingest."""
    if not texts:
        return [None] * n_files
    if len(texts) != n_files:
        raise ProblemError(
            "validation-error",
            f"send one tissues entry per file ('' for a file that is not a tissue region; got "
            f"{len(texts)} for {n_files} files)",
            errors=[
                {
                    "field": "body.tissues",
                    "message": "count must equal the number of files",
                    "code": "count",
                }
            ],
        )
    return [t.strip() or None for t in texts]


def _upload_sha256(uploads: list[MeshUpload], name: str) -> str:
    """What an Idempotency-Key is bound to: every file's bytes, format, role, structure,
    labels and tissue, and the name (the client's file name only through its extension)."""
    parts = [
        {
            "sha256": hashlib.sha256(u.data).hexdigest(),
            "format": u.filename.rsplit(".", 1)[-1].lower(),
            "role": u.role,
            "structure": u.structure,
            "labels": sorted((u.label_names or {}).items()),
            **({"tissue": u.tissue} if u.tissue else {}),
        }
        for u in uploads
    ]
    text = json.dumps({"files": parts, "name": name}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


async def _replay(
    request: Request, response: Response, tenant: str, stored: str, body_sha: str
) -> AnatomyOut:
    anatomy_id = replayed_id(
        response, stored, body_sha, location_prefix="/v1/anatomies",
        existing_field="existing_anatomy",
        mismatch="this Idempotency-Key was used for a different upload; use a new key",
    )  # fmt: skip
    rec = await in_thread(anatomy_store(request).get, tenant, anatomy_id)
    if rec is None:
        raise _not_found(anatomy_id)
    return anatomy_out(rec)


@router.post(
    "",
    operation_id="createAnatomy",
    status_code=201,
    response_model=AnatomyOut,
    summary="Upload an anatomy (one or more STL/OBJ/PLY files, each with a role and a name; "
    "honours Idempotency-Key)",
    openapi_extra={
        "requestBody": {
            "content": {
                "multipart/form-data": {
                    "examples": {
                        "liver": {
                            "summary": "A boundary and one obstacle (file contents elided)",
                            "value": {
                                "files": ["<bytes of liver.stl>", "<bytes of vessels.stl>"],
                                "roles": ["boundary", "obstacle"],
                                "structures": ["liver", "portal-vein"],
                                "name": "case 12",
                            },
                        }
                    }
                }
            }
        }
    },
    responses={
        **problem_responses(401, 403, 404, 413, 422, 503),
        **header_responses(201, "Location"),
    },
)
async def create_anatomy(
    request: Request,
    response: Response,
    files: Annotated[list[UploadFile], File(description="Mesh files (.stl, .obj, .ply), in mm")],
    roles: Annotated[
        list[Literal["obstacle", "boundary", "tissue"]],
        Form(
            description="One per file, in the same order: obstacle, boundary or tissue (a "
            "closed surface naming the tissue inside it; not an obstacle)"
        ),
    ],
    structures: Annotated[
        list[str], Form(description="One structure name per file, in the same order (unique)")
    ],
    name: Annotated[str, Form(max_length=200, description="Optional label")] = "",
    label_names: Annotated[
        list[str] | None,
        Form(
            description="Optional, one per file: a JSON object naming the binary STL "
            'attribute words, e.g. {"1": "vessels", "2": "airways"} ("" for a file without '
            "labels); each label becomes a structure of its own"
        ),
    ] = None,
    tissues: Annotated[
        list[str] | None,
        Form(
            description="Optional, one per file: the tissue inside a tissue structure (a "
            'tissue-table name, e.g. tumour; "" for other files or to use the structure '
            "name)"
        ),
    ] = None,
    idempotency_key: Annotated[
        str | None,
        Header(
            alias="Idempotency-Key",
            max_length=200,
            description="Same key + same upload = the same anatomy, stored once; same key + "
            "another upload = 422",
        ),
    ] = None,
    principal: Principal = Depends(require("anatomies:write")),
) -> AnatomyOut:
    s = settings_of(request)
    if not (len(files) == len(roles) == len(structures)):
        raise ProblemError(
            "validation-error",
            f"send one role and one structure name per file (got {len(files)} files, "
            f"{len(roles)} roles, {len(structures)} structures)",
            errors=[
                {
                    "field": "body.roles",
                    "message": "count must equal the number of files",
                    "code": "count",
                }
            ],
        )
    if len(files) > s.max_files_per_anatomy:
        raise ProblemError(
            "limit-exceeded",
            f"at most {s.max_files_per_anatomy} files per anatomy (CAPSTAN_MAX_FILES_PER_ANATOMY)",
        )
    names = _parse_label_names(label_names, len(files))
    tissue_names = _parse_tissues(tissues, len(files))
    uploads = []
    for f, role, structure, labels, tissue in zip(
        files, roles, structures, names, tissue_names, strict=True
    ):
        data = await f.read()
        uploads.append(MeshUpload(data, f.filename or "", role, structure.strip(), labels, tissue))
    tenant = principal.tenant
    store = anatomy_store(request)
    body_sha = await in_thread(_upload_sha256, uploads, name)
    idem_sha = key_sha256(idempotency_key)
    if idem_sha and (existing := await in_thread(store.idempotent, tenant, idem_sha)):
        return await _replay(request, response, tenant, existing, body_sha)  # nothing parsed
    meta, content_hash = await in_thread(_ingest, uploads, s.max_triangles_per_anatomy)
    created = await in_thread(
        store.create,
        tenant,
        uploads,
        meta,
        content_hash,
        name,
        body_sha256=body_sha,
        idempotency_key_sha256=idem_sha,
        idempotency_ttl_s=s.idempotency_ttl_s,
    )
    if created.record is None:  # a concurrent request with the same key won
        assert created.idempotent_with
        return await _replay(request, response, tenant, created.idempotent_with, body_sha)
    rec = created.record
    from worker.tasks_planning import enqueue_prepare_anatomy

    try:
        await in_thread(enqueue_prepare_anatomy, tenant, rec.id)
        await in_thread(store.mark_enqueued, tenant, rec.id)
    except Exception:
        await in_thread(store.delete, principal.tenant, rec.id)
        raise
    await audit_write(request, principal, "anatomy.create", rec.id)
    response.headers["Location"] = f"/v1/anatomies/{rec.id}"
    return anatomy_out(rec)


def _not_found(anatomy_id: str) -> ProblemError:
    return ProblemError("not-found", f"no anatomy {anatomy_id!r} for this tenant")


@router.get(
    "/{anatomy_id}",
    operation_id="getAnatomy",
    response_model=AnatomyOut,
    summary="One anatomy (status processing/ready/failed)",
    responses=problem_responses(401, 403, 404, 503),
)
async def get_anatomy(
    request: Request, anatomy_id: str, principal: Principal = Depends(require("plans:read"))
) -> AnatomyOut:
    rec = await in_thread(anatomy_store(request).get, principal.tenant, anatomy_id)
    if rec is None:
        raise _not_found(anatomy_id)
    return anatomy_out(rec)


@router.get(
    "",
    operation_id="listAnatomies",
    response_model=AnatomyPage,
    summary="The tenant's anatomies, newest first (cursor pagination)",
    responses=problem_responses(401, 403, 422, 503),
)
async def list_anatomies(
    request: Request,
    after: Annotated[
        str | None, Query(max_length=200, description="next_cursor of the previous page")
    ] = None,
    limit: Annotated[int | None, Query(ge=1, le=500)] = None,
    principal: Principal = Depends(require("plans:read")),
) -> AnatomyPage:
    s = settings_of(request)
    n = min(limit or s.page_limit_default, s.page_limit_max)
    try:
        items, nxt = await in_thread(
            anatomy_store(request).page, principal.tenant, after=after, limit=n
        )
    except InvalidCursorError as exc:
        raise ProblemError(
            "validation-error",
            f"query.after: {exc}",
            errors=[{"field": "query.after", "message": str(exc), "code": "cursor"}],
        ) from None
    return AnatomyPage(items=[anatomy_out(r) for r in items], next_cursor=nxt)


@router.delete(
    "/{anatomy_id}",
    operation_id="deleteAnatomy",
    status_code=204,
    summary="Delete an anatomy (refused with 409 while a queued or running plan uses it)",
    responses=problem_responses(401, 403, 404, 409, 503),
)
async def delete_anatomy(
    request: Request, anatomy_id: str, principal: Principal = Depends(require("anatomies:write"))
) -> Response:
    try:
        deleted = await in_thread(anatomy_store(request).delete, principal.tenant, anatomy_id)
    except AnatomyInUseError as exc:
        raise ProblemError(
            "conflict",
            f"anatomy {anatomy_id} is used by {len(exc.plan_ids)} active plan(s); cancel them or "
            "wait until they finish",
            active_plans=exc.plan_ids,
        ) from None
    if not deleted:
        raise _not_found(anatomy_id)
    await audit_write(request, principal, "anatomy.delete", anatomy_id)
    return Response(status_code=204)
