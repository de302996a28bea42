"""Bounded loopback load: many clients polling and streaming while queued jobs run.

Starts the real stack (embedded Redis with AOF, planning API under uvicorn, TWO Celery worker
processes of one planning process each), submits ``--jobs`` planning jobs at once (they queue
behind the two workers), then a *second process* runs ``--clients`` concurrent clients, each
with its own API key (rate limiter on, as in production): half poll ``GET /v1/plans/{id}``
every ``--interval`` s, half follow ``GET /v1/plans/{id}/events`` (SSE) from the first event
to the final one, reconnecting with Last-Event-ID if a stream drops. The load runs until every
job has finished. Then the bench checks every job from the store: final status, solutions
strictly improving with contiguous indices, and for every SSE client that it received exactly
the stored event stream (no gap, no duplicate) and exactly the stored solutions.

Reports errors (any non-200, transport error, or stream ending before its final event),
poll latency p50/p95/p99/max, request and event counts, and the command line.

    .venv/bin/python bench/load.py --clients 200 --jobs 50 --job-seconds 1.5
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.sse_latency import SCENE, percentile  # noqa: E402

TERMINAL = {"succeeded", "no_solution", "failed", "cancelled"}
WARMUP_S = 3.0


# --------------------------------------------------------------------------- client process


class HttpError(Exception):
    """Transport-level failure of the minimal client (counted as an error)."""


class Http1:
    """One keep-alive HTTP/1.1 connection (asyncio streams). The load generator must cost
    less CPU per request than the API it measures, which httpx's async pool does not."""

    def __init__(self, host: str, port: int, auth: str) -> None:
        self.host, self.port, self.auth = host, port, auth
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def _send(self, path: str, extra: str = "") -> tuple[int, dict[str, str]]:
        if self.writer is None:
            self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        assert self.reader is not None
        self.writer.write(
            f"GET {path} HTTP/1.1\r\nHost: {self.host}:{self.port}\r\n"
            f"Authorization: Bearer {self.auth}\r\n{extra}\r\n".encode()
        )
        head = await self.reader.readuntil(b"\r\n\r\n")
        lines = head.decode("latin-1").split("\r\n")
        status = int(lines[0].split()[1])
        headers = {}
        for line in lines[1:]:
            name, sep, value = line.partition(":")
            if sep:
                headers[name.strip().lower()] = value.strip()
        return status, headers

    async def get(self, path: str) -> tuple[int, bytes]:
        try:
            status, headers = await self._send(path)
            assert self.reader is not None
            body = await self.reader.readexactly(int(headers.get("content-length", "0")))
        except (OSError, asyncio.IncompleteReadError, asyncio.LimitOverrunError) as exc:
            self.close()
            raise HttpError(type(exc).__name__) from exc
        if headers.get("connection", "").lower() == "close":
            self.close()
        return status, body

    async def stream(self, path: str, extra: str) -> Any:
        """Yield the decoded chunks of a chunked response; (status, None) first."""
        try:
            status, headers = await self._send(path, extra)
            assert self.reader is not None
            yield status
            if status != 200 or headers.get("transfer-encoding") != "chunked":
                self.close()
                return
            while True:
                size = int((await self.reader.readuntil(b"\r\n")).strip(), 16)
                data = await self.reader.readexactly(size + 2)
                if size == 0:
                    return
                yield data[:-2]
        except (OSError, asyncio.IncompleteReadError, asyncio.LimitOverrunError, ValueError) as exc:
            self.close()
            raise HttpError(type(exc).__name__) from exc

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
        self.reader = self.writer = None


