"""Leases that compiled work cannot starve, and duplicate deliveries that change nothing.

A job's lease is renewed by a Python thread beside the planning work; while a numba kernel
holds the GIL that thread cannot run, the lease lapses and the reaper sends a job that is
still running. Every kernel is therefore compiled ``nogil=True`` (checked over all of them),
a renewal thread is shown to keep its pace while a real distance grid is built, and a second
delivery of a job under a live lease is a no-op in the real store (real Redis) unless the
lease's holder is a process on this host that is gone (a prefork child killed mid-job).
"""

from __future__ import annotations

import importlib
import itertools
import pkgutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import pytest
import redis
import trimesh
from numba.core.registry import CPUDispatcher

import services
from schemas.planning import PlanningProblem
from services.anatomy.ingest import Anatomy, load_mesh
from services.anatomy.prepared import PreparationParameters, prepare_anatomy
from services.stores.keys import get_keys, new_id
from services.stores.leases import holder_id, lapsed_here
from services.stores.plans import PlanStore
from tests.badinput.support import sphere_scene

TENANT = "lease-tenant"


def _kernels() -> Iterator[tuple[str, CPUDispatcher]]:
    for info in pkgutil.walk_packages(services.__path__, "services."):
        if info.name.startswith(("services.cli", "services.plots")):
            continue
        module = importlib.import_module(info.name)
        for name, value in vars(module).items():
            if isinstance(value, CPUDispatcher) and value.__module__ == info.name:
                yield f"{info.name}.{name}", value


def test_every_compiled_kernel_releases_the_gil() -> None:
    kernels = dict(_kernels())
    assert len(kernels) > 40  # the planner's, the anatomy's and the force model's
    holding = sorted(name for name, k in kernels.items() if not k.targetoptions.get("nogil"))
    assert holding == []


def _stl(mesh: trimesh.Trimesh) -> bytes:
    data = mesh.export(file_type="stl")
    assert isinstance(data, bytes)
    return data


def test_a_renewal_thread_keeps_its_pace_while_a_distance_grid_is_built() -> None:
    def anatomy(subdivisions: int) -> Anatomy:
        ball = trimesh.creation.icosphere(subdivisions=subdivisions, radius=20.0)
        box = trimesh.creation.box(extents=(80.0, 80.0, 80.0))
        return Anatomy.from_structures(
            [
                load_mesh(
                    _stl(ball), "v.stl", role="obstacle", structure="v", max_triangles=200_000
                ),
                load_mesh(
                    _stl(box), "b.stl", role="boundary", structure="b", max_triangles=200_000
                ),
            ]
        )

    params = PreparationParameters(grid_nodes=3_000_000, band_mm=4.0)
    prepare_anatomy(anatomy(1), PreparationParameters(grid_nodes=20_000))  # compiled, not timed
    big = anatomy(6)  # 81,920 triangles
    ticks: list[float] = []
    stop = threading.Event()

    def renew() -> None:
        while not stop.wait(0.02):
            ticks.append(time.monotonic())

    thread = threading.Thread(target=renew, daemon=True)
    thread.start()
    t0 = time.monotonic()
    prepare_anatomy(big, params)
    built_s = time.monotonic() - t0
    stop.set()
    thread.join()
    assert built_s > 1.0  # long enough that a held GIL would show
    gaps = [b - a for a, b in itertools.pairwise(ticks)]
    assert len(ticks) > 0.5 * built_s / 0.02
    assert max(gaps) < 0.5, f"renewal thread stalled {max(gaps):.2f} s during the build"


