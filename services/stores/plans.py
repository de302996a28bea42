"""Planning jobs in Redis: one hash per job, one list of solutions, one event stream.

Every state change is one Lua script, so the API and any number of workers (and redeliveries
of the same job) cannot interleave into an inconsistent state:

* ``submit``: idempotency key, queued-jobs cap, anatomy readiness and usage are checked and the
  job is created in one step.
* ``start``: a worker claims the job; ``attempt`` is a fencing token (a superseded worker's
  writes are refused), ``crashes`` counts deliveries whose worker died mid-job.
* ``add_solution``: appended only if the caller holds the current attempt, the sequence number is
  the next one and the cost strictly improves: a redelivered job can never duplicate a solution.
* ``progress`` / ``finish`` / ``hand_back`` / ``cancel``.

The event stream's entry IDs are the SSE event IDs; the final ``status`` event ends it.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from typing import Any, Literal

import redis
import redis.asyncio as aredis

from services.settings import Settings
from services.stores.keys import RedisKeys, get_keys, is_valid_id, is_valid_tenant
from services.stores.leases import LeasedKind, holder_id, lapsed_here, reap_lapsed, reap_unsent
from services.stores.pagination import index_member, member_id
from services.stores.redis_conn import ReplicaWait, run_script

TERMINAL = ("succeeded", "no_solution", "failed", "cancelled")
STATUSES = ("queued", "running", *TERMINAL)

_LUA_COMMON = """
local TERMINAL = {succeeded=true, no_solution=true, failed=true, cancelled=true}
-- Every status event carries what GET /v1/plans/{id} answers at that moment: the status,
-- the message (also written to the hash) and whether a cancel was requested.
local function status_event(job, stream, status, message, final)
  redis.call('HSET', job, 'message', message)
  local cancel_requested = redis.call('HEXISTS', job, 'cancel_requested_at') == 1
  local data = cjson.encode({status=status, message=message, final=final,
                             cancel_requested=cancel_requested})
  return redis.call('XADD', stream, '*', 'type', 'status', 'data', data)
end
local function ends_with(text, suffix)
  return string.sub(text, -string.len(suffix)) == suffix
end
-- What a finished job keeps (fields recorded at submission): the stream is rebuilt without
-- its progress events (unless trim_progress is '0') and, in mode 'final', without every
-- solution but the best, whose list is cut to that one. Rebuilt rather than XDELed: a stream
-- frees a node's memory only once every entry in it is gone. Entry IDs are kept, so a
-- Last-Event-ID from before still resumes in order.
local function compact(job, events)
  local final_only = redis.call('HGET', job, 'retain_mode') == 'final'
  local trim = redis.call('HGET', job, 'trim_progress') == '1'
  local solutions = job .. ':solutions'
  if trim or final_only then
    local entries = redis.call('XRANGE', events, '-', '+')
    local best = 0
    if final_only then
      for i, e in ipairs(entries) do
        if e[2][2] == 'solution' then best = i end
      end
    end
    local tmp = events .. ':compact'
    redis.call('DEL', tmp)
    for i, e in ipairs(entries) do
      local kind = e[2][2]
      local keep = not (trim and kind == 'progress')
      if final_only and kind == 'solution' and i ~= best then keep = false end
      if keep then redis.call('XADD', tmp, e[1], unpack(e[2])) end
    end
    redis.call('RENAME', tmp, events)
  end
  if final_only then
    local n = redis.call('LLEN', solutions)
    if n > 1 then
      redis.call('LTRIM', solutions, -1, -1)
      redis.call('HSET', job, 'solutions_base', n - 1)
    end
  end
end
-- Retention: the job, its events and solutions expire retain_s after the final transition
-- (nothing to sweep), and so does its Idempotency-Key if it would outlive them.
local function expire(job, events, plan_id)
  local retain = tonumber(redis.call('HGET', job, 'retain_s') or '0') or 0
  if retain <= 0 then return end
  redis.call('EXPIRE', job, retain)
  redis.call('EXPIRE', events, retain)
  redis.call('EXPIRE', job .. ':solutions', retain)
  local idem = redis.call('HGET', job, 'idempotency_key')
  if idem and idem ~= '' then
    local bound = redis.call('GET', idem)
    local ttl = redis.call('TTL', idem)
    if bound and ends_with(bound, ' ' .. plan_id) and (ttl == -1 or ttl > retain) then
      redis.call('EXPIRE', idem, retain)
    end
  end
