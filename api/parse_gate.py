"""How many mesh parses an API process runs at once, and how many wait for one.

Parsing a large mesh takes roughly ten times the file's size in transient memory (vertex
arrays, the merge, edge tables), so parallel uploads of maximum-size files multiply an API
process's peak memory. The gate runs at most ``CAPSTAN_MESH_PARSE_CONCURRENCY`` parses at a
time; up to ``CAPSTAN_MESH_PARSE_QUEUE`` more requests wait for a slot (their bodies are
still in the request's spooled temporary files, on disk), and any further one is answered
503 with Retry-After rather than queued without bound. A request reads its files into memory
only once it holds a slot.

After each parse the gate collects garbage and asks the C allocator to hand freed pages back
to the operating system (``malloc_trim``): numpy's large temporaries are freed on return, but
glibc otherwise keeps much of that memory in its arenas, so the process would stay at its
peak size long after the uploads.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import threading
from collections.abc import AsyncIterator, Callable, Iterator

from fastapi import Request
from starlette.concurrency import run_in_threadpool

from api.problems import ProblemError

__all__ = ["RETRY_AFTER_S", "ParseGate", "parse_gate_of"]

RETRY_AFTER_S = 2
"""Retry-After of the 503 answered when the wait queue is full."""


def _malloc_trim() -> Callable[[], object]:
    """glibc's ``malloc_trim(0)``; a no-op on other C libraries."""
    name = ctypes.util.find_library("c")
    try:
        trim = ctypes.CDLL(name).malloc_trim if name else None
    except (OSError, AttributeError):
        trim = None
    if trim is None:
        return lambda: None
    return lambda: trim(0)


_trim = _malloc_trim()


class ParseGate:
    """A counting gate with a bounded wait queue (thread-safe; parses run in threads)."""

    def __init__(self, slots: int, queue: int) -> None:
        self.slots = slots
        self.queue = queue
        self._sem = threading.Semaphore(slots)
        self._lock = threading.Lock()
        self.active = 0
        self.waiting = 0

    def _enter(self) -> None:
        with self._lock:
            if self.active + self.waiting >= self.slots + self.queue:
                raise ProblemError(
                    "service-unavailable",
                    f"{self.active} mesh parses running and {self.waiting} waiting on this "
                    "server (CAPSTAN_MESH_PARSE_CONCURRENCY, CAPSTAN_MESH_PARSE_QUEUE); retry "
                    "shortly",
                    headers={"Retry-After": str(RETRY_AFTER_S)},
                )
            self.waiting += 1
        self._sem.acquire()
        with self._lock:
            self.waiting -= 1
            self.active += 1

    def _exit(self) -> None:
        # Free this parse's memory before the next one may start, not alongside it.
        gc.collect()
        _trim()
        with self._lock:
            self.active -= 1
        self._sem.release()

    @contextlib.contextmanager
    def hold(self) -> Iterator[None]:
        """Hold a slot in the calling thread (blocks while the others are busy)."""
        self._enter()
        try:
            yield
        finally:
            self._exit()

    @contextlib.asynccontextmanager
    async def slot(self) -> AsyncIterator[None]:
        """Hold a slot from a request handler; waiting and releasing run in the thread pool
        (the queue bound keeps the number of threads waiting small)."""
        await run_in_threadpool(self._enter)
        try:
            yield
        finally:
            await run_in_threadpool(self._exit)


_made = threading.Lock()


def parse_gate_of(request: Request) -> ParseGate:
    """The app's gate, sized by the settings when first used (one per app, even when the
    first requests arrive together)."""
    from api.deps import app_state_store, settings_of

    s = settings_of(request)
    with _made:
        return app_state_store(
            request,
            "parse_gate",
            lambda: ParseGate(s.mesh_parse_concurrency, s.mesh_parse_queue),
        )
