"""Redis stores of the fitting service: uploaded datasets and fit jobs.

Datasets are immutable once written: a hash holding metadata JSON and the canonical runs
JSON, whose sha256 is the dataset's content hash and is re-checked on every read. Fit jobs
are a small state machine (queued -> running -> succeeded | failed | cancelled) whose
transitions run in Lua scripts fenced by the attempt number, so a redelivered task and a
late zombie attempt can never both finish a job.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Sequence
from typing import Any

import redis

from schemas.fitting import (
    DatasetIn,
    DatasetOut,
    FitErrorOut,
    FitJobOut,
    FitProgressOut,
    FitRequest,
    FitResultOut,
    RunIn,
    dataset_to_runs,
)
from services.fitting.runs import RunData
from services.stores.keys import RedisKeys, get_keys, is_valid_id, new_id
from services.stores.leases import LeasedKind, holder_id, lapsed_here, reap_lapsed
from services.stores.pagination import index_member, page_ids

TERMINAL = ("succeeded", "failed", "cancelled")


class StoreNotFoundError(LookupError):
    pass


class StoreIntegrityError(RuntimeError):
    pass


class StoreConflictError(RuntimeError):
    pass


def _page(
    client: redis.Redis, index_key: str, cursor: str | None, limit: int
) -> tuple[list[str], str | None]:
    """Newest first, exact cursors (see services/stores/pagination.py)."""
    return page_ids(client, index_key, after=cursor, limit=limit, newest_first=True)


# ------------------------------------------------------------------------------ datasets


# KEYS: 1 dataset hash, 2 index. ARGV: 1 index member -> 1 deleted | 0 unknown
_DELETE_DATASET_LUA = """
if redis.call('EXISTS', KEYS[1]) == 0 then return 0 end
redis.call('DEL', KEYS[1])
redis.call('ZREM', KEYS[2], ARGV[1])
return 1
"""


class DatasetStore:
    def __init__(self, client: redis.Redis, keys: RedisKeys | None = None) -> None:
        self.r = client
        self.k = keys or get_keys()
        self._delete = client.register_script(_DELETE_DATASET_LUA)

    def delete(self, tenant: str, dataset_id: str) -> bool:
        """Remove the dataset and its listing entry (False: unknown to this tenant).

        Parameter sets fitted from it keep their lineage (dataset ID and content sha256): a
        version is immutable. A fit still queued on it fails with ``dataset-not-found``."""
        try:
            meta = self.get(tenant, dataset_id)
        except StoreNotFoundError:
            return False
        member = index_member(meta.created_at, dataset_id)
        keys = [self.k.dataset(tenant, dataset_id), self.k.dataset_index(tenant)]
        return bool(self._delete(keys=keys, args=[member]))

    def create(
        self,
        tenant: str,
        *,
        name: str,
        description: str | None,
        runs: Sequence[RunData],
        canonical_runs: str,
        upload_format: str,
        provenance: dict[str, Any] | None,
        created_by: str,
        tissue: str | None = None,
    ) -> DatasetOut:
        sha = hashlib.sha256(canonical_runs.encode()).hexdigest()
        dataset_id = new_id("dataset")
        meta = DatasetOut(
            id=dataset_id,
            name=name,
            description=description,
            n_runs=len(runs),
            n_force_samples=sum(
                0 if r.force_depth_mm is None else int(r.force_depth_mm.size) for r in runs
            ),
            n_sheared=sum(1 for r in runs if r.shear_status.value == "sheared"),
            n_not_sheared=sum(1 for r in runs if r.shear_status.value == "not_sheared"),
            run_ids=[r.run_id for r in runs],
            content_sha256=sha,
            upload_format=upload_format,  # type: ignore[arg-type]
            created_at=time.time(),
            created_by=created_by,
            provenance=provenance,
            tissue=tissue,
        )
        key = self.k.dataset(tenant, dataset_id)
        with self.r.pipeline(transaction=True) as pipe:
            pipe.hsetnx(key, "meta", meta.model_dump_json())
            pipe.hsetnx(key, "runs", canonical_runs)
            pipe.zadd(self.k.dataset_index(tenant), {index_member(meta.created_at, dataset_id): 0})
            ok_meta, ok_runs, _ = pipe.execute()
        if not (ok_meta and ok_runs):
            raise StoreConflictError("dataset ID collision; retry")
        return meta

    def get(self, tenant: str, dataset_id: str) -> DatasetOut:
        if not is_valid_id(dataset_id, "dataset"):
            raise StoreNotFoundError(f"dataset {dataset_id!r} not found")
        raw = self.r.hget(self.k.dataset(tenant, dataset_id), "meta")
        if raw is None:
            raise StoreNotFoundError(f"dataset {dataset_id} not found")
        return DatasetOut.model_validate_json(str(raw))

    def get_runs_json(self, tenant: str, dataset_id: str) -> tuple[DatasetOut, str]:
        meta = self.get(tenant, dataset_id)
        raw = self.r.hget(self.k.dataset(tenant, dataset_id), "runs")
        if raw is None:
            raise StoreIntegrityError(f"dataset {dataset_id} has no runs")
        text = str(raw)
        if hashlib.sha256(text.encode()).hexdigest() != meta.content_sha256:
            raise StoreIntegrityError(f"dataset {dataset_id} fails its integrity check")
        return meta, text

    def get_runs(self, tenant: str, dataset_id: str) -> tuple[DatasetOut, list[RunData]]:
        meta, text = self.get_runs_json(tenant, dataset_id)
        runs_in = [RunIn.model_validate(r) for r in json.loads(text)]
        ds = DatasetIn(name=meta.name, runs=runs_in)
        return meta, dataset_to_runs(ds, prefix="stored.runs")

    def list(
        self, tenant: str, *, cursor: str | None, limit: int
    ) -> tuple[list[DatasetOut], str | None]:
        ids, nxt = _page(self.r, self.k.dataset_index(tenant), cursor, limit)
        with self.r.pipeline(transaction=False) as pipe:
            for i in ids:
                pipe.hget(self.k.dataset(tenant, i), "meta")
            metas = pipe.execute()
        return [DatasetOut.model_validate_json(str(m)) for m in metas if m is not None], nxt


# ------------------------------------------------------------------------------ fit jobs

# KEYS: 1 job hash, 2 lease, 3 running set. ARGV: 1 max attempts, 2 now, 3 lease ms, 4 member,
# 5 holder, 6 lease value known dead (or '')
# -> {'TERMINAL', status} | {'EXHAUSTED', attempts} | {'LEASED', ''} | {'OK', attempt}
# The lease (renewed by the running worker) lets the reaper re-send a fit whose whole worker
# died (services/stores/leases.py) instead of waiting for the broker's visibility timeout; a
# delivery while it is live is a duplicate, unless that lease's holder is known dead.
_START_LUA = """
local st = redis.call('HGET', KEYS[1], 'status')
if not st then return {'MISSING', ''} end
if st == 'succeeded' or st == 'failed' or st == 'cancelled' then return {'TERMINAL', st} end
if st == 'running' then
  local lease = redis.call('GET', KEYS[2])
  if lease and lease ~= ARGV[6] then return {'LEASED', ''} end
