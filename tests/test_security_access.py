"""Authentication, scopes, tenant confinement and the audit trail, against real processes.

Both services run under uvicorn on a private Redis (plus one planning worker so a plan really
finishes). Routes are enumerated from each service's OpenAPI document, so a route added later
without authentication, or with an unexpected scope, fails here.
"""

from __future__ import annotations

import io
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest
import redis
import trimesh

from schemas.fitting import DatasetIn, run_from_domain
from services.fitting.synthetic import SynthConfig, simulate_dataset
from services.forcemodel.presets import get_preset
from services.settings import get_settings
from services.stores.embedded import EmbeddedRedis
from services.stores.keys import get_keys
from tests.badinput.support import assert_problem, bearer, make_key, sphere_scene, wait_for

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
ALL = "plans:read,plans:write,anatomies:write,models:read,models:write"
SCOPES = ("plans:read", "plans:write", "anatomies:write", "models:read", "models:write", "admin")

# Routes that answer without a key, and why:
PUBLIC = {
    ("GET", "/livez"),  # liveness probe
    ("GET", "/healthz"),  # liveness probe under its older name
    ("GET", "/readyz"),  # readiness probe for orchestrators: reports only ok / not ready
    ("GET", "/metrics"),  # Prometheus scrape (CAPSTAN_METRICS_REQUIRE_ADMIN turns a key on)
    ("GET", "/v1/plans/{plan_id}/viewer"),  # static HTML shell, no data: a browser cannot
    ("GET", "/v1/force-profiles/viewer"),  # send Bearer on navigation; its fetches do
}

# Served but left out of the OpenAPI documents (they answer 405: versions are immutable);
# their authentication is checked like every documented route's.
UNDOCUMENTED = {
    "fitting": [
        ("PUT", "/v1/parameter-sets/{pset_id}"),
        ("PATCH", "/v1/parameter-sets/{pset_id}"),
        ("DELETE", "/v1/parameter-sets/{pset_id}"),
    ]
}

# The scope each route needs: an independent table, so an unexpected change shows up.
EXPECTED_SCOPE: dict[tuple[str, str], str] = {
    ("POST", "/v1/anatomies"): "anatomies:write",
    ("GET", "/v1/anatomies"): "plans:read",
    ("GET", "/v1/anatomies/{anatomy_id}"): "plans:read",
    ("DELETE", "/v1/anatomies/{anatomy_id}"): "anatomies:write",
    ("GET", "/v1/anatomies/{anatomy_id}/meshes/{structure}"): "plans:read",
    ("POST", "/v1/plans"): "plans:write",
    ("GET", "/v1/plans"): "plans:read",
    ("GET", "/v1/plans/{plan_id}"): "plans:read",
    ("GET", "/v1/plans/{plan_id}/solutions"): "plans:read",
    ("GET", "/v1/plans/{plan_id}/solutions/best"): "plans:read",
    ("GET", "/v1/plans/{plan_id}/solutions/{index}"): "plans:read",
    ("POST", "/v1/plans/{plan_id}/cancel"): "plans:write",
    ("DELETE", "/v1/plans/{plan_id}"): "plans:write",
    ("GET", "/v1/plans/{plan_id}/events"): "plans:read",
    ("GET", "/v1/plans/{plan_id}/scene"): "plans:read",
    ("POST", "/v1/force-profiles"): "models:read",
    ("GET", "/v1/audit"): "admin",
    ("GET", "/v1/admin/workers"): "admin",
    ("POST", "/v1/datasets"): "models:write",
    ("POST", "/v1/datasets/csv"): "models:write",
    ("GET", "/v1/datasets"): "models:read",
    ("GET", "/v1/datasets/{dataset_id}"): "models:read",
    ("GET", "/v1/datasets/{dataset_id}/content"): "models:read",
    ("DELETE", "/v1/datasets/{dataset_id}"): "models:write",
    ("POST", "/v1/fits"): "models:write",
    ("GET", "/v1/fits"): "models:read",
    ("GET", "/v1/fits/{fit_id}"): "models:read",
    ("POST", "/v1/fits/{fit_id}/cancel"): "models:write",
    ("DELETE", "/v1/fits/{fit_id}"): "models:write",
    ("GET", "/v1/parameter-sets"): "models:read",
    ("POST", "/v1/parameter-sets"): "models:write",
    ("POST", "/v1/parameter-sets/tissue-tables"): "models:write",
    ("GET", "/v1/parameter-sets/resolve"): "models:read",
    ("GET", "/v1/parameter-sets/by-name/{name}/versions"): "models:read",
    ("GET", "/v1/parameter-sets/by-name/{name}/versions/{version}"): "models:read",
    ("GET", "/v1/parameter-sets/{pset_id}"): "models:read",
    ("PUT", "/v1/parameter-sets/{pset_id}"): "models:write",
    ("PATCH", "/v1/parameter-sets/{pset_id}"): "models:write",
    ("DELETE", "/v1/parameter-sets/{pset_id}"): "models:write",
    ("POST", "/v1/parameter-sets/{pset_id}/deprecate"): "models:write",
    ("GET", "/v1/aliases"): "models:read",
    ("GET", "/v1/aliases/{alias}"): "models:read",
    ("PUT", "/v1/aliases/{alias}"): "models:write",
}

