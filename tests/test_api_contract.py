"""The OpenAPI contract of both services, read from the live documents their app factories
build, and checked against what the apps really answer (TestClient, private Redis).

Client generators merge or index everything by name: a schema name that means two things, an
operation without a stable short id, or a response declared with the wrong media type turns
into a client that silently drops a model or parses an event stream as JSON.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from api.problems import PROBLEM_BASE
from services.stores.embedded import EmbeddedRedis

Doc = dict[str, Any]


@pytest.fixture(scope="module")
def redis_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """This module's own Redis: jobs these tests submit must stay queued, and a worker that
    another module started on the session's Redis would take them."""
    server = EmbeddedRedis(tmp_path_factory.mktemp("contract-redis"))
    server.start()
    yield server.url
    server.stop()


@pytest.fixture
def apps(service_settings: None) -> Iterator[dict[str, TestClient]]:
    from api.fitting_app import create_app as fitting_app
    from api.planning_app import create_app as planning_app

    with (
        TestClient(planning_app(), raise_server_exceptions=False) as planning,
        TestClient(fitting_app(), raise_server_exceptions=False) as fitting,
    ):
        yield {"planning": planning, "fitting": fitting}


@pytest.fixture
def docs(apps: dict[str, TestClient]) -> dict[str, Doc]:
    out = {}
    for service, client in apps.items():
        r = client.get("/openapi.json")
        assert r.status_code == 200, r.text
        out[service] = r.json()
    return out


@pytest.fixture
def auth(tenant: str, api_key: Callable[..., str]) -> dict[str, str]:
    scopes = "plans:read,plans:write,anatomies:write,models:read,models:write"
    return {"Authorization": "Bearer " + api_key(tenant, scopes)}


def _operations(doc: Doc) -> Iterator[tuple[str, str, Doc]]:
    for path, ops in doc["paths"].items():
        for method, op in ops.items():
            yield path, method, op


def _resolve(doc: Doc, ref: str) -> Doc:
    assert ref.startswith("#/components/schemas/"), ref
    schema: Doc = doc["components"]["schemas"][ref.rsplit("/", 1)[1]]
    return schema


def _refs(node: Any) -> Iterator[str]:
    if isinstance(node, dict):
        for k, v in node.items():
            if k == "$ref" and isinstance(v, str):
                yield v
            else:
                yield from _refs(v)
    elif isinstance(node, list):
        for v in node:
            yield from _refs(v)


def _assert_conforms(doc: Doc, schema: Doc, value: Any, where: str) -> None:
    """The object members of ``value`` are the ones ``schema`` declares, recursively through
    ``$ref``s and ``anyOf``s (enough to catch a response documented with another model)."""
    if "$ref" in schema:
        _assert_conforms(doc, _resolve(doc, schema["$ref"]), value, where)
        return
    if "anyOf" in schema:
        branches = [s for s in schema["anyOf"] if s.get("type") != "null"]
        if value is not None and len(branches) == 1:
            _assert_conforms(doc, branches[0], value, where)
        return
    if isinstance(value, dict) and "properties" in schema:
        props = schema["properties"]
        assert set(value) <= set(props), f"{where}: undeclared {sorted(set(value) - set(props))}"
        missing = set(schema.get("required", ())) - set(value)
        assert not missing, f"{where}: required but absent {sorted(missing)}"
        for key, v in value.items():
            _assert_conforms(doc, props[key], v, f"{where}.{key}")


def test_schema_names_are_unique_across_both_services(docs: dict[str, Doc]) -> None:
    definitions: dict[str, str] = {}
    for service, doc in docs.items():
        for name, schema in doc["components"]["schemas"].items():
            # A name FastAPI had to disambiguate (module path prefix) keeps a clashing title.
            assert schema.get("title", name) == name, (service, name, schema.get("title"))
            text = json.dumps(schema, sort_keys=True)
            assert definitions.setdefault(name, text) == text, (
                f"{name} means two different schemas in the two services"
            )
        for ref in _refs(doc):
            _resolve(doc, ref)


