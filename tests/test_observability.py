"""Metrics and probes against real processes: uvicorn APIs, a Celery worker, a private Redis.

The Redis is private to this module, so no worker of another test answers its queues (the
readiness probe is checked with no worker at all) and stopping it disturbs nobody.
"""

from __future__ import annotations

import io
import json
import re
import socket
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import redis
import trimesh
import yaml
from prometheus_client.parser import text_string_to_metric_families

from schemas.fitting import DatasetIn, run_from_domain
from services.fitting.synthetic import SynthConfig, simulate_dataset
from services.forcemodel.presets import get_preset
from services.stores.embedded import EmbeddedRedis
from tests.badinput.support import assert_problem, bearer, make_key, sphere_scene, wait_for

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
DASHBOARD = REPO / "deploy" / "grafana" / "capstan-dashboard.json"
SCRAPE_CONFIG = REPO / "deploy" / "prometheus" / "prometheus.yml"
PLAN_ID = "pln_" + "ab" * 12


def _dataset() -> dict[str, Any]:
    runs = simulate_dataset(SynthConfig(n_runs=6, seed=2, model=get_preset("force-single")))
    return DatasetIn(name="runs", runs=[run_from_domain(r) for r in runs]).model_dump(
        mode="json", exclude_none=True
    )


@pytest.fixture(scope="module")
def private_redis(tmp_path_factory: pytest.TempPathFactory) -> Iterator[EmbeddedRedis]:
    server = EmbeddedRedis(tmp_path_factory.mktemp("observability-redis"))
    server.start()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def apis(start_api: Callable[..., Any], private_redis: EmbeddedRedis) -> dict[str, str]:
    env = {"REDIS_URL": private_redis.url}
    return {
        "planning": start_api("api.planning_app:create_app", env=env).url,
        "fitting": start_api("api.fitting_app:create_app", env=env).url,
    }


def _samples(text: str) -> dict[tuple[str, frozenset[tuple[str, str]]], float]:
    return {
        (s.name, frozenset(s.labels.items())): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }


def _value(text: str, name: str, **labels: str) -> float:
    return _samples(text).get((name, frozenset(labels.items())), 0.0)


def _names(text: str) -> set[str]:
    """Every name a PromQL query may use for the exposed families."""
    names: set[str] = set()
    for family in text_string_to_metric_families(text):
        names.add(family.name)
        names.update(s.name for s in family.samples)
        if family.type == "histogram":
            names.update(family.name + sfx for sfx in ("_bucket", "_count", "_sum"))
        if family.type == "counter":
            names.add(family.name + "_total")
    return names


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def test_readyz_needs_a_writable_redis_not_a_worker(
    apis: dict[str, str], private_redis: EmbeddedRedis
) -> None:
    for url in apis.values():
        r = httpx.get(url + "/readyz")
        assert r.status_code == 200, r.text  # no worker runs on this Redis
        assert r.json() == {"status": "ready", "checks": {"redis": "ok"}}
        assert httpx.get(url + "/livez").json() == {"status": "ok"}

    # Reachable but refusing writes (as a replica or a failed AOF write would): not ready.
    client = redis.Redis.from_url(private_redis.url)
    client.config_set("min-replicas-to-write", 1)
    try:
        r = httpx.get(apis["planning"] + "/readyz")
        body = assert_problem(r, 503, "service-unavailable")
        assert "redis refuses writes" in body["detail"], body
    finally:
        client.config_set("min-replicas-to-write", 0)
        client.close()
    assert httpx.get(apis["planning"] + "/readyz").status_code == 200