UNKNOWN = {
    "plan_id": "pln_" + "0" * 24,
    "anatomy_id": "ana_" + "0" * 24,
    "dataset_id": "dst_" + "0" * 24,
    "fit_id": "fit_" + "0" * 24,
    "pset_id": "pst_" + "0" * 24,
    "structure": "nothing",
    "name": "nothing",
    "version": "1",
    "index": "0",
    "alias": "nothing",
}


def _stl(mesh: trimesh.Trimesh) -> bytes:
    buf = io.BytesIO()
    mesh.export(buf, file_type="stl")
    return buf.getvalue()


def _dataset() -> dict[str, Any]:
    runs = simulate_dataset(SynthConfig(n_runs=3, seed=2, model=get_preset("force-single")))
    return DatasetIn(name="runs", runs=[run_from_domain(r) for r in runs]).model_dump(
        mode="json", exclude_none=True
    )


@dataclass
class Stack:
    redis_url: str
    urls: dict[str, str]
    routes: dict[str, list[tuple[str, str]]]
    """service -> [(METHOD, path template)] from its OpenAPI document."""
    a_ids: dict[str, str] = field(default_factory=dict)
    a_key: str = ""
    a_admin: str = ""
    t0: float = 0.0

    def service_of(self, path: str) -> str:
        for svc, routes in self.routes.items():
            if any(p == path for _, p in routes):
                return svc
        raise KeyError(path)


def _fill(template: str, ids: dict[str, str]) -> str:
    out = template
    for name, value in ids.items():
        out = out.replace("{" + name + "}", value)
    assert "{" not in out, out
    return out


