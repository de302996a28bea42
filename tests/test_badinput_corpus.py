"""The malformed-input corpus (tests/badinput/) against the real services.

Every entry must answer a 4xx RFC 9457 problem whose detail says what to fix (never a 5xx),
and must leave the stored data byte-identical: the whole Redis keyspace is DUMPed before and
after each request and compared (only the per-key rate-limit counters may move).
Runs on a private Redis with real uvicorn processes; no worker consumes the queues, so the
queued objects created as fixtures stay exactly as they are.
"""

from __future__ import annotations

import copy
import json
import select
import socket
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import pytest

from schemas.fitting import DatasetIn, run_from_domain
from services.fitting.synthetic import SynthConfig, simulate_dataset
from services.forcemodel.presets import get_preset
from services.stores.embedded import EmbeddedRedis
from tests.badinput.support import (
    assert_problem,
    bearer,
    diff_snapshots,
    keyspace_snapshot,
    make_key,
    sphere_scene,
)

pytestmark = pytest.mark.slow

CORPUS = Path(__file__).resolve().parent / "badinput"
MESHES: list[dict[str, Any]] = json.loads((CORPUS / "meshes.json").read_text())
REQUESTS: list[dict[str, Any]] = json.loads((CORPUS / "requests.json").read_text())["cases"]
TENANT = "corpus"
MAX_BODY_BYTES = 1_000_000
IGNORE = ("capstan:rate:*",)  # per-request counters of the rate limiter, not stored data
UNKNOWN = {
    "unknown_plan": "pln_" + "0" * 24,
    "unknown_anatomy": "ana_" + "0" * 24,
    "unknown_dataset": "dst_" + "0" * 24,
    "unknown_pset": "pst_" + "0" * 24,
    "unknown_fit": "fit_" + "0" * 24,
}


class Corpus:
    """The private stack plus the objects the corpus refers to by placeholder."""

    def __init__(self, redis_url: str, planning: str, fitting: str, token: str) -> None:
        self.redis_url = redis_url
        self.base = {"planning": planning, "fitting": fitting}
        self.auth = bearer(token)
        self.ids: dict[str, str] = dict(UNKNOWN)

    def fill(self, value: Any) -> Any:
        if isinstance(value, str):
            for name, ident in self.ids.items():
                value = value.replace("{" + name + "}", ident)
            return value
        if isinstance(value, dict):
            return {k: self.fill(v) for k, v in value.items()}
        if isinstance(value, list):
            return [self.fill(v) for v in value]
        return value

    def snapshot(self) -> dict[bytes, tuple[Any, int]]:
        return keyspace_snapshot(self.redis_url, IGNORE)


def _dataset_body() -> dict[str, Any]:
    runs = simulate_dataset(SynthConfig(n_runs=3, seed=7, model=get_preset("force-single")))
    return DatasetIn(name="corpus runs", runs=[run_from_domain(r) for r in runs]).model_dump(
        mode="json", exclude_none=True
    )


def _pset_body() -> dict[str, Any]:
    m = get_preset("force-single")
    params = {
        "kind": "single",
        "pierce_force_rot_mN": m.pierce_force_rot_mN,
        "pierce_force_norot_mN": m.pierce_force_norot_mN,
        "mu_rot": m.mu_rot,
        "mu_norot": m.mu_norot,
        "f_c_rot_mN_per_mm": m.f_c_rot_mN_per_mm,
        "f_c_norot_mN_per_mm": m.f_c_norot_mN_per_mm,
        "kappa_max_per_mm": m.kappa_max_per_mm,
    }
    return {"name": "corpus-set", "parameters": params}


def _bases(c: Corpus) -> dict[str, dict[str, Any]]:
    return {
        "scene": sphere_scene("force", time_limit_s=2),
        "dataset": _dataset_body(),
        "pset": _pset_body(),
        "profile": {
            "path": {"segments": [{"length_mm": 40.0, "curvature_per_mm": 0.01}]},
            "parameter_set": "default",
        },
        "fit": {
            "dataset_id": c.ids["dataset_id"],
            "method": "force-single",
            "parameter_set_name": "corpus-fit",
            "time_limit_s": 10,
        },
        "alias": {"target": c.ids["pset_id"]},
    }


def _apply(body: dict[str, Any], changes: dict[str, Any]) -> dict[str, Any]:
    """``a.0.b`` paths into nested dicts/lists; ``None`` deletes the key."""
    out = copy.deepcopy(body)
    for path, value in changes.items():
        parts = path.split(".")
        node: Any = out
        for p in parts[:-1]:
            node = node[int(p)] if isinstance(node, list) else node[p]
        last = parts[-1]
        if value is None:
            node.pop(last, None)
        elif isinstance(node, list):
            node[int(last)] = value
        else:
            node[last] = value
    return out


