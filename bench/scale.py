"""Scale-out on one machine: one planning API and 1, 2, 4 worker processes on one Redis.

Starts a private Redis (AOF everysec) and one planning API (uvicorn), then grows the worker
pool (each worker ``-c 1``, all on the same Redis, as separate machines would be) through
``--workers``. For each size it submits the same fixed mix of ``--jobs`` short jobs at once
(sphere scenes of bench/sse_latency.py, objectives alternating force/length, time limits
cycling through ``--limits``) and reports:

* jobs per minute: jobs / (time from the first submit until every job is final);
* time to first solution per job: from the job's acceptance (``created_at``) to its first
  ``solution`` event, read from the event stream's entry ID (Redis's own clock, ms);
* Redis commands per job and per second: ``INFO commandstats`` call deltas over the round.

Prints the figures, the machine's cores and CPU pressure, and the command line. On a shared
machine the figures are taken under whatever load the others put on it.

    .venv/bin/python bench/scale.py --workers 1,2,4 --jobs 16
"""

from __future__ import annotations

import argparse
import os
import shlex
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.sse_latency import SCENE, cpu_pressure, percentile  # noqa: E402

TERMINAL = {"succeeded", "no_solution", "failed", "cancelled"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _env(redis_url: str, data_dir: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAPSTAN_")}
    env.update(
        {
            "REDIS_URL": redis_url,
            "CAPSTAN_DATA_DIR": str(data_dir),
            "CAPSTAN_LOG_LEVEL": "warning",
            "CAPSTAN_RATE_LIMIT_PER_MINUTE": "0",
            "PYTHONPATH": str(REPO),
        }
    )
    return env


def _start_api(env: dict[str, str], tmp: Path) -> tuple[subprocess.Popen[bytes], str]:
    port = _free_port()
    log = (tmp / "api.log").open("wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "--factory", "api.planning_app:create_app",
         "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning",
         "--no-access-log"],
        env=env, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
    )  # fmt: skip
    return proc, f"http://127.0.0.1:{port}"


def _start_worker(env: dict[str, str], tmp: Path, n: int) -> subprocess.Popen[bytes]:
    log = (tmp / f"worker-{n}.log").open("wb")
    return subprocess.Popen(
        [sys.executable, "-m", "celery", "-A", "worker.celery_app", "worker", "-Q", "planning",
         "-c", "1", "-n", f"scale{n}-{os.getpid()}@%h", "--without-gossip", "--without-mingle",
         "-l", "warning"],
        env=env, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
    )  # fmt: skip


def _wait_workers(client: Any, n: int, timeout_s: float = 300) -> None:
    from services.stores.keys import get_keys
    from services.stores.workers import live_workers

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        alive = live_workers(client, get_keys(), 10.0)
        if sum(1 for qs in alive.values() if "planning" in qs) >= n:
            return
        time.sleep(0.2)
    raise RuntimeError(f"fewer than {n} planning workers came up")


def _calls(client: Any) -> int:
    stats = client.info("commandstats")
    return sum(int(v["calls"]) for v in stats.values())


def _round(api: str, token: str, client: Any, jobs: int, limits: list[float]) -> dict[str, Any]:
    import httpx

    from services.stores.keys import get_keys

    keys = get_keys()
    h = {"Authorization": f"Bearer {token}"}
    calls0 = _calls(client)
    t0 = time.monotonic()
    plans: list[str] = []
    with httpx.Client(base_url=api, headers=h, timeout=30) as c:
        for i in range(jobs):
            objective = "force" if i % 2 == 0 else "length"
            body = {**SCENE, "objective": objective, "seed": i,
                    "time_limit_s": limits[i % len(limits)]}  # fmt: skip
            if objective == "length":
                body.pop("parameter_set", None)
            r = c.post("/v1/plans", json=body)
            r.raise_for_status()
            plans.append(r.json()["id"])
        pending = set(plans)
        statuses: dict[str, int] = {}
        while pending:
            for pid in list(pending):
                status = c.get(f"/v1/plans/{pid}").json()["status"]
                if status in TERMINAL:
                    pending.discard(pid)
                    statuses[status] = statuses.get(status, 0) + 1
            time.sleep(0.1)
    wall_s = time.monotonic() - t0
    calls = _calls(client) - calls0
    first_s: list[float] = []
    for pid in plans:
        created = float(client.hget(keys.plan("bench", pid), "created_at"))
        for eid, fields in client.xrange(keys.plan_events("bench", pid)):
            if fields.get("type") == "solution":
                first_s.append(int(eid.split("-")[0]) / 1000.0 - created)
                break
    return {"wall_s": wall_s, "calls": calls, "first_s": first_s, "statuses": statuses}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", default="1,2,4", help="worker-process counts, ascending")
    ap.add_argument("--jobs", type=int, default=16, help="jobs per round")
    ap.add_argument("--limits", default="0.5,1.0", help="time limits (s) the jobs cycle through")
    args = ap.parse_args()
    sizes = [int(x) for x in args.workers.split(",")]
    limits = [float(x) for x in args.limits.split(",")]

    import httpx
    import redis

    from services.stores.api_keys import ApiKeyStore
    from services.stores.embedded import EmbeddedRedis

    rows: list[tuple[int, dict[str, Any]]] = []
    procs: list[subprocess.Popen[bytes]] = []
    with tempfile.TemporaryDirectory(prefix="capstan-scale-") as tmpdir:
        tmp = Path(tmpdir)
        server = EmbeddedRedis(tmp / "redis")
        server.start()
        try:
            env = _env(server.url, tmp / "data")
            client = redis.Redis.from_url(server.url, decode_responses=True)
            token = ApiKeyStore(client).create("bench", {"plans:read", "plans:write"})[0]
            api, url = _start_api(env, tmp)
            procs.append(api)
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                try:
                    if httpx.get(url + "/healthz", timeout=1).status_code == 200:
                        break
                except httpx.HTTPError:
                    pass
                time.sleep(0.2)
            for n in sizes:
                while len(procs) - 1 < n:
                    procs.append(_start_worker(env, tmp, len(procs)))
                _wait_workers(client, n)
                _round(url, token, client, 2, limits)  # warm: first jobs of new workers
                rows.append((n, _round(url, token, client, args.jobs, limits)))
        finally:
            for p in reversed(procs):
                p.terminate()
            for p in reversed(procs):
                try:
                    p.wait(30)
                except subprocess.TimeoutExpired:
                    p.kill()
            server.stop()

    cmd = "python " + " ".join(
        shlex.quote(a) for a in [os.path.relpath(__file__, REPO), *sys.argv[1:]]
    )
    print(f"command: {cmd}")
    print(
        f"machine: {os.cpu_count()} cores, CPU pressure avg60 {cpu_pressure()} (shared: "
        f"figures taken under other users' load); {args.jobs} jobs per round, time limits "
        f"{args.limits} s, objectives force/length alternating; one API, workers -c 1"
    )
    print("workers  jobs/min  first-solution s p50/p95   redis cmds/job  redis cmds/s  statuses")
    for n, r in rows:
        per_min = args.jobs * 60.0 / r["wall_s"]
        fs = r["first_s"]
        print(
            f"{n:7d}  {per_min:8.1f}  {percentile(fs, 50):7.2f} / {percentile(fs, 95):5.2f}"
            f"      {r['calls'] / args.jobs:12.0f}  {r['calls'] / r['wall_s']:12.0f}  "
            f"{r['statuses']}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
