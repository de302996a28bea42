"""The fitting API: ``uvicorn --factory api.fitting_app:create_app`` (own port, default 8001)."""

from __future__ import annotations

from fastapi import APIRouter, FastAPI

from api.app_factory import create_service_app
from services.settings import Settings
from services.version import capstan_version

DESCRIPTION = (
    "Fit the shaft-to-tissue friction model to needle-robot runs and keep every result as an "
    "immutable, versioned parameter set. Upload datasets (JSON or CSV), start fits (Force-"
    "Single/-Double on insertion force, Shear-Single/-Double on shearing depth), read their "
    "residuals and ranking quality (similarity-weighted Kendall tau_D with p-values), and "
    "manage parameter-set versions, aliases (moved with If-Match) and deprecation. The "
    "literature presets of Bentley et al. 2022 (Table 1) are version 1 of their names for "
    "every tenant. Every error is RFC 9457 application/problem+json with a stable `type`."
)

TAGS = [
    {"name": "datasets", "description": "Experimental runs (immutable once uploaded)."},
    {"name": "fits", "description": "Fit jobs on the `fitting` queue."},
    {"name": "parameter sets", "description": "Immutable versions, aliases, deprecation."},
    # and the shared audit router's own tag, added in create_app (imported lazily)
]


def _routers() -> list[APIRouter]:
    from api.routers import audit, fitting_datasets, fitting_fits, fitting_parameter_sets

    return [
        fitting_datasets.router,
        fitting_fits.router,
        fitting_parameter_sets.router,
        audit.router,
    ]


def create_app(settings: Settings | None = None) -> FastAPI:
    from api.routers.audit import TAG as AUDIT_TAG

    return create_service_app(
        title="Capstan fitting API",
        description=DESCRIPTION,
        version=capstan_version(),
        routers=_routers(),
        queues=("fitting",),
        settings=settings,
        openapi_tags=[*TAGS, AUDIT_TAG],
    )
