"""``/v1/anatomies``: upload meshes (validated on the request, grid built by a worker) or a
label volume (header and table checked on the request, surfaces extracted by the worker),
read, list, delete (refused while an active plan uses the anatomy)."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, File, Form, Header, Query, Request, Response, UploadFile
from pydantic import BaseModel, Field, ValidationError

from api.auth import Principal, audit_write, require
from api.deps import anatomy_store, in_thread, settings_of
from api.idempotency import key_sha256, replayed_id
from api.parse_gate import parse_gate_of
from api.problems import ProblemError, problem_responses
from api.response_headers import header_responses
from schemas.planning import MeshRef
from services.stores.anatomies import (
    VOLUME_ROLE,
    AnatomyInUseError,
    AnatomyRecord,
    MeshUpload,
    file_format,
)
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
    source_labels: list[int] = Field(default_factory=list)
    """For a surface extracted from a label volume: the voxel labels it encloses."""
    surface_deviation_mm: float | None = None
    """For a surface extracted from a label volume: the largest distance between it and the
    raw marching-cubes surface of its voxels (at most half the smallest voxel spacing)."""
    tissue: str | None = None
    """The tissue inside a ``tissue`` structure; None for obstacles and boundaries."""


class TissueRegionOut(BaseModel):
    """Where a tissue of the plan's tissue table applies: inside these structures."""

    tissue: str
    structures: list[str]


class VolumeSourceOut(BaseModel):
    """The label volume an anatomy was made from."""

    format: str
    shape: list[int]
    spacing_mm: list[float]
    source_frame: str
    """World frame the file states (NIfTI: RAS); its surfaces are stored in LPS."""
    affine_lps: list[list[float]]
    """Voxel index (i, j, k, 1) -> LPS mm."""
    segments: list[dict[str, Any]] = Field(default_factory=list)
    label_table: dict[str, dict[str, str]]
    """The table used (``default_table`` True: the TotalSegmentator lung default)."""
    default_table: bool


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
    frame: Literal["LPS"] = "LPS"
    """Every coordinate of the stored anatomy is LPS millimetres (docs/formats.md)."""
    source: VolumeSourceOut | None = None
    """Set when the anatomy was uploaded as a label volume."""
    surface_deviation_mm: float | None = None
    """Largest ``surface_deviation_mm`` of its structures (label volumes only)."""
    notes: list[str] = Field(default_factory=list)
    links: dict[str, str]


class AnatomyPage(BaseModel):
    items: list[AnatomyOut]
    next_cursor: str | None


def anatomy_out(rec: AnatomyRecord) -> AnatomyOut:
    structures = [StructureOut(**s) for s in rec.structures]
    volume = next((f for f in rec.files if f["role"] == VOLUME_ROLE), None)
    source = None
    if volume is not None:
        source = VolumeSourceOut(
            **volume["source"],
            label_table=volume["label_table"],
            default_table=not volume["strict"],
        )
    deviations = [s.surface_deviation_mm for s in structures if s.surface_deviation_mm is not None]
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
        source=source,
        surface_deviation_mm=max(deviations) if deviations else None,
        notes=rec.notes,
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
    from services.anatomy.ingest import Anatomy, MeshValidationError, describe_structure, load_mesh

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
                frame=u.frame,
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
    return [describe_structure(s) for s in structures], anatomy.content_hash


MESH_TYPES = (".stl", ".obj", ".ply", ".vtk", ".vtp")
VOLUME_TYPES = (".nii", ".nii.gz", ".nrrd", ".seg.nrrd", ".dcm")
ACCEPTED_TYPES = MESH_TYPES + VOLUME_TYPES