async def client_main(cfg: dict[str, Any], out: Path) -> None:
    """The load generator (a separate process): pollers and SSE followers."""
    host, port = cfg["api"].split("//", 1)[1].split(":")
    tokens: list[str] = cfg["tokens"]
    plans: list[str] = cfg["plans"]
    interval_s: float = cfg["interval_s"]
    n_stream = len(tokens) // 2
    final_seen: set[str] = set()
    all_done = asyncio.Event()
    lat_ms: list[float] = []
    lat_at: list[float] = []
    errors: dict[str, int] = {}
    streams: list[dict[str, Any]] = []
    counts = {"polls": 0, "events": 0, "reconnects": 0}
    t_begin = time.monotonic()

    def error(kind: str) -> None:
        errors[kind] = errors.get(kind, 0) + 1

    def saw_final(plan_id: str) -> None:
        final_seen.add(plan_id)
        if len(final_seen) == len(plans):
            all_done.set()

    async def poller(i: int) -> None:
        conn = Http1(host, int(port), tokens[i])
        plan_id = plans[i % len(plans)]
        await asyncio.sleep(interval_s * i / len(tokens))  # spread the phases
        nxt = time.monotonic()
        while not all_done.is_set():
            t0 = time.perf_counter()
            try:
                status, body = await conn.get(f"/v1/plans/{plan_id}")
                dt_ms = (time.perf_counter() - t0) * 1000.0
                counts["polls"] += 1
                if status != 200:
                    error(f"poll {status}")
                else:
                    lat_ms.append(dt_ms)
                    lat_at.append(time.monotonic() - t_begin)
                    if json.loads(body)["status"] in TERMINAL:
                        saw_final(plan_id)
            except HttpError as exc:
                error(f"poll {exc}")
            nxt += interval_s
            await asyncio.sleep(max(0.0, nxt - time.monotonic()))
        conn.close()

    async def streamer(i: int) -> None:
        plan_id = plans[i % len(plans)]
        got: dict[str, Any] = {
            "plan": plan_id, "ids": [], "kept_ids": [], "solutions": [], "final": None
        }  # fmt: skip
        streams.append(got)
        t_start = time.monotonic()
        while got["final"] is None and time.monotonic() - t_start < cfg["stream_deadline_s"]:
            conn = Http1(host, int(port), tokens[i])
            extra = ""
            if got["ids"]:
                extra = f"Last-Event-ID: {got['ids'][-1]}\r\n"
                counts["reconnects"] += 1
            buf = b""
            try:
                chunks = conn.stream(f"/v1/plans/{plan_id}/events", extra)
                status = await chunks.__anext__()
                if status != 200:
                    error(f"sse {status}")
                    await asyncio.sleep(0.5)
                    continue
                async for chunk in chunks:
                    buf += chunk
                    while b"\n\n" in buf:
                        raw, buf = buf.split(b"\n\n", 1)
                        ev = {}
                        for line in raw.decode().split("\n"):
                            if line and not line.startswith(":"):
                                name, _, value = line.partition(":")
                                ev[name] = value[1:] if value.startswith(" ") else value
                        if "data" not in ev:
                            continue
                        counts["events"] += 1
                        got["ids"].append(ev["id"])
                        if ev.get("event") != "progress":  # a finished job drops those
                            got["kept_ids"].append(ev["id"])
                        data = json.loads(ev["data"])
                        if ev.get("event") == "solution":
                            got["solutions"].append(data)
                        elif ev.get("event") == "status" and data.get("final"):
                            got["final"] = data["status"]
                            saw_final(plan_id)
            except HttpError as exc:
                error(f"sse {exc}")
            finally:
                conn.close()
        if got["final"] is None:
            error("sse ended without the final event")

    cpu0 = time.process_time()
    await asyncio.gather(
        *(streamer(i) for i in range(n_stream)),
        *(poller(i) for i in range(n_stream, len(tokens))),
    )
    wall_s = time.monotonic() - t_begin
    out.write_text(
        json.dumps(
            {
                "lat_ms": lat_ms,
                "lat_at": lat_at,
                "client_cpu": (time.process_time() - cpu0) / wall_s,
                "errors": errors,
                "streams": streams,
                "counts": counts,
                "wall_s": wall_s,
            }
        )
    )


# ----------------------------------------------------------------------------- orchestrator


def _start_second_worker(stack: Any, tmp: Path) -> subprocess.Popen[bytes]:
    env = dict(os.environ)
    env.update(
        {
            "REDIS_URL": stack.redis_url,
            "CAPSTAN_DATA_DIR": str(stack.settings.data_dir),
            "CAPSTAN_LOG_LEVEL": "warning",
        }
    )
    log = (tmp / "worker-2.log").open("wb")
    return subprocess.Popen(
        [sys.executable, "-m", "celery", "-A", "worker.celery_app", "worker", "-Q", "planning",
         "-c", "1", "-n", f"bench2-{os.getpid()}@%h", "--without-gossip", "--without-mingle",
         "-l", "warning"],
        env=env, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
    )  # fmt: skip


