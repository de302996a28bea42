"""Messages quote coordinates as plain numbers, ``(30.19, 1.5, 2.25)``, in the CLI and over
HTTP: never a numpy repr such as ``np.float64(30.19)``."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from api.problems import PROBLEM_BASE

ROOT = Path(__file__).resolve().parents[1]


def _scene(**changes: Any) -> dict[str, Any]:
    scene: dict[str, Any] = {
        "workspace": {"min_mm": [0, 0, 0], "max_mm": [60, 60, 100]},
        "spheres": [{"center_mm": [30.19, 1.5, 2], "radius_mm": 1.0, "name": "nodule"}],
        "target": {"position_mm": [30, 30, 92]},
        "insertion": {"position_mm": [30, 30, 4]},
        "objective": "length",
        "time_limit_s": 1.0,
    }
    scene.update(changes)
    return scene


BAD_SCENES = {
    "target in a sphere": (
        _scene(target={"position_mm": [30.19, 1.5, 2.25]}),
        "target (30.19, 1.5, 2.25) is inside nodule",
    ),
    "no usable entry": (
        _scene(insertion={"position_mm": [30.19, 1.5, 2.25], "candidates_mm": [[-5, 1.5, 0]]}),
        "entry (30.19, 1.5, 2.25) is inside or too close to nodule; "
        "entry (-5, 1.5, 0) lies outside the workspace",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_SCENES))
def test_http_refusal_quotes_plain_numbers(
    case: str, service_settings: None, tenant: str, api_key: Callable[..., str]
) -> None:
    from api.planning_app import create_app

    body, expected = BAD_SCENES[case]
    with TestClient(create_app()) as client:
        r = client.post(
            "/v1/plans", json=body, headers={"Authorization": "Bearer " + api_key(tenant)}
        )
    assert r.status_code == 422, r.text
    problem = r.json()
    assert problem["type"] == PROBLEM_BASE + "invalid-problem"
    assert "np." not in r.text
    assert expected in problem["detail"], problem["detail"]


@pytest.mark.parametrize("case", sorted(BAD_SCENES))
def test_cli_refusal_quotes_plain_numbers(case: str, tmp_path: Path) -> None:
    body, expected = BAD_SCENES[case]
    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps(body))
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli.main", "plan", str(scene), "--quiet"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode != 0, proc.stdout
    assert "np." not in proc.stderr + proc.stdout
    assert expected in proc.stderr, proc.stderr
