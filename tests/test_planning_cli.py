"""``capstan plan`` as a real process: results file, exit codes, one-line errors."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
from pathlib import Path

import pytest

from schemas.planning import PlanningProblem, Solution
from tests.test_planning_support import check_solution

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "examples" / "scenes" / "random_spheres_env0.json"


def _plan(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "services.cli.main", "plan", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=120,
    )


def _one_line_error(proc: subprocess.CompletedProcess[str]) -> str:
    # a process that found no cached kernels says it compiled them (an info line, not an error)
    lines = [
        line
        for line in proc.stderr.splitlines()
        if line.strip() and not line.startswith("compiled planner kernels")
    ]
    assert "Traceback" not in proc.stderr
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("Error: ")
    return lines[0]


@pytest.mark.slow
def test_plan_writes_every_improved_certified_solution(tmp_path: Path) -> None:
    out = tmp_path / "result.json"
    proc = _plan(str(SCENE), "--time-limit", "0.4", "--objective", "force",
                 "--parameter-set", "shear-double", "--seed", "5", "--out", str(out))  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(out.read_text())
    assert doc["status"] == "succeeded"
    sols = [Solution.model_validate(s) for s in doc["solutions"]]
    assert len(sols) >= 2
    scene = json.loads(SCENE.read_text())
    scene.update(time_limit_s=0.4, objective="force", seed=5)
    problem = PlanningProblem.model_validate(scene)
    forces = [float(s.cost.max_normal_force_mN_per_mm or 0.0) for s in sols]
    assert all(s.cost.max_normal_force_mN_per_mm is not None for s in sols)
    assert all(b < a for a, b in itertools.pairwise(forces))
    for s in sols:
        assert check_solution(s, problem) == []
    assert "solution 0 at" in proc.stderr  # plain progress lines when not on a terminal


def _scene_with(tmp_path: Path, **changes: object) -> Path:
    doc = json.loads(SCENE.read_text())
    doc.update(changes)
    p = tmp_path / "scene.json"
    p.write_text(json.dumps(doc))
    return p


@pytest.mark.slow
@pytest.mark.parametrize(
    ("changes", "fragment"),
    [
        ({"spheres": [{"center_mm": [60.0, 55.0, 119.0], "radius_mm": 3.0}]}, "target"),
        ({"needle": {"kappa_max_per_mm": 0.0}}, "kappa_max_per_mm"),
        (
            {"meshes": [{"path": "missing.stl", "role": "obstacle", "structure": "x"}]},
            "missing.stl",
        ),
        ({"insertion": {"position_mm": [50.0, 50.0, 0.0], "max_angle_deg": 120}}, "max_angle_deg"),
    ],
)
def test_invalid_scenes_exit_2_with_one_clear_line(
    tmp_path: Path, changes: dict[str, object], fragment: str
) -> None:
    proc = _plan(str(_scene_with(tmp_path, **changes)), "--time-limit", "0.2")
    assert proc.returncode == 2
    assert fragment in _one_line_error(proc)


@pytest.mark.slow
def test_nan_and_unknown_parameter_set_and_missing_file(tmp_path: Path) -> None:
    bad = tmp_path / "nan.json"
    bad.write_text(SCENE.read_text().replace('"seed": 0', '"seed": NaN'))
    proc = _plan(str(bad))
    assert proc.returncode == 2 and "NaN" in _one_line_error(proc)
    proc = _plan(str(SCENE), "--parameter-set", "no-such-set")
    assert proc.returncode == 2 and "no-such-set" in _one_line_error(proc)
    proc = _plan(str(tmp_path / "absent.json"))
    assert proc.returncode == 2 and "cannot read" in _one_line_error(proc)


@pytest.mark.slow
def test_infeasible_scene_exits_3_with_no_solution(tmp_path: Path) -> None:
    scene = _scene_with(
        tmp_path,
        spheres=[],
        workspace={"min_mm": [40.0, 40.0, -5.0], "max_mm": [60.0, 60.0, 130.0]},
        insertion={
            "position_mm": [50.0, 50.0, 0.0],
            "direction": [0.0, 0.0, -1.0],
            "max_angle_deg": 10.0,
        },
        target={"position_mm": [50.0, 50.0, 120.0], "approach_direction": [0.0, 0.0, 1.0]},
    )
    out = tmp_path / "r.json"
    proc = _plan(str(scene), "--time-limit", "0.3", "--out", str(out))
    assert proc.returncode == 3, proc.stderr
    doc = json.loads(out.read_text())
    assert doc["status"] == "no_solution" and doc["solutions"] == []
