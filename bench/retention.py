"""Redis bytes per finished plan, before and after retention, and used_memory over many plans.

1. Compiles the kernels as a worker does at start, then runs the numerical core
   (``run_anytime``) once per ``--time-limits`` entry on a two-sphere
   scene with the force objective, recording what a worker would store: every improved
   solution and every progress report.
2. Writes each recorded job into a private embedded Redis and reads ``MEMORY USAGE`` of its
   keys (hash, event stream, solutions list):

   * ``before``: the layout this repository stored before retention, written here with
     plain commands: each solution body in the list and again in its stream entry, every
     progress event kept, no TTL;
   * ``full`` / ``final``: through ``PlanStore``'s scripts, the path a worker takes (body
     once, progress events dropped at the final transition; ``final`` keeps only the best
     solution).

3. Replays the shortest job ``--plans`` times through ``PlanStore`` at ``--rate`` plans per
   second, once with a TTL of ``--ttl`` seconds (sweeping the listings every
   ``--sweep-every`` plans, as the worker's reaper does) and once without retention, printing
   ``used_memory`` every ``--plans // 10`` plans. With retention it stays flat after the first
   TTL; without it grows by the bytes per plan.

    .venv/bin/python bench/retention.py --time-limits 0.2,5 --plans 1000 --ttl 2
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import redis  # noqa: E402

from services.stores.keys import RedisKeys, new_id  # noqa: E402
from services.stores.plans import PlanStore, Retention, sweep_expired_plans  # noqa: E402

TENANT = "bench"


@dataclass
class RecordedJob:
    time_limit_s: float
    problem_json: str
    solutions: list[tuple[float, str, float | None, float]]
    """(cost, solution JSON, force, length) in the order found."""
    progress: list[tuple[str, float]]
    """(progress JSON, elapsed s), interleaved after solutions by ``order``."""
    order: list[str]
    """'s' / 'p' per report, in the order the planner made them."""


def record_job(time_limit_s: float, seed: int) -> RecordedJob:
    from schemas.forcemodel import FrictionParameters
    from schemas.planning import PlanningProblem, Progress, Solution
    from services.forcemodel.presets import get_preset
    from services.planning.anytime import run_anytime

    problem = PlanningProblem.model_validate(
        {
            "workspace": {"min_mm": [0, 0, 0], "max_mm": [60, 60, 100]},
            "spheres": [
                {"center_mm": [30, 30, 50], "radius_mm": 6.0},
                {"center_mm": [42, 22, 30], "radius_mm": 4.0},
            ],
            "target": {"position_mm": [30, 30, 92], "approach_direction": [0, 0, 1]},
            "insertion": {"position_mm": [30, 30, 4], "max_angle_deg": 45},
            "objective": "force",
            "time_limit_s": time_limit_s,
            "seed": seed,
            "friction": FrictionParameters.from_model(get_preset("shear-double")).model_dump(),
        }
    )
    job = RecordedJob(time_limit_s, problem.model_dump_json(), [], [], [])

    def on_solution(sol: Solution) -> None:
        force = sol.cost.max_normal_force_mN_per_mm
        assert force is not None
        job.solutions.append((force, sol.model_dump_json(), force, sol.cost.length_mm))
        job.order.append("s")

    def on_progress(p: Progress) -> None:
        job.progress.append((p.model_dump_json(), p.elapsed_s))
        job.order.append("p")

    run_anytime(problem, on_solution=on_solution, on_progress=on_progress)
    return job


def write_before(client: redis.Redis, keys: RedisKeys, job: RecordedJob) -> list[str]:
    """The layout before retention, with plain commands (see the module docstring)."""
    pid = new_id("plan")
    h, ev, sl = (
        keys.plan(TENANT, pid),
        keys.plan_events(TENANT, pid),
        keys.plan_solutions(TENANT, pid),
    )
    now = repr(time.time())
    client.hset(
        h,
        mapping={
            "id": pid, "tenant": TENANT, "status": "queued", "objective": "force",
            "created_at": now, "updated_at": now, "message": "queued", "anatomy_id": "",
            "parameter_set": "", "problem": job.problem_json,
            "time_limit_s": repr(job.time_limit_s), "attempt": "1", "crashes": "0",
            "solution_count": "0", "body_sha256": "0" * 64, "index_member": "0" * 16 + ":" + pid,
        },
    )  # fmt: skip
    status = {"status": "queued", "message": "accepted", "final": False}
    client.xadd(ev, {"type": "status", "data": json.dumps(status)})
    status = {"status": "running", "message": "attempt 1", "final": False}
    client.xadd(ev, {"type": "status", "data": json.dumps(status)})
    sols, progs = iter(job.solutions), iter(job.progress)
    for i, kind in enumerate(job.order):
        if kind == "s":
            cost, body, force, length = next(sols)
            client.rpush(sl, body)
            client.xadd(ev, {"type": "solution", "data": body, "found_at": now})
            client.hset(
                h,
                mapping={
                    "solution_count": str(i + 1), "best_cost": repr(cost),
                    "best_force": repr(force), "best_length": repr(length),
                },
            )  # fmt: skip
        else:
            prog, elapsed = next(progs)
            client.hset(h, mapping={"progress": prog, "run_s_current": repr(elapsed)})
            client.xadd(ev, {"type": "progress", "data": prog})
    client.hset(h, mapping={"status": "succeeded", "message": "done", "finished_at": now})
    status = {"status": "succeeded", "message": "done", "final": True}
    client.xadd(ev, {"type": "status", "data": json.dumps(status)})
    return [h, ev, sl]


def write_current(
    store: PlanStore, keys: RedisKeys, job: RecordedJob, retention: Retention
) -> list[str]:
    """One job through PlanStore's scripts, in the order the planner reported."""
    pid = new_id("plan")
    res = store.submit(
        TENANT, pid, problem_json=job.problem_json, objective="force",
        time_limit_s=job.time_limit_s, body_sha256="0" * 64, anatomy_id=None,
        parameter_set=None, max_active=10**9, idempotency_key_sha256=None,
        idempotency_ttl_s=86400, retention=retention,
    )  # fmt: skip
    assert res.outcome == "ok", res
    started = store.start(TENANT, pid, None, "bench@host:1", 3)
    sols, progs = iter(job.solutions), iter(job.progress)
    seq = 0
    for kind in job.order:
        if kind == "s":
            cost, body, force, length = next(sols)
            code, _ = store.add_solution(
                TENANT, pid, started.attempt, seq, cost, body, force, length
            )
            assert code == 1, code
            seq += 1
        else:
            prog, elapsed = next(progs)
            store.progress(TENANT, pid, started.attempt, prog, elapsed)
    assert store.finish(TENANT, pid, None, started.attempt, "succeeded", "done") == 1
    return [keys.plan(TENANT, pid), keys.plan_events(TENANT, pid), keys.plan_solutions(TENANT, pid)]


