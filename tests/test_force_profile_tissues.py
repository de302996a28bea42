"""Tissue intervals through ``POST /v1/force-profiles`` (in-process, private Redis) and
``capstan evaluate --tissues`` (a real subprocess): the numbers are the library's."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import redis
from fastapi.testclient import TestClient

from api.problems import PROBLEM_BASE
from schemas.forcemodel import FrictionParameters, TissuesAlongIn, tissue_table
from services.forcemodel import SegmentPath, evaluate_tissues, get_preset
from services.forcemodel.model import FrictionModel
from services.forcemodel.tissues import TissueInterval, TissueTable
from services.stores.keys import get_keys
from services.stores.parameter_sets import Lineage, ParameterSetRegistry, TissueEntry

REPO = Path(__file__).resolve().parents[1]
PATH = {
    "segments": [
        {"length_mm": 40.0, "curvature_per_mm": 0.0},
        {"length_mm": 30.0, "curvature_per_mm": 0.012},
    ]
}
LUNG = FrictionModel.single(120.0, 0.02, 300.0, shear_force_mN_per_mm=8.0)
TUMOUR = FrictionModel.single(400.0, 0.3, 40.0, shear_force_mN_per_mm=30.0)
INTERVALS = [
    {"s_start_mm": 0.0, "s_end_mm": 55.0, "tissue": "default"},
    {"s_start_mm": 55.0, "s_end_mm": 70.0, "tissue": "tumour"},
]


@pytest.fixture
def client(service_settings: None) -> Iterator[TestClient]:
    from api.planning_app import create_app

    with TestClient(create_app(), raise_server_exceptions=False) as c:
        yield c


def _expected() -> Any:
    return evaluate_tissues(
        SegmentPath([40.0, 30.0], [0.0, 0.012]),
        TissueTable(default=LUNG, tissues={"tumour": TUMOUR}),
        [TissueInterval(0.0, 55.0, "default"), TissueInterval(55.0, 70.0, "tumour")],
    )


def test_force_profiles_take_tissue_intervals(
    client: TestClient, tenant: str, api_key: Callable[..., str], redis_client: redis.Redis
) -> None:
    auth = {"Authorization": "Bearer " + api_key(tenant, "models:read")}
    want = _expected()
    lung = FrictionParameters.from_model(LUNG).model_dump(mode="json")
    tumour = FrictionParameters.from_model(TUMOUR).model_dump(mode="json")
    inline = {
        "path": PATH,
        "friction": lung,
        "tissues": {"tumour": tumour},
        "tissue_intervals": INTERVALS,
    }
    r = client.post("/v1/force-profiles", json=inline, headers=auth)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["max_normal_force_mN_per_mm"] == want.evaluation.max_normal_force_mN_per_mm
    assert out["insertion_force_mN"] == want.evaluation.insertion_force_mN
    assert out["profile"]["n_mN"] == want.evaluation.profile.n_mN.tolist()
    assert out["profile"]["tissue"] == want.sample_tissue()
    assert out["profile"]["tissue"][0] == "default" and out["profile"]["tissue"][-1] == "tumour"
    assert out["tip_tissue"] == "tumour" and out["tissues"] == {"tumour": tumour}
    assert out["force_margin"] == want.force_margin

    # The same table stored as a parameter set is used when the request references it.
    reg = ParameterSetRegistry(redis_client, get_keys())
    reg.create(
        tenant, "biopsy", LUNG, Lineage(source="manual"), created_by="k",
        tissues=[TissueEntry("tumour", TUMOUR)],
    )  # fmt: skip
    by_ref = {"path": PATH, "parameter_set": "biopsy", "tissue_intervals": INTERVALS}
    r = client.post("/v1/force-profiles", json=by_ref, headers=auth)
    assert r.status_code == 200, r.text
    assert r.json()["profile"]["n_mN"] == out["profile"]["n_mN"]
    assert r.json()["parameter_set"]["ref"] == "biopsy/1"

    gap = [INTERVALS[0], {**INTERVALS[1], "s_start_mm": 56.0}]
    for body, field, words in (
        ({**inline, "tissue_intervals": gap}, "body.tissue_intervals", "contiguous"),
        ({**inline, "tissues": {}}, "body.tissue_intervals", "unknown tissue 'tumour'"),
        (
            {**inline, "tissues": {"tumour": get_preset_params("shear-double")}},
            "body.tissues",
            "of one kind",
        ),
        ({**by_ref, "tissues": {"tumour": tumour}}, "body", "tissues go with inline friction"),
        (
            {**inline, "tissue_intervals": [{**INTERVALS[0], "s_end_mm": 70.0, "tissue": "X"}]},
            "body.tissue_intervals",
            "pattern",
        ),
    ):
        r = client.post("/v1/force-profiles", json=body, headers=auth)
        assert r.status_code == 422, r.text
        problem = r.json()
        assert problem["type"] == PROBLEM_BASE + "validation-error"
        assert problem["errors"][0]["field"].startswith(field), problem
        assert words in r.text, r.text


def get_preset_params(name: str) -> dict[str, Any]:
    return FrictionParameters.from_model(get_preset(name)).model_dump(mode="json")


def test_cli_evaluate_with_a_tissue_file(tmp_path: Path) -> None:
    # In-process (the same command function a subprocess runs; tests/test_cli_evaluate.py
    # covers the process contract), so no second interpreter start.
    from typer.testing import CliRunner

    from services.cli.main import app

    path_file = REPO / "examples" / "paths" / "fig4c_curve_near_tip.json"
    tissue_file = REPO / "examples" / "tissues" / "fig4c_tumour_at_tip.json"
    runner = CliRunner()
    res = runner.invoke(
        app, ["evaluate", str(path_file), "-p", "shear-double", "--tissues", str(tissue_file)]
    )
    assert res.exit_code == 0, res.stderr
    out = json.loads(res.stdout)
    along = TissuesAlongIn.model_validate_json(tissue_file.read_text())
    segs = json.loads(path_file.read_text())["segments"]
    want = evaluate_tissues(
        SegmentPath([s["length_mm"] for s in segs], [s["curvature_per_mm"] for s in segs]),
        tissue_table(get_preset("shear-double"), along.tissues),
        [iv.to_domain() for iv in along.intervals],
    )
    assert out["max_normal_force_mN_per_mm"] == want.evaluation.max_normal_force_mN_per_mm
    assert out["profile"]["n_mN"] == want.evaluation.profile.n_mN.tolist()
    assert out["profile"]["tissue"] == want.sample_tissue()
    assert out["tip_tissue"] == "tumour" and out["force_margin"] == want.force_margin

    short = tmp_path / "short.json"
    data = json.loads(tissue_file.read_text())
    data["intervals"][-1]["s_end_mm"] = 90.0
    short.write_text(json.dumps(data))
    res2 = runner.invoke(app, ["evaluate", str(path_file), "--tissues", str(short)])
    assert res2.exit_code == 2 and res2.stdout == ""
    assert res2.stderr.count("\n") == 1 and "cover the whole path" in res2.stderr
