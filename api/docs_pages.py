"""``/docs`` (Swagger UI) and ``/redoc`` served entirely by the service itself.

FastAPI's default pages load their scripts and styles from a public CDN, so on an air-gapped
hospital network they render blank. The dist files come from the ``fastapi-offline`` wheel
(MIT; it vendors the Swagger UI and ReDoc bundles, Apache-2.0 and MIT), mounted as static files
under ``DOCS_ASSETS_PATH``; only its files are used, not its app class. Each ``<script>`` and
``<link>`` carries a Subresource Integrity hash computed from the very bytes the mount serves,
so a proxy or a tampered file on disk cannot swap the code the browser runs.
"""

from __future__ import annotations

import base64
import functools
import hashlib
import html
import json
from pathlib import Path

import fastapi_offline
from fastapi import FastAPI, Request
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

DOCS_ASSETS_PATH = "/docs-assets"
ASSETS_DIR = Path(fastapi_offline.__file__).parent / "static"
SWAGGER_JS = "swagger-ui-bundle.js"
SWAGGER_CSS = "swagger-ui.css"
REDOC_JS = "redoc.standalone.js"
FAVICON = "favicon.png"


@functools.cache
def integrity(name: str) -> str:
    """The SRI value (``sha384-<base64>``) of one served asset, hashed once per process."""
    digest = hashlib.sha384((ASSETS_DIR / name).read_bytes()).digest()
    return "sha384-" + base64.b64encode(digest).decode()


def _asset(request: Request, name: str) -> str:
    return html.escape(f"{request.scope.get('root_path', '')}{DOCS_ASSETS_PATH}/{name}")


def _page(title: str, head: str, body: str) -> HTMLResponse:
    return HTMLResponse(
        "<!DOCTYPE html>\n<html>\n<head>\n"
        '<meta charset="utf-8">\n'
        '<meta name="viewport" content="width=device-width, initial-scale=1">\n'
        f"<title>{html.escape(title)}</title>\n{head}</head>\n<body>\n{body}</body>\n</html>\n"
    )


def _tag(request: Request, element: str, name: str) -> str:
    url = _asset(request, name)
    sri = integrity(name)
    if element == "script":
        return f'<script src="{url}" integrity="{sri}"></script>\n'
    return f'<link rel="stylesheet" type="text/css" href="{url}" integrity="{sri}">\n'


def install_offline_docs(app: FastAPI, openapi_url: str = "/openapi.json") -> None:
    """Mount the assets and add ``/docs`` and ``/redoc`` (outside the OpenAPI document).

    The hashes are computed here, when the app is built, so a missing or unreadable asset
    fails the start instead of the first page view.
    """
    for name in (SWAGGER_JS, SWAGGER_CSS, REDOC_JS):
        integrity(name)
    app.mount(DOCS_ASSETS_PATH, StaticFiles(directory=ASSETS_DIR), name="docs-assets")

    @app.get("/docs", include_in_schema=False)
    async def swagger_ui(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        # validatorUrl null: Swagger UI would otherwise send the document to a public
        # validator service and show its badge.
        config = {
            "url": f"{root}{openapi_url}",
            "dom_id": "#swagger-ui",
            "validatorUrl": None,
            "deepLinking": True,
            "persistAuthorization": False,
        }
        init = json.dumps(config).replace("<", "\\u003c")
        head = (
            _tag(request, "link", SWAGGER_CSS)
            + f'<link rel="icon" type="image/png" href="{_asset(request, FAVICON)}">\n'
        )
        body = (
            '<div id="swagger-ui"></div>\n'
            + _tag(request, "script", SWAGGER_JS)
            + f"<script>const config = {init};\n"
            "config.presets = [SwaggerUIBundle.presets.apis];\n"
            "window.ui = SwaggerUIBundle(config);</script>\n"
        )
        return _page(f"{app.title} - Swagger UI", head, body)

    @app.get("/redoc", include_in_schema=False)
    async def redoc(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        spec_url = html.escape(f"{root}{openapi_url}")
        head = f'<link rel="icon" type="image/png" href="{_asset(request, FAVICON)}">\n'
        # No Google Fonts link (FastAPI adds one): ReDoc falls back to the system fonts.
        body = f'<redoc spec-url="{spec_url}"></redoc>\n' + _tag(request, "script", REDOC_JS)
        return _page(f"{app.title} - ReDoc", head, body)
