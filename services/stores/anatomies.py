"""Anatomies in Redis: the uploaded mesh bytes (the source of truth) plus validated metadata.

The meshes are kept as uploaded so any worker on any machine can rebuild the ``Anatomy``; its
preparation for planning is stored beside them (services.stores.prepared) and deleted with
them. Status: ``processing`` until a worker has prepared it, then ``ready`` (or ``failed``
with a reason). Deletion is refused while an
active plan uses the anatomy (the plan-submission script adds itself to ``anatomy_jobs``).

Preparation is a job like a plan (services/stores/leases.py): the upload is stored together
with an outbox entry (removed once the broker has the message, re-sent by a worker's reaper
otherwise) and its idempotency key; each delivery starts an attempt that holds a renewed
lease, so a delivery while the lease is live is a duplicate, a lapsed lease (worker killed)
is re-sent within seconds, and an anatomy whose preparation keeps killing its worker ends
``failed`` after the same number of attempts as a plan.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import redis

from services.stores.keys import RedisKeys, get_keys, is_valid_id, new_id
from services.stores.leases import LeasedKind, holder_id, lapsed_here, reap_lapsed, reap_unsent
from services.stores.pagination import index_member, page_ids

STATUSES = ("processing", "ready", "failed")


@dataclass(frozen=True)
class MeshUpload:
    data: bytes
    filename: str
    role: str
    structure: str
    label_names: Mapping[int, str] | None = None
    """Names of the file's binary STL attribute words (labels), when the upload gave them."""
    frame: str = "LPS"
    """Patient frame of the file's coordinates (services.anatomy.frames)."""
    volume: Mapping[str, Any] | None = None
    """For a label volume (role ``volume``): its label table (``label_table``), whether the
    table was explicit (``strict``) and its header summary (``source``). A volume is turned
    into surfaces by the preparation, which stores them beside it (attach_surfaces)."""
    tissue: str | None = None
    """The tissue named by a ``tissue`` structure's upload (None: its structure name)."""


VOLUME_ROLE = "volume"
_DOUBLE_SUFFIXES = ("seg.nrrd", "nii.gz")


def file_format(filename: str) -> str:
    """The stored format of an upload: its name's ending (two parts for .nii.gz, .seg.nrrd)."""
    name = filename.lower()
    for suffix in _DOUBLE_SUFFIXES:
        if name.endswith("." + suffix):
            return suffix
    return name.rsplit(".", 1)[-1]


@dataclass(frozen=True)
class AnatomyRecord:
    id: str
    tenant: str
    name: str
    status: str
    created_at: float
    updated_at: float
    content_hash: str
    structures: list[dict[str, Any]]
    files: list[dict[str, Any]]
    """Per file: role, structure, extension, label names if any (the client's file name is
    not kept)."""
    error: str | None = None
    grid: dict[str, Any] | None = None
    active_plans: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    """Anatomy-wide facts recorded by its preparation (e.g. labels of a volume not used)."""


_DELETE_LUA = """
if redis.call('EXISTS', KEYS[1]) == 0 then return 0 end
if redis.call('SCARD', KEYS[2]) > 0 then return -1 end
local n = tonumber(redis.call('HGET', KEYS[1], 'file_count') or '0')
for i = 0, n - 1 do redis.call('DEL', KEYS[1] .. ':mesh:' .. i) end
local member = redis.call('HGET', KEYS[1], 'index_member')
local idem = redis.call('HGET', KEYS[1], 'idempotency_key')
redis.call('DEL', KEYS[1], KEYS[2], KEYS[1] .. ':prepared', KEYS[1] .. ':lease')
if member then redis.call('ZREM', KEYS[3], member) end
if idem and idem ~= '' then redis.call('DEL', idem) end
return 1
"""

