"""OpenTelemetry tracing for the APIs and the workers: one home for its set-up.

Off by default (``CAPSTAN_TRACING=off``). With ``otlp`` (a collector at
``CAPSTAN_OTLP_TRACES_ENDPOINT``, OTLP over HTTP) or ``console`` (one JSON line per span on
stderr, beside the JSON log stream on stdout), a process gets its own ``TracerProvider``
and:

* the APIs trace every request with FastAPI's own OpenTelemetry support, given this provider
  (``api_telemetry``); a W3C ``traceparent`` header makes the request's span a child of the
  caller's;
* Celery is instrumented: publishing a task puts the current context in the message headers
  and the worker continues the trace in the task's span, so one trace runs from the HTTP
  request through the task;
* Redis is instrumented: every command made inside a traced request or task is a child span
  (the command name only; its arguments are recorded as ``?``);
* the job code adds its own spans (a span per solution write in worker/tasks_planning.py)
  through :func:`tracer`.

Two things keep traces useful and free of patient data. The sampler drops Redis (client)
spans that have no parent: heartbeats, lease renewals and the broker's polling would otherwise
each start a trace of their own several times a second. And spans leave the process through
:class:`RedactingExporter`, which removes query strings and exception messages (either may
quote request content), keeping exception types.

The provider is this module's, not OpenTelemetry's global one, so a test can install one with
an in-memory exporter and remove it again (:func:`shutdown_tracing`).
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import Any

from opentelemetry import trace
from opentelemetry.context import Context
from opentelemetry.sdk.resources import Resource
from opentelemetry.sdk.trace import Event, ReadableSpan, TracerProvider
from opentelemetry.sdk.trace.export import (
    BatchSpanProcessor,
    SimpleSpanProcessor,
    SpanExporter,
    SpanExportResult,
)
from opentelemetry.sdk.trace.sampling import (
    Decision,
    ParentBased,
    Sampler,
    SamplingResult,
    TraceIdRatioBased,
)
from opentelemetry.trace import Link, SpanKind, Status
from opentelemetry.util.types import Attributes

from services.settings import Settings
from services.version import capstan_version

TRACER_NAME = "capstan"

REDACTED_ATTRIBUTES = frozenset(
    {
        "url.query",
        "url.full",
        "http.url",
        "http.target",
        "exception.message",
        "exception.stacktrace",
    }
)
"""Span and event attributes that may carry request content: query strings (free text a client
put there) and exception messages and stack traces (whose last line repeats the message)."""

_lock = threading.Lock()
_provider: TracerProvider | None = None


class ParentedClientSpans(Sampler):
    """Drop client spans that start a trace; sample everything else by ``ratio`` at the root
    and as the parent decided below it.

    A Redis command outside any request or task (heartbeat, lease renewal, reaper scan, the
    broker transport's polling) is a client span without a parent: kept, each would be a trace
    of one span, several per second per process, and bury the traces that matter.
    """

    def __init__(self, ratio: float = 1.0) -> None:
        self._inner = ParentBased(TraceIdRatioBased(ratio))

    def should_sample(
        self,
        parent_context: Context | None,
        trace_id: int,
        name: str,
        kind: SpanKind | None = None,
        attributes: Attributes = None,
        links: Sequence[Link] | None = None,
        trace_state: Any = None,
    ) -> SamplingResult:
        parent = trace.get_current_span(parent_context).get_span_context()
        if kind == SpanKind.CLIENT and not parent.is_valid:
            return SamplingResult(Decision.DROP)
        return self._inner.should_sample(
            parent_context, trace_id, name, kind, attributes, links, trace_state
        )

    def get_description(self) -> str:
        return f"ParentedClientSpans{{{self._inner.get_description()}}}"


def _redact(attributes: Mapping[str, Any] | None) -> dict[str, Any]:
    return {k: v for k, v in (attributes or {}).items() if k not in REDACTED_ATTRIBUTES}


def redacted(span: ReadableSpan) -> ReadableSpan:
    """A copy of ``span`` without :data:`REDACTED_ATTRIBUTES` (on the span and its events) and
    without a status description (set from an exception's message)."""
    events = [Event(e.name, _redact(e.attributes), e.timestamp) for e in span.events]
    return ReadableSpan(
        name=span.name,
        context=span.context,
        parent=span.parent,
        resource=span.resource,
        attributes=_redact(span.attributes),
        events=events,
        links=span.links,
        kind=span.kind,
        status=Status(span.status.status_code),
        start_time=span.start_time,
        end_time=span.end_time,
        instrumentation_scope=span.instrumentation_scope,
    )


class RedactingExporter(SpanExporter):
    """Exports through ``inner`` only the :func:`redacted` copies of the spans."""

    def __init__(self, inner: SpanExporter) -> None:
        self.inner = inner

    def export(self, spans: Sequence[ReadableSpan]) -> SpanExportResult:
        return self.inner.export([redacted(s) for s in spans])

    def shutdown(self) -> None:
        self.inner.shutdown()

    def force_flush(self, timeout_millis: int = 30000) -> bool:
        return self.inner.force_flush(timeout_millis)


def _exporter(settings: Settings) -> SpanExporter:
    if settings.tracing == "otlp":
        from opentelemetry.exporter.otlp.proto.http.trace_exporter import OTLPSpanExporter

        return OTLPSpanExporter(endpoint=settings.otlp_traces_endpoint)
    from opentelemetry.sdk.trace.export import ConsoleSpanExporter

    return ConsoleSpanExporter(
        out=sys.stderr, formatter=lambda span: span.to_json(indent=None) + "\n"
    )


def configure_tracing(
    settings: Settings, service_name: str, *, exporter: SpanExporter | None = None
) -> TracerProvider | None:
    """Install this process's tracer provider and instrument Celery and Redis, once.

    Returns the provider, or None when tracing is off. ``exporter`` replaces the one the
    settings choose (tests pass an in-memory exporter; its spans are exported as each ends).
    A prefork worker calls this in its main process: the batch processor's export thread is
    restarted in each forked child by the SDK itself.
    """
    global _provider
    with _lock:
        if _provider is not None:
            return _provider
        if exporter is None and settings.tracing == "off":
            return None
        from opentelemetry.instrumentation.celery import CeleryInstrumentor
        from opentelemetry.instrumentation.redis import RedisInstrumentor

        resource = Resource.create(
            {"service.name": service_name, "service.version": capstan_version()}
        )
        provider = TracerProvider(
            resource=resource, sampler=ParentedClientSpans(settings.tracing_sample_ratio)
        )
        if exporter is not None:
            provider.add_span_processor(SimpleSpanProcessor(RedactingExporter(exporter)))
        else:
            provider.add_span_processor(BatchSpanProcessor(RedactingExporter(_exporter(settings))))
        CeleryInstrumentor().instrument(tracer_provider=provider)
        RedisInstrumentor().instrument(tracer_provider=provider)
        _provider = provider
        return provider


def shutdown_tracing() -> None:
    """Flush and remove the provider and the instrumentation (tests; process exit)."""
    global _provider
    with _lock:
        if _provider is None:
            return
        from opentelemetry.instrumentation.celery import CeleryInstrumentor
        from opentelemetry.instrumentation.redis import RedisInstrumentor

        CeleryInstrumentor().uninstrument()
        RedisInstrumentor().uninstrument()
        _provider.shutdown()
        _provider = None


def tracer() -> trace.Tracer:
    """The tracer for Capstan's own spans: a no-op one while tracing is off."""
    provider = _provider
    if provider is None:
        return trace.NoOpTracer()
    return provider.get_tracer(TRACER_NAME, capstan_version())


@contextmanager
def untraced() -> Iterator[None]:
    """No spans from the instrumented libraries inside: for writes made several times a second
    in a job (progress beats), which would bury its solution writes."""
    from opentelemetry.instrumentation.utils import suppress_instrumentation

    with suppress_instrumentation():
        yield


def api_telemetry(provider: TracerProvider | None) -> dict[str, Any]:
    """FastAPI's ``telemetry`` argument: request spans from ``provider`` only (no metrics,
    the APIs have Prometheus's; no OpenTelemetry logs, which would carry exception messages;
    no per-dependency spans), nothing at all when tracing is off."""
    return {
        "tracer_provider": provider,
        "tracing": provider is not None,
        "metrics": False,
        "logs": False,
        "operation_spans": False,
        "auto_configure": False,
    }
