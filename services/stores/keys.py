"""Every Redis key Capstan uses, built in this one module.

Tenant-owned resources carry the tenant inside the key (``{prefix}:t:{tenant}:...``), so a lookup
with the caller's tenant simply cannot see another hospital's data: tenant scoping is enforced by
construction where resources are loaded, not by per-route checks. Components are validated so a
crafted ID can never produce another key.
"""

from __future__ import annotations

import re
import secrets
from functools import lru_cache

from services.settings import get_settings

_TENANT_RE = re.compile(r"^[a-z0-9][a-z0-9_-]{0,62}$")
_ID_RE = re.compile(r"^[a-z]{2,4}_[0-9a-f]{16,40}$")
_TOKEN_RE = re.compile(r"^[A-Za-z0-9_.:/@=+-]{1,200}$")
_NAME_RE = re.compile(r"^[a-z0-9][a-z0-9._-]{0,63}$")

_BROKER_PRIORITY_STEPS = (0, 3, 6, 9)
"""kombu's default priority steps for the Redis transport."""

ID_PREFIXES = {
    "plan": "pln",
    "anatomy": "ana",
    "apikey": "key",
    "fit": "fit",
    "pset": "pst",
    "dataset": "dst",
}


class InvalidKeyComponentError(ValueError):
    """A tenant or ID that must not reach a Redis key (callers answer 404/422)."""


def new_id(kind: str) -> str:
    """Random, unguessable resource ID, e.g. ``pln_3f2a...`` (96 bits)."""
    return f"{ID_PREFIXES[kind]}_{secrets.token_hex(12)}"


def is_valid_id(value: str, kind: str | None = None) -> bool:
    if not _ID_RE.match(value):
        return False
    return kind is None or value.startswith(ID_PREFIXES[kind] + "_")


def is_valid_tenant(value: str) -> bool:
    return bool(_TENANT_RE.match(value))


def _tenant(value: str) -> str:
    if not _TENANT_RE.match(value):
        raise InvalidKeyComponentError(f"invalid tenant {value!r}")
    return value


def _rid(value: str) -> str:
    if not _ID_RE.match(value):
        raise InvalidKeyComponentError("invalid resource id")
    return value


def _name(value: str) -> str:
    if not _NAME_RE.match(value):
        raise InvalidKeyComponentError("invalid name")
    return value


def is_valid_name(value: str) -> bool:
    """Parameter-set names and aliases: lowercase, digits, '.', '_', '-'; <= 64 chars."""
    return bool(_NAME_RE.match(value))


def _token(value: str) -> str:
    if not _TOKEN_RE.match(value):
        raise InvalidKeyComponentError("invalid key component")
    return value