def test_force_profile_200_references_the_schema_it_returns(
    apps: dict[str, TestClient], docs: dict[str, Doc], auth: dict[str, str]
) -> None:
    doc = docs["planning"]
    op = doc["paths"]["/v1/force-profiles"]["post"]
    ok = op["responses"]["200"]["content"]
    assert list(ok) == ["application/json"]
    assert ok["application/json"]["schema"] == {"$ref": "#/components/schemas/ForceProfileOut"}
    body = {
        "path": {
            "segments": [
                {"length_mm": 40, "curvature_per_mm": 0},
                {"length_mm": 30, "curvature_per_mm": 0.01},
            ]
        },
        "parameter_set": "shear-double",
    }
    r = apps["planning"].post("/v1/force-profiles", json=body, headers=auth)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["parameter_set"] is not None and out["profile"]["n_rot_mN"] is not None
    _assert_conforms(doc, ok["application/json"]["schema"], out, "response")
    declared = _resolve(doc, "#/components/schemas/ForceProfileOut")["properties"]
    assert set(out) == set(declared)


def test_plan_events_declare_only_an_event_stream_with_its_events(
    apps: dict[str, TestClient], docs: dict[str, Doc], auth: dict[str, str]
) -> None:
    from tests.badinput.support import sphere_scene, sse

    doc = docs["planning"]
    op = doc["paths"]["/v1/plans/{plan_id}/events"]["get"]
    content = op["responses"]["200"]["content"]
    assert list(content) == ["text/event-stream"]
    stream = content["text/event-stream"]
    assert stream["schema"]["type"] == "string" and stream["schema"]["description"]
    branches = stream["x-itemSchema"]["oneOf"]
    assert all(b.get("description") for b in branches)
    by_event = {
        b["properties"]["event"]["const"]: b["properties"]["data"]
        for b in branches
        if "event" in b["properties"]
    }
    assert set(by_event) == {"status", "progress", "solution", "reconnect"}
    for data in by_event.values():
        assert data["contentMediaType"] == "application/json"
        for ref in _refs(data["contentSchema"]):
            _resolve(doc, ref)
    # No other media type may sneak back in for a success, e.g. through a response model.
    for code, resp in op["responses"].items():
        if code.startswith("2"):
            assert set(resp.get("content", {})) == {"text/event-stream"}, code

    client = apps["planning"]
    r = client.post("/v1/plans", json=sphere_scene("length"), headers=auth)
    assert r.status_code == 202, r.text
    plan_id = r.json()["id"]
    assert client.post(f"/v1/plans/{plan_id}/cancel", headers=auth).status_code == 202
    events = list(sse(client, f"/v1/plans/{plan_id}/events", auth, timeout_s=10))
    assert [e["event"] for e in events] == ["status", "status"]
    for e in events:
        assert e["id"]
        _assert_conforms(doc, by_event[e["event"]]["contentSchema"], json.loads(e["data"]), "data")
    assert json.loads(events[-1]["data"]) == {
        "status": "cancelled",
        "message": "cancelled before the job started",
        "final": True,
        "cancel_requested": True,
    }

    # A server shutting down ends the stream of a job that is not final with `reconnect`.
    r = client.post("/v1/plans", json=sphere_scene("length"), headers=auth)
    assert r.status_code == 202, r.text
    client.app.state.shutdown.set()  # type: ignore[attr-defined]
    events = list(sse(client, f"/v1/plans/{r.json()['id']}/events", auth, timeout_s=10))
    assert [e["event"] for e in events] == ["status", "reconnect"]
    reconnect = events[-1]
    assert "id" not in reconnect and reconnect["retry"] == "1000"
    reconnect_branch = next(b for b in branches if b["title"] == "reconnect event")
    assert set(reconnect_branch["required"]) == set(reconnect)
    data = json.loads(reconnect["data"])
    _assert_conforms(doc, by_event["reconnect"]["contentSchema"], data, "data")
    assert data == {"reason": "the server is shutting down", "retry_ms": 1000}


def test_operation_ids_are_short_stable_and_unique_across_both_services(
    docs: dict[str, Doc],
) -> None:
    owner: dict[str, tuple[str, str]] = {}
    for service, doc in docs.items():
        for path, method, op in _operations(doc):
            op_id = op.get("operationId", "")
            assert re.fullmatch(r"[a-z][a-zA-Z0-9]*", op_id), (service, method, path, op_id)
            assert len(op_id) <= 30, (service, op_id)
            # Both services mount the probes and the audit trail: the same operation may keep
            # its id there, anything else is a clash.
            assert owner.setdefault(op_id, (method, path)) == (method, path), (service, op_id)
    assert {"getBestSolution", "listPlans", "listDatasets", "putAlias"} <= set(owner)