@pytest.fixture(scope="module")
def stack(
    tmp_path_factory: pytest.TempPathFactory,
    start_api: Callable[..., Any],
    start_worker: Callable[..., Any],
) -> Iterator[Stack]:
    server = EmbeddedRedis(tmp_path_factory.mktemp("security-redis"))
    server.start()
    env = {"REDIS_URL": server.url}
    planning = start_api("api.planning_app:create_app", env=env)
    fitting = start_api("api.fitting_app:create_app", env=env)
    worker = start_worker(queues=("planning",), env=env)
    urls = {"planning": planning.url, "fitting": fitting.url}
    routes = {}
    for svc, url in urls.items():
        doc = httpx.get(url + "/openapi.json").json()
        routes[svc] = [(m.upper(), p) for p, ops in doc["paths"].items() for m in ops]
        assert not set(UNDOCUMENTED.get(svc, [])) & set(routes[svc])
        routes[svc] += UNDOCUMENTED.get(svc, [])
    st = Stack(server.url, urls, routes, t0=time.time())
    st.a_key = make_key(server.url, "hospital-a", ALL)
    st.a_admin = make_key(server.url, "hospital-a", "admin")
    a = bearer(st.a_key)
    with httpx.Client(base_url=planning.url, timeout=30) as p:
        box = trimesh.creation.box(extents=(8, 8, 8))
        box.apply_translation((42, 22, 30))
        r = p.post(
            "/v1/anatomies",
            files=[("files", ("box.stl", _stl(box), "application/octet-stream"))],
            data={"roles": ["obstacle"], "structures": ["vessel"]},
            headers=a,
        )
        assert r.status_code == 201, r.text
        st.a_ids["anatomy_id"] = r.json()["id"]
        st.a_ids["structure"] = "vessel"
        r = p.post("/v1/plans", json=sphere_scene("length", time_limit_s=1.0), headers=a)
        assert r.status_code == 202, r.text
        st.a_ids["plan_id"] = plan_id = r.json()["id"]
        wait_for(
            lambda: p.get(f"/v1/plans/{plan_id}", headers=a).json()["status"] == "succeeded",
            30,
            "tenant A's plan to succeed",
        )
    with httpx.Client(base_url=fitting.url, timeout=30) as f:
        r = f.post("/v1/datasets", json=_dataset(), headers=a)
        assert r.status_code == 201, r.text
        st.a_ids["dataset_id"] = r.json()["id"]
        pm = get_preset("force-single")
        params = {
            k: getattr(pm, k)
            for k in (
                "pierce_force_rot_mN",
                "pierce_force_norot_mN",
                "mu_rot",
                "mu_norot",
                "f_c_rot_mN_per_mm",
                "f_c_norot_mN_per_mm",
            )
        }
        r = f.post(
            "/v1/parameter-sets",
            json={"name": "liver-a", "parameters": {"kind": "single", **params}},
            headers=a,
        )
        assert r.status_code == 201, r.text
        st.a_ids["pset_id"] = r.json()["id"]
        st.a_ids["name"] = "liver-a"
        st.a_ids["version"] = "1"
        st.a_ids["index"] = "0"
        r = f.put(
            "/v1/aliases/ward-a",
            json={"target": st.a_ids["pset_id"]},
            headers={**a, "If-None-Match": "*"},
        )
        assert r.status_code in (200, 201), r.text
        st.a_ids["alias"] = "ward-a"
        r = f.post(
            "/v1/fits",
            json={
                "dataset_id": st.a_ids["dataset_id"],
                "method": "force-single",
                "parameter_set_name": "fit-a",
                "time_limit_s": 30,
            },
            headers=a,
        )
        assert r.status_code == 202, r.text  # stays queued: no fitting worker here
        st.a_ids["fit_id"] = r.json()["id"]
    yield st
    worker.stop()
    planning.stop()
    fitting.stop()
    server.stop()


def _all_routes(stack: Stack) -> list[tuple[str, str, str]]:
    return [(svc, m, p) for svc, rs in stack.routes.items() for m, p in rs]


def _call(
    stack: Stack, svc: str, method: str, path: str, headers: dict[str, str], **kw: Any
) -> httpx.Response:
    with httpx.Client(base_url=stack.urls[svc], timeout=30) as c:
        return c.request(method, path, headers=headers, **kw)


# ------------------------------------------------------------------------- authentication


def test_route_table_is_complete(stack: Stack) -> None:
    """Every documented route is either public (listed, with a reason) or has an expected
    scope; the audit trail is served by both services."""
    found = {(m, p) for _, m, p in _all_routes(stack)}
    assert found - PUBLIC == set(EXPECTED_SCOPE), {
        "missing from EXPECTED_SCOPE": found - PUBLIC - set(EXPECTED_SCOPE),
        "gone": set(EXPECTED_SCOPE) - found,
    }
    for svc in ("planning", "fitting"):
        assert ("GET", "/v1/audit") in stack.routes[svc]


