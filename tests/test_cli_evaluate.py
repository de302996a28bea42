"""``capstan evaluate`` as other tools call it: a real subprocess of the installed CLI."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from services.forcemodel.evaluate import evaluate
from services.forcemodel.path import SegmentPath
from services.forcemodel.presets import get_preset

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples" / "paths"


def capstan(*args: str, stdin: str | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "services.cli.main", *args],
        capture_output=True,
        text=True,
        input=stdin,
        cwd=REPO,
        timeout=120,
    )


def write(tmp_path: Path, text: str) -> str:
    p = tmp_path / "path.json"
    p.write_text(text)
    return str(p)


def test_example_paths_evaluate_like_the_library() -> None:
    files = sorted(EXAMPLES.glob("*.json"))
    assert len(files) >= 2
    for f in files:
        res = capstan("evaluate", str(f), "--parameter-set", "shear-double")
        assert res.returncode == 0, res.stderr
        assert res.stderr == ""
        out = json.loads(res.stdout)
        segs = json.loads(f.read_text())["segments"]
        path = SegmentPath(
            length_mm=[s["length_mm"] for s in segs],
            curvature_per_mm=[s["curvature_per_mm"] for s in segs],
        )
        ev = evaluate(path, get_preset("shear-double"))
        assert out["max_normal_force_mN_per_mm"] == ev.max_normal_force_mN_per_mm
        assert out["insertion_force_mN"] == ev.insertion_force_mN
        prof = out["profile"]
        assert prof["s_mm"] == ev.profile.s_mm.tolist()
        assert prof["n_mN"] == ev.profile.n_mN.tolist()
        assert prof["normal_force_mN_per_mm"] == ev.profile.normal_force_mN_per_mm.tolist()
        assert out["parameters"]["kind"] == "double"


def test_fig4c_examples_curvature_near_base_costs_more() -> None:
    costs = {}
    for name in ("fig4c_curve_near_base", "fig4c_curve_near_tip"):
        res = capstan("evaluate", str(EXAMPLES / f"{name}.json"), "-p", "shear-double")
        assert res.returncode == 0, res.stderr
        costs[name] = json.loads(res.stdout)["max_normal_force_mN_per_mm"]
    assert costs["fig4c_curve_near_base"] > 1.5 * costs["fig4c_curve_near_tip"]


def test_kappa_max_option_changes_chain_classification(tmp_path: Path) -> None:
    f = write(
        tmp_path,
        json.dumps(
            {
                "segments": [
                    {"length_mm": 30, "curvature_per_mm": 0},
                    {"length_mm": 30, "curvature_per_mm": 0.015},
                ]
            }
        ),
    )
    default = json.loads(capstan("evaluate", f, "-p", "shear-double").stdout)
    narrow_res = capstan("evaluate", f, "-p", "shear-double", "--kappa-max", "0.016")
    assert narrow_res.returncode == 0, narrow_res.stderr
    narrow = json.loads(narrow_res.stdout)
    assert narrow["parameters"]["kappa_max_per_mm"] == 0.016
    # With 0.016, k = 0.015 is non-rotating only: the rot chain starts at the straight part.
    assert narrow["profile"]["n_rot_mN"][-1] is None
    assert default["profile"]["n_rot_mN"][-1] == 82.8


def test_reads_stdin_and_single_models_have_no_chain_arrays() -> None:
    doc = json.dumps({"segments": [{"length_mm": 10, "curvature_per_mm": 0.01}]})
    res = capstan("evaluate", "-", "--parameter-set", "force-single", stdin=doc)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["profile"]["n_rot_mN"] is None
    assert out["profile"]["n_mN"][-1] == 122.0
    assert res.stdout.count("\n") == 1  # exactly one JSON object, one line


BAD_DOCUMENTS = [
    ('{"segments": [{"length_mm": 1.0}]}', "curvature_per_mm"),
    ('{"segments": [{"curvature_per_mm": 0.0}]}', "length_mm"),
    ('{"segments": [{"length_mm": -2.0, "curvature_per_mm": 0.0}]}', "greater than 0"),
    ('{"segments": [{"length_mm": 2.0, "curvature_per_mm": -0.01}]}', "greater than or equal"),
    ('{"segments": [{"length_mm": NaN, "curvature_per_mm": 0.0}]}', "NaN"),
    ('{"segments": [{"length_mm": 1e999, "curvature_per_mm": 0.0}]}', "finite"),
    ('{"segments": [{"length_mm": 2.0, "curvature_per_mm": Infinity}]}', "Infinity"),
    ('{"segments": []}', "at least 1"),
    ('{"segments": [{"length_mm": 2.0, "curvature_per_mm": 0.0}', "not valid JSON"),
    ("", "not valid JSON"),
    ("[1, 2]", "valid dictionary"),
    ('{"segments": "x"}', "valid list"),
    ('{"segments": [{"length_mm": "ten", "curvature_per_mm": 0}]}', "valid number"),
    ('{"segs": []}', "segments"),
    (
        '{"segments": [{"length_mm": 2.0, "curvature_per_mm": 0.0, "mu": 0.1}]}',
        "single-parameter",
    ),
    ('{"segments": [{"length_mm": 2.0, "curvature_per_mm": 0.0, "mu": -0.1}]}', "mu"),
]


@pytest.mark.parametrize(("text", "message"), BAD_DOCUMENTS)
def test_bad_documents_fail_with_one_line(tmp_path: Path, text: str, message: str) -> None:
    res = capstan("evaluate", write(tmp_path, text), "-p", "shear-double")
    assert res.returncode != 0
    assert res.stdout == ""
    lines = res.stderr.splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("Error: ")
    assert message in lines[0]
    assert "Traceback" not in res.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["evaluate", "EXAMPLE", "-p", "no-such-set"], "unknown parameter set"),
        (["evaluate", "/nonexistent/path.json"], "cannot read"),
        (["evaluate", "DIR"], "cannot read"),
        (["evaluate", "BINARY"], "not UTF-8"),
        (["evaluate", "EXAMPLE", "--kappa-max", "-0.01"], "kappa_max_per_mm must be > 0"),
        (["evaluate", "EXAMPLE", "--kappa-max", "nan"], "finite"),
        (["evaluate", "EXAMPLE", "--kappa-max", "abc"], "--kappa-max"),
        (["evaluate", "EXAMPLE", "--samples-per-mm", "0"], "samples_per_mm"),
        (["evaluate", "EXAMPLE", "--no-such-option"], "--no-such-option"),
        (["evaluate"], "Missing argument"),
        (["no-such-command"], "No such command"),
    ],
)
def test_bad_invocations_fail_with_one_line(tmp_path: Path, args: list[str], message: str) -> None:
    binary = tmp_path / "bin.json"
    binary.write_bytes(b"\xff\xfe\x00{")
    subs = {
        "EXAMPLE": str(EXAMPLES / "fig4c_curve_near_tip.json"),
        "DIR": str(tmp_path),
        "BINARY": str(binary),
    }
    res = capstan(*[subs.get(a, a) for a in args])
    assert res.returncode != 0
    assert res.stdout == ""
    lines = res.stderr.splitlines()
    assert len(lines) == 1, res.stderr
    assert message in lines[0]


def test_installed_console_script_runs() -> None:
    script = Path(sys.executable).parent / "capstan"
    if not script.exists():
        pytest.skip("console script not installed in this environment")
    res = subprocess.run(
        [
            str(script),
            "evaluate",
            str(EXAMPLES / "fig4c_curve_near_base.json"),
            "-p",
            "force-single",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert math.isfinite(out["max_normal_force_mN_per_mm"])
    assert out["max_normal_force_mN_per_mm"] > 0.0
