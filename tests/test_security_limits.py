"""Configured limits, enforced by real uvicorn processes: body cap (413, declared or chunked),
triangles per anatomy, time limit per job (planning and fitting), queued jobs per tenant, and
the per-key rate limit (429 + Retry-After), the per-client limit of failed authentications
(which never locks out the holder of a key). All set through CAPSTAN_* environment variables.

No worker runs on this module's private Redis, so submitted jobs stay queued (that is what
the queued-jobs cap counts).
"""

from __future__ import annotations

import io
import secrets
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import httpx
import pytest
import redis
import trimesh

from schemas.fitting import DatasetIn, run_from_domain
from services.fitting.synthetic import SynthConfig, simulate_dataset
from services.forcemodel.presets import get_preset
from services.stores.embedded import EmbeddedRedis
from services.stores.keys import RedisKeys
from tests.badinput.support import (
    assert_problem,
    bearer,
    diff_snapshots,
    keyspace_snapshot,
    make_key,
    sphere_scene,
)

pytestmark = pytest.mark.slow

LIMITS = {
    "CAPSTAN_MAX_BODY_BYTES": "200000",
    "CAPSTAN_MAX_TRIANGLES_PER_ANATOMY": "100",
    "CAPSTAN_MAX_TIME_LIMIT_S": "5",
    "CAPSTAN_FITTING_MAX_TIME_S": "20",
    "CAPSTAN_MAX_QUEUED_JOBS_PER_TENANT": "2",
    "CAPSTAN_RATE_LIMIT_PER_MINUTE": "30",
    "CAPSTAN_AUTH_FAILURES_PER_MINUTE": "20",
}
IGNORE = ("capstan:rate:*",)


@dataclass
class Limited:
    redis_url: str
    planning: str
    fitting: str

    def key(self, tenant: str) -> dict[str, str]:
        return bearer(make_key(self.redis_url, tenant))


@pytest.fixture(scope="module")
def limited(
    tmp_path_factory: pytest.TempPathFactory, start_api: Callable[..., Any]
) -> Iterator[Limited]:
    server = EmbeddedRedis(tmp_path_factory.mktemp("limits-redis"))
    server.start()
    env = {"REDIS_URL": server.url, **LIMITS}
    planning = start_api("api.planning_app:create_app", env=env)
    fitting = start_api("api.fitting_app:create_app", env=env)
    yield Limited(server.url, planning.url, fitting.url)
    planning.stop()
    fitting.stop()
    server.stop()


def _stl(subdivisions: int, center: tuple[float, float, float] = (0, 0, 0)) -> bytes:
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=3.0)
    m.apply_translation(center)
    buf = io.BytesIO()
    m.export(buf, file_type="stl")
    return buf.getvalue()


def _upload(c: httpx.Client, auth: dict[str, str], files: list[tuple[str, bytes]]) -> Any:
    return c.post(
        "/v1/anatomies",
        files=[("files", (n, d, "application/octet-stream")) for n, d in files],
        data={"roles": ["obstacle"] * len(files), "structures": [n for n, _ in files]},
        headers=auth,
    )


def test_body_cap_413_declared_and_chunked(limited: Limited) -> None:
    auth = limited.key("body")
    big = b"solid big\n" + b"x" * 300_000
    before = keyspace_snapshot(limited.redis_url, IGNORE)
    with httpx.Client(base_url=limited.planning, timeout=30) as c:
        r = _upload(c, auth, [("big.stl", big)])
        body = assert_problem(r, 413, "payload-too-large")
        assert "200000" in body["detail"] and "CAPSTAN_MAX_BODY_BYTES" in body["detail"]

        def chunks() -> Iterator[bytes]:  # no Content-Length: Transfer-Encoding chunked
            for _ in range(40):
                yield b'{"pad": "' + b"y" * 10_000 + b'"}'

        try:
            r = c.post(
                "/v1/plans", content=chunks(), headers={**auth, "Content-Type": "application/json"}
            )
            assert_problem(r, 413, "payload-too-large")
        except httpx.TransportError:
            # the server may close while the client is still sending; what matters is that
            # nothing was accepted (checked below) - tests/test_badinput_corpus.py reads the
            # 413 of a chunked upload on a raw socket
            pass
    with httpx.Client(base_url=limited.fitting, timeout=30) as c:
        r = c.post(
            "/v1/datasets",
            content=b"[" + b"1," * 150_000 + b"1]",
            headers={**auth, "Content-Type": "application/json"},
        )
        assert_problem(r, 413, "payload-too-large")
    assert diff_snapshots(before, keyspace_snapshot(limited.redis_url, IGNORE)) == []
    with httpx.Client(base_url=limited.planning, timeout=30) as c:  # a normal upload passes
        r = _upload(c, auth, [("ok.stl", _stl(1))])
        assert r.status_code == 201, r.text