end
-- KEYS: job, events, active, anatomy_jobs(or ''), cancel, running (global set of
-- "tenant plan_id" being run, for the orphan reaper)
local function finish(job, events, active, anatomy_jobs, cancel, plan_id, status, message, now)
  redis.call('HSET', job, 'status', status, 'message', message, 'finished_at', now,
             'updated_at', now)
  local xid = status_event(job, events, status, message, true)
  redis.call('SREM', active, plan_id)
  if anatomy_jobs ~= '' then redis.call('SREM', anatomy_jobs, plan_id) end
  redis.call('DEL', cancel, job .. ':lease')
  redis.call('SREM', KEYS[6], redis.call('HGET', job, 'tenant') .. ' ' .. plan_id)
  compact(job, events)
  expire(job, events, plan_id)
  return xid
end
"""

# KEYS: job, events, index, active, idem, anatomy, anatomy_jobs, unenqueued, plan tenants
# ARGV: plan_id, member, max_active, has_idem, idem_value, idem_ttl, has_anatomy, now, n_fields,
#       field, value, ...
_SUBMIT = (
    _LUA_COMMON
    + """
if ARGV[4] == '1' then
  local existing = redis.call('GET', KEYS[5])
  if existing then return {'idem', existing} end
end
if ARGV[7] == '1' then
  local st = redis.call('HGET', KEYS[6], 'status')
  if not st then return {'no_anatomy', ''} end
  if st ~= 'ready' then return {'anatomy_status', st} end
end
if redis.call('SCARD', KEYS[4]) >= tonumber(ARGV[3]) then return {'too_many', ''} end
local n = tonumber(ARGV[9])
local fields = {}
for i = 1, n * 2 do fields[i] = ARGV[9 + i] end
redis.call('HSET', KEYS[1], unpack(fields))
local xid = status_event(KEYS[1], KEYS[2], 'queued', 'queued', false)
redis.call('ZADD', KEYS[3], 0, ARGV[2])
redis.call('SADD', KEYS[4], ARGV[1])
if ARGV[7] == '1' then redis.call('SADD', KEYS[7], ARGV[1]) end
if ARGV[4] == '1' then
  redis.call('SET', KEYS[5], ARGV[5], 'EX', tonumber(ARGV[6]))
  redis.call('HSET', KEYS[1], 'idempotency_key', KEYS[5])
end
local tenant = redis.call('HGET', KEYS[1], 'tenant')
redis.call('ZADD', KEYS[8], tonumber(ARGV[8]), tenant .. ' ' .. ARGV[1])
redis.call('SADD', KEYS[9], tenant)
return {'ok', xid}
"""
)

# KEYS: job, events, active, anatomy_jobs(or ''), cancel, running
# ARGV: plan_id, max_crashes, worker, now, lease_ms, holder, lease value known dead (or '')
# A running job whose lease is live belongs to another process: this delivery is a duplicate
# ('leased', nothing changes), unless that exact lease was found dead (see leases.lapsed_here).
_START = (
    _LUA_COMMON
    + """
local st = redis.call('HGET', KEYS[1], 'status')
if not st then return {'missing'} end
if TERMINAL[st] then return {'terminal', st} end
if st == 'running' then
  local lease = redis.call('GET', KEYS[1] .. ':lease')
  if lease and lease ~= ARGV[7] then return {'leased'} end
end
local crashes = tonumber(redis.call('HGET', KEYS[1], 'crashes') or '0')
if st == 'running' then
  crashes = crashes + 1
  redis.call('HSET', KEYS[1], 'crashes', crashes)
end
local prior = tonumber(redis.call('HGET', KEYS[1], 'run_s_prior') or '0')
prior = prior + tonumber(redis.call('HGET', KEYS[1], 'run_s_current') or '0')
redis.call('HSET', KEYS[1], 'run_s_prior', tostring(prior), 'run_s_current', '0')
if crashes >= tonumber(ARGV[2]) then
  finish(KEYS[1], KEYS[2], KEYS[3], KEYS[4], KEYS[5], ARGV[1], 'failed',
         'the worker running this job stopped unexpectedly ' .. crashes ..
         ' time(s); giving up (solutions found so far are kept)', ARGV[4])
  return {'exhausted'}
