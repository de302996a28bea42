"""The live force heat-map viewer: its pages, its static bundle, and the two data routes it needs.

* ``GET /v1/plans/{id}/viewer`` and ``GET /v1/force-profiles/viewer``: HTML shells. They carry
  no data and need no key (a browser cannot send a Bearer header on navigation); the page
  takes the API key from ``#key=...`` or asks for it, and sends it on every fetch, so all
  data still goes through the normal authenticated routes.
* ``GET /v1/viewer/assets/{file}``: the prebuilt bundle (``viewer/`` -> ``api/static/viewer``,
  committed; no npm at run time).
* ``GET /v1/plans/{id}/scene``: what the plan was asked (workspace, spheres, target, insertion,
  needle, anatomy structures with mesh links) so the page can draw the scene.
* ``GET /v1/anatomies/{id}/meshes/{structure}``: one structure as binary STL, simplified for
  display (``services.display``) when over ``max_triangles``.
"""

from __future__ import annotations

import html
import json
import re
import threading
from collections import OrderedDict
from pathlib import Path
from typing import Annotated, Literal
from urllib.parse import quote

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.responses import FileResponse, HTMLResponse
from pydantic import BaseModel

from api.auth import Principal, require
from api.deps import anatomy_store, in_thread, keys_of, settings_of
from api.problems import ProblemError, problem_responses
from schemas.planning import (
    InsertionSite,
    Needle,
    PlanningProblem,
    SphereObstacle,
    Target,
    Workspace,
)
from services.stores.keys import is_valid_id
from services.stores.plans import PlanRecord

router = APIRouter(tags=["viewer"])

STATIC_DIR = Path(__file__).resolve().parents[1] / "static" / "viewer"
ASSETS_DIR = STATIC_DIR / "assets"
MANIFEST = STATIC_DIR / ".vite" / "manifest.json"
ENTRY = "src/main.ts"
_ASSET_NAME = re.compile(r"^[A-Za-z0-9_-][A-Za-z0-9._-]{0,200}$")
_MEDIA_TYPES = {
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".map": "application/json",
    ".svg": "image/svg+xml",
    ".png": "image/png",
    ".woff2": "font/woff2",
}
# No inline script or style anywhere: the bundle is the only code the page runs.
_CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data: blob:; "
    "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)
DEFAULT_DISPLAY_TRIANGLES = 150_000
MAX_DISPLAY_TRIANGLES = 2_000_000


# ----------------------------------------------------------------------------- pages


def _entry_files() -> tuple[str, list[str]]:
    """(entry js, [css]) from Vite's manifest; 503 if the bundle was never built."""
    try:
        manifest = json.loads(MANIFEST.read_text())
        entry = manifest[ENTRY]
        return str(entry["file"]), [str(c) for c in entry.get("css", [])]
    except (OSError, ValueError, KeyError) as exc:
        raise ProblemError(
            "service-unavailable",
            "the viewer bundle is missing (build it: cd viewer && npm ci && npm run build)",
        ) from exc


def _page(
    page: Literal["plan", "force-profile"], title: str, depth: int, **data: str
) -> HTMLResponse:
    js, css = _entry_files()
    # Relative links keep the page working behind a reverse proxy that adds a path prefix.
    up = "../" * depth
    attrs = " ".join(f'data-{k.replace("_", "-")}="{html.escape(v)}"' for k, v in data.items())
    links = "".join(f'<link rel="stylesheet" href="{up}viewer/{html.escape(c)}">' for c in css)
    body = (
        "<!doctype html>\n"
        '<html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        '<link rel="icon" href="data:,">'
        f"<title>{html.escape(title)}</title>{links}"
        f'<script type="module" src="{up}viewer/{html.escape(js)}"></script>'
        f'</head><body data-page="{page}" {attrs}>'
        "<noscript>The Capstan viewer needs JavaScript.</noscript></body></html>\n"
    )
    return HTMLResponse(
        body,
        headers={
            "Content-Security-Policy": _CSP,
            "X-Content-Type-Options": "nosniff",
            "Referrer-Policy": "no-referrer",
            "Cache-Control": "no-cache",
        },
    )


