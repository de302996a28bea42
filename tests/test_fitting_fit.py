"""Round trips on synthetic data with known parameters; constraints; limits; Fig. 9 curve."""

from __future__ import annotations

import dataclasses
import math
from functools import lru_cache

import numpy as np
import pytest

from services.fitting import engine
from services.fitting.fit import (
    DataSizeOptions,
    FitJobOptions,
    FitMethod,
    FitOptions,
    FitStopped,
    fit,
    model_to_theta,
    run_fit_job,
    theta_to_model,
)
from services.fitting.runs import RunData
from services.fitting.synthetic import SynthConfig, simulate_dataset
from services.forcemodel.model import FrictionModel
from services.forcemodel.presets import get_preset


@lru_cache(maxsize=8)
def _data(preset: str, n: int, seed: int, cv: float = 0.0) -> tuple[RunData, ...]:
    return tuple(
        simulate_dataset(
            SynthConfig(n_runs=n, seed=seed, model=get_preset(preset), run_parameter_cv=cv)
        )
    )


def _jacobian_se(runs: tuple[RunData, ...], model: FrictionModel, sigma: float) -> np.ndarray:
    """Asymptotic standard errors of (F_p, mu, mu f_c) from J^T J of the F_ins model."""
    batch = engine.RunBatch.from_runs(runs)
    theta = np.array(
        [model.pierce_force_rot_mN, model.mu_rot, model.mu_rot * model.f_c_rot_mN_per_mm]
    )

    def f(t: np.ndarray) -> np.ndarray:
        m = FrictionModel.single(t[0], t[1], t[2] / t[1])
        return engine.insertion_force(batch, m.kernel_params())

    J = np.empty((batch.n_samples, 3))
    for i in range(3):
        h = theta[i] * 1e-6
        tp, tm = theta.copy(), theta.copy()
        tp[i] += h
        tm[i] -= h
        J[:, i] = (f(tp) - f(tm)) / (2 * h)
    return np.asarray(sigma * np.sqrt(np.diag(np.linalg.inv(J.T @ J))))


def test_force_single_recovers_parameters_within_a_few_percent() -> None:
    runs = _data("force-single", 20, 1)
    truth = get_preset("force-single")
    res = fit(runs, "force-single")
    m = res.model
    est = np.array([m.pierce_force_rot_mN, m.mu_rot, m.mu_rot * m.f_c_rot_mN_per_mm])
    true = np.array(
        [truth.pierce_force_rot_mN, truth.mu_rot, truth.mu_rot * truth.f_c_rot_mN_per_mm]
    )
    rel = np.abs(est / true - 1)
    assert res.stopped is FitStopped.CONVERGED and res.success
    assert rel[0] < 0.02 and rel[2] < 0.02 and rel[1] < 0.05, rel
    # ...and the errors are what the noise explains (asymptotic SE from the Jacobian).
    se = _jacobian_se(runs, truth, sigma=10.0)
    assert np.all(np.abs(est - true) < 4 * se), (est - true) / se
    # residuals are the sensor noise (10 mN)
    assert res.residual_rms == pytest.approx(10.0, rel=0.05)
    assert abs(res.residual_mean) < 0.5
    assert m.kind == "single" and m.pierce_force_rot_mN == m.pierce_force_norot_mN


@pytest.mark.parametrize("method", [m.value for m in FitMethod])
def test_every_method_ranks_held_out_runs(method: str) -> None:
    runs = _data("shear-double", 35, 4, cv=0.05)
    rep = run_fit_job(
        runs, FitJobOptions(method=FitMethod(method), n_fit_runs=12, seed=3, n_permutations=2000)
    )
    assert rep.result.stopped is FitStopped.CONVERGED
    assert len(rep.fit_run_ids) == 12 and len(rep.holdout_run_ids) == 23
    assert not set(rep.fit_run_ids) & set(rep.holdout_run_ids)
    assert rep.ranking_holdout is not None and rep.ranking_all is not None
    assert rep.ranking_holdout.tau_d >= 0.85, rep.ranking_holdout
    assert rep.ranking_holdout.p_value < 0.01
    m = rep.result.model
    assert m.pierce_force_rot_mN <= m.pierce_force_norot_mN
    assert m.mu_rot <= m.mu_norot
    assert all(v > 0 for v in (m.pierce_force_rot_mN, m.mu_rot, m.f_c_rot_mN_per_mm))
    if method.startswith("shear"):
        assert m.shear_force_mN_per_mm == 17.6 and not rep.result.f_shear_estimated
    else:
        assert rep.result.f_shear_estimated and m.shear_force_mN_per_mm is not None


def test_force_double_recovers_truth_and_estimates_f_shear() -> None:
    truth = get_preset("shear-double")
    rep = run_fit_job(_data("shear-double", 12, 8), FitJobOptions(method=FitMethod.FORCE_DOUBLE))
    m = rep.result.model
    assert m.pierce_force_rot_mN == pytest.approx(truth.pierce_force_rot_mN, rel=0.03)
    assert m.pierce_force_norot_mN == pytest.approx(truth.pierce_force_norot_mN, rel=0.03)
    assert m.mu_norot * m.f_c_norot_mN_per_mm == pytest.approx(
        truth.mu_norot * truth.f_c_norot_mN_per_mm, rel=0.03
    )
    assert m.f_c_rot_mN_per_mm == m.f_c_norot_mN_per_mm  # shared f_c
    # f_shear = mean predicted peak f_perp at the labelled shear depths: the labels are the
    # true model's shear depths (+0.5 mm noise), so this recovers the true threshold.
    assert m.shear_force_mN_per_mm == pytest.approx(17.6, rel=0.03)


