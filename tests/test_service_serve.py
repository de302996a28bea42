"""`capstan serve`: embedded Redis + APIs + worker, one stdout line per service, clean stop;
under faults: a worker killed outright is restarted and its plan finishes, and SIGTERM drains
(open event streams end with a `reconnect` event, the running plan goes back to the queue
with its solutions, and the next `capstan serve` on the same data finishes it)."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import psutil
import pytest

from services.stores.embedded import EmbeddedRedis
from services.stores.keys import get_keys
from services.stores.plans import PlanStore
from tests.badinput.support import (
    Follower,
    assert_strictly_improving,
    bearer,
    plan_solutions,
    sphere_scene,
    wait_for,
)

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
LINE = re.compile(r"^(api|fitting): http://127\.0\.0\.1:(\d+)$")
LEASE_S = 3.0
"""The served stack's job lease: a killed worker's plan is re-sent this soon."""


def _port_open(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Served:
    """One `capstan serve` process; its stderr (the whole stack's log) goes to ``log``."""

    proc: subprocess.Popen[str]
    urls: dict[str, str]
    log: Path
    data_dir: Path
    _closed: list[bool] = field(default_factory=list)

    @property
    def api(self) -> str:
        return self.urls["api"]

    @property
    def auth(self) -> dict[str, str]:
        return bearer((self.data_dir / "bootstrap-key").read_text().strip())

    def output(self) -> str:
        return self.log.read_text(errors="replace")

    def worker_pid(self) -> int:
        """The Celery worker's main process (its process group leader)."""
        for child in psutil.Process(self.proc.pid).children():
            if "celery" in " ".join(child.cmdline()):
                return int(child.pid)
        raise AssertionError("no worker under capstan serve")

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        code = self.proc.wait(timeout_s)
        return code

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def serve(data_dir: Path, *args: str, env: dict[str, str] | None = None) -> Served:
    """Start `capstan serve` on ``data_dir`` and wait for its service lines."""
    child_env = {  # none of the test session's settings; its kernel cache, though
        k: v
        for k, v in os.environ.items()
        if (not k.startswith("CAPSTAN_") or k == "CAPSTAN_NUMBA_CACHE_BASE") and k != "REDIS_URL"
    }
    child_env.update({"CAPSTAN_DATA_DIR": str(data_dir), "PYTHONUNBUFFERED": "1", **(env or {})})
    data_dir.mkdir(parents=True, exist_ok=True)
    log = data_dir / f"serve-{time.monotonic_ns()}.log"
    with log.open("w") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli.main", "serve", *args],
            cwd=REPO,
            env=child_env,
            stdout=subprocess.PIPE,
            stderr=err,
            text=True,
        )
    served = Served(proc, {}, log, data_dir)
    assert proc.stdout is not None
    want = 2 if (REPO / "api" / "fitting_app.py").exists() else 1
    for _ in range(want):
        line = proc.stdout.readline().rstrip("\n")
        m = LINE.match(line)
        if m is None:
            served.kill()
            raise AssertionError((line, served.output()[-3000:]))
        served.urls[m.group(1)] = f"http://127.0.0.1:{m.group(2)}"
    return served


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_serve_embedded_prints_services_and_stops_cleanly(tmp_path: Path, sig: int) -> None:
    served = serve(tmp_path, "--api-port", "0", "--fitting-port", "0")
    try:
        urls = served.urls
        assert list(urls)[:1] == ["api"]
        assert httpx.get(urls["api"] + "/healthz").status_code == 200
        r = httpx.get(urls["api"] + "/readyz")
        assert r.status_code == 200, r.text  # embedded Redis and the worker are up
        if "fitting" in urls:
            assert httpx.get(urls["fitting"] + "/healthz").status_code == 200
        r = httpx.get(urls["api"] + "/v1/plans")
        assert r.status_code == 401  # authentication is on by default
        key_file = tmp_path / "bootstrap-key"
        assert key_file.exists() and oct(key_file.stat().st_mode & 0o777) == "0o600"
        assert httpx.get(urls["api"] + "/v1/plans", headers=served.auth).status_code == 200
        redis_port = int(
            (tmp_path / "redis" / "redis.conf").read_text().split("\nport ")[1].split()[0]
        )
        assert _port_open(redis_port)

        t0 = time.monotonic()
        assert served.stop(sig) == 0
        assert time.monotonic() - t0 < 30
        ports = [int(u.rsplit(":", 1)[1]) for u in urls.values()] + [redis_port]
        assert not any(_port_open(p) for p in ports)
        assert (tmp_path / "redis" / "capstan.aof").exists() or (
            tmp_path / "redis" / "appendonlydir"
        ).exists()
        assert served.proc.stdout is not None
        assert served.proc.stdout.read() == ""  # nothing else on stdout
    finally:
        served.kill()


