"""Job leases: the one orphan-reaper scan shared by planning and fitting jobs.

A running job holds a lease key (its attempt number, with a TTL) renewed by the worker that
runs it, and its ``"{tenant} {job_id}"`` member sits in a global running set. When a worker
dies outright (kill -9 of the whole process tree, machine loss) no prefork parent requeues the
message and the broker only redelivers after its visibility timeout; the lease lapses within
seconds instead, and a live worker's reaper re-sends the job. Fencing by attempt number makes
a late second delivery harmless.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import redis

log = logging.getLogger("capstan.leases")

KeyFn = Callable[[str, str], str]


def holder_id() -> str:
    """Who holds a lease: ``host:pid`` of this process (a lease's value is
    ``"<attempt> <holder>"``)."""
    return f"{socket.gethostname()}:{os.getpid()}"


def lapsed_here(lease_value: str | None) -> bool:
    """True if the lease was taken by a process on this host that no longer exists.

    A delivery of a job whose lease is live is a duplicate and must not start a second run,
    except when the holder is known dead: a prefork child killed mid-job is requeued by its
    parent at once, long before the lease would lapse, and the next child on the same host can
    see that the holder's process is gone. Holders on other hosts are trusted until their
    lease lapses (the reaper then re-sends the job)."""
    if not lease_value:
        return False
    _attempt, _, holder = lease_value.partition(" ")
    host, _, pid = holder.rpartition(":")
    if host != socket.gethostname() or not pid.isdigit():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # exists, owned by another user
        return False
    return False


@dataclass(frozen=True)
class LeasedKind:
    """Where one kind of job keeps its state, lease and reap claim."""

    running_set: str
    job_key: KeyFn
    lease_key: KeyFn
    claim_key: KeyFn
    running_status: str = "running"
    """The job hash's ``status`` while an attempt runs (an anatomy stays ``processing``)."""


def reap_lapsed(client: redis.Redis, kind: LeasedKind, lock_s: float) -> list[tuple[str, str]]:
    """Running jobs whose lease lapsed, as (tenant, job_id) to send again.

    Members that are no longer running (finished, handed back) or malformed are dropped from
    the running set; each orphan is claimed once (SET NX) so concurrent reapers send it once.
    """
    out = []
    members: set[str] = client.smembers(kind.running_set)  # type: ignore[assignment]
    for member in members:
        tenant, _, job_id = member.partition(" ")
        try:
            key = kind.job_key(tenant, job_id)
        except ValueError:
            client.srem(kind.running_set, member)
            continue
        if client.hget(key, "status") != kind.running_status:
            client.srem(kind.running_set, member)
            continue
        if client.exists(kind.lease_key(tenant, job_id)):
            continue
        if client.set(kind.claim_key(tenant, job_id), "1", nx=True, ex=max(1, int(lock_s))):
            out.append((tenant, job_id))
    return out


def reap_unsent(
    client: redis.Redis, outbox: str, job_key: KeyFn, pending_status: str, older_than_s: float
) -> list[tuple[str, str]]:
    """Jobs stored but whose message never reached the broker (the API died between storing
    the job and sending it): (tenant, job_id) to send, for members of the ``outbox`` sorted
    set older than ``older_than_s`` whose job is still ``pending_status``. ZREM is the claim:
    one reaper wins."""
    cutoff = time.time() - older_than_s
    members: list[str] = client.zrangebyscore(outbox, "-inf", cutoff)  # type: ignore[assignment]
    out = []
    for member in members:
        if not client.zrem(outbox, member):
            continue  # another reaper took it
        tenant, _, job_id = member.partition(" ")
        try:
            status = client.hget(job_key(tenant, job_id), "status")
        except ValueError:
            continue
        if status == pending_status:
            out.append((tenant, job_id))
    return out


class LeaseKeeper:
    """Renews a running attempt's lease from a thread of the process doing the work, so the
    lease lapses exactly when that process (or its whole worker) dies and a reaper re-sends
    the job. ``renew(attempt)`` returns False once the attempt is finished or superseded."""

    def __init__(
        self,
        renew: Callable[[str], bool],
        lease_s: float,
        name: str,
        on_renewed: Callable[[], None] | None = None,
    ) -> None:
        self.renew = renew
        self.lease_s = lease_s
        self.name = name
        self.on_renewed = on_renewed
        self.attempt: str | None = None
        """The attempt this delivery started (None: it started none)."""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self, attempt: str) -> None:
        self.attempt = attempt

        def loop() -> None:
            while not self._stop.wait(min(1.0, self.lease_s / 4)):
                try:
                    if not self.renew(attempt):
                        return  # finished or superseded: nothing left to hold
                    if self.on_renewed is not None:
                        self.on_renewed()
                except Exception as exc:  # Redis restarting: keep trying while the work runs
                    log.warning("%s lease renewal failed: %s", self.name, type(exc).__name__)

        self._thread = threading.Thread(target=loop, name=f"capstan-{self.name}-lease", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