def _wait_workers(redis_url: str, n: int, timeout_s: float = 180) -> None:
    import redis

    from services.stores.keys import get_keys
    from services.stores.workers import live_workers

    client = redis.Redis.from_url(redis_url, decode_responses=True)
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            alive = live_workers(client, get_keys(), 10.0)
            if sum(1 for qs in alive.values() if "planning" in qs) >= n:
                return
            time.sleep(0.2)
    finally:
        client.close()
    raise RuntimeError(f"fewer than {n} planning workers came up")


def _verify(
    api: str, token: str, plans: list[str], res: dict[str, Any], redis_url: str
) -> dict[str, Any]:
    """Every job from the store: final, solutions intact; every stream equal to the store."""
    import httpx
    import redis

    from services.stores.keys import get_keys

    h = {"Authorization": f"Bearer {token}"}
    problems: list[str] = []
    statuses: dict[str, int] = {}
    stored_solutions: dict[str, list[dict[str, Any]]] = {}
    stored_events: dict[str, list[str]] = {}
    rc = redis.Redis.from_url(redis_url, decode_responses=True)
    with httpx.Client(base_url=api, headers=h, timeout=30) as c:
        for pid in plans:
            p = c.get(f"/v1/plans/{pid}").json()
            statuses[p["status"]] = statuses.get(p["status"], 0) + 1
            sols = c.get(f"/v1/plans/{pid}/solutions", params={"limit": 500}).json()["items"]
            stored_solutions[pid] = sols
            if p["status"] not in TERMINAL:
                problems.append(f"{pid} not final: {p['status']}")
            if [s["index"] for s in sols] != list(range(len(sols))) or len(sols) != p[
                "solution_count"
            ]:
                problems.append(f"{pid}: solution indices/count broken")
            costs = [s["cost"]["max_normal_force_mN_per_mm"] for s in sols]
            if any(b >= a for a, b in itertools.pairwise(costs)):
                problems.append(f"{pid}: costs not strictly improving")
            entries: list[tuple[str, Any]] = rc.xrange(  # type: ignore[assignment]
                get_keys().plan_events("bench", pid)
            )
            stored_events[pid] = [eid for eid, _ in entries]
    rc.close()
    for s in res["streams"]:
        pid = s["plan"]
        if s["ids"] != sorted(set(s["ids"]), key=lambda e: tuple(map(int, e.split("-")))):
            problems.append(f"stream of {pid}: events repeated or out of order")
        if s["kept_ids"] != stored_events[pid]:
            problems.append(f"stream of {pid}: events differ from the stored stream")
        if s["solutions"] != stored_solutions[pid]:
            problems.append(f"stream of {pid}: solutions differ from the stored ones")
    return {
        "statuses": statuses,
        "problems": problems,
        "solutions": sum(len(v) for v in stored_solutions.values()),
    }


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--clients", type=int, default=200, help="half poll, half stream")
    ap.add_argument("--jobs", type=int, default=50)
    ap.add_argument("--job-seconds", type=float, default=1.5, help="each job's time_limit_s")
    ap.add_argument("--interval", type=float, default=0.5, help="seconds between polls")
    ap.add_argument("--client", nargs=2, metavar=("CONFIG", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.client:
        cfg = json.loads(Path(args.client[0]).read_text())
        asyncio.run(client_main(cfg, Path(args.client[1])))
        return 0

    import httpx
    import psutil
    import redis

    from services.cli.serve import Stack
    from services.settings import Settings
    from services.stores.api_keys import ApiKeyStore

    with tempfile.TemporaryDirectory(prefix="capstan-load-") as tmpdir:
        tmp = Path(tmpdir)
        os.environ.pop("REDIS_URL", None)
        settings = Settings(data_dir=tmp, redis_url=None)
        stack = Stack(settings, 0, 0, worker_concurrency=1, quiet=True)
        worker2 = None
        try:
            stack.start()
            worker2 = _start_second_worker(stack, tmp)
            _wait_workers(stack.redis_url, 2)
            rc = redis.Redis.from_url(stack.redis_url, decode_responses=True)
            store = ApiKeyStore(rc)
            scopes = {"plans:read", "plans:write"}
            tokens = [store.create("bench", scopes)[0] for _ in range(args.clients)]
            submitter = store.create("bench", scopes)[0]
            rc.close()
            h = {"Authorization": f"Bearer {submitter}"}
            plans = []
            t_submit = time.monotonic()
            with httpx.Client(base_url=stack.api_url, headers=h, timeout=30) as c:
                for seed in range(args.jobs):
                    body = {**SCENE, "seed": seed, "time_limit_s": args.job_seconds}
                    r = c.post("/v1/plans", json=body)
                    r.raise_for_status()
                    plans.append(r.json()["id"])
            cfg = {
                "api": stack.api_url,
                "tokens": tokens,
                "plans": plans,
                "interval_s": args.interval,
                "stream_deadline_s": 60 + args.jobs * args.job_seconds * 2,
            }
            (tmp / "cfg.json").write_text(json.dumps(cfg))
            api_proc = psutil.Process(next(c.proc.pid for c in stack.children if c.name == "api"))
            cpu0 = api_proc.cpu_times()
            out = tmp / "out.json"
            subprocess.run(
                [sys.executable, __file__, "--client", str(tmp / "cfg.json"), str(out)],
                check=True,
            )
            cpu1 = api_proc.cpu_times()
            res = json.loads(out.read_text())
            all_final_s = time.monotonic() - t_submit
            check = _verify(stack.api_url, submitter, plans, res, stack.redis_url)
        finally:
            if worker2 is not None and worker2.poll() is None:
                worker2.terminate()
                try:
                    worker2.wait(20)
                except subprocess.TimeoutExpired:
                    worker2.kill()
            stack.stop()

    lat = res["lat_ms"]
    n_err = sum(res["errors"].values())
    wall = res["wall_s"]
    api_cpu = (cpu1.user + cpu1.system - cpu0.user - cpu0.system) / wall
    cmd = "python " + " ".join(
        shlex.quote(a) for a in [os.path.relpath(__file__, REPO), *sys.argv[1:]]
    )
    print(f"command: {cmd}")
    print(
        f"load: {args.clients} clients from a second process ({args.clients // 2} SSE "
        f"followers, {args.clients - args.clients // 2} pollers every {args.interval:g} s, one "
        f"API key each), {args.jobs} jobs of {args.job_seconds:g} s queued on 2 workers"
    )
    print(
        f"run: {wall:.1f} s until every job was final ({all_final_s:.1f} s from first submit); "
        f"{res['counts']['polls']} polls ({res['counts']['polls'] / wall:.0f}/s), "
        f"{res['counts']['events']} SSE events, {res['counts']['reconnects']} reconnects; "
        f"API process CPU {api_cpu:.0%} of one core"
    )
    print(
        f"poll latency ms: p50 {percentile(lat, 50):.1f}  p95 {percentile(lat, 95):.1f}  "
        f"p99 {percentile(lat, 99):.1f}  max {max(lat) if lat else float('nan'):.1f}  "
        f"({len(lat)} polls)"
    )
    steady = [x for x, at in zip(lat, res["lat_at"], strict=True) if at > WARMUP_S]
    print(
        f"  after the first {WARMUP_S:g} s (200 connections opening, every stream replaying "
        f"its backlog): p50 {percentile(steady, 50):.1f}  p99 {percentile(steady, 99):.1f}  "
        f"max {max(steady) if steady else float('nan'):.1f}; load generator CPU "
        f"{res['client_cpu']:.0%} of one core, machine load average {os.getloadavg()[0]:.1f}"
    )
    print(f"errors: {n_err} {res['errors'] or ''}".rstrip())
    print(
        f"jobs: {check['statuses']}; {check['solutions']} solutions stored; "
        f"{len(res['streams'])} streams checked against the store: "
        f"{'all identical' if not check['problems'] else str(len(check['problems'])) + ' bad'}"
    )
    for p in check["problems"][:10]:
        print(f"  problem: {p}")
    ok = n_err == 0 and not check["problems"] and set(check["statuses"]) <= {"succeeded"}
    print("result: " + ("PASS" if ok else "FAIL"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