end
if redis.call('EXISTS', KEYS[5]) == 1 then
  finish(KEYS[1], KEYS[2], KEYS[3], KEYS[4], KEYS[5], ARGV[1], 'cancelled',
         'cancelled before the job started', ARGV[4])
  return {'cancelled'}
end
local attempt = redis.call('HINCRBY', KEYS[1], 'attempt', 1)
redis.call('HSET', KEYS[1], 'status', 'running', 'message', 'attempt ' .. attempt,
           'worker', ARGV[3], 'updated_at', ARGV[4])
if not redis.call('HGET', KEYS[1], 'started_at') then
  redis.call('HSET', KEYS[1], 'started_at', ARGV[4])
end
status_event(KEYS[1], KEYS[2], 'running', 'attempt ' .. attempt, false)
redis.call('SET', KEYS[1] .. ':lease', attempt .. ' ' .. ARGV[6], 'PX', tonumber(ARGV[5]))
redis.call('SADD', KEYS[6], redis.call('HGET', KEYS[1], 'tenant') .. ' ' .. ARGV[1])
return {'run', tostring(attempt), redis.call('HGET', KEYS[1], 'solution_count') or '0',
        redis.call('HGET', KEYS[1], 'best_cost') or '', tostring(prior)}
"""
)

# KEYS: job, solutions, events
# ARGV: attempt, seq, cost, solution_json, force, length, now, found_at (unix s, when the
#       planner reported it: kept in the stream entry for latency measurements)
# The body goes into the list only; the stream entry carries its sequence number, which the
# SSE endpoint resolves (resolve_solutions), so a solution is stored once.
_ADD_SOLUTION = """
if redis.call('HGET', KEYS[1], 'attempt') ~= ARGV[1] then return {-1, ''} end
if redis.call('HGET', KEYS[1], 'status') ~= 'running' then return {-2, ''} end
if redis.call('LLEN', KEYS[2]) ~= tonumber(ARGV[2]) then return {-3, ''} end
local best = redis.call('HGET', KEYS[1], 'best_cost')
if best and tonumber(ARGV[3]) >= tonumber(best) then return {-4, ''} end
redis.call('RPUSH', KEYS[2], ARGV[4])
local xid = redis.call('XADD', KEYS[3], '*', 'type', 'solution', 'seq', ARGV[2],
                      'found_at', ARGV[8])
redis.call('HSET', KEYS[1], 'solution_count', tonumber(ARGV[2]) + 1, 'best_cost', ARGV[3],
           'best_force', ARGV[5], 'best_length', ARGV[6], 'updated_at', ARGV[7])
return {1, xid}
"""

# KEYS: job, events   ARGV: attempt, progress_json, elapsed_s, now
_PROGRESS = """
if redis.call('HGET', KEYS[1], 'attempt') ~= ARGV[1] then return -1 end
if redis.call('HGET', KEYS[1], 'status') ~= 'running' then return -2 end
redis.call('HSET', KEYS[1], 'progress', ARGV[2], 'run_s_current', ARGV[3], 'updated_at', ARGV[4])
redis.call('XADD', KEYS[2], '*', 'type', 'progress', 'data', ARGV[2])
return 1
"""

# KEYS: job, events, active, anatomy_jobs(or ''), cancel, running
# ARGV: plan_id, attempt ('' = any), status, message, now, progress_json ('' = keep)
_FINISH = (
    _LUA_COMMON
    + """
local st = redis.call('HGET', KEYS[1], 'status')
if not st then return -3 end
if ARGV[2] ~= '' and redis.call('HGET', KEYS[1], 'attempt') ~= ARGV[2] then return -1 end
if TERMINAL[st] then return 0 end
if ARGV[6] ~= '' then redis.call('HSET', KEYS[1], 'progress', ARGV[6]) end
finish(KEYS[1], KEYS[2], KEYS[3], KEYS[4], KEYS[5], ARGV[1], ARGV[3], ARGV[4], ARGV[5])
return 1
"""
)

# KEYS: job, events, running, unenqueued   ARGV: attempt, message, now, elapsed_s, member
_HAND_BACK = (
    _LUA_COMMON
    + """
if redis.call('HGET', KEYS[1], 'attempt') ~= ARGV[1] then return -1 end
if redis.call('HGET', KEYS[1], 'status') ~= 'running' then return 0 end
redis.call('HSET', KEYS[1], 'status', 'queued', 'message', ARGV[2], 'updated_at', ARGV[3],
           'run_s_current', ARGV[4])
