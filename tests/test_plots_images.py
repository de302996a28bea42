"""services.plots: the PNGs exist, decode, have the documented size and show the heat map;
the profile placement along the drawn path matches the force model."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from schemas.planning import PlanOutcome, Progress
from services.anatomy.ingest import Anatomy, load_mesh
from services.forcemodel.evaluate import evaluate
from services.forcemodel.path import SegmentPath
from services.forcemodel.presets import get_preset
from services.plots import (
    COST_SIZE_PX,
    EVALUATION_SIZE_PX,
    PATHS_SIZE_PX,
    PROFILE_SIZE_PX,
    force_along,
    plan_plots,
    planar_centreline,
    plot_evaluation,
    sample_profile,
)
from tests.viewer_data import anatomy_files, arc_solution, problem, sample_solutions


def pixels(path: Path, size: tuple[int, int]) -> np.ndarray:
    with Image.open(path) as img:
        img.load()
        assert img.format == "PNG"
        assert img.size == size
        rgb = np.asarray(img.convert("RGB"))
    # Not blank: a real picture has many colours and is far from all white.
    assert len(np.unique(rgb.reshape(-1, 3), axis=0)) > 50
    assert np.mean(np.all(rgb > 250, axis=-1)) < 0.97
    return rgb


def warm(rgb: np.ndarray) -> int:
    """Pixels in the light (high-force) half of inferno: orange to yellow."""
    r, g, b = (rgb[..., i].astype(int) for i in range(3))
    return int(np.count_nonzero((r > 200) & (g > 90) & (b < 90)))


def outcome(solutions: list, elapsed_s: float = 4.0) -> PlanOutcome:
    return PlanOutcome(
        status="succeeded" if solutions else "no_solution",
        message="time limit reached",
        solutions=solutions,
        progress=Progress(
            elapsed_s=elapsed_s,
            iterations=12345,
            restarts=2,
            solution_count=len(solutions),
            best_max_normal_force_mN_per_mm=None,
            best_length_mm=None,
        ),
    )


def anatomy() -> Anatomy:
    return Anatomy.from_structures(
        [
            load_mesh(data, name, role=role, structure=s, max_triangles=100_000)  # type: ignore[arg-type]
            for name, data, role, s in anatomy_files()
        ]
    )


def test_plan_plots_with_anatomy(tmp_path: Path) -> None:
    written = plan_plots(outcome(sample_solutions()), problem(), anatomy(), tmp_path / "plots")
    assert [p.name for p in written] == ["paths.png", "profile.png", "cost.png"]
    paths = pixels(written[0], PATHS_SIZE_PX)
    # The first (worst) solution sets the top of the shared scale: light tube pixels.
    assert warm(paths) > 100
    pixels(written[1], PROFILE_SIZE_PX)
    pixels(written[2], COST_SIZE_PX)


def test_plan_plots_without_solutions_or_force(tmp_path: Path) -> None:
    for p in plan_plots(outcome([]), problem(), None, tmp_path / "none"):
        assert p.stat().st_size > 0
        Image.open(p).verify()
    sol = sample_solutions()[0].model_copy(update={"profile": None})
    written = plan_plots(outcome([sol]), problem(), None, tmp_path / "length")
    rgb = pixels(written[0], PATHS_SIZE_PX)
    assert warm(rgb) == 0  # no force model: paths are drawn grey, not as a heat map


def test_plot_evaluation(tmp_path: Path) -> None:
    model = get_preset("shear-double")
    path = SegmentPath(length_mm=[30.0, 40.0, 30.0], curvature_per_mm=[0.0, 0.02, 0.0])
    ev = evaluate(path, model)
    out = plot_evaluation(path, ev, model, tmp_path / "one.png")
    rgb = pixels(out, EVALUATION_SIZE_PX)
    assert warm(rgb) > 50
    with pytest.raises(ValueError, match="must end in"):
        plot_evaluation(path, ev, model, tmp_path / "one.jpg")


def test_sample_profile_takes_the_next_segment_at_a_jump() -> None:
    s = np.array([0.0, 10.0, 10.0, 30.0])
    f = np.array([5.0, 3.0, 0.0, 0.0])  # a curved segment, then a straight one
    got = sample_profile(s, f, np.array([-1.0, 0.0, 5.0, 10.0, 20.0, 31.0]))
    assert got.tolist() == [5.0, 5.0, 4.0, 0.0, 0.0, 0.0]


def test_force_along_a_real_solution_matches_the_model() -> None:
    segments = [(20.0, 0.0), (30.0, 0.015), (25.0, 0.0), (10.0, 0.01)]
    sol = arc_solution(0, 0.1, segments)
    values = force_along(sol)
    assert values is not None and len(values) == len(sol.points_mm)
    pts = np.asarray(sol.points_mm)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    # Straight stretches carry no normal force; on arcs f_perp = k * n (the model's own n).
    model = get_preset("shear-double")
    ev = evaluate(SegmentPath([a for a, _ in segments], [k for _, k in segments]), model)
    starts = np.cumsum([0.0] + [a for a, _ in segments])
    for i, (length, k) in enumerate(segments):
        inside = (s > starts[i] + 0.6) & (s < starts[i] + length - 0.6)
        if k == 0:
            assert np.all(values[inside] == 0.0)
        else:
            n = np.interp(s[inside], ev.profile.s_mm, ev.profile.n_mN)
            assert np.allclose(values[inside], k * n, rtol=2e-3)
    assert values.max() == pytest.approx(sol.cost.max_normal_force_mN_per_mm, rel=1e-3)


def test_planar_centreline_is_the_exact_arc() -> None:
    k, length = 0.02, 60.0
    pts, s = planar_centreline(SegmentPath([10.0, length], [0.0, k]))
    assert s[-1] == pytest.approx(10.0 + length)
    a = k * length
    # From (0, 10) heading +y, bending toward +x: centre at (1/k, 10).
    expected = np.array([(1 - math.cos(a)) / k, 10.0 + math.sin(a) / k])
    assert np.allclose(pts[-1], expected, atol=1e-9)
    chords = np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()
    assert chords == pytest.approx(10.0 + length, rel=1e-4)
