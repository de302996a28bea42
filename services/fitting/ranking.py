"""Similarity-weighted Kendall tau (tau_D, docs/science.md) and its permutation p-value.

Definition used here, for runs with actual shear depths a_i and predicted depths p_i:

    D_ij = |a_i - a_j|
    K_D  = sum_{i<j} D_ij * w_ij,  w_ij = 1 if (a_i - a_j)(p_i - p_j) < 0   (out of order)
                                        = 1/2 if p_i == p_j and a_i != a_j   (predicted tie)
                                        = 0 otherwise
    tau_D = 1 - 2 K_D / sum_{i<j} D_ij

Ties: a pair tied in the *actual* depths has D_ij = 0 and carries no weight, whatever the
prediction (there is no order to get wrong). A pair tied only in the *prediction* counts
half out of order: the prediction neither orders nor disorders it, which makes tau_D the
expected value over random tie-breaking and keeps a constant prediction at tau_D = 0.
With all D_ij = 1 (``weighted=False``) this is Kendall's tau-a. tau_D is undefined (NaN)
when fewer than two distinct actual values exist.

p-value: one-sided, H0 = "the predicted order is a uniformly random permutation of the
runs"; p = P(tau_D(random order) >= observed). Exact by enumeration for n <= 8 (8! =
40320 orders), otherwise Monte Carlo with a seeded generator and the unbiased estimate
(1 + #{tau_perm >= tau_obs}) / (1 + n_perm).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numba as nb
import numpy as np
from numpy.typing import NDArray

from services.fitting.runs import FloatArray

EXACT_MAX_N = 8
DEFAULT_N_PERMUTATIONS = 10_000
#: Comparisons within this relative tolerance count as ties (tau_D of a permutation vs
#: the observed one, and predicted ties), so rounding noise cannot flip a p-value.
_REL_TOL = 1e-12


@dataclass(frozen=True)
class RankingResult:
    """tau_D with its permutation p-value over ``n`` runs."""

    tau_d: float
    p_value: float
    n: int
    exact: bool
    n_permutations: int


def _as_pair(
    actual: Sequence[float] | FloatArray, predicted: Sequence[float] | FloatArray
) -> tuple[FloatArray, FloatArray]:
    a = np.asarray(actual, dtype=np.float64).reshape(-1)
    p = np.asarray(predicted, dtype=np.float64).reshape(-1)
    if a.size != p.size:
        raise ValueError("actual and predicted must have the same length")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(p))):
        raise ValueError("actual and predicted must be finite")
    return a, p


def tau_d(
    actual: Sequence[float] | FloatArray,
    predicted: Sequence[float] | FloatArray,
    *,
    weighted: bool = True,
) -> float:
    """Similarity-weighted Kendall tau of ``predicted`` against ``actual`` (see module doc)."""
    a, p = _as_pair(actual, predicted)
    if a.size < 2:
        return math.nan
    i, j = np.triu_indices(a.size, k=1)
    da = a[i] - a[j]
    dp = p[i] - p[j]
    d = np.abs(da) if weighted else (da != 0.0).astype(np.float64)
    total = float(d.sum())
    if total <= 0.0:
        return math.nan
    scale_p = max(float(np.max(np.abs(p))), 1.0)
    tie_p = np.abs(dp) <= _REL_TOL * scale_p
    discordant = (da * dp < 0.0) & ~tie_p
    k_d = float(d[discordant].sum()) + 0.5 * float(d[tie_p & (da != 0.0)].sum())
    return 1.0 - 2.0 * k_d / total


@nb.njit(cache=True, nogil=True)
def _perm_taus(d_sorted: FloatArray, perms: NDArray[np.int64], total: float) -> FloatArray:
    """tau_D of each permutation; d_sorted[i, j] = a_j - a_i for runs sorted by actual."""
    n_perm, n = perms.shape
    out = np.empty(n_perm)
    for r in range(n_perm):
        k = 0.0
        for i in range(n):
            pi = perms[r, i]
            for j in range(i + 1, n):
                if pi > perms[r, j]:
                    k += d_sorted[i, j]
        out[r] = 1.0 - 2.0 * k / total
    return out


def ranking(
    actual: Sequence[float] | FloatArray,
    predicted: Sequence[float] | FloatArray,
    *,
    weighted: bool = True,
    n_permutations: int = DEFAULT_N_PERMUTATIONS,
    seed: int = 0,
) -> RankingResult:
    """tau_D and its one-sided p-value against random ordering."""
    a, p = _as_pair(actual, predicted)
    n = int(a.size)
    observed = tau_d(a, p, weighted=weighted)
    if math.isnan(observed):
        return RankingResult(math.nan, math.nan, n, True, 0)
    a_sorted = np.sort(a)
    diff = a_sorted[None, :] - a_sorted[:, None]
    d_sorted = diff if weighted else (diff != 0.0).astype(np.float64)
    d_sorted = np.ascontiguousarray(np.triu(d_sorted, k=1))
    total = float(d_sorted.sum())
    # Ties in the actual values: D = 0 there, so the order within a tie never matters and
    # permuting ranks over the sorted runs covers every random ordering.
    tol = 1e-9
    if n <= EXACT_MAX_N:
        perms = np.array(list(itertools.permutations(range(n))), dtype=np.int64)
        taus = _perm_taus(d_sorted, perms, total)
        p_value = float(np.mean(taus >= observed - tol))
        return RankingResult(observed, p_value, n, True, int(perms.shape[0]))
    if n_permutations < 1:
        raise ValueError("n_permutations must be >= 1")
    rng = np.random.default_rng(seed)
    hits = 0
    chunk = max(1, min(n_permutations, 2_000_000 // max(n, 1)))
    done = 0
    while done < n_permutations:
        m = min(chunk, n_permutations - done)
        perms = np.argsort(rng.random((m, n)), axis=1).astype(np.int64)
        taus = _perm_taus(d_sorted, perms, total)
        hits += int(np.count_nonzero(taus >= observed - tol))
        done += m
    return RankingResult(observed, (1.0 + hits) / (1.0 + n_permutations), n, False, n_permutations)
