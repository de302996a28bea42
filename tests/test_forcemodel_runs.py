"""Commanded robot runs: insertion-force curves and predicted shearing depth (docs/science.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.forcemodel.evaluate import (
    evaluate,
    insertion_force_curve,
    peak_normal_force,
    shear_depth,
)
from services.forcemodel.model import FrictionModel
from services.forcemodel.path import SegmentPath
from services.forcemodel.presets import get_preset

SHEAR_DOUBLE = get_preset("shear-double")
KMAX = SHEAR_DOUBLE.kappa_max_per_mm


def spec_step(n_end: float, length: float, k: float, mu: float, fc: float) -> float:
    if k == 0.0:
        return n_end + mu * fc * length
    return -fc / k + (n_end + fc / k) * math.exp(mu * k * length)


def run_straight_then_curved() -> SegmentPath:
    # 20 mm spinning (straight), then 30 mm not spinning (following kappa_max).
    return SegmentPath(length_mm=[20.0, 30.0], curvature_per_mm=[0.0, KMAX], spinning=[True, False])


def test_insertion_force_matches_hand_formula() -> None:
    m = SHEAR_DOUBLE
    depths = np.array([0.0, 5.0, 20.0, 20.5, 35.0, 50.0])
    got = insertion_force_curve(run_straight_then_curved(), m, depths)
    want = []
    for d in depths:
        if d <= 20.0:  # spinning: rot parameters, straight shape
            want.append(m.pierce_force_rot_mN + m.mu_rot * m.f_c_rot_mN_per_mm * d)
        else:  # not spinning: one norot chain over the whole inserted shape
            n = spec_step(
                m.pierce_force_norot_mN, d - 20.0, KMAX, m.mu_norot, m.f_c_norot_mN_per_mm
            )
            want.append(spec_step(n, 20.0, 0.0, m.mu_norot, m.f_c_norot_mN_per_mm))
    np.testing.assert_allclose(got, want, rtol=1e-12)


def test_insertion_force_steps_up_when_spinning_stops() -> None:
    m = SHEAR_DOUBLE
    eps = 1e-9
    before, after = insertion_force_curve(run_straight_then_curved(), m, [20.0, 20.0 + eps])
    # Just before: F_p,rot + mu_rot f_c,rot 20; just after: F_p,norot + mu_norot f_c,norot 20.
    jump = (m.pierce_force_norot_mN - m.pierce_force_rot_mN) + 20.0 * (
        m.mu_norot * m.f_c_norot_mN_per_mm - m.mu_rot * m.f_c_rot_mN_per_mm
    )
    assert jump > 100.0
    assert after - before == pytest.approx(jump, rel=1e-6)
    # Single model: no step, F_ins is continuous in depth.
    single = get_preset("shear-single")
    b, a = insertion_force_curve(run_straight_then_curved(), single, [20.0, 20.0 + eps])
    assert a - b == pytest.approx(0.0, abs=1e-5)


def test_insertion_force_steps_down_when_spinning_resumes_and_is_monotone_within_state() -> None:
    run = SegmentPath(
        length_mm=[10.0, 15.0, 10.0, 15.0],
        curvature_per_mm=[0.0, KMAX, 0.0, KMAX],
        spinning=[True, False, True, False],
    )
    depths = np.linspace(0.0, 50.0, 501)
    f = insertion_force_curve(run, SHEAR_DOUBLE, depths)
    assert run.spinning is not None
    seg_at = np.minimum(np.searchsorted(np.cumsum(run.length_mm), depths), 3)
    spin_at = run.spinning[seg_at]
    same_state = spin_at[1:] == spin_at[:-1]
    assert np.all(np.diff(f)[same_state] > 0.0)
    down = np.flatnonzero(~same_state & spin_at[1:])
    assert down.size == 1 and f[down[0] + 1] < f[down[0]]


def test_full_depth_single_model_equals_final_shape_evaluation() -> None:
    model = get_preset("force-single")
    path = SegmentPath(length_mm=[12.0, 30.0, 9.0], curvature_per_mm=[0.0, 0.02, 0.008])
    f_full = insertion_force_curve(path, model, [path.total_length_mm])[0]
    assert f_full == evaluate(path, model).insertion_force_mN


def test_heterogeneous_tissue_insertion_force_uses_segment_friction() -> None:
    model = FrictionModel.single(100.0, 0.1, 10.0)  # overridden per segment below
    run = SegmentPath(
        length_mm=[30.0, 20.0],
        curvature_per_mm=[0.0, 0.02],
        mu=[0.3, 0.05],
        f_c_mN_per_mm=[20.0, 40.0],
    )
    got = insertion_force_curve(run, model, [10.0, 40.0])
    assert got[0] == pytest.approx(100.0 + 0.3 * 20.0 * 10.0, rel=1e-14)
    n_arc = spec_step(100.0, 10.0, 0.02, 0.05, 40.0)
    assert got[1] == pytest.approx(n_arc + 0.3 * 20.0 * 30.0, rel=1e-12)


def test_insertion_force_input_checks() -> None:
    run = run_straight_then_curved()
    with pytest.raises(ValueError, match="spinning"):
        insertion_force_curve(
            SegmentPath(length_mm=[1.0], curvature_per_mm=[0.0]), SHEAR_DOUBLE, [0.5]
        )
    with pytest.raises(ValueError, match="depths"):
        insertion_force_curve(run, SHEAR_DOUBLE, [51.0])
    with pytest.raises(ValueError, match="depths"):
        insertion_force_curve(run, SHEAR_DOUBLE, [-1.0])
    with pytest.raises(ValueError, match="finite"):
        insertion_force_curve(run, SHEAR_DOUBLE, [math.nan])


def test_shear_depth_single_arc_has_closed_form() -> None:
    """One arc, single model: k n(0)(d) = f_shear solves to
    d = ln((f_shear/k + f_c/k) / (F_p + f_c/k)) / (mu k)."""
    fp, mu, fc, k, f_shear = 150.0, 0.25, 30.0, 0.02, 9.0
    model = FrictionModel.single(fp, mu, fc)
    run = SegmentPath(length_mm=[200.0], curvature_per_mm=[k])
    want = math.log((f_shear / k + fc / k) / (fp + fc / k)) / (mu * k)
    got = shear_depth(run, model, f_shear)
    assert got is not None
    assert got == pytest.approx(want, abs=1e-9)
    # Threshold below k F_p: exceeded as soon as the arc is entered.
    assert shear_depth(run, model, 0.5 * k * fp) == 0.0
    # Threshold never reached on this run.
    assert shear_depth(SegmentPath(length_mm=[10.0], curvature_per_mm=[k]), model, f_shear) is None


def _brute_force_first_exceed(
    run: SegmentPath, model: FrictionModel, f: float, step: float
) -> float | None:
    depths = np.arange(step, run.total_length_mm, step)
    for d in depths:
        if peak_normal_force(run.truncated(float(d)), model) > f:
            return float(d)
    return None


@pytest.mark.parametrize("preset", ["shear-double", "force-single", "shear-single", "force-double"])
def test_shear_depth_is_first_depth_exceeding_threshold(preset: str) -> None:
    model = get_preset(preset)
    assert model.shear_force_mN_per_mm is not None
    rng = np.random.default_rng(len(preset))
    found = 0
    for _ in range(8):
        m = int(rng.integers(3, 9))
        lengths = rng.uniform(3.0, 40.0, m)
        lengths[0] = rng.uniform(10.0, 100.0)  # first straight segment, as in the paper
        curv = np.concatenate(([0.0], rng.choice([0.0, 0.3, 0.7, 0.95, 1.0], m - 1) * KMAX))
        spinning = curv < 0.5 * KMAX
        run = SegmentPath(length_mm=lengths, curvature_per_mm=curv, spinning=spinning)
        f = model.shear_force_mN_per_mm * float(rng.uniform(0.6, 1.4))
        step = 0.05
        brute = _brute_force_first_exceed(run, model, f, step)
        got = shear_depth(run, model, f)
        if brute is None:
            assert got is None or got > run.total_length_mm - step
            continue
        found += 1
        assert got is not None
        assert brute - step - 1e-9 <= got <= brute + 1e-9
        # Exceeded just after, not before (the defining property, to ~1e-9 mm).
        assert peak_normal_force(run.truncated(got + 1e-8), model) > f
        if got > 1e-8:
            assert peak_normal_force(run.truncated(got - 1e-8), model) <= f
    assert found >= 3


def test_shear_depth_uses_model_threshold_by_default() -> None:
    run = SegmentPath(length_mm=[40.0, 150.0], curvature_per_mm=[0.0, KMAX])
    assert shear_depth(run, SHEAR_DOUBLE) == shear_depth(run, SHEAR_DOUBLE, 17.6)
    with pytest.raises(ValueError, match="f_shear"):
        shear_depth(run, FrictionModel.single(100.0, 0.1, 1.0))
