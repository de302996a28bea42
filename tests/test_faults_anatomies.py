"""Anatomy preparation under injected faults, against real processes: a killed pool child, a
killed whole worker, an upload stored but never sent to the broker, a duplicate delivery
while the preparation's lease is live, and a retried upload (Idempotency-Key).

Runs against its own Redis so killing workers cannot disturb the session's shared service.
The preparation is made long by a big obstacle mesh (an icosphere of 327,680 triangles inside
a box boundary), so a fault lands while it runs.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Callable, Iterator
from typing import Any

import httpx
import psutil
import pytest
import redis

from services.stores.embedded import EmbeddedRedis
from services.stores.keys import get_keys
from tests.badinput.support import wait_for

pytestmark = pytest.mark.slow

TENANT = "anafaults"
LEASE_S = 3.0


@pytest.fixture(scope="module")
def ana_redis(tmp_path_factory: pytest.TempPathFactory) -> Iterator[EmbeddedRedis]:
    server = EmbeddedRedis(tmp_path_factory.mktemp("anatomy-fault-redis"))
    server.start()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def aenv(ana_redis: EmbeddedRedis) -> dict[str, str]:
    return {
        "REDIS_URL": ana_redis.url,
        "CAPSTAN_MAX_JOB_ATTEMPTS": "3",
        "CAPSTAN_JOB_LEASE_S": str(LEASE_S),
        "CAPSTAN_ANATOMY_GRID_NODES": "16000000",
    }


@pytest.fixture(scope="module")
def aapi(start_api: Callable[..., Any], aenv: dict[str, str]) -> Any:
    return start_api("api.planning_app:create_app", env=aenv)


@pytest.fixture(scope="module")
def aauth(ana_redis: EmbeddedRedis) -> dict[str, str]:
    from services.stores.api_keys import ApiKeyStore

    client = redis.Redis.from_url(ana_redis.url, decode_responses=True)
    token, _ = ApiKeyStore(client).create(TENANT, {"plans:read", "anatomies:write"})
    client.close()
    return {"Authorization": f"Bearer {token}"}


@pytest.fixture(scope="module")
def rclient(ana_redis: EmbeddedRedis) -> Iterator[redis.Redis]:
    client = redis.Redis.from_url(ana_redis.url, decode_responses=True)
    yield client
    client.close()


@pytest.fixture(scope="module")
def big_meshes() -> tuple[bytes, bytes]:
    import trimesh

    ball = trimesh.creation.icosphere(subdivisions=7, radius=20.0)
    box = trimesh.creation.box(extents=(80.0, 80.0, 80.0))
    return bytes(ball.export(file_type="stl")), bytes(box.export(file_type="stl"))


def small_meshes() -> tuple[bytes, bytes]:
    import trimesh

    ball = trimesh.creation.icosphere(subdivisions=2, radius=10.0)
    box = trimesh.creation.box(extents=(60.0, 60.0, 60.0))
    return bytes(ball.export(file_type="stl")), bytes(box.export(file_type="stl"))


def upload(
    c: httpx.Client,
    auth: dict[str, str],
    meshes: tuple[bytes, bytes],
    key: str | None = None,
    name: str = "",
) -> httpx.Response:
    headers = {**auth, **({"Idempotency-Key": key} if key else {})}
    return c.post(
        "/v1/anatomies",
        files=[("files", ("ball.stl", meshes[0])), ("files", ("box.stl", meshes[1]))],
        data={"roles": ["obstacle", "boundary"], "structures": ["ball", "box"], "name": name},
        headers=headers,
    )


def anatomy(c: httpx.Client, auth: dict[str, str], anatomy_id: str) -> dict[str, Any]:
    r = c.get(f"/v1/anatomies/{anatomy_id}", headers=auth)
    assert r.status_code == 200, r.text
    return r.json()


def prepared(c: httpx.Client, auth: dict[str, str], anatomy_id: str, timeout_s: float) -> Any:
    return wait_for(
        lambda: (a := anatomy(c, auth, anatomy_id))["status"] != "processing" and a,
        timeout_s,
        f"{anatomy_id} to be prepared",
    )


def preparing(client: redis.Redis, anatomy_id: str) -> bool:
    """An attempt holds the lease (the worker is inside the preparation)."""
    return bool(client.exists(get_keys().anatomy_lease(TENANT, anatomy_id)))


def attempts(client: redis.Redis, anatomy_id: str) -> int:
    return int(client.hget(get_keys().anatomy(TENANT, anatomy_id), "attempts") or 0)


def test_kill_9_of_the_preparing_pool_child_is_prepared_again_at_once(
    aapi: Any,
    aauth: dict[str, str],
    start_worker: Callable[..., Any],
    aenv: dict[str, str],
    rclient: redis.Redis,
    big_meshes: tuple[bytes, bytes],
) -> None:
    """The prefork parent requeues the message; the next child sees the lease's holder is a
    dead process on this host and starts the second attempt without waiting for the lease."""
    worker = start_worker(queues=("planning",), env=aenv)
    with httpx.Client(base_url=aapi.url, timeout=60) as c:
        r = upload(c, aauth, big_meshes)
        assert r.status_code == 201, r.text
        anatomy_id = r.json()["id"]
        wait_for(lambda: preparing(rclient, anatomy_id), 60, "the preparation to start")
        psutil.Process(worker.pid).children()[0].kill()
        killed = time.monotonic()
        done = prepared(c, aauth, anatomy_id, 90)
        took_s = time.monotonic() - killed
        assert done["status"] == "ready", done
        assert attempts(rclient, anatomy_id) == 2
        print(f"pool child killed: ready {took_s:.1f} s later")
    assert not rclient.sismember(get_keys().preparing_anatomies(), f"{TENANT} {anatomy_id}")
    worker.stop()


def test_kill_9_of_the_whole_worker_is_reaped_within_lease_and_heartbeat(
    aapi: Any,
    aauth: dict[str, str],
    start_worker: Callable[..., Any],
    aenv: dict[str, str],
    rclient: redis.Redis,
    big_meshes: tuple[bytes, bytes],
) -> None:
    """Main process and pool child die together: no parent requeues the message, which the
    broker would redeliver only after its visibility timeout (an hour); the lease lapses and
    a surviving worker's reaper sends the preparation again."""
    doomed = start_worker(queues=("planning",), env=aenv)
    with httpx.Client(base_url=aapi.url, timeout=60) as c:
        r = upload(c, aauth, big_meshes)
        assert r.status_code == 201, r.text
        anatomy_id = r.json()["id"]
        wait_for(lambda: preparing(rclient, anatomy_id), 60, "the preparation to start")
        doomed.signal(signal.SIGSTOP)  # frozen mid-preparation while the survivor starts
        survivor = start_worker(queues=("planning",), env=aenv)
        doomed.signal(signal.SIGKILL)
        killed = time.monotonic()
        done = prepared(c, aauth, anatomy_id, 90)
        took_s = time.monotonic() - killed
        assert done["status"] == "ready", done
        assert attempts(rclient, anatomy_id) == 2
        print(f"whole worker killed: ready {took_s:.1f} s later")
    survivor.stop()


