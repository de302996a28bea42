"""Messages an integrator meets first: a bad setting at start-up, a parameter in the wrong
unit, a path bent tighter than the needle can, a hold-out larger than the dataset, and the
command line's import cost (what it imports, not how long it takes: bench/cli_startup.py)."""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from schemas.fitting import FitRequest
from schemas.forcemodel import FrictionParameters
from services.fitting import fit as fitting
from services.forcemodel.model import FrictionModel
from services.forcemodel.presets import PRESETS, get_preset
from services.settings import SettingsError, load_settings

REPO = Path(__file__).resolve().parents[1]
PYTHON = sys.executable
BAD_REDIS_URL = {"REDIS_URL": "notaurl"}


def _env(extra: dict[str, str], tmp_path: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAPSTAN_")}
    env.pop("REDIS_URL", None)
    env.update(
        {"PYTHONPATH": str(REPO), "CAPSTAN_DATA_DIR": str(tmp_path), "XDG_DATA_HOME": str(tmp_path)}
    )
    env.update(extra)
    return env


def _assert_one_line_refusal(proc: subprocess.CompletedProcess[str], variable: str) -> None:
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"Error: invalid setting {variable}:")
    assert f"e.g. {variable}=" in lines[0]
    assert "Traceback" not in proc.stderr


def test_capstan_serve_refuses_a_malformed_redis_url_in_one_line(tmp_path: Path) -> None:
    proc = subprocess.run(
        [PYTHON, "-m", "services.cli.main", "serve"],
        env=_env(BAD_REDIS_URL, tmp_path),
        capture_output=True,
        text=True,
        timeout=120,
    )
    _assert_one_line_refusal(proc, "REDIS_URL")
    assert "redis://" in proc.stderr
    assert not (tmp_path / "redis").exists()  # nothing was started


@pytest.mark.slow
@pytest.mark.parametrize(
    "argv",
    [
        ["-m", "uvicorn", "--factory", "api.planning_app:create_app", "--port", "0"],
        ["-m", "celery", "-A", "worker.celery_app", "worker", "-Q", "planning"],
    ],
    ids=["api", "worker"],
)
def test_api_and_worker_refuse_a_bad_setting_in_one_line(argv: list[str], tmp_path: Path) -> None:
    proc = subprocess.run(
        [PYTHON, *argv],
        env=_env({"CAPSTAN_API_PORT": "eighty"}, tmp_path),
        capture_output=True,
        text=True,
        timeout=120,
    )
    _assert_one_line_refusal(proc, "CAPSTAN_API_PORT")


