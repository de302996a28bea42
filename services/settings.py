"""Every runtime setting of Capstan, in one place.

Read from the environment by pydantic-settings so the same code runs embedded (`capstan serve`),
under docker-compose and on scaled-out worker machines. ``REDIS_URL`` is a plain variable (the
convention of every Redis host); everything else is ``CAPSTAN_<NAME>``.
"""

from __future__ import annotations

import os
import sys
from functools import lru_cache
from pathlib import Path
from typing import Literal, NoReturn
from urllib.parse import urlsplit

from pydantic import (
    AliasChoices,
    Field,
    SecretStr,
    ValidationError,
    field_validator,
    model_validator,
)
from pydantic.fields import FieldInfo
from pydantic_settings import BaseSettings, SettingsConfigDict

from services.redis_url import SENTINEL_SCHEME, InvalidRedisUrlError, sentinel_target

ALL_SCOPES: frozenset[str] = frozenset(
    {"plans:read", "plans:write", "anatomies:write", "models:read", "models:write", "admin"}
)


def _default_data_dir() -> Path:
    """Per-user data directory (XDG), so `capstan serve` works on a fresh machine."""
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "capstan"


class Settings(BaseSettings):
    """Service configuration; see docker-compose.yml for the production values."""

    model_config = SettingsConfigDict(env_prefix="CAPSTAN_", extra="ignore", frozen=True)

    # --- Redis -----------------------------------------------------------------------------
    redis_url: str | None = Field(
        default=None,
        validation_alias=AliasChoices("REDIS_URL", "CAPSTAN_REDIS_URL"),
        description="redis://host:port/db; None starts an embedded Redis (capstan serve only).",
        examples=["redis://localhost:6379/0"],
    )
    redis_socket_timeout_s: float = Field(default=5.0, gt=0)
    redis_max_connections: int = Field(default=2000, ge=10)
    api_redis_max_connections: int = Field(
        default=64,
        ge=4,
        description="Redis connections of an API process's asyncio pool; a request waits (up "
        "to redis_socket_timeout_s) for a free one instead of opening more. Event streams hold "
        "none while idle, so this does not grow with open streams",
    )
    redis_wait_replicas: int = Field(
        default=0,
        ge=0,
        description="Replicas that must acknowledge a job's acceptance and a parameter set's "
        "creation (Redis WAIT) before the API answers; 0 = no wait. With a Sentinel set "
        "(docs/operations.md), 1 keeps those writes through a failover",
    )
    redis_wait_timeout_ms: int = Field(
        default=1000,
        ge=1,
        description="How long such a write waits for its replicas; past it the answer goes "
        "out anyway (the write is on the primary) and a warning is logged",
    )
    key_prefix: str = Field(default="capstan", pattern=r"^[A-Za-z0-9_.-]+$")

    # --- Local files -----------------------------------------------------------------------
    data_dir: Path = Field(default_factory=_default_data_dir)
    embedded_redis_port: int = Field(default=0, ge=0, le=65535, description="0 = any free port")
    prepared_cache_max_bytes: int = Field(
        default=4 * 1024**3,
        ge=0,
        description="local disk copies of prepared anatomies, least recently used evicted past it",
    )
    kernel_cache_max_age_days: float = Field(
        default=30.0,
        gt=0,
        description="a compiled-kernel cache directory (one per source version) that no "
        "worker has started with for this long is removed by the next worker that starts",
    )
    anatomy_grid_nodes: int = Field(
        default=8_000_000,
        ge=100_000,
        le=64_000_000,
        description="distance-grid nodes over an anatomy's extent (4 bytes per node and field)",
    )

    # --- HTTP --------------------------------------------------------------------------------
    host: str = "127.0.0.1"
    api_port: int = Field(default=8000, ge=0, le=65535)
    fitting_port: int = Field(default=8001, ge=0, le=65535)
    max_body_bytes: int = Field(default=64 * 1024 * 1024, ge=1024)
    sse_heartbeat_s: float = Field(default=15.0, gt=0)
    sse_max_streams_per_key: int = Field(
        default=100,
        ge=1,
        description="open event streams per API key and API process (429 past it)",
    )
    sse_max_streams_per_tenant: int = Field(
        default=500, ge=1, description="open event streams per tenant and API process (429 past it)"
    )
    status_cache_s: float = Field(
        default=0.0,
        ge=0,
        le=1.0,
        description="GET /v1/plans/{id} micro-cache per API process (0 = off: a GET after the "
        "final SSE event always shows the final status)",
    )
    page_limit_default: int = Field(default=50, ge=1)
    page_limit_max: int = Field(default=500, ge=1)
    log_level: Literal["debug", "info", "warning", "error"] = "info"

    # --- Observability -------------------------------------------------------------------------
    metrics_require_admin: bool = Field(
        default=False,
        description="/metrics needs an API key with the `admin` scope; off by default because "
        "Prometheus scrapes from inside the cluster and the exposition holds no patient data "
        "(counts and timings by route template, queue and objective only)",
    )
    worker_metrics_port: int | None = Field(
        default=None,
        ge=1,
        le=65535,
        description="port of a worker's Prometheus exporter (its main process); unset = none",
    )
    worker_metrics_host: str = Field(
        default="127.0.0.1", description="address the worker's exporter binds to"
    )
    tracing: Literal["off", "otlp", "console"] = Field(
        default="off",
        description="OpenTelemetry traces: off; otlp (to CAPSTAN_OTLP_TRACES_ENDPOINT); console "
        "(one JSON line per span on stderr)",
    )
    otlp_traces_endpoint: str = Field(
        default="http://127.0.0.1:4318/v1/traces",
        description="an OpenTelemetry collector's OTLP/HTTP traces endpoint",
    )
    tracing_sample_ratio: float = Field(
        default=1.0,
        ge=0,
        le=1,
        description="share of new traces kept; a request or task with a sampled parent is kept",
    )

    # --- Security ------------------------------------------------------------------------------
    auth_disabled: bool = Field(
        default=False,
        description="Development only: every request acts as `default_tenant` with all scopes.",
    )
    default_tenant: str = "default"
    rate_limit_per_minute: int = Field(
        default=1200,
        ge=0,
        description="requests per verified API key (a wrong secret never counts); 0 = off",
    )
    auth_failures_per_minute: int = Field(
        default=300,
        ge=0,
        description="failed authentications per client address (IPv6: per /64) before they "
        "answer 429 instead of 401; a correct key from the same address is still served; 0 = off",
    )
    auth_cache_s: float = Field(
        default=2.0,
        ge=0,
        description="verified keys cached per API process; the revocation delay when rate "
        "limiting is off (with it on, revocation applies at once)",
    )

    # --- Limits --------------------------------------------------------------------------------
    max_triangles_per_anatomy: int = Field(default=2_000_000, ge=1)
    max_files_per_anatomy: int = Field(default=64, ge=1)
    max_volume_voxels: int = Field(
        default=512 * 512 * 512,
        ge=1,
        description="largest label volume accepted (voxels); refused at upload from its header",
    )
    volume_triangle_budget: int = Field(
        default=200_000,
        ge=1000,
        description="triangles the surfaces extracted from one label volume are decimated to "
        "(shared in proportion to their size; exceeded only to stay within half a voxel)",
    )
    max_time_limit_s: float = Field(default=600.0, gt=0, description="cap on a job's time_limit_s")
    max_spheres: int = Field(
        default=5000,
        ge=1,
        description="inline spheres per plan (422 past it): their arrays are built for every "
        "job before its time limit starts, and the problem is stored with the plan",
    )
    preparation_budget_s: float = Field(
        default=30.0,
        gt=0,
        description="longest a planning job may spend loading its anatomy and building its "
        "scene (sphere arrays, mesh fields) before the search; past it the job fails",
    )
    mesh_parse_concurrency: int = Field(
        default=1,
        ge=1,
        description="mesh files an API process parses at once (each takes about ten times "
        "its size in memory while parsed)",
    )
    mesh_parse_queue: int = Field(
        default=16,
        ge=0,
        description="uploads waiting for a parse slot per API process; past it 503 with "
        "Retry-After",
    )
    max_queued_jobs_per_tenant: int = Field(default=200, ge=1)
    idempotency_ttl_s: int = Field(default=24 * 3600, ge=60)

    # --- Retention -----------------------------------------------------------------------------
    plan_retention_s: int = Field(
        default=30 * 24 * 3600,
        ge=0,
        description="a finished plan (its status, solutions and events) is deleted this long "
        "after its final transition, by a Redis TTL set in that transition; 0 = kept until "
        "DELETE /v1/plans/{id}. Applies to plans submitted while it is set",
    )
    plan_retention_mode: Literal["full", "final"] = Field(
        default="full",
        description="what a finished plan keeps until it expires: `full` = every improved "
        "solution; `final` = only the best solution and the status events",
    )
    plan_keep_progress_events: bool = Field(
        default=False,
        description="keep a finished plan's progress events in its event stream (by default "
        "they are dropped at the final transition: the status keeps the last progress)",
    )

    # --- Workers -----------------------------------------------------------------------------
    # Backstops behind the planner's own deadline: soft = time_limit + margin, hard = soft + grace.
    task_soft_margin_s: float = Field(default=60.0, gt=0)
    task_hard_grace_s: float = Field(default=30.0, gt=0)
    visibility_timeout_s: int = Field(default=3600, ge=60)
    max_job_attempts: int = Field(default=3, ge=1, description="deliveries before `failed`")
    worker_heartbeat_s: float = Field(default=2.0, gt=0)
    worker_heartbeat_ttl_s: float = Field(default=10.0, gt=0)
    cancel_poll_s: float = Field(default=0.05, gt=0)
    job_lease_s: float = Field(
        default=10.0, ge=2, description="a running job whose lease lapses this long is re-sent"
    )
    fitting_max_time_s: float = Field(default=1800.0, gt=0)
    worker_nice: int = Field(
        default=10, ge=0, le=19, description="CPU niceness of pool processes: APIs stay responsive"
    )

    @field_validator("redis_url")
    @classmethod
    def _redis_url_is_a_url(cls, value: str | None) -> str | None:
        """Checked here, not at the first connection: a process with a broken URL must refuse
        to start instead of failing deep inside its first Redis call."""
        if value is None:
            return None
        problem = redis_url_problem(value)
        if problem:
            raise ValueError(problem)
        return value

    @model_validator(mode="after")
    def _visibility_above_longest_job(self) -> Settings:
        """A broker redelivers after the visibility timeout: it must outlive every job."""
        longest_s = max(self.max_time_limit_s, self.fitting_max_time_s)
        longest_s += self.task_soft_margin_s + self.task_hard_grace_s
        if self.visibility_timeout_s <= longest_s:
            raise ValueError(
                f"CAPSTAN_VISIBILITY_TIMEOUT_S={self.visibility_timeout_s} must exceed the longest "
                f"job incl. backstops ({longest_s:.0f} s)"
            )
        if self.preparation_budget_s >= self.task_soft_margin_s:
            raise ValueError(
                f"CAPSTAN_PREPARATION_BUDGET_S={self.preparation_budget_s:g} must be below "
                f"CAPSTAN_TASK_SOFT_MARGIN_S={self.task_soft_margin_s:g}: the job ends itself "
                "before the worker's backstop stops it"
            )
        if self.page_limit_default > self.page_limit_max:
            raise ValueError("CAPSTAN_PAGE_LIMIT_DEFAULT must not exceed CAPSTAN_PAGE_LIMIT_MAX")
        return self

    def soft_time_limit_s(self, job_time_limit_s: float) -> float:
        return job_time_limit_s + self.task_soft_margin_s

    def hard_time_limit_s(self, job_time_limit_s: float) -> float:
        return job_time_limit_s + self.task_soft_margin_s + self.task_hard_grace_s

    @property
    def prepared_cache_dir(self) -> Path:
        return self.data_dir / "prepared"

    @property
    def redis_dir(self) -> Path:
        return self.data_dir / "redis"


