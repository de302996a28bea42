"""Injected worker faults on FIT jobs (real fitting API, real Celery workers, private Redis).

A fit that succeeds creates a parameter-set version, so "finishes once" is checked where it
matters: exactly one new version, whose lineage names the job, however often the job was
delivered. (Planning-job worker faults: tests/test_service_faults.py and
tests/test_faults_stack.py.)
"""

from __future__ import annotations

import signal
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import httpx
import psutil
import pytest
import redis

from schemas.fitting import DatasetIn, run_from_domain
from services.fitting.synthetic import SynthConfig, simulate_dataset
from services.forcemodel.presets import get_preset
from services.stores.embedded import EmbeddedRedis
from tests.badinput.support import bearer, make_key, wait_for

pytestmark = pytest.mark.slow

MAX_ATTEMPTS = 2


@dataclass
class FitStack:
    url: str
    env: dict[str, str]
    auth: dict[str, str]
    dataset_id: str


@pytest.fixture(scope="module")
def fit_stack(
    tmp_path_factory: pytest.TempPathFactory, start_api: Callable[..., Any]
) -> Iterator[FitStack]:
    server = EmbeddedRedis(tmp_path_factory.mktemp("fit-faults-redis"))
    server.start()
    env = {"REDIS_URL": server.url, "CAPSTAN_MAX_JOB_ATTEMPTS": str(MAX_ATTEMPTS)}
    api = start_api("api.fitting_app:create_app", env=env)
    auth = bearer(make_key(server.url, "fitfaults", "models:read,models:write"))
    runs = simulate_dataset(SynthConfig(n_runs=12, seed=3, model=get_preset("shear-double")))
    ds = DatasetIn(name="runs", runs=[run_from_domain(r) for r in runs]).model_dump(
        mode="json", exclude_none=True
    )
    r = httpx.post(api.url + "/v1/datasets", json=ds, headers=auth, timeout=30)
    assert r.status_code == 201, r.text
    yield FitStack(api.url, env, auth, r.json()["id"])
    api.stop()
    server.stop()


def _start_fit(st: FitStack, name: str, repeats: int = 20) -> str:
    """One force-double fit plus a data-size curve of 5 x ``repeats`` refits (~50 ms each),
    so the job runs long enough to be hit mid-way; ``repeats=0``: the fit alone."""
    body: dict[str, Any] = {
        "dataset_id": st.dataset_id,
        "method": "force-double",
        "parameter_set_name": name,
        "time_limit_s": 120,
    }
    if repeats:
        body["data_size_curve"] = {"sizes": [2, 4, 6, 8, 10], "repeats": repeats}
    r = httpx.post(st.url + "/v1/fits", json=body, headers=st.auth, timeout=30)
    assert r.status_code == 202, r.text
    return str(r.json()["id"])


def _job(st: FitStack, fit_id: str) -> dict[str, Any]:
    r = httpx.get(f"{st.url}/v1/fits/{fit_id}", headers=st.auth, timeout=30)
    assert r.status_code == 200, r.text
    return r.json()


def _running(st: FitStack, fit_id: str, attempt: int) -> bool:
    j = _job(st, fit_id)
    return j["status"] == "running" and j["attempts"] == attempt


def _final(st: FitStack, fit_id: str, timeout_s: float = 90) -> dict[str, Any]:
    return wait_for(
        lambda: (j := _job(st, fit_id))["status"] not in ("queued", "running") and j,
        timeout_s,
        f"fit {fit_id} to finish",
        every_s=0.1,
    )


def _versions(st: FitStack, name: str) -> list[dict[str, Any]]:
    r = httpx.get(
        f"{st.url}/v1/parameter-sets/by-name/{name}/versions",
        params={"include_deprecated": True},
        headers=st.auth,
        timeout=30,
    )
    assert r.status_code == 200, r.text
    return r.json()["items"]


def _pool_child(worker: Any) -> psutil.Process:
    children = psutil.Process(worker.pid).children()
    assert len(children) == 1, children
    return children[0]


def test_kill_9_mid_fit_redelivers_and_creates_one_version(
    fit_stack: FitStack, start_worker: Callable[..., Any]
) -> None:
    worker = start_worker(queues=("fitting",), env=fit_stack.env)
    fit_id = _start_fit(fit_stack, "killed-once")
    wait_for(lambda: _running(fit_stack, fit_id, 1), 30, "attempt 1 running")
    time.sleep(0.5)
    _pool_child(worker).kill()  # SIGKILL of the process running the fit
    done = _final(fit_stack, fit_id)
    assert done["status"] == "succeeded" and done["attempts"] == 2, done
    versions = _versions(fit_stack, "killed-once")
    assert len(versions) == 1, versions
    assert versions[0]["id"] == done["parameter_set_id"]
    assert versions[0]["lineage"]["fit_job_id"] == fit_id
    worker.stop()


def test_a_fit_whose_worker_keeps_dying_fails_with_a_reason(
    fit_stack: FitStack, start_worker: Callable[..., Any]
) -> None:
    worker = start_worker(queues=("fitting",), env=fit_stack.env)
    fit_id = _start_fit(fit_stack, "killed-always")
    for attempt in range(1, MAX_ATTEMPTS + 1):

        def started(a: int = attempt) -> bool:
            return _running(fit_stack, fit_id, a)

        wait_for(started, 30, f"attempt {attempt}")
        time.sleep(0.3)
        _pool_child(worker).kill()
    done = _final(fit_stack, fit_id)
    assert done["status"] == "failed", done
    assert done["error"]["kind"] == "worker-lost", done
    assert "giving up" in done["error"]["message"]
    assert done["parameter_set_id"] is None and _versions(fit_stack, "killed-always") == []
    # the worker itself survived and still fits
    nxt = _start_fit(fit_stack, "after-deaths", repeats=0)
    assert _final(fit_stack, nxt)["status"] == "succeeded"
    worker.stop()