def _check_types(files: list[UploadFile]) -> list[str | None]:
    """Per file its label-volume format (None for a mesh); 415 naming the accepted types
    for any other file name, before anything is read."""
    from services.anatomy.volumes import volume_format

    kinds: list[str | None] = []
    for i, f in enumerate(files):
        name = (f.filename or "").lower()
        fmt = volume_format(name)
        if fmt is None and not name.endswith(MESH_TYPES):
            msg = (
                f"unsupported file type; accepted: {', '.join(ACCEPTED_TYPES)} (meshes in mm, or "
                "one label volume with a label_table)"
            )
            raise ProblemError(
                "unsupported-media-type",
                f"body.files[{i}]: {msg}",
                accepted=list(ACCEPTED_TYPES),
                errors=[{"field": f"body.files[{i}]", "message": msg, "code": "media_type"}],
            )
        kinds.append(fmt)
    return kinds


def _volume_problem(exc: Any) -> ProblemError:
    loc = "body.label_table" if exc.field == "label_table" else "body.files[0]"
    kind = "validation-error" if exc.field == "label_table" else "invalid-mesh"
    return ProblemError(
        kind,
        f"{loc}: {exc.message}",
        errors=[{"field": loc, "message": exc.message, "code": "volume"}],
    )


def _check_volume(
    data: bytes, fmt: str, table_text: str | None, frame: str | None, max_voxels: int
) -> tuple[dict[str, Any], str]:
    """Header and table checks of a label-volume upload (cheap: no voxels are read); the
    stored volume entry and the upload's content hash. Raises ProblemError."""
    from services.anatomy.volumes import VolumeError, parse_label_table, read_header, table_json

    try:
        header = read_header(data, fmt)
        table, strict = parse_label_table(table_text, header)
    except VolumeError as exc:
        raise _volume_problem(exc) from None
    if header.voxel_count > max_voxels:
        raise ProblemError(
            "limit-exceeded",
            f"body.files[0]: the volume has {header.voxel_count} voxels, more than "
            f"{max_voxels} (CAPSTAN_MAX_VOLUME_VOXELS); crop or resample it",
        )
    if frame is not None and frame != header.source_frame:
        msg = (
            f"the file's header puts it in {header.source_frame}, not {frame}; a label volume's "
            "frame comes from its header (leave frame out)"
        )
        raise ProblemError(
            "validation-error",
            f"body.frame: {msg}",
            errors=[{"field": "body.frame", "message": msg, "code": "frame"}],
        )
    entry = {"label_table": table_json(table), "strict": strict, "source": header.summary()}
    digest = hashlib.sha256(b"capstan-volume-v1\n")
    digest.update(hashlib.sha256(data).hexdigest().encode())
    digest.update(json.dumps(entry, sort_keys=True).encode())
    return entry, digest.hexdigest()


MAX_LABEL_NAMES_CHARS = 65_536
"""Longest ``label_names`` entry read (64 labels of 200-character names fit easily)."""


def _one_per_file(field: str, texts: list[str], n_files: int, empty_means: str) -> None:
    """A per-file form list must have exactly one entry per file (``""`` for ``empty_means``)."""
    if len(texts) != n_files:
        raise ProblemError(
            "validation-error",
            f"send one {field} entry per file ('' for {empty_means}; got "
            f"{len(texts)} for {n_files} files)",
            errors=[
                {
                    "field": f"body.{field}",
                    "message": "count must equal the number of files",
                    "code": "count",
                }
            ],
        )


def _parse_label_names(texts: list[str] | None, n_files: int) -> list[dict[int, str] | None]:
    """One JSON object per file (``""`` for a file without labels), keys attribute words."""
    if not texts:
        return [None] * n_files
    _one_per_file("label_names", texts, n_files, "a file without labels")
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
    _one_per_file("tissues", texts, n_files, "a file that is not a tissue region")
    return [t.strip() or None for t in texts]


