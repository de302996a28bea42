"""Where prepared anatomies live: a bounded local-disk cache in front of a shared backend.

A prepared anatomy (:mod:`services.anatomy.prepared`) is built once, by the anatomy's
preparation task, and read by every plan on every worker. The shared copy is in Redis,
next to the anatomy's meshes (one hash per anatomy, ``<anatomy key>:prepared``, deleted in
the same script that deletes the anatomy), split into chunks so no single value is large, with
a manifest (size, CRC-32 against torn or damaged copies) written last.
Each machine keeps a local copy on disk, least recently used evicted past a byte budget
(``CAPSTAN_PREPARED_CACHE_MAX_BYTES``); a worker sweeps the local copies of deleted
anatomies (:meth:`LocalPreparedCache.sweep`).

Owners: a local file is named after its owner (``<tenant>.<anatomy id>``, or
``hash.<content hash>`` for scenes planned from files) and the preparation parameters.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import tempfile
import threading
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from services.anatomy.ingest import Anatomy
from services.anatomy.prepared import (
    PreparationParameters,
    PreparedAnatomy,
    PreparedFormatError,
    from_bytes,
    prepare_anatomy,
    to_bytes,
)
from services.stores.keys import RedisKeys, get_keys

__all__ = ["CHUNK_BYTES", "LocalPreparedCache", "PreparedStore", "containment_key", "owner_of"]

log = logging.getLogger(__name__)

CHUNK_BYTES = 16 * 1024 * 1024
"""Redis values are at most this large."""
_SUFFIX = ".prep.npz"


def owner_of(tenant: str, anatomy_id: str) -> str:
    """Local cache owner name of a stored anatomy (both parts are validated key components)."""
    return f"{tenant}.{anatomy_id}"


def containment_key(content_hash: str) -> str:
    """Field prefix of an anatomy's containment artefact (services/anatomy/containment.py) in
    its prepared hash: it depends on the meshes only, not on the preparation parameters."""
    return f"containment-{content_hash}"


class LocalPreparedCache:
    """Prepared anatomies as files in one folder, bounded by bytes (least recently used out)."""

    def __init__(self, directory: str | os.PathLike[str], max_bytes: int) -> None:
        self.directory = Path(directory)
        self.max_bytes = int(max_bytes)

    def _path(self, owner: str, params_key: str) -> Path:
        return self.directory / f"{owner}--{params_key}{_SUFFIX}"

    def get(self, owner: str, params_key: str) -> bytes | None:
        path = self._path(owner, params_key)
        try:
            data = path.read_bytes()
        except OSError:
            return None
        with contextlib.suppress(OSError):
            os.utime(path)  # recently used
        return data

    def put(self, owner: str, params_key: str, data: bytes) -> None:
        """Write atomically (temp file + rename; no fsync: a copy torn by a power cut fails
        its format check and is fetched again), then evict past the byte budget."""
        if len(data) > self.max_bytes:
            return  # never fits: keep nothing rather than evict everything else
        self.directory.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=self.directory, prefix=".prep-", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
            os.replace(tmp, self._path(owner, params_key))
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        self._evict()

    def _entries(self) -> list[tuple[float, int, Path]]:
        out = []
        for path in self.directory.glob(f"*{_SUFFIX}"):
            try:
                st = path.stat()
            except OSError:
                continue
            out.append((st.st_mtime, st.st_size, path))
        return sorted(out)

    def _evict(self) -> None:
        entries = self._entries()
        total = sum(size for _, size, _ in entries)
        for _, size, path in entries:
            if total <= self.max_bytes:
                break
            path.unlink(missing_ok=True)
            total -= size

    @property
    def nbytes(self) -> int:
        return sum(size for _, size, _ in self._entries()) if self.directory.exists() else 0

    def owners(self) -> set[str]:
        if not self.directory.exists():
            return set()
        return {p.name.split("--", 1)[0] for p in self.directory.glob(f"*{_SUFFIX}")}

    def delete(self, owner: str) -> int:
        """Remove every file of ``owner``; returns how many."""
        if not self.directory.exists():
            return 0
        n = 0
        for path in self.directory.glob(f"{owner}--*{_SUFFIX}"):
            path.unlink(missing_ok=True)
            n += 1
        return n

    def sweep(self, still_exists: Callable[[str], bool]) -> int:
        """Delete the files of owners that no longer exist (deleted anatomies)."""
        return sum(self.delete(o) for o in self.owners() if not still_exists(o))

    def get_or_prepare(
        self, anatomy: Anatomy, parameters: PreparationParameters | None = None
    ) -> PreparedAnatomy:
        """For scenes planned from files (CLI, benchmarks): keyed by the content hash."""
        params = parameters or PreparationParameters()
        owner = f"hash.{anatomy.content_hash[:32]}"
        key = params.key(anatomy.content_hash)
        data = self.get(owner, key)
        if data is not None:
            try:
                return from_bytes(data)
            except PreparedFormatError:
                log.warning("local prepared anatomy %s unreadable; rebuilding", key)
        prepared = prepare_anatomy(anatomy, params)
        self.put(owner, key, to_bytes(prepared))
        return prepared


class PreparedStore:
    """The shared copy in Redis (binary client) plus this machine's local cache."""

    def __init__(
        self,
        binary_client: Any,
        local: LocalPreparedCache | None,
        keys: RedisKeys | None = None,
    ) -> None:
        self.rb = binary_client
        self.local = local
        self.k = keys or get_keys()

    def _hash_key(self, tenant: str, anatomy_id: str) -> str:
        return self.k.anatomy_prepared(tenant, anatomy_id)

    def put(self, tenant: str, anatomy_id: str, params_key: str, data: bytes) -> None:
        """Chunks first, the manifest last: a reader never sees a partial copy."""
        self._put_shared(tenant, anatomy_id, params_key, data)
        if self.local is not None:
            self.local.put(owner_of(tenant, anatomy_id), params_key, data)

    def _put_shared(self, tenant: str, anatomy_id: str, prefix: str, data: bytes) -> None:
        key = self._hash_key(tenant, anatomy_id)
        chunks = [data[i : i + CHUNK_BYTES] for i in range(0, len(data), CHUNK_BYTES)] or [b""]
        for i, chunk in enumerate(chunks):
            self.rb.hset(key, f"{prefix}:c{i}", chunk)
        manifest = {"chunks": len(chunks), "bytes": len(data), "crc32": zlib.crc32(data)}
        self.rb.hset(key, f"{prefix}:manifest", json.dumps(manifest).encode())

    def _get_shared(self, tenant: str, anatomy_id: str, params_key: str) -> bytes | None:
        key = self._hash_key(tenant, anatomy_id)
        raw = self.rb.hget(key, f"{params_key}:manifest")
        if raw is None:
            return None
        manifest = json.loads(raw)
        parts = self.rb.hmget(key, [f"{params_key}:c{i}" for i in range(int(manifest["chunks"]))])
        if any(p is None for p in parts):
            return None
        data = b"".join(parts)
        if len(data) != manifest["bytes"] or zlib.crc32(data) != manifest.get("crc32"):
            log.warning("shared prepared anatomy %s fails its checksum", anatomy_id)
            return None
        return data

    def get(self, tenant: str, anatomy_id: str, params_key: str) -> PreparedAnatomy | None:
        """Local copy, else the shared one (then kept locally); None if neither is usable."""
        owner = owner_of(tenant, anatomy_id)
        if self.local is not None:
            data = self.local.get(owner, params_key)
            if data is not None:
                try:
                    return from_bytes(data)
                except PreparedFormatError:
                    self.local.delete(owner)
        data = self._get_shared(tenant, anatomy_id, params_key)
        if data is None:
            return None
        try:
            prepared = from_bytes(data)
        except PreparedFormatError:
            return None
        if self.local is not None:
            # off the plan's critical path: the copy only speeds up the next plan here
            threading.Thread(
                target=self.local.put, args=(owner, params_key, data), daemon=True
            ).start()
        return prepared

    def put_containment(self, tenant: str, anatomy_id: str, content_hash: str, data: bytes) -> None:
        """The containment artefact, in the shared hash only: the API reads it once per
        process and content hash, and an API machine keeps no disk cache."""
        self._put_shared(tenant, anatomy_id, containment_key(content_hash), data)

    def get_containment(self, tenant: str, anatomy_id: str, content_hash: str) -> bytes | None:
        """The artefact's bytes; None when it was never written (an anatomy prepared by an
        older version) or its copy is damaged."""
        return self._get_shared(tenant, anatomy_id, containment_key(content_hash))

    def delete(self, tenant: str, anatomy_id: str) -> None:
        """Shared and local copies (the anatomy's delete script also drops the shared hash)."""
        self.rb.delete(self._hash_key(tenant, anatomy_id))
        if self.local is not None:
            self.local.delete(owner_of(tenant, anatomy_id))

    def shared_bytes(self, tenant: str, anatomy_id: str) -> int:
        key = self._hash_key(tenant, anatomy_id)
        return int(sum(self.rb.hstrlen(key, f) for f in self.rb.hkeys(key)))
