"""No patient data in logs: every service runs at DEBUG while a marker string travels through
every place a client can put free text (mesh file header, file name, structure and anatomy
names, OBJ comments/object names, sphere names, dataset/fit/parameter-set notes, deprecation
reasons, query strings, the Idempotency-Key), through both the accepted and the refused paths.
The marker must appear in no log line of the two APIs or of the worker, nor in the audit
trail, while it does reach the stored data (so the test would see it if it leaked). API log
lines are JSON with the request id the client got back.
"""

from __future__ import annotations

import io
import json
import os
import re
import subprocess
import sys
from collections.abc import AsyncIterator, Callable, Iterator

import httpx
import pytest
import redis
import trimesh
from fastapi import APIRouter, FastAPI
from fastapi.responses import StreamingResponse

from api.app_factory import create_service_app
from schemas.fitting import DatasetIn, run_from_domain
from services.fitting.synthetic import SynthConfig, simulate_dataset
from services.forcemodel.presets import get_preset
from services.stores.embedded import EmbeddedRedis
from services.stores.keys import get_keys
from tests.badinput.support import bearer, make_key, sphere_scene, wait_for
from tests.conftest import REPO_ROOT, ServiceProc, wait_worker

pytestmark = pytest.mark.slow

MARKER = "Zq7PatientMarker"  # mixed case: also caught if something lower-cases it
SCOPES = "plans:read,plans:write,anatomies:write,models:read,models:write"


def _leaks(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if MARKER.lower() in ln.lower()]


def _binary_stl_with_header(mesh: trimesh.Trimesh, header: bytes) -> bytes:
    buf = io.BytesIO()
    mesh.export(buf, file_type="stl")
    data = buf.getvalue()
    return header.ljust(80, b" ")[:80] + data[80:]


@pytest.fixture(scope="module")
def debug_stack(
    tmp_path_factory: pytest.TempPathFactory,
    start_api: Callable[..., ServiceProc],
    service_env: dict[str, str],
    _procs: list[ServiceProc],
) -> Iterator[tuple[str, ServiceProc, ServiceProc, ServiceProc]]:
    tmp = tmp_path_factory.mktemp("logs")
    server = EmbeddedRedis(tmp / "redis")
    server.start()
    env = {"REDIS_URL": server.url, "CAPSTAN_LOG_LEVEL": "debug"}
    planning = start_api("api.planning_app:create_app", env=env)
    fitting = start_api("api.fitting_app:create_app", env=env)
    log = tmp / "worker.log"
    with log.open("wb") as fh:
        proc = subprocess.Popen(
            [sys.executable, "-m", "celery", "-A", "worker.celery_app", "worker",
             "-Q", "planning,fitting", "-c", "1", "-n", f"logs-{os.getpid()}@%h",
             "--without-gossip", "--without-mingle", "-l", "debug"],
            env={**service_env, **env}, cwd=REPO_ROOT, stdout=fh, stderr=subprocess.STDOUT,
            start_new_session=True,
        )  # fmt: skip
    worker = ServiceProc(proc, log, name="debug-worker")
    _procs.append(worker)
    wait_worker(server.url, worker, ("planning", "fitting"), 180, set())
    yield server.url, planning, fitting, worker
    worker.stop()
    planning.stop()
    fitting.stop()
    server.stop()


