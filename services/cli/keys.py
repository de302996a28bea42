"""``capstan keys create|revoke|list``: API keys in the Redis of ``REDIS_URL``.

``create`` prints the new key (``cap_key_..._...``) as the only line on stdout, so scripts can
capture it (``KEY=$(capstan keys create ...)``); everything else goes to stderr. Only the
sha256 of the secret is stored: a lost key cannot be recovered, only revoked and replaced.
Both writes land in the audit trail (actor ``cli``). Bad input exits 2, an unknown key 1.

``create --admin`` is the first key of a deployment (scope ``admin``, the default tenant). It
refuses while a live admin key exists, unless ``--force``: a second admin key made by
mistake is one more all-powerful secret to lose.
"""

from __future__ import annotations

import sys
import time
from typing import Annotated, NoReturn

import redis
import typer

from services.settings import ALL_SCOPES, get_settings
from services.stores import audit
from services.stores.api_keys import ApiKeyError, ApiKeyStore, parse_token
from services.stores.keys import get_keys, is_valid_id
from services.stores.redis_conn import sync_client

EXIT_NOT_FOUND = 1
EXIT_BAD_INPUT = 2
EXIT_UNAVAILABLE = 3
CLI_ACTOR = "cli"

keys_app = typer.Typer(
    name="keys",
    no_args_is_help=True,
    rich_markup_mode=None,
    help="Create, revoke and list API keys (Redis of REDIS_URL).",
)


def _fail(message: str, code: int = EXIT_BAD_INPUT) -> NoReturn:
    typer.echo(f"Error: {' '.join(message.split())}", err=True)
    raise typer.Exit(code)


def _client() -> redis.Redis:
    """Sync client on REDIS_URL; fails with one line when unset or unreachable."""
    get_settings.cache_clear()
    url = get_settings().redis_url
    if not url:
        _fail(
            "REDIS_URL is not set; export the URL of the service's Redis (with `capstan serve`, "
            "the `redis:` line it prints on stderr)"
        )
    client = sync_client(url, decode_responses=True, socket_connect_timeout=5)
    try:
        client.ping()
    except redis.RedisError as exc:
        _fail(f"cannot reach Redis at REDIS_URL ({type(exc).__name__})", EXIT_UNAVAILABLE)
    return client


def _key_id(value: str) -> str:
    """Accept either a key ID (``key_...``) or a whole key (``cap_key_..._secret``)."""
    parsed = parse_token(value)
    if parsed is not None:
        return parsed[0]
    if is_valid_id(value, "apikey"):
        return value
    _fail("give a key ID (key_...) or the whole API key (cap_key_...)")


@keys_app.command("create")
def create_command(
    tenant: Annotated[
        str | None,
        typer.Option(help="Tenant (hospital) the key acts for (with --admin: 'default')."),
    ] = None,
    scopes: Annotated[
        str | None,
        typer.Option(help=f"Comma-separated scopes: {', '.join(sorted(ALL_SCOPES))}."),
    ] = None,
    admin: Annotated[
        bool,
        typer.Option(
            "--admin",
            help="The first key of a deployment: scope admin (every scope) for the default "
            "tenant (CAPSTAN_DEFAULT_TENANT) unless --tenant says otherwise.",
        ),
    ] = False,
    force: Annotated[
        bool, typer.Option("--force", help="With --admin: create one even if admin keys exist.")
    ] = False,
    label: Annotated[
        str, typer.Option(help="Operator note (who/what uses the key); no patient data.")
    ] = "",
) -> None:
    """Create an API key; prints it once on stdout (only its hash is stored).

    \b
    Examples:
      capstan keys create --admin                       # the first key of a deployment
      capstan keys create --tenant clinic-a --scopes plans:read,plans:write --label viewer
      export CAPSTAN_API_KEY=$(capstan keys create --admin)
    """
    if admin:
        if scopes is not None and scopes.strip() != "admin":
            _fail("--admin already means --scopes admin; give one or the other")
        scopes = "admin"
        get_settings.cache_clear()
        tenant = tenant or get_settings().default_tenant
    elif tenant is None or scopes is None:
        _fail("give --tenant and --scopes (or --admin for the first, all-scopes key)")
    elif force:
        _fail("--force only applies to --admin")
    wanted = {s.strip() for s in scopes.split(",") if s.strip()}
    unknown = wanted - ALL_SCOPES
    if unknown:
        _fail(f"unknown scope(s) {', '.join(sorted(unknown))}; use {', '.join(sorted(ALL_SCOPES))}")
    if len(label) > 200:
        _fail("--label must be at most 200 characters")
    with _client() as client:
        store = ApiKeyStore(client, get_keys())
        if admin and not force:
            live = [r.key_id for r in store.list() if "admin" in r.scopes and r.revoked_at is None]
            if live:
                _fail(
                    f"live admin key(s) exist already ({', '.join(live)}); use one of them, "
                    "revoke it, or pass --force to create another"
                )
        try:
            token, rec = store.create(tenant, wanted, label=label or ("admin" if admin else ""))
        except ApiKeyError as exc:
            _fail(f"--tenant/--scopes: {exc}")
        audit.record(client, CLI_ACTOR, rec.tenant, "apikey.create", rec.key_id, keys=get_keys())
    typer.echo(
        f"created {rec.key_id} for tenant {rec.tenant} with scopes {','.join(sorted(rec.scopes))}"
        "; it is shown only this once: store it now",
        err=True,
    )
    sys.stdout.write(token + "\n")
    sys.stdout.flush()


@keys_app.command("revoke")
def revoke_command(
    key: Annotated[str, typer.Argument(help="Key ID (key_...) or the whole API key.")],
) -> None:
    """Revoke a key: every later request with it answers 401."""
    key_id = _key_id(key)
    with _client() as client:
        store = ApiKeyStore(client, get_keys())
        rec = store.get(key_id)
        if rec is None:
            _fail(f"no API key {key_id}", EXIT_NOT_FOUND)
        if rec.revoked_at is None:
            store.revoke(key_id)
            audit.record(client, CLI_ACTOR, rec.tenant, "apikey.revoke", key_id, keys=get_keys())
            typer.echo(f"revoked {key_id} (tenant {rec.tenant})", err=True)
        else:
            typer.echo(f"{key_id} was already revoked", err=True)


@keys_app.command("list")
def list_command(
    tenant: Annotated[str | None, typer.Option(help="Only this tenant's keys.")] = None,
) -> None:
    """One line per key: ID, tenant, scopes, created, revoked (never the secret)."""
    with _client() as client:
        records = ApiKeyStore(client, get_keys()).list(tenant)
    for rec in records:
        created = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(rec.created_at))
        revoked = (
            time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(rec.revoked_at))
            if rec.revoked_at
            else "-"
        )
        typer.echo(
            f"{rec.key_id}\t{rec.tenant}\t{','.join(sorted(rec.scopes))}\t{created}\t{revoked}"
        )


def register(app: typer.Typer) -> None:
    """Called from services/cli/main.py (one line)."""
    app.add_typer(keys_app, name="keys")