def test_sigterm_mid_fit_hands_it_to_another_worker(
    fit_stack: FitStack, start_worker: Callable[..., Any]
) -> None:
    busy = start_worker(queues=("fitting",), env=fit_stack.env)
    fit_id = _start_fit(fit_stack, "handed-back", repeats=30)
    wait_for(lambda: _running(fit_stack, fit_id, 1), 30, "attempt 1 running")
    other = start_worker(queues=("fitting",), env=fit_stack.env)  # idle, ready to take over
    assert _running(fit_stack, fit_id, 1), "the fit finished before the fault was injected"
    t0 = time.monotonic()
    busy.proc.send_signal(signal.SIGTERM)  # warm shutdown of the worker running the fit
    busy.proc.wait(30)
    stopped_after_s = time.monotonic() - t0
    done = _final(fit_stack, fit_id)
    assert done["status"] == "succeeded", done
    # handed back, not finished by the stopping worker (that would be one attempt); the stop
    # itself is prompt, well inside compose's grace period, even on a loaded machine
    assert done["attempts"] == 2, done
    assert stopped_after_s < 15, f"warm shutdown waited {stopped_after_s:.1f} s for the fit"
    assert len(_versions(fit_stack, "handed-back")) == 1
    other.stop()


# Short leases so the reaper, not the broker's 1 h visibility timeout, brings a fit back.
LEASE_ENV = {"CAPSTAN_JOB_LEASE_S": "2", "CAPSTAN_WORKER_HEARTBEAT_S": "0.5"}


def test_kill_9_of_the_whole_fit_worker_is_reaped_and_finished_once(
    fit_stack: FitStack, start_worker: Callable[..., Any]
) -> None:
    """Main process and pool child die together: no prefork parent requeues the message, so
    the surviving worker's reaper must re-send the fit once its lease lapses."""
    env = {**fit_stack.env, **LEASE_ENV}
    doomed = start_worker(queues=("fitting",), env=env)
    fit_id = _start_fit(fit_stack, "whole-worker-killed", repeats=40)
    wait_for(lambda: _running(fit_stack, fit_id, 1), 30, "attempt 1 running")
    survivor = start_worker(queues=("fitting",), env=env)
    assert _running(fit_stack, fit_id, 1), "the fit finished before the fault was injected"
    tree = [psutil.Process(doomed.pid), *psutil.Process(doomed.pid).children(recursive=True)]
    assert len(tree) >= 2, tree
    t0 = time.monotonic()
    doomed.signal(signal.SIGKILL)  # the whole process group at once
    _, alive = psutil.wait_procs(tree, timeout=10)
    assert not alive, alive
    done = _final(fit_stack, fit_id, 90)
    recovered_s = time.monotonic() - t0
    assert done["status"] == "succeeded" and done["attempts"] == 2, done
    assert recovered_s < 120, f"took {recovered_s:.0f} s: the visibility timeout, not the reaper"
    versions = _versions(fit_stack, "whole-worker-killed")
    assert len(versions) == 1, versions
    assert versions[0]["id"] == done["parameter_set_id"]
    assert versions[0]["lineage"]["fit_job_id"] == fit_id
    client = redis.Redis.from_url(fit_stack.env["REDIS_URL"], decode_responses=True)
    assert not client.keys("*:fits:running") and not client.keys(f"*{fit_id}:lease")
    client.close()
    survivor.stop()


def test_fit_lease_reaping_is_claimed_once_and_attempts_stay_bounded(fit_stack: FitStack) -> None:
    """Store level: a lapsed lease is reported to exactly one reaper, a held one never, and
    re-sends still end the job `failed` after max attempts."""
    from schemas.fitting import FitRequest
    from services.stores.datasets import FitJobStore, reap_fit_orphans
    from services.stores.keys import RedisKeys

    client = redis.Redis.from_url(fit_stack.env["REDIS_URL"], decode_responses=True)
    keys = RedisKeys("leasetest")
    jobs = FitJobStore(client, keys)
    req = FitRequest.model_validate(
        {"dataset_id": fit_stack.dataset_id, "method": "force-double", "parameter_set_name": "x"}
    )
    job = jobs.create("t1", req, created_by="test")
    for attempt in (1, 2):
        assert jobs.start_attempt("t1", job.id, 2, lease_s=0.2) == ("OK", str(attempt))
        assert reap_fit_orphans(client, keys, lock_s=0.1) == []  # lease held
        assert jobs.renew_lease("t1", job.id, str(attempt), 0.2)
        time.sleep(0.3)
        assert reap_fit_orphans(client, keys, lock_s=5) == [("t1", job.id)]
        assert reap_fit_orphans(client, keys, lock_s=5) == []  # claimed by the first reaper
        client.delete(keys.fit_reap_claim("t1", job.id))
    assert not jobs.renew_lease("t1", job.id, "1", 0.2)  # a superseded attempt cannot renew
    state, value = jobs.start_attempt("t1", job.id, 2, lease_s=0.2)
    assert state == "EXHAUSTED"
    assert jobs.fail("t1", job.id, value, "worker-lost", "giving up") == "OK"
    assert jobs.get("t1", job.id).status == "failed"
    assert client.scard(keys.running_fits()) == 0 and not client.exists(
        keys.fit_lease("t1", job.id)
    )
    assert reap_fit_orphans(client, keys, lock_s=5) == []
    client.close()