def test_every_operation_has_one_declared_tag(docs: dict[str, Doc]) -> None:
    for service, doc in docs.items():
        declared = {t["name"]: t.get("description") for t in doc["tags"]}
        assert all(declared.values()), (service, declared)
        used = set()
        for path, method, op in _operations(doc):
            assert len(op.get("tags", ())) == 1, (service, method, path, op.get("tags"))
            used.add(op["tags"][0])
        assert used == set(declared), (service, used ^ set(declared))


def _example_path(path: str) -> str:
    return re.sub(r"\{[^}]+\}", "x1", path)


def test_security_says_which_operations_need_a_key(
    apps: dict[str, TestClient], docs: dict[str, Doc]
) -> None:
    public = set()
    for service, doc in docs.items():
        for path, method, op in _operations(doc):
            assert "security" in op, (service, method, path)
            r = apps[service].request(method.upper(), _example_path(path))
            if op["security"] == []:
                public.add(path)
                assert r.status_code != 401, (service, method, path, r.text)
            else:
                assert op["security"] == [{"apiKey": []}], (service, method, path)
                assert r.status_code == 401, (service, method, path, r.status_code)
    assert {"/livez", "/healthz", "/readyz", "/metrics", "/v1/plans/{plan_id}/viewer"} <= public


def _query_names(op: Doc) -> set[str]:
    return {p["name"] for p in op.get("parameters", ()) if p["in"] == "query"}


def test_every_listing_pages_with_after(docs: dict[str, Doc]) -> None:
    listings = []
    for service, doc in docs.items():
        for path, _method, op in _operations(doc):
            assert "cursor" not in _query_names(op), (service, path)
            ok = op["responses"].get("200", {}).get("content", {}).get("application/json", {})
            schema = ok.get("schema", {})
            if "$ref" in schema and "next_cursor" in _resolve(doc, schema["$ref"])["properties"]:
                listings.append((service, path))
                assert "after" in _query_names(op), (service, path)
    assert ("fitting", "/v1/datasets") in listings and ("planning", "/v1/plans") in listings
    assert len(listings) >= 8, listings


def test_fitting_api_pages_with_after_and_refuses_cursor(
    apps: dict[str, TestClient], auth: dict[str, str]
) -> None:
    client = apps["fitting"]
    seen: list[str] = []
    params: dict[str, Any] = {"limit": 1}
    for _ in range(50):
        page = client.get("/v1/parameter-sets", params=params, headers=auth).json()
        seen += [item["id"] for item in page["items"]]
        if page["next_cursor"] is None:
            break
        params["after"] = page["next_cursor"]
    assert len(seen) == len(set(seen)) >= 2  # the literature presets, one per page

    first = client.get("/v1/parameter-sets", params={"limit": 1}, headers=auth).json()
    r = client.get(
        "/v1/parameter-sets", params={"limit": 1, "cursor": first["next_cursor"]}, headers=auth
    )
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    body = r.json()
    assert body["type"] == PROBLEM_BASE + "validation-error"
    assert "'cursor'" in body["detail"] and "use 'after'" in body["detail"], body
    assert body["errors"] == [
        {
            "field": "query.cursor",
            "message": "unknown query parameter 'cursor'; use 'after'",
            "code": "extra_forbidden",
        }
    ]


def test_every_route_refuses_an_unknown_query_parameter(
    apps: dict[str, TestClient], docs: dict[str, Doc], auth: dict[str, str]
) -> None:
    for service, doc in docs.items():
        for path, method, op in _operations(doc):
            assert "422" in op["responses"], (service, method, path)
            url = _example_path(path) + "?limit=1&colour=blue&colour=red"
            r = apps[service].request(method.upper(), url, headers=auth)
            assert r.status_code == 422, (service, method, path, r.status_code, r.text)
            assert r.headers["content-type"].startswith("application/problem+json")
            body = r.json()
            accepted = _query_names(op)
            unknown = ["query.colour"] if "limit" in accepted else ["query.limit", "query.colour"]
            assert [e["field"] for e in body["errors"]] == unknown, body
            if accepted:
                assert all(repr(name) in body["detail"] for name in accepted), body
            else:
                assert "takes no query parameters" in body["detail"], body