def test_triangle_cap_per_anatomy(limited: Limited) -> None:
    auth = limited.key("triangles")
    with httpx.Client(base_url=limited.planning, timeout=30) as c:
        r = _upload(c, auth, [("a.stl", _stl(1))])  # 80 triangles <= 100
        assert r.status_code == 201 and r.json()["triangle_count"] == 80, r.text
        before = keyspace_snapshot(limited.redis_url, IGNORE)
        r = _upload(c, auth, [("b.stl", _stl(2))])  # 320 triangles in one file
        body = assert_problem(r, 422, "limit-exceeded")
        assert "CAPSTAN_MAX_TRIANGLES_PER_ANATOMY" in body["detail"] and "100" in body["detail"]
        r = _upload(c, auth, [("c.stl", _stl(1)), ("d.stl", _stl(1, (20, 0, 0)))])  # 80 + 80
        body = assert_problem(r, 422, "limit-exceeded")
        assert body["errors"][0]["field"] == "body.files[1]"
        assert diff_snapshots(before, keyspace_snapshot(limited.redis_url, IGNORE)) == []


def test_time_limit_caps(limited: Limited) -> None:
    auth = limited.key("timecap")
    with httpx.Client(base_url=limited.planning, timeout=30) as c:
        before = keyspace_snapshot(limited.redis_url, IGNORE)
        r = c.post("/v1/plans", json=sphere_scene("length", time_limit_s=5.5), headers=auth)
        body = assert_problem(r, 422, "limit-exceeded")
        assert body["errors"][0]["field"] == "body.time_limit_s"
        assert "CAPSTAN_MAX_TIME_LIMIT_S" in body["detail"] and "5 s" in body["detail"]
        assert diff_snapshots(before, keyspace_snapshot(limited.redis_url, IGNORE)) == []
        r = c.post("/v1/plans", json=sphere_scene("length", time_limit_s=5.0), headers=auth)
        assert r.status_code == 202, r.text
    runs = simulate_dataset(SynthConfig(n_runs=3, seed=1, model=get_preset("force-single")))
    ds = DatasetIn(name="d", runs=[run_from_domain(x) for x in runs]).model_dump(
        mode="json", exclude_none=True
    )
    with httpx.Client(base_url=limited.fitting, timeout=30) as c:
        dataset_id = c.post("/v1/datasets", json=ds, headers=auth).json()["id"]
        fit = {"dataset_id": dataset_id, "method": "force-single", "parameter_set_name": "f"}
        r = c.post("/v1/fits", json={**fit, "time_limit_s": 21}, headers=auth)
        body = assert_problem(r, 422, "limit-exceeded")
        assert "CAPSTAN_FITTING_MAX_TIME_S" in body["detail"]


def test_queued_jobs_cap_per_tenant(limited: Limited) -> None:
    auth = limited.key("queue-a")
    other = limited.key("queue-b")
    with httpx.Client(base_url=limited.planning, timeout=30) as c:
        ids = []
        for seed in (1, 2):
            r = c.post("/v1/plans", json=sphere_scene("length", 1, seed=seed), headers=auth)
            assert r.status_code == 202, r.text
            ids.append(r.json()["id"])
        before = keyspace_snapshot(limited.redis_url, IGNORE)
        r = c.post("/v1/plans", json=sphere_scene("length", 1, seed=3), headers=auth)
        body = assert_problem(r, 429, "too-many-jobs")
        assert "CAPSTAN_MAX_QUEUED_JOBS_PER_TENANT" in body["detail"]
        assert int(r.headers["retry-after"]) >= 1
        assert diff_snapshots(before, keyspace_snapshot(limited.redis_url, IGNORE)) == []
        # per tenant: another hospital is not blocked
        r = c.post("/v1/plans", json=sphere_scene("length", 1, seed=3), headers=other)
        assert r.status_code == 202, r.text
        # a finished (cancelled) job frees its slot
        assert c.post(f"/v1/plans/{ids[0]}/cancel", headers=auth).status_code == 202
        r = c.post("/v1/plans", json=sphere_scene("length", 1, seed=3), headers=auth)
        assert r.status_code == 202, r.text
        listed = c.get("/v1/plans", headers=auth).json()["items"]
        assert len(listed) == 3  # the refused submission was never stored


