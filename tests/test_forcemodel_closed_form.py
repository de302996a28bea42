"""Closed-form backward integration against independent references.

References: 400-digit ``decimal`` evaluation of the closed form, scipy ``solve_ivp`` of the
ODE dn/ds = -mu f_c - mu kappa n, quadrature of the heterogeneous formula, and the
physical limits docs/science.md (force model) names.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from decimal import Decimal, getcontext

import numpy as np
import pytest
from scipy.integrate import quad

from services.forcemodel import kernels
from services.forcemodel.evaluate import evaluate, general_profile, peak_normal_force
from services.forcemodel.model import FrictionModel
from services.forcemodel.path import SegmentPath
from services.forcemodel.presets import get_preset


def _decimal_step(n_end: float, length: float, k: float, mu: float, f_c: float) -> float:
    """The closed form (docs/science.md) in 400-digit decimal arithmetic (no cancellation issue)."""
    getcontext().prec = 400  # k down to 1e-200 cancels ~200 digits
    n, ln, kk, m, fc = (Decimal(repr(v)) for v in (n_end, length, k, mu, f_c))
    if kk == 0:
        return float(n + m * fc * ln)
    return float(-fc / kk + (n + fc / kk) * (m * kk * ln).exp())


def constant(value: float) -> Callable[[float], float]:
    return lambda s: value


def _piecewise(values: np.ndarray, ends: np.ndarray) -> Callable[[float], float]:
    def f(s: float) -> float:
        i = min(int(np.searchsorted(ends, s, side="left")), len(values) - 1)
        return float(values[i])

    return f


@pytest.mark.parametrize(
    ("n_end", "length", "k", "mu", "f_c"),
    [
        (122.0, 10.0, 0.02, 0.0371, 255.5),
        (82.8, 50.0, 0.01, 0.232, 47.7),
        (1.0, 150.0, 0.02, 0.5, 100.0),
        (171.4, 3.0, 1e-9, 0.248, 47.7),  # tiny mu k l: the naive form cancels
        (171.4, 3.0, 1e-200, 0.248, 47.7),
        (123.5, 100.0, 0.02, 2.58e-4, 3.6e4),  # Force-Double: tiny mu, huge f_c
        (50.0, 1e-6, 0.02, 0.3, 10.0),
        (50.0, 20.0, 0.0, 0.3, 10.0),
        (50.0, 20.0, 0.015, 0.0, 10.0),
    ],
)
def test_step_matches_high_precision_formula(
    n_end: float, length: float, k: float, mu: float, f_c: float
) -> None:
    got = kernels.step_axial_force(n_end, length, k, mu, f_c)
    want = _decimal_step(n_end, length, k, mu, f_c)
    assert got == pytest.approx(want, rel=4e-16 * 8, abs=0.0)


def test_step_is_continuous_in_curvature_at_zero() -> None:
    n0 = kernels.step_axial_force(100.0, 30.0, 0.0, 0.2, 40.0)
    assert n0 == 100.0 + 0.2 * 40.0 * 30.0
    for k in (1e-300, 1e-20, 1e-12, 1e-8):
        nk = kernels.step_axial_force(100.0, 30.0, k, 0.2, 40.0)
        assert nk >= n0
        # d n_start / dk at k = 0 is mu l (n_end + mu f_c l / 2) = 1320 here: O(k) change
        assert nk - n0 <= 1e4 * k + 1e-12


def test_closed_form_matches_solve_ivp_on_random_single_paths() -> None:
    rng = np.random.default_rng(20220412)
    for _ in range(12):
        m = int(rng.integers(1, 9))
        lengths = rng.uniform(0.5, 40.0, m)
        curv = np.where(rng.random(m) < 0.25, 0.0, rng.uniform(0.0, 0.03, m))
        model = FrictionModel.single(
            float(rng.uniform(20.0, 400.0)),
            float(rng.uniform(0.0, 0.4)),
            float(rng.uniform(0.0, 60.0)),
        )
        path = SegmentPath(length_mm=lengths, curvature_per_mm=curv)
        ev = evaluate(path, model, samples_per_mm=2.0)
        ends = np.cumsum(lengths)
        s_eval = np.unique(ev.profile.s_mm)
        ref = general_profile(
            float(ends[-1]),
            _piecewise(curv, ends),
            constant(model.mu_rot),
            constant(model.f_c_rot_mN_per_mm),
            model.pierce_force_rot_mN,
            s_eval_mm=s_eval,
            breakpoints_mm=list(ends[:-1]),
        )
        n_closed = np.interp(s_eval, ev.profile.s_mm, ev.profile.n_mN)
        rel = np.abs(n_closed - ref.n_mN) / np.abs(ref.n_mN)
        assert rel.max() < 1e-8
        # Peak from the IVP's values at segment proximal ends.
        starts = np.concatenate(([0.0], ends[:-1]))
        n_ivp_starts = np.interp(starts, ref.s_mm, ref.n_mN)
        ivp_peak = float(np.max(curv * n_ivp_starts))
        assert ev.max_normal_force_mN_per_mm == pytest.approx(ivp_peak, rel=1e-8, abs=1e-12)


def test_heterogeneous_path_matches_solve_ivp() -> None:
    rng = np.random.default_rng(7)
    for _ in range(6):
        m = int(rng.integers(2, 7))
        lengths = rng.uniform(1.0, 30.0, m)
        curv = rng.uniform(0.0, 0.02, m)
        mu = rng.uniform(0.0, 0.5, m)
        fc = rng.uniform(0.0, 50.0, m)
        path = SegmentPath(length_mm=lengths, curvature_per_mm=curv, mu=mu, f_c_mN_per_mm=fc)
        model = FrictionModel.single(150.0, 0.1, 10.0)  # overridden by the path
        ev = evaluate(path, model, samples_per_mm=1.0)
        ends = np.cumsum(lengths)
        s_eval = np.unique(ev.profile.s_mm)
        ref = general_profile(
            float(ends[-1]),
            _piecewise(curv, ends),
            _piecewise(mu, ends),
            _piecewise(fc, ends),
            150.0,
            s_eval_mm=s_eval,
            breakpoints_mm=list(ends[:-1]),
        )
        n_closed = np.interp(s_eval, ev.profile.s_mm, ev.profile.n_mN)
        assert np.max(np.abs(n_closed - ref.n_mN) / ref.n_mN) < 1e-8
        assert peak_normal_force(path, model) == ev.max_normal_force_mN_per_mm


def test_general_profile_matches_heterogeneous_quadrature_formula() -> None:
    """docs/science.md: n(s) = A e^{-B(s)} - e^{-B(s)} int mu f_c e^{B} ds, B = int mu kappa ds."""
    length = 120.0

    def kappa(s: float) -> float:
        return 0.01 + 0.008 * math.sin(s / 17.0)

    def mu(s: float) -> float:
        return 0.2 + 0.1 * math.cos(s / 29.0)

    def f_c(s: float) -> float:
        return 30.0 + 10.0 * (s / length)

    fp = 90.0

    def big_b(s: float) -> float:
        return quad(lambda u: mu(u) * kappa(u), 0.0, s, epsabs=0, epsrel=1e-13, limit=200)[0]

    b_len = big_b(length)

    # n(L) = F_p fixes A: A e^{-B(L)} - e^{-B(L)} I(L) = F_p, with I(s) = int_0^s mu f_c e^B.
    def big_i(s: float) -> float:
        return quad(lambda u: mu(u) * f_c(u) * math.exp(big_b(u)), 0.0, s, epsabs=0, epsrel=1e-12)[
            0
        ]

    a_const = fp * math.exp(b_len) + big_i(length)
    s_eval = np.linspace(0.0, length, 7)
    want = np.array([math.exp(-big_b(s)) * (a_const - big_i(s)) for s in s_eval])
    got = general_profile(length, kappa, mu, f_c, fp, s_eval_mm=s_eval)
    assert np.max(np.abs(got.n_mN - want) / want) < 1e-9
    assert got.n_mN[-1] == pytest.approx(fp, rel=1e-14)


def test_frictionless_normal_force_is_curvature_times_piercing_force() -> None:
    model = FrictionModel.single(137.25, 0.0, 55.0)
    path = SegmentPath(
        length_mm=[12.0, 7.5, 30.0, 4.0], curvature_per_mm=[0.013, 0.0, 0.02, 0.0071]
    )
    ev = evaluate(path, model, samples_per_mm=3.0)
    assert np.all(ev.profile.n_mN == 137.25)
    k_at = path.curvature_per_mm[ev.profile.segment_index]
    assert np.array_equal(ev.profile.normal_force_mN_per_mm, k_at * 137.25)
    assert ev.max_normal_force_mN_per_mm == 0.02 * 137.25
    assert ev.insertion_force_mN == 137.25


def test_straight_segments_are_linear_in_length() -> None:
    model = get_preset("shear-single")
    slope = model.mu_rot * model.f_c_rot_mN_per_mm
    path = SegmentPath(length_mm=[40.0, 25.0], curvature_per_mm=[0.0, 0.0])
    ev = evaluate(path, model, samples_per_mm=4.0)
    expected = model.pierce_force_rot_mN + slope * (65.0 - ev.profile.s_mm)
    np.testing.assert_allclose(ev.profile.n_mN, expected, rtol=1e-14)
    assert ev.max_normal_force_mN_per_mm == 0.0
    assert np.all(ev.profile.normal_force_mN_per_mm == 0.0)
    # Doubling a straight path's length doubles the friction part of n(0).
    p2 = SegmentPath(length_mm=[130.0], curvature_per_mm=[0.0])
    n2 = evaluate(p2, model).insertion_force_mN - model.pierce_force_rot_mN
    assert n2 == pytest.approx(2.0 * (ev.insertion_force_mN - model.pierce_force_rot_mN))


def test_insertion_force_grows_exponentially_with_mu_k_length() -> None:
    """With f_c = 0 the capstan equation holds exactly: n(0) = F_p exp(mu k l)."""
    for mu, k, length in [(0.3, 0.02, 100.0), (0.1, 0.01, 150.0), (0.5, 0.02, 300.0)]:
        model = FrictionModel.single(100.0, mu, 0.0)
        path = SegmentPath(length_mm=[length], curvature_per_mm=[k])
        ev = evaluate(path, model)
        assert ev.insertion_force_mN == pytest.approx(100.0 * math.exp(mu * k * length), 1e-14)
        assert ev.max_normal_force_mN_per_mm == pytest.approx(
            k * 100.0 * math.exp(mu * k * length), 1e-14
        )
    # Ignoring f_perp inside friction would be linear: the exponential model is above it.
    model = FrictionModel.single(100.0, 0.3, 20.0)
    path = SegmentPath(length_mm=[150.0], curvature_per_mm=[0.02])
    linear = 100.0 + 0.3 * 20.0 * 150.0
    assert evaluate(path, model).insertion_force_mN > linear * 1.5


def test_curvature_near_base_costs_more_fig_4c() -> None:
    """Fig. 4c (docs/science.md): segments reordered; curvature near the base has a higher peak."""
    model = get_preset("shear-double")
    straight, curved = (60.0, 0.0), (40.0, model.kappa_max_per_mm)
    near_tip = SegmentPath.from_segments([straight, curved])
    near_base = SegmentPath.from_segments([curved, straight])
    tip_cost = peak_normal_force(near_tip, model)
    base_cost = peak_normal_force(near_base, model)

    # Independent hand computation (closed form with math.exp) of both orders.
    k = model.kappa_max_per_mm

    def arc(n_end: float, mu: float, fc: float) -> float:
        return -fc / k + (n_end + fc / k) * math.exp(mu * k * 40.0)

    mu_n, fc_n, fp_n = model.mu_norot, model.f_c_norot_mN_per_mm, model.pierce_force_norot_mN
    mu_r, fc_r, fp_r = model.mu_rot, model.f_c_rot_mN_per_mm, model.pierce_force_rot_mN
    # Near tip: the arc (k = kmax) is non-rotating only, so the norot chain starts at the
    # tip; the rot chain starts at the straight segment, where f_perp = 0.
    want_tip = k * arc(fp_n, mu_n, fc_n)
    # Near base: the rot chain starts at the tip (straight), then crosses the arc.
    n_rot_at_arc = fp_r + mu_r * fc_r * 60.0
    want_base = max(k * arc(n_rot_at_arc, mu_r, fc_r), k * arc(fp_n, mu_n, fc_n))
    assert tip_cost == pytest.approx(want_tip, rel=1e-12)
    assert base_cost == pytest.approx(want_base, rel=1e-12)
    increase = base_cost / tip_cost - 1.0
    assert 0.5 < increase < 1.2  # the paper reports +74% for its example
