"""The synthetic generator follows the paper's protocol and is reproducible."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from services.fitting.runs import ShearStatus
from services.fitting.synthetic import SynthConfig, simulate_dataset
from services.forcemodel.evaluate import insertion_force_curve, shear_depth
from services.forcemodel.path import SegmentPath
from services.forcemodel.presets import get_preset

REPO = Path(__file__).resolve().parents[1]


def test_protocol_of_section_5() -> None:
    cfg = SynthConfig(n_runs=30, seed=3, shear_label_sd_mm=0.0)
    runs = simulate_dataset(cfg)
    kmax = cfg.model.kappa_max_per_mm
    spacing = 5.0 / 11.0
    n_sheared = 0
    for r in runs:
        assert r.path_length_mm == pytest.approx(150.0)
        assert r.segment_curvature_per_mm[0] == 0.0 and r.segment_spinning[0]
        assert 10.0 <= r.segment_length_mm[0] <= 100.0
        duty = r.segment_curvature_per_mm[1:] / kmax
        assert np.all((duty >= 0.70) & (duty <= 0.95)) and not r.segment_spinning[1:].any()
        assert r.force_depth_mm is not None and r.force_mN is not None
        np.testing.assert_allclose(np.diff(r.force_depth_mm), spacing, rtol=1e-9)
        path = SegmentPath(
            r.segment_length_mm, r.segment_curvature_per_mm, spinning=r.segment_spinning
        )
        true = shear_depth(path, cfg.model, 17.6)
        if true is None:
            assert r.shear_status is ShearStatus.NOT_SHEARED and r.final_depth_mm == 150.0
        else:
            n_sheared += 1
            assert r.shear_depth_mm == pytest.approx(true)  # label noise off: exact
            assert r.final_depth_mm == r.shear_depth_mm
            assert r.force_depth_mm[-1] <= true < r.force_depth_mm[-1] + spacing + 1e-9
    assert 15 <= n_sheared <= 30  # most runs of these presets shear within 150 mm


def test_noise_is_the_configured_sensor_noise_and_seeded() -> None:
    cfg = SynthConfig(n_runs=8, seed=5, force_noise_sd_mN=7.0)
    runs = simulate_dataset(cfg)
    resid = []
    for r in runs:
        path = SegmentPath(
            r.segment_length_mm, r.segment_curvature_per_mm, spinning=r.segment_spinning
        )
        assert r.force_depth_mm is not None and r.force_mN is not None
        resid.append(r.force_mN - insertion_force_curve(path, cfg.model, r.force_depth_mm))
    all_resid = np.concatenate(resid)
    assert all_resid.std() == pytest.approx(7.0, rel=0.05)
    assert abs(all_resid.mean()) < 4 * 7.0 / np.sqrt(all_resid.size)
    again = simulate_dataset(cfg)
    assert all(np.array_equal(a.force_mN, b.force_mN) for a, b in zip(runs, again, strict=True))  # type: ignore[arg-type]
    other = simulate_dataset(SynthConfig(n_runs=8, seed=6, force_noise_sd_mN=7.0))
    assert not np.array_equal(runs[0].segment_length_mm, other[0].segment_length_mm)


def test_config_validation() -> None:
    with pytest.raises(ValueError):
        SynthConfig(max_depth_mm=170.0)  # longer than the 165 mm needle
    with pytest.raises(ValueError):
        SynthConfig(duty_range=(0.9, 0.7))
    with pytest.raises(ValueError):
        SynthConfig(force_noise_sd_mN=-1.0)


def test_cli_synth_writes_a_valid_dataset(tmp_path: Path) -> None:
    out = tmp_path / "ds.json"
    cmd = [
        sys.executable,
        "-m",
        "services.cli.main",
        "synth",
        "--runs",
        "4",
        "--seed",
        "2",
        "--preset",
        "force-single",
        "-o",
        str(out),
    ]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out.read_text())
    assert len(data["runs"]) == 4
    assert (
        data["provenance"]["model"]["pierce_force_rot_mN"]
        == get_preset("force-single").pierce_force_rot_mN
    )
    fit = subprocess.run(
        [sys.executable, "-m", "services.cli.main", "fit", str(out), "-m", "force-single"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert fit.returncode == 0, fit.stderr
    result = json.loads(fit.stdout)
    assert result["parameters"]["pierce_force_rot_mN"] == pytest.approx(122.0, rel=0.05)
    bad = subprocess.run(
        [sys.executable, "-m", "services.cli.main", "synth", "--runs", "0", "-o", str(out)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "n_runs" in bad.stderr