def test_an_upload_stored_but_never_sent_is_prepared_by_the_reaper(
    aapi: Any,
    aauth: dict[str, str],
    start_worker: Callable[..., Any],
    aenv: dict[str, str],
    rclient: redis.Redis,
    ana_redis: EmbeddedRedis,
) -> None:
    """The API died between storing the upload and sending its preparation."""
    from services.stores.anatomies import AnatomyStore, MeshUpload
    from worker.celery_app import UNENQUEUED_GRACE_S

    ball, box = small_meshes()
    binary = redis.Redis.from_url(ana_redis.url)
    created = AnatomyStore(rclient, binary).create(
        TENANT,
        [
            MeshUpload(ball, "ball.stl", "obstacle", "ball"),
            MeshUpload(box, "box.stl", "boundary", "box"),
        ],
        [],
        "",
    )
    binary.close()
    assert created.record is not None
    anatomy_id = created.record.id
    member = f"{TENANT} {anatomy_id}"
    outbox = get_keys().unenqueued_anatomies()
    assert rclient.zscore(outbox, member) is not None
    rclient.zadd(outbox, {member: time.time() - UNENQUEUED_GRACE_S - 1})
    worker = start_worker(queues=("planning",), env=aenv)
    h = wait_for(
        lambda: (
            (v := rclient.hgetall(get_keys().anatomy(TENANT, anatomy_id)))["status"] != "processing"
            and v
        ),
        60,
        "the reaper to prepare it",
    )
    assert h["status"] == "ready", h
    assert h["attempts"] == "1"
    assert rclient.zscore(outbox, member) is None
    worker.stop()


