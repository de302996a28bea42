"""``/v1/parameter-sets`` and ``/v1/aliases``: the immutable, versioned registry."""

from __future__ import annotations

from typing import Annotated, NoReturn

from fastapi import APIRouter, Body, Depends, Header, Path, Query, Request, Response
from fastapi.responses import JSONResponse

from api.auth import Principal, require
from api.problems import ProblemError, problem_responses
from api.response_headers import header_responses
from api.routers.fitting_common import (
    READ,
    WRITE,
    page_limit,
    record_write,
    registry,
    registry_problem,
)
from schemas.fitting import (
    NAME_PATTERN,
    AliasOut,
    AliasPut,
    DeprecateIn,
    DeprecationOut,
    LineageOut,
    ParameterSetCreate,
    ParameterSetOut,
    ParameterSetPage,
    TissueTableCreate,
    parameters_from_model,
)
from services.stores.parameter_sets import (
    Alias,
    Lineage,
    Page,
    ParameterSetRecord,
    RegistryError,
    TissueEntry,
)

router = APIRouter(tags=["parameter sets"])

NamePath = Annotated[str, Path(pattern=NAME_PATTERN, description="Parameter-set name")]


def _out(rec_out: ParameterSetOut) -> Response:
    return JSONResponse(
        rec_out.model_dump(mode="json"), headers={"ETag": f'"{rec_out.content_sha256}"'}
    )


def _page(page: Page) -> ParameterSetPage:
    return ParameterSetPage(
        items=[parameter_set_out(r) for r in page.items], next_cursor=page.next_cursor
    )


def parameter_set_out(rec: ParameterSetRecord) -> ParameterSetOut:
    """The wire form of a stored parameter set (the mapping lives here, at the edge)."""
    dep = rec.deprecation
    return ParameterSetOut(
        id=rec.id,
        name=rec.name,
        version=rec.version,
        ref=rec.ref,
        scope="literature" if rec.tenant is None else "tenant",
        parameters=parameters_from_model(rec.model),
        tissues={t.name: parameters_from_model(t.model) for t in rec.tissues}
        if rec.tissues
        else None,
        lineage=LineageOut(**rec.lineage.to_json()),
        created_at=rec.created_at,
        created_by=rec.created_by,
        content_sha256=rec.content_sha256,
        deprecated=rec.deprecated,
        deprecation=None
        if dep is None
        else DeprecationOut(
            deprecated_at=dep.deprecated_at, deprecated_by=dep.deprecated_by, reason=dep.reason
        ),
    )


@router.get(
    "/v1/parameter-sets",
    operation_id="listParameterSets",
    response_model=ParameterSetPage,
    summary="List parameter-set versions (literature presets first, then yours)",
    responses=problem_responses(401, 403, 422),
)
def list_parameter_sets(
    request: Request,
    name: Annotated[str | None, Query(max_length=64)] = None,
    include_deprecated: bool = False,
    after: Annotated[
        str | None, Query(max_length=200, description="next_cursor of the previous page")
    ] = None,
    limit: Annotated[int | None, Query()] = None,
    principal: Principal = Depends(require(READ)),
) -> ParameterSetPage:
    n = page_limit(request, limit)
    try:
        page = registry(request).list_versions(
            principal.tenant,
            name=name,
            include_deprecated=include_deprecated,
            cursor=after,
            limit=n,
        )
    except RegistryError as exc:
        raise registry_problem(exc) from None
    return _page(page)


@router.post(
    "/v1/parameter-sets",
    operation_id="createParameterSet",
    status_code=201,
    response_model=ParameterSetOut,
    summary="Create a parameter set from hand-entered values",
    description="Writes the next version of `name` (lineage source `manual`). Values must be "
    "strictly positive, and double models ordered (F_p,rot <= F_p,norot, mu_rot <= mu_norot). "
    "Optional `tissues` make it a tissue table over `parameters` (docs/tissues.md).",
    responses={
        **problem_responses(401, 403, 409, 422),
        **header_responses(201, "Location", "ETag"),
    },
)
def create_parameter_set(
    body: ParameterSetCreate, request: Request, principal: Principal = Depends(require(WRITE))
) -> Response:
    try:
        rec = registry(request).create(
            principal.tenant,
            body.name,
            body.parameters.to_model(),
            Lineage(source="manual", note=body.note),
            created_by=principal.key_id,
            tissues=[
                TissueEntry(tissue, params.to_model())
                for tissue, params in (body.tissues or {}).items()
            ],
        )
    except RegistryError as exc:
        raise registry_problem(exc) from None
    record_write(request, principal, "parameter_set.create", rec.id)
    return _created(rec)


def _created(rec: ParameterSetRecord) -> Response:
    out = parameter_set_out(rec)
    return JSONResponse(
        out.model_dump(mode="json"),
        status_code=201,
        headers={"Location": f"/v1/parameter-sets/{rec.id}", "ETag": f'"{rec.content_sha256}"'},
    )