def test_every_route_but_the_probes_needs_a_valid_key(stack: Stack) -> None:
    revoked = make_key(stack.redis_url, "hospital-a", ALL)
    env = {**os.environ, "REDIS_URL": stack.redis_url}
    cli = [sys.executable, "-m", "services.cli.main", "keys", "revoke", revoked]
    subprocess.run(cli, env=env, cwd=REPO, check=True, capture_output=True, timeout=60)
    bad_headers: dict[str, dict[str, str]] = {
        "no key": {},
        "bearer without key": {"Authorization": "Bearer"},
        "basic scheme": {"Authorization": "Basic " + stack.a_key},
        "malformed key": {"Authorization": "Bearer cap_nothing"},
        "wrong secret": {"Authorization": "Bearer " + stack.a_key[:-6] + "AAAAAA"},
        "revoked key": bearer(revoked),
    }
    for svc, method, template in _all_routes(stack):
        if (method, template) in PUBLIC:
            continue
        path = _fill(template, {**UNKNOWN, **stack.a_ids})  # real IDs: auth comes first
        for why, headers in bad_headers.items():
            r = _call(stack, svc, method, path, headers, json={})
            assert_problem(r, 401, "unauthorized")
            assert r.headers["www-authenticate"].startswith("Bearer"), (why, method, path)
    # the public ones really answer without a key, and carry no tenant data
    for svc, method, template in _all_routes(stack):
        if (method, template) in PUBLIC:
            r = _call(stack, svc, method, _fill(template, stack.a_ids | UNKNOWN), {})
            assert r.status_code in (200, 503), (template, r.status_code)
            assert "hospital-a" not in r.text and stack.a_ids["anatomy_id"] not in r.text


def test_each_route_demands_its_scope(stack: Stack) -> None:
    keys = {s: make_key(stack.redis_url, "hospital-s", s) for s in SCOPES}
    others = {
        s: make_key(
            stack.redis_url, "hospital-s", ",".join(x for x in SCOPES if x not in (s, "admin"))
        )
        for s in SCOPES
    }
    admin = bearer(keys["admin"])
    for svc, method, template in _all_routes(stack):
        if (method, template) in PUBLIC:
            continue
        scope = EXPECTED_SCOPE[(method, template)]
        path = _fill(template, UNKNOWN)  # this tenant owns nothing: no side effects
        r = _call(stack, svc, method, path, bearer(others[scope]), json={})
        body = assert_problem(r, 403, "forbidden")
        assert scope in body["detail"], body
        for headers in (bearer(keys[scope]), admin):
            r = _call(stack, svc, method, path, headers, json={})
            assert r.status_code not in (401, 403), (method, template, r.status_code, r.text)


# ------------------------------------------------------------------------------- tenants