class RedisKeys:
    """Key builder bound to one prefix (``CAPSTAN_KEY_PREFIX``)."""

    def __init__(self, prefix: str) -> None:
        self.p = prefix

    def _t(self, tenant: str) -> str:
        return f"{self.p}:t:{_tenant(tenant)}"

    # --- planning jobs ------------------------------------------------------------------------
    def plan(self, tenant: str, plan_id: str) -> str:
        """Hash: job state, problem, parameter-set record, progress, attempt fencing token.
        With its events and solutions it gets a TTL at the final transition (retention)."""
        return f"{self._t(tenant)}:plan:{_rid(plan_id)}"

    def plan_events(self, tenant: str, plan_id: str) -> str:
        """Stream: progress/solution/status events; entry IDs are the SSE event IDs."""
        return f"{self.plan(tenant, plan_id)}:events"

    def plan_solutions(self, tenant: str, plan_id: str) -> str:
        """List: improved solutions in order (index = sequence number minus the hash's
        ``solutions_base``, which is non-zero once a finished plan is compacted to its best
        solution). The only copy of a solution's body: ``solution`` events carry its sequence
        number. Also built as ``<plan key> .. ':solutions'`` inside the Lua scripts."""
        return f"{self.plan(tenant, plan_id)}:solutions"

    def plan_cancel(self, tenant: str, plan_id: str) -> str:
        """String flag set by POST cancel, polled by the worker."""
        return f"{self.plan(tenant, plan_id)}:cancel"

    def plan_lease(self, tenant: str, plan_id: str) -> str:
        """String (attempt, with TTL) refreshed by the worker running the job: when it lapses
        the job is an orphan (worker or task died) and the reaper sends it again. Also built
        as ``<plan key> .. ':lease'`` inside the Lua scripts."""
        return f"{self.plan(tenant, plan_id)}:lease"

    def plan_index(self, tenant: str) -> str:
        """Sorted set of the tenant's plan IDs by creation time (listing)."""
        return f"{self._t(tenant)}:plans"

    def plan_tenants(self) -> str:
        """Set of tenants that have submitted plans (the expired-plan sweep walks their
        indexes)."""
        return f"{self.p}:plans:tenants"

    def active_plans(self, tenant: str) -> str:
        """Set of the tenant's queued/running plan IDs (queued-jobs cap)."""
        return f"{self._t(tenant)}:plans:active"

    def idempotency(self, tenant: str, key_sha256: str) -> str:
        """String ``{body_sha256} {plan_id}`` for an Idempotency-Key (hashed: client text)."""
        return f"{self._t(tenant)}:idem:{_token(key_sha256)}"

    # --- anatomies ------------------------------------------------------------------------------
    def anatomy(self, tenant: str, anatomy_id: str) -> str:
        """Hash: metadata, status (processing/ready/failed), structures JSON."""
        return f"{self._t(tenant)}:anatomy:{_rid(anatomy_id)}"

    def anatomy_mesh(self, tenant: str, anatomy_id: str, index: int) -> str:
        """String: raw bytes of the index-th uploaded mesh file."""
        return f"{self.anatomy(tenant, anatomy_id)}:mesh:{int(index)}"

    def anatomy_prepared(self, tenant: str, anatomy_id: str) -> str:
        """Hash: the prepared anatomy in chunks, ``{params}:c{i}`` and ``{params}:manifest``,
        and its containment artefact as ``containment-{content hash}:c{i}`` / ``:manifest``
        (services.stores.prepared). Also built as ``<anatomy key> .. ':prepared'`` in the
        anatomy's delete script."""
        return f"{self.anatomy(tenant, anatomy_id)}:prepared"

    def anatomy_jobs(self, tenant: str, anatomy_id: str) -> str:
        """Set of active plan IDs using this anatomy (DELETE refused while non-empty)."""
        return f"{self.anatomy(tenant, anatomy_id)}:jobs"

    def anatomy_index(self, tenant: str) -> str:
        return f"{self._t(tenant)}:anatomies"

    def anatomy_lease(self, tenant: str, anatomy_id: str) -> str:
        """String ``"<attempt> <holder>"`` (with TTL) renewed by the worker preparing the
        anatomy; when it lapses the reaper sends the preparation again. Also built as
        ``<anatomy key> .. ':lease'`` in the anatomy's delete script."""
        return f"{self.anatomy(tenant, anatomy_id)}:lease"

    def anatomy_reap_claim(self, tenant: str, anatomy_id: str) -> str:
        """Short-lived claim so one reaper re-sends an orphaned preparation once."""
        return f"{self.anatomy(tenant, anatomy_id)}:reaped"

    def anatomy_idempotency(self, tenant: str, key_sha256: str) -> str:
        """String ``{body_sha256} {anatomy_id}`` for an upload's Idempotency-Key (hashed:
        client text); deleted with the anatomy."""
        return f"{self._t(tenant)}:anaidem:{_token(key_sha256)}"

    # --- parameter sets / fitting (used by services/stores/parameter_sets.py) -------------------
    def tenant_scope(self, tenant: str) -> str:
        """Base of a tenant's keys, for stores that add their own suffixes under it."""
        return self._t(tenant)

    def presets_scope(self) -> str:
        """Base of keys shared by all tenants (literature presets)."""
        return f"{self.p}:shared"

    def fit_job(self, tenant: str, job_id: str) -> str:
        return f"{self._t(tenant)}:fit:{_rid(job_id)}"

    def fit_events(self, tenant: str, job_id: str) -> str:
        return f"{self.fit_job(tenant, job_id)}:events"

    def fit_index(self, tenant: str) -> str:
        return f"{self._t(tenant)}:fits"

    def fit_cancel(self, tenant: str, job_id: str) -> str:
        """String flag set by POST cancel, polled by the fitting worker."""
        return f"{self.fit_job(tenant, job_id)}:cancel"

    def fit_lease(self, tenant: str, job_id: str) -> str:
        """String (attempt, with TTL) renewed by the worker running the fit; when it lapses
        the orphan reaper re-sends the job (see services/stores/leases.py)."""
        return f"{self.fit_job(tenant, job_id)}:lease"

    def fit_reap_claim(self, tenant: str, job_id: str) -> str:
        """Short-lived claim so one reaper re-enqueues an orphaned fit once."""
        return f"{self.fit_job(tenant, job_id)}:reaped"

    def dataset(self, tenant: str, dataset_id: str) -> str:
        """Hash: metadata JSON and the canonical runs JSON (immutable once written)."""
        return f"{self._t(tenant)}:dataset:{_rid(dataset_id)}"

    def dataset_index(self, tenant: str) -> str:
        """Sorted set of dataset IDs by creation sequence (cursor listing)."""
        return f"{self._t(tenant)}:datasets"

    def sequence(self, tenant: str | None, kind: str) -> str:
        """Counter giving creation sequence numbers (stable cursor order) per scope and kind."""
        return f"{self._pscope(tenant)}:seq:{_token(kind)}"

    # Parameter sets live in a scope: a tenant's, or the shared one (``tenant=None``) that
    # holds the literature presets readable by every tenant.
    def _pscope(self, tenant: str | None) -> str:
        return self.presets_scope() if tenant is None else self._t(tenant)

    def pset(self, tenant: str | None, pset_id: str) -> str:
        """Hash: immutable record JSON + its sha256 + version (written once, by Lua)."""
        return f"{self._pscope(tenant)}:pset:{_rid(pset_id)}"

    def pset_deprecation(self, tenant: str | None, pset_id: str) -> str:
        """Hash: deprecated_at/by/reason (the only mutable state of a version)."""
        return f"{self.pset(tenant, pset_id)}:deprecated"

    def pset_versions(self, tenant: str | None, name: str) -> str:
        """List of a name's version IDs; list index + 1 == version (RPUSH: gap-free)."""
        return f"{self._pscope(tenant)}:psetname:{_name(name)}"

    def pset_names(self, tenant: str | None) -> str:
        """Set of parameter-set names in the scope."""
        return f"{self._pscope(tenant)}:psetnames"

    def pset_index(self, tenant: str | None) -> str:
        """Sorted set of version IDs by creation sequence (cursor listing)."""
        return f"{self._pscope(tenant)}:psets"

    def pset_alias(self, tenant: str | None, alias: str) -> str:
        """String: the version ID an alias points to."""
        return f"{self._pscope(tenant)}:psetalias:{_name(alias)}"

    def pset_alias_revision(self, tenant: str | None, alias: str) -> str:
        """Counter: moves of the alias in this scope (its ETag; absent = never moved)."""
        return f"{self._pscope(tenant)}:psetaliasrev:{_name(alias)}"

    def pset_aliases(self, tenant: str | None) -> str:
        """Set of alias names in the scope."""
        return f"{self._pscope(tenant)}:psetaliases"

    def pset_idempotency(self, tenant: str | None, token: str) -> str:
        """String: the version ID created for an idempotency token (e.g. a fit job ID)."""
        return f"{self._pscope(tenant)}:psetidem:{_token(token)}"

    # --- security -------------------------------------------------------------------------------
    def api_key(self, key_id: str) -> str:
        """Hash: tenant, scopes, sha256 of the secret, created/revoked timestamps."""
        return f"{self.p}:apikey:{_rid(key_id)}"

    def api_key_index(self) -> str:
        return f"{self.p}:apikeys"

    def rate_window(self, key_id: str, window: int) -> str:
        """Counter (TTL two windows) of a verified key's requests in one minute."""
        return f"{self.p}:rate:{_rid(key_id)}:{int(window)}"

    def auth_failures(self, window: int) -> str:
        """Hash (TTL two windows) client address -> failed authentications in one minute.
        One key per window whatever the number of clients or key IDs tried: unauthenticated
        requests cannot add keys. Under ``rate:`` with the per-key counters (never a key ID:
        those match ``key_...``)."""
        return f"{self.p}:rate:authfail:{int(window)}"

    def audit(self) -> str:
        """Stream of every write: actor, tenant, action, resource, time."""
        return f"{self.p}:audit"

    # --- workers --------------------------------------------------------------------------------
    def running_jobs(self) -> str:
        """Set of ``"{tenant} {plan_id}"`` currently running (the orphan reaper scans it)."""
        return f"{self.p}:plans:running"

    def running_fits(self) -> str:
        """Set of ``"{tenant} {fit_id}"`` currently running (the orphan reaper scans it)."""
        return f"{self.p}:fits:running"

    def unenqueued_plans(self) -> str:
        """Sorted set ``"{tenant} {plan_id}"`` by submit time, removed once the broker has the
        message; entries that stay are re-sent by the reaper."""
        return f"{self.p}:plans:unenqueued"

    def preparing_anatomies(self) -> str:
        """Set of ``"{tenant} {anatomy_id}"`` being prepared (the orphan reaper scans it)."""
        return f"{self.p}:anatomies:preparing"

    def unenqueued_anatomies(self) -> str:
        """Sorted set ``"{tenant} {anatomy_id}"`` by upload time, removed once the broker has
        the preparation's message; entries that stay are re-sent by the reaper."""
        return f"{self.p}:anatomies:unenqueued"

    def reap_claim(self, tenant: str, plan_id: str) -> str:
        """Short-lived claim so one reaper re-enqueues an orphaned job once."""
        return f"{self.plan(tenant, plan_id)}:reaped"

    def worker_heartbeats(self) -> str:
        """Sorted set member=``hostname`` score=unix time of the last heartbeat."""
        return f"{self.p}:workers"

    def worker_draining(self, hostname: str) -> str:
        """Flag set while a worker shuts down warm: its running jobs hand themselves back."""
        return f"{self.p}:worker:{_token(hostname)}:draining"

    def worker_queues(self, hostname: str) -> str:
        """String: comma-separated queues the worker consumes (readiness per queue)."""
        return f"{self.p}:worker:{_token(hostname)}:queues"

    def broker_prefix(self) -> str:
        """Prefix of every key of the Celery broker (kombu's ``global_keyprefix``)."""
        return f"{self.p}:celery:"

    def broker_queue_lists(self, queue: str) -> list[str]:
        """The lists holding a queue's waiting messages: kombu's Redis transport keeps one per
        priority step (the plain name for priority 0, ``name\\x06\\x16<n>`` for the others)."""
        name = self.broker_prefix() + _token(queue)
        return [name, *(f"{name}\x06\x16{step}" for step in _BROKER_PRIORITY_STEPS[1:])]

    def readiness_probe(self) -> str:
        """Short-lived string an API writes to prove Redis accepts writes (``/readyz``)."""
        return f"{self.p}:probe:ready"


@lru_cache(maxsize=4)
def _keys_for(prefix: str) -> RedisKeys:
    return RedisKeys(prefix)


def get_keys() -> RedisKeys:
    return _keys_for(get_settings().key_prefix)
