"""Tissue tables in the parameter-set registry (real Redis) and over the fitting HTTP API."""

from __future__ import annotations

import json
import uuid
from collections.abc import Callable, Iterator
from typing import Any

import pytest
import redis
from fastapi.testclient import TestClient

from api.problems import PROBLEM_BASE
from services.forcemodel import SegmentPath, evaluate
from services.forcemodel.model import FrictionModel
from services.forcemodel.presets import PRESETS
from services.forcemodel.tissues import TissueInterval, evaluate_tissues
from services.stores.keys import RedisKeys
from services.stores.parameter_sets import (
    InvalidReferenceError,
    Lineage,
    ParameterSetConflictError,
    ParameterSetRegistry,
    TissueEntry,
)

LUNG = FrictionModel.single(120.0, 0.02, 300.0, shear_force_mN_per_mm=8.0)
WALL = FrictionModel.single(60.0, 0.05, 150.0, shear_force_mN_per_mm=20.0)
TUMOUR = FrictionModel.single(400.0, 0.3, 40.0, shear_force_mN_per_mm=30.0)
FIT = Lineage(source="fit", dataset_id="dst_x", method="shear-single")


@pytest.fixture
def reg(redis_client: redis.Redis) -> ParameterSetRegistry:
    return ParameterSetRegistry(redis_client, RedisKeys(f"test{uuid.uuid4().hex[:8]}"))


def _fitted(reg: ParameterSetRegistry, tenant: str) -> dict[str, str]:
    refs = {}
    for name, model in (("lung-fit", LUNG), ("wall-fit", WALL), ("tumour-fit", TUMOUR)):
        refs[name] = reg.create(tenant, name, model, FIT, created_by="k1").id
    return refs


def test_presets_stay_one_tissue_sets_with_unchanged_bodies(
    reg: ParameterSetRegistry, redis_client: redis.Redis
) -> None:
    for name, model in PRESETS.items():
        rec = reg.resolve(name, "hospital-a")
        assert rec.tissues == ()
        assert rec.tissue_table.default == model and dict(rec.tissue_table.tissues) == {}
        body = json.loads(redis_client.hget(reg.k.pset(None, rec.id), "body") or "{}")
        assert "tissues" not in body and "sources" not in body["lineage"]


def test_a_table_from_fitted_versions_keeps_their_numbers_and_lineage(
    reg: ParameterSetRegistry, tenant: str
) -> None:
    ids = _fitted(reg, tenant)
    rec = reg.create_tissue_table(
        tenant,
        "lung-biopsy",
        "lung-fit/1",
        {"chest-wall": ids["wall-fit"], "tumour": "tumour-fit"},
        created_by="k2",
        note="per-tissue fits",
    )
    again = reg.get_by_id(rec.id, tenant)  # re-read: the hash check passes, nothing lost
    assert again == rec
    assert (rec.name, rec.version, rec.model) == ("lung-biopsy", 1, LUNG)
    assert rec.tissues == (TissueEntry("chest-wall", WALL), TissueEntry("tumour", TUMOUR))
    assert rec.lineage.source == "tissue-table" and rec.lineage.note == "per-tissue fits"
    assert rec.lineage.sources == {
        "default": ids["lung-fit"],
        "chest-wall": ids["wall-fit"],
        "tumour": ids["tumour-fit"],
    }
    # The stored table evaluates like the table built by hand from the source models.
    path = SegmentPath([20.0, 30.0], [0.005, 0.015])
    bounds = [TissueInterval(0, 6, "chest-wall"), TissueInterval(6, 50, "tumour")]
    ev = evaluate_tissues(path, again.tissue_table, bounds).evaluation
    assert ev.profile.n_mN[-1] == TUMOUR.pierce_force_rot_mN
    assert ev.max_normal_force_mN_per_mm > evaluate(path, LUNG).max_normal_force_mN_per_mm