def test_another_tenants_resources_are_not_found(stack: Stack) -> None:
    a = bearer(stack.a_key)
    b = bearer(make_key(stack.redis_url, "hospital-b", ALL + ",admin"))
    by_resource = {
        "plan_id": [
            ("GET", "/v1/plans/{plan_id}"),
            ("GET", "/v1/plans/{plan_id}/solutions"),
            ("GET", "/v1/plans/{plan_id}/solutions/best"),
            ("GET", "/v1/plans/{plan_id}/events"),
            ("GET", "/v1/plans/{plan_id}/scene"),
            ("POST", "/v1/plans/{plan_id}/cancel"),
            ("DELETE", "/v1/plans/{plan_id}"),
        ],
        "anatomy_id": [
            ("GET", "/v1/anatomies/{anatomy_id}"),
            ("GET", "/v1/anatomies/{anatomy_id}/meshes/{structure}"),
            ("DELETE", "/v1/anatomies/{anatomy_id}"),
        ],
        "dataset_id": [
            ("GET", "/v1/datasets/{dataset_id}"),
            ("GET", "/v1/datasets/{dataset_id}/content"),
            ("DELETE", "/v1/datasets/{dataset_id}"),
        ],
        "fit_id": [
            ("GET", "/v1/fits/{fit_id}"),
            ("POST", "/v1/fits/{fit_id}/cancel"),
            ("DELETE", "/v1/fits/{fit_id}"),
        ],
        "pset_id": [
            ("GET", "/v1/parameter-sets/{pset_id}"),
            ("POST", "/v1/parameter-sets/{pset_id}/deprecate"),
        ],
        "name": [("GET", "/v1/parameter-sets/by-name/{name}/versions/{version}")],
        "alias": [("GET", "/v1/aliases/{alias}")],
    }
    for resource, routes in by_resource.items():
        for method, template in routes:
            svc = stack.service_of(template)
            theirs = _fill(template, stack.a_ids)
            nowhere = _fill(template, {**stack.a_ids, resource: UNKNOWN[resource]})
            r = _call(stack, svc, method, theirs, b)
            body = assert_problem(r, 404, "not-found")
            # indistinguishable from an ID that exists nowhere: no existence oracle
            r0 = _call(stack, svc, method, nowhere, b)
            body0 = assert_problem(r0, 404, "not-found")
            assert body["detail"].replace(stack.a_ids[resource], "X") == body0["detail"].replace(
                UNKNOWN[resource], "X"
            ), (body, body0)
        # ... while the owner still reads it (B's attempts changed nothing)
        if resource != "name":
            method, template = next((m, t) for m, t in routes if m == "GET")
            r = _call(stack, stack.service_of(template), "GET", _fill(template, stack.a_ids), a)
            assert r.status_code == 200, (template, r.text)

    # listings never show the other tenant's objects
    for svc, path in [
        ("planning", "/v1/plans"),
        ("planning", "/v1/anatomies"),
        ("fitting", "/v1/datasets"),
        ("fitting", "/v1/fits"),
        ("fitting", "/v1/parameter-sets"),
        ("fitting", "/v1/aliases"),
        ("fitting", "/v1/parameter-sets/by-name/liver-a/versions"),
    ]:
        r = _call(stack, svc, "GET", path, b)
        assert r.status_code == 200, r.text
        for ident in stack.a_ids.values():
            if ident.startswith(("pln_", "ana_", "dst_", "fit_", "pst_")) or ident in (
                "liver-a",
                "ward-a",
            ):
                assert ident not in r.text, (path, ident)

    # another tenant's IDs and names cannot be used as references either
    scene = sphere_scene("force", time_limit_s=1, anatomy_id=stack.a_ids["anatomy_id"])
    r = _call(stack, "planning", "POST", "/v1/plans", b, json=scene)
    assert_problem(r, 422, "anatomy-not-usable")
    for ref in (stack.a_ids["pset_id"], "liver-a", "liver-a/1", "ward-a"):
        r = _call(
            stack,
            "planning",
            "POST",
            "/v1/plans",
            b,
            json=sphere_scene("force", time_limit_s=1, parameter_set=ref),
        )
        assert_problem(r, 422, "parameter-set-not-usable")
        r = _call(stack, "fitting", "GET", "/v1/parameter-sets/resolve", b, params={"ref": ref})
        assert_problem(r, 404, "not-found")
    move = {**b, "If-Match": f'"{stack.a_ids["pset_id"]}"'}
    r = _call(
        stack, "fitting", "PUT", "/v1/aliases/ward-a", move, json={"target": "force-single/1"}
    )
    assert 400 <= r.status_code < 500
    r = _call(stack, "fitting", "GET", "/v1/aliases/ward-a", a)
    assert r.json()["target_id"] == stack.a_ids["pset_id"]  # A's alias did not move