# KEYS: anatomy, lease, preparing set. ARGV: max attempts, now, lease ms, member, holder,
# lease value known dead (or '')
# A live lease that is not known dead belongs to a preparation running elsewhere: this
# delivery is a duplicate ('leased', nothing changes).
_START_LUA = """
local st = redis.call('HGET', KEYS[1], 'status')
if not st then return {'missing', ''} end
if st ~= 'processing' then return {'terminal', st} end
local lease = redis.call('GET', KEYS[2])
if lease and lease ~= ARGV[6] then return {'leased', ''} end
local a = redis.call('HINCRBY', KEYS[1], 'attempts', 1)
if a > tonumber(ARGV[1]) then
  redis.call('HSET', KEYS[1], 'status', 'failed', 'updated_at', ARGV[2], 'error',
             'the worker preparing this anatomy stopped unexpectedly ' .. (a - 1) ..
             ' time(s); giving up (upload simpler meshes, or ask for a larger worker)')
  redis.call('DEL', KEYS[2])
  redis.call('SREM', KEYS[3], ARGV[4])
  return {'exhausted', tostring(a - 1)}
end
redis.call('SET', KEYS[2], a .. ' ' .. ARGV[5], 'PX', tonumber(ARGV[3]))
redis.call('SADD', KEYS[3], ARGV[4])
return {'run', tostring(a)}
"""

# KEYS: anatomy, lease. ARGV: attempt, lease ms, holder -> 1 renewed | 0 not ours
_RENEW_LUA = """
if redis.call('HGET', KEYS[1], 'status') ~= 'processing' then return 0 end
if redis.call('HGET', KEYS[1], 'attempts') ~= ARGV[1] then return 0 end
redis.call('SET', KEYS[2], ARGV[1] .. ' ' .. ARGV[3], 'PX', tonumber(ARGV[2]))
return 1
"""

# KEYS: anatomy, lease, preparing set. ARGV: attempt, member, then field/value pairs
# -> 'ok' | 'missing' (deleted meanwhile) | 'fenced' (a later attempt owns it) | 'terminal'
_FINISH_LUA = """
local st = redis.call('HGET', KEYS[1], 'status')
if not st then return 'missing' end
if redis.call('HGET', KEYS[1], 'attempts') ~= ARGV[1] then return 'fenced' end
if st ~= 'processing' then return 'terminal' end
for i = 3, #ARGV, 2 do redis.call('HSET', KEYS[1], ARGV[i], ARGV[i + 1]) end
redis.call('DEL', KEYS[2])
redis.call('SREM', KEYS[3], ARGV[2])
return 'ok'
"""


# KEYS: anatomy, then one mesh key per surface. ARGV: attempt, files JSON, structures JSON,
# content hash, file count, now, notes JSON, then the surfaces' bytes.
_ATTACH_LUA = """
local st = redis.call('HGET', KEYS[1], 'status')
if not st then return 'missing' end
if redis.call('HGET', KEYS[1], 'attempts') ~= ARGV[1] then return 'fenced' end
if st ~= 'processing' then return 'terminal' end
for i = 2, #KEYS do redis.call('SET', KEYS[i], ARGV[6 + i]) end
redis.call('HSET', KEYS[1], 'files', ARGV[2], 'structures', ARGV[3], 'content_hash', ARGV[4],
           'file_count', ARGV[5], 'updated_at', ARGV[6], 'notes', ARGV[7])
return 'ok'
"""


def _file_entry(u: MeshUpload) -> dict[str, Any]:
    """What is kept of an upload beside its bytes (never the client's file name)."""
    entry: dict[str, Any] = {
        "role": u.role,
        "structure": u.structure,
        "format": file_format(u.filename),
    }
    if u.label_names:
        entry["label_names"] = {str(k): v for k, v in sorted(u.label_names.items())}
    if u.frame != "LPS":
        entry["frame"] = u.frame
    if u.volume:
        entry.update(u.volume)
    if u.tissue:
        entry["tissue"] = u.tissue
    return entry


@dataclass(frozen=True)
class CreateResult:
    record: AnatomyRecord | None
    """The stored anatomy; None when the Idempotency-Key was used before."""
    idempotent_with: str | None = None
    """``"{body_sha256} {anatomy_id}"`` stored for that key."""


class AnatomyInUseError(Exception):
    def __init__(self, plan_ids: list[str]) -> None:
        super().__init__("anatomy in use")
        self.plan_ids = plan_ids


