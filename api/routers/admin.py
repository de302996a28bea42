"""``GET /v1/admin/workers``: which workers are alive, for keys with the ``admin`` scope.

Worker health is an operator's question, not a readiness one: an API with no live worker still
accepts and stores jobs (they wait in the queue), so it stays ready and this route (and the
``capstan_workers_alive`` metric) says what is missing. Workers are shared by every tenant and
carry no tenant data, so every tenant's admin sees the same list.
"""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from pydantic import BaseModel, Field

from api.auth import Principal, require
from api.deps import keys_of, settings_of
from api.metrics import OPERATIONS_TAG
from api.problems import problem_responses
from services.stores import health

router = APIRouter(prefix="/v1/admin", tags=[OPERATIONS_TAG["name"]])


class WorkerInfo(BaseModel):
    hostname: str = Field(description="`<celery node name>:<main process id>`")
    queues: list[str]
    last_heartbeat_age_s: float = Field(description="seconds since its last heartbeat")


class QueueInfo(BaseModel):
    name: str
    workers_alive: int
    depth_messages: int = Field(description="messages waiting, not yet taken by a worker")


class WorkersReport(BaseModel):
    workers: list[WorkerInfo] = Field(description="workers with a fresh heartbeat")
    queues: list[QueueInfo] = Field(description="every queue, with or without a worker")
    heartbeat_ttl_s: float = Field(description="a worker silent this long counts as dead")


@router.get(
    "/workers",
    operation_id="listWorkers",
    response_model=WorkersReport,
    summary="Live workers, their queues and each queue's depth; admin only",
    responses=problem_responses(401, 403, 429, 503),
)
async def list_workers(
    request: Request, _principal: Principal = Depends(require("admin"))
) -> WorkersReport:
    from worker.celery_app import FITTING_QUEUE, PLANNING_QUEUE

    all_queues = (PLANNING_QUEUE, FITTING_QUEUE)
    s = settings_of(request)
    client = request.app.state.aredis
    keys = keys_of(request)
    beats = await health.live_worker_beats(client, keys, s.worker_heartbeat_ttl_s)
    depths = await health.queue_depths(client, keys, all_queues)
    return WorkersReport(
        workers=[
            WorkerInfo(
                hostname=b.hostname, queues=sorted(b.queues), last_heartbeat_age_s=b.last_beat_age_s
            )
            for b in sorted(beats, key=lambda b: b.hostname)
        ],
        queues=[
            QueueInfo(
                name=q,
                workers_alive=sum(1 for b in beats if q in b.queues),
                depth_messages=depths[q],
            )
            for q in all_queues
        ],
        heartbeat_ttl_s=s.worker_heartbeat_ttl_s,
    )


__all__ = ["router"]
