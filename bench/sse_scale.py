"""Many concurrent SSE streams against one planning API process.

Starts an embedded Redis and one API process (uvicorn, no worker), creates ``--plans`` plans
for one tenant, then opens ``--streams`` event streams over them at once (raw sockets, spread
round robin over the plans). Reports the time from connecting to the response headers (median,
p99, how many got none within ``--header-timeout``), the latency of another tenant's
``GET /v1/plans/{id}`` while every stream is open, and the Redis connections (CLIENT LIST,
minus the benchmark's own) before, during and after the streams. The plans' final events are
then written to Redis as a worker would, which ends every stream.

The stream caps are raised to ``--streams`` (they are per key and tenant, and this is one
tenant) unless ``--default-caps``. ``--repo`` runs the API from another checkout (e.g. the
main branch) with the same client, for a before/after comparison.

    .venv/bin/python bench/sse_scale.py --streams 500
    .venv/bin/python bench/sse_scale.py --streams 2000 --repo /work/main
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shlex
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SCENE: dict[str, Any] = {
    "workspace": {"min_mm": [0, 0, 0], "max_mm": [60, 60, 100]},
    "spheres": [{"center_mm": [30, 30, 50], "radius_mm": 6.0}],
    "target": {"position_mm": [30, 30, 92], "approach_direction": [0, 0, 1]},
    "insertion": {"position_mm": [30, 30, 4], "max_angle_deg": 45},
    "objective": "length",
    "time_limit_s": 1.0,
}


def percentile(values: list[float], q: float) -> float:
    xs = sorted(values)
    if not xs:
        return float("nan")
    k = min(len(xs) - 1, max(0, round(q / 100 * (len(xs) - 1))))
    return xs[k]


def cpu_pressure() -> str:
    try:
        line = Path("/proc/pressure/cpu").read_text().splitlines()[0]
    except OSError:
        return "n/a"
    return line.split("avg60=")[1].split()[0] + "%"


def start_api(repo: Path, redis_url: str, env_extra: dict[str, str], log: Path) -> tuple[Any, str]:
    import httpx

    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    sock.listen(4096)
    sock.set_inheritable(True)
    port = sock.getsockname()[1]
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAPSTAN_")}
    env.update(
        {
            "REDIS_URL": redis_url,
            "CAPSTAN_LOG_LEVEL": "warning",
            "CAPSTAN_DATA_DIR": str(log.parent),
            "PYTHONPATH": str(repo),
            **env_extra,
        }
    )
    fh = log.open("wb")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "uvicorn",
            "--factory",
            "api.planning_app:create_app",
            "--fd",
            str(sock.fileno()),
            "--log-level",
            "warning",
            "--no-access-log",
        ],
        env=env,
        cwd=repo,
        stdout=fh,
        stderr=subprocess.STDOUT,
        pass_fds=(sock.fileno(),),
        start_new_session=True,
    )
    sock.close()
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(log.read_text()[-3000:])
        try:
            if httpx.get(url + "/livez", timeout=1).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise TimeoutError("API did not start")


class Stream:
    def __init__(self) -> None:
        self.headers_s: float | None = None
        self.status = 0
        self.ended = asyncio.Event()
        self.writer: asyncio.StreamWriter | None = None


async def open_stream(port: int, path: str, token: str, timeout_s: float) -> Stream:
    s = Stream()
    t0 = time.perf_counter()
    try:
        reader, writer = await asyncio.wait_for(asyncio.open_connection("127.0.0.1", port), 30)
        s.writer = writer
        writer.write(
            f"GET {path} HTTP/1.1\r\nHost: bench\r\nAuthorization: Bearer {token}\r\n"
            "Accept: text/event-stream\r\n\r\n".encode()
        )
        head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), timeout_s)
    except (TimeoutError, OSError, asyncio.IncompleteReadError):
        s.ended.set()
        return s
    s.headers_s = time.perf_counter() - t0
    s.status = int(head.split(b" ", 2)[1])
    if s.status != 200:
        s.ended.set()
        return s

    async def drain() -> None:
        tail = b""
        try:
            while True:
                chunk = await reader.read(65536)
                if not chunk:
                    break
                tail = (tail + chunk)[-4096:]
                if b'"final": true' in tail or b'"final":true' in tail:
                    break
        except OSError:
            pass
        s.ended.set()

    asyncio.get_running_loop().create_task(drain())
    return s


def redis_connections(client: Any) -> int:
    return len(client.client_list()) - 1  # minus this benchmark's own


async def run(args: argparse.Namespace, api_url: str, rc: Any, tokens: dict[str, str]) -> dict:
    import httpx

    from services.stores.keys import get_keys

    keys = get_keys()
    port = int(api_url.rsplit(":", 1)[1])
    async with httpx.AsyncClient(base_url=api_url, timeout=60) as c:
        auth = {"Authorization": f"Bearer {tokens['bench']}"}
        plans = []
        for i in range(args.plans):
            r = await c.post("/v1/plans", json={**SCENE, "seed": i + 1}, headers=auth)
            r.raise_for_status()
            plans.append(r.json()["id"])
        other_auth = {"Authorization": f"Bearer {tokens['other']}"}
        other = (await c.post("/v1/plans", json=SCENE, headers=other_auth)).json()["id"]
        before = redis_connections(rc)

        t_open = time.perf_counter()
        streams = await asyncio.gather(
            *(
                open_stream(
                    port,
                    f"/v1/plans/{plans[i % len(plans)]}/events",
                    tokens["bench"],
                    args.header_timeout,
                )
                for i in range(args.streams)
            )
        )
        open_wall_s = time.perf_counter() - t_open
        other_ms = []
        async with httpx.AsyncClient(base_url=api_url, timeout=120) as oc:
            for _ in range(args.other_gets):
                t0 = time.perf_counter()
                r = await oc.get(f"/v1/plans/{other}", headers=other_auth)
                other_ms.append((time.perf_counter() - t0) * 1000)
                assert r.status_code == 200, r.text
                await asyncio.sleep(0.05)
        during = redis_connections(rc)

        final = json.dumps({"status": "cancelled", "message": "cancelled", "final": True})
        for p in plans:
            rc.xadd(keys.plan_events("bench", p), {"type": "status", "data": final})
        t_end = time.perf_counter()
        await asyncio.wait_for(asyncio.gather(*(s.ended.wait() for s in streams)), 300)
        end_wall_s = time.perf_counter() - t_end
        for s in streams:
            if s.writer is not None:
                s.writer.close()
        await asyncio.sleep(3.0)
        after = redis_connections(rc)
    ok = [s.headers_s * 1000 for s in streams if s.status == 200 and s.headers_s is not None]
    return {
        "opened": sum(1 for s in streams if s.status == 200),
        "refused_429": sum(1 for s in streams if s.status == 429),
        "no_headers": sum(1 for s in streams if s.headers_s is None),
        "other_status": sorted({s.status for s in streams} - {0, 200, 429}),
        "headers_ms": ok,
        "open_wall_s": open_wall_s,
        "end_wall_s": end_wall_s,
        "other_ms": other_ms,
        "connections": (before, during, after),
    }


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--streams", type=int, default=500)
    ap.add_argument("--plans", type=int, default=20, help="plans the streams are spread over")
    ap.add_argument("--header-timeout", type=float, default=60.0)
    ap.add_argument("--other-gets", type=int, default=20)
    ap.add_argument("--default-caps", action="store_true", help="keep the stream caps' defaults")
    ap.add_argument("--repo", type=Path, default=REPO, help="checkout to run the API from")
    ap.add_argument(
        "--api-env", action="append", default=[], metavar="NAME=VALUE", help="API setting"
    )
    args = ap.parse_args()

    import redis

    from services.stores.api_keys import ApiKeyStore
    from services.stores.embedded import EmbeddedRedis

    env_extra = {}
    if not args.default_caps:
        env_extra = {
            "CAPSTAN_SSE_MAX_STREAMS_PER_KEY": str(args.streams),
            "CAPSTAN_SSE_MAX_STREAMS_PER_TENANT": str(args.streams),
        }
    env_extra["CAPSTAN_RATE_LIMIT_PER_MINUTE"] = str(max(1200, 4 * args.streams))
    env_extra.update(item.split("=", 1) for item in args.api_env)
    with tempfile.TemporaryDirectory(prefix="capstan-sse-scale-") as tmp:
        server = EmbeddedRedis(Path(tmp) / "redis")
        server.start()
        proc = None
        try:
            rc = redis.Redis.from_url(server.url, decode_responses=True)
            store = ApiKeyStore(rc)
            tokens = {
                t: store.create(t, {"plans:read", "plans:write"})[0] for t in ("bench", "other")
            }
            proc, api_url = start_api(
                args.repo.resolve(), server.url, env_extra, Path(tmp) / "api.log"
            )
            res = asyncio.run(run(args, api_url, rc, tokens))
            rc.close()
        finally:
            if proc is not None:
                proc.terminate()
                proc.wait(30)
            server.stop()
    cmd = "python " + " ".join(
        shlex.quote(a) for a in [os.path.relpath(__file__, REPO), *sys.argv[1:]]
    )
    h = res["headers_ms"]
    o = res["other_ms"]
    before, during, after = res["connections"]
    print(f"command: {cmd}")
    print(f"api code: {args.repo.resolve()}")
    print(
        f"streams: {args.streams} over {args.plans} plans of one tenant; opened {res['opened']}, "
        f"429 {res['refused_429']}, no headers within {args.header_timeout:g} s "
        f"{res['no_headers']}, other statuses {res['other_status'] or 'none'} "
        f"(all opened in {res['open_wall_s']:.1f} s)"
    )
    if h:
        print(
            f"time to headers: median {statistics.median(h):.1f} ms, "
            f"p99 {percentile(h, 99):.1f} ms, max {max(h):.1f} ms"
        )
    print(
        f"other tenant's GET while all are open ({len(o)} sequential): median "
        f"{statistics.median(o):.1f} ms, max {max(o):.1f} ms"
    )
    print(f"final events to every stream ended: {res['end_wall_s']:.2f} s")
    print(f"redis connections: before {before}, during {during}, after {after}")
    print(
        f"machine: load average {os.getloadavg()[0]:.1f}, CPU pressure (some, 60 s) "
        f"{cpu_pressure()}, {os.cpu_count()} CPUs"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
