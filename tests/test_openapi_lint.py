"""Both services' live OpenAPI documents pass Redocly's ``recommended`` ruleset with no
error and no warning.

The documents are built in-process from the app factories (what ``/openapi.json`` serves)
and linted by the Redocly CLI pinned in tools/openapi-lint (``make install`` runs ``npm ci``
there; this test does it too when the package is missing). Rules turned off are listed, each
with its reason, in tools/openapi-lint/redocly.yaml.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest

from tests.conftest import REPO_ROOT

LINT_DIR = REPO_ROOT / "tools" / "openapi-lint"
QUIET_ENV = {"REDOCLY_TELEMETRY": "off", "REDOCLY_SUPPRESS_UPDATE_NOTICE": "true", "NO_COLOR": "1"}


@pytest.fixture(scope="module")
def npx() -> str:
    node, npm, npx = shutil.which("node"), shutil.which("npm"), shutil.which("npx")
    if not (node and npm and npx):
        pytest.skip("node/npm not installed: the OpenAPI documents are not linted here")
    if not (LINT_DIR / "node_modules" / ".bin" / "redocly").exists():
        subprocess.run(
            [npm, "ci", "--no-audit", "--no-fund", "--loglevel=error"],
            cwd=LINT_DIR,
            check=True,
            capture_output=True,
            timeout=600,
        )
    return npx


def _live_document(service: str) -> dict[str, Any]:
    if service == "planning":
        from api.planning_app import create_app
    else:
        from api.fitting_app import create_app
    return create_app().openapi()


@pytest.mark.parametrize("service", ["planning", "fitting"])
def test_openapi_document_is_lint_clean(
    service: str, npx: str, service_settings: None, tmp_path: Path
) -> None:
    path = tmp_path / f"{service}.json"
    path.write_text(json.dumps(_live_document(service)))
    proc = subprocess.run(
        [npx, "--no", "redocly", "lint", "--config", "redocly.yaml", "--format", "json", str(path)],
        cwd=LINT_DIR,
        env={**os.environ, **QUIET_ENV},
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert proc.stdout.strip(), proc.stderr
    report = json.loads(proc.stdout)
    problems = [
        f"{p['severity']} {p['ruleId']} at {p['location'][0].get('pointer')}: {p['message']}"
        for p in report["problems"]
    ]
    assert report["totals"]["errors"] == report["totals"]["warnings"] == 0, "\n".join(problems)
    assert proc.returncode == 0, proc.stderr


def test_lint_config_extends_recommended_and_gives_a_reason_per_disabled_rule() -> None:
    lines = (LINT_DIR / "redocly.yaml").read_text().splitlines()
    assert "  - recommended" in lines
    for i, line in enumerate(lines):
        if line.strip().endswith(": off"):
            assert lines[i - 1].strip().startswith("#") and len(lines[i - 1]) > 30, line
