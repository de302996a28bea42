"""Knowing, inside request handlers, that the server process has been asked to stop.

uvicorn turns SIGTERM/SIGINT into a graceful shutdown: it stops accepting connections and
waits (``--timeout-graceful-shutdown``) for open responses to end, then cancels them. An
event stream never ends on its own, so without a way to notice the signal every open
``/events`` response is cancelled mid-stream (a traceback in the log, a truncated body for
the client). :class:`ShutdownNotice` chains a handler in front of the server's own, so the
stream can end cleanly with a ``reconnect`` event first.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from types import FrameType

_SIGNALS = (signal.SIGTERM, signal.SIGINT)

Uninstall = Callable[[], None]


class ShutdownNotice:
    """Set once this process got SIGTERM or SIGINT; the server's own handling still runs."""

    def __init__(self) -> None:
        self._event = threading.Event()

    def is_set(self) -> bool:
        return self._event.is_set()

    def set(self) -> None:
        self._event.set()

    def install(self) -> Uninstall:
        """Chain a handler for SIGTERM/SIGINT in front of the current ones (the server's);
        returns a function that puts the previous handlers back. Signal handlers can only be
        set from the main thread: elsewhere (an in-process test client) nothing is installed
        and the notice is never set by a signal."""
        if threading.current_thread() is not threading.main_thread():
            return lambda: None
        installed: dict[int, Callable[[int, FrameType | None], None]] = {}
        previous: dict[int, object] = {}
        for sig in _SIGNALS:
            prior = signal.getsignal(sig)

            def handler(signum: int, frame: FrameType | None, prior: object = prior) -> None:
                self._event.set()
                if callable(prior):
                    prior(signum, frame)
                elif prior == signal.SIG_DFL:  # nobody else handles it: the default action
                    signal.signal(signum, signal.SIG_DFL)
                    signal.raise_signal(signum)

            previous[sig] = prior
            installed[sig] = handler
            signal.signal(sig, handler)

        def uninstall() -> None:
            for sig, handler in installed.items():
                if signal.getsignal(sig) is handler:  # nobody replaced ours meanwhile
                    signal.signal(sig, previous[sig])  # type: ignore[arg-type]

        return uninstall