@pytest.mark.parametrize(
    ("url", "ok"),
    [
        ("redis://localhost:6379/0", True),
        ("rediss://:secret@cache.example:6380", True),
        ("unix:///run/redis.sock", True),
        ("notaurl", False),
        ("http://localhost:6379", False),
        ("redis://:6379/0", False),
        ("redis://localhost:port/0", False),
        ("redis://localhost:6379/zero", False),
        ("redis+sentinel://:secret@s1:26379,s2:26379/mymaster/0", True),
        ("redis+sentinel://s1:26379/", False),
    ],
)
def test_redis_url_is_checked_when_settings_load(
    url: str, ok: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("REDIS_URL", url)
    if ok:
        assert load_settings().redis_url == url
        return
    with pytest.raises(SettingsError) as info:
        load_settings()
    message = str(info.value)
    assert message.startswith("invalid setting REDIS_URL:") and "\n" not in message
    assert "secret" not in message


def _wire(name: str) -> dict[str, object]:
    return FrictionParameters.from_model(get_preset(name)).model_dump(mode="json")


@pytest.mark.parametrize(
    ("field", "value", "hint"),
    [
        ("pierce_force_rot_mN", 0.0828, "given in N? (0.0828 N = 82.8 mN)"),
        ("pierce_force_norot_mN", 171400.0, "given in µN?"),
        ("mu_rot", 23.2, "given in percent?"),
        ("shear_force_mN_per_mm", 0.0176, "given in N/mm? (0.0176 N/mm = 17.6 mN/mm)"),
        ("f_c_rot_mN_per_mm", 0.0477, "was f_c given in N/mm?"),
    ],
)
def test_parameters_in_the_wrong_unit_are_refused_with_the_likely_mistake(
    field: str, value: float, hint: str
) -> None:
    doc = {**_wire("shear-double"), field: value}
    with pytest.raises(ValidationError) as info:
        FrictionParameters.model_validate(doc)
    assert hint in str(info.value)


def test_every_preset_is_inside_the_plausible_ranges() -> None:
    for name in PRESETS:
        FrictionParameters.model_validate(_wire(name))


def test_fit_request_refuses_an_implausible_f_shear() -> None:
    with pytest.raises(ValidationError, match="given in N/mm"):
        FitRequest(
            dataset_id="d", method="shear-single", parameter_set_name="p", f_shear_mN_per_mm=0.0176
        )


@pytest.mark.parametrize("double", [False, True])
def test_every_point_of_the_fits_search_box_is_a_valid_parameter_set(double: bool) -> None:
    """The fitted parameters are monotone in each coordinate of theta, so the box's corners
    bound every set a fit can return; each must pass the wire contract."""
    lo, hi = fitting._bounds(double)
    for corner in itertools.product(*zip(lo, hi, strict=True)):
        model = fitting.theta_to_model(np.array(corner), double, 0.02, 17.6)
        FrictionParameters.model_validate(FrictionParameters.from_model(model).model_dump())
    # a start far outside every range (models are admissible for any positive value) is
    # projected into the box, so even a fit that never moves returns a valid set
    far = FrictionModel.double(1e-3, 1e7, 1e-9, 100.0, 1e12, 1e12)
    model = fitting.theta_to_model(fitting.model_to_theta(far, double), double, 0.02, None)
    FrictionParameters.model_validate(FrictionParameters.from_model(model).model_dump())


@pytest.fixture
def client(service_settings: None) -> Iterator[TestClient]:
    from api.planning_app import create_app

    with TestClient(create_app(), raise_server_exceptions=False) as c:
        yield c


def test_force_profiles_refuse_newtons_with_a_problem(
    client: TestClient, tenant: str, api_key: Callable[..., str]
) -> None:
    auth = {"Authorization": "Bearer " + api_key(tenant, "models:read")}
    body = {
        "path": {"segments": [{"length_mm": 50.0, "curvature_per_mm": 0.0}]},
        "friction": {**_wire("shear-double"), "pierce_force_rot_mN": 0.0828},
    }
    r = client.post("/v1/force-profiles", json=body, headers=auth)
    assert r.status_code == 422
    assert r.headers["content-type"].startswith("application/problem+json")
    assert "0.0828 N = 82.8 mN" in r.text


def test_force_profiles_warn_about_segments_above_kappa_max(
    client: TestClient, tenant: str, api_key: Callable[..., str]
) -> None:
    auth = {"Authorization": "Bearer " + api_key(tenant, "models:read")}
    kappa_max = 0.02
    curvatures = [0.0, 0.03, 0.02, 0.05, 0.01]
    body = {
        "path": {"segments": [{"length_mm": 10.0, "curvature_per_mm": k} for k in curvatures]},
        "friction": {**_wire("shear-double"), "kappa_max_per_mm": kappa_max},
    }
    r = client.post("/v1/force-profiles", json=body, headers=auth)
    assert r.status_code == 200, r.text
    (warning,) = r.json()["warnings"]
    assert warning["code"] == "curvature-above-kappa-max"
    assert warning["segments"] == [1, 3]  # 0.02 itself is allowed
    assert warning["excess_per_mm"] == pytest.approx([0.01, 0.03])
    assert "segment 3" in warning["message"]
    # a path the needle can follow has none
    body["path"]["segments"] = [{"length_mm": 10.0, "curvature_per_mm": 0.02}]  # type: ignore[index]
    r = client.post("/v1/force-profiles", json=body, headers=auth)
    assert r.status_code == 200 and r.json()["warnings"] == []


def test_capstan_fit_refuses_more_fit_runs_than_the_dataset_has() -> None:
    """In-process (the console script's own app): a subprocess would spend its time
    importing scipy and numba before the refusal."""
    from typer.testing import CliRunner

    from services.cli.main import app

    dataset = REPO / "examples" / "datasets" / "synthetic-35-runs.json"
    n_runs = len(json.loads(dataset.read_text())["runs"])
    res = CliRunner().invoke(app, ["fit", str(dataset), "--n-fit", "500"])
    assert res.exit_code == 2, res.output
    assert res.stdout == ""
    (line,) = res.stderr.strip().splitlines()
    assert f"only {n_runs} runs are eligible" in line and "500" in line


def test_the_command_line_root_imports_no_heavy_library(tmp_path: Path) -> None:
    code = (
        "import sys, services.cli.main\n"
        "print(' '.join(m for m in ('numpy', 'numba', 'scipy', 'fastapi', 'pydantic', 'httpx',"
        " 'redis') if m in sys.modules))"
    )
    proc = subprocess.run(
        [PYTHON, "-c", code], env=_env({}, tmp_path), capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == ""


def test_root_help_lines_match_the_commands_own_help() -> None:
    """The root help lists each lazy command from a summary kept next to its module name;
    loading every command shows whether a summary drifted from the command's docstring."""
    from services.cli.main import LAZY_COMMANDS

    for name, lazy in LAZY_COMMANDS.items():
        cmd = lazy.load(name)
        assert cmd.help is not None
        first_paragraph = " ".join(cmd.help.split("\n\n")[0].split())
        assert first_paragraph == lazy.summary, name


@pytest.fixture
def fitting_client(service_settings: None) -> Iterator[TestClient]:
    from api.fitting_app import create_app

    with TestClient(create_app(), raise_server_exceptions=False) as c:
        yield c


def test_fits_api_refuses_more_fit_runs_than_the_dataset_has(
    fitting_client: TestClient, tenant: str, api_key: Callable[..., str]
) -> None:
    from schemas.fitting import DatasetIn, run_from_domain
    from services.fitting.synthetic import SynthConfig, simulate_dataset

    auth = {"Authorization": "Bearer " + api_key(tenant, "models:read,models:write")}
    runs = simulate_dataset(SynthConfig(n_runs=4, seed=2))
    body = DatasetIn(name="few", runs=[run_from_domain(r) for r in runs])
    ds = fitting_client.post(
        "/v1/datasets", json=body.model_dump(mode="json", exclude_none=True), headers=auth
    )
    assert ds.status_code == 201, ds.text
    fit = {
        "dataset_id": ds.json()["id"],
        "method": "force-single",
        "parameter_set_name": "too-many",
        "n_fit_runs": 5,
    }
    r = fitting_client.post("/v1/fits", json=fit, headers=auth)
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    assert "only 4 runs" in r.text
    assert fitting_client.get("/v1/fits", headers=auth).json()["items"] == []  # none queued
