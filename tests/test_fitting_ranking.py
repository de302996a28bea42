"""tau_D and its permutation p-value against hand computations, scipy and brute force."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy.stats import kendalltau

from services.fitting.ranking import ranking, tau_d


def test_tau_d_hand_computed_one_discordant_pair() -> None:
    # pairs: (1,2) D=1 discordant; (1,4) D=3 and (2,4) D=2 concordant -> 1 - 2*1/6
    assert tau_d([1.0, 2.0, 4.0], [2.0, 1.0, 3.0]) == pytest.approx(2.0 / 3.0)


def test_tau_d_weights_by_actual_distance() -> None:
    # Swapping the two closest runs costs less than swapping two distant ones.
    actual = [10.0, 11.0, 50.0]
    close_swap = tau_d(actual, [2.0, 1.0, 3.0])
    far_swap = tau_d(actual, [1.0, 3.0, 2.0])
    assert close_swap == pytest.approx(1 - 2 * 1 / 80)
    assert far_swap == pytest.approx(1 - 2 * 39 / 80)


def test_tau_d_extremes_and_scale_invariance() -> None:
    a = np.array([3.0, 1.0, 7.0, 4.0, 9.0])
    assert tau_d(a, a) == 1.0
    assert tau_d(a, -a) == -1.0
    assert tau_d(a, 1000.0 * a + 5.0) == 1.0  # only the order of predictions matters


def test_tau_d_ties() -> None:
    # Tied actual values carry no weight whatever the prediction.
    assert tau_d([1.0, 1.0, 3.0], [5.0, 4.0, 6.0]) == 1.0
    # A predicted tie counts half out of order; a constant prediction scores 0.
    assert tau_d([1.0, 2.0, 4.0], [1.0, 1.0, 3.0]) == pytest.approx(1 - 2 * 0.5 / 6)
    assert tau_d([1.0, 2.0, 4.0], [7.0, 7.0, 7.0]) == pytest.approx(0.0)
    assert math.isnan(tau_d([2.0, 2.0], [1.0, 3.0]))
    assert math.isnan(tau_d([2.0], [1.0]))


def test_unweighted_equals_scipy_kendall_tau_without_ties() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        n = int(rng.integers(3, 30))
        a = rng.permutation(n).astype(float) + rng.random() * 0.1
        p = a + rng.normal(0, n / 3, n)
        expected = kendalltau(a, p).statistic
        assert tau_d(a, p, weighted=False) == pytest.approx(expected, abs=1e-12)


def test_exact_p_value_small_n_by_hand() -> None:
    # n=3, perfect order: only 1 of 6 orders reaches tau_D = 1.
    r = ranking([1.0, 2.0, 4.0], [1.0, 2.0, 3.0])
    assert r.exact and r.n_permutations == 6
    assert r.p_value == pytest.approx(1 / 6)
    # The reversed order is the worst: every permutation is at least as good.
    assert ranking([1.0, 2.0, 4.0], [3.0, 2.0, 1.0]).p_value == pytest.approx(1.0)


def _brute_force_p(a: np.ndarray, observed: float) -> float:
    n = a.size
    i, j = np.triu_indices(n, 1)
    d = np.abs(a[i] - a[j])
    total = d.sum()
    perms = np.array(list(itertools.permutations(range(n))), dtype=np.int16)
    # predicted = permutation ranks; discordant if (a_i - a_j)(r_i - r_j) < 0
    sa = np.sign(a[i] - a[j])
    disc = (sa[None, :] * np.sign(perms[:, i] - perms[:, j])) < 0
    taus = 1 - 2 * (disc * d[None, :]).sum(axis=1) / total
    return float(np.mean(taus >= observed - 1e-9))


def test_exact_enumeration_matches_brute_force() -> None:
    rng = np.random.default_rng(5)
    a = rng.uniform(0, 100, 7)
    p = a + rng.normal(0, 25, 7)
    r = ranking(a, p)
    assert r.exact
    assert r.p_value == pytest.approx(_brute_force_p(a, r.tau_d))


def test_monte_carlo_p_value_close_to_exact_and_seeded() -> None:
    rng = np.random.default_rng(11)
    a = rng.uniform(0, 100, 9)
    p = a + rng.normal(0, 60, 9)
    exact = _brute_force_p(a, tau_d(a, p))
    r = ranking(a, p, n_permutations=20_000, seed=4)
    assert not r.exact
    se = math.sqrt(exact * (1 - exact) / 20_000)
    assert abs(r.p_value - exact) < 4 * se + 1e-4
    assert ranking(a, p, n_permutations=20_000, seed=4).p_value == r.p_value


def test_good_ranking_is_significant_random_is_not() -> None:
    rng = np.random.default_rng(2)
    a = rng.uniform(50, 150, 25)
    good = ranking(a, a + rng.normal(0, 5, 25), n_permutations=2000)
    assert good.tau_d > 0.9 and good.p_value < 0.001
    null = [ranking(a, rng.permutation(a), n_permutations=500, seed=k).p_value for k in range(8)]
    assert np.median(null) > 0.05
