"""``capstan plan --plots DIR`` and ``capstan evaluate --plot FILE`` as real subprocesses."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from services.plots import COST_SIZE_PX, EVALUATION_SIZE_PX, PATHS_SIZE_PX, PROFILE_SIZE_PX

REPO = Path(__file__).resolve().parents[1]
PATH_EXAMPLE = REPO / "examples" / "paths" / "fig4c_curve_near_base.json"
SCENE_EXAMPLE = REPO / "examples" / "scenes" / "random_spheres_env0.json"


def capstan(*args: str, timeout_s: float = 180) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "services.cli.main", *args],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=timeout_s,
    )


def assert_picture(path: Path, size: tuple[int, int]) -> None:
    with Image.open(path) as img:
        img.load()
        assert (img.format, img.size) == ("PNG", size)
        rgb = np.asarray(img.convert("RGB"))
    assert len(np.unique(rgb.reshape(-1, 3), axis=0)) > 50
    assert np.mean(np.all(rgb > 250, axis=-1)) < 0.97


def test_evaluate_plot_keeps_the_json_contract(tmp_path: Path) -> None:
    plain = capstan("evaluate", str(PATH_EXAMPLE))
    out = tmp_path / "sub" / "profile.png"
    r = capstan("evaluate", str(PATH_EXAMPLE), "--plot", str(out))
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout) == json.loads(plain.stdout)
    assert_picture(out, EVALUATION_SIZE_PX)


@pytest.mark.parametrize(
    ("target", "message"),
    [("profile.jpg", "must end in .png, .svg, .pdf"), ("/proc/capstan/p.png", "cannot write")],
)
def test_evaluate_plot_errors_are_one_line(tmp_path: Path, target: str, message: str) -> None:
    dest = target if target.startswith("/") else str(tmp_path / target)
    r = capstan("evaluate", str(PATH_EXAMPLE), "--plot", dest)
    assert r.returncode == 2
    assert r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: ") and message in lines[0], r.stderr


@pytest.mark.slow
def test_plan_plots(tmp_path: Path) -> None:
    plots = tmp_path / "plots"
    result = tmp_path / "result.json"
    r = capstan(
        "plan", str(SCENE_EXAMPLE), "--time-limit", "2", "--quiet",
        "--out", str(result), "--plots", str(plots),
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert json.loads(result.read_text())["solutions"], "the example scene has solutions"
    assert_picture(plots / "paths.png", PATHS_SIZE_PX)
    assert_picture(plots / "profile.png", PROFILE_SIZE_PX)
    assert_picture(plots / "cost.png", COST_SIZE_PX)
