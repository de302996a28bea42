"""``GET /v1/plans/{id}`` latency under 100 concurrent pollers while 2 workers plan.

Starts the real stack (embedded Redis, planning API under uvicorn, a Celery worker with 2
planning processes), submits long planning jobs so both planning processes stay busy, then a
*second process* runs ``--pollers`` concurrent pollers (asyncio, keep-alive connections), each
GETting a running job's status every ``--interval`` seconds for ``--duration`` seconds.
Reports p50/p99/max latency and the error count. Target: p99 <= 25 ms, no errors.

``--repeat N`` measures N windows back to back against the same running jobs and reports each
window and the median of their p99s (tails on a shared VM vary a lot from window to window).
A *scheduler-noise probe* runs beside each window: a process that sleeps 5 ms in a loop and
records how late it wakes up. Its lateness owes nothing to Capstan (it touches no socket), so
it shows how much of the API's tail the machine itself imposes.

    .venv/bin/python bench/poll_load.py --pollers 100 --interval 0.25 --duration 20 --repeat 5
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.sse_latency import SCENE, cpu_pressure, percentile  # noqa: E402


class _Conn:
    """Minimal HTTP/1.1 keep-alive client: the load generator must not be the bottleneck
    (httpx's async pool costs more CPU per request than the API under test)."""

    def __init__(self, host: str, port: int, headers: str) -> None:
        self.host, self.port, self.headers = host, port, headers
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def get(self, path: str) -> tuple[int, bytes]:
        if self.writer is None:
            self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        assert self.reader is not None
        self.writer.write(
            f"GET {path} HTTP/1.1\r\nHost: {self.host}\r\n{self.headers}\r\n".encode()
        )
        head = await self.reader.readuntil(b"\r\n\r\n")
        lines = head.decode("latin-1").split("\r\n")
        code = int(lines[0].split()[1])
        length = 0
        for line in lines[1:]:
            name, _, value = line.partition(":")
            if name.lower() == "content-length":
                length = int(value)
        body = await self.reader.readexactly(length)
        return code, body


async def client_main(
    api: str,
    token: str,
    plan_ids: list[str],
    pollers: int,
    interval_s: float,
    duration_s: float,
    out: str,
) -> None:
    lat_ms: list[float] = []
    errors: dict[str, int] = {}
    statuses: set[str] = set()
    hostport = api.split("//", 1)[1]
    host, port = hostport.rsplit(":", 1)
    headers = f"Authorization: Bearer {token}\r\nAccept: application/json\r\n"
    end = time.monotonic() + duration_s

    async def poller(i: int) -> None:
        conn = _Conn(host, int(port), headers)
        await asyncio.sleep(interval_s * i / pollers)  # spread the phases
        path = f"/v1/plans/{plan_ids[i % len(plan_ids)]}"
        nxt = time.monotonic()
        while time.monotonic() < end:
            t0 = time.perf_counter()
            try:
                code, body = await conn.get(path)
                dt = (time.perf_counter() - t0) * 1000.0
                if code != 200:
                    errors[str(code)] = errors.get(str(code), 0) + 1
                else:
                    statuses.add(json.loads(body)["status"])
                    lat_ms.append(dt)
            except (OSError, asyncio.IncompleteReadError, ValueError) as exc:
                errors[type(exc).__name__] = errors.get(type(exc).__name__, 0) + 1
                conn = _Conn(host, int(port), headers)
            nxt += interval_s
            await asyncio.sleep(max(0.0, nxt - time.monotonic()))

    await asyncio.gather(*(poller(i) for i in range(pollers)))
    Path(out).write_text(
        json.dumps({"lat_ms": lat_ms, "errors": errors, "statuses": sorted(statuses)})
    )


def _tree_cpu_s(proc: Any) -> float:
    """User+system CPU seconds of a process and its children (uvicorn --workers)."""
    total = 0.0
    for p in [proc, *proc.children(recursive=True)]:
        t = p.cpu_times()
        total += t.user + t.system
    return total


def probe_main(duration_s: float, out: str) -> None:
    """Wake-up lateness of a bare sleeping loop (ms): the machine's own scheduling noise."""
    late: list[float] = []
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        t0 = time.perf_counter()
        time.sleep(0.005)
        late.append((time.perf_counter() - t0 - 0.005) * 1000.0)
    Path(out).write_text(json.dumps(late))


def _window(
    args: argparse.Namespace, api_url: str, token: str, ids: list[str], tmp: str, index: int
) -> tuple[dict[str, Any], list[float]]:
    """One measured window: the pollers' process and the noise probe, side by side."""
    out = Path(tmp) / f"poll-{index}.json"
    probe_out = Path(tmp) / f"probe-{index}.json"
    probe = subprocess.Popen(
        [sys.executable, __file__, "--probe", str(args.duration), str(probe_out)]
    )
    subprocess.run(
        [
            sys.executable,
            __file__,
            "--pollers",
            str(args.pollers),
            "--interval",
            str(args.interval),
            "--duration",
            str(args.duration),
            "--client",
            api_url,
            token,
            ",".join(ids),
            str(out),
        ],
        check=True,
    )
    probe.wait(timeout=args.duration + 30)
    return json.loads(out.read_text()), json.loads(probe_out.read_text())


def _probe_summary(late: list[float]) -> str:
    return (
        f"noise probe (5 ms sleeps): p99 late {percentile(late, 99):.2f} ms, "
        f"max {max(late):.1f} ms, {sum(1 for x in late if x > 20.0)} wake-ups > 20 ms late"
    )


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--pollers", type=int, default=100)
    ap.add_argument(
        "--interval", type=float, default=0.25, help="seconds between one poller's GETs"
    )
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--planners", type=int, default=2)
    ap.add_argument("--api-processes", type=int, default=1, help="uvicorn worker processes")
    ap.add_argument("--repeat", type=int, default=1, help="measured windows, back to back")
    ap.add_argument(
        "--renice",
        type=int,
        default=0,
        help="niceness for Redis, API and load generator (e.g. -5 as root: shields the "
        "measurement from unrelated CPU-bound processes on a shared machine)",
    )
    ap.add_argument(
        "--client", nargs=4, metavar=("API", "TOKEN", "IDS", "OUT"), help=argparse.SUPPRESS
    )
    ap.add_argument("--probe", nargs=2, metavar=("SECONDS", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.probe:
        probe_main(float(args.probe[0]), args.probe[1])
        return 0
    if args.client:
        api, token, ids, out = args.client
        asyncio.run(
            client_main(api, token, ids.split(","), args.pollers, args.interval, args.duration, out)
        )
        return 0

    import httpx
    import psutil
    import redis

    from services.cli.serve import Stack
    from services.settings import Settings
    from services.stores.api_keys import ApiKeyStore

    with tempfile.TemporaryDirectory(prefix="capstan-bench-") as tmp:
        os.environ.pop("REDIS_URL", None)
        os.environ["CAPSTAN_RATE_LIMIT_PER_MINUTE"] = "0"  # measure the API, not the limiter
        settings = Settings(data_dir=Path(tmp), redis_url=None)
        stack = Stack(
            settings,
            0,
            0,
            worker_concurrency=max(1, args.planners),
            quiet=True,
            api_processes=args.api_processes,
        )
        try:
            stack.start()
            rc = redis.Redis.from_url(stack.redis_url, decode_responses=True)
            token, _ = ApiKeyStore(rc).create("bench", {"plans:read", "plans:write"})
            rc.close()
            h = {"Authorization": f"Bearer {token}"}
            ids = []
            # --planners 0: a baseline polling one finished job with the workers idle
            want = "running" if args.planners else "succeeded"
            for seed in range(max(1, args.planners)):
                limit_s = args.duration * args.repeat + 30 if args.planners else 0.5
                body = {**SCENE, "seed": seed, "time_limit_s": limit_s}
                r = httpx.post(stack.api_url + "/v1/plans", json=body, headers=h)
                r.raise_for_status()
                ids.append(r.json()["id"])
            deadline = time.monotonic() + 30
            while any(
                httpx.get(f"{stack.api_url}/v1/plans/{i}", headers=h).json()["status"] != want
                for i in ids
            ):
                if time.monotonic() > deadline:
                    raise RuntimeError("jobs did not start")
                time.sleep(0.1)
            api_proc = psutil.Process(next(c.proc.pid for c in stack.children if c.name == "api"))
            if args.renice:
                redis_pid = stack.embedded.proc.pid
                for p in [api_proc, *api_proc.children(recursive=True), psutil.Process(redis_pid)]:
                    p.nice(args.renice)
                os.nice(args.renice - os.nice(0))  # the load generator inherits it
            cpu0, load0 = _tree_cpu_s(api_proc), os.getloadavg()[0]
            t_run = time.monotonic()
            windows = [_window(args, stack.api_url, token, ids, tmp, i) for i in range(args.repeat)]
            api_cpu = (_tree_cpu_s(api_proc) - cpu0) / (time.monotonic() - t_run)
            still = [
                httpx.get(f"{stack.api_url}/v1/plans/{i}", headers=h).json()["status"] for i in ids
            ]
            for i in ids:
                httpx.post(f"{stack.api_url}/v1/plans/{i}/cancel", headers=h)
        finally:
            stack.stop()
    cmd = "python " + " ".join(
        shlex.quote(a) for a in [os.path.relpath(__file__, REPO), *sys.argv[1:]]
    )
    print(f"command: {cmd}")
    statuses = sorted({st for res, _ in windows for st in res["statuses"]})
    print(
        f"{args.pollers} pollers every {args.interval:g} s from a second process, "
        f"{args.repeat} window(s) of {args.duration:g} s, while {args.planners} planning "
        f"processes ran (statuses seen: {','.join(statuses)}; at the end: {','.join(still)})"
    )
    p99s: list[float] = []
    n_err = 0
    for i, (res, late) in enumerate(windows):
        lat = res["lat_ms"]
        errs = sum(res["errors"].values())
        n_err += errs
        p99s.append(percentile(lat, 99))
        print(
            f"window {i + 1}: GET /v1/plans/{{id}} n={len(lat)} "
            f"({len(lat) / args.duration:.0f} req/s) p50 {percentile(lat, 50):.2f} ms, "
            f"p90 {percentile(lat, 90):.2f} ms, p99 {p99s[-1]:.2f} ms, max {max(lat):.2f} ms; "
            f"errors {errs} {res['errors'] or ''}| {_probe_summary(late)}"
        )
    median_p99 = statistics.median(p99s)
    pooled = [x for res, _ in windows for x in res["lat_ms"]]
    print(
        f"median of the windows' p99: {median_p99:.2f} ms (pooled p99 "
        f"{percentile(pooled, 99):.2f} ms over n={len(pooled)}); errors {n_err}"
    )
    print(
        f"API ({args.api_processes} process(es)) CPU {100 * api_cpu:.0f}% of one core; "
        f"renice {args.renice}; machine load average {load0:.1f} at start, "
        f"{os.getloadavg()[0]:.1f} at end "
        f"({os.cpu_count()} CPUs); CPU pressure (some, 60 s) {cpu_pressure()}"
    )
    ok = n_err == 0 and median_p99 <= 25.0
    print(f"target p99 <= 25 ms and no errors: {'met' if ok else 'NOT met'} (median window)")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