@router.get(
    "/v1/plans/{plan_id}/viewer",
    operation_id="getPlanViewer",
    response_class=HTMLResponse,
    summary="Live force heat-map viewer of a plan (web page; give the API key as #key=...)",
    responses=problem_responses(404, 503),
)
async def plan_viewer(plan_id: str) -> HTMLResponse:
    if not is_valid_id(plan_id, "plan"):
        raise ProblemError("not-found", f"{plan_id!r} is not a plan ID")
    return _page("plan", f"Capstan plan {plan_id}", 2, plan_id=plan_id)


@router.get(
    "/v1/force-profiles/viewer",
    operation_id="getForceProfileViewer",
    response_class=HTMLResponse,
    summary="Force heat-map of a path evaluated with POST /v1/force-profiles (web page)",
    responses=problem_responses(503),
)
async def force_profile_viewer() -> HTMLResponse:
    return _page("force-profile", "Capstan force profile", 1)


@router.get("/v1/viewer/assets/{name}", include_in_schema=False)
async def viewer_asset(name: str) -> FileResponse:
    path = ASSETS_DIR / name
    if not _ASSET_NAME.match(name) or not path.is_file():
        raise ProblemError("not-found", "no such viewer asset")
    return FileResponse(
        path,
        media_type=_MEDIA_TYPES.get(path.suffix, "application/octet-stream"),
        headers={
            # File names carry a content hash: a new build is a new URL.
            "Cache-Control": "public, max-age=31536000, immutable",
            "X-Content-Type-Options": "nosniff",
        },
    )


# ----------------------------------------------------------------------------- scene


class StructureLink(BaseModel):
    name: str
    role: Literal["obstacle", "boundary"]
    triangle_count: int
    bounds_mm: tuple[tuple[float, float, float], tuple[float, float, float]]
    mesh: str
    """Relative link to the display mesh (binary STL)."""


class AnatomyScene(BaseModel):
    id: str
    available: bool
    """False once the anatomy was deleted (the plan and its solutions remain)."""
    status: str | None = None
    structures: list[StructureLink] = []


class SceneOut(BaseModel):
    plan_id: str
    objective: Literal["force", "length"]
    workspace: Workspace
    spheres: list[SphereObstacle]
    target: Target
    insertion: InsertionSite
    needle: Needle
    shear_force_mN_per_mm: float | None
    """The parameter set's mean shear force, when it has one (a reference line on the plots)."""
    anatomy: AnatomyScene | None


def _mesh_link(anatomy_id: str, structure: str) -> str:
    return f"/v1/anatomies/{anatomy_id}/meshes/{quote(structure, safe='')}"


@router.get(
    "/v1/plans/{plan_id}/scene",
    operation_id="getPlanScene",
    response_model=SceneOut,
    summary="The scene a plan was posed in (for display): workspace, obstacles, target, entry",
    responses=problem_responses(401, 403, 404, 503),
)
async def plan_scene(
    request: Request, plan_id: str, principal: Principal = Depends(require("plans:read"))
) -> SceneOut:
    tenant = principal.tenant
    h = None
    if is_valid_id(plan_id, "plan"):
        h = await request.app.state.aredis.hgetall(keys_of(request).plan(tenant, plan_id))
    if not h:
        raise ProblemError("not-found", f"no plan {plan_id!r} for this tenant")
    rec = PlanRecord.from_hash(h)
    problem = PlanningProblem.model_validate_json(rec.problem_json)
    anatomy = None
    if rec.anatomy_id:
        arec = await in_thread(anatomy_store(request).get, tenant, rec.anatomy_id)
        if arec is None:
            anatomy = AnatomyScene(id=rec.anatomy_id, available=False)
        else:
            anatomy = AnatomyScene(
                id=arec.id,
                available=True,
                status=arec.status,
                structures=[
                    StructureLink(
                        name=s["name"],
                        role=s["role"],
                        triangle_count=s["triangle_count"],
                        bounds_mm=s["bounds_mm"],
                        mesh=_mesh_link(arec.id, s["name"]),
                    )
                    for s in arec.structures
                    # the viewer draws obstacles and boundaries; tissue regions stay out
                    if s["role"] in ("obstacle", "boundary")
                ],
            )
    friction = problem.friction
    return SceneOut(
        plan_id=rec.id,
        objective=problem.objective,
        workspace=problem.workspace,
        spheres=problem.spheres,
        target=problem.target,
        insertion=problem.insertion,
        needle=problem.needle,
        shear_force_mN_per_mm=friction.shear_force_mN_per_mm if friction else None,
        anatomy=anatomy,
    )


# ----------------------------------------------------------------------------- meshes


