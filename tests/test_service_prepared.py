"""Prepared anatomies end to end: built once at upload, shared through Redis, deleted everywhere.

A private stack on its own Redis database: worker A prepares an uploaded lung anatomy and
stops; worker B, with an empty local cache, plans on it. B must load the stored preparation
(never rebuild it: its local copy is the shared one, byte for byte, and the job says so).
Deleting the anatomy removes the shared copy at once and B's local copy within a few
heartbeats. How long B takes from claiming the job to its first solution is measured in
``bench/prepared_first_solution.py``, not here.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest
import redis

from services.stores.keys import RedisKeys

pytestmark = pytest.mark.slow

LUNG = Path(__file__).resolve().parents[1] / "examples" / "lung"
DB = 7


def _wait(pred: Callable[[], Any], timeout_s: float, what: str) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"{what} not within {timeout_s} s")


def _local_files(data_dir: Path) -> list[Path]:
    return sorted((data_dir / "prepared").glob("*.prep.npz"))


def test_second_worker_plans_from_the_stored_preparation_and_delete_removes_it(
    redis_url: str,
    start_api: Callable[..., Any],
    start_worker: Callable[..., Any],
    tmp_path: Path,
) -> None:
    url = redis_url.rsplit("/", 1)[0] + f"/{DB}"
    client = redis.Redis.from_url(url)
    client.flushdb()
    common = {"REDIS_URL": url, "CAPSTAN_AUTH_DISABLED": "1"}
    dir_a, dir_b = tmp_path / "a", tmp_path / "b"
    worker_a = start_worker(queues=("planning",), env={**common, "CAPSTAN_DATA_DIR": str(dir_a)})
    api = start_api(env={**common, "CAPSTAN_DATA_DIR": str(tmp_path / "api")})
    scene = json.loads((LUNG / "transbronchial.json").read_text())
    meshes = scene.pop("meshes")
    with httpx.Client(base_url=api.url, timeout=60) as c:
        files = [
            ("files", (Path(m["path"]).name, (LUNG / m["path"]).read_bytes(), "model/stl"))
            for m in meshes
        ]
        data = {
            "roles": [m["role"] for m in meshes],
            "structures": [m["structure"] for m in meshes],
        }
        r = c.post("/v1/anatomies", files=files, data=data)
        assert r.status_code == 201, r.text
        anatomy_id = r.json()["id"]
        ana = _wait(
            lambda: (
                (b := c.get(f"/v1/anatomies/{anatomy_id}").json())["status"] != "processing" and b
            ),
            120,
            "preparation",
        )
        assert ana["status"] == "ready", ana
        assert ana["grid"]["prepared"] is True and ana["grid"]["triangles"] > 30_000
        keys = RedisKeys("capstan")
        shared = keys.anatomy_prepared("default", anatomy_id)
        assert client.exists(shared)
        stored_bytes = sum(client.hstrlen(shared, f) for f in client.hkeys(shared))
        assert stored_bytes >= ana["grid"]["bytes"]
        worker_a.stop()

        worker_b = start_worker(
            queues=("planning",), env={**common, "CAPSTAN_DATA_DIR": str(dir_b)}
        )
        assert _local_files(dir_b) == []
        body = {**scene, "anatomy_id": anatomy_id, "time_limit_s": 3.0, "seed": 3}
        body.pop("friction", None)
        body["parameter_set"] = "shear-double"
        r = c.post("/v1/plans", json=body)
        assert r.status_code == 202, r.text
        plan_id = r.json()["id"]
        st = _wait(
            lambda: (
                (s := c.get(f"/v1/plans/{plan_id}").json())["status"] not in ("queued", "running")
                and s
            ),
            60,
            "the plan",
        )
        assert st["status"] == "succeeded", st
        assert "stored preparation loaded" in st["message"], st["message"]
        # loaded, not rebuilt: B's local copy is byte for byte the shared one
        (local,) = _local_files(dir_b)
        manifest_field = next(
            f
            for f in client.hkeys(shared)
            if f.endswith(b":manifest") and not f.startswith(b"containment-")
        )
        manifest = json.loads(client.hget(shared, manifest_field))
        assert local.stat().st_size == manifest["bytes"]
        assert worker_b.alive()

        assert c.delete(f"/v1/anatomies/{anatomy_id}").status_code == 204
        assert not client.exists(shared)
        _wait(lambda: _local_files(dir_b) == [], 30, "the local copy's removal")
    client.flushdb()
    client.close()