def _upload_sha256(uploads: list[MeshUpload], name: str) -> str:
    """What an Idempotency-Key is bound to: every file's bytes, format, role, structure,
    labels and tissue, and the name (the client's file name only through its extension)."""
    parts: list[dict[str, Any]] = [
        {
            "sha256": hashlib.sha256(u.data).hexdigest(),
            "format": file_format(u.filename),
            "role": u.role,
            "structure": u.structure,
            "labels": sorted((u.label_names or {}).items()),
        }
        for u in uploads
    ]
    for part, u in zip(parts, uploads, strict=True):
        if u.frame != "LPS":
            part["frame"] = u.frame
        if u.volume:
            part["volume"] = u.volume
        if u.tissue:
            part["tissue"] = u.tissue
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
    summary="Upload an anatomy (STL/OBJ/PLY/VTK/VTP files, each with a role and a name, or one "
    "NIfTI/NRRD label volume with a label table; honours Idempotency-Key)",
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
                        },
                        "label-volume": {
                            "summary": "A TotalSegmentator label volume (contents elided)",
                            "value": {
                                "files": ["<bytes of segmentation.nii.gz>"],
                                "label_table": '{"10": {"structure": "lungs", "role": '
                                '"boundary"}, "16": {"structure": "trachea", "role": '
                                '"obstacle"}}',
                                "name": "case 13",
                            },
                        },
                    }
                }
            }
        }
    },
    responses={
        **problem_responses(401, 403, 404, 413, 415, 422, 503),
        **header_responses(201, "Location"),
    },
)
async def create_anatomy(
    request: Request,
    response: Response,
    files: Annotated[
        list[UploadFile],
        File(
            description="Mesh files (.stl, .obj, .ply, .vtk, .vtp, in mm), or one label volume "
            "(.nii, .nii.gz, .nrrd, .seg.nrrd) or DICOM RT Structure Set (.dcm); anything else "
            "is 415"
        ),
    ],
    roles: Annotated[
        list[Literal["obstacle", "boundary", "tissue"]] | None,
        Form(
            description="Meshes: one per file, in the same order: obstacle, boundary or tissue "
            "(a closed surface naming the tissue inside it; not an obstacle)"
        ),
    ] = None,
    structures: Annotated[
        list[str] | None,
        Form(description="Meshes: one structure name per file, in the same order (unique)"),
    ] = None,
    name: Annotated[str, Form(max_length=200, description="Optional label")] = "",
    label_names: Annotated[
        list[str] | None,
        Form(
            description="Optional, one per file: a JSON object naming the binary STL "
            'attribute words, e.g. {"1": "vessels", "2": "airways"} ("" for a file without '
            "labels); each label becomes a structure of its own"
        ),
    ] = None,
    label_table: Annotated[
        str | None,
        Form(
            max_length=65_536,
            description="Label volumes: JSON object from voxel label (or .seg.nrrd segment "
            'name) to {"structure": NAME, "role": "boundary"|"obstacle"}; labels sharing a '
            "structure are merged. Default: the TotalSegmentator lung table (docs/formats.md)",
        ),
    ] = None,
    frame: Annotated[
        Literal["LPS", "RAS"] | None,
        Form(
            description="Meshes: the patient frame of their coordinates (default LPS; RAS is "
            "converted to LPS on upload); a .vtk/.vtp stating SPACE uses its own. A label "
            "volume's frame comes from its header"
        ),
    ] = None,
    tissues: Annotated[
        list[str] | None,
        Form(
            description="Meshes, optional, one per file: the tissue inside a tissue structure "
            '(a tissue-table name, e.g. tumour; "" for other files or to use the structure '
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
    kinds = _check_types(files)
    if any(kinds):
        if tissues:
            raise _field_problem(
                "body.tissues", "applies to mesh uploads; a label volume's labels are its regions"
            )
        return await _create_from_volume(
            request, response, files, kinds, roles, structures, label_names, label_table,
            frame, name, idempotency_key, principal,
        )  # fmt: skip
    roles, structures = roles or [], structures or []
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
    if label_table is not None:
        raise _field_problem("body.label_table", "applies to a label volume, not to meshes")
    if len(files) > s.max_files_per_anatomy:
        raise ProblemError(
            "limit-exceeded",
            f"at most {s.max_files_per_anatomy} files per anatomy (CAPSTAN_MAX_FILES_PER_ANATOMY)",
        )
    names = _parse_label_names(label_names, len(files))
    tissue_names = _parse_tissues(tissues, len(files))
    # The files stay in the request's spooled temporary files until this request may parse.
    async with parse_gate_of(request).slot():
        uploads = []
        for f, role, structure, labels, tissue in zip(
            files, roles, structures, names, tissue_names, strict=True
        ):
            data = await f.read()
            await f.close()  # the spooled copy is no longer needed
            uploads.append(
                MeshUpload(
                    data,
                    f.filename or "",
                    role,
                    structure.strip(),
                    labels,
                    frame=frame or "LPS",
                    tissue=tissue,
                )
            )
        body_sha = await in_thread(_upload_sha256, uploads, name)
        store = anatomy_store(request)
        idem_sha = key_sha256(idempotency_key)
        tenant = principal.tenant
        if idem_sha and (existing := await in_thread(store.idempotent, tenant, idem_sha)):
            return await _replay(request, response, tenant, existing, body_sha)  # nothing parsed
        meta, content_hash = await in_thread(_ingest, uploads, s.max_triangles_per_anatomy)
        return await _store_and_enqueue(
            request, response, principal, uploads, meta, content_hash, name, body_sha, idem_sha
        )


def _field_problem(loc: str, message: str) -> ProblemError:
    return ProblemError(
        "validation-error",
        f"{loc}: {message}",
        errors=[{"field": loc, "message": message, "code": "not_applicable"}],
    )


async def _create_from_volume(
    request: Request,
    response: Response,
    files: list[UploadFile],
    kinds: list[str | None],
    roles: Sequence[str] | None,
    structures: Sequence[str] | None,
    label_names: Sequence[str] | None,
    label_table: str | None,
    frame: str | None,
    name: str,
    idempotency_key: str | None,
    principal: Principal,
) -> AnatomyOut:
    """A label-volume upload: only the header and the table are checked here; the worker
    preparing the anatomy reads the voxels and extracts the surfaces."""
    s = settings_of(request)
    if len(files) != 1:
        raise ProblemError(
            "validation-error",
            f"a label volume is uploaded alone (got {len(files)} files); its structures come "
            "from its label_table",
            errors=[{"field": "body.files", "message": "send one volume", "code": "count"}],
        )
    for loc, given in (
        ("body.roles", roles),
        ("body.structures", structures),
        ("body.label_names", label_names),
    ):
        if given:
            raise _field_problem(
                loc, "a label volume takes its structures and roles from label_table"
            )
    fmt = kinds[0]
    assert fmt is not None
    async with parse_gate_of(request).slot():  # a volume's header is read under the gate too
        data = await files[0].read()
        await files[0].close()
        entry, content_hash = await in_thread(
            _check_volume, data, fmt, label_table, frame, s.max_volume_voxels
        )
        uploads = [MeshUpload(data, f"volume.{fmt}", VOLUME_ROLE, "", None, volume=entry)]
        body_sha = await in_thread(_upload_sha256, uploads, name)
        store = anatomy_store(request)
        idem_sha = key_sha256(idempotency_key)
        tenant = principal.tenant
        if idem_sha and (existing := await in_thread(store.idempotent, tenant, idem_sha)):
            return await _replay(request, response, tenant, existing, body_sha)
        return await _store_and_enqueue(
            request, response, principal, uploads, [], content_hash, name, body_sha, idem_sha
        )


async def _store_and_enqueue(
    request: Request,
    response: Response,
    principal: Principal,
    uploads: list[MeshUpload],
    meta: list[dict[str, Any]],
    content_hash: str,
    name: str,
    body_sha: str,
    idem_sha: str | None,
) -> AnatomyOut:
    s = settings_of(request)
    tenant = principal.tenant
    store = anatomy_store(request)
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