REDIS_URL_SCHEMES = ("redis", "rediss", "unix", "redis+sentinel")


def redis_url_problem(url: str) -> str | None:
    """What is wrong with a Redis URL (None if nothing), in the words of the setting."""
    if url.startswith(SENTINEL_SCHEME + "://"):
        # several sentinel hosts: not a URL urlsplit can take apart (one parser owns the form)
        try:
            sentinel_target(url)
        except InvalidRedisUrlError as exc:
            return str(exc).removeprefix("REDIS_URL: ")
        return None
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as exc:
        return f"not a valid URL ({exc})"
    if parts.scheme not in REDIS_URL_SCHEMES:
        got = f"scheme {parts.scheme!r}" if parts.scheme else "no scheme"
        return f"must start with redis://, rediss://, unix:// or redis+sentinel:// ({got})"
    if parts.scheme == "unix":
        return None if parts.path else "a unix:// URL needs a socket path"
    if not parts.hostname:
        return "needs a host, as in redis://host:6379/0"
    if port == 0:
        return "port 0 is not a Redis port"
    db = parts.path.strip("/")
    if db and not db.isdigit():
        return f"the database after the host must be a number ({db!r})"
    return None


class SettingsError(ValueError):
    """A setting from the environment is invalid; ``str()`` is one line naming it."""