def _upload(
    client: httpx.Client, auth: dict[str, str], name: str, data: bytes, role: str, structure: str
) -> httpx.Response:
    return client.post(
        "/v1/anatomies",
        files=[("files", (name, data, "application/octet-stream"))],
        data={"roles": [role], "structures": [structure]},
        headers=auth,
    )


@pytest.fixture(scope="module")
def corpus(
    tmp_path_factory: pytest.TempPathFactory, start_api: Callable[..., Any]
) -> Iterator[Corpus]:
    server = EmbeddedRedis(tmp_path_factory.mktemp("corpus-redis"))
    server.start()
    env = {"REDIS_URL": server.url, "CAPSTAN_MAX_BODY_BYTES": str(MAX_BODY_BYTES)}
    planning = start_api("api.planning_app:create_app", env=env)
    fitting = start_api("api.fitting_app:create_app", env=env)
    token = make_key(
        server.url, TENANT, "plans:read,plans:write,anatomies:write,models:read,models:write,admin"
    )
    c = Corpus(server.url, planning.url, fitting.url, token)
    # Objects the corpus points at, created before any snapshot.
    with httpx.Client(base_url=planning.url, timeout=30) as p:
        tetra = (CORPUS / "meshes" / "tetra.stl").read_bytes()
        r = _upload(p, c.auth, "tetra.stl", tetra, "obstacle", "tetra")
        assert r.status_code == 201, r.text
        c.ids["anatomy_id"] = r.json()["id"]
        r = p.post("/v1/plans", json=sphere_scene("length", time_limit_s=1), headers=c.auth)
        assert r.status_code == 202, r.text
        c.ids["plan_id"] = r.json()["id"]
    with httpx.Client(base_url=fitting.url, timeout=30) as f:
        assert f.get("/v1/parameter-sets", headers=c.auth).status_code == 200  # seeds presets
        r = f.post("/v1/datasets", json=_dataset_body(), headers=c.auth)
        assert r.status_code == 201, r.text
        c.ids["dataset_id"] = r.json()["id"]
        r = f.post("/v1/parameter-sets", json=_pset_body(), headers=c.auth)
        assert r.status_code == 201, r.text
        c.ids["pset_id"] = r.json()["id"]
        r = f.put(
            "/v1/aliases/corpus-alias",
            json={"target": c.ids["pset_id"]},
            headers={**c.auth, "If-None-Match": "*"},
        )
        assert r.status_code in (200, 201), r.text
        fit = _bases(c)["fit"]
        r = f.post("/v1/fits", json=fit, headers=c.auth)
        assert r.status_code == 202, r.text
        c.ids["fit_id"] = r.json()["id"]
    yield c
    planning.stop()
    fitting.stop()
    server.stop()


def _send(c: Corpus, case: dict[str, Any]) -> httpx.Response:
    headers = {**c.auth, **c.fill(case.get("headers", {}))}
    kwargs: dict[str, Any] = {}
    if "base" in case:
        kwargs["json"] = _apply(_bases(c)[case["base"]], c.fill(case.get("set", {})))
    elif "raw" in case:
        kwargs["content"] = case["raw"].encode()
        headers["Content-Type"] = case["content_type"]
    if "form" in case or "files" in case:
        kwargs["data"] = case.get("form", {})
        files = []
        for name in case.get("files", []):
            path = CORPUS / "meshes" / name if name.endswith(".stl") else CORPUS / name
            files.append(("files", (name, path.read_bytes(), "application/octet-stream")))
        if files:
            kwargs["files"] = files
    with httpx.Client(base_url=c.base[case["service"]], timeout=30) as client:
        return client.request(case["method"], c.fill(case["path"]), headers=headers, **kwargs)


def _check(r: httpx.Response, expect: dict[str, Any]) -> None:
    assert 400 <= r.status_code < 500, (r.status_code, r.text)
    body = assert_problem(r, expect["status"], expect["type"])
    messages = " ".join([body["detail"], *(e["message"] for e in body.get("errors") or [])])
    assert expect.get("detail", "").lower() in messages.lower(), (expect, body)
    if "field" in expect:
        fields = [e["field"] for e in body.get("errors") or []]
        assert expect["field"] in fields, (expect["field"], fields, body)