_ASSET_TYPES = {".js": "text/javascript", ".css": "text/css", ".png": "image/png"}


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_docs_pages_load_nothing_from_another_host(apps: dict[str, TestClient], page: str) -> None:
    """Air-gapped networks: every script, style and icon comes from the service itself, and
    each script and style carries an SRI hash that matches the bytes served."""
    import base64
    import hashlib

    for service, client in apps.items():
        r = client.get(page)
        assert r.status_code == 200, (service, page, r.text)
        assert r.headers["content-type"].startswith("text/html")
        text = r.text
        assert not re.search(r"https?://|//[a-z0-9.-]+\.[a-z]{2,}/", text, re.I), (service, text)
        assert "/openapi.json" in text
        tags = re.findall(r"<(?:script|link)\b[^>]*>", text)
        assets = 0
        for tag in tags:
            url = re.search(r'(?:src|href)="([^"]+)"', tag)
            if url is None:
                continue  # an inline script
            assert url[1].startswith("/docs-assets/"), (service, tag)
            asset = client.get(url[1])
            assert asset.status_code == 200, (service, url[1])
            suffix = url[1][url[1].rindex(".") :]
            assert asset.headers["content-type"].startswith(_ASSET_TYPES[suffix]), url[1]
            if suffix == ".png":
                continue  # an icon: browsers do not check SRI on it
            sri = re.search(r'integrity="sha384-([^"]+)"', tag)
            assert sri is not None, (service, tag)
            digest = base64.b64encode(hashlib.sha384(asset.content).digest()).decode()
            assert sri[1] == digest, (service, url[1])
            assets += 1
        assert assets == (2 if page == "/docs" else 1), (service, tags)


def _walk(node: Any, where: str = "") -> Iterator[tuple[str, Doc]]:
    if isinstance(node, dict):
        yield where, node
        for k, v in node.items():
            yield from _walk(v, f"{where}/{k}")
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _walk(v, f"{where}/{i}")


def test_documents_name_a_relative_server(docs: dict[str, Doc]) -> None:
    for service, doc in docs.items():
        assert [s["url"] for s in doc["servers"]] == ["/"], service


def test_every_tuple_also_has_items(docs: dict[str, Doc]) -> None:
    """Spectral ``array-items``: pydantic's ``prefixItems`` alone reads as an untyped array."""
    vectors = 0
    for service, doc in docs.items():
        for where, node in _walk(doc):
            if node.get("type") == "array":
                assert "items" in node, (service, where)
            if "prefixItems" in node:
                assert node["minItems"] == node["maxItems"] == len(node["prefixItems"])
                vectors += len(node["prefixItems"]) == 3
    assert vectors >= 15, vectors


def _body_examples(doc: Doc, op: Doc) -> dict[str, list[Any]]:
    out: dict[str, list[Any]] = {}
    for media_type, content in op["requestBody"]["content"].items():
        examples = [e["value"] for e in content.get("examples", {}).values()]
        if "example" in content:
            examples.append(content["example"])
        schema = content["schema"]
        branches = [schema, *schema.get("anyOf", ())]
        for branch in branches:
            if "$ref" in branch:
                examples += _resolve(doc, branch["$ref"]).get("examples", [])
        out[media_type] = examples
    return out


def _document_validator(doc: Doc, schema: Doc) -> Any:
    import jsonschema_rs

    rooted = {**schema, "components": doc["components"]}
    return jsonschema_rs.Draft202012Validator(rooted)


