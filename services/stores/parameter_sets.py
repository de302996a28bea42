"""The parameter-set registry: immutable, versioned friction-model parameters in Redis.

Why this shape: clinics trust a plan only as far as they trust the parameters behind it,
so a planning job must be able to name *one* exact, never-changing record.

* A version is written exactly once, by a Lua script, as a JSON body plus its sha256;
  there is no code path that rewrites it, the script refuses an existing key, and every
  read re-checks the hash (a tampered or corrupted record fails loudly, never silently).
* ``version`` is allocated gap-free and monotonically per name: the script appends to the
  name's version list only if its length is still ``version - 1`` (optimistic, retried),
  so concurrent creators get distinct consecutive versions and the body that is hashed
  already contains its version.
* Aliases (e.g. ``default``) point to a version and move only with the caller's view of
  their current target (HTTP ``If-Match``), again checked inside a script.
* Deprecation is the only mutable state; it is kept beside the record, hides the version
  from name resolution and listings, and is refused while an alias points to it. Nothing
  is ever deleted, so a job that references a version can always read it.
* The four literature presets (docs/science.md, presets) live in a shared scope readable by every
  tenant, seeded idempotently as version 1 of their names, with alias ``default`` ->
  ``shear-double/1`` (the paper's planning model). A tenant alias of the same name
  overrides the shared one; tenants cannot create versions under preset names.
* A version may carry a tissue table (named tissues over its default ``model``, see
  docs/tissues.md), stored in the same hashed body; one-tissue bodies have no ``tissues``
  key at all, so their bytes (and hashes) are what they were before tables existed. A table
  composed from other versions names each source version's ID in its lineage.
"""

from __future__ import annotations

import base64
import dataclasses
import hashlib
import json
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import redis

from services.forcemodel.model import FrictionModel
from services.forcemodel.presets import PRESETS
from services.forcemodel.tissues import DEFAULT_TISSUE, TissueTable, is_valid_tissue_name
from services.stores.keys import RedisKeys, get_keys, is_valid_id, is_valid_name, new_id
from services.stores.pagination import MAX_LIST_INDEX
from services.stores.redis_conn import ReplicaWait, run_script

LITERATURE_REFERENCE = (
    "Bentley, Rucker, Reddy, Salzman, Kuntz: Safer Motion Planning of Steerable Needles via a "
    "Shaft-to-Tissue Force Model, J. Medical Robotics Research, 2022, Table 1"
)
PRESET_NAMES: tuple[str, ...] = tuple(PRESETS)
DEFAULT_ALIAS = "default"
DEFAULT_ALIAS_TARGET = "shear-double"
LITERATURE_CREATOR = "literature"
_SEEDED_FLAG_VERSION = "v1"
_MAX_CREATE_ATTEMPTS = 10_000

Source = Literal["literature", "fit", "manual", "tissue-table"]


# ------------------------------------------------------------------------------ errors


class RegistryError(Exception):
    """Base of registry errors; ``kind`` maps onto a problem+json kind."""

    kind = "bad-request"

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class ParameterSetNotFoundError(RegistryError):
    kind = "not-found"


class InvalidReferenceError(RegistryError):
    kind = "validation-error"


class ParameterSetConflictError(RegistryError):
    kind = "conflict"


class AliasPreconditionFailedError(RegistryError):
    """The caller's If-Match is not the alias's current revision tag (:attr:`Alias.etag`)."""

    kind = "precondition-failed"

    def __init__(self, message: str, current: str | None, current_etag: str | None) -> None:
        super().__init__(message)
        self.current = current
        self.current_etag = current_etag


class RecordIntegrityError(RegistryError):
    """A stored version no longer matches its hash: never serve it."""

    kind = "internal-error"


# ----------------------------------------------------------------------------- records


