"""A Python client generated from the planning service's live OpenAPI document works.

openapi-python-client (pinned in tools/openapi-client/requirements.lock, in its own venv: see
tools/openapi-client/README.md) writes the client into tmp_path; the test imports it from
there and runs the integrator's path with it against the session's shared stack: upload an
anatomy, wait until it is ready, submit a plan against it, read the event stream to the end,
fetch the best solution. What the generated models parse is compared with what the raw HTTP
answers, so a schema that does not describe the responses fails here.
"""

from __future__ import annotations

import importlib
import io
import json
import os
import re
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import httpx
import pytest
import trimesh

from tests.conftest import REPO_ROOT

pytestmark = pytest.mark.slow

TOOL_DIR = REPO_ROOT / "tools" / "openapi-client"
TOOL_BIN = TOOL_DIR / ".venv" / "bin"
PACKAGE = "capstan_planning_client"


def _generator() -> Path:
    """The generator's venv, built from its lock file when missing (make install builds it)."""
    exe = TOOL_BIN / "openapi-python-client"
    if not exe.exists():
        subprocess.run([sys.executable, "-m", "venv", str(TOOL_DIR / ".venv")], check=True)
        subprocess.run(
            [
                str(TOOL_BIN / "pip"),
                "install",
                "--quiet",
                "-r",
                str(TOOL_DIR / "requirements.lock"),
            ],
            check=True,
            timeout=900,
        )
    return exe


@pytest.fixture
def generated(
    service_settings: None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> Iterator[ModuleType]:
    from api.planning_app import create_app

    doc = tmp_path / "planning.json"
    doc.write_text(json.dumps(create_app().openapi()))
    proc = subprocess.run(
        [
            str(_generator()), "generate", "--path", str(doc), "--meta", "none",
            "--output-path", str(tmp_path / PACKAGE),
        ],
        env={**os.environ, "PATH": f"{TOOL_BIN}{os.pathsep}{os.environ['PATH']}"},
        capture_output=True,
        text=True,
        timeout=300,
    )  # fmt: skip
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out
    # The generator goes on past parts of a document it cannot express; none may be skipped.
    assert "Warning" not in out and "Skipping" not in out, out
    monkeypatch.syspath_prepend(str(tmp_path))
    yield importlib.import_module(PACKAGE)
    for name in [m for m in sys.modules if m == PACKAGE or m.startswith(PACKAGE + ".")]:
        del sys.modules[name]


def _module(name: str) -> Any:
    return importlib.import_module(f"{PACKAGE}.{name}")


def _sphere_stl(center: tuple[float, float, float], radius: float) -> bytes:
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    mesh.apply_translation(center)
    buf = io.BytesIO()
    mesh.export(buf, file_type="stl")
    return buf.getvalue()


def _until(check: Callable[[], Any], timeout_s: float = 60.0) -> Any:
    deadline = time.monotonic() + timeout_s
    while not (value := check()):
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.1)
    return value


def _sse_frames(text: str) -> list[dict[str, str]]:
    frames = []
    for block in text.split("\n\n"):
        fields = dict(
            (name, value.removeprefix(" "))
            for name, _, value in (ln.partition(":") for ln in block.splitlines())
            if name
        )
        if "data" in fields:
            frames.append(fields)
    return frames


def _roles_item(models: Any) -> Any:
    """The generated enum of an anatomy upload's roles (its name follows the schema's shape:
    ``...RolesItem`` for a list, ``...RolesType0Item`` for an optional one)."""
    found = [
        getattr(models, n) for n in dir(models) if re.fullmatch(r"BodyCreateAnatomyRoles\w*Item", n)
    ]
    assert len(found) == 1, [n for n in dir(models) if n.startswith("BodyCreateAnatomy")]
    return found[0]


def test_generated_client_uploads_plans_streams_and_reads_the_best(
    generated: ModuleType, planning_service: Any, tenant: str, api_key: Callable[..., str]
) -> None:
    key = api_key(tenant)
    url = planning_service.api.url
    client = generated.AuthenticatedClient(base_url=url, token=key, timeout=httpx.Timeout(30.0))
    types = _module("types")
    models = _module("models")

    body = models.BodyCreateAnatomy(
        files=[
            types.File(payload=io.BytesIO(_sphere_stl((23, 20, 30), 4.0)), file_name="vessel.stl")
        ],
        roles=[_roles_item(models)("obstacle")],
        structures=["vessel"],
    )
    created = _module("api.anatomies.create_anatomy").sync_detailed(client=client, body=body)
    assert created.status_code == 201, created.content
    anatomy = created.parsed
    assert isinstance(anatomy, models.AnatomyOut), created.parsed
    assert [s.name for s in anatomy.structures] == ["vessel"]
    get_anatomy = _module("api.anatomies.get_anatomy")
    ready = _until(
        lambda: (
            (a := get_anatomy.sync(anatomy.id, client=client)).status.value != "processing" and a
        )
    )
    assert ready.status.value == "ready"

    request = models.PlanRequest.from_dict(
        {
            "workspace": {"min_mm": [0, 0, 0], "max_mm": [40, 40, 60]},
            "target": {"position_mm": [20, 20, 55], "approach_direction": [0, 0, 1]},
            "insertion": {"position_mm": [20, 20, 2], "max_angle_deg": 40},
            "objective": "force",
            "parameter_set": "default",
            "anatomy_id": anatomy.id,
            "time_limit_s": 2.0,
            "seed": 1,
        }
    )
    submitted = _module("api.plans.submit_plan").sync_detailed(client=client, body=request)
    assert submitted.status_code == 202, submitted.content
    plan = submitted.parsed
    assert isinstance(plan, models.PlanOut)
    assert plan.status.value == "queued" and plan.anatomy_id == anatomy.id
    assert submitted.headers["location"] == f"/v1/plans/{plan.id}"

    stream = _module("api.plans.stream_plan_events").sync_detailed(plan.id, client=client)
    assert stream.status_code == 200
    frames = _sse_frames(stream.content.decode())
    final = json.loads(frames[-1]["data"])
    assert frames[-1]["event"] == "status" and final["final"] is True
    assert final["status"] == "succeeded", final
    solutions = [json.loads(f["data"]) for f in frames if f["event"] == "solution"]
    assert solutions, [f["event"] for f in frames]

    best = _module("api.plans.get_best_solution").sync(plan.id, client=client)
    assert isinstance(best, models.Solution)
    raw = httpx.get(
        f"{url}/v1/plans/{plan.id}/solutions/best", headers={"Authorization": f"Bearer {key}"}
    ).json()
    # the generated model reads every field of the answer and writes it back unchanged
    assert best.to_dict() == raw
    assert raw == solutions[-1]
    finished = _module("api.plans.get_plan").sync(plan.id, client=client)
    assert finished.status.value == "succeeded" and finished.done is True
    assert finished.solution_count == len(solutions)

    missing = _module("api.plans.get_plan").sync_detailed(
        "pln_000000000000000000000000", client=client
    )
    assert missing.status_code == 404 and isinstance(missing.parsed, models.Problem)