def test_every_request_body_has_an_example_its_schema_and_model_accept(
    apps: dict[str, TestClient], docs: dict[str, Doc]
) -> None:
    from fastapi.routing import APIRoute, iter_route_contexts
    from pydantic import TypeAdapter

    models: dict[tuple[str, str], Any] = {}
    for client in apps.values():
        for ctx in iter_route_contexts(client.app.routes):  # type: ignore[attr-defined]
            route = ctx.original_route
            if isinstance(route, APIRoute) and route.body_field is not None:
                models[route.operation_id or ""] = route.body_field.field_info.annotation
    bodies = 0
    for service, doc in docs.items():
        for path, method, op in _operations(doc):
            if "requestBody" not in op:
                continue
            bodies += 1
            for media_type, examples in _body_examples(doc, op).items():
                where = (service, method, path, media_type)
                assert examples, where
                schema = op["requestBody"]["content"][media_type]["schema"]
                for example in examples:
                    errors = [
                        e.message for e in _document_validator(doc, schema).iter_errors(example)
                    ]
                    assert not errors, (where, errors)
                    if media_type == "application/json":
                        TypeAdapter(models[op["operationId"]]).validate_python(example)
    assert bodies >= 9, bodies


def _example(doc: Doc, path: str, method: str, media_type: str = "application/json") -> Any:
    return _body_examples(doc, doc["paths"][path][method])[media_type][0]


def _declared_headers(doc: Doc, path: str, method: str, status: int) -> set[str]:
    return set(doc["paths"][path][method]["responses"][str(status)].get("headers", {}))


def test_declared_response_headers_are_sent(
    apps: dict[str, TestClient], docs: dict[str, Doc], auth: dict[str, str]
) -> None:
    fitting, planning = apps["fitting"], apps["planning"]
    fdoc, pdoc = docs["fitting"], docs["planning"]
    seen: set[tuple[str, str, str]] = set()

    def check(service: str, path: str, method: str, r: Any, status: int) -> None:
        assert r.status_code == status, (path, method, r.status_code, r.text)
        declared = _declared_headers(docs[service], path, method, status)
        assert declared, (service, path, method, status)
        missing = {h for h in declared if h.lower() not in r.headers}
        assert not missing, (service, path, method, missing)
        seen.update((service, method, h) for h in declared)

    r = fitting.post("/v1/datasets", json=_example(fdoc, "/v1/datasets", "post"), headers=auth)
    check("fitting", "/v1/datasets", "post", r, 201)
    assert fitting.get(r.headers["location"], headers=auth).status_code == 200

    csv_example = _example(fdoc, "/v1/datasets/csv", "post", "multipart/form-data")
    r = fitting.post(
        "/v1/datasets/csv",
        data={"name": csv_example["name"]},
        files=[("files", ("runs.csv", text.encode())) for text in csv_example["files"]],
        headers=auth,
    )
    check("fitting", "/v1/datasets/csv", "post", r, 201)
    content = fitting.get(r.headers["location"] + "/content", headers=auth)
    check("fitting", "/v1/datasets/{dataset_id}/content", "get", content, 200)

    body = _example(fdoc, "/v1/parameter-sets", "post")
    r = fitting.post("/v1/parameter-sets", json=body, headers=auth)
    check("fitting", "/v1/parameter-sets", "post", r, 201)
    again = fitting.get(r.headers["location"], headers=auth)
    check("fitting", "/v1/parameter-sets/{pset_id}", "get", again, 200)
    assert again.headers["etag"] == r.headers["etag"]

    r = fitting.get("/v1/aliases/default", headers=auth)
    check("fitting", "/v1/aliases/{alias}", "get", r, 200)

    r = planning.post("/v1/plans", json=_example(pdoc, "/v1/plans", "post"), headers=auth)
    check("planning", "/v1/plans", "post", r, 202)
    assert planning.get(r.headers["location"], headers=auth).json()["id"] == r.json()["id"]
    planning.post(r.headers["location"] + "/cancel", headers=auth)

    for service, client in apps.items():
        # no worker runs here, and readiness does not depend on workers; its 503 (Redis down,
        # tests/test_observability.py) is where Retry-After is sent
        r = client.get("/readyz")
        assert r.status_code == 200, r.text
        assert "Retry-After" in _declared_headers(docs[service], "/readyz", "get", 503)
    assert {("planning", "post", "Location"), ("fitting", "get", "ETag")} <= seen

    # Every 429 and 503 documents Retry-After; the submission documents its Idempotency-Key.
    for service, doc in docs.items():
        for path, _method, op in _operations(doc):
            for code in ("429", "503"):
                if code in op["responses"]:
                    assert "Retry-After" in op["responses"][code]["headers"], (service, path)
    params = pdoc["paths"]["/v1/plans"]["post"]["parameters"]
    assert {"name": "Idempotency-Key", "in": "header"}.items() <= next(
        p for p in params if p["name"] == "Idempotency-Key"
    ).items()