@dataclass(frozen=True)
class Lineage:
    """Where a version's numbers come from."""

    source: Source
    dataset_id: str | None = None
    dataset_sha256: str | None = None
    method: str | None = None
    fit_job_id: str | None = None
    fit_options: Mapping[str, Any] | None = None
    metrics: Mapping[str, Any] | None = None
    reference: str | None = None
    note: str | None = None
    sources: Mapping[str, str] | None = None
    """Tissue-table versions: tissue name ('default' included) -> ID of the version whose
    numbers that entry copies."""
    tissue: str | None = None
    """Fits: the tissue tag of the dataset that was fitted."""

    def to_json(self) -> dict[str, Any]:
        # The tissue fields only when set, so the stored body of other lineages is unchanged.
        extra: dict[str, Any] = {} if self.sources is None else {"sources": dict(self.sources)}
        if self.tissue is not None:
            extra["tissue"] = self.tissue
        return {
            "source": self.source,
            "dataset_id": self.dataset_id,
            "dataset_sha256": self.dataset_sha256,
            "method": self.method,
            "fit_job_id": self.fit_job_id,
            "fit_options": dict(self.fit_options) if self.fit_options is not None else None,
            "metrics": dict(self.metrics) if self.metrics is not None else None,
            "reference": self.reference,
            "note": self.note,
            **extra,
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Lineage:
        values: dict[str, Any] = {f.name: data.get(f.name) for f in dataclasses.fields(cls)}
        return cls(**values)


@dataclass(frozen=True)
class TissueEntry:
    """One named tissue of a parameter set's tissue table (the default is the record's
    ``model``)."""

    name: str
    model: FrictionModel


@dataclass(frozen=True)
class Deprecation:
    deprecated_at: float
    deprecated_by: str
    reason: str | None


@dataclass(frozen=True)
class ParameterSetRecord:
    """One immutable version. ``tenant`` None: a literature preset shared by all tenants."""

    id: str
    name: str
    version: int
    tenant: str | None
    model: FrictionModel
    lineage: Lineage
    created_at: float
    created_by: str
    content_sha256: str
    deprecation: Deprecation | None = None
    tissues: tuple[TissueEntry, ...] = ()
    """Named tissues over the default ``model``; empty for a one-tissue set."""

    @property
    def deprecated(self) -> bool:
        return self.deprecation is not None

    @property
    def tissue_table(self) -> TissueTable:
        """The default ``model`` plus the named tissues, for tissue-aware evaluation."""
        return TissueTable(default=self.model, tissues={t.name: t.model for t in self.tissues})

    @property
    def ref(self) -> str:
        return f"{self.name}/{self.version}"


@dataclass(frozen=True)
class Alias:
    name: str
    target_id: str
    tenant: str | None  # None: the shared alias (seen by tenants without their own)
    revision: int = 0
    """Moves of the alias in its scope: every move adds one, so a value never comes back."""

    @property
    def etag(self) -> str:
        """What a mover must present (If-Match): scope and revision, not the target, so a
        view read before A -> B -> A is stale although the target is A again."""
        return f"{'t' if self.tenant is not None else 's'}{self.revision}"


@dataclass(frozen=True)
class Page:
    items: tuple[ParameterSetRecord, ...]
    next_cursor: str | None


def _check_tissues(model: FrictionModel, tissues: Sequence[TissueEntry]) -> None:
    names = [t.name for t in tissues]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise InvalidReferenceError(f"tissue '{dup}' appears twice in the tissue table")
    try:
        TissueTable(default=model, tissues={t.name: t.model for t in tissues})
    except ValueError as exc:
        raise InvalidReferenceError(f"invalid tissue table: {exc}") from None


def _model_json(model: FrictionModel) -> dict[str, Any]:
    return dataclasses.asdict(model)


def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False)


