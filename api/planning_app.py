"""The planning API: ``uvicorn --factory api.planning_app:create_app``."""

from __future__ import annotations

from fastapi import APIRouter, FastAPI

from api.app_factory import create_service_app
from services.settings import Settings
from services.version import capstan_version

DESCRIPTION = (
    "Force-aware steerable-needle planning. Upload an anatomy, post a planning job, follow its "
    "improving solutions over Server-Sent Events, cancel it, fetch the result. Every error is "
    "RFC 9457 application/problem+json with a stable `type`."
)

TAGS = [
    {"name": "anatomies", "description": "Meshes of a patient's structures, prepared once."},
    {"name": "plans", "description": "Planning jobs on the `planning` queue and their results."},
    {"name": "force model", "description": "The force model evaluated on a path of yours."},
    {"name": "viewer", "description": "Web pages and the scene data they display."},
    # and the shared audit router's own tag, added in create_app (imported lazily)
]


def _routers() -> list[APIRouter]:
    from api.routers import anatomies, audit, force_profiles, plans, viewer

    return [anatomies.router, plans.router, force_profiles.router, viewer.router, audit.router]


def create_app(settings: Settings | None = None) -> FastAPI:
    from api.routers.audit import TAG as AUDIT_TAG

    return create_service_app(
        title="Capstan planning API",
        description=DESCRIPTION,
        version=capstan_version(),
        routers=_routers(),
        queues=("planning",),
        settings=settings,
        openapi_tags=[*TAGS, AUDIT_TAG],
        startup_imports=(
            "services.planning.problem",
            "services.forcemodel.evaluate",
            "services.anatomy.ingest",
            "services.stores.parameter_sets",
            "worker.tasks_planning",
        ),
    )
