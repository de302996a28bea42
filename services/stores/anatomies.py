"""Anatomies in Redis: the uploaded mesh bytes (the source of truth) plus validated metadata.

The meshes are kept as uploaded so any worker on any machine can rebuild the ``Anatomy``; its
preparation for planning is stored beside them (services.stores.prepared) and deleted with
them. Status: ``processing`` until a worker has prepared it, then ``ready`` (or ``failed``
with a reason). Deletion is refused while an
active plan uses the anatomy (the plan-submission script adds itself to ``anatomy_jobs``).
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import redis

from services.stores.keys import RedisKeys, get_keys, is_valid_id, new_id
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


_DELETE_LUA = """
if redis.call('EXISTS', KEYS[1]) == 0 then return 0 end
if redis.call('SCARD', KEYS[2]) > 0 then return -1 end
local n = tonumber(redis.call('HGET', KEYS[1], 'file_count') or '0')
for i = 0, n - 1 do redis.call('DEL', KEYS[1] .. ':mesh:' .. i) end
local member = redis.call('HGET', KEYS[1], 'index_member')
redis.call('DEL', KEYS[1], KEYS[2], KEYS[1] .. ':prepared')
if member then redis.call('ZREM', KEYS[3], member) end
return 1
"""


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

    def create(
        self,
        tenant: str,
        uploads: list[MeshUpload],
        structures: list[dict[str, Any]],
        content_hash: str,
        name: str = "",
    ) -> AnatomyRecord:
        """Store meshes + metadata atomically (one MULTI), status ``processing``."""
        anatomy_id = new_id("anatomy")
        now = time.time()
        files: list[dict[str, Any]] = [
            {
                "role": u.role,
                "structure": u.structure,
                "format": u.filename.rsplit(".", 1)[-1].lower(),
            }
            for u in uploads
        ]
        for f, u in zip(files, uploads, strict=True):
            if u.label_names:
                f["label_names"] = {str(k): v for k, v in sorted(u.label_names.items())}
        key = self.k.anatomy(tenant, anatomy_id)
        pipe = self.rb.pipeline(transaction=True)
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
            },
        )
        pipe.zadd(self.k.anatomy_index(tenant), {index_member(now, anatomy_id): 0})
        pipe.execute()
        rec = self.get(tenant, anatomy_id)
        assert rec is not None
        return rec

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
            out.append(MeshUpload(blob, f"mesh.{f['format']}", f["role"], f["structure"], names))
        return out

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
    )