def test_no_patient_data_in_any_log(
    debug_stack: tuple[str, ServiceProc, ServiceProc, ServiceProc],
) -> None:
    redis_url, planning, fitting, worker = debug_stack
    auth = bearer(make_key(redis_url, "logs", SCOPES))
    box = trimesh.creation.box(extents=(8, 8, 8))
    box.apply_translation((42, 22, 30))
    stl = _binary_stl_with_header(box, f"Patient {MARKER} DOB 1970-01-01 MRN 123".encode())
    obj = f"# exported for {MARKER}\no {MARKER}\n".encode()
    buf = io.BytesIO()
    ball = trimesh.creation.icosphere(subdivisions=2, radius=3)
    ball.apply_translation((18, 40, 60))
    ball.export(buf, file_type="obj")
    obj += buf.getvalue()
    with httpx.Client(base_url=planning.url, timeout=30) as c:
        r = c.post(
            "/v1/anatomies",
            files=[
                ("files", (f"{MARKER}_ct.stl", stl, "application/octet-stream")),
                ("files", (f"{MARKER}.obj", obj, "application/octet-stream")),
            ],
            data={
                "roles": ["obstacle", "obstacle"],
                "structures": [f"tumour-{MARKER}", f"vessel {MARKER}"],
                "name": f"Jane Doe {MARKER}",
            },
            headers=auth,
        )
        assert r.status_code == 201, r.text
        upload_request_id = r.headers["x-request-id"]
        anatomy_id = r.json()["id"]
        wait_for(
            lambda: (
                c.get(f"/v1/anatomies/{anatomy_id}", headers=auth).json()["status"] != "processing"
            ),
            60,
            "anatomy preparation",
        )
        ana = c.get(f"/v1/anatomies/{anatomy_id}", headers=auth).json()
        assert ana["status"] == "ready", ana
        assert MARKER in ana["name"] and MARKER in json.dumps(ana["structures"])  # stored
        # refused uploads whose header, name and structure carry the marker
        for fname, data, status in [
            (f"{MARKER}.stl", f"solid {MARKER}\n facet normal 0 0 1\n".encode(), 422),
            (f"{MARKER}.ply", f"ply\ncomment {MARKER}\nformat ascii 1.0\n".encode(), 422),
            (f"{MARKER}.txt", b"whatever", 415),
        ]:
            r = c.post(
                "/v1/anatomies",
                files=[("files", (fname, data, "application/octet-stream"))],
                data={"roles": ["obstacle"], "structures": [MARKER]},
                headers=auth,
            )
            assert r.status_code == status, r.text
        # a plan against the anatomy, with named spheres and an idempotency key
        scene = sphere_scene("length", time_limit_s=1.0, anatomy_id=anatomy_id)
        scene["spheres"][0]["name"] = f"nodule of {MARKER}"
        r = c.post("/v1/plans", json=scene, headers={**auth, "Idempotency-Key": MARKER})
        assert r.status_code == 202, r.text
        plan_id = r.json()["id"]
        plan_request_id = r.headers["x-request-id"]
        # refused plans echo the marker back to the client (that is fine) but not to logs
        bad = sphere_scene("length", time_limit_s=1.0)
        bad["spheres"][0]["name"] = MARKER
        bad["target"]["position_mm"] = bad["spheres"][0]["center_mm"]
        r = c.post("/v1/plans", json=bad, headers=auth)
        assert r.status_code == 422, r.text
        r = c.post("/v1/plans", json={**scene, MARKER: 1}, headers=auth)
        assert r.status_code == 422
        r = c.get("/v1/plans", params={"after": MARKER}, headers=auth)
        assert r.status_code == 422
        r = c.get(f"/v1/anatomies/{anatomy_id}/meshes/tumour-{MARKER}", headers=auth)
        assert r.status_code == 200
        wait_for(
            lambda: (
                c.get(f"/v1/plans/{plan_id}", headers=auth).json()["status"]
                not in ("queued", "running")
            ),
            60,
            "the plan to finish",
        )
        assert c.get(f"/v1/plans/{plan_id}", headers=auth).json()["status"] == "succeeded"

    runs = simulate_dataset(SynthConfig(n_runs=3, seed=4, model=get_preset("force-single")))
    ds = DatasetIn(
        name=f"runs of {MARKER}",
        description=f"liver of {MARKER}",
        runs=[run_from_domain(x) for x in runs],
    ).model_dump(mode="json", exclude_none=True)
    with httpx.Client(base_url=fitting.url, timeout=30) as c:
        r = c.post("/v1/datasets", json=ds, headers=auth)
        assert r.status_code == 201, r.text
        dataset_id = r.json()["id"]
        r = c.post(
            "/v1/fits",
            json={
                "dataset_id": dataset_id,
                "method": "force-single",
                "parameter_set_name": "logs-fit",
                "note": f"fit for {MARKER}",
                "time_limit_s": 10,
            },
            headers=auth,
        )
        assert r.status_code == 202, r.text
        fit_id = r.json()["id"]
        fit_request_id = r.headers["x-request-id"]
        fit = wait_for(
            lambda: (
                (j := c.get(f"/v1/fits/{fit_id}", headers=auth).json())["status"]
                not in ("queued", "running")
                and j
            ),
            90,
            "the fit to finish",
        )
        assert fit["status"] == "succeeded", fit
        pset_id = fit["parameter_set_id"]
        r = c.post(
            f"/v1/parameter-sets/{pset_id}/deprecate",
            json={"reason": f"wrong patient {MARKER}"},
            headers=auth,
        )
        assert r.status_code == 200 and MARKER in r.text  # stored, returned to the client
        bad_ds = {**ds, "name": 5, "notes": MARKER}
        assert c.post("/v1/datasets", json=bad_ds, headers=auth).status_code == 422

    worker.stop()  # flush its output
    outputs = {
        "planning API": planning.output(),
        "fitting API": fitting.output(),
        "worker": worker.output(),
    }
    for name, text in outputs.items():
        assert not _leaks(text), f"{name} logged patient data: {_leaks(text)[:3]}"
    assert len(outputs["worker"].splitlines()) > 50  # DEBUG really was on
    client = redis.Redis.from_url(redis_url, decode_responses=True)
    trail = json.dumps(client.xrange(get_keys().audit()))
    client.close()
    assert not _leaks(trail) and anatomy_id in trail
    assert f'"action": "parameter_set.create", "resource": "{pset_id}"' in trail  # by the worker

    # structured: the API's lines are JSON objects carrying the client's request id
    lines = [json.loads(ln) for ln in outputs["planning API"].splitlines() if ln.startswith("{")]
    access = [ln for ln in lines if ln.get("event") == "request"]
    assert len(access) >= 10
    assert all("request_id" in ln and "route" in ln and "status" in ln for ln in access)
    upload = [ln for ln in access if ln["request_id"] == upload_request_id]
    assert upload and upload[0]["route"] == "/v1/anatomies" and upload[0]["status"] == 201
    assert not [ln for ln in outputs["planning API"].splitlines() if "Traceback" in ln]

    # one log stream: every line of the worker (Celery's own included) is a JSON object, and
    # each job's lines carry the job's id, its tenant and the id of the request that sent it
    stream = _without_celery_notices(outputs["worker"])
    worker_lines = [json.loads(ln) for ln in stream.splitlines() if ln.strip()]
    assert all(isinstance(ln, dict) and "event" in ln for ln in worker_lines)
    assert {ln.get("logger", "").split(".")[0] for ln in worker_lines} >= {"celery", "capstan"}
    assert any(ln["event"].startswith("worker shutting down") for ln in worker_lines)
    for field, job_id, request_id in (
        ("plan_id", plan_id, plan_request_id),
        ("anatomy_id", anatomy_id, upload_request_id),
        ("fit_id", fit_id, fit_request_id),
    ):
        job_lines = [ln for ln in worker_lines if ln.get(field) == job_id]
        assert any("ended" in ln["event"] for ln in job_lines), (field, job_lines)
        for ln in job_lines:
            assert (ln.get("request_id"), ln.get("tenant")) == (request_id, "logs"), ln


