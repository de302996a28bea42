"""Plan event streams at scale: one Redis reader per API process, fanned out to every open SSE
connection, and caps on how many streams one API key or tenant may hold open.

A blocking XREAD per SSE connection holds one Redis connection per open stream for as long as
it is open and wakes once per second per stream even when nothing happens, so a few thousand
idle streams exhaust the pool and the event loop (everybody's requests wait). Here one reader
task issues a single blocking XREAD over every stream that has a subscriber, and puts what it
reads on each subscriber's asyncio queue; subscribers of the same plan share the read. The
reader has one connection of its own, opened with the first subscriber and closed when the
last one leaves. A subscriber's own Redis calls (the replay from its Last-Event-ID, a
status check) are short and give their connection back at once.

No event is lost or repeated between the replay and the live events: a subscriber is
registered *before* it replays, so everything the reader reads after registration reaches its
queue, everything before is in Redis for the replay, and the overlap is dropped by comparing
entry IDs (which Redis makes strictly increasing per stream).

The caps (``CAPSTAN_SSE_MAX_STREAMS_PER_KEY`` / ``_PER_TENANT``) are per API process, like the
reader: they bound what one process spends on one caller, and need no Redis write to count.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

from api.problems import ProblemError, is_outage
from services.stores.plans import TERMINAL

log = logging.getLogger("capstan.api.events")

Entry = tuple[str, dict[str, str]]
"""One stream entry as redis-py returns it: (entry ID, fields)."""

QUEUE_MAX_BATCHES = 1000
"""Batches a subscriber may fall behind before it is dropped (its client resumes with
Last-Event-ID); bounds the memory a stalled client can pin."""
STATUS_CHECK_S = 1.0
"""How often the reader checks whether the plan of a quiet stream ended or was deleted."""
ERROR_PAUSE_S = 0.5
WAKE_ATTEMPTS = 20
WAKE_RETRY_S = 0.01
STREAMS_RETRY_AFTER_S = 5


class StreamClient(Protocol):
    """The part of ``redis.asyncio.Redis`` the hub uses."""

    def xread(self, streams: Any, count: int | None = ..., block: int | None = ...) -> Any: ...

    def pipeline(self, transaction: bool = ...) -> Any: ...

    def client_id(self, **kwargs: Any) -> Awaitable[int]: ...

    def client_unblock(
        self, client_id: int, error: bool = ..., **kwargs: Any
    ) -> Awaitable[bool]: ...

    async def aclose(self, close_connection_pool: bool | None = None) -> None: ...


def entry_order(entry_id: str) -> tuple[int, int]:
    """A stream entry ID (``ms-seq``) as a comparable pair."""
    ms, _, seq = entry_id.partition("-")
    return int(ms), int(seq or 0)


Notice = Literal["ended", "error", "overflow"]


@dataclass(eq=False)
class Subscriber:
    """One SSE connection's view of a stream: batches of entries, or a notice."""

    stream: str
    status_key: str
    queue: asyncio.Queue[list[Entry] | Notice] = field(
        default_factory=lambda: asyncio.Queue(QUEUE_MAX_BATCHES)
    )

    def offer(self, item: list[Entry] | Notice) -> bool:
        """Queue ``item``; False when the subscriber is too far behind (it is then told)."""
        try:
            self.queue.put_nowait(item)
        except asyncio.QueueFull:
            with contextlib.suppress(asyncio.QueueEmpty):
                self.queue.get_nowait()
            with contextlib.suppress(asyncio.QueueFull):
                self.queue.put_nowait("overflow")
            return False
        return True