@router.post(
    "/v1/parameter-sets/tissue-tables",
    operation_id="createTissueTable",
    status_code=201,
    response_model=ParameterSetOut,
    summary="Create a tissue table from existing versions",
    description="Writes the next version of `name` whose default tissue copies the numbers "
    "of the `default` version and each named tissue those of its version (lineage source "
    "`tissue-table`, `sources` names every version used). Each reference must resolve to a "
    "current one-tissue version; all must share the model kind and kappa_max_per_mm.",
    responses={
        **problem_responses(401, 403, 409, 422),
        **header_responses(201, "Location", "ETag"),
    },
)
def create_tissue_table(
    body: TissueTableCreate, request: Request, principal: Principal = Depends(require(WRITE))
) -> Response:
    try:
        rec = registry(request).create_tissue_table(
            principal.tenant,
            body.name,
            body.default,
            body.tissues,
            created_by=principal.key_id,
            note=body.note,
        )
    except RegistryError as exc:
        raise registry_problem(exc) from None
    record_write(request, principal, "parameter_set.create", rec.id)
    return _created(rec)


@router.get(
    "/v1/parameter-sets/resolve",
    operation_id="resolveParameterSet",
    response_model=ParameterSetOut,
    summary="Resolve a reference to one immutable version",
    description="`ref`: an ID, `name/version`, an alias, or a name (its latest non-deprecated "
    "version) - exactly what a planning job does at start.",
    responses={**problem_responses(401, 403, 404, 422), **header_responses(200, "ETag")},
)
def resolve_parameter_set(
    request: Request,
    ref: Annotated[str, Query(min_length=1, max_length=200)],
    principal: Principal = Depends(require(READ)),
) -> Response:
    try:
        rec = registry(request).resolve(ref, principal.tenant)
    except RegistryError as exc:
        raise registry_problem(exc) from None
    return _out(parameter_set_out(rec))


@router.get(
    "/v1/parameter-sets/by-name/{name}/versions",
    operation_id="listParameterSetVersions",
    response_model=ParameterSetPage,
    summary="Versions of one name, in version order",
    responses=problem_responses(401, 403, 422),
)
def list_name_versions(
    name: NamePath,
    request: Request,
    include_deprecated: bool = True,
    after: Annotated[
        str | None, Query(max_length=200, description="next_cursor of the previous page")
    ] = None,
    limit: Annotated[int | None, Query()] = None,
    principal: Principal = Depends(require(READ)),
) -> ParameterSetPage:
    n = page_limit(request, limit)
    try:
        page = registry(request).list_versions(
            principal.tenant,
            name=name,
            include_deprecated=include_deprecated,
            cursor=after,
            limit=n,
        )
    except RegistryError as exc:
        raise registry_problem(exc) from None
    return _page(page)


@router.get(
    "/v1/parameter-sets/by-name/{name}/versions/{version}",
    operation_id="getParameterSetVersion",
    response_model=ParameterSetOut,
    summary="One version by name and version number",
    responses={**problem_responses(401, 403, 404), **header_responses(200, "ETag")},
)
def get_by_name_version(
    name: NamePath,
    version: Annotated[int, Path(ge=1, le=2**31)],
    request: Request,
    principal: Principal = Depends(require(READ)),
) -> Response:
    try:
        rec = registry(request).get_by_name_version(name, version, principal.tenant)
    except RegistryError as exc:
        raise registry_problem(exc) from None
    return _out(parameter_set_out(rec))


@router.get(
    "/v1/parameter-sets/{pset_id}",
    operation_id="getParameterSet",
    response_model=ParameterSetOut,
    summary="One version by ID",
    responses={**problem_responses(401, 403, 404), **header_responses(200, "ETag")},
)
def get_parameter_set(
    pset_id: str, request: Request, principal: Principal = Depends(require(READ))
) -> Response:
    try:
        rec = registry(request).get_by_id(pset_id, principal.tenant)
    except RegistryError as exc:
        raise registry_problem(exc) from None
    return _out(parameter_set_out(rec))


def _immutable(pset_id: str) -> NoReturn:
    raise ProblemError(
        "method-not-allowed",
        f"parameter set {pset_id} is an immutable version; create a new version with "
        "POST /v1/parameter-sets (or deprecate this one)",
        headers={"Allow": "GET"},
    )


# PUT, PATCH and DELETE answer 405 with the reason but stay out of the OpenAPI document: an
# operation that can only fail is not one, and generated clients would grow methods that
# always raise.
@router.put(
    "/v1/parameter-sets/{pset_id}",
    operation_id="replaceParameterSet",
    summary="Not allowed: versions are immutable",
    responses=problem_responses(405),
    status_code=405,
    include_in_schema=False,
)
def put_parameter_set(pset_id: str, principal: Principal = Depends(require(WRITE))) -> None:
    _immutable(pset_id)


@router.patch(
    "/v1/parameter-sets/{pset_id}",
    operation_id="updateParameterSet",
    summary="Not allowed: versions are immutable",
    responses=problem_responses(405),
    status_code=405,
    include_in_schema=False,
)
def patch_parameter_set(pset_id: str, principal: Principal = Depends(require(WRITE))) -> None:
    _immutable(pset_id)