redis.call('SREM', KEYS[3], ARGV[5])
redis.call('ZADD', KEYS[4], tonumber(ARGV[3]), ARGV[5])
redis.call('DEL', KEYS[1] .. ':lease')
status_event(KEYS[1], KEYS[2], 'queued', ARGV[2], false)
return 1
"""
)

# KEYS: job, events, active, anatomy_jobs(or ''), cancel, running   ARGV: plan_id, now
_CANCEL = (
    _LUA_COMMON
    + """
local st = redis.call('HGET', KEYS[1], 'status')
if not st then return {'missing', ''} end
if TERMINAL[st] then return {'terminal', st} end
local first = not redis.call('HGET', KEYS[1], 'cancel_requested_at')
if first then redis.call('HSET', KEYS[1], 'cancel_requested_at', ARGV[2]) end
redis.call('HSET', KEYS[1], 'updated_at', ARGV[2])
if st == 'queued' then
  finish(KEYS[1], KEYS[2], KEYS[3], KEYS[4], KEYS[5], ARGV[1], 'cancelled',
         'cancelled before the job started', ARGV[2])
  return {'cancelled', 'cancelled'}
end
redis.call('SET', KEYS[5], ARGV[2])
-- Running: the status stays 'running' (with cancel_requested) until the worker stops and
-- writes 'cancelled'; one status event tells SSE clients the request was taken.
if first then
  status_event(KEYS[1], KEYS[2], 'running', 'cancel requested; stopping', false)
end
return {'requested', st}
"""
)

# KEYS: job, events, solutions, index, active, running, unenqueued, cancel
# ARGV: plan_id -> {'missing', ''} | {'active', status} | {'deleted', status}
# Only a finished job is deleted: a queued or running one is cancelled first, so no worker is
# left writing into keys that no longer exist.
_DELETE = (
    _LUA_COMMON
    + """
local st = redis.call('HGET', KEYS[1], 'status')
if not st then return {'missing', ''} end
if not TERMINAL[st] then return {'active', st} end
local member = redis.call('HGET', KEYS[1], 'index_member')
local idem = redis.call('HGET', KEYS[1], 'idempotency_key')
local ref = redis.call('HGET', KEYS[1], 'tenant') .. ' ' .. ARGV[1]
redis.call('DEL', KEYS[1], KEYS[2], KEYS[3], KEYS[8], KEYS[1] .. ':lease',
           KEYS[1] .. ':reaped', KEYS[2] .. ':compact')
if member then redis.call('ZREM', KEYS[4], member) end
redis.call('SREM', KEYS[5], ARGV[1])
redis.call('SREM', KEYS[6], ref)
redis.call('ZREM', KEYS[7], ref)
if idem and idem ~= '' then
  local bound = redis.call('GET', idem)
  if bound and ends_with(bound, ' ' .. ARGV[1]) then redis.call('DEL', idem) end
end
return {'deleted', st}
"""
)

# KEYS: job, solutions   ARGV: sequence numbers -> their bodies (false where compacted away)
RESOLVE_SOLUTIONS = """
local base = tonumber(redis.call('HGET', KEYS[1], 'solutions_base') or '0') or 0
local out = {}
for i = 1, #ARGV do
  local at = tonumber(ARGV[i]) - base
  out[i] = false
  if at >= 0 then out[i] = redis.call('LINDEX', KEYS[2], at) or false end
end
return out
"""
"""Shared with the API's asyncio client, which streams the events."""


