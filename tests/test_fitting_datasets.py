"""Dataset formats: JSON schema validation, CSV (long table / per-run), errors, content hash."""

from __future__ import annotations

from typing import Any

import pytest
from pydantic import ValidationError

from schemas.fitting import (
    DatasetIn,
    DatasetValidationError,
    ManualParameters,
    content_sha256,
    dataset_to_runs,
    run_from_domain,
)
from services.fitting.csvio import CsvDatasetError, parse_csv_runs, runs_to_csv
from services.fitting.runs import RunData
from services.fitting.synthetic import SynthConfig, simulate_dataset


def _runs(n: int = 3) -> list[RunData]:
    return simulate_dataset(SynthConfig(n_runs=n, seed=4))


def _dataset_json(n: int = 3) -> dict[str, Any]:
    return DatasetIn(name="d", runs=[run_from_domain(r) for r in _runs(n)]).model_dump(mode="json")


def test_json_round_trip_and_format_independent_hash() -> None:
    runs = _runs()
    ds = DatasetIn.model_validate(_dataset_json())
    back = dataset_to_runs(ds)
    csv_back = parse_csv_runs([("all.csv", runs_to_csv(runs).encode())])
    assert content_sha256(back) == content_sha256(runs) == content_sha256(csv_back)
    changed = _dataset_json()
    changed["runs"][0]["force_samples"]["force_mN"][5] += 1e-9
    assert content_sha256(dataset_to_runs(DatasetIn.model_validate(changed))) != content_sha256(
        runs
    )


def test_json_errors_name_the_field() -> None:
    data = _dataset_json()
    data["runs"][1]["force_samples"]["depth_mm"][17] = -1.0
    data["runs"][2]["run_id"] = data["runs"][0]["run_id"]
    with pytest.raises(DatasetValidationError) as e:
        dataset_to_runs(DatasetIn.model_validate(data))
    fields = [err["field"] for err in e.value.errors]
    assert "body.runs[1].force_samples.depth_mm[17]" in fields
    assert "body.runs[2].run_id" in fields
    data = _dataset_json()
    data["runs"][0]["segments"][1]["curvature_per_mm"] = float("nan")
    data["runs"][0]["extra"] = 1
    with pytest.raises(ValidationError) as ve:
        DatasetIn.model_validate(data)
    locs = {tuple(err["loc"]) for err in ve.value.errors()}
    assert ("runs", 0, "segments", 1, "curvature_per_mm") in locs
    assert ("runs", 0, "extra") in locs
    data = _dataset_json()
    data["runs"][0]["shear_depth_mm"] = 400.0
    with pytest.raises(DatasetValidationError) as e:
        dataset_to_runs(DatasetIn.model_validate(data))
    assert e.value.errors[0]["field"] == "body.runs[0].shear_depth_mm"


def test_csv_per_run_files_and_long_table() -> None:
    runs = _runs(2)
    per_run = []
    for r in runs:
        text = runs_to_csv([r])
        lines = [",".join(line.split(",")[1:]) for line in text.splitlines()]  # drop `run`
        per_run.append((f"{r.run_id}.csv", ("\n".join(lines) + "\n").encode()))
    parsed = parse_csv_runs(per_run)
    assert [r.run_id for r in parsed] == [r.run_id for r in runs]
    assert content_sha256(parsed) == content_sha256(runs)


def _csv_error(text: str, name: str = "t.csv") -> list[dict[str, str]]:
    with pytest.raises(CsvDatasetError) as e:
        parse_csv_runs([(name, text.encode())])
    return e.value.errors


HEADER = (
    "run,kind,length_mm,curvature_per_mm,spinning,depth_mm,force_mN,shear_status,shear_depth_mm\n"
)


def test_csv_errors_name_row_and_column() -> None:
    good = HEADER + "a,segment,20,0,true,,,,\na,segment,30,0.018,false,,,,\na,sample,,,,1.0,120,,\n"
    assert parse_csv_runs([("t.csv", good.encode())])[0].path_length_mm == 50.0
    errs = _csv_error(good + "a,sample,,,,0.5,130,,\n")  # depth decreases on row 5
    assert errs[0]["field"] == "t.csv:5:depth_mm" and "decreases" in errs[0]["message"]
    errs = _csv_error(good.replace("120", "inf"))
    assert errs[0]["field"] == "t.csv:4:force_mN"
    errs = _csv_error(good.replace("false", "maybe"))
    assert errs[0]["field"] == "t.csv:3:spinning"
    errs = _csv_error(good.replace(",segment,20,0,true,,,,", ",segment,20,0,true,,5,,"))
    assert errs[0]["field"] == "t.csv:2:force_mN" and "empty" in errs[0]["message"]
    errs = _csv_error(HEADER.replace("force_mN", "force_N") + "a,segment,1,0,true,,,,\n")
    assert errs[0]["field"] == "t.csv:1:force_N" and "unknown column" in errs[0]["message"]
    errs = _csv_error(good + "a,outcome,,,,,,sheared,80\n")  # beyond the 50 mm path
    assert errs[0]["field"] == "t.csv:5:shear_depth_mm"
    errs = _csv_error(good + "a,bogus,,,,,,,\n")
    assert errs[0]["field"] == "t.csv:5:kind"
    errs = _csv_error(b"\xff\xfe".decode("latin-1"))
    assert errs  # not UTF-8 / no header


def test_manual_parameters_are_validated() -> None:
    base = dict(
        kind="double",
        pierce_force_rot_mN=80.0,
        pierce_force_norot_mN=170.0,
        mu_rot=0.2,
        mu_norot=0.25,
        f_c_rot_mN_per_mm=47.0,
        f_c_norot_mN_per_mm=47.0,
    )
    assert ManualParameters(**base).to_model().is_double  # type: ignore[arg-type]
    for change, needle in (
        ({"pierce_force_rot_mN": 200.0}, "pierce_force_rot_mN <= pierce_force_norot_mN"),
        ({"mu_rot": 0.3}, "mu_rot <= mu_norot"),
        ({"mu_rot": 0.0}, "strictly positive"),
        ({"pierce_force_norot_mN": 2e6}, "plausible maximum"),
    ):
        with pytest.raises(ValidationError, match=needle):
            ManualParameters(**{**base, **change})  # type: ignore[arg-type]