class AnatomyStore:
    def __init__(
        self, client: redis.Redis, binary_client: redis.Redis, keys: RedisKeys | None = None
    ) -> None:
        self.r = client
        self.rb = binary_client
        self.k = keys or get_keys()
        self._delete = self.r.register_script(_DELETE_LUA)
        self._start = self.r.register_script(_START_LUA)
        self._renew = self.r.register_script(_RENEW_LUA)
        self._finish = self.r.register_script(_FINISH_LUA)
        self._attach = self.rb.register_script(_ATTACH_LUA)

    def create(
        self,
        tenant: str,
        uploads: list[MeshUpload],
        structures: list[dict[str, Any]],
        content_hash: str,
        name: str = "",
        *,
        body_sha256: str = "",
        idempotency_key_sha256: str | None = None,
        idempotency_ttl_s: int = 24 * 3600,
    ) -> CreateResult:
        """Store meshes, metadata, the outbox entry and the idempotency key in one
        transaction, status ``processing``. A key already used (even by a concurrent request)
        stores nothing and answers what it is bound to."""
        anatomy_id = new_id("anatomy")
        now = time.time()
        files = [_file_entry(u) for u in uploads]
        key = self.k.anatomy(tenant, anatomy_id)
        idem = (
            self.k.anatomy_idempotency(tenant, idempotency_key_sha256)
            if idempotency_key_sha256
            else ""
        )
        with self.rb.pipeline(transaction=True) as pipe:
            while True:
                try:
                    if idem:
                        pipe.watch(idem)
                        existing = pipe.get(idem)
                        if existing is not None:
                            text = existing if isinstance(existing, str) else existing.decode()
                            return CreateResult(None, text)
                    pipe.multi()
                    for i, u in enumerate(uploads):
                        pipe.set(self.k.anatomy_mesh(tenant, anatomy_id, i), u.data)
                    pipe.hset(
                        key,
                        mapping={
                            "id": anatomy_id,
                            "tenant": tenant,
                            "name": name,
                            "status": "processing",
                            "created_at": repr(now),
                            "updated_at": repr(now),
                            "content_hash": content_hash,
                            "structures": json.dumps(structures),
                            "files": json.dumps(files),
                            "file_count": str(len(uploads)),
                            "index_member": index_member(now, anatomy_id),
                            "attempts": "0",
                            "body_sha256": body_sha256,
                            "idempotency_key": idem,
                        },
                    )
                    pipe.zadd(self.k.anatomy_index(tenant), {index_member(now, anatomy_id): 0})
                    pipe.zadd(self.k.unenqueued_anatomies(), {f"{tenant} {anatomy_id}": now})
                    if idem:
                        pipe.set(idem, f"{body_sha256} {anatomy_id}", ex=idempotency_ttl_s)
                    pipe.execute()
                    break
                except redis.WatchError:
                    continue  # the key was taken meanwhile: look again
        rec = self.get(tenant, anatomy_id)
        assert rec is not None
        return CreateResult(rec)

    def idempotent(self, tenant: str, key_sha256: str) -> str | None:
        """``"{body_sha256} {anatomy_id}"`` bound to an Idempotency-Key, if any."""
        value: str | None = self.r.get(self.k.anatomy_idempotency(tenant, key_sha256))  # type: ignore[assignment]
        return value

    def mark_enqueued(self, tenant: str, anatomy_id: str) -> None:
        """The broker holds the preparation's message: nothing for the reaper to recover."""
        self.r.zrem(self.k.unenqueued_anatomies(), f"{tenant} {anatomy_id}")

    def get(self, tenant: str, anatomy_id: str) -> AnatomyRecord | None:
        if not is_valid_id(anatomy_id, "anatomy"):
            return None
        pipe = self.r.pipeline(transaction=False)
        pipe.hgetall(self.k.anatomy(tenant, anatomy_id))
        pipe.smembers(self.k.anatomy_jobs(tenant, anatomy_id))
        h, jobs = pipe.execute()
        if not h:
            return None
        return _record(h, sorted(jobs))

    def page(
        self, tenant: str, *, after: str | None, limit: int
    ) -> tuple[list[AnatomyRecord], str | None]:
        """Newest first; ``after`` is the opaque cursor of the previous page."""
        ids, nxt = page_ids(self.r, self.k.anatomy_index(tenant), after=after, limit=limit)
        return [rec for i in ids if (rec := self.get(tenant, i)) is not None], nxt

    def mesh_uploads(self, tenant: str, anatomy_id: str) -> list[MeshUpload]:
        """The anatomy's surface files (uploaded meshes, or those extracted from its label
        volume; the volume itself is left out: see :meth:`volume_upload`)."""
        return [u for u in self._uploads(tenant, anatomy_id) if u.role != VOLUME_ROLE]

    def volume_upload(self, tenant: str, anatomy_id: str) -> MeshUpload | None:
        """The uploaded label volume, if the anatomy came from one."""
        return next((u for u in self._uploads(tenant, anatomy_id) if u.role == VOLUME_ROLE), None)

    def _uploads(self, tenant: str, anatomy_id: str) -> list[MeshUpload]:
        rec = self.get(tenant, anatomy_id)
        if rec is None:
            raise KeyError(anatomy_id)
        pipe = self.rb.pipeline(transaction=False)
        for i in range(len(rec.files)):
            pipe.get(self.k.anatomy_mesh(tenant, anatomy_id, i))
        blobs = pipe.execute()
        out = []
        for f, blob in zip(rec.files, blobs, strict=True):
            if blob is None:
                raise KeyError(f"mesh bytes of {anatomy_id} missing")
            names = {int(k): str(v) for k, v in (f.get("label_names") or {}).items()} or None
            volume: dict[str, Any] | None = {
                k: f[k] for k in ("label_table", "strict", "source") if k in f
            } or None
            out.append(
                MeshUpload(
                    blob,
                    f"mesh.{f['format']}",
                    f["role"],
                    f["structure"],
                    names,
                    frame=f.get("frame", "LPS"),
                    volume=volume,
                    tissue=f.get("tissue"),
                )
            )
        return out

    def attach_surfaces(
        self,
        tenant: str,
        anatomy_id: str,
        attempt: str,
        uploads: list[MeshUpload],
        structures: list[dict[str, Any]],
        content_hash: str,
        notes: list[str],
    ) -> str:
        """Store the surfaces extracted from the anatomy's label volume after it (mesh files
        1..n), with their metadata and the new content hash, in one script fenced by the
        preparation's attempt: 'ok' | 'missing' | 'fenced' | 'terminal'. A redelivered
        preparation finds them and does not extract again."""
        rec = self.get(tenant, anatomy_id)
        if rec is None:
            return "missing"
        volume = [f for f in rec.files if f["role"] == VOLUME_ROLE]
        files = volume + [_file_entry(u) for u in uploads]
        keys = [self.k.anatomy(tenant, anatomy_id)] + [
            self.k.anatomy_mesh(tenant, anatomy_id, len(volume) + i) for i in range(len(uploads))
        ]
        args: list[str | bytes] = [
            attempt,
            json.dumps(files),
            json.dumps(structures),
            content_hash,
            str(len(files)),
            repr(time.time()),
            json.dumps(notes),
            *[u.data for u in uploads],
        ]
        res = self._attach(keys=keys, args=args)
        return res.decode() if isinstance(res, bytes) else str(res)

    def set_status(
        self,
        tenant: str,
        anatomy_id: str,
        status: str,
        *,
        error: str | None = None,
        grid: dict[str, Any] | None = None,
    ) -> bool:
        """Only while the anatomy exists (a concurrent DELETE wins)."""
        assert status in STATUSES
        key = self.k.anatomy(tenant, anatomy_id)
        mapping: dict[str, str | bytes | int | float] = {
            "status": status,
            "updated_at": repr(time.time()),
        }
        if error is not None:
            mapping["error"] = error
        if grid is not None:
            mapping["grid"] = json.dumps(grid)
        with self.r.pipeline(transaction=True) as pipe:
            while True:
                try:
                    pipe.watch(key)
                    if not pipe.exists(key):
                        return False
                    pipe.multi()
                    pipe.hset(key, mapping=mapping)  # type: ignore[arg-type]
                    pipe.execute()
                    return True
                except redis.WatchError:
                    # written meanwhile (another status update, or a DELETE): look again,
                    # so only a real DELETE makes this False
                    continue

    def _lease_keys(self, tenant: str, anatomy_id: str) -> list[str]:
        k = self.k
        return [
            k.anatomy(tenant, anatomy_id),
            k.anatomy_lease(tenant, anatomy_id),
            k.preparing_anatomies(),
        ]

    def start_preparation(
        self, tenant: str, anatomy_id: str, max_attempts: int, lease_s: float
    ) -> tuple[str, str]:
        """('run', attempt) | ('leased', '') a duplicate delivery | ('terminal', status) |
        ('missing', '') | ('exhausted', losses): the anatomy is now ``failed``.

        A started attempt holds a lease of ``lease_s``; keep it with
        :meth:`renew_preparation`."""
        keys = self._lease_keys(tenant, anatomy_id)
        lease = self.r.get(keys[1])
        dead = lease if isinstance(lease, str) and lapsed_here(lease) else ""
        res = self._start(
            keys=keys,
            args=[
                max_attempts, repr(time.time()), int(lease_s * 1000), f"{tenant} {anatomy_id}",
                holder_id(), dead,
            ],
        )  # fmt: skip
        return str(res[0]), str(res[1])

    def renew_preparation(self, tenant: str, anatomy_id: str, attempt: str, lease_s: float) -> bool:
        """Extend the attempt's lease; False once it is finished or superseded."""
        keys = self._lease_keys(tenant, anatomy_id)[:2]
        return bool(self._renew(keys=keys, args=[attempt, int(lease_s * 1000), holder_id()]))

    def finish_preparation(
        self,
        tenant: str,
        anatomy_id: str,
        attempt: str,
        status: str,
        *,
        error: str | None = None,
        grid: dict[str, Any] | None = None,
    ) -> str:
        """'ok' | 'missing' (deleted meanwhile) | 'fenced' | 'terminal'; releases the lease."""
        assert status in ("ready", "failed")
        args = [
            attempt,
            f"{tenant} {anatomy_id}",
            "status",
            status,
            "updated_at",
            repr(time.time()),
        ]
        if error is not None:
            args += ["error", error]
        if grid is not None:
            args += ["grid", json.dumps(grid)]
        return str(self._finish(keys=self._lease_keys(tenant, anatomy_id), args=args))

    def delete(self, tenant: str, anatomy_id: str) -> bool:
        """True if deleted, False if unknown; AnatomyInUseError while a plan uses it."""
        if not is_valid_id(anatomy_id, "anatomy"):
            return False
        k = self.k
        res = int(
            self._delete(
                keys=[
                    k.anatomy(tenant, anatomy_id),
                    k.anatomy_jobs(tenant, anatomy_id),
                    k.anatomy_index(tenant),
                ],
            )
        )
        if res == -1:
            jobs: set[str] = self.r.smembers(k.anatomy_jobs(tenant, anatomy_id))  # type: ignore[assignment]
            raise AnatomyInUseError(sorted(jobs))
        return res == 1