def _sha256(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


# ------------------------------------------------------------------------------ scripts

# KEYS: 1 versions list, 2 record, 3 names set, 4 index zset, 5 sequence, 6 idempotency key,
#       7 alias key of the same name (a name must not shadow an alias)
# ARGV: 1 expected version, 2 id, 3 body, 4 sha256, 5 name, 6 use idempotency ("1"/"0")
_CREATE_LUA = """
if ARGV[6] == '1' then
  local existing = redis.call('GET', KEYS[6])
  if existing then return {'EXISTING', existing} end
end
if redis.call('EXISTS', KEYS[7]) == 1 then return {'ALIAS_CONFLICT', ''} end
local n = redis.call('LLEN', KEYS[1])
if n + 1 ~= tonumber(ARGV[1]) then return {'RETRY', tostring(n)} end
if redis.call('EXISTS', KEYS[2]) == 1 then return {'ID_EXISTS', ''} end
redis.call('RPUSH', KEYS[1], ARGV[2])
redis.call('HSET', KEYS[2], 'body', ARGV[3], 'sha256', ARGV[4])
redis.call('SADD', KEYS[3], ARGV[5])
local seq = redis.call('INCR', KEYS[5])
redis.call('ZADD', KEYS[4], seq, ARGV[2])
if ARGV[6] == '1' then redis.call('SET', KEYS[6], ARGV[2]) end
return {'OK', ARGV[2]}
"""

# KEYS: 1 alias key (scope being written), 2 aliases set, 3 target record, 4 target
#       deprecation, 5 names set of the scope, 6 fallback alias key (shared) or same as 1,
#       7 revision counter of 1, 8 revision counter of 6
# ARGV: 1 expected current tag (Alias.etag; '' = must not exist), 2 new target id, 3 alias name
# -> {status, current target, current tag} ({'OK', previous target, new tag} on success)
_ALIAS_LUA = """
local cur = redis.call('GET', KEYS[1])
local tag = ''
if cur then
  tag = 't' .. (redis.call('GET', KEYS[7]) or '0')
else
  cur = redis.call('GET', KEYS[6])
  if cur then tag = 's' .. (redis.call('GET', KEYS[8]) or '0') end
end
if ARGV[1] == '' then
  if cur then return {'PRECONDITION', cur, tag} end
elseif tag ~= ARGV[1] then
  return {'PRECONDITION', cur or '', tag}
end
if redis.call('EXISTS', KEYS[3]) == 0 then return {'NO_TARGET', '', ''} end
if redis.call('EXISTS', KEYS[4]) == 1 then return {'DEPRECATED', '', ''} end
if redis.call('SISMEMBER', KEYS[5], ARGV[3]) == 1 then return {'NAME_CONFLICT', '', ''} end
redis.call('SET', KEYS[1], ARGV[2])
local rev = redis.call('INCR', KEYS[7])
redis.call('SADD', KEYS[2], ARGV[3])
return {'OK', cur or '', 't' .. rev}
"""

# KEYS: 1 record, 2 deprecation hash, 3 aliases set of the scope
# ARGV: 1 id, 2 alias key prefix of the scope, 3 time, 4 actor, 5 reason
_DEPRECATE_LUA = """
if redis.call('EXISTS', KEYS[1]) == 0 then return {'NOT_FOUND', ''} end
if redis.call('EXISTS', KEYS[2]) == 1 then return {'ALREADY', ''} end
for _, a in ipairs(redis.call('SMEMBERS', KEYS[3])) do
  if redis.call('GET', ARGV[2] .. a) == ARGV[1] then return {'ALIASED', a} end
end
redis.call('HSET', KEYS[2], 'at', ARGV[3], 'by', ARGV[4], 'reason', ARGV[5])
return {'OK', ''}
"""


# ----------------------------------------------------------------------------- registry


class ParameterSetRegistry:
    """Registry bound to one Redis client (sync, ``decode_responses=True``)."""

    def __init__(
        self,
        client: redis.Redis,
        keys: RedisKeys | None = None,
        replica_wait: ReplicaWait | None = None,
    ) -> None:
        self.r = client
        self.k = keys or get_keys()
        self.replica_wait = replica_wait  # WAIT after a version's creation
        self._create = client.register_script(_CREATE_LUA)
        self._alias = client.register_script(_ALIAS_LUA)
        self._deprecate = client.register_script(_DEPRECATE_LUA)
        self._seeded = False

    # --- seeding -----------------------------------------------------------------------

    def ensure_presets(self) -> None:
        """Seed the literature presets once (idempotent, safe under concurrency)."""
        if self._seeded:
            return
        flag = f"{self.k.presets_scope()}:seeded:{_SEEDED_FLAG_VERSION}"
        if self.r.exists(flag):
            self._seeded = True
            return
        for name in PRESET_NAMES:
            self._create_version(
                tenant=None,
                name=name,
                model=PRESETS[name],
                lineage=Lineage(source="literature", reference=LITERATURE_REFERENCE),
                created_by=LITERATURE_CREATOR,
                idempotency_token=f"preset.{name}",
                created_at=time.time(),
            )
        target = self.r.lindex(self.k.pset_versions(None, DEFAULT_ALIAS_TARGET), 0)
        if target is not None:
            alias_key = self.k.pset_alias(None, DEFAULT_ALIAS)
            self.r.set(alias_key, str(target), nx=True)
            self.r.sadd(self.k.pset_aliases(None), DEFAULT_ALIAS)
        self.r.set(flag, "1")
        self._seeded = True

    # --- writing -----------------------------------------------------------------------

    def create(
        self,
        tenant: str,
        name: str,
        model: FrictionModel,
        lineage: Lineage,
        *,
        created_by: str,
        idempotency_token: str | None = None,
        tissues: Sequence[TissueEntry] = (),
    ) -> ParameterSetRecord:
        """Write the next version of ``name`` for ``tenant``; returns the stored record.

        With ``idempotency_token`` (e.g. a fit job ID) a repeated call returns the version
        created the first time instead of a new one (at-least-once task delivery).
        ``tissues``: named tissue entries over ``model`` (the default tissue); they must
        form a valid :class:`TissueTable` (one kind, one kappa_max, distinct names).
        """
        self.ensure_presets()
        _check_tissues(model, tissues)
        if not is_valid_name(name):
            raise InvalidReferenceError(
                "name must be 1-64 chars of lowercase letters, digits, '.', '_' or '-', "
                "starting with a letter or digit"
            )
        if lineage.source == "literature":
            raise ParameterSetConflictError("only the seeded presets have literature lineage")
        if self.r.sismember(self.k.pset_names(None), name) or name in PRESET_NAMES:
            raise ParameterSetConflictError(
                f"'{name}' is the name of a literature preset; choose another name"
            )
        return self._create_version(
            tenant=tenant,
            name=name,
            model=model,
            lineage=lineage,
            created_by=created_by,
            idempotency_token=idempotency_token,
            created_at=time.time(),
            tissues=tuple(tissues),
        )

    def create_tissue_table(
        self,
        tenant: str,
        name: str,
        default_ref: str,
        tissue_refs: Mapping[str, str],
        *,
        created_by: str,
        note: str | None = None,
    ) -> ParameterSetRecord:
        """A new version of ``name`` whose tissue table copies existing versions' numbers.

        ``default_ref`` and every value of ``tissue_refs`` (tissue name -> reference) are
        resolved like a planning job's reference; each must be a current (not deprecated)
        one-tissue version. The lineage keeps the ID of every source version.
        """
        self.ensure_presets()
        if not tissue_refs:
            raise InvalidReferenceError("a tissue table needs at least one named tissue")
        if DEFAULT_TISSUE in tissue_refs:
            raise InvalidReferenceError(
                f"'{DEFAULT_TISSUE}' is the table's default entry; give it as the default "
                "reference, not as a named tissue"
            )
        for tissue in tissue_refs:
            if not is_valid_tissue_name(tissue):
                raise InvalidReferenceError(
                    f"tissue name {tissue!r} must be 1-64 chars of lowercase letters, digits, "
                    "'.', '_' or '-', starting with a letter or digit"
                )
        sources: dict[str, str] = {}
        resolved: dict[str, ParameterSetRecord] = {}
        for tissue, ref in ((DEFAULT_TISSUE, default_ref), *tissue_refs.items()):
            try:
                rec = self.resolve(ref, tenant)
            except ParameterSetNotFoundError as exc:
                raise InvalidReferenceError(f"tissue '{tissue}': {exc.message}") from None
            except InvalidReferenceError as exc:
                raise InvalidReferenceError(f"tissue '{tissue}': {exc.message}") from None
            if rec.deprecated:
                raise InvalidReferenceError(
                    f"tissue '{tissue}': {rec.ref} is deprecated; choose a current version"
                )
            if rec.tissues:
                raise InvalidReferenceError(
                    f"tissue '{tissue}': {rec.ref} has a tissue table itself; reference a "
                    "one-tissue version"
                )
            resolved[tissue] = rec
            sources[tissue] = rec.id
        entries = [
            TissueEntry(tissue, rec.model)
            for tissue, rec in resolved.items()
            if tissue != DEFAULT_TISSUE
        ]
        return self.create(
            tenant,
            name,
            resolved[DEFAULT_TISSUE].model,
            Lineage(source="tissue-table", note=note, sources=sources),
            created_by=created_by,
            tissues=entries,
        )

    def _create_version(
        self,
        *,
        tenant: str | None,
        name: str,
        model: FrictionModel,
        lineage: Lineage,
        created_by: str,
        idempotency_token: str | None,
        created_at: float,
        tissues: tuple[TissueEntry, ...] = (),
    ) -> ParameterSetRecord:
        pset_id = new_id("pset")
        # ``tissues`` only when there are some, so one-tissue bodies stay as they were.
        tissue_json = (
            {"tissues": [{"name": t.name, "model": _model_json(t.model)} for t in tissues]}
            if tissues
            else {}
        )
        versions_key = self.k.pset_versions(tenant, name)
        keys = [
            versions_key,
            self.k.pset(tenant, pset_id),
            self.k.pset_names(tenant),
            self.k.pset_index(tenant),
            self.k.sequence(tenant, "pset"),
            self.k.pset_idempotency(tenant, idempotency_token or "none"),
            self.k.pset_alias(tenant, name),
        ]
        version = int(self.r.llen(versions_key)) + 1
        for _ in range(_MAX_CREATE_ATTEMPTS):
            body = _canonical(
                {
                    "id": pset_id,
                    "name": name,
                    "version": version,
                    "tenant": tenant,
                    "model": _model_json(model),
                    "lineage": lineage.to_json(),
                    "created_at": created_at,
                    "created_by": created_by,
                    **tissue_json,
                }
            )
            status, value = run_script(
                self.r,
                self._create,
                keys,
                [version, pset_id, body, _sha256(body), name, "1" if idempotency_token else "0"],
                self.replica_wait,
                f"parameter set {pset_id}",
            )
            if status == "OK":
                return self._decode(tenant, body, _sha256(body), None)
            if status == "EXISTING":
                existing = self._load(tenant, str(value))
                if existing is None:
                    raise RecordIntegrityError("idempotency token points to a missing version")
                return existing
            if status == "RETRY":
                version = int(value) + 1
                continue
            if status == "ALIAS_CONFLICT":
                raise ParameterSetConflictError(
                    f"'{name}' is already an alias; choose another parameter-set name"
                )
            raise ParameterSetConflictError(f"could not write version ({status})")
        raise ParameterSetConflictError("too much contention creating a version; retry")

    def move_alias(
        self,
        tenant: str,
        alias: str,
        target_ref: str,
        *,
        if_match: str | None,
    ) -> tuple[Alias, ParameterSetRecord]:
        """Point ``alias`` (in the tenant's scope) at the version ``target_ref`` resolves to.

        ``if_match``: the alias's revision tag as the caller last read it
        (:attr:`Alias.etag`), or None to create an alias that must not exist yet
        (If-None-Match: *).
        """
        self.ensure_presets()
        if not is_valid_name(alias):
            raise InvalidReferenceError("invalid alias name")
        if self.r.sismember(self.k.pset_names(tenant), alias) or self.r.sismember(
            self.k.pset_names(None), alias
        ):
            raise ParameterSetConflictError(
                f"'{alias}' is a parameter-set name; an alias must not shadow a name"
            )
        target = self.resolve(target_ref, tenant)
        status, value, tag = self._alias(
            keys=[
                self.k.pset_alias(tenant, alias),
                self.k.pset_aliases(tenant),
                self.k.pset(target.tenant, target.id),
                self.k.pset_deprecation(target.tenant, target.id),
                self.k.pset_names(tenant),
                self.k.pset_alias(None, alias),
                self.k.pset_alias_revision(tenant, alias),
                self.k.pset_alias_revision(None, alias),
            ],
            args=[if_match or "", target.id, alias],
        )
        if status == "PRECONDITION":
            current = str(value) or None
            current_etag = str(tag) or None
            if if_match is None:
                msg = f"alias '{alias}' exists (target {current}); send If-Match with its ETag"
            elif current is None:
                msg = f"alias '{alias}' does not exist; create it with If-None-Match: *"
            else:
                msg = (
                    f"alias '{alias}' was moved since that ETag was read (it points to "
                    f"{current} now); re-read it"
                )
            raise AliasPreconditionFailedError(msg, current, current_etag)
        if status == "DEPRECATED":
            raise ParameterSetConflictError(f"{target.ref} is deprecated; aliases cannot target it")
        if status == "NO_TARGET":
            raise ParameterSetNotFoundError(f"parameter set {target.id} not found")
        if status == "NAME_CONFLICT":
            raise ParameterSetConflictError(f"'{alias}' is a parameter-set name")
        return Alias(alias, target.id, tenant, int(str(tag)[1:])), target

    def deprecate(
        self, tenant: str, pset_id: str, *, actor: str, reason: str | None = None
    ) -> ParameterSetRecord:
        """Hide a version from defaults (idempotent). Presets cannot be deprecated."""
        self.ensure_presets()
        record = self.get_by_id(pset_id, tenant)
        if record.tenant is None:
            raise ParameterSetConflictError("literature presets cannot be deprecated")
        status, value = self._deprecate(
            keys=[
                self.k.pset(tenant, pset_id),
                self.k.pset_deprecation(tenant, pset_id),
                self.k.pset_aliases(tenant),
            ],
            args=[
                pset_id,
                self.k.pset_alias(tenant, "x")[:-1],
                f"{time.time():.6f}",
                actor,
                reason or "",
            ],
        )
        if status == "NOT_FOUND":
            raise ParameterSetNotFoundError(f"parameter set {pset_id} not found")
        if status == "ALIASED":
            raise ParameterSetConflictError(
                f"alias '{value}' points to {record.ref}; move it before deprecating"
            )
        return self.get_by_id(pset_id, tenant)

    # --- reading -----------------------------------------------------------------------

    def _decode(
        self, tenant: str | None, body: str, sha: str, deprecation: Mapping[str, str] | None
    ) -> ParameterSetRecord:
        if _sha256(body) != sha:
            raise RecordIntegrityError("stored parameter set fails its integrity check")
        data = json.loads(body)
        if data.get("tenant") != tenant:
            raise RecordIntegrityError("stored parameter set belongs to another scope")
        dep = None
        if deprecation:
            reason = deprecation.get("reason") or None
            dep = Deprecation(float(deprecation["at"]), deprecation.get("by", ""), reason)
        return ParameterSetRecord(
            id=data["id"],
            name=data["name"],
            version=int(data["version"]),
            tenant=data["tenant"],
            model=FrictionModel(**data["model"]),
            lineage=Lineage.from_json(data["lineage"]),
            created_at=float(data["created_at"]),
            created_by=data["created_by"],
            content_sha256=sha,
            deprecation=dep,
            tissues=tuple(
                TissueEntry(str(t["name"]), FrictionModel(**t["model"]))
                for t in data.get("tissues", ())
            ),
        )

    def _load(self, tenant: str | None, pset_id: str) -> ParameterSetRecord | None:
        with self.r.pipeline(transaction=False) as pipe:
            pipe.hgetall(self.k.pset(tenant, pset_id))
            pipe.hgetall(self.k.pset_deprecation(tenant, pset_id))
            raw, dep = pipe.execute()
        if not raw:
            return None
        if "body" not in raw or "sha256" not in raw:
            raise RecordIntegrityError("stored parameter set is incomplete")
        return self._decode(tenant, raw["body"], raw["sha256"], dep or None)

    def get_by_id(
        self, pset_id: str, tenant: str | None, *, include_shared: bool = True
    ) -> ParameterSetRecord:
        """The version with this ID, in the tenant's scope or (presets) the shared one."""
        self.ensure_presets()
        if not is_valid_id(pset_id, "pset"):
            raise ParameterSetNotFoundError(f"parameter set {pset_id!r} not found")
        scopes: list[str | None] = [tenant, None] if include_shared else [tenant]
        for scope in scopes:
            rec = self._load(scope, pset_id)
            if rec is not None:
                return rec
        raise ParameterSetNotFoundError(f"parameter set {pset_id} not found")

    def _scope_of_name(self, tenant: str, name: str) -> str | None:
        if self.r.exists(self.k.pset_versions(tenant, name)):
            return tenant
        if self.r.exists(self.k.pset_versions(None, name)):
            return None
        raise ParameterSetNotFoundError(f"no parameter set named '{name}'")

    def get_by_name_version(self, name: str, version: int, tenant: str) -> ParameterSetRecord:
        self.ensure_presets()
        if not is_valid_name(name):
            raise ParameterSetNotFoundError(f"no parameter set named {name!r}")
        if version < 1:
            raise ParameterSetNotFoundError("versions start at 1")
        if version - 1 > MAX_LIST_INDEX:  # beyond what a Redis list (and LINDEX) can address
            raise ParameterSetNotFoundError(f"'{name}' has no version {version}")
        scope = self._scope_of_name(tenant, name)
        pset_id = self.r.lindex(self.k.pset_versions(scope, name), version - 1)
        if pset_id is None:
            raise ParameterSetNotFoundError(f"'{name}' has no version {version}")
        rec = self._load(scope, str(pset_id))
        if rec is None or rec.version != version or rec.name != name:
            raise RecordIntegrityError(f"version index of '{name}' is inconsistent")
        return rec

    def latest(self, name: str, tenant: str) -> ParameterSetRecord:
        """Highest non-deprecated version of ``name``."""
        self.ensure_presets()
        if not is_valid_name(name):
            raise ParameterSetNotFoundError(f"no parameter set named {name!r}")
        scope = self._scope_of_name(tenant, name)
        ids = self.r.lrange(self.k.pset_versions(scope, name), 0, -1)
        for pset_id in reversed(ids):
            rec = self._load(scope, str(pset_id))
            if rec is not None and not rec.deprecated:
                return rec
        raise ParameterSetNotFoundError(
            f"every version of '{name}' is deprecated; reference one as '{name}/<version>'"
        )

    def get_alias(self, alias: str, tenant: str) -> Alias:
        """The tenant's alias, else the shared one of that name."""
        self.ensure_presets()
        if not is_valid_name(alias):
            raise ParameterSetNotFoundError(f"no alias {alias!r}")
        own, own_rev, shared, shared_rev = self.r.mget(
            [
                self.k.pset_alias(tenant, alias),
                self.k.pset_alias_revision(tenant, alias),
                self.k.pset_alias(None, alias),
                self.k.pset_alias_revision(None, alias),
            ]
        )
        if own is not None:
            return Alias(alias, str(own), tenant, int(own_rev or 0))
        if shared is not None:
            return Alias(alias, str(shared), None, int(shared_rev or 0))
        raise ParameterSetNotFoundError(f"no alias '{alias}'")

    def list_aliases(self, tenant: str) -> list[Alias]:
        self.ensure_presets()
        names = set(self.r.smembers(self.k.pset_aliases(tenant))) | set(
            self.r.smembers(self.k.pset_aliases(None))
        )
        return [self.get_alias(str(n), tenant) for n in sorted(names)]

    def resolve(self, ref: str, tenant: str) -> ParameterSetRecord:
        """One immutable version for a reference, as the planning API needs at job start.

        Accepted, in this order: an ID (``pst_...``), ``name/version``, an alias, or a
        name (its latest non-deprecated version). Explicit references (ID, name/version)
        also reach deprecated versions; the record says so.
        """
        self.ensure_presets()
        ref = ref.strip()
        if not ref or len(ref) > 200:
            raise InvalidReferenceError("a parameter-set reference must be 1-200 characters")
        if is_valid_id(ref, "pset"):
            return self.get_by_id(ref, tenant)
        if "/" in ref:
            name, _, ver = ref.partition("/")
            if not ver.isdigit() or not is_valid_name(name):
                raise InvalidReferenceError(
                    f"'{ref}' is not a reference: use an ID, 'name/version', an alias or a name"
                )
            return self.get_by_name_version(name, int(ver), tenant)
        if not is_valid_name(ref):
            raise InvalidReferenceError(
                f"'{ref}' is not a reference: use an ID, 'name/version', an alias or a name"
            )
        try:
            alias = self.get_alias(ref, tenant)
        except ParameterSetNotFoundError:
            return self.latest(ref, tenant)
        scope = alias.tenant
        rec = self._load(scope, alias.target_id)
        if rec is None:  # a tenant alias may point to a shared preset
            rec = self.get_by_id(alias.target_id, tenant)
        return rec

    def list_versions(
        self,
        tenant: str,
        *,
        name: str | None = None,
        include_deprecated: bool = False,
        cursor: str | None = None,
        limit: int = 50,
    ) -> Page:
        """Versions visible to the tenant: presets first, then its own, in creation order.

        With ``name``: that name's versions in version order. Cursors are opaque.
        """
        self.ensure_presets()
        if not 1 <= limit <= 1000:
            raise InvalidReferenceError("limit must be in [1, 1000]")
        if name is not None:
            return self._list_name(tenant, name, include_deprecated, cursor, limit)
        phase, after = _decode_cursor(cursor, default=("s", 0))
        items: list[ParameterSetRecord] = []
        phases = ["s", "t"]
        while phase in phases:
            scope = None if phase == "s" else tenant
            while len(items) < limit:
                batch = self.r.zrangebyscore(
                    self.k.pset_index(scope),
                    f"({after}",
                    "+inf",
                    start=0,
                    num=limit,
                    withscores=True,
                )
                if not batch:
                    break
                for entry in batch:
                    pset_id, score = entry[0], entry[1]  # (member, score) pairs
                    after = int(score)
                    rec = self._load(scope, str(pset_id))
                    if rec is not None and (include_deprecated or not rec.deprecated):
                        items.append(rec)
                        if len(items) == limit:
                            break
            if len(items) == limit:
                more = self._has_more(phase, scope, after, tenant)
                return Page(tuple(items), _encode_cursor(phase, after) if more else None)
            phase = "t" if phase == "s" else "done"
            after = 0
        return Page(tuple(items), None)

    def _has_more(self, phase: str, scope: str | None, after: int, tenant: str) -> bool:
        if self.r.zcount(self.k.pset_index(scope), f"({after}", "+inf") > 0:
            return True
        return phase == "s" and self.r.zcard(self.k.pset_index(tenant)) > 0

    def _list_name(
        self, tenant: str, name: str, include_deprecated: bool, cursor: str | None, limit: int
    ) -> Page:
        if not is_valid_name(name):
            return Page((), None)
        try:
            scope = self._scope_of_name(tenant, name)
        except ParameterSetNotFoundError:
            return Page((), None)
        _phase, after = _decode_cursor(cursor, default=("v", 0))
        key = self.k.pset_versions(scope, name)
        total = int(self.r.llen(key))
        items: list[ParameterSetRecord] = []
        v = after
        while v < total and len(items) < limit:
            ids = self.r.lrange(key, v, v + limit - 1)
            for member in ids:
                v += 1
                pset_id = str(member)
                rec = self._load(scope, str(pset_id))
                if rec is not None and (include_deprecated or not rec.deprecated):
                    items.append(rec)
                    if len(items) == limit:
                        break
        return Page(tuple(items), _encode_cursor("v", v) if v < total else None)


def _encode_cursor(phase: str, after: int) -> str:
    return base64.urlsafe_b64encode(f"{phase}:{after}".encode()).decode().rstrip("=")


def _decode_cursor(cursor: str | None, *, default: tuple[str, int]) -> tuple[str, int]:
    if not cursor:
        return default
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)).decode()
        phase, _, after = raw.partition(":")
        value = int(after)
    except (ValueError, UnicodeDecodeError):
        raise InvalidReferenceError("invalid cursor; use the next_cursor of a page") from None
    if phase not in ("s", "t", "v") or not 0 <= value <= MAX_LIST_INDEX:
        raise InvalidReferenceError("invalid cursor; use the next_cursor of a page")
    return phase, value