end
local a = redis.call('HINCRBY', KEYS[1], 'attempts', 1)
-- deliveries handed back by a worker shutting down warm are not lost ones
local handed = tonumber(redis.call('HGET', KEYS[1], 'handbacks') or '0')
if a - handed > tonumber(ARGV[1]) then return {'EXHAUSTED', tostring(a)} end
redis.call('HSET', KEYS[1], 'status', 'running', 'started_at', ARGV[2])
redis.call('SET', KEYS[2], tostring(a) .. ' ' .. ARGV[5], 'PX', tonumber(ARGV[3]))
redis.call('SADD', KEYS[3], ARGV[4])
return {'OK', tostring(a)}
"""

# KEYS: 1 job hash, 2 lease, 3 running set. ARGV: 1 attempt, 2 member
# -> 'OK' | 'FENCED' | 'NOT_RUNNING'
_HAND_BACK_LUA = """
if redis.call('HGET', KEYS[1], 'attempts') ~= ARGV[1] then return 'FENCED' end
if redis.call('HGET', KEYS[1], 'status') ~= 'running' then return 'NOT_RUNNING' end
redis.call('HSET', KEYS[1], 'status', 'queued')
redis.call('HINCRBY', KEYS[1], 'handbacks', 1)
redis.call('DEL', KEYS[2])
redis.call('SREM', KEYS[3], ARGV[2])
return 'OK'
"""

# KEYS: 1 job hash, 2 lease, 3 running set. ARGV: 1 attempt ('queued': only a job nobody
# started), 2 status, 3 now, 4 running-set member, then field/value pairs
_FINISH_LUA = """
local st = redis.call('HGET', KEYS[1], 'status')
if not st then return 'MISSING' end
if st == 'succeeded' or st == 'failed' or st == 'cancelled' then return 'TERMINAL' end
if ARGV[1] == 'queued' then
  if st ~= 'queued' then return 'FENCED' end
