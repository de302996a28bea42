"""Batched predictions vs an independent closed form, per-run force model calls, brute force."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.integrate import quad

from services.fitting.engine import RunBatch, insertion_force, max_normal_force_at, shear_depth
from services.fitting.runs import RunData, RunValidationError, ShearStatus
from services.forcemodel.evaluate import peak_normal_force
from services.forcemodel.model import FrictionModel
from services.forcemodel.path import SegmentPath


def _random_runs(seed: int, n: int = 6) -> list[RunData]:
    rng = np.random.default_rng(seed)
    runs = []
    for i in range(n):
        m = int(rng.integers(2, 6))
        lengths = rng.uniform(5, 40, m)
        curv = rng.uniform(0, 0.02, m)
        curv[rng.random(m) < 0.3] = 0.0
        spin = rng.random(m) < 0.5
        depth = np.sort(rng.uniform(0, lengths.sum(), 40))
        runs.append(RunData(f"r{i}", lengths, curv, spin, depth, np.zeros_like(depth)))
    return runs


def _closed_form_f_ins(run: RunData, d: float, F_p: float, mu: float, f_c: float) -> float:
    """n(0) = F_p e^{mu K(d)} + mu f_c int_0^d e^{mu K(s)} ds (K = turning angle from the
    base), the integral by adaptive quadrature split at segment ends: independent of the
    force model's step formula."""
    ends = np.cumsum(run.segment_length_mm)
    starts = ends - run.segment_length_mm
    k = run.segment_curvature_per_mm
    turn_start = np.concatenate([[0.0], np.cumsum(run.segment_length_mm * k)[:-1]])

    def turning(s: float) -> float:
        j = min(int(np.searchsorted(ends, s, side="right")), ends.size - 1)
        return float(turn_start[j] + k[j] * (s - starts[j]))

    cuts = [0.0, *[float(e) for e in ends if e < d], d]
    integral = sum(
        quad(lambda s: np.exp(mu * turning(s)), a, b, epsabs=0.0, epsrel=1e-13)[0]
        for a, b in itertools.pairwise(cuts)
        if b > a
    )
    return float(F_p * np.exp(mu * turning(d)) + mu * f_c * integral)


def test_insertion_force_matches_independent_integral_and_state_rule() -> None:
    runs = _random_runs(1)
    model = FrictionModel.double(90.0, 160.0, 0.2, 0.3, 45.0, 45.0)
    pred = insertion_force(RunBatch.from_runs(runs), model.kernel_params())
    k = 0
    for run in runs:
        ends = np.cumsum(run.segment_length_mm)
        assert run.force_depth_mm is not None
        for d in run.force_depth_mm:
            tip = min(int(np.searchsorted(ends, d, side="left")), ends.size - 1)
            if run.segment_spinning[tip]:
                ref = _closed_form_f_ins(run, float(d), 90.0, 0.2, 45.0)
            else:
                ref = _closed_form_f_ins(run, float(d), 160.0, 0.3, 45.0)
            assert pred[k] == pytest.approx(ref, rel=1e-9)
            k += 1


def test_shear_depth_matches_brute_force_and_is_exact() -> None:
    runs = _random_runs(2, n=8)
    model = FrictionModel.double(90.0, 160.0, 0.2, 0.3, 45.0, 45.0)
    params = model.kernel_params()
    batch = RunBatch.from_runs(runs)
    f_shear = 6.0
    pred = shear_depth(batch, params, f_shear, extended=False)
    for i, run in enumerate(runs):
        path = SegmentPath(run.segment_length_mm, run.segment_curvature_per_mm)
        depths = np.linspace(0.01, run.path_length_mm, 3000)
        cost = np.array([peak_normal_force(path.truncated(float(d)), model) for d in depths])
        above = np.flatnonzero(cost > f_shear)
        if above.size == 0:
            assert np.isnan(pred[i])
            continue
        step = depths[1] - depths[0]
        assert depths[above[0]] - step - 1e-9 <= pred[i] <= depths[above[0]] + 1e-9
        # exactness: just after the solution the cost exceeds f_shear, just before it does not
        after = max_normal_force_at(batch, np.array([i]), np.array([pred[i] + 1e-6]), params)
        assert after[0] > f_shear
        if pred[i] > 1e-6:
            before = max_normal_force_at(batch, np.array([i]), np.array([pred[i] - 1e-6]), params)
            assert before[0] <= f_shear + 1e-6


def test_extension_continues_the_last_segment() -> None:
    run = RunData(
        "ext",
        np.array([20.0, 30.0]),
        np.array([0.0, 0.019]),
        np.array([True, False]),
        shear_status=ShearStatus.NOT_SHEARED,
    )
    model = FrictionModel.single(100.0, 0.2, 40.0)
    batch = RunBatch.from_runs([run], extension_mm=500.0)
    f_shear = 12.0
    inside = shear_depth(batch, model.kernel_params(), f_shear, extended=False)
    assert np.isnan(inside[0])
    beyond = shear_depth(batch, model.kernel_params(), f_shear)[0]
    longer = RunBatch.from_runs(
        [
            RunData(
                "long",
                np.array([20.0, 530.0]),
                np.array([0.0, 0.019]),
                np.array([True, False]),
                shear_status=ShearStatus.NOT_SHEARED,
            )
        ]
    )
    same = shear_depth(longer, model.kernel_params(), f_shear, extended=False)[0]
    assert beyond > 50.0
    assert beyond == pytest.approx(same, abs=1e-8)


def test_run_validation_names_field_and_index() -> None:
    ok = dict(
        run_id="a",
        segment_length_mm=np.array([10.0, 10.0]),
        segment_curvature_per_mm=np.array([0.0, 0.01]),
        segment_spinning=np.array([True, False]),
    )
    with pytest.raises(RunValidationError) as e:
        RunData(**ok, force_depth_mm=np.array([1.0, 3.0, 2.0]), force_mN=np.ones(3))  # type: ignore[arg-type]
    assert e.value.field == "force_samples.depth_mm" and e.value.index == 2
    with pytest.raises(RunValidationError) as e:
        RunData(**ok, force_depth_mm=np.array([1.0, 25.0]), force_mN=np.ones(2))  # type: ignore[arg-type]
    assert "exceeds the commanded path length" in e.value.message
    with pytest.raises(RunValidationError) as e:
        RunData(**ok, shear_status=ShearStatus.SHEARED)  # type: ignore[arg-type]
    assert e.value.field == "shear_depth_mm"
    with pytest.raises(RunValidationError):
        RunData(**ok)  # type: ignore[arg-type]  # no forces and unknown outcome: nothing to fit
    with pytest.raises(RunValidationError) as e:
        RunData(**{**ok, "segment_length_mm": np.array([10.0, -1.0])})  # type: ignore[arg-type]
    assert e.value.field == "segments.length_mm" and e.value.index == 1
    run = RunData(**ok, force_depth_mm=np.array([1.0, 2.0]), force_mN=np.array([5.0, 6.0]))  # type: ignore[arg-type]
    assert run.force_mN is not None
    with pytest.raises(ValueError):
        run.force_mN[0] = 1.0  # read-only after validation
