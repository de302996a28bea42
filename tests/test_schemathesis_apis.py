"""schemathesis against the OpenAPI documents of both services (real uvicorn, private Redis).

Runs the schemathesis CLI (examples, coverage and fuzzing phases, positive and negative data)
with a valid admin API key and checks: no 5xx, documented status codes, content types and
headers, and every response body valid against its documented schema. Real objects (a
finished plan with solutions, a ready anatomy, a dataset, a succeeded fit with its parameter
set, an alias) are passed as path parameters so the 200 responses carrying real data are
validated too. A worker prepares them and is stopped before fuzzing, so fuzzed plans and fits
stay queued instead of loading the machine. Bounded: a fixed seed and a small
``--max-examples``.
"""

from __future__ import annotations

import io
import subprocess
import sys
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from xml.etree import ElementTree

import httpx
import pytest
import trimesh

from schemas.fitting import DatasetIn, run_from_domain
from services.fitting.synthetic import SynthConfig, simulate_dataset
from services.forcemodel.presets import get_preset
from services.stores.embedded import EmbeddedRedis
from tests.badinput.support import bearer, make_key, sphere_scene, wait_for

pytestmark = pytest.mark.slow

MAX_EXAMPLES = 12
SEED = 20240611
CHECKS = ",".join(
    [
        "not_a_server_error",
        "status_code_conformance",
        "content_type_conformance",
        "response_headers_conformance",
        "response_schema_conformance",
    ]
)
SCOPES = "plans:read,plans:write,anatomies:write,models:read,models:write,admin"


@dataclass
class Fuzzed:
    urls: dict[str, str]
    token: str
    params: dict[str, str] = field(default_factory=dict)
    tmp: Path = Path()


@pytest.fixture(scope="module")
def fuzzed(
    tmp_path_factory: pytest.TempPathFactory,
    start_api: Callable[..., Any],
    start_worker: Callable[..., Any],
) -> Iterator[Fuzzed]:
    tmp = tmp_path_factory.mktemp("schemathesis")
    server = EmbeddedRedis(tmp / "redis")
    server.start()
    env = {"REDIS_URL": server.url, "CAPSTAN_RATE_LIMIT_PER_MINUTE": "0"}
    planning = start_api("api.planning_app:create_app", env=env)
    fitting = start_api("api.fitting_app:create_app", env=env)
    worker = start_worker(queues=("planning", "fitting"), env=env)
    f = Fuzzed({"planning": planning.url, "fitting": fitting.url}, make_key(server.url, "fuzz",
               SCOPES), tmp=tmp)  # fmt: skip
    auth = bearer(f.token)
    with httpx.Client(base_url=planning.url, timeout=30) as c:
        box = trimesh.creation.box(extents=(8, 8, 8))
        box.apply_translation((42, 22, 30))
        buf = io.BytesIO()
        box.export(buf, file_type="stl")
        r = c.post(
            "/v1/anatomies",
            files=[("files", ("vessel.stl", buf.getvalue(), "application/octet-stream"))],
            data={"roles": ["obstacle"], "structures": ["vessel"]},
            headers=auth,
        )
        assert r.status_code == 201, r.text
        anatomy_id = r.json()["id"]
        wait_for(
            lambda: c.get(f"/v1/anatomies/{anatomy_id}", headers=auth).json()["status"] == "ready",
            60,
            "anatomy ready",
        )
        body = sphere_scene("force", time_limit_s=3.0, anatomy_id=anatomy_id)
        plan_id = c.post("/v1/plans", json=body, headers=auth).json()["id"]
        plan = wait_for(
            lambda: (
                (j := c.get(f"/v1/plans/{plan_id}", headers=auth).json())["status"]
                not in ("queued", "running")
                and j
            ),
            60,
            "plan finished",
        )
        assert plan["status"] == "succeeded" and plan["solution_count"] >= 1, plan
    runs = simulate_dataset(SynthConfig(n_runs=3, seed=5, model=get_preset("force-single")))
    ds = DatasetIn(name="fuzz", runs=[run_from_domain(x) for x in runs]).model_dump(
        mode="json", exclude_none=True
    )
    with httpx.Client(base_url=fitting.url, timeout=30) as c:
        dataset_id = c.post("/v1/datasets", json=ds, headers=auth).json()["id"]
        fit = {
            "dataset_id": dataset_id,
            "method": "force-single",
            "parameter_set_name": "fuzz-fit",
            "time_limit_s": 20,
        }
        fit_id = c.post("/v1/fits", json=fit, headers=auth).json()["id"]
        done = wait_for(
            lambda: (
                (j := c.get(f"/v1/fits/{fit_id}", headers=auth).json())["status"]
                not in ("queued", "running")
                and j
            ),
            90,
            "fit finished",
        )
        assert done["status"] == "succeeded", done
        pset_id = done["parameter_set_id"]
        r = c.put(
            "/v1/aliases/fuzz-alias",
            json={"target": pset_id},
            headers={**auth, "If-None-Match": "*"},
        )
        assert r.status_code in (200, 201), r.text
    worker.stop()  # from here on, submitted jobs stay queued
    f.params = {
        "plan_id": plan_id,
        "anatomy_id": anatomy_id,
        "structure": "vessel",
        "dataset_id": dataset_id,
        "fit_id": fit_id,
        "pset_id": pset_id,
        "name": "fuzz-fit",
        "version": "1",
        "alias": "fuzz-alias",
    }
    yield f
    planning.stop()
    fitting.stop()
    server.stop()