# ----------------------------------------------------------------- faults under one stack


@dataclass
class Stacked:
    data_dir: Path
    api_port: int
    env: dict[str, str]
    served: Served


@pytest.fixture(scope="module")
def stacked(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stacked]:
    """One served stack for the fault tests below (the drain test stops it, then serves the
    same data again on the same API port)."""
    data_dir = tmp_path_factory.mktemp("serve-faults")
    port = _free_port()
    env = {"CAPSTAN_JOB_LEASE_S": str(LEASE_S)}
    st = Stacked(data_dir, port, env, serve(data_dir, "--api-port", str(port), "--fitting-port",
                 "0", env=env))  # fmt: skip
    yield st
    st.served.kill()


def _plan(served: Served, plan_id: str) -> dict[str, Any]:
    r = httpx.get(f"{served.api}/v1/plans/{plan_id}", headers=served.auth, timeout=10)
    assert r.status_code == 200, r.text
    out: dict[str, Any] = r.json()
    return out


def _submit(served: Served, time_limit_s: float, seed: int) -> str:
    body = sphere_scene("force", time_limit_s=time_limit_s, seed=seed)
    r = httpx.post(f"{served.api}/v1/plans", json=body, headers=served.auth, timeout=30)
    assert r.status_code == 202, r.text
    plan_id: str = r.json()["id"]
    return plan_id


@dataclass
class Poller:
    """Reads the API in a thread; every answer that is not a 200 (or no answer) is kept."""

    urls: list[str]
    auth: dict[str, str]
    answered: int = 0
    failures: list[str] = field(default_factory=list)
    stop: threading.Event = field(default_factory=threading.Event)

    def start(self) -> Poller:
        threading.Thread(target=self._run, daemon=True).start()
        return self

    def _run(self) -> None:
        with httpx.Client(headers=self.auth, timeout=5) as c:
            while not self.stop.wait(0.1):
                for url in self.urls:
                    try:
                        r = c.get(url)
                    except httpx.HTTPError as exc:
                        self.failures.append(f"{url}: {type(exc).__name__}")
                        continue
                    if r.status_code == 200:
                        self.answered += 1
                    else:
                        self.failures.append(f"{url}: {r.status_code}")


def test_a_worker_killed_outright_is_restarted_and_its_plan_finishes(stacked: Stacked) -> None:
    served = stacked.served
    plan_id = _submit(served, time_limit_s=4, seed=31)
    first = wait_for(
        lambda: (p := _plan(served, plan_id))["status"] == "running" and p["solution_count"] and p,
        180,
        "the plan to run and find a solution",
    )
    poller = Poller(
        [f"{served.api}/livez", f"{served.api}/v1/plans/{plan_id}"], served.auth
    ).start()
    old_pid = served.worker_pid()
    os.killpg(old_pid, signal.SIGKILL)  # the worker and its pool: nothing can hand back
    try:
        done = wait_for(
            lambda: (p := _plan(served, plan_id))["done"] and p, 120, "the plan to finish"
        )
    finally:
        poller.stop.set()
    assert done["status"] == "succeeded", done
    assert done["attempts"] == 2 and done["worker_losses"] == 1, done
    assert done["solution_count"] >= first["solution_count"]
    assert poller.failures == [] and poller.answered > 10, (poller.answered, poller.failures)
    new_pid = served.worker_pid()
    assert new_pid != old_pid and psutil.pid_exists(new_pid)
    log = served.output()
    assert "worker exited unexpectedly" in log and f"worker restarted (pid {new_pid})" in log
    assert served.proc.poll() is None  # the stack kept running
    with httpx.Client(base_url=served.api, timeout=10) as c:
        assert_strictly_improving(plan_solutions(c, plan_id, served.auth), "force")


