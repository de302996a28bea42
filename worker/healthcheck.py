"""Container health check of a worker: exit 0 iff a worker on this host has a fresh heartbeat
for every queue named on the command line (``python -m worker.healthcheck planning``)."""

from __future__ import annotations

import socket
import sys

from services.settings import get_settings
from services.stores.keys import get_keys
from services.stores.redis_conn import get_redis
from services.stores.workers import live_workers


def main(argv: list[str]) -> int:
    queues = set(argv) or {"planning"}
    host = socket.gethostname()
    try:
        workers = live_workers(get_redis(), get_keys(), get_settings().worker_heartbeat_ttl_s)
    except Exception as exc:
        print(f"unhealthy: redis unreachable ({type(exc).__name__})", file=sys.stderr)
        return 1
    mine = {h: qs for h, qs in workers.items() if f"@{host}:" in h}
    if any(queues <= qs for qs in mine.values()):
        return 0
    print(f"unhealthy: no live worker on {host} for {sorted(queues)}", file=sys.stderr)
    return 1


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