@dataclass(frozen=True)
class PlanRecord:
    """A job as stored; JSON fields are kept as text for the API to embed verbatim."""

    id: str
    tenant: str
    status: str
    objective: str
    created_at: float
    updated_at: float
    started_at: float | None
    finished_at: float | None
    cancel_requested_at: float | None
    message: str
    anatomy_id: str | None
    parameter_set: dict[str, Any] | None
    problem_json: str
    time_limit_s: float
    attempt: int
    crashes: int
    solution_count: int
    best_cost: float | None
    best_force: float | None
    best_length: float | None
    progress: dict[str, Any] | None
    body_sha256: str
    run_s_prior: float

    @property
    def terminal(self) -> bool:
        return self.status in TERMINAL

    @staticmethod
    def from_hash(h: dict[str, str]) -> PlanRecord:
        def f(name: str) -> float | None:
            v = h.get(name)
            return float(v) if v not in (None, "") else None

        return PlanRecord(
            id=h["id"],
            tenant=h["tenant"],
            status=h["status"],
            objective=h["objective"],
            created_at=float(h["created_at"]),
            updated_at=float(h.get("updated_at") or h["created_at"]),
            started_at=f("started_at"),
            finished_at=f("finished_at"),
            cancel_requested_at=f("cancel_requested_at"),
            message=h.get("message", ""),
            anatomy_id=h.get("anatomy_id") or None,
            parameter_set=json.loads(h["parameter_set"]) if h.get("parameter_set") else None,
            problem_json=h.get("problem", ""),
            time_limit_s=float(h["time_limit_s"]),
            attempt=int(h.get("attempt") or 0),
            crashes=int(h.get("crashes") or 0),
            solution_count=int(h.get("solution_count") or 0),
            best_cost=f("best_cost"),
            best_force=f("best_force"),
            best_length=f("best_length"),
            progress=json.loads(h["progress"]) if h.get("progress") else None,
            body_sha256=h.get("body_sha256", ""),
            run_s_prior=float(h.get("run_s_prior") or 0.0),
        )


STATUS_FIELDS = (
    "id",
    "tenant",
    "status",
    "objective",
    "created_at",
    "updated_at",
    "started_at",
    "finished_at",
    "cancel_requested_at",
    "message",
    "anatomy_id",
    "parameter_set",
    "time_limit_s",
    "attempt",
    "crashes",
    "solution_count",
    "best_cost",
    "best_force",
    "best_length",
    "progress",
    "run_s_prior",
)
"""Hash fields a status read needs (not the problem JSON, which may be large)."""


def record_from_fields(values: list[str | None]) -> PlanRecord | None:
    """PlanRecord from ``HMGET plan *STATUS_FIELDS`` (None if the job does not exist)."""
    if values[0] is None:
        return None
    h = {k: v for k, v in zip(STATUS_FIELDS, values, strict=True) if v is not None}
    return PlanRecord.from_hash(h)


@dataclass(frozen=True)
class Retention:
    """What a job keeps once it is finished, recorded in it at submission."""

    retain_s: int
    """Seconds from the final transition until the job expires; 0 = until deleted."""
    mode: Literal["full", "final"]
    """``final``: only the best solution (and the status events) are kept."""
    keep_progress_events: bool

    @staticmethod
    def from_settings(s: Settings) -> Retention:
        return Retention(s.plan_retention_s, s.plan_retention_mode, s.plan_keep_progress_events)


@dataclass(frozen=True)
class SubmitResult:
    outcome: str
    """ok | idem | no_anatomy | anatomy_status | too_many"""
    plan_id: str | None = None
    idem_body_sha256: str | None = None
    anatomy_status: str | None = None


@dataclass(frozen=True)
class StartResult:
    outcome: str
    """run | terminal | missing | exhausted | cancelled"""
    attempt: int = 0
    solution_count: int = 0
    best_cost: float | None = None
    run_s_prior: float = 0.0