def test_redis_down_fails_readiness_only(
    apis: dict[str, str], private_redis: EmbeddedRedis
) -> None:
    private_redis.stop()
    try:
        for url in apis.values():
            r = httpx.get(url + "/readyz", timeout=30)
            body = assert_problem(r, 503, "service-unavailable")
            assert body["detail"] == "not ready: redis unreachable", body
            assert body["checks"] == {"redis": "unreachable"}
            assert r.headers["retry-after"] == "2"
            assert httpx.get(url + "/livez").status_code == 200
            assert httpx.get(url + "/healthz").status_code == 200
            scrape = httpx.get(url + "/metrics", timeout=30)
            assert scrape.status_code == 200  # the scrape itself still works
            assert _value(scrape.text, "capstan_redis_up") == 0.0
    finally:
        private_redis.start()
    wait_for(lambda: httpx.get(apis["planning"] + "/readyz").status_code == 200, 30, "ready")


def test_api_metrics_count_requests_by_route_template(
    apis: dict[str, str], private_redis: EmbeddedRedis
) -> None:
    key = make_key(private_redis.url, "obs-tenant", "plans:read")
    url = apis["planning"]
    labels = {"method": "GET", "route": "/v1/plans/{plan_id}", "status": "404"}
    before = httpx.get(url + "/metrics").text
    for _ in range(3):
        assert httpx.get(f"{url}/v1/plans/{PLAN_ID}", headers=bearer(key)).status_code == 404
    assert httpx.get(url + "/no/such/path").status_code == 404
    httpx.request("PROPFIND", f"{url}/v1/plans/{PLAN_ID}", headers=bearer(key))
    text = httpx.get(url + "/metrics").text
    assert _value(text, "capstan_http_requests_total", **labels) == (
        _value(before, "capstan_http_requests_total", **labels) + 3
    )
    assert _value(text, "capstan_http_request_duration_seconds_count", **labels) >= 3
    unmatched = {"method": "GET", "route": "unmatched", "status": "404"}
    assert _value(text, "capstan_http_requests_total", **unmatched) >= 1
    assert PLAN_ID not in text and "/no/such/path" not in text  # templates, never raw paths
    assert 'method="PROPFIND"' not in text and 'method="other"' in text  # chosen by the client
    assert _value(text, "capstan_redis_up") == 1.0
    assert _value(text, "capstan_redis_used_memory_bytes") > 0
    assert ("capstan_queue_depth_messages", frozenset({("queue", "planning")})) in _samples(text)
    fitting = httpx.get(apis["fitting"] + "/metrics").text
    assert ("capstan_queue_depth_messages", frozenset({("queue", "fitting")})) in _samples(fitting)


def test_metrics_can_require_an_admin_key(
    start_api: Callable[..., Any], private_redis: EmbeddedRedis
) -> None:
    api = start_api(
        "api.planning_app:create_app",
        env={"REDIS_URL": private_redis.url, "CAPSTAN_METRICS_REQUIRE_ADMIN": "true"},
    )
    assert_problem(httpx.get(api.url + "/metrics"), 401, "unauthorized")
    reader = make_key(private_redis.url, "obs-tenant", "plans:read")
    assert_problem(httpx.get(api.url + "/metrics", headers=bearer(reader)), 403, "forbidden")
    admin = make_key(private_redis.url, "obs-tenant", "admin")
    r = httpx.get(api.url + "/metrics", headers=bearer(admin))
    assert r.status_code == 200 and "capstan_http_requests_total" in r.text
    assert httpx.get(api.url + "/readyz").status_code == 200  # probes stay keyless
    doc = httpx.get(api.url + "/openapi.json").json()
    assert doc["paths"]["/metrics"]["get"]["security"] == [{"apiKey": []}]