class _StlCache:
    """Small LRU of encoded display meshes: content-addressed, so entries never go stale."""

    def __init__(self, max_bytes: int = 96 * 1024 * 1024) -> None:
        self.max_bytes = max_bytes
        self._items: OrderedDict[tuple[str, int], tuple[bytes, dict[str, str]]] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: tuple[str, int]) -> tuple[bytes, dict[str, str]] | None:
        with self._lock:
            item = self._items.get(key)
            if item is not None:
                self._items.move_to_end(key)
            return item

    def put(self, key: tuple[str, int], value: tuple[bytes, dict[str, str]]) -> None:
        with self._lock:
            self._items[key] = value
            self._items.move_to_end(key)
            while (
                sum(len(v[0]) for v in self._items.values()) > self.max_bytes
                and len(self._items) > 1
            ):
                self._items.popitem(last=False)


_cache = _StlCache()


def _display_stl(
    request: Request, tenant: str, anatomy_id: str, structure: str, max_triangles: int
) -> tuple[bytes, dict[str, str]] | None:
    """Parse the stored upload (as ingest does), simplify, encode. Blocking: run in a thread."""
    from services.anatomy.ingest import load_mesh
    from services.display import binary_stl, simplify_for_display

    store = anatomy_store(request)
    rec = store.get(tenant, anatomy_id)
    if rec is None:
        return None
    meta = next((s for s in rec.structures if s["name"] == structure), None)
    if meta is None:
        return None
    index = next((i for i, f in enumerate(rec.files) if f["structure"] == structure), None)
    if index is None:
        return None
    frame = rec.files[index].get("frame", "LPS")
    key = (f"{meta['content_sha256']}:{meta['role']}:{frame}", max_triangles)
    hit = _cache.get(key)
    if hit is not None:
        return hit
    # Only this structure's bytes (an anatomy can hold many large meshes).
    data = request.app.state.redis_bin.get(keys_of(request).anatomy_mesh(tenant, anatomy_id, index))
    if data is None:
        return None
    fmt = rec.files[index]["format"]
    s = load_mesh(
        data,
        f"mesh.{fmt}",
        role=rec.files[index]["role"],
        structure=structure,
        max_triangles=max(
            settings_of(request).max_triangles_per_anatomy, int(meta["triangle_count"])
        ),
        frame=frame,
    )
    dm = simplify_for_display(s.mesh.vertices, s.mesh.faces, max_triangles)
    headers = {
        "X-Capstan-Role": s.role,
        "X-Capstan-Triangles": str(dm.triangle_count),
        "X-Capstan-Original-Triangles": str(dm.original_triangle_count),
        "X-Capstan-Simplified": "true" if dm.decimated else "false",
        "ETag": f'"{key[0][:40]}-{meta["role"][0]}-{max_triangles}"',
    }
    value = (binary_stl(dm.vertices_mm, dm.faces), headers)
    _cache.put(key, value)
    return value


@router.get(
    "/v1/anatomies/{anatomy_id}/meshes/{structure:path}",
    operation_id="getAnatomyMesh",
    summary="One structure of an anatomy as binary STL, simplified for display",
    description=(
        "For viewing only: above `max_triangles` the surface is simplified by vertex "
        "clustering (headers `X-Capstan-Simplified`, `X-Capstan-Original-Triangles`). "
        "Planning always uses the full uploaded mesh. Content-addressed ETag."
    ),
    responses={
        200: {"content": {"model/stl": {}}, "description": "Binary STL, millimetres"},
        **problem_responses(401, 403, 404, 422, 503),
    },
)
async def anatomy_mesh(
    request: Request,
    anatomy_id: str,
    structure: str,
    max_triangles: Annotated[
        int, Query(ge=100, le=MAX_DISPLAY_TRIANGLES)
    ] = DEFAULT_DISPLAY_TRIANGLES,
    principal: Principal = Depends(require("plans:read")),
) -> Response:
    found = await in_thread(
        _display_stl, request, principal.tenant, anatomy_id, structure, max_triangles
    )
    if found is None:
        raise ProblemError(
            "not-found", f"no structure {structure!r} in anatomy {anatomy_id!r} for this tenant"
        )
    data, headers = found
    common = {**headers, "Cache-Control": "private, max-age=3600"}
    if request.headers.get("if-none-match") == headers["ETag"]:
        return Response(status_code=304, headers=common)
    return Response(content=data, media_type="model/stl", headers=common)