@pytest.mark.parametrize(
    ("default", "tissues", "error", "message"),
    [
        ("lung-fit", {"tumour": "no-such-set"}, InvalidReferenceError, "tissue 'tumour'"),
        ("lung-fit", {"tumour": "shear-double"}, InvalidReferenceError, "of one kind"),
        ("lung-fit", {}, InvalidReferenceError, "at least one named tissue"),
        ("lung-fit", {"default": "wall-fit"}, InvalidReferenceError, "default entry"),
        ("lung-fit", {"Tumour": "wall-fit"}, InvalidReferenceError, "tissue name"),
        ("lung-fit", {"old": "old-fit/1"}, InvalidReferenceError, "deprecated"),
    ],
)
def test_bad_tables_are_refused_and_store_nothing(
    reg: ParameterSetRegistry,
    tenant: str,
    default: str,
    tissues: dict[str, str],
    error: type[Exception],
    message: str,
) -> None:
    _fitted(reg, tenant)
    old = reg.create(tenant, "old-fit", WALL, FIT, created_by="k1")
    reg.create(tenant, "old-fit", WALL, FIT, created_by="k1")
    reg.deprecate(tenant, old.id, actor="k1")
    before = [r.id for r in reg.list_versions(tenant, include_deprecated=True, limit=100).items]
    with pytest.raises(error, match=message):
        reg.create_tissue_table(tenant, "lung-biopsy", default, tissues, created_by="k2")
    after = [r.id for r in reg.list_versions(tenant, include_deprecated=True, limit=100).items]
    assert after == before


def test_tables_do_not_nest_and_presets_names_stay_reserved(
    reg: ParameterSetRegistry, tenant: str
) -> None:
    _fitted(reg, tenant)
    reg.create_tissue_table(tenant, "t1", "lung-fit", {"tumour": "tumour-fit"}, created_by="k")
    with pytest.raises(InvalidReferenceError, match="has a tissue table itself"):
        reg.create_tissue_table(tenant, "t2", "lung-fit", {"x": "t1"}, created_by="k")
    with pytest.raises(ParameterSetConflictError, match="literature preset"):
        reg.create_tissue_table(
            tenant, "shear-single", "lung-fit", {"tumour": "tumour-fit"}, created_by="k"
        )
    with pytest.raises(InvalidReferenceError, match="appears twice"):
        reg.create(
            tenant,
            "dup",
            LUNG,
            FIT,
            created_by="k",
            tissues=[TissueEntry("a", WALL), TissueEntry("a", TUMOUR)],
        )


# ------------------------------------------------------------------------------ HTTP


@pytest.fixture
def client(service_settings: None) -> Iterator[TestClient]:
    from api.fitting_app import create_app

    with TestClient(create_app()) as c:
        yield c


def _params(model: FrictionModel) -> dict[str, Any]:
    from schemas.forcemodel import FrictionParameters

    return FrictionParameters.from_model(model).model_dump(mode="json")