elseif redis.call('HGET', KEYS[1], 'attempts') ~= ARGV[1] then
  return 'FENCED'
end
redis.call('HSET', KEYS[1], 'status', ARGV[2], 'finished_at', ARGV[3])
for i = 5, #ARGV, 2 do redis.call('HSET', KEYS[1], ARGV[i], ARGV[i + 1]) end
redis.call('DEL', KEYS[2])
redis.call('SREM', KEYS[3], ARGV[4])
return 'OK'
"""

# KEYS: 1 job hash, 2 lease. ARGV: 1 attempt, 2 lease ms, 3 holder -> 1 renewed | 0 not ours
_RENEW_LUA = """
if redis.call('HGET', KEYS[1], 'status') ~= 'running' then return 0 end
if redis.call('HGET', KEYS[1], 'attempts') ~= ARGV[1] then return 0 end
redis.call('SET', KEYS[2], ARGV[1] .. ' ' .. ARGV[3], 'PX', tonumber(ARGV[2]))
return 1
"""

# KEYS: 1 job hash. ARGV: 1 attempt, 2 progress json
_PROGRESS_LUA = """
if redis.call('HGET', KEYS[1], 'status') ~= 'running' then return 0 end
if redis.call('HGET', KEYS[1], 'attempts') ~= ARGV[1] then return 0 end
redis.call('HSET', KEYS[1], 'progress', ARGV[2])
return 1
"""


# KEYS: 1 job hash, 2 index, 3 cancel flag, 4 lease, 5 reap claim, 6 running set
# ARGV: 1 running-set member, then index members to remove
# -> {'MISSING', ''} | {'ACTIVE', status} | {'DELETED', status}
# Only a finished fit is deleted (a queued or running one is cancelled first). The parameter
# set it published is not touched: versions are immutable and referenced by ID.
_DELETE_FIT_LUA = """
local st = redis.call('HGET', KEYS[1], 'status')
if not st then return {'MISSING', ''} end
if st ~= 'succeeded' and st ~= 'failed' and st ~= 'cancelled' then return {'ACTIVE', st} end
redis.call('DEL', KEYS[1], KEYS[3], KEYS[4], KEYS[5])
redis.call('SREM', KEYS[6], ARGV[1])
for i = 2, #ARGV do redis.call('ZREM', KEYS[2], ARGV[i]) end
return {'DELETED', st}
"""


class FitJobStore:
    def __init__(self, client: redis.Redis, keys: RedisKeys | None = None) -> None:
        self.r = client
        self.k = keys or get_keys()
        self._delete = client.register_script(_DELETE_FIT_LUA)
        self._start = client.register_script(_START_LUA)
        self._finish = client.register_script(_FINISH_LUA)
        self._progress = client.register_script(_PROGRESS_LUA)
        self._hand_back = client.register_script(_HAND_BACK_LUA)
        self._renew = client.register_script(_RENEW_LUA)

    def _lease_keys(self, tenant: str, job_id: str) -> list[str]:
        k = self.k
        return [k.fit_job(tenant, job_id), k.fit_lease(tenant, job_id), k.running_fits()]

    def create(self, tenant: str, request: FitRequest, *, created_by: str) -> FitJobOut:
        job_id = new_id("fit")
        now = time.time()
        key = self.k.fit_job(tenant, job_id)
        with self.r.pipeline(transaction=True) as pipe:
            pipe.hset(
                key,
                mapping={
                    "status": "queued",
                    "request": request.model_dump_json(),
                    "created_at": f"{now:.6f}",
                    "created_by": created_by,
                    "attempts": 0,
                    "index_member": index_member(now, job_id),
                },
            )
            pipe.zadd(self.k.fit_index(tenant), {index_member(now, job_id): 0})
            pipe.execute()
        return self.get(tenant, job_id)

    def _decode(self, job_id: str, raw: dict[str, str]) -> FitJobOut:
        def opt_float(name: str) -> float | None:
            v = raw.get(name)
            return float(v) if v else None

        return FitJobOut(
            id=job_id,
            status=raw["status"],  # type: ignore[arg-type]
            request=FitRequest.model_validate_json(raw["request"]),
            created_at=float(raw["created_at"]),
            created_by=raw.get("created_by", ""),
            started_at=opt_float("started_at"),
            finished_at=opt_float("finished_at"),
            attempts=int(raw.get("attempts", 0)),
            cancel_requested=bool(raw.get("cancel_requested_at")),
            progress=FitProgressOut.model_validate_json(raw["progress"])
            if raw.get("progress")
            else None,
            result=FitResultOut.model_validate_json(raw["result"]) if raw.get("result") else None,
            parameter_set_id=raw.get("parameter_set_id") or None,
            error=FitErrorOut.model_validate_json(raw["error"]) if raw.get("error") else None,
        )

    def get(self, tenant: str, job_id: str) -> FitJobOut:
        if not is_valid_id(job_id, "fit"):
            raise StoreNotFoundError(f"fit {job_id!r} not found")
        raw = self.r.hgetall(self.k.fit_job(tenant, job_id))
        if not raw:
            raise StoreNotFoundError(f"fit {job_id} not found")
        return self._decode(job_id, {str(a): str(b) for a, b in raw.items()})

    def list(
        self, tenant: str, *, cursor: str | None, limit: int
    ) -> tuple[list[FitJobOut], str | None]:
        ids, nxt = _page(self.r, self.k.fit_index(tenant), cursor, limit)
        out = []
        for i in ids:
            try:
                out.append(self.get(tenant, i))
            except StoreNotFoundError:
                continue
        return out, nxt

    def delete(self, tenant: str, job_id: str) -> tuple[str, str]:
        """-> (outcome, status): MISSING | ACTIVE (queued or running: not deleted) | DELETED."""
        if not is_valid_id(job_id, "fit"):
            return "MISSING", ""
        k = self.k
        key = k.fit_job(tenant, job_id)
        member, created = self.r.hmget(key, ["index_member", "created_at"])
        members = [str(member)] if member else []
        if not members and created:  # listed before the member was recorded in the job
            micros = int(float(str(created)) * 1e6)
            members = [f"{m:016d}:{job_id}" for m in (micros - 1, micros, micros + 1)]
        res = self._delete(
            keys=[
                key,
                k.fit_index(tenant),
                k.fit_cancel(tenant, job_id),
                k.fit_lease(tenant, job_id),
                k.fit_reap_claim(tenant, job_id),
                k.running_fits(),
            ],
            args=[f"{tenant} {job_id}", *members],
        )
        return str(res[0]), str(res[1])

    def start_attempt(
        self, tenant: str, job_id: str, max_attempts: int, lease_s: float = 10.0
    ) -> tuple[str, str]:
        """('OK', attempt) | ('TERMINAL', status) | ('EXHAUSTED', attempts) | ('MISSING', '')
        | ('LEASED', ''): running elsewhere under a live lease, this delivery is a duplicate.

        A started attempt holds a lease of ``lease_s``; keep it with :meth:`renew_lease`."""
        keys = self._lease_keys(tenant, job_id)
        lease = self.r.get(keys[1])
        dead = lease if isinstance(lease, str) and lapsed_here(lease) else ""
        status, value = self._start(
            keys=keys,
            args=[
                max_attempts, f"{time.time():.6f}", int(lease_s * 1000), f"{tenant} {job_id}",
                holder_id(), dead,
            ],
        )  # fmt: skip
        return str(status), str(value)

    def renew_lease(self, tenant: str, job_id: str, attempt: str, lease_s: float) -> bool:
        """Extend the running attempt's lease; False once the attempt is finished or fenced."""
        keys = self._lease_keys(tenant, job_id)[:2]
        return bool(self._renew(keys=keys, args=[attempt, int(lease_s * 1000), holder_id()]))

    def finish(self, tenant: str, job_id: str, attempt: str, status: str, **fields: str) -> str:
        args: list[str] = [attempt, status, f"{time.time():.6f}", f"{tenant} {job_id}"]
        for name, value in fields.items():
            args += [name, value]
        return str(self._finish(keys=self._lease_keys(tenant, job_id), args=args))

    def fail(self, tenant: str, job_id: str, attempt: str, kind: str, message: str) -> str:
        err = FitErrorOut(kind=kind, message=message).model_dump_json()
        return self.finish(tenant, job_id, attempt, "failed", error=err)

    def hand_back(self, tenant: str, job_id: str, attempt: str) -> str:
        """A worker shutting down warm returns its running attempt: the job is ``queued``
        again (for the redelivered message) and this delivery does not count as lost."""
        keys = self._lease_keys(tenant, job_id)
        return str(self._hand_back(keys=keys, args=[attempt, f"{tenant} {job_id}"]))

    def set_progress(
        self, tenant: str, job_id: str, attempt: str, progress: FitProgressOut
    ) -> None:
        self._progress(
            keys=[self.k.fit_job(tenant, job_id)], args=[attempt, progress.model_dump_json()]
        )

    def save_pending_result(self, tenant: str, job_id: str, result: FitResultOut) -> None:
        """Result kept before the parameter set is written (a redelivery reuses it)."""
        self.r.hset(self.k.fit_job(tenant, job_id), "pending_result", result.model_dump_json())

    def pending_result(self, tenant: str, job_id: str) -> FitResultOut | None:
        raw = self.r.hget(self.k.fit_job(tenant, job_id), "pending_result")
        return None if raw is None else FitResultOut.model_validate_json(str(raw))

    def request_cancel(self, tenant: str, job_id: str) -> FitJobOut:
        """A queued fit is ``cancelled`` at once; a running one keeps ``running`` with
        ``cancel_requested`` until its worker sees the flag and writes ``cancelled``."""
        job = self.get(tenant, job_id)
        if job.status in TERMINAL:
            return job
        with self.r.pipeline(transaction=True) as pipe:
            pipe.set(self.k.fit_cancel(tenant, job_id), "1", ex=7 * 24 * 3600)
            pipe.hsetnx(self.k.fit_job(tenant, job_id), "cancel_requested_at", f"{time.time():.6f}")
            pipe.execute()
        if job.status == "queued":
            self.finish(tenant, job_id, "queued", "cancelled")
        return self.get(tenant, job_id)

    def cancel_requested(self, tenant: str, job_id: str) -> bool:
        return bool(self.r.exists(self.k.fit_cancel(tenant, job_id)))


def reap_fit_orphans(client: redis.Redis, keys: RedisKeys, lock_s: float) -> list[tuple[str, str]]:
    """Running fits whose lease lapsed (whole worker died): (tenant, job_id) to send again."""
    kind = LeasedKind(keys.running_fits(), keys.fit_job, keys.fit_lease, keys.fit_reap_claim)
    return reap_lapsed(client, kind, lock_s)