@pytest.mark.parametrize("case", REQUESTS, ids=[c["name"] for c in REQUESTS])
def test_bad_request_is_a_4xx_problem_and_changes_nothing(
    corpus: Corpus, case: dict[str, Any]
) -> None:
    before = corpus.snapshot()
    r = _send(corpus, case)
    _check(r, case["expect"])
    assert diff_snapshots(before, corpus.snapshot()) == []


@pytest.mark.parametrize("entry", MESHES, ids=[m["file"] for m in MESHES])
def test_bad_mesh_is_a_4xx_problem_and_changes_nothing(
    corpus: Corpus, entry: dict[str, Any]
) -> None:
    data = (CORPUS / "meshes" / entry["file"]).read_bytes()
    before = corpus.snapshot()
    with httpx.Client(base_url=corpus.base["planning"], timeout=30) as client:
        r = _upload(client, corpus.auth, entry["upload_as"], data, entry["role"], "lung")
    exp = entry["expect"]
    _check(r, {**exp, "detail": exp["detail_contains"]})
    assert diff_snapshots(before, corpus.snapshot()) == []


# ------------------------------------------------------------------ declared sizes that lie


def _raw_exchange(url: str, head: bytes, body_chunks: Iterator[bytes]) -> tuple[int, bytes]:
    """Send a hand-written request (headers may lie) and return (status, response body).

    Stops sending as soon as the server answers, as a real client would after a 413.
    """
    parts = urlsplit(url)
    sock = socket.create_connection((parts.hostname, parts.port), timeout=30)
    try:
        sock.sendall(head)
        for chunk in body_chunks:
            readable, _, _ = select.select([sock], [], [], 0)
            if readable:
                break
            try:
                sock.sendall(chunk)
            except (BrokenPipeError, ConnectionResetError):
                break
        data = b""
        while b"\r\n\r\n" not in data or not _complete(data):
            more = sock.recv(65536)
            if not more:
                break
            data += more
    finally:
        sock.close()
    status = int(data.split(b" ", 2)[1])
    return status, data.split(b"\r\n\r\n", 1)[1]


def _complete(data: bytes) -> bool:
    head, _, body = data.partition(b"\r\n\r\n")
    for line in head.split(b"\r\n")[1:]:
        name, _, value = line.partition(b":")
        if name.strip().lower() == b"content-length":
            return len(body) >= int(value)
    return False


@pytest.mark.parametrize(
    ("service", "path"), [("planning", "/v1/anatomies"), ("fitting", "/v1/datasets")]
)
def test_a_1_gb_content_length_is_refused_before_reading(
    corpus: Corpus, service: str, path: str
) -> None:
    before = corpus.snapshot()
    url = corpus.base[service]
    head = (
        f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n"
        f"Authorization: {corpus.auth['Authorization']}\r\n"
        "Content-Type: application/octet-stream\r\nContent-Length: 1000000000\r\n\r\n"
    ).encode()
    status, body = _raw_exchange(url, head, iter([b"x" * 4096]))
    assert status == 413
    problem = json.loads(body)
    assert (
        problem["type"].endswith("/payload-too-large")
        and "CAPSTAN_MAX_BODY_BYTES" in (problem["detail"])
    )
    assert diff_snapshots(before, corpus.snapshot()) == []


@pytest.mark.parametrize(
    ("service", "path"), [("planning", "/v1/anatomies"), ("fitting", "/v1/datasets/csv")]
)
def test_a_chunked_upload_without_length_is_cut_at_the_cap(
    corpus: Corpus, service: str, path: str
) -> None:
    """No Content-Length at all: the cap is counted while the body streams in."""
    before = corpus.snapshot()
    boundary = "corpusboundary"
    preamble = (
        f'--{boundary}\r\nContent-Disposition: form-data; name="files"; filename="big.stl"\r\n'
        "Content-Type: application/octet-stream\r\n\r\n"
    ).encode()
    head = (
        f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n"
        f"Authorization: {corpus.auth['Authorization']}\r\n"
        f"Content-Type: multipart/form-data; boundary={boundary}\r\n"
        "Transfer-Encoding: chunked\r\n\r\n"
    ).encode()

    def chunks() -> Iterator[bytes]:
        payload = b"solid x\n" + b"y" * 65528
        yield f"{len(preamble):x}\r\n".encode() + preamble + b"\r\n"
        for _ in range(3 * MAX_BODY_BYTES // len(payload)):  # up to 3x the cap, then give up
            yield f"{len(payload):x}\r\n".encode() + payload + b"\r\n"

    status, body = _raw_exchange(corpus.base[service], head, chunks())
    assert status == 413, body[:500]
    assert json.loads(body)["type"].endswith("/payload-too-large")
    assert diff_snapshots(before, corpus.snapshot()) == []