class PlanStore:
    """Sync store (workers, and the API through its thread pool for writes)."""

    def __init__(
        self,
        client: redis.Redis,
        keys: RedisKeys | None = None,
        replica_wait: ReplicaWait | None = None,
    ) -> None:
        self.r = client
        self.k = keys or get_keys()
        self.replica_wait = replica_wait  # WAIT after a job's acceptance
        self._submit = client.register_script(_SUBMIT)
        self._start = client.register_script(_START)
        self._add = client.register_script(_ADD_SOLUTION)
        self._progress = client.register_script(_PROGRESS)
        self._finish = client.register_script(_FINISH)
        self._hand_back = client.register_script(_HAND_BACK)
        self._cancel = client.register_script(_CANCEL)
        self._delete = client.register_script(_DELETE)

    def _lifecycle_keys(self, tenant: str, plan_id: str, anatomy_id: str | None) -> list[str]:
        k = self.k
        return [
            k.plan(tenant, plan_id),
            k.plan_events(tenant, plan_id),
            k.active_plans(tenant),
            k.anatomy_jobs(tenant, anatomy_id) if anatomy_id else "",
            k.plan_cancel(tenant, plan_id),
            k.running_jobs(),
        ]

    # ---------------------------------------------------------------- API side
    def submit(
        self,
        tenant: str,
        plan_id: str,
        *,
        problem_json: str,
        objective: str,
        time_limit_s: float,
        body_sha256: str,
        anatomy_id: str | None,
        parameter_set: dict[str, Any] | None,
        max_active: int,
        idempotency_key_sha256: str | None,
        idempotency_ttl_s: int,
        retention: Retention | None = None,
    ) -> SubmitResult:
        """Create the job (see ``_SUBMIT``). ``retention`` is recorded in the job and applied
        by its final transition; None keeps the finished job and all its events."""
        now = time.time()
        kept = retention or Retention(retain_s=0, mode="full", keep_progress_events=True)
        k = self.k
        fields = {
            "id": plan_id,
            "tenant": tenant,
            "status": "queued",
            "objective": objective,
            "created_at": repr(now),
            "updated_at": repr(now),
            "message": "queued",
            "anatomy_id": anatomy_id or "",
            "parameter_set": json.dumps(parameter_set) if parameter_set else "",
            "problem": problem_json,
            "time_limit_s": repr(time_limit_s),
            "attempt": "0",
            "crashes": "0",
            "solution_count": "0",
            "body_sha256": body_sha256,
            "index_member": index_member(now, plan_id),
            "retain_s": str(kept.retain_s),
            "retain_mode": kept.mode,
            "trim_progress": "0" if kept.keep_progress_events else "1",
        }
        flat: list[str] = []
        for name, value in fields.items():
            flat += [name, value]
        idem_key = k.idempotency(tenant, idempotency_key_sha256) if idempotency_key_sha256 else ""
        res = run_script(
            self.r,
            self._submit,
            [
                k.plan(tenant, plan_id),
                k.plan_events(tenant, plan_id),
                k.plan_index(tenant),
                k.active_plans(tenant),
                idem_key or k.plan(tenant, plan_id) + ":noidem",
                k.anatomy(tenant, anatomy_id) if anatomy_id else k.plan(tenant, plan_id),
                k.anatomy_jobs(tenant, anatomy_id) if anatomy_id else k.plan(tenant, plan_id),
                k.unenqueued_plans(),
                k.plan_tenants(),
            ],
            [
                plan_id,
                fields["index_member"],
                str(max_active),
                "1" if idem_key else "0",
                f"{body_sha256} {plan_id}",
                str(idempotency_ttl_s),
                "1" if anatomy_id else "0",
                repr(now),
                str(len(fields)),
                *flat,
            ],
            self.replica_wait,
            f"accepted job {plan_id}",
        )
        outcome, detail = res[0], res[1]
        if outcome == "idem":
            body, existing = detail.split(" ", 1)
            return SubmitResult("idem", plan_id=existing, idem_body_sha256=body)
        if outcome == "anatomy_status":
            return SubmitResult(outcome, anatomy_status=detail)
        if outcome == "ok":
            return SubmitResult("ok", plan_id=plan_id)
        return SubmitResult(outcome)

    def mark_enqueued(self, tenant: str, plan_id: str) -> None:
        """The broker holds the job's message: nothing for the reaper to recover."""
        self.r.zrem(self.k.unenqueued_plans(), f"{tenant} {plan_id}")

    def get(self, tenant: str, plan_id: str) -> PlanRecord | None:
        if not is_valid_id(plan_id, "plan"):
            return None
        h: dict[str, str] = self.r.hgetall(self.k.plan(tenant, plan_id))  # type: ignore[assignment]
        return PlanRecord.from_hash(h) if h else None

    def cancel(self, tenant: str, plan: PlanRecord) -> tuple[str, str]:
        """-> (outcome, status): missing | terminal | cancelled | requested."""
        res = self._cancel(
            keys=self._lifecycle_keys(tenant, plan.id, plan.anatomy_id),
            args=[plan.id, repr(time.time())],
        )
        return str(res[0]), str(res[1])

    def delete(self, tenant: str, plan_id: str) -> tuple[str, str]:
        """-> (outcome, status): missing | active (queued or running: not deleted) | deleted.

        Removes the job, its events, solutions, flags, its entries in the tenant's listing,
        the active/running/unsent sets and its Idempotency-Key, in one script."""
        if not is_valid_id(plan_id, "plan"):
            return "missing", ""
        k = self.k
        res = self._delete(
            keys=[
                k.plan(tenant, plan_id),
                k.plan_events(tenant, plan_id),
                k.plan_solutions(tenant, plan_id),
                k.plan_index(tenant),
                k.active_plans(tenant),
                k.running_jobs(),
                k.unenqueued_plans(),
                k.plan_cancel(tenant, plan_id),
            ],
            args=[plan_id],
        )
        return str(res[0]), str(res[1])

    def fail_unqueued(self, tenant: str, plan: PlanRecord, message: str) -> None:
        """The broker refused the message: the job must not stay ``queued`` forever."""
        self.finish(tenant, plan.id, plan.anatomy_id, None, "failed", message)

    def solutions(self, tenant: str, plan_id: str, start: int, count: int) -> list[str]:
        raw: list[str] = self.r.lrange(
            self.k.plan_solutions(tenant, plan_id), start, start + count - 1
        )  # type: ignore[assignment]
        return raw

    # ---------------------------------------------------------------- worker side
    def start(
        self,
        tenant: str,
        plan_id: str,
        anatomy_id: str | None,
        worker: str,
        max_crashes: int,
        lease_s: float = 10.0,
    ) -> StartResult:
        lease = self.r.get(self.k.plan_lease(tenant, plan_id))
        dead = lease if isinstance(lease, str) and lapsed_here(lease) else ""
        res = self._start(
            keys=self._lifecycle_keys(tenant, plan_id, anatomy_id),
            args=[
                plan_id, str(max_crashes), worker, repr(time.time()), str(int(lease_s * 1000)),
                holder_id(), dead,
            ],
        )  # fmt: skip
        if res[0] != "run":
            return StartResult(str(res[0]))
        return StartResult(
            "run",
            attempt=int(res[1]),
            solution_count=int(res[2]),
            best_cost=float(res[3]) if res[3] else None,
            run_s_prior=float(res[4]),
        )

    def add_solution(
        self,
        tenant: str,
        plan_id: str,
        attempt: int,
        seq: int,
        cost: float,
        solution_json: str,
        force: float | None,
        length: float,
        found_at: float | None = None,
    ) -> tuple[int, str]:
        """-> (1, stream id) stored; -1 superseded attempt; -2 not running; -3 sequence taken;
        -4 not an improvement."""
        k = self.k
        res = self._add(
            keys=[
                k.plan(tenant, plan_id),
                k.plan_solutions(tenant, plan_id),
                k.plan_events(tenant, plan_id),
            ],
            args=[
                str(attempt),
                str(seq),
                repr(cost),
                solution_json,
                "" if force is None else repr(force),
                repr(length),
                repr(time.time()),
                repr(found_at if found_at is not None else time.time()),
            ],
        )
        return int(res[0]), str(res[1])

    def progress(
        self, tenant: str, plan_id: str, attempt: int, progress_json: str, elapsed_s: float
    ) -> int:
        k = self.k
        return int(
            self._progress(
                keys=[k.plan(tenant, plan_id), k.plan_events(tenant, plan_id)],
                args=[str(attempt), progress_json, repr(elapsed_s), repr(time.time())],
            )
        )

    def finish(
        self,
        tenant: str,
        plan_id: str,
        anatomy_id: str | None,
        attempt: int | None,
        status: str,
        message: str,
        progress_json: str = "",
    ) -> int:
        """1 finished; 0 already terminal; -1 superseded attempt; -3 unknown job."""
        assert status in TERMINAL
        return int(
            self._finish(
                keys=self._lifecycle_keys(tenant, plan_id, anatomy_id),
                args=[
                    plan_id,
                    "" if attempt is None else str(attempt),
                    status,
                    message,
                    repr(time.time()),
                    progress_json,
                ],
            )
        )

    def hand_back(
        self, tenant: str, plan_id: str, attempt: int, message: str, elapsed_s: float
    ) -> int:
        """Back to ``queued`` with its solutions and run time kept, and recorded as not yet
        sent (like a new job): the caller sends it again and calls :meth:`mark_enqueued`; if
        it dies first, the reaper sends it (``reap_unenqueued``). 1 handed back; 0 not
        running; -1 superseded attempt."""
        k = self.k
        return int(
            self._hand_back(
                keys=[
                    k.plan(tenant, plan_id),
                    k.plan_events(tenant, plan_id),
                    k.running_jobs(),
                    k.unenqueued_plans(),
                ],
                args=[
                    str(attempt),
                    message,
                    repr(time.time()),
                    repr(elapsed_s),
                    f"{tenant} {plan_id}",
                ],
            )
        )

    def watch_state(
        self,
        tenant: str,
        plan_id: str,
        worker_drain_key: str,
        renew_lease: tuple[int, float] | None = None,
    ) -> tuple[bool, str | None, bool]:
        """(cancel requested, current attempt, worker draining) in one round trip; renews the
        job's lease (attempt, seconds) when asked, only while this attempt is current."""
        k = self.k
        pipe = self.r.pipeline(transaction=False)
        pipe.exists(k.plan_cancel(tenant, plan_id))
        pipe.hget(k.plan(tenant, plan_id), "attempt")
        pipe.exists(worker_drain_key)
        if renew_lease is not None:
            attempt_no, lease_s = renew_lease
            value = f"{attempt_no} {holder_id()}"
            pipe.set(k.plan_lease(tenant, plan_id), value, px=int(lease_s * 1000))
        cancel, attempt, drain = pipe.execute()[:3]
        return bool(cancel), attempt, bool(drain)