@pytest.fixture(scope="module")
def worker_run(
    apis: dict[str, str], start_worker: Callable[..., Any], private_redis: EmbeddedRedis
) -> dict[str, Any]:
    """A worker with its exporter on; one short plan through it. -> the expositions."""
    port = _free_port()
    proc = start_worker(
        queues=("planning", "fitting"),
        env={
            "REDIS_URL": private_redis.url,
            "CAPSTAN_WORKER_METRICS_PORT": str(port),
            "CAPSTAN_ANATOMY_GRID_NODES": "100000",  # a quick preparation
        },
    )
    key = make_key(
        private_redis.url, "obs-tenant", "plans:read,plans:write,models:read,models:write,admin"
    )
    url = apis["planning"]
    with httpx.Client(base_url=apis["fitting"], timeout=30, headers=bearer(key)) as f:
        ds = f.post("/v1/datasets", json=_dataset())
        assert ds.status_code == 201, ds.text
        fit = {
            "dataset_id": ds.json()["id"],
            "method": "force-single",
            "parameter_set_name": "obs-fit",
            "n_fit_runs": 4,
            "seed": 1,
            "time_limit_s": 60,
        }
        r = f.post("/v1/fits", json=fit)
        assert r.status_code == 202, r.text
        fit_id = r.json()["id"]
    with httpx.Client(base_url=url, timeout=30, headers=bearer(key)) as c:
        box = trimesh.creation.box(extents=(8, 8, 8))
        stl = io.BytesIO()
        box.export(stl, file_type="stl")
        r = c.post(
            "/v1/anatomies",
            files=[("files", ("box.stl", stl.getvalue(), "application/octet-stream"))],
            data={"roles": ["obstacle"], "structures": ["vessel"]},
        )
        assert r.status_code == 201, r.text
        anatomy_id = r.json()["id"]
        r = c.post("/v1/plans", json=sphere_scene("length", time_limit_s=2.0))
        assert r.status_code == 202, r.text
        plan_id = r.json()["id"]
        plan = wait_for(
            lambda: (
                (j := c.get(f"/v1/plans/{plan_id}").json())["status"] not in ("queued", "running")
                and j
            ),
            60,
            "the plan to finish",
        )
        assert plan["status"] == "succeeded" and plan["solution_count"] >= 1, plan
        anatomy = wait_for(
            lambda: (
                (j := c.get(f"/v1/anatomies/{anatomy_id}").json())["status"] != "processing" and j
            ),
            60,
            "the anatomy to be prepared",
        )
        assert anatomy["status"] == "ready", anatomy
        workers = c.get("/v1/admin/workers")
        assert workers.status_code == 200, workers.text
    with httpx.Client(base_url=apis["fitting"], timeout=30, headers=bearer(key)) as f:
        done = wait_for(
            lambda: (
                (j := f.get(f"/v1/fits/{fit_id}").json())["status"] not in ("queued", "running")
                and j
            ),
            120,
            "the fit to finish",
        )
        assert done["status"] == "succeeded", done
    worker_url = f"http://127.0.0.1:{port}/metrics"
    # The duration is observed right after the final status is written.
    wait_for(
        lambda: (
            _value(
                httpx.get(worker_url).text,
                "capstan_plan_duration_seconds_count",
                objective="length",
                status="succeeded",
            )
            >= 1
        ),
        10,
        "the job duration in the worker's metrics",
    )
    wait_for(
        lambda: (
            _value(
                httpx.get(worker_url).text, "capstan_fit_duration_seconds_count", status="succeeded"
            )
            >= 1
        ),
        10,
        "the fit duration in the worker's metrics",
    )
    return {
        "worker": httpx.get(worker_url).text,
        "planning": httpx.get(url + "/metrics").text,
        "fitting": httpx.get(apis["fitting"] + "/metrics").text,
        "workers": workers.text,
        "solutions": str(plan["solution_count"]),
        "proc": proc,
    }


def test_worker_metrics_show_the_job(worker_run: dict[str, Any]) -> None:
    text = worker_run["worker"]
    length = {"objective": "length"}
    assert _value(text, "capstan_plan_duration_seconds_count", **length, status="succeeded") == 1
    assert _value(text, "capstan_plan_duration_seconds_sum", **length, status="succeeded") > 0
    assert _value(text, "capstan_plan_solutions_count", **length) == 1
    assert _value(text, "capstan_plan_solutions_sum", **length) == int(worker_run["solutions"])
    assert _value(text, "capstan_plan_time_to_first_solution_seconds_count", **length) == 1
    assert _value(text, "capstan_lease_renewals_total", kind="plan") >= 1  # a 2 s plan renews
    assert _value(text, "capstan_job_redeliveries_total", kind="plan") == 0
    assert _value(text, "capstan_job_duplicate_deliveries_total", kind="plan") == 0
    assert _value(text, "capstan_job_failures_total", kind="plan", reason="internal_error") == 0
    assert _value(text, "capstan_fit_duration_seconds_count", status="succeeded") == 1
    assert _value(text, "capstan_anatomy_preparation_seconds_count", status="ready") == 1
    assert _value(text, "capstan_anatomy_preparation_seconds_sum", status="ready") > 0
    assert _value(text, "capstan_job_failures_total", kind="fit", reason="fit_failed") == 0


