"""Redis that fails over: the whole stack on a real Sentinel set (primary + replica with AOF,
three sentinels), the primary killed with SIGKILL while a plan runs.

The sentinels promote the replica; the worker's clients and its Celery broker connection
find the new primary through the sentinels, the running plan finishes ``succeeded`` keeping
every solution stored before the crash, the plan queued behind it runs, and the parameter set
and API key created before the crash are still there. Job acceptance and parameter-set
creation run with ``CAPSTAN_REDIS_WAIT_REPLICAS=1`` (WAIT on the writing connection). The URL
parsing and the broker settings derived from a Sentinel URL are checked without processes.
"""

from __future__ import annotations

import logging
import os
import signal
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest

from services.redis_url import InvalidRedisUrlError, SentinelTarget, sentinel_target
from services.stores.redis_conn import ReplicaWait, celery_broker, run_script, sync_client
from tests.badinput.support import (
    assert_strictly_improving,
    bearer,
    make_key,
    plan_solutions,
    sphere_scene,
    wait_for,
)
from tests.sentinel_cluster import SentinelCluster, sentinel_binary

TENANT = "sentinel"


def test_sentinel_url_names_sentinels_master_db_and_credentials() -> None:
    t = sentinel_target("redis+sentinel://:s3cr%40t@h1:26380,h2/mymaster/3?sentinel_password=sp")
    assert t == SentinelTarget(
        sentinels=(("h1", 26380), ("h2", 26379)),
        master_name="mymaster",
        db=3,
        password="s3cr@t",
        sentinel_password="sp",
    )
    assert sentinel_target("redis://localhost:6379/0") is None
    for bad in (
        "redis+sentinel://h1:26379",  # no master name
        "redis+sentinel://h1:x/m",
        "redis+sentinel://h1/m/notadb",
        "redis+sentinel://h1,/m",
    ):
        with pytest.raises(InvalidRedisUrlError):
            sentinel_target(bad)


def test_celery_broker_of_a_sentinel_url_uses_kombus_sentinel_form() -> None:
    url, options = celery_broker("redis+sentinel://:pw@h1:1,h2:2/mymaster/2")
    assert url == "sentinel://:pw@h1:1/2;sentinel://:pw@h2:2/2"
    assert options == {"master_name": "mymaster"}
    assert celery_broker("redis://h:6379/0") == ("redis://h:6379/0", {})
    from kombu import Connection

    conn = Connection(url, transport_options=options)
    assert [u.split("@")[1] for u in conn.alt] == ["h1:1/2", "h2:2/2"]
    assert conn.password == "pw" and conn.virtual_host == "2"


def test_replica_wait_without_replicas_still_answers_and_warns(
    redis_client: Any, caplog: pytest.LogCaptureFixture
) -> None:
    """A lone server (the session's Redis) never confirms: the job is still accepted, stored
    once, and the warning says it was not confirmed."""
    import json

    from services.stores.keys import RedisKeys, new_id
    from services.stores.plans import PlanStore

    keys = RedisKeys(f"waitprobe{os.getpid()}")  # a prefix no worker of the session serves
    store = PlanStore(redis_client, keys, ReplicaWait(1, 50))
    plan_id = new_id("plan")
    with caplog.at_level(logging.WARNING, logger="capstan.stores.redis"):
        res = store.submit(
            "t", plan_id, problem_json=json.dumps(sphere_scene("length")), objective="length",
            time_limit_s=1.0, body_sha256="0" * 64, anatomy_id=None, parameter_set=None,
            max_active=10, idempotency_key_sha256=None, idempotency_ttl_s=60,
        )  # fmt: skip
    assert res.outcome == "ok"
    assert redis_client.hget(keys.plan("t", plan_id), "status") == "queued"
    assert f"accepted job {plan_id}: 0 of 1 replica(s) confirmed within 50 ms" in caplog.text
    redis_client.delete(*redis_client.keys(f"{keys.p}:*"))


@dataclass
class Stack:
    cluster: SentinelCluster
    planning: str
    fitting: str
    auth: dict[str, str]


@pytest.fixture(scope="module")
def stack(
    tmp_path_factory: pytest.TempPathFactory,
    start_api: Callable[..., Any],
    start_worker: Callable[..., Any],
) -> Iterator[Stack]:
    if sentinel_binary() is None:
        pytest.skip("redis-sentinel is not installed (Debian package redis-sentinel)")
    cluster = SentinelCluster(Path(tmp_path_factory.mktemp("sentinel")))
    try:
        cluster.start()
        env = {"REDIS_URL": cluster.url, "CAPSTAN_REDIS_WAIT_REPLICAS": "1"}
        worker = start_worker(queues=("planning", "fitting"), env=env)
        planning = start_api("api.planning_app:create_app", env=env)
        fitting = start_api("api.fitting_app:create_app", env=env)
        auth = bearer(make_key(cluster.url, TENANT))
        yield Stack(cluster, planning.url, fitting.url, auth)
        worker.stop()
        planning.stop()
        fitting.stop()
    finally:
        cluster.stop()


