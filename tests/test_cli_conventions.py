"""Conventions of the ``capstan`` command line: ``--version``, ``-h``, a quiet plan's result."""

from __future__ import annotations

import json
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import pytest

from schemas.planning import PlanOutcome

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "examples" / "scenes" / "random_spheres_env0.json"


def _capstan(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "services.cli.main", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_version_is_the_installed_distributions_and_h_is_help() -> None:
    proc = _capstan("--version")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"capstan {version('capstan')}"
    short, long = _capstan("-h"), _capstan("--help")
    assert short.returncode == long.returncode == 0
    assert short.stdout == long.stdout
    assert "--version" in long.stdout and "-h, --help" in long.stdout


@pytest.mark.slow
def test_a_quiet_plan_without_out_prints_its_result_on_stdout() -> None:
    proc = _capstan("plan", str(SCENE), "--time-limit", "0.2", "--seed", "1", "--quiet")
    assert proc.returncode == 0, proc.stderr
    outcome = PlanOutcome.model_validate_json(proc.stdout)
    assert outcome.status == "succeeded" and outcome.solutions
    assert json.loads(proc.stdout)["solutions"][0]["frame"] == "LPS"
    assert proc.stderr.strip() == ""  # quiet: the result is the only output