def test_worker_health_is_an_admin_route_and_a_metric(worker_run: dict[str, Any]) -> None:
    report = json.loads(worker_run["workers"])
    assert len(report["workers"]) == 1, report
    assert set(report["workers"][0]["queues"]) == {"planning", "fitting"}
    assert 0 <= report["workers"][0]["last_heartbeat_age_s"] < report["heartbeat_ttl_s"]
    assert {q["name"]: q["workers_alive"] for q in report["queues"]} == {
        "planning": 1,
        "fitting": 1,
    }
    assert _value(worker_run["planning"], "capstan_workers_alive", queue="planning") == 1
    assert _value(worker_run["fitting"], "capstan_workers_alive", queue="fitting") == 1


def test_grafana_dashboard_queries_only_exposed_metrics(worker_run: dict[str, Any]) -> None:
    dashboard = json.loads(DASHBOARD.read_text())
    exprs = [
        t["expr"] for panel in dashboard["panels"] for t in panel.get("targets", ()) if "expr" in t
    ]
    assert len(exprs) >= 10, exprs
    queried = {name for e in exprs for name in re.findall(r"\bcapstan_[a-z_]+", e)}
    exposed = _names(worker_run["worker"]) | _names(worker_run["planning"])
    exposed |= _names(worker_run["fitting"])
    assert queried and queried <= exposed, sorted(queried - exposed)


def test_scrape_config_is_yaml_naming_every_target() -> None:
    config = yaml.safe_load(SCRAPE_CONFIG.read_text())
    jobs = {job["job_name"]: job for job in config["scrape_configs"]}
    assert {"capstan-planning-api", "capstan-fitting-api", "capstan-workers"} <= set(jobs)
    for job in jobs.values():
        assert job.get("metrics_path", "/metrics") == "/metrics"
        targets = [t for sc in job["static_configs"] for t in sc["targets"]]
        assert targets and all(re.fullmatch(r"[\w.-]+:\d+", t) for t in targets), targets


def test_a_second_delivery_under_a_live_lease_counts_as_a_duplicate(
    apis: dict[str, str],
    start_worker: Callable[..., Any],
    private_redis: EmbeddedRedis,
    worker_run: dict[str, Any],
) -> None:
    """Two pool processes: the job's message is sent again while the first process plans it;
    the second process finds the live lease, skips the job and counts a duplicate delivery."""
    from celery import Celery

    worker_run["proc"].stop()  # this worker alone consumes the queue from here on

    from services.stores.keys import RedisKeys
    from worker.tasks_planning import RUN_PLAN

    port = _free_port()
    worker = start_worker(
        queues=("planning",),
        concurrency=2,
        env={"REDIS_URL": private_redis.url, "CAPSTAN_WORKER_METRICS_PORT": str(port)},
    )
    worker_url = f"http://127.0.0.1:{port}/metrics"
    tenant = "obs-duplicates"
    key = make_key(private_redis.url, tenant, "plans:read,plans:write")
    sender = Celery("duplicate-sender", broker=private_redis.url)
    sender.conf.broker_transport_options = {
        "global_keyprefix": RedisKeys("capstan").broker_prefix()
    }
    try:
        with httpx.Client(base_url=apis["planning"], timeout=30, headers=bearer(key)) as c:
            plan_id = c.post("/v1/plans", json=sphere_scene("force", time_limit_s=4.0)).json()["id"]
            wait_for(
                lambda: c.get(f"/v1/plans/{plan_id}").json()["status"] == "running",
                30,
                "the plan to run",
            )
            sender.send_task(RUN_PLAN, args=(tenant, plan_id), queue="planning")
            wait_for(
                lambda: (
                    _value(
                        httpx.get(worker_url).text,
                        "capstan_job_duplicate_deliveries_total",
                        kind="plan",
                    )
                    == 1
                ),
                20,
                "the duplicate delivery to be counted",
            )
            final = wait_for(
                lambda: (
                    (j := c.get(f"/v1/plans/{plan_id}").json())["status"]
                    not in ("queued", "running")
                    and j
                ),
                60,
                "the plan to finish",
            )
            assert final["status"] == "succeeded", final
        text = httpx.get(worker_url).text
        assert _value(text, "capstan_job_redeliveries_total", kind="plan") == 0
        assert (
            _value(
                text, "capstan_plan_duration_seconds_count", objective="force", status="succeeded"
            )
            == 1
        )
    finally:
        sender.close()
        worker.stop()