def test_tissue_tables_and_tagged_datasets_over_http(
    client: TestClient, tenant: str, api_key: Callable[..., str]
) -> None:
    auth = {"Authorization": "Bearer " + api_key(tenant, "models:read,models:write")}
    dataset = {
        "name": "tumour-bench",
        "tissue": "tumour",
        "runs": [
            {
                "run_id": "r1",
                "segments": [{"length_mm": 30, "curvature_per_mm": 0.01, "spinning": False}],
                "shear_depth_mm": 20,
            }
        ],
    }
    r = client.post("/v1/datasets", json=dataset, headers=auth)
    assert r.status_code == 201, r.text
    assert r.json()["tissue"] == "tumour"
    content = client.get(f"/v1/datasets/{r.json()['id']}/content", headers=auth).json()
    assert content["tissue"] == "tumour"
    bad = client.post("/v1/datasets", json={**dataset, "tissue": "Tumour!"}, headers=auth)
    assert bad.status_code == 422 and bad.json()["type"] == PROBLEM_BASE + "validation-error"

    ids = {}
    for name, model in (("lung-m", LUNG), ("tumour-m", TUMOUR)):
        r = client.post(
            "/v1/parameter-sets", json={"name": name, "parameters": _params(model)}, headers=auth
        )
        assert r.status_code == 201, r.text
        ids[name] = r.json()["id"]
    r = client.post(
        "/v1/parameter-sets/tissue-tables",
        json={"name": "biopsy", "default": "lung-m/1", "tissues": {"tumour": "tumour-m"}},
        headers=auth,
    )
    assert r.status_code == 201, r.text
    table = r.json()
    assert r.headers["location"] == f"/v1/parameter-sets/{table['id']}"
    assert table["parameters"] == _params(LUNG)
    assert table["tissues"] == {"tumour": _params(TUMOUR)}
    assert table["lineage"]["source"] == "tissue-table"
    assert table["lineage"]["sources"] == {"default": ids["lung-m"], "tumour": ids["tumour-m"]}
    assert client.get(f"/v1/parameter-sets/{table['id']}", headers=auth).json() == table

    before = client.get("/v1/parameter-sets", headers=auth).json()["items"]
    for body, field in (
        ({"name": "b2", "default": "lung-m", "tissues": {"tumour": "nope"}}, "tissue 'tumour'"),
        ({"name": "b2", "default": "lung-m", "tissues": {"t": "shear-double"}}, "of one kind"),
        ({"name": "b2", "default": "lung-m", "tissues": {}}, "tissues"),
    ):
        r = client.post("/v1/parameter-sets/tissue-tables", json=body, headers=auth)
        assert r.status_code == 422, r.text
        assert r.headers["content-type"].startswith("application/problem+json")
        assert field in r.text
    # Inline tables through the manual route: the kinds must agree there too.
    mixed = {
        "name": "b3",
        "parameters": _params(LUNG),
        "tissues": {"t": _params(PRESETS["shear-double"])},
    }
    r = client.post("/v1/parameter-sets", json=mixed, headers=auth)
    assert r.status_code == 422 and "of one kind" in r.text
    assert client.get("/v1/parameter-sets", headers=auth).json()["items"] == before
    inline = {**mixed, "tissues": {"tumour": _params(TUMOUR)}}
    r = client.post("/v1/parameter-sets", json=inline, headers=auth)
    assert r.status_code == 201, r.text
    assert r.json()["tissues"] == {"tumour": _params(TUMOUR)}
    assert r.json()["lineage"]["source"] == "manual"


@pytest.mark.slow
def test_a_fit_of_a_tagged_dataset_records_the_tissue(
    redis_client: redis.Redis, tenant: str
) -> None:
    from schemas.fitting import FitRequest, canonical_runs_json
    from services.fitting.synthetic import SynthConfig, simulate_dataset
    from services.jobs.fit_job import execute_fit_job
    from services.stores.datasets import DatasetStore, FitJobStore

    keys = RedisKeys(f"test{uuid.uuid4().hex[:8]}")
    runs = simulate_dataset(SynthConfig(n_runs=2, seed=3, model=PRESETS["force-single"]))
    datasets = DatasetStore(redis_client, keys)
    meta = datasets.create(
        tenant, name="tumour-bench", description=None, runs=runs,
        canonical_runs=canonical_runs_json(runs), upload_format="json", provenance=None,
        created_by="k", tissue="tumour",
    )  # fmt: skip
    jobs = FitJobStore(redis_client, keys)
    req = FitRequest(
        dataset_id=meta.id, method="force-single", parameter_set_name="tumour-fit",
        n_permutations=10, n_starts=1,
    )  # fmt: skip
    job = jobs.create(tenant, req, created_by="k")
    reg = ParameterSetRegistry(redis_client, keys)
    status = execute_fit_job(
        tenant, job.id, jobs=jobs, datasets=datasets, registry=reg, max_attempts=1,
        max_time_limit_s=60.0,
    )  # fmt: skip
    assert status == "succeeded"
    rec = reg.resolve("tumour-fit", tenant)
    assert rec.lineage.source == "fit" and rec.lineage.tissue == "tumour"
    assert rec.lineage.dataset_id == meta.id and rec.tissues == ()