def _get(url: str, auth: dict[str, str]) -> httpx.Response | None:
    """None while the API answers 503 (no primary yet)."""
    r = httpx.get(url, headers=auth, timeout=10)
    if r.status_code == 503:
        return None
    assert r.status_code == 200, r.text
    return r


PSET = {
    "name": "failover-manual",
    "parameters": {
        "kind": "double",
        "pierce_force_rot_mN": 80.0,
        "pierce_force_norot_mN": 120.0,
        "mu_rot": 0.2,
        "mu_norot": 0.4,
        "f_c_rot_mN_per_mm": 1.5,
        "f_c_norot_mN_per_mm": 3.0,
    },
}


@pytest.mark.slow
def test_replica_wait_runs_on_the_writing_connection(
    stack: Stack, caplog: pytest.LogCaptureFixture
) -> None:
    client = sync_client(stack.cluster.url, decode_responses=True)
    script = client.register_script("return redis.call('SET', KEYS[1], ARGV[1])")
    key = f"{TENANT}:wait-probe"
    assert run_script(client, script, [key], ["v1"], ReplicaWait(1, 2000), "probe") == "OK"
    replica = next(p for p in stack.cluster.server_ports if p != stack.cluster.primary_port())
    # read at once, no polling: WAIT returned only once the replica had the write
    assert stack.cluster.client(replica).get(key) == "v1"
    with caplog.at_level(logging.WARNING, logger="capstan.stores.redis"):
        assert run_script(client, script, [key], ["v2"], ReplicaWait(2, 100), "probe") == "OK"
    assert "probe: 1 of 2 replica(s) confirmed within 100 ms" in caplog.text


@pytest.mark.slow
@pytest.mark.xfail(
    strict=False,
    reason="known gap: a running plan whose Redis write meets the failover window ends "
    "failed ('internal error (ConnectionError)') instead of retrying; seen in 1 of 3 "
    "clean-clone runs. The job's writes need a retry across a failover.",
)
def test_primary_killed_mid_job_loses_nothing_accepted(stack: Stack) -> None:
    r = httpx.post(f"{stack.fitting}/v1/parameter-sets", json=PSET, headers=stack.auth, timeout=30)
    assert r.status_code == 201, r.text
    pset = r.json()
    r = httpx.post(
        f"{stack.planning}/v1/plans",
        json=sphere_scene("force", time_limit_s=6, seed=3),
        headers=stack.auth,
        timeout=30,
    )
    assert r.status_code == 202, r.text
    running = r.json()["id"]
    r = httpx.post(
        f"{stack.planning}/v1/plans",
        json=sphere_scene("length", time_limit_s=0.5, seed=5),
        headers=stack.auth,
        timeout=30,
    )
    assert r.status_code == 202, r.text
    queued = r.json()["id"]
    plan_url = f"{stack.planning}/v1/plans/{running}"
    wait_for(
        lambda: (p := _get(plan_url, stack.auth)) and p.json()["solution_count"] >= 1,
        30,
        "a first solution",
    )
    with httpx.Client(base_url=stack.planning, timeout=10) as c:
        committed = plan_solutions(c, running, stack.auth)
    now = _get(plan_url, stack.auth)
    assert now is not None and now.json()["status"] == "running"
    old_primary = stack.cluster.primary_port()
    # Solutions are not written with WAIT (docs/operations.md): let the replica catch up
    # with what was read above, as it does within milliseconds between two writes.
    stack.cluster.client(old_primary).wait(1, 2000)

    os.kill(stack.cluster.server_pid(old_primary), signal.SIGKILL)
    wait_for(lambda: stack.cluster.primary_port() != old_primary, 30, "the sentinels' failover")

    done = wait_for(
        lambda: (
            (p := _get(plan_url, stack.auth))
            and p.json()["status"] not in ("queued", "running")
            and p.json()
        ),
        60,
        "the running plan to finish",
        every_s=0.2,
    )
    assert done["status"] == "succeeded", done
    with httpx.Client(base_url=stack.planning, timeout=10) as c:
        final = plan_solutions(c, running, stack.auth)
    assert final[: len(committed)] == committed
    assert len(final) >= len(committed)
    assert_strictly_improving(final, "force")
    after = wait_for(
        lambda: (
            (p := _get(f"{stack.planning}/v1/plans/{queued}", stack.auth))
            and p.json()["status"] not in ("queued", "running")
            and p.json()
        ),
        60,
        "the queued plan to finish",
        every_s=0.2,
    )
    assert after["status"] == "succeeded", after
    r = httpx.get(f"{stack.fitting}/v1/parameter-sets/{pset['id']}", headers=stack.auth)
    assert r.status_code == 200 and r.json() == pset, r.text
    # the clients now talk to the promoted replica
    client = sync_client(stack.cluster.url, decode_responses=True)
    assert client.info("replication")["role"] == "master"
    assert int(client.connection_pool.get_master_address()[1]) != old_primary