@router.delete(
    "/v1/parameter-sets/{pset_id}",
    operation_id="deleteParameterSet",
    summary="Not allowed: versions are never deleted (deprecate instead)",
    responses=problem_responses(405),
    status_code=405,
    include_in_schema=False,
)
def delete_parameter_set(pset_id: str, principal: Principal = Depends(require(WRITE))) -> None:
    _immutable(pset_id)


@router.post(
    "/v1/parameter-sets/{pset_id}/deprecate",
    operation_id="deprecateParameterSet",
    response_model=ParameterSetOut,
    summary="Deprecate a version (idempotent; hides it from name resolution and listings)",
    responses={**problem_responses(401, 403, 404, 409), **header_responses(200, "ETag")},
)
def deprecate_parameter_set(
    pset_id: str,
    request: Request,
    body: Annotated[DeprecateIn | None, Body()] = None,
    principal: Principal = Depends(require(WRITE)),
) -> Response:
    try:
        rec = registry(request).deprecate(
            principal.tenant,
            pset_id,
            actor=principal.key_id,
            reason=body.reason if body is not None else None,
        )
    except RegistryError as exc:
        raise registry_problem(exc) from None
    record_write(request, principal, "parameter_set.deprecate", pset_id)
    return _out(parameter_set_out(rec))


# --------------------------------------------------------------------------------- aliases


def _alias_out(request: Request, alias: Alias, tenant: str) -> AliasOut:
    target = registry(request).get_by_id(alias.target_id, tenant)
    return AliasOut(
        alias=alias.name,
        target_id=alias.target_id,
        target_ref=target.ref,
        scope="literature" if alias.tenant is None else "tenant",
    )


def _alias_response(out: AliasOut, alias: Alias) -> Response:
    return JSONResponse(out.model_dump(mode="json"), headers={"ETag": f'"{alias.etag}"'})


@router.get(
    "/v1/aliases",
    operation_id="listAliases",
    response_model=list[AliasOut],
    summary="Aliases visible to you (yours override the shared ones)",
    responses=problem_responses(401, 403),
)
def list_aliases(request: Request, principal: Principal = Depends(require(READ))) -> list[AliasOut]:
    try:
        aliases = registry(request).list_aliases(principal.tenant)
        return [_alias_out(request, a, principal.tenant) for a in aliases]
    except RegistryError as exc:
        raise registry_problem(exc) from None


@router.get(
    "/v1/aliases/{alias}",
    operation_id="getAlias",
    response_model=AliasOut,
    summary="Resolve an alias (its ETag, for If-Match, changes on every move)",
    responses={**problem_responses(401, 403, 404), **header_responses(200, "ETag")},
)
def get_alias(
    alias: NamePath, request: Request, principal: Principal = Depends(require(READ))
) -> Response:
    try:
        a = registry(request).get_alias(alias, principal.tenant)
        return _alias_response(_alias_out(request, a, principal.tenant), a)
    except RegistryError as exc:
        raise registry_problem(exc) from None


def _etag_value(header: str) -> str:
    value = header.strip()
    if value.startswith("W/"):
        raise ProblemError("precondition-failed", "If-Match needs a strong ETag (no W/)")
    if "," in value:
        raise ProblemError("precondition-failed", "If-Match must name exactly one ETag")
    return value.strip('"')


@router.put(
    "/v1/aliases/{alias}",
    operation_id="putAlias",
    response_model=AliasOut,
    summary="Create or move an alias",
    description="Moving requires `If-Match` with the alias's current ETag (a revision: it "
    "changes on every move, so a view read before A -> B -> A is stale); "
    "creating a new alias requires `If-None-Match: *`. The target is any reference (ID, "
    "name/version, name) and must not be deprecated.",
    responses={
        **problem_responses(401, 403, 404, 409, 412, 422, 428),
        **header_responses(200, "ETag"),
    },
)
def put_alias(
    alias: NamePath,
    body: AliasPut,
    request: Request,
    if_match: Annotated[str | None, Header()] = None,
    if_none_match: Annotated[str | None, Header()] = None,
    principal: Principal = Depends(require(WRITE)),
) -> Response:
    if if_match is None and (if_none_match or "").strip() != "*":
        raise ProblemError(
            "precondition-required",
            "send If-Match with the alias's current ETag to move it, or If-None-Match: * to "
            "create it",
        )
    expected = None
    if if_match is not None:
        expected = _etag_value(if_match)
        if expected == "*":
            raise ProblemError(
                "precondition-required",
                "If-Match must name the alias's current ETag, not *",
            )
    try:
        a, _target = registry(request).move_alias(
            principal.tenant, alias, body.target, if_match=expected
        )
        out = _alias_out(request, a, principal.tenant)
    except RegistryError as exc:
        raise registry_problem(exc) from None
    record_write(request, principal, "alias.move", f"{alias}->{out.target_id}")
    return _alias_response(out, a)