class EventHub:
    """The per-process reader of plan event streams (see the module docstring).

    ``client`` (pooled) serves the short commands; ``open_reader`` makes the reader's own
    single-connection client, opened when reading starts and closed when it stops, after
    which ``on_idle`` runs (the app closes its pool's idle connections: a burst of streams
    leaves no connections open behind it). A stream
    followed for the first time must not wait out the XREAD already blocking without it, nor
    the last one to leave keep the connection open for that long: the hub wakes the reader
    with CLIENT UNBLOCK (no write, so it works on a full Redis too).
    """

    def __init__(
        self,
        client: StreamClient,
        open_reader: Callable[[], StreamClient],
        *,
        block_ms: int,
        batch: int = 200,
        on_idle: Callable[[], Awaitable[None]] | None = None,
    ) -> None:
        self._client = client
        self._open_reader = open_reader
        self._on_idle = on_idle
        self._block_ms = block_ms
        self._batch = batch
        self._subs: dict[str, set[Subscriber]] = {}
        self._cursors: dict[str, str] = {}
        self._checked_at: dict[str, float] = {}
        self._task: asyncio.Task[None] | None = None
        self._reader_id: int | None = None
        self._generation = 0
        """Bumped whenever the set of followed streams changes; the reader notes the one it
        read with, so a wake-up that is no longer needed is skipped."""
        self._read_generation = 0
        self._wakers: set[asyncio.Task[None]] = set()

    @property
    def streams(self) -> int:
        """Streams the reader currently follows."""
        return len(self._subs)

    @property
    def reading(self) -> bool:
        return self._task is not None and not self._task.done()

    @contextlib.asynccontextmanager
    async def subscribe(self, stream: str, status_key: str) -> AsyncIterator[Subscriber]:
        """Register for ``stream``'s new entries until the block exits.

        The reader's cursor for a stream it does not follow yet is the stream's current last
        entry, read here before registering; a subscriber must replay up to that itself."""
        sub = Subscriber(stream, status_key)
        if stream not in self._subs:
            last = await self._last_id(stream)
            if stream not in self._subs:  # another subscriber may have started it meanwhile
                self._cursors[stream] = last
                self._subs[stream] = set()
                self._streams_changed()
        self._subs[stream].add(sub)
        if not self.reading:
            self._task = asyncio.create_task(self._run(), name="capstan-event-reader")
        try:
            yield sub
        finally:
            subs = self._subs.get(stream)
            if subs is not None:
                subs.discard(sub)
                if not subs:
                    del self._subs[stream]
                    self._cursors.pop(stream, None)
                    self._checked_at.pop(stream, None)
                    self._streams_changed()

    def _streams_changed(self) -> None:
        """Have the reader re-read with the current set of streams now: a new one must not
        wait out the block, and without any the reader stops and closes its connection."""
        self._generation += 1
        if self.reading:
            waker = asyncio.create_task(self._wake(self._generation))
            self._wakers.add(waker)
            waker.add_done_callback(self._wakers.discard)

    async def _last_id(self, stream: str) -> str:
        async with self._client.pipeline(transaction=False) as pipe:
            pipe.xrevrange(stream, count=1)
            (newest,) = await pipe.execute()
        return str(newest[0][0]) if newest else "0-0"

    async def _wake(self, generation: int) -> None:
        """Unblock the reader's XREAD so that it re-reads with the current set of streams.

        Retried briefly: the UNBLOCK may reach Redis just before the XREAD it is meant for."""
        for _ in range(WAKE_ATTEMPTS):
            reader_id = self._reader_id
            if self._read_generation >= generation or reader_id is None:
                return
            try:
                if await self._client.client_unblock(reader_id):
                    return
            except Exception as exc:  # e.g. CLIENT refused by an ACL: the next read has it
                log.warning("could not wake the event reader: %s", type(exc).__name__)
                return
            await asyncio.sleep(WAKE_RETRY_S)

    async def close(self) -> None:
        for waker in list(self._wakers):
            waker.cancel()
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None

    async def _run(self) -> None:
        """Read while anybody listens; exits (closing its connection) when nobody does."""
        reader: StreamClient | None = None
        try:
            while self._subs:
                try:
                    if reader is None:
                        reader = self._open_reader()
                        self._reader_id = int(await reader.client_id())
                    await self._read_once(reader)
                    await self._check_quiet_streams()
                except asyncio.CancelledError:
                    raise
                except Exception as exc:
                    if not is_outage(exc):
                        log.error("event reader failed: %s", type(exc).__name__, exc_info=exc)
                    else:
                        log.warning("event reader: redis unavailable (%s)", type(exc).__name__)
                    # Every open stream ends; its client reconnects with Last-Event-ID.
                    for subs in list(self._subs.values()):
                        for sub in list(subs):
                            sub.offer("error")
                    self._reader_id = None
                    if reader is not None:
                        with contextlib.suppress(Exception):
                            await reader.aclose()
                        reader = None
                    await asyncio.sleep(ERROR_PAUSE_S)
        finally:
            self._task = None
            self._reader_id = None
            if reader is not None:
                with contextlib.suppress(Exception):
                    await reader.aclose()
            if self._on_idle is not None and not self._subs:
                with contextlib.suppress(Exception):
                    await self._on_idle()

    async def _read_once(self, reader: StreamClient) -> None:
        self._read_generation = self._generation
        streams = dict(self._cursors)
        resp = await reader.xread(streams, count=self._batch, block=self._block_ms)
        now = time.monotonic()
        for stream, entries in resp or ():
            if not entries or stream not in self._subs:
                continue
            self._cursors[stream] = entries[-1][0]
            self._checked_at[stream] = now
            for sub in list(self._subs[stream]):
                sub.offer(list(entries))

    async def _check_quiet_streams(self) -> None:
        """Tell the subscribers of a quiet stream when its plan is over or gone: one who
        resumed past the final event, or whose plan was deleted, would otherwise wait forever."""
        now = time.monotonic()
        due = [
            (stream, next(iter(subs)).status_key)
            for stream, subs in self._subs.items()
            if subs and now - self._checked_at.get(stream, 0.0) >= STATUS_CHECK_S
        ]
        if not due:
            return
        async with self._client.pipeline(transaction=False) as pipe:
            for _, status_key in due:
                pipe.hget(status_key, "status")
            statuses = await pipe.execute()
        for (stream, _), status in zip(due, statuses, strict=True):
            self._checked_at[stream] = now
            if status is None or status in TERMINAL:
                for sub in list(self._subs.get(stream, ())):
                    sub.offer("ended")


