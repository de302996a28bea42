"""The parameter-set registry against a private real Redis (threads and processes)."""

from __future__ import annotations

import json
import multiprocessing as mp
import threading
import uuid

import pytest
import redis

from services.forcemodel.model import FrictionModel
from services.forcemodel.presets import PRESETS, get_preset
from services.stores.keys import RedisKeys
from services.stores.parameter_sets import (
    AliasPreconditionFailedError,
    InvalidReferenceError,
    Lineage,
    ParameterSetConflictError,
    ParameterSetNotFoundError,
    ParameterSetRegistry,
    RecordIntegrityError,
)

MANUAL = Lineage(source="manual")
MODEL = FrictionModel.single(100.0, 0.1, 50.0, shear_force_mN_per_mm=15.0)


@pytest.fixture
def keys() -> RedisKeys:
    return RedisKeys(f"test{uuid.uuid4().hex[:8]}")  # fresh prefix: fresh shared scope


@pytest.fixture
def reg(redis_client: redis.Redis, keys: RedisKeys) -> ParameterSetRegistry:
    return ParameterSetRegistry(redis_client, keys)


def test_presets_are_version_1_with_literature_lineage_for_every_tenant(
    reg: ParameterSetRegistry,
) -> None:
    for tenant in ("hospital-a", "hospital-b"):
        for name, model in PRESETS.items():
            rec = reg.resolve(name, tenant)
            assert (rec.name, rec.version, rec.tenant) == (name, 1, None)
            assert rec.model == model
            assert rec.lineage.source == "literature" and "Table 1" in (rec.lineage.reference or "")
        assert reg.resolve("default", tenant).ref == "shear-double/1"
    ids = {reg.resolve(n, "hospital-a").id for n in PRESETS}
    assert ids == {reg.resolve(n, "hospital-b").id for n in PRESETS}
    # seeding again (another process starting) changes nothing
    again = ParameterSetRegistry(reg.r, reg.k)
    again._seeded = False
    again.r.delete(f"{reg.k.presets_scope()}:seeded:v1")
    again.ensure_presets()
    assert reg.list_versions("hospital-a").items[:4] == reg.list_versions("hospital-b").items[:4]
    assert len(reg.r.lrange(reg.k.pset_versions(None, "shear-double"), 0, -1)) == 1


def test_resolve_forms(reg: ParameterSetRegistry, tenant: str) -> None:
    v1 = reg.create(tenant, "clinic", MODEL, MANUAL, created_by="k1")
    v2 = reg.create(tenant, "clinic", get_preset("shear-double"), MANUAL, created_by="k1")
    assert (v1.version, v2.version) == (1, 2)
    assert reg.resolve(v1.id, tenant) == v1
    assert reg.resolve("clinic/1", tenant) == v1
    assert reg.resolve("clinic", tenant) == v2  # latest non-deprecated
    assert reg.resolve(f" {v2.id} ", tenant) == v2
    for bad in ("clinic/x", "CLINIC", "a b", "", "x" * 300):
        with pytest.raises(InvalidReferenceError):
            reg.resolve(bad, tenant)
    for missing in ("clinic/3", "nobody", "pst_" + "0" * 24):
        with pytest.raises(ParameterSetNotFoundError):
            reg.resolve(missing, tenant)


def test_versions_are_immutable_and_tampering_is_detected(
    reg: ParameterSetRegistry, tenant: str
) -> None:
    rec = reg.create(tenant, "frozen", MODEL, MANUAL, created_by="k1")
    key = reg.k.pset(tenant, rec.id)
    # The write script refuses an existing record key, whatever the caller.
    status, _ = reg._create(
        keys=[
            reg.k.pset_versions(tenant, "frozen"),
            key,
            reg.k.pset_names(tenant),
            reg.k.pset_index(tenant),
            reg.k.sequence(tenant, "pset"),
            reg.k.pset_idempotency(tenant, "none"),
            reg.k.pset_alias(tenant, "frozen"),
        ],
        args=[2, rec.id, "{}", "0" * 64, "frozen", "0"],
    )
    assert status == "ID_EXISTS"
    assert reg.get_by_id(rec.id, tenant) == rec
    # Someone editing Redis by hand: the record fails its integrity check instead of
    # silently feeding other numbers into a plan.
    body = json.loads(reg.r.hget(key, "body"))  # type: ignore[arg-type]
    body["model"]["mu_rot"] = body["model"]["mu_norot"] = 0.5
    reg.r.hset(key, "body", json.dumps(body, sort_keys=True, separators=(",", ":")))
    with pytest.raises(RecordIntegrityError):
        reg.get_by_id(rec.id, tenant)