def reap_orphans(client: redis.Redis, keys: RedisKeys, lock_s: float) -> list[tuple[str, str]]:
    """Running plans whose lease lapsed: (tenant, plan_id) to send again.

    The lease lapses when the worker died outright (machine loss, kill -9 of the whole
    group: its message stays unacknowledged until the broker's visibility timeout) or when
    the task ended without recording a final state (e.g. Redis was unreachable at that
    moment). The scan is shared with fit jobs (services/stores/leases.py).
    """
    kind = LeasedKind(keys.running_jobs(), keys.plan, keys.plan_lease, keys.reap_claim)
    return reap_lapsed(client, kind, lock_s)


def reap_unenqueued(
    client: redis.Redis, keys: RedisKeys, older_than_s: float
) -> list[tuple[str, str]]:
    """Queued jobs whose message never reached the broker (the API died between storing the
    job and sending it): (tenant, plan_id) to enqueue."""
    return reap_unsent(client, keys.unenqueued_plans(), keys.plan, "queued", older_than_s)


async def resolve_solutions(
    client: aredis.Redis, keys: RedisKeys, tenant: str, plan_id: str, seqs: list[str]
) -> list[str | None]:
    """The bodies of the solutions that ``solution`` events refer to by sequence number, in
    one atomic read (None for one a compacted plan no longer keeps: a newer, better one
    follows it in the stream)."""
    script = client.register_script(RESOLVE_SOLUTIONS)
    res = await script(
        keys=[keys.plan(tenant, plan_id), keys.plan_solutions(tenant, plan_id)], args=seqs
    )
    return [None if body is None else str(body) for body in res]