_ROOT_WARNING = re.compile(
    r"^\S+platforms\.py:\d+: SecurityWarning: You're running the worker with superuser "
    r"privileges.*?^\s+_warn_or_raise_security_error\(.*?$\n?",
    re.MULTILINE | re.DOTALL,
)


_SHUTDOWN_NOTICE = re.compile(r"^worker: (Warm|Cold) shutdown \(MainProcess\)$\n?", re.MULTILINE)


def _without_celery_notices(text: str) -> str:
    """The two things Celery writes to the terminal itself, outside logging: its warning that
    it runs as root (the tests do, the image does not), raised before it sets up any logging,
    and the one-line shutdown notice its signal handler writes (the worker logs the same as
    JSON)."""
    if os.geteuid() == 0:
        text = _ROOT_WARNING.sub("", text, count=1)
    return _SHUTDOWN_NOTICE.sub("", text, count=1)


def create_failing_app() -> FastAPI:
    """A service app (the real factory) with one route that fails after its response started:
    the request-id layer cannot answer a problem any more, so uvicorn logs the exception."""
    router = APIRouter()

    @router.get("/v1/fails-mid-stream")
    async def fails_mid_stream() -> StreamingResponse:
        async def body() -> AsyncIterator[bytes]:
            yield b"{"
            raise RuntimeError(f"could not process {MARKER}")

        return StreamingResponse(body(), media_type="application/json")

    return create_service_app(title="t", description="d", version="0", routers=[router], queues=())


def test_uvicorn_exception_log_is_redacted(start_api: Callable[..., ServiceProc]) -> None:
    api = start_api("tests.test_security_logs:create_failing_app")
    with httpx.Client(base_url=api.url, timeout=10) as c:
        with pytest.raises(httpx.HTTPError):
            c.get("/v1/fails-mid-stream").read()
        assert c.get("/healthz").status_code == 200
    wait_for(lambda: "Exception in ASGI application" in api.output(), 10, "uvicorn's log line")
    out = api.output()
    assert not _leaks(out), _leaks(out)
    lines = [json.loads(ln) for ln in out.splitlines() if "Exception in ASGI" in ln]
    assert lines and "RuntimeError (message withheld)" in lines[0]["exception"]
    assert "Traceback" not in out