def test_literature_presets_are_shared_fitted_sets_are_not(stack: Stack) -> None:
    a = bearer(stack.a_key)
    b = bearer(make_key(stack.redis_url, "hospital-b", ALL))
    refs_a = {
        p["ref"]: p["id"]
        for p in _call(stack, "fitting", "GET", "/v1/parameter-sets", a).json()["items"]
        if p["scope"] == "literature"
    }
    refs_b = {
        p["ref"]: p["id"]
        for p in _call(stack, "fitting", "GET", "/v1/parameter-sets", b).json()["items"]
        if p["scope"] == "literature"
    }
    want = {"force-single/1", "force-double/1", "shear-single/1", "shear-double/1"}
    assert want <= set(refs_a) and refs_a == refs_b  # the same shared versions
    r = _call(stack, "fitting", "GET", f"/v1/parameter-sets/{refs_a['shear-double/1']}", b)
    assert r.status_code == 200 and r.json()["scope"] == "literature"
    # B may plan with a preset, by name/version and by ID
    for ref in ("shear-double/1", refs_a["force-single/1"]):
        body = sphere_scene("force", time_limit_s=0.5, parameter_set=ref)
        r = _call(stack, "planning", "POST", "/v1/plans", b, json=body)
        assert r.status_code == 202, r.text
        assert r.json()["parameter_set"]["scope"] == "shared"
    # presets cannot be changed by a tenant
    r = _call(
        stack,
        "fitting",
        "POST",
        f"/v1/parameter-sets/{refs_a['force-single/1']}/deprecate",
        b,
        json={},
    )
    assert 400 <= r.status_code < 500
    r = _call(stack, "fitting", "GET", f"/v1/parameter-sets/{refs_a['force-single/1']}", a)
    assert r.json()["deprecated"] is False


# --------------------------------------------------------------------------------- audit


def test_audit_trail_records_every_write_for_admin(stack: Stack) -> None:
    a = bearer(stack.a_key)
    env = {**os.environ, "REDIS_URL": stack.redis_url}
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "services.cli.main",
            "keys",
            "create",
            "--tenant",
            "hospital-a",
            "--scopes",
            "plans:read",
        ],
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    cli_key_id = out.stdout.strip().split("_")[1] + "_" + out.stdout.strip().split("_")[2]
    # more writes: cancel a running plan, deprecate, delete an anatomy, cancel the fit
    r = _call(stack, "planning", "POST", "/v1/plans", a, json=sphere_scene("length", 20))
    plan2 = r.json()["id"]
    assert _call(stack, "planning", "POST", f"/v1/plans/{plan2}/cancel", a).status_code == 202
    r = _call(stack, "fitting", "POST", f"/v1/fits/{stack.a_ids['fit_id']}/cancel", a)
    assert r.status_code == 200, r.text
    t1 = time.time()

    def entries(svc: str, headers: dict[str, str]) -> list[dict[str, Any]]:
        items: list[dict[str, Any]] = []
        after = None
        while True:
            params = {"limit": 50} | ({"after": after} if after else {})
            r = _call(stack, svc, "GET", "/v1/audit", headers, params=params)
            assert r.status_code == 200, r.text
            items += r.json()["items"]
            after = r.json()["next_cursor"]
            if not after:
                return items

    admin = bearer(stack.a_admin)
    trail = entries("planning", admin)
    assert trail == entries("fitting", admin)  # one trail, served by both
    got = {(e["action"], e["resource"].split("->")[0]) for e in trail}
    ids = stack.a_ids
    for expected in [
        ("anatomy.create", ids["anatomy_id"]),
        ("plan.create", ids["plan_id"]),
        ("plan.create", plan2),
        ("plan.cancel", plan2),
        ("dataset.create", ids["dataset_id"]),
        ("parameter_set.create", ids["pset_id"]),
        ("alias.move", "ward-a"),
        ("fit.create", ids["fit_id"]),
        ("fit.cancel", ids["fit_id"]),
        ("apikey.create", cli_key_id),
    ]:
        assert expected in got, (expected, sorted(got))
    key_a = stack.a_key.split("_")[1] + "_" + stack.a_key.split("_")[2]
    for e in trail:
        assert e["tenant"] == "hospital-a"
        assert stack.t0 - 1 <= e["time"] <= t1 + 1
        assert e["actor"] in (key_a, "cli"), e
    # only admin reads it, and only its own tenant's entries
    r = _call(stack, "planning", "GET", "/v1/audit", a)
    assert_problem(r, 403, "forbidden")
    b_admin = bearer(make_key(stack.redis_url, "hospital-b", "admin"))
    for e in entries("planning", b_admin):
        assert e["tenant"] == "hospital-b"
    # refused writes leave no entry
    before = len(trail)
    r = _call(stack, "planning", "POST", "/v1/plans", a, json={"objective": "speed"})
    assert r.status_code == 422
    assert len(entries("planning", admin)) == before


