"""Prepared-anatomy storage on a real Redis: chunks, checksums, LRU, deletion with the anatomy."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest
import redis
import trimesh

from services.anatomy.ingest import Anatomy, load_mesh
from services.anatomy.prepared import PreparationParameters, from_bytes, prepare_anatomy, to_bytes
from services.stores import prepared as prepared_store
from services.stores.anatomies import AnatomyStore, MeshUpload
from services.stores.keys import RedisKeys
from services.stores.prepared import LocalPreparedCache, PreparedStore, owner_of


def _stl(mesh: trimesh.Trimesh) -> bytes:
    data = mesh.export(file_type="stl")
    assert isinstance(data, bytes)
    return data


@pytest.fixture(scope="module")
def anatomy() -> Anatomy:
    ball = trimesh.creation.icosphere(subdivisions=3, radius=4.0)
    box = trimesh.creation.box(extents=(30.0, 30.0, 30.0))
    return Anatomy.from_structures(
        [
            load_mesh(_stl(ball), "v.stl", role="obstacle", structure="v", max_triangles=10_000),
            load_mesh(_stl(box), "b.stl", role="boundary", structure="b", max_triangles=10_000),
        ]
    )


@pytest.fixture(scope="module")
def blob(anatomy: Anatomy) -> bytes:
    return to_bytes(prepare_anatomy(anatomy, PreparationParameters(grid_nodes=200_000)))


def test_local_cache_is_bounded_by_bytes_least_recently_used_out(
    tmp_path: Path, blob: bytes
) -> None:
    cache = LocalPreparedCache(tmp_path, max_bytes=int(2.5 * len(blob)))
    cache.put("t.a1", "k", blob)
    time.sleep(0.01)
    cache.put("t.a2", "k", blob)
    time.sleep(0.01)
    assert cache.get("t.a1", "k") == blob  # a1 is now the most recently used
    time.sleep(0.01)
    cache.put("t.a3", "k", blob)  # over budget: a2 (least recent) goes
    assert cache.owners() == {"t.a1", "t.a3"}
    assert cache.nbytes <= cache.max_bytes
    # a blob larger than the budget is not kept (and evicts nothing)
    LocalPreparedCache(tmp_path, max_bytes=len(blob) - 1).put("t.big", "k", blob)
    assert "t.big" not in cache.owners() and cache.owners() == {"t.a1", "t.a3"}
    assert cache.sweep(lambda owner: owner != "t.a3") == 1
    assert cache.owners() == {"t.a1"}


def test_a_torn_local_copy_is_rebuilt_not_trusted(
    tmp_path: Path, anatomy: Anatomy, blob: bytes
) -> None:
    cache = LocalPreparedCache(tmp_path, max_bytes=10 * len(blob))
    params = PreparationParameters(grid_nodes=200_000)
    first = cache.get_or_prepare(anatomy, params)
    (path,) = list(tmp_path.glob("*.prep.npz"))
    path.write_bytes(path.read_bytes()[: len(blob) // 3])  # a power cut mid-write
    again = cache.get_or_prepare(anatomy, params)
    assert np.array_equal(again.grid.obstacle_mm, first.grid.obstacle_mm)
    assert from_bytes(path.read_bytes()).content_hash == anatomy.content_hash


def test_shared_copy_in_chunks_checked_and_deleted_with_the_anatomy(
    redis_url: str, tmp_path: Path, anatomy: Anatomy, blob: bytes, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(prepared_store, "CHUNK_BYTES", 100_000)  # several chunks
    keys = RedisKeys(f"t{os.getpid()}")
    text = redis.Redis.from_url(redis_url, decode_responses=True)
    raw = redis.Redis.from_url(redis_url)
    anatomies = AnatomyStore(text, raw, keys)
    rec = anatomies.create(
        "hospital", [MeshUpload(b"solid", "m.stl", "obstacle", "v")], [], anatomy.content_hash
    ).record
    assert rec is not None
    store = PreparedStore(raw, LocalPreparedCache(tmp_path / "a", 10**9), keys)
    store.put("hospital", rec.id, "k", blob)
    shared = keys.anatomy_prepared("hospital", rec.id)
    assert raw.hlen(shared) == len(blob) // 100_000 + 2  # chunks + manifest
    # another machine: empty local cache, reads the shared copy and keeps it
    other = PreparedStore(raw, LocalPreparedCache(tmp_path / "b", 10**9), keys)
    got = other.get("hospital", rec.id, "k")
    assert got is not None and got.content_hash == anatomy.content_hash
    assert other.local is not None
    deadline = time.monotonic() + 10  # the local copy is written in the background
    while other.local.owners() != {owner_of("hospital", rec.id)}:
        assert time.monotonic() < deadline
        time.sleep(0.02)
    # a damaged chunk fails the checksum: no copy rather than a wrong one
    third = PreparedStore(raw, None, keys)
    raw.hset(shared, "k:c1", b"x" * 100_000)
    assert third.get("hospital", rec.id, "k") is None
    # deleting the anatomy drops the shared copy in the same script
    assert anatomies.delete("hospital", rec.id)
    assert not raw.exists(shared)
    assert third.get("hospital", rec.id, "k") is None