def test_a_job_handed_back_on_shutdown_counts_as_a_redelivery_where_it_resumes(
    apis: dict[str, str],
    start_worker: Callable[..., Any],
    private_redis: EmbeddedRedis,
    worker_run: dict[str, Any],
    data_dir: Path,
) -> None:
    """Warm shutdown of the worker running a plan: the job is handed back; the worker that
    starts it again finds the earlier attempt and counts a redelivery."""
    from services.stores.keys import RedisKeys

    worker_run["proc"].stop()
    metrics_dirs = data_dir / "worker-metrics"
    stale = metrics_dirs / f"{socket.gethostname()}-{2**22 + 1}"  # above Linux's pid_max
    stale.mkdir(parents=True, exist_ok=True)
    ports = [_free_port(), _free_port()]
    workers = [
        start_worker(
            queues=("planning",),
            env={"REDIS_URL": private_redis.url, "CAPSTAN_WORKER_METRICS_PORT": str(port)},
        )
        for port in ports
    ]
    by_host = {w.extra["hostname"]: (w, port) for w, port in zip(workers, ports, strict=True)}
    assert not stale.exists()  # a dead worker's directory, removed by the next one to start
    assert {p.name for p in metrics_dirs.iterdir()} >= {
        f"{socket.gethostname()}-{w.pid}" for w in workers
    }
    tenant = "obs-redelivery"
    key = make_key(private_redis.url, tenant, "plans:read,plans:write")
    client = redis.Redis.from_url(private_redis.url, decode_responses=True)
    try:
        with httpx.Client(base_url=apis["planning"], timeout=30, headers=bearer(key)) as c:
            plan_id = c.post("/v1/plans", json=sphere_scene("force", time_limit_s=5.0)).json()["id"]
            wait_for(
                lambda: c.get(f"/v1/plans/{plan_id}").json()["solution_count"] >= 1,
                30,
                "a solution",
            )
            holder = client.hget(RedisKeys("capstan").plan(tenant, plan_id), "worker")
            first, _ = by_host[str(holder)]
            _, other_port = next(v for h, v in by_host.items() if h != holder)
            first.stop()  # SIGTERM: warm shutdown hands the job back
            final = wait_for(
                lambda: (
                    (j := c.get(f"/v1/plans/{plan_id}").json())["status"]
                    not in ("queued", "running")
                    and j
                ),
                60,
                "the plan to finish elsewhere",
            )
            assert final["status"] == "succeeded" and final["attempts"] == 2, final
        text = httpx.get(f"http://127.0.0.1:{other_port}/metrics").text
        assert _value(text, "capstan_job_redeliveries_total", kind="plan") == 1
        assert _value(text, "capstan_job_duplicate_deliveries_total", kind="plan") == 0
    finally:
        client.close()
        for w in workers:
            w.stop()
    assert not any((metrics_dirs / f"{socket.gethostname()}-{w.pid}").exists() for w in workers)