def test_ordering_constraints_hold_when_the_data_violate_them() -> None:
    # Truth with F_p,rot > F_p,norot and mu_rot > mu_norot: the fit must stay admissible,
    # ending on the constraint boundary and saying so.
    bad = FrictionModel.double(170.0, 80.0, 0.3, 0.2, 40.0, 40.0, shear_force_mN_per_mm=17.6)
    runs = simulate_dataset(SynthConfig(n_runs=10, seed=2, model=bad))
    for method in (FitMethod.FORCE_DOUBLE, FitMethod.SHEAR_DOUBLE):
        res = fit(runs, method)
        m = res.model
        assert m.pierce_force_rot_mN <= m.pierce_force_norot_mN
        assert m.mu_rot <= m.mu_norot
        if method is FitMethod.FORCE_DOUBLE:  # the data contradict the ordering: it binds
            pairs = {
                "F_p_rot == F_p_norot": (m.pierce_force_rot_mN, m.pierce_force_norot_mN),
                "mu_rot == mu_norot": (m.mu_rot, m.mu_norot),
            }
            binding = [c for c in res.active_constraints if c in pairs]
            assert binding
            for c in binding:
                assert pairs[c][0] == pytest.approx(pairs[c][1], rel=1e-9)


def test_parametrisation_round_trip_and_projection() -> None:
    m = get_preset("shear-double")
    back = theta_to_model(model_to_theta(m, True), True, 0.02, 17.6)
    for f in (
        "pierce_force_rot_mN",
        "pierce_force_norot_mN",
        "mu_rot",
        "mu_norot",
        "f_c_rot_mN_per_mm",
    ):
        assert getattr(back, f) == pytest.approx(getattr(m, f), rel=1e-12)
    swapped = dataclasses.replace(m, pierce_force_rot_mN=200.0)
    proj = theta_to_model(model_to_theta(swapped, True), True, 0.02, None)
    assert proj.pierce_force_norot_mN == pytest.approx(proj.pierce_force_rot_mN)


def test_time_limit_progress_and_cancel() -> None:
    runs = _data("shear-double", 12, 8)
    seen: list[float] = []
    res = fit(
        runs,
        "shear-double",
        FitOptions(time_limit_s=1e-3),
        on_progress=lambda p: seen.append(p.fraction),
    )
    assert res.stopped is FitStopped.TIME_LIMIT and not res.success
    assert res.status == -2 and seen and all(0 <= f <= 1 for f in seen)
    res = fit(runs, "force-double", should_cancel=lambda: True)
    assert res.stopped is FitStopped.CANCELLED and not res.success


def test_censored_runs_only_penalise_predicting_early_shear() -> None:
    runs = _data("shear-single", 12, 5)
    res = fit(runs, "shear-single")
    by_id = {r.run_id: r for r in res.per_run}
    preds = engine.shear_depth(engine.RunBatch.from_runs(runs), res.model.kernel_params(), 17.6)
    for run, pred in zip(runs, preds, strict=True):
        r = by_id[run.run_id].mean
        if run.sheared:
            assert r == pytest.approx(pred - run.shear_depth_mm, abs=1e-9)
        else:
            assert r == pytest.approx(min(0.0, pred - run.final_depth_mm), abs=1e-9)


def test_data_size_curve() -> None:
    runs = _data("shear-double", 16, 6, cv=0.05)
    opts = FitJobOptions(
        method=FitMethod.FORCE_SINGLE,
        n_fit_runs=8,
        n_permutations=100,
        data_size=DataSizeOptions(sizes=(2, 6), repeats=4),
    )
    rep = run_fit_job(runs, opts)
    assert rep.data_size_complete and rep.data_size_curve is not None
    assert [p.n_fit_runs for p in rep.data_size_curve] == [2, 6]
    for p in rep.data_size_curve:
        assert p.repeats == 4 and len(p.tau_d) == 4
        assert p.tau_d_q1 is not None and p.tau_d_median is not None and p.tau_d_q3 is not None
        assert p.tau_d_q1 <= p.tau_d_median <= p.tau_d_q3
        assert p.tau_d_median == pytest.approx(float(np.median(p.tau_d)))
    assert rep.data_size_curve[-1].tau_d_median is not None
    assert rep.data_size_curve[-1].tau_d_median > 0.8
    # seeded: the same options give the same curve
    again = run_fit_job(runs, opts)
    assert again.data_size_curve == rep.data_size_curve


def test_split_is_seeded_and_restricted_to_eligible_runs() -> None:
    runs = _data("shear-double", 20, 9)
    a = run_fit_job(
        runs, FitJobOptions(method=FitMethod.SHEAR_SINGLE, n_fit_runs=7, seed=1, n_permutations=10)
    )
    b = run_fit_job(
        runs, FitJobOptions(method=FitMethod.SHEAR_SINGLE, n_fit_runs=7, seed=1, n_permutations=10)
    )
    c = run_fit_job(
        runs, FitJobOptions(method=FitMethod.SHEAR_SINGLE, n_fit_runs=7, seed=2, n_permutations=10)
    )
    assert a.fit_run_ids == b.fit_run_ids and a.result.x == b.result.x
    assert a.fit_run_ids != c.fit_run_ids
    assert math.isfinite(a.result.cost)