def prune_listing(
    client: redis.Redis, keys: RedisKeys, tenant: str, members: list[str]
) -> list[str]:
    """Drop from the tenant's plan listing the members whose job no longer exists (expired by
    retention); returns them. Safe without a script: plan IDs are never reused, so a job
    that is gone never comes back."""
    if not members:
        return []
    pipe = client.pipeline(transaction=False)
    for m in members:
        pipe.exists(keys.plan(tenant, member_id(m)))
    gone = [m for m, alive in zip(members, pipe.execute(), strict=True) if not alive]
    if gone:
        client.zrem(keys.plan_index(tenant), *gone)
    return gone


def sweep_expired_plans(
    client: redis.Redis, keys: RedisKeys, per_tenant: int = 500, chunk: int = 50
) -> int:
    """Listing entries of expired plans removed, walking each tenant's listing from its
    oldest entry in chunks of ``chunk``, at most ``per_tenant`` entries, and stopping after
    the first chunk that holds a live plan: retention expires the oldest plans first, so a
    sweep that finds nothing costs one chunk per tenant. What it misses (a plan kept longer
    among expired ones) a listing request prunes from the pages it reads."""
    removed = 0
    tenants: set[str] = client.smembers(keys.plan_tenants())  # type: ignore[assignment]
    for tenant in sorted(tenants):
        if not is_valid_tenant(tenant):
            continue
        index = keys.plan_index(tenant)
        examined = 0
        while examined < per_tenant:
            # oldest entries first; the ones removed before no longer take places
            members: list[str] = client.zrangebylex(
                index, "-", "+", start=0, num=min(chunk, per_tenant - examined)
            )  # type: ignore[assignment]
            gone = prune_listing(client, keys, tenant, members)
            removed += len(gone)
            examined += len(members)
            if not members or len(gone) < len(members):
                break
    return removed