def _record(h: dict[str, str], jobs: list[str]) -> AnatomyRecord:
    return AnatomyRecord(
        id=h["id"],
        tenant=h["tenant"],
        name=h.get("name", ""),
        status=h["status"],
        created_at=float(h["created_at"]),
        updated_at=float(h.get("updated_at", h["created_at"])),
        content_hash=h.get("content_hash", ""),
        structures=json.loads(h.get("structures", "[]")),
        files=json.loads(h.get("files", "[]")),
        error=h.get("error") or None,
        grid=json.loads(h["grid"]) if h.get("grid") else None,
        active_plans=jobs,
        notes=json.loads(h.get("notes", "[]")),
    )


def reap_orphaned_preparations(
    client: redis.Redis, keys: RedisKeys, lock_s: float
) -> list[tuple[str, str]]:
    """Preparations whose lease lapsed (their worker died): (tenant, anatomy_id) to send
    again; the next delivery counts the lost attempt."""
    kind = LeasedKind(
        keys.preparing_anatomies(),
        keys.anatomy,
        keys.anatomy_lease,
        keys.anatomy_reap_claim,
        running_status="processing",
    )
    return reap_lapsed(client, kind, lock_s)


def reap_unenqueued_preparations(
    client: redis.Redis, keys: RedisKeys, older_than_s: float
) -> list[tuple[str, str]]:
    """Uploads stored but whose preparation never reached the broker: (tenant, anatomy_id)."""
    return reap_unsent(
        client, keys.unenqueued_anatomies(), keys.anatomy, "processing", older_than_s
    )
