"""Latency from a solution found in a worker to its arrival at an SSE client.

Starts the real stack (embedded Redis, planning API under uvicorn, one Celery worker process
with 2 planning processes), then a *second process* submits short planning jobs and follows
each job's ``/events`` stream, recording the arrival time of every solution event. The worker
stamps each solution's stream entry with the wall time at which the planner reported it
(``found_at``); latency = arrival - found_at (same host clock). Runs until ``--solutions``
solutions have arrived. Target: p99 <= 50 ms.

    .venv/bin/python bench/sse_latency.py --solutions 1000
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shlex
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SCENE: dict[str, Any] = {
    "workspace": {"min_mm": [0, 0, 0], "max_mm": [80, 80, 130]},
    "spheres": [
        {"center_mm": [40, 40, 65], "radius_mm": 9.0},
        {"center_mm": [52, 30, 40], "radius_mm": 5.0},
        {"center_mm": [28, 50, 95], "radius_mm": 6.0},
        {"center_mm": [50, 52, 88], "radius_mm": 4.0},
    ],
    "target": {"position_mm": [40, 40, 120], "approach_direction": [0, 0, 1]},
    "insertion": {"position_mm": [40, 40, 5], "max_angle_deg": 40},
    "objective": "force",
    "parameter_set": "default",
}


def cpu_pressure() -> str:
    """Share of time some runnable task waited for a CPU (Linux PSI, last 60 s): context for
    tail latencies on a shared machine."""
    try:
        line = Path("/proc/pressure/cpu").read_text().splitlines()[0]
    except OSError:
        return "n/a"
    return line.split("avg60=")[1].split()[0] + "%"


def percentile(values: list[float], q: float) -> float:
    xs = sorted(values)
    if not xs:
        return float("nan")
    k = min(len(xs) - 1, max(0, round(q / 100 * (len(xs) - 1))))
    return xs[k]


# --------------------------------------------------------------------------- client process


async def client_main(
    api: str, token: str, want: int, time_limit_s: float, in_flight: int, out: str
) -> None:
    import httpx

    arrivals: list[tuple[str, str, float]] = []  # (plan_id, event id, arrival unix s)
    got = 0
    headers = {"Authorization": f"Bearer {token}"}
    sem = asyncio.Semaphore(in_flight)
    seed = 0
    done = asyncio.Event()

    async def one(client: httpx.AsyncClient, seed: int) -> None:
        nonlocal got
        async with sem:
            if done.is_set():
                return
            body = {**SCENE, "seed": seed, "time_limit_s": time_limit_s}
            r = await client.post("/v1/plans", json=body)
            r.raise_for_status()
            plan_id = r.json()["id"]
            async with client.stream("GET", f"/v1/plans/{plan_id}/events", timeout=60) as resp:
                event, eid = "", ""
                async for line in resp.aiter_lines():
                    if line.startswith("id: "):
                        eid = line[4:]
                    elif line.startswith("event: "):
                        event = line[7:]
                    elif line.startswith("data: "):
                        now = time.time()
                        if event == "solution":
                            arrivals.append((plan_id, eid, now))
                            got += 1
                        elif event == "status" and '"final":true' in line:
                            break
            if got >= want:
                done.set()

    limits = httpx.Limits(max_connections=in_flight * 2 + 4)
    async with httpx.AsyncClient(
        base_url=api, headers=headers, limits=limits, timeout=30
    ) as client:
        tasks: list[asyncio.Task[None]] = []
        while not done.is_set():
            while len([t for t in tasks if not t.done()]) < in_flight * 2 and not done.is_set():
                tasks.append(asyncio.create_task(one(client, seed)))
                seed += 1
            await asyncio.sleep(0.05)
        await asyncio.gather(*tasks, return_exceptions=True)
    Path(out).write_text(json.dumps(arrivals))


# --------------------------------------------------------------------------- supervisor


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--solutions", type=int, default=1000)
    ap.add_argument("--time-limit", type=float, default=1.0, help="seconds per planning job")
    ap.add_argument("--planners", type=int, default=2, help="worker processes planning in parallel")
    ap.add_argument(
        "--client", nargs=5, metavar=("API", "TOKEN", "N", "TL", "OUT"), help=argparse.SUPPRESS
    )
    args = ap.parse_args()
    if args.client:
        api, token, n, tl, out = args.client
        asyncio.run(client_main(api, token, int(n), float(tl), args.planners, out))
        return 0

    import redis

    from services.cli.serve import Stack
    from services.settings import Settings
    from services.stores.api_keys import ApiKeyStore
    from services.stores.keys import get_keys

    with tempfile.TemporaryDirectory(prefix="capstan-bench-") as tmp:
        os.environ.pop("REDIS_URL", None)
        settings = Settings(data_dir=Path(tmp), redis_url=None)
        stack = Stack(settings, 0, 0, worker_concurrency=args.planners, quiet=True)
        stop = threading.Event()
        try:
            stack.start()
            rc = redis.Redis.from_url(stack.redis_url, decode_responses=True)
            token, _ = ApiKeyStore(rc).create("bench", {"plans:read", "plans:write"})
            out = Path(tmp) / "arrivals.json"
            t0 = time.monotonic()
            subprocess.run(
                [
                    sys.executable,
                    __file__,
                    "--planners",
                    str(args.planners),
                    "--client",
                    stack.api_url,
                    token,
                    str(args.solutions),
                    str(args.time_limit),
                    str(out),
                ],
                check=True,
            )
            wall = time.monotonic() - t0
            arrivals = json.loads(out.read_text())
            keys = get_keys()
            lat_ms: list[float] = []
            for plan_id, eid, arrived in arrivals:
                entries = rc.xrange(keys.plan_events("bench", plan_id), min=eid, max=eid)
                found_at = float(entries[0][1]["found_at"])  # type: ignore[index]
                lat_ms.append((arrived - found_at) * 1000.0)
            rc.close()
        finally:
            stop.set()
            stack.stop()
    n = len(lat_ms)
    cmd = "python " + " ".join(
        shlex.quote(a) for a in [os.path.relpath(__file__, REPO), *sys.argv[1:]]
    )
    print(f"command: {cmd}")
    print(
        f"solutions measured: {n} over {wall:.1f} s ({args.planners} planning processes, "
        f"{args.time_limit:g} s jobs, SSE client in a second process)"
    )
    print(
        f"latency found-in-worker -> SSE client: p50 {percentile(lat_ms, 50):.2f} ms, "
        f"p90 {percentile(lat_ms, 90):.2f} ms, p99 {percentile(lat_ms, 99):.2f} ms, "
        f"max {max(lat_ms):.2f} ms"
    )
    print(
        f"machine: load average {os.getloadavg()[0]:.1f}, CPU pressure (some, 60 s) "
        f"{cpu_pressure()}, {os.cpu_count()} CPUs"
    )
    ok = n >= args.solutions and percentile(lat_ms, 99) <= 50.0
    print(f"target p99 <= 50 ms: {'met' if ok else 'NOT met'}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