def test_sigterm_drains_and_the_next_serve_finishes_the_plan(stacked: Stacked) -> None:
    served = stacked.served
    plan_id = _submit(served, time_limit_s=6, seed=32)
    follower = Follower(f"{served.api}/v1/plans/{plan_id}/events", served.auth).start(180)
    wait_for(
        lambda: (p := _plan(served, plan_id))["status"] == "running" and p["solution_count"] >= 2,
        180,
        "two solutions",
    )
    assert served.stop(signal.SIGTERM) == 0
    before = served.output()
    assert "Traceback" not in before, before[-3000:]

    # The client was told to reconnect, with a retry, before the server went away.
    wait_for(lambda: follower.reconnects, 10, "the reconnect event")
    reconnect = follower.reconnects[0]
    assert reconnect["retry"] == "1000" and "id" not in reconnect
    assert json.loads(reconnect["data"]) == {
        "reason": "the server is shutting down",
        "retry_ms": 1000,
    }

    # Back in the queue with its solutions, as stored in the served Redis (read it alone).
    redis_dir = stacked.data_dir / "redis"
    embedded = EmbeddedRedis(redis_dir)
    embedded.start()
    try:
        import redis

        client = redis.Redis.from_url(embedded.url, decode_responses=True)
        record = PlanStore(client, get_keys()).get("default", plan_id)
        stored_before = [
            json.loads(s)
            for s in client.lrange(get_keys().plan_solutions("default", plan_id), 0, -1)
        ]
        client.close()
    finally:
        embedded.stop()
    assert record is not None
    assert record.status == "queued" and record.message == "handed back: worker shutting down"
    assert record.solution_count == len(stored_before) >= 2
    best_before = stored_before[-1]["cost"]["max_normal_force_mN_per_mm"]

    again = serve(stacked.data_dir, "--api-port", str(stacked.api_port), "--fitting-port", "0",
                  env=stacked.env)  # fmt: skip
    stacked.served = again
    done = wait_for(lambda: (p := _plan(again, plan_id))["done"] and p, 120, "the plan to finish")
    assert done["status"] == "succeeded", done
    assert done["attempts"] == 2 and done["worker_losses"] == 0, done
    assert done["best"]["max_normal_force_mN_per_mm"] <= best_before
    with httpx.Client(base_url=again.api, timeout=10) as c:
        after = plan_solutions(c, plan_id, again.auth)
    assert after[: len(stored_before)] == stored_before  # kept as they were
    assert_strictly_improving(after, "force")
    # The same client resumed on the new server and got every event once, to the final one.
    assert follower.done.wait(30), "the SSE client never got the final event"
    statuses = [
        (json.loads(e["data"])["status"], json.loads(e["data"])["message"])
        for e in follower.events
        if e["event"] == "status"
    ]
    assert ("queued", "handed back: worker shutting down") in statuses
    assert [s for s in statuses if s[0] == "running"] == [
        ("running", "attempt 1"),
        ("running", "attempt 2"),
    ]
    ids = [e["id"] for e in follower.events]
    assert len(ids) == len(set(ids))
    assert again.stop(signal.SIGTERM) == 0
    assert "Traceback" not in again.output()