def describe_settings_error(exc: ValidationError, model: type[BaseSettings]) -> str:
    """One line for the first invalid setting: its variable, what is wrong, an example.

    The value itself is not repeated: a setting such as REDIS_URL may hold a password.
    """
    errors = exc.errors(include_url=False)
    first = errors[0]
    name = str(first["loc"][0]) if first["loc"] else ""
    msg = str(first["msg"]).removeprefix("Value error, ")
    more = f" (and {len(errors) - 1} more invalid)" if len(errors) > 1 else ""
    found = _field_of(name, model)
    if found is None:
        return f"invalid settings: {msg}{more}"
    variable, field = found
    example = _example_value(field)
    hint = f", e.g. {variable}={example}" if example is not None else ""
    return f"invalid setting {variable}: {msg}{hint}{more}"


def _field_of(loc: str, model: type[BaseSettings]) -> tuple[str, FieldInfo] | None:
    """The environment variable and field an error location names (a field name, or one of
    its aliases when the value came in through an alias such as REDIS_URL)."""
    prefix = str(model.model_config.get("env_prefix", ""))
    for name, field in model.model_fields.items():
        alias = field.validation_alias
        choices = [str(c) for c in alias.choices] if isinstance(alias, AliasChoices) else []
        if loc == name or loc in choices:
            return (choices[0] if choices else f"{prefix}{name}".upper()), field
    return None


