"""One log stream for every Capstan process: JSON lines through structlog.

The APIs (api/app_factory.py) and the Celery workers (worker/celery_app.py) call
:func:`configure_logging`, so both write the same JSON: the context bound in
``structlog.contextvars`` (``request_id``, ``tenant``, ``plan_id`` / ``anatomy_id`` /
``fit_id``), the level, an ISO timestamp, the trace and span ids of the current OpenTelemetry
span when tracing is on, and exceptions as their type and stack frames only: an exception's
message may quote request content (names, free text), which must never reach the logs.
"""

from __future__ import annotations

import logging
import sys
import traceback
from collections.abc import MutableMapping
from typing import Any

import structlog
from opentelemetry import trace

_logging_configured = False


def _traceback_without_messages(
    _: Any, __: str, event: MutableMapping[str, Any]
) -> MutableMapping[str, Any]:
    """Render ``exc_info`` as exception type + stack frames only: an exception's message may
    quote request content (names, free text), which must never reach the logs."""
    exc_info = event.pop("exc_info", None)
    if exc_info is True:
        exc_info = sys.exc_info()
    elif isinstance(exc_info, BaseException):
        exc_info = (type(exc_info), exc_info, exc_info.__traceback__)
    if isinstance(exc_info, tuple) and exc_info[0] is not None:
        frames = "".join(traceback.format_list(traceback.extract_tb(exc_info[2])))
        event["exception"] = f"{exc_info[0].__qualname__} (message withheld)\n{frames}"
    return event


def _trace_ids(_: Any, __: str, event: MutableMapping[str, Any]) -> MutableMapping[str, Any]:
    """The current span's ids, so a log line leads to its trace (nothing when tracing is off:
    the API's no-op span has an invalid context)."""
    ctx = trace.get_current_span().get_span_context()
    if ctx.is_valid:
        event.setdefault("trace_id", format(ctx.trace_id, "032x"))
        event.setdefault("span_id", format(ctx.span_id, "016x"))
    return event


def configure_logging(level: str = "info", *, root_level: int | None = None) -> None:
    """JSON lines via structlog on stdout; the ``capstan.*`` stdlib loggers and every other
    library's (uvicorn, Celery, through the root logger) go through the same processors, so
    every line carries the bound context and no exception message.

    ``level`` is ``CAPSTAN_LOG_LEVEL`` (Capstan's own loggers). ``root_level`` sets the root
    logger's level too: a Celery worker passes its ``-l`` level, which is what Celery's own
    lines are filtered by; uvicorn sets the root's level itself (``--log-level``).
    """
    global _logging_configured
    if _logging_configured:
        return
    _logging_configured = True
    lvl = getattr(logging, level.upper(), logging.INFO)
    shared: list[Any] = [
        structlog.contextvars.merge_contextvars,
        structlog.processors.add_log_level,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
        _trace_ids,
    ]
    structlog.configure(
        processors=[*shared, _traceback_without_messages, structlog.processors.JSONRenderer()],
        wrapper_class=structlog.make_filtering_bound_logger(lvl),
        cache_logger_on_first_use=True,
    )
    handler = logging.StreamHandler(sys.stdout)
    handler.setFormatter(
        structlog.stdlib.ProcessorFormatter(
            foreign_pre_chain=[*shared, structlog.stdlib.add_logger_name],
            processors=[
                structlog.stdlib.ProcessorFormatter.remove_processors_meta,
                _traceback_without_messages,
                structlog.processors.JSONRenderer(),
            ],
        )
    )
    stdlib = logging.getLogger("capstan")
    stdlib.handlers = [handler]
    stdlib.propagate = False
    stdlib.setLevel(lvl)
    _route_foreign_loggers(handler)
    if root_level is not None:
        logging.getLogger().setLevel(root_level)
    # uvicorn's own access log would print raw query strings; ours replaces it.
    logging.getLogger("uvicorn.access").disabled = True


def _route_foreign_loggers(handler: logging.Handler) -> None:
    """Send uvicorn's error log and every library logging through the root logger to the same
    redacting handler. uvicorn configures its ``uvicorn`` logger (parent of ``uvicorn.error``,
    which logs "Exception in ASGI application" with the exception) with a plain formatter that
    prints the exception's message; and a logger without handlers falls back to Python's
    last-resort handler, which does the same. Levels stay as uvicorn's ``--log-level`` set them.
    """
    logging.getLogger("uvicorn").handlers = [handler]
    root = logging.getLogger()
    if handler not in root.handlers:
        root.addHandler(handler)


def bind_job_context(**fields: str) -> None:
    """Bind the job's identifiers for every later log line of this context (a Celery task's
    delivery); values that are empty are left out rather than logged as ``""``."""
    structlog.contextvars.clear_contextvars()
    structlog.contextvars.bind_contextvars(**{k: v for k, v in fields.items() if v})


def clear_job_context() -> None:
    structlog.contextvars.clear_contextvars()


def structlog_context() -> dict[str, object]:
    """The context bound for this thread or task (to bind it again in a helper thread)."""
    return dict(structlog.contextvars.get_contextvars())


def current_request_id() -> str | None:
    """The request id bound by the API's request middleware, if this runs inside a request."""
    rid = structlog.contextvars.get_contextvars().get("request_id")
    return rid if isinstance(rid, str) and rid else None


def is_request_id(value: object) -> bool:
    """The shape the API hands out and accepts in ``X-Request-ID``: up to 64 letters, digits
    and dashes (anything else from a message header is dropped, not logged)."""
    return (
        isinstance(value, str)
        and 0 < len(value) <= 64
        and value.isascii()
        and value.replace("-", "").isalnum()
    )