def test_rate_limit_per_key_429_with_retry_after(limited: Limited) -> None:
    limit = int(LIMITS["CAPSTAN_RATE_LIMIT_PER_MINUTE"])
    if time.time() % 60 > 50:  # keep the burst inside one fixed one-minute window
        time.sleep(61 - time.time() % 60)
    k1 = limited.key("rate")
    k2 = limited.key("rate")  # same tenant, another key: its own budget
    with (
        httpx.Client(base_url=limited.planning, timeout=30) as p,
        httpx.Client(base_url=limited.fitting, timeout=30) as f,
    ):
        # one budget per key across both services
        codes = [p.get("/v1/plans", headers=k1).status_code for _ in range(limit // 2)]
        codes += [
            f.get("/v1/parameter-sets", headers=k1).status_code for _ in range(limit - limit // 2)
        ]
        assert codes == [200] * limit
        for client, path in ((p, "/v1/plans"), (f, "/v1/parameter-sets")):
            r = client.get(path, headers=k1)
            body = assert_problem(r, 429, "rate-limited")
            assert str(limit) in body["detail"]
            retry = int(r.headers["retry-after"])
            assert 1 <= retry <= 60
            assert abs(retry - (60 - time.time() % 60)) <= 2  # until the window ends
        assert p.get("/v1/plans", headers=k2).status_code == 200
        assert p.get("/healthz").status_code == 200  # probes are never limited


def test_wrong_secrets_for_a_key_id_never_lock_its_holder_out(limited: Limited) -> None:
    """Key IDs are public (audit actor, `keys list`): a flood of wrong secrets under a victim's
    key ID is limited per client (429 after CAPSTAN_AUTH_FAILURES_PER_MINUTE), spends none of
    the victim's budget, and adds no Redis keys however many key IDs it tries."""
    rate = int(LIMITS["CAPSTAN_RATE_LIMIT_PER_MINUTE"])
    fail = int(LIMITS["CAPSTAN_AUTH_FAILURES_PER_MINUTE"])
    if time.time() % 60 > 40:  # keep the burst inside one fixed one-minute window
        time.sleep(61 - time.time() % 60)
    victim = make_key(limited.redis_url, "lockout")
    key_id = victim.split("_", 3)[1] + "_" + victim.split("_", 3)[2]
    wrong = bearer(f"cap_{key_id}_{'A' * 43}")
    client = redis.Redis.from_url(limited.redis_url, decode_responses=True)
    window = int(time.time() // 60)
    already = int(client.hget(RedisKeys("capstan").auth_failures(window), "127.0.0.1") or 0)
    keys_before = client.dbsize()
    with (
        httpx.Client(base_url=limited.planning, timeout=30) as p,
        httpx.Client(base_url=limited.fitting, timeout=30) as f,
    ):
        codes = [p.get("/v1/plans", headers=wrong).status_code for _ in range(2 * rate)]
        codes += [f.get("/v1/parameter-sets", headers=wrong).status_code for _ in range(rate)]
        allowed = max(0, fail - already)
        assert codes == [401] * allowed + [429] * (3 * rate - allowed), codes
        body = assert_problem(p.get("/v1/plans", headers=wrong), 429, "rate-limited")
        assert "failed authentications" in body["detail"]
        assert 1 <= int(p.get("/v1/plans", headers=wrong).headers["retry-after"]) <= 60
        # fresh key IDs, unknown secrets, no header at all: refused, and no key per request
        for _ in range(50):
            other = bearer(f"cap_key_{secrets.token_hex(12)}_{'B' * 43}")
            assert p.get("/v1/plans", headers=other).status_code == 429
        assert p.get("/v1/plans").status_code == 429
        assert client.dbsize() <= keys_before + 1  # this minute's failure counter at most
        # the victim, from the same address, still has its whole budget
        assert [p.get("/v1/plans", headers=bearer(victim)).status_code for _ in range(rate)] == [
            200
        ] * rate
        body = assert_problem(p.get("/v1/plans", headers=bearer(victim)), 429, "rate-limited")
        assert "for this API key" in body["detail"]
    client.close()