def _report_problems(report_dir: Path) -> tuple[list[str], list[str]]:
    """From schemathesis' JUnit report: (every failed check and every error that is not an
    internal error of schemathesis' own case generation, the operations with such internal
    errors). An internal error is a traceback that ends inside the schemathesis package
    without any request having failed; network errors and timeouts count as failures."""
    failures: list[str] = []
    tool_errors: list[str] = []
    for xml in sorted(report_dir.glob("*.xml")):
        for case in ElementTree.parse(xml).iter("testcase"):
            name = case.get("name", "?")
            for problem in case:
                body = f"{problem.get('message', '')}\n{problem.text or ''}"
                if problem.tag == "failure":
                    failures.append(f"{name}: {body}")
                elif problem.tag == "error":
                    internal = "site-packages/schemathesis/" in body and not any(
                        w in body for w in ("ConnectionError", "Timeout", "RemoteDisconnected")
                    )
                    (tool_errors if internal else failures).append(
                        name if internal else f"{name}: {body}"
                    )
    return failures, tool_errors


def _config(f: Fuzzed, service: str) -> Path:
    """Path parameters of real objects (half the generated cases use them)."""
    lines = ["[parameters]"] + [f'"path.{k}" = "{v}"' for k, v in f.params.items()]
    path = f.tmp / f"{service}.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize("service", ["planning", "fitting"])
def test_schemathesis_finds_no_5xx_and_no_schema_violation(fuzzed: Fuzzed, service: str) -> None:
    url = fuzzed.urls[service]
    report = fuzzed.tmp / f"{service}-report"
    cmd = [
        str(Path(sys.executable).with_name("schemathesis")),
        "--config-file",
        str(_config(fuzzed, service)),
        "--no-color",
        "run",
        f"{url}/openapi.json",
        "--header",
        f"Authorization: Bearer {fuzzed.token}",
        "--checks",
        CHECKS,
        "--phases",
        "examples,coverage,fuzzing",
        "--max-examples",
        str(MAX_EXAMPLES),
        "--seed",
        str(SEED),
        "--no-shrink",
        "--workers",
        "2",
        "--request-timeout",
        "20",
        # readiness answers 503 on purpose here (the worker was stopped)
        "--exclude-path",
        "/readyz",
        "--report",
        "junit",
        "--report-dir",
        str(report),
    ]
    # cwd: schemathesis keeps a probe cache in ./.schemathesis
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=fuzzed.tmp)
    text = out.stdout + out.stderr
    if out.returncode != 0:
        failures, tool_errors = _report_problems(report)
        assert not failures, "\n\n".join(failures)[-12000:] or text[-12000:]
        # schemathesis crashing in its own case generation says nothing about the service;
        # it must stay rare (one operation's coverage cases), and anything else fails
        assert tool_errors and len(tool_errors) <= 1, text[-12000:]
        warnings.warn(f"schemathesis failed internally on: {tool_errors}", stacklevel=1)
    assert "passed" in text and "generated" in text, text[-3000:]
    tested = httpx.get(f"{url}/openapi.json").json()["paths"]
    n_ops = sum(len(ops) for path, ops in tested.items() if path != "/readyz")
    assert f"Tested: {n_ops}" in text, text[-3000:]
