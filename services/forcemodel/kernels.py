"""Compiled (numba) kernels of the shaft-to-tissue force model (docs/science.md, force model).

Everything here takes plain floats and float64 arrays so the planner can call it from its
own ``@njit`` code. The incremental update (:func:`extend_chain_state`) and the whole-path
evaluations share one private step function, so both produce bit-identical numbers.

Conventions: segments are stored base -> tip; the axial force n is integrated *backward*
from the tip (n = F_p at the tip) toward the base. f_perp = k * n is largest at each
segment's proximal end, so the peak over a path is a max over proximal ends.

Kernel parameter vector (float64, length 8), built by ``FrictionModel.kernel_params()``:

====  ======================  ==================================================
idx   name                    meaning
====  ======================  ==================================================
0     F_p_rot_mN              piercing force of the rotating chain
1     mu_rot                  kinetic friction coefficient, rotating chain
2     f_c_rot_mN_per_mm       squeezing pressure, rotating chain
3     F_p_norot_mN            piercing force of the non-rotating chain
4     mu_norot                friction coefficient, non-rotating chain
5     f_c_norot_mN_per_mm     squeezing pressure, non-rotating chain
6     kappa_max_per_mm        needle's maximum curvature (chain classification)
7     is_double               0.0 single-parameter model, 1.0 double-parameter
====  ======================  ==================================================

Single model: only the "rot" chain (slots 0..2) is used; it starts at the tip and covers
every segment; ``n_norot`` stays 0.0 and ``started_norot`` stays False.
Double model: a segment is rotating if k <= 0.9 kappa_max and non-rotating if
k >= 0.1 kappa_max (both in between). Each chain starts with its F_p at the distal end of
the first segment (seen from the tip) in its state, then integrates with its own mu, f_c
over every more proximal segment. Cost = max over both chains of k * n.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

P_FP_ROT = 0
P_MU_ROT = 1
P_FC_ROT = 2
P_FP_NOROT = 3
P_MU_NOROT = 4
P_FC_NOROT = 5
P_KAPPA_MAX = 6
P_IS_DOUBLE = 7
N_PARAMS = 8

ROTATING_FRACTION = 0.9
"""A segment is rotating if k <= ROTATING_FRACTION * kappa_max."""
NONROTATING_FRACTION = 0.1
"""A segment is non-rotating if k >= NONROTATING_FRACTION * kappa_max."""
ROOT_CHAIN_STATE = (0.0, 0.0, False, False, 0.0)
"""(n_rot, n_norot, started_rot, started_norot, peak) of the empty path, at the tip."""


@njit(cache=True, nogil=True)
def step_axial_force(
    n_distal_mN: float,
    length_mm: float,
    curvature_per_mm: float,
    mu: float,
    f_c_mN_per_mm: float,
) -> float:
    """Axial force at a segment's proximal end from its distal-end value (docs/science.md).

    k > 0: n_start = -f_c/k + (n_end + f_c/k) exp(mu k l), written as
    n_end + n_end*expm1(x) + mu f_c l * expm1(x)/x with x = mu k l, which is exact in
    exact arithmetic and has no cancellation for tiny x (tends to the k = 0 case
    n_end + mu f_c l continuously).
    """
    x = mu * curvature_per_mm * length_mm
    linear = mu * f_c_mN_per_mm * length_mm
    if x == 0.0:
        return n_distal_mN + linear
    e = math.expm1(x)
    return n_distal_mN + n_distal_mN * e + linear * (e / x)


@njit(cache=True, nogil=True)
def _extend(
    n_rot: float,
    n_norot: float,
    started_rot: bool,
    started_norot: bool,
    peak: float,
    length_mm: float,
    curvature_per_mm: float,
    fp_rot: float,
    mu_rot: float,
    fc_rot: float,
    fp_norot: float,
    mu_norot: float,
    fc_norot: float,
    kappa_max: float,
    is_double: bool,
) -> tuple[float, float, bool, bool, float]:
    """The one chain-update rule shared by every kernel (see module docstring)."""
    k = curvature_per_mm
    if not is_double:
        start = n_rot if started_rot else fp_rot
        n_rot = step_axial_force(start, length_mm, k, mu_rot, fc_rot)
        f = k * n_rot
        if f > peak:
            peak = f
        return n_rot, n_norot, True, started_norot, peak
    if started_rot or k <= ROTATING_FRACTION * kappa_max:
        start = n_rot if started_rot else fp_rot
        n_rot = step_axial_force(start, length_mm, k, mu_rot, fc_rot)
        started_rot = True
        f = k * n_rot
        if f > peak:
            peak = f
    if started_norot or k >= NONROTATING_FRACTION * kappa_max:
        start = n_norot if started_norot else fp_norot
        n_norot = step_axial_force(start, length_mm, k, mu_norot, fc_norot)
        started_norot = True
        f = k * n_norot
        if f > peak:
            peak = f
    return n_rot, n_norot, started_rot, started_norot, peak


@njit(cache=True, nogil=True)
def extend_chain_state(
    n_rot: float,
    n_norot: float,
    started_rot: bool,
    started_norot: bool,
    peak: float,
    length_mm: float,
    curvature_per_mm: float,
    params: np.ndarray,
) -> tuple[float, float, bool, bool, float]:
    """Add one proximal segment (toward the base) to a path summarised by its chain state.

    Root state (empty path, at the tip): ``ROOT_CHAIN_STATE``. O(1).
    Returns (n_rot, n_norot, started_rot, started_norot, peak) where n_* is the chain's
    axial force at the new segment's proximal end and peak the path's max f_perp so far.
    """
    return _extend(
        n_rot,
        n_norot,
        started_rot,
        started_norot,
        peak,
        length_mm,
        curvature_per_mm,
        params[P_FP_ROT],
        params[P_MU_ROT],
        params[P_FC_ROT],
        params[P_FP_NOROT],
        params[P_MU_NOROT],
        params[P_FC_NOROT],
        params[P_KAPPA_MAX],
        params[P_IS_DOUBLE] != 0.0,
    )


@njit(cache=True, nogil=True)
def peak_normal_force(
    lengths_mm: np.ndarray, curvatures_per_mm: np.ndarray, params: np.ndarray
) -> float:
    """Peak f_perp (mN/mm) of one path stored base -> tip."""
    n_rot, n_norot, started_rot, started_norot, peak = ROOT_CHAIN_STATE
    for i in range(lengths_mm.shape[0] - 1, -1, -1):
        n_rot, n_norot, started_rot, started_norot, peak = extend_chain_state(
            n_rot,
            n_norot,
            started_rot,
            started_norot,
            peak,
            lengths_mm[i],
            curvatures_per_mm[i],
            params,
        )
    return peak


@njit(cache=True, nogil=True)
def peak_normal_force_batch(
    lengths_mm: np.ndarray,
    curvatures_per_mm: np.ndarray,
    offsets: np.ndarray,
    params: np.ndarray,
) -> np.ndarray:
    """Peak f_perp of many paths in CSR layout: path i is segments offsets[i]:offsets[i+1]."""
    n_paths = offsets.shape[0] - 1
    out = np.empty(n_paths, dtype=np.float64)
    for p in range(n_paths):
        a = offsets[p]
        b = offsets[p + 1]
        out[p] = peak_normal_force(lengths_mm[a:b], curvatures_per_mm[a:b], params)
    return out


@njit(cache=True, nogil=True, inline="always")
def _extend_segment(
    n_rot: float,
    n_norot: float,
    started_rot: bool,
    started_norot: bool,
    peak: float,
    length_mm: float,
    i: int,
    curvatures_per_mm: np.ndarray,
    mu_rot: np.ndarray,
    fc_rot: np.ndarray,
    mu_norot: np.ndarray,
    fc_norot: np.ndarray,
    params: np.ndarray,
    is_double: bool,
) -> tuple[float, float, bool, bool, float]:
    """:func:`_extend` by segment i with per-segment mu and f_c, F_p from params."""
    return _extend(
        n_rot,
        n_norot,
        started_rot,
        started_norot,
        peak,
        length_mm,
        curvatures_per_mm[i],
        params[P_FP_ROT],
        mu_rot[i],
        fc_rot[i],
        params[P_FP_NOROT],
        mu_norot[i],
        fc_norot[i],
        params[P_KAPPA_MAX],
        is_double,
    )


@njit(cache=True, nogil=True)
def chain_states(
    lengths_mm: np.ndarray,
    curvatures_per_mm: np.ndarray,
    mu_rot: np.ndarray,
    fc_rot: np.ndarray,
    mu_norot: np.ndarray,
    fc_norot: np.ndarray,
    params: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """Per-segment chain values of a whole path with per-segment mu and f_c.

    Returns (n_distal[2, m], n_proximal[2, m], active[2, m], peak_per_segment[m], peak)
    with row 0 the rotating (or single) chain and row 1 the non-rotating chain; entries of
    inactive chains are NaN. Uses the same update rule as :func:`extend_chain_state`.
    """
    m = lengths_mm.shape[0]
    n_dist = np.full((2, m), np.nan)
    n_prox = np.full((2, m), np.nan)
    active = np.zeros((2, m), dtype=np.bool_)
    seg_peak = np.zeros(m)
    is_double = params[P_IS_DOUBLE] != 0.0
    n_rot, n_norot, started_rot, started_norot, peak = ROOT_CHAIN_STATE
    for i in range(m - 1, -1, -1):
        prev_rot = n_rot if started_rot else params[P_FP_ROT]
        prev_norot = n_norot if started_norot else params[P_FP_NOROT]
        n_rot, n_norot, new_rot, new_norot, seg = _extend_segment(
            n_rot, n_norot, started_rot, started_norot, 0.0, lengths_mm[i], i,
            curvatures_per_mm, mu_rot, fc_rot, mu_norot, fc_norot, params, is_double,
        )  # fmt: skip
        if new_rot:
            active[0, i] = True
            n_dist[0, i] = prev_rot
            n_prox[0, i] = n_rot
        if new_norot:
            active[1, i] = True
            n_dist[1, i] = prev_norot
            n_prox[1, i] = n_norot
        started_rot = new_rot
        started_norot = new_norot
        seg_peak[i] = seg
        if seg > peak:
            peak = seg
    return n_dist, n_prox, active, seg_peak, peak


@njit(cache=True, nogil=True)
def single_chain_insertion_force(
    lengths_mm: np.ndarray,
    curvatures_per_mm: np.ndarray,
    mu: np.ndarray,
    fc: np.ndarray,
    n_segments: int,
    tip_length_mm: float,
    pierce_force_mN: float,
) -> float:
    """n(0) of one chain over segments 0..n_segments-1, the last one cut to tip_length_mm."""
    n = pierce_force_mN
    last = n_segments - 1
    if last >= 0:
        n = step_axial_force(n, tip_length_mm, curvatures_per_mm[last], mu[last], fc[last])
    for i in range(last - 1, -1, -1):
        n = step_axial_force(n, lengths_mm[i], curvatures_per_mm[i], mu[i], fc[i])
    return n


@njit(cache=True, nogil=True)
def truncated_peak(
    lengths_mm: np.ndarray,
    curvatures_per_mm: np.ndarray,
    mu_rot: np.ndarray,
    fc_rot: np.ndarray,
    mu_norot: np.ndarray,
    fc_norot: np.ndarray,
    params: np.ndarray,
    n_segments: int,
    tip_length_mm: float,
) -> float:
    """Peak f_perp of the shape made of segments 0..n_segments-1, the last cut to tip_length_mm.

    A zero tip length gives the right-hand limit of the cost as the tip enters that segment
    (the tip segment then contributes k * F_p).
    """
    is_double = params[P_IS_DOUBLE] != 0.0
    n_rot, n_norot, started_rot, started_norot, peak = ROOT_CHAIN_STATE
    for i in range(n_segments - 1, -1, -1):
        length = tip_length_mm if i == n_segments - 1 else lengths_mm[i]
        n_rot, n_norot, started_rot, started_norot, peak = _extend_segment(
            n_rot, n_norot, started_rot, started_norot, peak, length, i,
            curvatures_per_mm, mu_rot, fc_rot, mu_norot, fc_norot, params, is_double,
        )  # fmt: skip
    return peak


@njit(cache=True, nogil=True)
def shear_depth_kernel(
    lengths_mm: np.ndarray,
    curvatures_per_mm: np.ndarray,
    mu_rot: np.ndarray,
    fc_rot: np.ndarray,
    mu_norot: np.ndarray,
    fc_norot: np.ndarray,
    params: np.ndarray,
    f_shear_mN_per_mm: float,
    tol_mm: float,
) -> float:
    """Earliest insertion depth at which the peak f_perp of the inserted shape exceeds f_shear.

    NaN if it never does. The cost never decreases with depth (chains only grow and only
    start more distally), so the first segment whose full insertion exceeds the threshold
    is found by bisection over segment index, then the depth inside it by bisection on the
    tip length (continuous and non-decreasing there) to tol_mm. If the threshold is
    exceeded as soon as the tip enters a segment, that segment's start depth is returned.
    """
    m = lengths_mm.shape[0]
    if m == 0:
        return np.nan
    full_last = truncated_peak(
        lengths_mm,
        curvatures_per_mm,
        mu_rot,
        fc_rot,
        mu_norot,
        fc_norot,
        params,
        m,
        lengths_mm[m - 1],
    )
    if not full_last > f_shear_mN_per_mm:
        return np.nan
    lo_seg = -1  # cost at full insertion of segment lo_seg is <= f_shear (-1: empty shape)
    hi_seg = m - 1  # cost at full insertion of segment hi_seg is > f_shear
    while hi_seg - lo_seg > 1:
        mid = (lo_seg + hi_seg) // 2
        c = truncated_peak(
            lengths_mm,
            curvatures_per_mm,
            mu_rot,
            fc_rot,
            mu_norot,
            fc_norot,
            params,
            mid + 1,
            lengths_mm[mid],
        )
        if c > f_shear_mN_per_mm:
            hi_seg = mid
        else:
            lo_seg = mid
    j = hi_seg
    start_mm = 0.0
    for i in range(j):
        start_mm += lengths_mm[i]
    entry = truncated_peak(
        lengths_mm, curvatures_per_mm, mu_rot, fc_rot, mu_norot, fc_norot, params, j + 1, 0.0
    )
    if entry > f_shear_mN_per_mm:
        return start_mm
    lo = 0.0
    hi = lengths_mm[j]
    while hi - lo > tol_mm:
        mid_t = 0.5 * (lo + hi)
        if mid_t <= lo or mid_t >= hi:
            break
        c = truncated_peak(
            lengths_mm, curvatures_per_mm, mu_rot, fc_rot, mu_norot, fc_norot, params, j + 1, mid_t
        )
        if c > f_shear_mN_per_mm:
            hi = mid_t
        else:
            lo = mid_t
    return start_mm + hi


@njit(cache=True, nogil=True)
def insertion_force_curve_kernel(
    lengths_mm: np.ndarray,
    curvatures_per_mm: np.ndarray,
    mu_rot: np.ndarray,
    fc_rot: np.ndarray,
    mu_norot: np.ndarray,
    fc_norot: np.ndarray,
    spinning: np.ndarray,
    params: np.ndarray,
    depths_mm: np.ndarray,
) -> np.ndarray:
    """F_ins = n(0) at each insertion depth, one chain over the inserted shape.

    The chain uses the parameters of the tip segment's rotation state at that depth
    (spinning -> rot slots, else norot slots). At a depth exactly on a segment boundary
    the tip segment is the one just completed; depth 0 uses the first segment's state.
    """
    m = lengths_mm.shape[0]
    ends = np.cumsum(lengths_mm)
    out = np.empty(depths_mm.shape[0], dtype=np.float64)
    for q in range(depths_mm.shape[0]):
        d = depths_mm[q]
        j = np.searchsorted(ends, d)
        if j >= m:
            j = m - 1
        start = ends[j - 1] if j > 0 else 0.0
        tip = d - start
        if tip < 0.0:
            tip = 0.0
        if tip > lengths_mm[j]:
            tip = lengths_mm[j]
        if spinning[j]:
            out[q] = single_chain_insertion_force(
                lengths_mm, curvatures_per_mm, mu_rot, fc_rot, j + 1, tip, params[P_FP_ROT]
            )
        else:
            out[q] = single_chain_insertion_force(
                lengths_mm, curvatures_per_mm, mu_norot, fc_norot, j + 1, tip, params[P_FP_NOROT]
            )
    return out


@njit(cache=True, nogil=True)
def dense_profile(
    lengths_mm: np.ndarray,
    curvatures_per_mm: np.ndarray,
    mu_rot: np.ndarray,
    fc_rot: np.ndarray,
    mu_norot: np.ndarray,
    fc_norot: np.ndarray,
    n_distal: np.ndarray,
    active: np.ndarray,
    intervals: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample both chains' n(s) along a path, segment by segment, base -> tip.

    Segment i gets intervals[i] + 1 points from its proximal to its distal end, so every
    inner boundary appears twice (once per side) and jumps of f_perp are kept. Each value
    is the step from the chain's distal-end value over the remaining distance, so the
    proximal-end sample equals the chain state exactly. Returns (s_mm, n[2, P], segment).
    """
    m = lengths_mm.shape[0]
    total = 0
    for i in range(m):
        total += intervals[i] + 1
    s_out = np.empty(total)
    n_out = np.full((2, total), np.nan)
    seg_out = np.empty(total, dtype=np.int64)
    start = 0.0
    p = 0
    for i in range(m):
        q = intervals[i]
        length = lengths_mm[i]
        end = start + length
        k = curvatures_per_mm[i]
        for j in range(q + 1):
            if j == q:
                s_out[p] = end
                dist = 0.0
            else:
                s_out[p] = start + length * (j / q)
                dist = length if j == 0 else length * ((q - j) / q)
            seg_out[p] = i
            if active[0, i]:
                n_out[0, p] = step_axial_force(n_distal[0, i], dist, k, mu_rot[i], fc_rot[i])
            if active[1, i]:
                n_out[1, p] = step_axial_force(n_distal[1, i], dist, k, mu_norot[i], fc_norot[i])
            p += 1
        start = end
    return s_out, n_out, seg_out
