"""One trace from the HTTP request through the Celery task to each solution write.

The planning API runs in-process (TestClient) with tracing on and the SDK's in-memory
exporter; ``POST /v1/plans`` carries a W3C ``traceparent``. The API publishes ``run_plan`` to
a private Redis broker, as in production. The test then takes that message off the queue and
runs it the way a worker's pool does (``celery.worker.request.Request`` from the broker
message, so the task sees the message's headers), in this process: no worker process is
started. The spans must form one tree in the caller's trace: the caller's span -> the HTTP
server span -> the publish span -> the task span -> a span per solution write -> the Redis
calls of that write. A query string with a marker in it must not reach any exported span.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from celery.worker.request import Request as TaskRequest
from fastapi.testclient import TestClient
from kombu import Consumer, Message
from opentelemetry.sdk.trace import ReadableSpan
from opentelemetry.sdk.trace.export.in_memory_span_exporter import InMemorySpanExporter
from opentelemetry.trace import SpanKind

from services.observability import tracing
from services.settings import get_settings
from services.stores.embedded import EmbeddedRedis
from tests.badinput.support import sphere_scene

pytestmark = pytest.mark.slow

CALLER_TRACE_ID = "4bf92f3577b34da6a3ce929d0e0e4736"
CALLER_SPAN_ID = "00f067aa0ba902b7"
MARKER = "Zq7TraceMarker"


@pytest.fixture
def traced(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[InMemorySpanExporter]:
    """Tracing on with an in-memory exporter, against a Redis of this test alone (so that no
    worker of another test takes the published task)."""
    import worker.celery_app as celery_module

    server = EmbeddedRedis(tmp_path / "redis")
    server.start()
    for k in [k for k in os.environ if k.startswith("CAPSTAN_")]:
        monkeypatch.delenv(k)
    monkeypatch.setenv("REDIS_URL", server.url)
    monkeypatch.setenv("CAPSTAN_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.setenv("CAPSTAN_AUTH_DISABLED", "true")
    monkeypatch.setattr(celery_module, "_redis_clients", {})
    get_settings.cache_clear()
    exporter = InMemorySpanExporter()
    try:
        assert tracing.configure_tracing(get_settings(), "capstan-test", exporter=exporter)
        yield exporter
    finally:
        tracing.shutdown_tracing()
        get_settings.cache_clear()
        server.stop()


def _take_one_message(queue: str, timeout_s: float = 20.0) -> Message:
    from worker.celery_app import celery_app

    got: list[Message] = []
    with (
        celery_app.connection_for_read() as conn,
        Consumer(
            conn,
            queues=[celery_app.amqp.queues[queue]],
            on_message=got.append,
            accept=["json"],
            prefetch_count=1,
        ),
    ):
        deadline = time.monotonic() + timeout_s
        while not got and time.monotonic() < deadline:
            try:
                conn.drain_events(timeout=1.0)
            except TimeoutError:
                continue
    assert got, f"no message on {queue!r} within {timeout_s} s"
    return got[0]


def _parent_id(span: ReadableSpan) -> int | None:
    return span.parent.span_id if span.parent is not None else None


def test_one_trace_from_the_request_through_the_task_to_each_solution_write(
    traced: InMemorySpanExporter,
) -> None:
    from api.planning_app import create_app
    from worker.celery_app import celery_app, warmup_numerics

    warmup_numerics(meshes=False)  # as a worker does before its first task
    traceparent = f"00-{CALLER_TRACE_ID}-{CALLER_SPAN_ID}-01"
    with TestClient(create_app()) as client:
        r = client.post(
            "/v1/plans",
            json=sphere_scene("length", time_limit_s=2.0),
            headers={"traceparent": traceparent},
        )
        assert r.status_code == 202, r.text
        plan_id = r.json()["id"]
        refused = client.get(f"/v1/plans/{plan_id}", params={"note": MARKER})
        assert refused.status_code == 422

        message = _take_one_message("planning")
        assert message.headers["traceparent"].split("-")[1] == CALLER_TRACE_ID
        task = celery_app.tasks[message.headers["task"]]
        TaskRequest(message, app=celery_app, task=task).execute()
        message.ack()
        status = client.get(f"/v1/plans/{plan_id}").json()
        assert status["status"] == "succeeded", status

    spans = traced.get_finished_spans()
    trace_id = int(CALLER_TRACE_ID, 16)
    ours = [s for s in spans if s.context is not None and s.context.trace_id == trace_id]

    (http,) = [s for s in ours if s.kind == SpanKind.SERVER and s.name.startswith("POST")]
    assert _parent_id(http) == int(CALLER_SPAN_ID, 16)
    (publish,) = [s for s in ours if s.kind == SpanKind.PRODUCER]
    assert publish.name == "apply_async/capstan.planning.run_plan"
    ancestors = {s.context.span_id: s for s in ours if s.context is not None}
    up = publish
    while _parent_id(up) in ancestors:
        up = ancestors[_parent_id(up)]  # type: ignore[index]
    assert up is http, "the publish span is not under the request's span"
    (run,) = [s for s in ours if s.kind == SpanKind.CONSUMER]
    assert run.name == "run/capstan.planning.run_plan"
    assert publish.context is not None and _parent_id(run) == publish.context.span_id

    writes = [s for s in ours if s.name == "capstan.solution.write"]
    assert len(writes) == status["solution_count"] >= 1
    assert run.context is not None
    for w in writes:
        assert _parent_id(w) == run.context.span_id
        assert w.attributes is not None and w.attributes["capstan.solution.stored"] is True
        assert w.context is not None
        calls = [
            s for s in ours if s.kind == SpanKind.CLIENT and _parent_id(s) == w.context.span_id
        ]
        assert calls, "the solution write's Redis call is not a child of its span"
    assert sorted(w.attributes["capstan.solution.index"] for w in writes if w.attributes) == list(
        range(len(writes))
    )

    # Redis calls outside any request or task (heartbeat-like) are not exported as traces.
    assert all(s.parent is not None for s in spans if s.kind == SpanKind.CLIENT)
    # The refused request was traced, without its query string.
    refused_spans = [s for s in spans if s.kind == SpanKind.SERVER and s.name.startswith("GET")]
    assert refused_spans
    exported = "\n".join(s.to_json() for s in spans)
    assert MARKER.lower() not in exported.lower()
    assert json.loads(refused_spans[0].to_json())["attributes"].get("url.path")


def test_a_job_sent_outside_any_request_starts_a_trace_of_its_own(
    traced: InMemorySpanExporter,
) -> None:
    """What the reaper's re-send does (from its heartbeat thread, no request around it): the
    publish span is a root, the message carries its trace and no request id."""
    from worker.celery_app import REQUEST_ID_HEADER
    from worker.tasks_planning import enqueue_plan

    enqueue_plan("default", "pln_resent0000000000000000", 1.0)
    message = _take_one_message("planning")
    message.ack()  # not run: the plan does not exist
    (publish,) = [s for s in traced.get_finished_spans() if s.kind == SpanKind.PRODUCER]
    assert publish.parent is None and publish.context is not None
    trace_id = message.headers["traceparent"].split("-")[1]
    assert trace_id == format(publish.context.trace_id, "032x")
    assert REQUEST_ID_HEADER not in message.headers