@pytest.fixture
def running_plan(redis_url: str) -> Iterator[tuple[PlanStore, redis.Redis, str]]:
    client = redis.Redis.from_url(redis_url, decode_responses=True)
    store = PlanStore(client)
    problem = PlanningProblem.model_validate(sphere_scene("length", time_limit_s=0.5))
    plan_id = new_id("plan")
    store.submit(
        TENANT, plan_id, problem_json=problem.model_dump_json(), objective="length",
        time_limit_s=0.5, body_sha256="x", anatomy_id=None, parameter_set=None, max_active=100,
        idempotency_key_sha256=None, idempotency_ttl_s=60,
    )  # fmt: skip
    store.mark_enqueued(TENANT, plan_id)
    yield store, client, plan_id
    client.close()


def _job(client: redis.Redis, plan_id: str) -> dict[str, str]:
    return client.hgetall(get_keys().plan(TENANT, plan_id))  # type: ignore[return-value]


def test_a_second_delivery_under_a_live_lease_changes_nothing(
    running_plan: tuple[PlanStore, redis.Redis, str],
) -> None:
    store, client, plan_id = running_plan
    first = store.start(TENANT, plan_id, None, "w1@a", 3, lease_s=30.0)
    assert first.outcome == "run" and first.attempt == 1
    before = _job(client, plan_id)
    lease = client.get(get_keys().plan_lease(TENANT, plan_id))
    assert lease == f"1 {holder_id()}"
    for _ in range(3):
        assert store.start(TENANT, plan_id, None, "w2@b", 3, lease_s=30.0).outcome == "leased"
    after = _job(client, plan_id)
    assert after == before  # no crash counted, no new attempt, same worker
    assert after.get("crashes", "0") == "0" and after["attempt"] == "1"


def test_a_lapsed_lease_or_a_dead_holder_here_is_taken_over_as_a_worker_loss(
    running_plan: tuple[PlanStore, redis.Redis, str],
) -> None:
    store, client, plan_id = running_plan
    key = get_keys().plan_lease(TENANT, plan_id)
    assert store.start(TENANT, plan_id, None, "w1@a", 3, lease_s=30.0).outcome == "run"
    # the holder was a process on this host that has exited (a killed prefork child)
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip
    host = holder_id().rpartition(":")[0]
    client.set(key, f"1 {host}:{gone}", px=30_000)
    assert lapsed_here(client.get(key))  # type: ignore[arg-type]
    second = store.start(TENANT, plan_id, None, "w1@a", 3, lease_s=30.0)
    assert second.outcome == "run" and second.attempt == 2
    assert _job(client, plan_id)["crashes"] == "1"
    # a holder on another host is trusted until its lease lapses
    client.set(key, f"2 elsewhere.example:{gone}", px=30_000)
    assert not lapsed_here(client.get(key))  # type: ignore[arg-type]
    assert store.start(TENANT, plan_id, None, "w1@a", 3, lease_s=30.0).outcome == "leased"
    client.delete(key)  # lapsed
    third = store.start(TENANT, plan_id, None, "w1@a", 3, lease_s=30.0)
    assert third.outcome == "run" and third.attempt == 3
    assert _job(client, plan_id)["crashes"] == "2"


def test_fit_jobs_follow_the_same_lease_rule(redis_url: str) -> None:
    from schemas.fitting import FitRequest
    from services.stores.datasets import FitJobStore

    client = redis.Redis.from_url(redis_url, decode_responses=True)
    jobs = FitJobStore(client)
    request = FitRequest(dataset_id="ds_x", method="force-single", parameter_set_name="lease-fit")
    job = jobs.create(TENANT, request, created_by="test")
    assert jobs.start_attempt(TENANT, job.id, 3, lease_s=30.0) == ("OK", "1")
    assert jobs.start_attempt(TENANT, job.id, 3, lease_s=30.0) == ("LEASED", "")
    assert jobs.renew_lease(TENANT, job.id, "1", 30.0)
    key = get_keys().fit_lease(TENANT, job.id)
    assert client.get(key) == f"1 {holder_id()}"
    client.delete(key)  # lapsed: the reaper's re-send starts the next attempt
    assert jobs.start_attempt(TENANT, job.id, 3, lease_s=30.0) == ("OK", "2")
    client.close()