def _assert_same_instants(job: Doc, *names: str) -> None:
    from datetime import datetime

    for name in names:
        epoch, text = job[name], job[f"{name}_rfc3339"]
        if epoch is None:
            assert text is None, (name, text)
            continue
        assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z", text), (name, text)
        assert abs(datetime.fromisoformat(text).timestamp() - epoch) < 1e-3, (name, text)


def test_plan_jobs_say_done_and_fail_with_a_structured_error(
    apps: dict[str, TestClient], docs: dict[str, Doc], tenant: str, auth: dict[str, str]
) -> None:
    from services.stores.plans import PlanStore
    from tests.badinput.support import sphere_scene

    client = apps["planning"]
    times = ("created_at", "updated_at", "started_at", "finished_at")
    queued = client.post("/v1/plans", json=sphere_scene("length"), headers=auth).json()
    assert queued["done"] is False and queued["error"] is None
    _assert_same_instants(queued, *times)
    _assert_conforms(docs["planning"], {"$ref": "#/components/schemas/PlanOut"}, queued, "plan")

    cancelled = client.post(f"/v1/plans/{queued['id']}/cancel", headers=auth).json()
    assert cancelled["status"] == "cancelled" and cancelled["done"] is True
    assert cancelled["error"] is None
    _assert_same_instants(cancelled, *times)

    other = client.post("/v1/plans", json=sphere_scene("length", seed=4), headers=auth).json()
    store = PlanStore(client.app.state.redis, client.app.state.keys)  # type: ignore[attr-defined]
    assert store.finish(tenant, other["id"], None, None, "failed", "the broker refused it") == 1
    failed = client.get(f"/v1/plans/{other['id']}", headers=auth).json()
    assert failed["status"] == "failed" and failed["done"] is True
    assert failed["message"] == "the broker refused it"
    assert failed["error"] == {
        "type": PROBLEM_BASE + "plan-failed",
        "title": "Planning job failed",
        "detail": "the broker refused it",
    }
    _assert_same_instants(failed, *times)
    assert failed["finished_at"] is not None


def test_fit_jobs_say_done_and_fail_with_a_structured_error(
    apps: dict[str, TestClient], docs: dict[str, Doc], tenant: str, auth: dict[str, str]
) -> None:
    from services.stores.datasets import FitJobStore

    client, doc = apps["fitting"], docs["fitting"]
    dataset = client.post("/v1/datasets", json=_example(doc, "/v1/datasets", "post"), headers=auth)
    body = {**_example(doc, "/v1/fits", "post"), "dataset_id": dataset.json()["id"]}
    body.pop("n_fit_runs")
    r = client.post("/v1/fits", json=body, headers=auth)
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["done"] is False and job["error"] is None
    _assert_same_instants(job, "created_at", "started_at", "finished_at")
    _assert_conforms(doc, {"$ref": "#/components/schemas/FitJobOut"}, job, "fit")

    jobs = FitJobStore(client.app.state.redis, client.app.state.keys)  # type: ignore[attr-defined]
    jobs.fail(tenant, job["id"], "queued", "dataset-corrupt", "the stored runs do not parse")
    failed = client.get(f"/v1/fits/{job['id']}", headers=auth).json()
    assert failed["status"] == "failed" and failed["done"] is True
    assert failed["error"] == {
        "kind": "dataset-corrupt",
        "message": "the stored runs do not parse",
        "type": PROBLEM_BASE + "dataset-corrupt",
        "title": "Stored dataset unreadable",
        "detail": "the stored runs do not parse",
    }
    _assert_same_instants(failed, "created_at", "started_at", "finished_at")
    assert failed["finished_at"] is not None


def test_both_services_report_the_project_version(docs: dict[str, Doc]) -> None:
    import tomllib

    version = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())[
        "project"
    ]["version"]
    assert {d["info"]["version"] for d in docs.values()} == {version}