def _create_many(url: str, prefix: str, tenant: str, n: int, out: mp.Queue[list[int]]) -> None:
    r = ParameterSetRegistry(redis.Redis.from_url(url, decode_responses=True), RedisKeys(prefix))
    out.put([r.create(tenant, "race", MODEL, MANUAL, created_by="p").version for _ in range(n)])


def test_concurrent_versions_are_distinct_and_gap_free(
    reg: ParameterSetRegistry, redis_url: str, tenant: str
) -> None:
    versions: list[int] = []
    lock = threading.Lock()

    def work() -> None:
        local = ParameterSetRegistry(redis.Redis.from_url(redis_url, decode_responses=True), reg.k)
        got = [
            local.create(tenant, "race", MODEL, MANUAL, created_by="t").version for _ in range(15)
        ]
        with lock:
            versions.extend(got)

    threads = [threading.Thread(target=work) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    ctx = mp.get_context("spawn")
    q: mp.Queue[list[int]] = ctx.Queue()
    procs = [
        ctx.Process(target=_create_many, args=(redis_url, reg.k.p, tenant, 15, q)) for _ in range(3)
    ]
    for p in procs:
        p.start()
    for _ in procs:
        versions.extend(q.get(timeout=120))
    for p in procs:
        p.join(timeout=60)
    assert sorted(versions) == list(range(1, 6 * 15 + 3 * 15 + 1))
    ids = reg.r.lrange(reg.k.pset_versions(tenant, "race"), 0, -1)
    assert len(set(ids)) == len(ids) == len(versions)
    for v in (1, 50, len(versions)):
        assert reg.get_by_name_version("race", v, tenant).version == v


def test_aliases_move_only_with_the_current_target(reg: ParameterSetRegistry, tenant: str) -> None:
    a = reg.create(tenant, "mine", MODEL, MANUAL, created_by="k")
    b = reg.create(tenant, "mine", MODEL, MANUAL, created_by="k")
    shared_default = reg.get_alias("default", tenant)
    assert shared_default.tenant is None
    with pytest.raises(AliasPreconditionFailedError) as e:
        reg.move_alias(tenant, "default", "mine/1", if_match=None)  # exists (shared)
    assert e.value.current == shared_default.target_id
    with pytest.raises(AliasPreconditionFailedError):
        reg.move_alias(tenant, "default", "mine/1", if_match="s7")  # stale view
    with pytest.raises(AliasPreconditionFailedError):  # a target ID is not an ETag
        reg.move_alias(tenant, "default", "mine/1", if_match=shared_default.target_id)
    alias, target = reg.move_alias(tenant, "default", "mine/1", if_match=shared_default.etag)
    assert (alias.tenant, target.id) == (tenant, a.id)
    assert reg.get_alias("default", tenant) == alias
    assert reg.resolve("default", tenant) == a
    assert reg.resolve("default", "someone-else").ref == "shear-double/1"  # others unaffected
    moved, _ = reg.move_alias(tenant, "default", b.id, if_match=alias.etag)
    assert reg.resolve("default", tenant) == b
    back, _ = reg.move_alias(tenant, "default", a.id, if_match=moved.etag)
    assert back.target_id == alias.target_id and back.etag != alias.etag
    with pytest.raises(AliasPreconditionFailedError) as e:  # read before A -> B -> A: stale
        reg.move_alias(tenant, "default", b.id, if_match=alias.etag)
    assert (e.value.current, e.value.current_etag) == (a.id, back.etag)
    assert reg.resolve("default", tenant) == a
    reg.move_alias(tenant, "stable", "mine/1", if_match=None)  # new alias: If-None-Match
    with pytest.raises(ParameterSetConflictError):
        reg.move_alias(tenant, "mine", "mine/1", if_match=None)  # would shadow a name
    with pytest.raises(ParameterSetConflictError):
        reg.create(tenant, "stable", MODEL, MANUAL, created_by="k")  # would shadow an alias
    with pytest.raises(ParameterSetConflictError):
        reg.create(tenant, "shear-double", MODEL, MANUAL, created_by="k")  # preset name


def test_deprecation(reg: ParameterSetRegistry, tenant: str) -> None:
    v1 = reg.create(tenant, "dep", MODEL, MANUAL, created_by="k")
    v2 = reg.create(tenant, "dep", MODEL, MANUAL, created_by="k")
    current, _ = reg.move_alias(tenant, "current", v2.id, if_match=None)
    with pytest.raises(ParameterSetConflictError, match="move it"):
        reg.deprecate(tenant, v2.id, actor="k")
    current, _ = reg.move_alias(tenant, "current", v1.id, if_match=current.etag)
    d = reg.deprecate(tenant, v2.id, actor="k", reason="sensor miscalibrated")
    assert (
        d.deprecated
        and d.deprecation is not None
        and d.deprecation.reason == "sensor miscalibrated"
    )
    assert reg.deprecate(tenant, v2.id, actor="k").deprecation == d.deprecation  # idempotent
    assert reg.resolve("dep", tenant) == v1  # hidden from name resolution
    assert reg.resolve(v2.id, tenant).deprecated  # explicit references still work
    assert reg.resolve("dep/2", tenant).model == v2.model  # never deleted
    listed = [r.id for r in reg.list_versions(tenant, name="dep").items]
    assert listed == [v1.id]
    assert [r.id for r in reg.list_versions(tenant, name="dep", include_deprecated=True).items] == [
        v1.id,
        v2.id,
    ]
    with pytest.raises(ParameterSetConflictError):
        reg.move_alias(tenant, "current", v2.id, if_match=current.etag)  # cannot target deprecated
    with pytest.raises(ParameterSetConflictError):
        reg.deprecate(tenant, reg.resolve("force-single", tenant).id, actor="k")
    reg.deprecate(tenant, reg.create(tenant, "gone", MODEL, MANUAL, created_by="k").id, actor="k")
    with pytest.raises(ParameterSetNotFoundError, match="deprecated"):
        reg.resolve("gone", tenant)


def test_tenants_are_isolated(reg: ParameterSetRegistry, tenant: str) -> None:
    rec = reg.create(tenant, "private", MODEL, MANUAL, created_by="k")
    other = tenant + "x"
    for ref in (rec.id, "private", "private/1"):
        with pytest.raises(ParameterSetNotFoundError):
            reg.resolve(ref, other)
    with pytest.raises(ParameterSetNotFoundError):
        reg.deprecate(other, rec.id, actor="k")
    assert all(r.tenant is None for r in reg.list_versions(other).items)


def test_listing_pages_cover_everything_once(reg: ParameterSetRegistry, tenant: str) -> None:
    made = [reg.create(tenant, f"n{i % 3}", MODEL, MANUAL, created_by="k").id for i in range(11)]
    seen: list[str] = []
    cursor = None
    while True:
        page = reg.list_versions(tenant, cursor=cursor, limit=4)
        seen += [r.id for r in page.items]
        if page.next_cursor is None:
            break
        cursor = page.next_cursor
    assert seen[4:] == made and len(seen) == 15 and len(set(seen)) == 15
    with pytest.raises(InvalidReferenceError):
        reg.list_versions(tenant, cursor="garbage!")


def test_idempotency_token_gives_one_version(reg: ParameterSetRegistry, tenant: str) -> None:
    a = reg.create(
        tenant, "fitted", MODEL, Lineage(source="fit"), created_by="k", idempotency_token="fit.x"
    )
    b = reg.create(
        tenant, "fitted", MODEL, Lineage(source="fit"), created_by="k", idempotency_token="fit.x"
    )
    assert a == b and a.version == 1