def test_a_second_delivery_under_a_live_lease_does_not_run_again(
    aapi: Any,
    aauth: dict[str, str],
    start_worker: Callable[..., Any],
    aenv: dict[str, str],
    rclient: redis.Redis,
    big_meshes: tuple[bytes, bytes],
) -> None:
    """The outbox entry is put back while the preparation runs: the reaper sends the
    preparation again, the idle second child takes the message and leaves it alone."""
    worker = start_worker(queues=("planning",), env=aenv, concurrency=2)
    queue = f"{aenv.get('CAPSTAN_KEY_PREFIX', 'capstan')}:celery:planning"
    with httpx.Client(base_url=aapi.url, timeout=60) as c:
        r = upload(c, aauth, big_meshes)
        assert r.status_code == 201, r.text
        anatomy_id = r.json()["id"]
        wait_for(lambda: preparing(rclient, anatomy_id), 60, "the preparation to start")
        member = f"{TENANT} {anatomy_id}"
        rclient.zadd(get_keys().unenqueued_anatomies(), {member: 0})
        wait_for(
            lambda: rclient.zscore(get_keys().unenqueued_anatomies(), member) is None,
            30,
            "the reaper to send it again",
        )
        wait_for(lambda: rclient.llen(queue) == 0, 30, "the duplicate to be taken")
        still = anatomy(c, aauth, anatomy_id)
        done = prepared(c, aauth, anatomy_id, 90)
        assert done["status"] == "ready", done
        assert attempts(rclient, anatomy_id) == 1
        assert "re-sending the preparation of " + anatomy_id in worker.log.read_text()
        print(f"duplicate taken while {still['status']}")
    worker.stop()


def test_idempotency_key_one_upload_one_copy_and_another_body_is_refused(
    aapi: Any, aauth: dict[str, str], rclient: redis.Redis
) -> None:
    """No worker needed: the anatomy stays ``processing``; only what is stored is checked."""
    keys = get_keys()
    meshes = small_meshes()
    index = keys.anatomy_index(TENANT)
    with httpx.Client(base_url=aapi.url, timeout=60) as c:
        before = rclient.zcard(index)
        first = upload(c, aauth, meshes, key="retry-1")
        assert first.status_code == 201, first.text
        again = upload(c, aauth, meshes, key="retry-1")
        assert again.status_code == 201, again.text
        assert again.json()["id"] == first.json()["id"]
        assert again.headers["Idempotent-Replayed"] == "true"
        assert again.headers["Location"] == f"/v1/anatomies/{first.json()['id']}"
        assert rclient.zcard(index) == before + 1

        other = upload(c, aauth, meshes, key="retry-1", name="another")
        assert other.status_code == 422, other.text
        assert other.headers["content-type"].startswith("application/problem+json")
        assert other.json()["type"].endswith("idempotency-key-reused")
        assert rclient.zcard(index) == before + 1

        assert c.delete(f"/v1/anatomies/{first.json()['id']}", headers=aauth).status_code == 204
        fresh = upload(c, aauth, meshes, key="retry-1")
        assert fresh.status_code == 201, fresh.text
        assert fresh.json()["id"] != first.json()["id"]
        assert fresh.headers.get("Idempotent-Replayed") is None


def test_a_preparation_that_keeps_killing_its_worker_fails_with_the_reason(
    aapi: Any,
    aauth: dict[str, str],
    start_worker: Callable[..., Any],
    aenv: dict[str, str],
    rclient: redis.Redis,
    big_meshes: tuple[bytes, bytes],
) -> None:
    worker = start_worker(queues=("planning",), env=aenv)
    with httpx.Client(base_url=aapi.url, timeout=60) as c:
        r = upload(c, aauth, big_meshes, name="deadly")
        assert r.status_code == 201, r.text
        anatomy_id = r.json()["id"]
        for attempt in (1, 2, 3):
            wait_for(
                lambda a=attempt: (
                    preparing(rclient, anatomy_id) and attempts(rclient, anatomy_id) == a
                ),
                90,
                f"attempt {attempt}",
            )
            psutil.Process(worker.pid).children()[0].kill()
        done = prepared(c, aauth, anatomy_id, 90)
        assert done["status"] == "failed", done
        assert "stopped unexpectedly 3 time(s)" in done["error"], done
        assert attempts(rclient, anatomy_id) == 4
    worker.stop()