# ----------------------------------------------------------------------------------- CLI


def test_keys_cli_creates_hashed_keys_and_revokes_them(stack: Stack) -> None:
    env = {**os.environ, "REDIS_URL": stack.redis_url}
    cmd = [sys.executable, "-m", "services.cli.main", "keys"]
    out = subprocess.run(
        [*cmd, "create", "--tenant", "hospital-c", "--scopes", "plans:read,models:read"],
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert len(lines) == 1 and lines[0].startswith("cap_key_"), out.stdout  # only the key
    token = lines[0]
    key_id = "_".join(token.split("_")[1:3])
    secret = token.split("_", 3)[3]
    # hashed at rest: the secret appears nowhere in Redis
    client = redis.Redis.from_url(stack.redis_url, decode_responses=True)
    stored = client.hgetall(get_keys().api_key(key_id))
    assert stored["tenant"] == "hospital-c" and stored["scopes"] == "models:read,plans:read"
    client.close()
    raw = redis.Redis.from_url(stack.redis_url)
    for k in raw.scan_iter(count=1000):
        kind = raw.type(k)
        values = raw.hvals(k) if kind == b"hash" else [raw.get(k)] if kind == b"string" else []
        assert all(secret.encode() not in v for v in values if v), k
    raw.close()
    h = bearer(token)
    assert _call(stack, "planning", "GET", "/v1/plans", h).status_code == 200
    assert _call(stack, "fitting", "GET", "/v1/parameter-sets", h).status_code == 200
    assert_problem(_call(stack, "planning", "POST", "/v1/plans", h, json={}), 403, "forbidden")
    listed = subprocess.run(
        [*cmd, "list", "--tenant", "hospital-c"],
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout
    assert key_id in listed and secret not in listed
    out = subprocess.run(
        [*cmd, "revoke", key_id], env=env, cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0 and out.stdout == "", out
    assert_problem(_call(stack, "planning", "GET", "/v1/plans", h), 401, "unauthorized")
    assert_problem(_call(stack, "fitting", "GET", "/v1/parameter-sets", h), 401, "unauthorized")
    # mistakes: one line on stderr, non-zero exit, nothing created
    n_keys = len(redis.Redis.from_url(stack.redis_url).zrange(get_keys().api_key_index(), 0, -1))
    # (in-process: the same command code, without paying an interpreter start per case)
    from typer.testing import CliRunner

    from services.cli.main import app

    runner = CliRunner()
    for args, code in [
        (["create", "--tenant", "hospital-c", "--scopes", "plans:read,root"], 2),
        (["create", "--tenant", "Hospital C!", "--scopes", "plans:read"], 2),
        (["create", "--tenant", "hospital-c"], 2),
        (["revoke", "key_" + "0" * 24], 1),
        (["revoke", "not-a-key"], 2),
    ]:
        res = runner.invoke(app, ["keys", *args], env={"REDIS_URL": stack.redis_url})
        assert res.exit_code == code, (args, res.output)
        assert res.stdout == "" and len(res.stderr.strip().splitlines()) == 1, (args, res.output)
    get_settings.cache_clear()  # the command read this test's REDIS_URL into the cache
    no_redis = {k: v for k, v in env.items() if k not in ("REDIS_URL", "CAPSTAN_REDIS_URL")}
    out = subprocess.run(
        [*cmd, "create", "--tenant", "x", "--scopes", "admin"],
        env=no_redis,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and "REDIS_URL" in out.stderr
    assert (
        len(redis.Redis.from_url(stack.redis_url).zrange(get_keys().api_key_index(), 0, -1))
        == n_keys
    )