# ---------------------------------------------------------------------------------- caps


class StreamSlots:
    """Open event streams per API key and per tenant in this process, with their caps."""

    def __init__(self, per_key: int, per_tenant: int) -> None:
        self.per_key = per_key
        self.per_tenant = per_tenant
        self._keys: dict[str, int] = {}
        self._tenants: dict[str, int] = {}

    @property
    def open(self) -> int:
        return sum(self._tenants.values())

    def acquire(self, key_id: str, tenant: str) -> Callable[[], None]:
        """Take a slot or raise a 429 ``too-many-streams`` problem; returns the release
        (idempotent), to be called when the stream's response ends."""
        if self._keys.get(key_id, 0) >= self.per_key:
            raise ProblemError(
                "too-many-streams",
                f"this API key already has {self.per_key} open event streams on this server "
                "(CAPSTAN_SSE_MAX_STREAMS_PER_KEY); close one or retry later",
                headers={"Retry-After": str(STREAMS_RETRY_AFTER_S)},
            )
        if self._tenants.get(tenant, 0) >= self.per_tenant:
            raise ProblemError(
                "too-many-streams",
                f"this tenant already has {self.per_tenant} open event streams on this server "
                "(CAPSTAN_SSE_MAX_STREAMS_PER_TENANT); close one or retry later",
                headers={"Retry-After": str(STREAMS_RETRY_AFTER_S)},
            )
        self._keys[key_id] = self._keys.get(key_id, 0) + 1
        self._tenants[tenant] = self._tenants.get(tenant, 0) + 1
        released = False

        def release() -> None:
            nonlocal released
            if released:
                return
            released = True
            for counts, name in ((self._keys, key_id), (self._tenants, tenant)):
                left = counts.get(name, 0) - 1
                if left > 0:
                    counts[name] = left
                else:
                    counts.pop(name, None)

        return release