def bytes_of(client: redis.Redis, names: list[str]) -> int:
    return sum(int(client.memory_usage(n, samples=0) or 0) for n in names)


def used_memory(client: redis.Redis) -> int:
    info: dict[str, Any] = client.info("memory")
    return int(info["used_memory"])


def flood(
    client: redis.Redis,
    prefix: str,
    job: RecordedJob,
    retention: Retention,
    n_plans: int,
    rate: float,
    sweep_every: int,
) -> list[tuple[int, float, int]]:
    """(plans written, seconds, used_memory) every n_plans // 10 plans."""
    keys = RedisKeys(prefix)
    store = PlanStore(client, keys)
    samples = [(0, 0.0, used_memory(client))]
    t0 = time.monotonic()
    step = max(1, n_plans // 10)
    for i in range(1, n_plans + 1):
        write_current(store, keys, job, retention)
        if i % sweep_every == 0:
            sweep_expired_plans(client, keys)
        if i % step == 0:
            samples.append((i, time.monotonic() - t0, used_memory(client)))
        pause = t0 + i / rate - time.monotonic()
        if pause > 0:
            time.sleep(pause)
    if retention.retain_s > 0:  # and once the last ones have expired
        time.sleep(retention.retain_s + 1.0)
        sweep_expired_plans(client, keys)
        samples.append((n_plans, time.monotonic() - t0, used_memory(client)))
    return samples


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--time-limits", default="0.2,5", help="planner time limits (s), commas")
    ap.add_argument("--plans", type=int, default=1000)
    ap.add_argument("--ttl", type=int, default=2, help="retention (s) of the flood with it on")
    ap.add_argument("--rate", type=float, default=100.0, help="plans per second in the flood")
    ap.add_argument("--sweep-every", type=int, default=200, help="plans between listing sweeps")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    print("command: .venv/bin/python bench/retention.py " + shlex.join(sys.argv[1:]))

    import services.planning
    from services.stores.embedded import EmbeddedRedis

    t = time.monotonic()
    services.planning.warmup(meshes=False)  # as a worker does: no compilation inside a job
    print(f"kernels compiled in {time.monotonic() - t:.1f} s")

    with tempfile.TemporaryDirectory() as tmp:
        server = EmbeddedRedis(Path(tmp))
        server.start()
        client = redis.Redis.from_url(server.url, decode_responses=True)
        try:
            jobs = []
            for limit in (float(x) for x in args.time_limits.split(",")):
                t = time.monotonic()
                jobs.append(record_job(limit, args.seed))
                print(
                    f"recorded a {limit:g} s job: {len(jobs[-1].solutions)} solutions, "
                    f"{len(jobs[-1].progress)} progress reports ({time.monotonic() - t:.1f} s)"
                )
            keys = RedisKeys("bench-size")
            store = PlanStore(client, keys)
            print("\nbytes per finished plan (MEMORY USAGE of hash + events + solutions):")
            print(f"{'job':>8} {'before':>10} {'full':>10} {'final':>10}")
            for job in jobs:
                before = bytes_of(client, write_before(client, keys, job))
                full = bytes_of(
                    client, write_current(store, keys, job, Retention(3600, "full", False))
                )
                final = bytes_of(
                    client, write_current(store, keys, job, Retention(3600, "final", False))
                )
                print(f"{job.time_limit_s:>7g}s {before:>10,} {full:>10,} {final:>10,}")
            client.flushdb()

            short = min(jobs, key=lambda j: j.time_limit_s)
            for label, retention, prefix in (
                (f"retention {args.ttl} s", Retention(args.ttl, "full", False), "bench-ttl"),
                ("no retention", Retention(0, "full", False), "bench-keep"),
            ):
                samples = flood(
                    client, prefix, short, retention, args.plans, args.rate, args.sweep_every
                )
                print(f"\nused_memory, {args.plans} plans of {short.time_limit_s:g} s, {label}:")
                for n, at, used in samples:
                    print(f"  {n:>6} plans  {at:>6.1f} s  {used / 1e6:>8.2f} MB")
                warm = [u for n, at, u in samples if at > 2 * args.ttl]
                if warm:
                    print(
                        f"  after {2 * args.ttl} s: {min(warm) / 1e6:.2f}..{max(warm) / 1e6:.2f} "
                        f"MB; growth over the run {(samples[-1][2] - samples[0][2]) / 1e6:+.2f} MB"
                    )
                left = sum(1 for _ in client.scan_iter(match=f"{prefix}:t:*:plan:*", count=1000))
                listed = client.zcard(RedisKeys(prefix).plan_index(TENANT))
                print(f"  plan keys left {left}, listing entries {listed}")
        finally:
            client.close()
            server.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