def _example_value(field: FieldInfo) -> str | None:
    if field.examples:
        return str(field.examples[0])
    if field.is_required() or field.default_factory is not None:
        return None
    default = field.default
    if default is None or isinstance(default, SecretStr):
        return None
    if isinstance(default, bool):
        return "true" if default else "false"
    return str(default)


def load_settings() -> Settings:
    """Settings from the environment; SettingsError (one line) if a value is invalid."""
    try:
        return Settings()
    except ValidationError as exc:
        raise SettingsError(describe_settings_error(exc, Settings)) from None


def exit_on_bad_settings(exc: SettingsError) -> NoReturn:
    """How every process (CLI, API, worker) refuses a bad setting at start-up: the line on
    stderr and exit status 2, the usage-error status of the command line."""
    print(f"Error: {exc}", file=sys.stderr, flush=True)
    raise SystemExit(2)


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """Process-wide settings; tests call ``get_settings.cache_clear()`` after changing env.

    Raises SettingsError for an invalid environment (not cached, so a fixed env is re-read)."""
    return load_settings()


class ClientSettings(BaseSettings):
    """Where the client commands (``capstan submit|watch|get``) find the planning API.

    Kept apart from :class:`Settings`: these describe a remote service from the caller's side,
    and a service process must never pick up a caller's key from its environment.
    """

    model_config = SettingsConfigDict(env_prefix="CAPSTAN_", extra="ignore", frozen=True)

    api_url: str = Field(
        default="http://127.0.0.1:8000",
        description="Base URL of the planning API (the `api:` line `capstan serve` prints).",
    )
    api_key: SecretStr | None = Field(
        default=None, description="Bearer API key (cap_key_...) sent with every request."
    )
    request_timeout_s: float = Field(default=30.0, gt=0)


def get_client_settings() -> ClientSettings:
    """Read afresh on every call: a command line runs once, and tests change the env.

    Raises SettingsError (one line) for an invalid value."""
    try:
        return ClientSettings()
    except ValidationError as exc:
        raise SettingsError(describe_settings_error(exc, ClientSettings)) from None
