"""The planner's O(1) incremental update equals whole-path evaluation, bit for bit."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numba import njit

from services.forcemodel import kernels
from services.forcemodel.evaluate import evaluate
from services.forcemodel.model import FrictionModel
from services.forcemodel.path import SegmentPath
from services.forcemodel.presets import PRESETS

KMAX = 0.02
ROOT = (0.0, 0.0, False, False, 0.0)

# Curvatures concentrate on the interesting values: 0, thresholds (and their neighbours), kmax.
special_k = st.sampled_from(
    [
        0.0,
        0.1 * KMAX,
        math.nextafter(0.1 * KMAX, 0.0),
        math.nextafter(0.1 * KMAX, 1.0),
        0.9 * KMAX,
        math.nextafter(0.9 * KMAX, 0.0),
        math.nextafter(0.9 * KMAX, 1.0),
        KMAX,
    ]
)
curvature = st.one_of(special_k, st.floats(0.0, 1.2 * KMAX, allow_nan=False))
segment = st.tuples(st.floats(1e-3, 80.0, allow_nan=False), curvature)
positive = st.floats(1.0, 500.0, allow_nan=False)
mu = st.floats(0.0, 0.6, allow_nan=False)
fc = st.floats(0.0, 80.0, allow_nan=False)


@st.composite
def models(draw: st.DrawFn) -> FrictionModel:
    if draw(st.booleans()):
        return FrictionModel.single(draw(positive), draw(mu), draw(fc), kappa_max_per_mm=KMAX)
    return FrictionModel.double(
        draw(positive),
        draw(positive),
        draw(mu),
        draw(mu),
        draw(fc),
        draw(fc),
        kappa_max_per_mm=KMAX,
    )


def reference_peak(segments: list[tuple[float, float]], model: FrictionModel) -> float:
    """Independent pure-Python statement of docs/science.md, force model (naive exp form)."""
    chains = [("rot", model.pierce_force_rot_mN, model.mu_rot, model.f_c_rot_mN_per_mm)]
    if model.is_double:
        chains.append(
            ("norot", model.pierce_force_norot_mN, model.mu_norot, model.f_c_norot_mN_per_mm)
        )
    best = 0.0
    for name, fp, m, f in chains:
        n: float | None = None
        for length, k in reversed(segments):
            in_state = (
                not model.is_double
                or (name == "rot" and k <= 0.9 * KMAX)
                or (name == "norot" and k >= 0.1 * KMAX)
            )
            if n is None and not in_state:
                continue
            start = fp if n is None else n
            x = m * k * length
            if x > 1e-3:
                n = -f / k + (start + f / k) * math.exp(x)
            else:  # series of f/k (e^x - 1): the naive form cancels for tiny k
                n = start * math.exp(x) + m * f * length * (1 + x / 2 + x * x / 6 + x**3 / 24)
            best = max(best, k * n)
    return best


@settings(
    max_examples=3000,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    derandomize=True,
)
@given(st.lists(segment, min_size=1, max_size=25), models())
def test_incremental_equals_whole_path(
    segs: list[tuple[float, float]], model: FrictionModel
) -> None:
    params = model.kernel_params()
    path = SegmentPath.from_segments(segs)
    ev = evaluate(path, model, samples_per_mm=0.01)
    state = ROOT
    n_rot_whole = ev.profile.n_rot_mN if model.is_double else ev.profile.n_mN
    n_norot_whole = ev.profile.n_norot_mN
    starts = np.flatnonzero(np.diff(ev.profile.segment_index, prepend=-1) != 0)
    for i in range(len(segs) - 1, -1, -1):
        length, k = segs[i]
        state = kernels.extend_chain_state(*state, length, k, params)
        n_rot, n_norot, started_rot, started_norot, peak = state
        # Bit-for-bit: the chain values at the proximal end of segment i.
        p = starts[i]
        assert n_rot_whole is not None
        if started_rot:
            assert n_rot == n_rot_whole[p]
        else:
            assert math.isnan(n_rot_whole[p])
        if model.is_double:
            assert n_norot_whole is not None
            if started_norot:
                assert n_norot == n_norot_whole[p]
            else:
                assert math.isnan(n_norot_whole[p])
        else:
            assert not started_norot and n_norot == 0.0
        assert peak == float(np.max(ev.segment_peak_mN_per_mm[i:]))
    assert state[4] == ev.max_normal_force_mN_per_mm
    assert state[2] or state[3]  # the thresholds overlap: some chain always starts
    want = reference_peak(segs, model)
    assert math.isclose(state[4], want, rel_tol=1e-9, abs_tol=1e-12)


@njit(cache=True)
def _tree_costs(
    lengths: np.ndarray, curvs: np.ndarray, parents: np.ndarray, params: np.ndarray
) -> np.ndarray:
    """A backward planner's tree: node i extends parents[i] (root -1) by one segment."""
    n = lengths.shape[0]
    n_rot = np.zeros(n)
    n_norot = np.zeros(n)
    s_rot = np.zeros(n, dtype=np.bool_)
    s_norot = np.zeros(n, dtype=np.bool_)
    peak = np.zeros(n)
    for i in range(n):
        p = parents[i]
        if p < 0:
            st = (0.0, 0.0, False, False, 0.0)
        else:
            st = (n_rot[p], n_norot[p], s_rot[p], s_norot[p], peak[p])
        a, b, c, d, e = kernels.extend_chain_state(
            st[0], st[1], st[2], st[3], st[4], lengths[i], curvs[i], params
        )
        n_rot[i] = a
        n_norot[i] = b
        s_rot[i] = c
        s_norot[i] = d
        peak[i] = e
    return peak


def test_tree_of_incremental_updates_matches_batched_whole_paths() -> None:
    """From compiled code (as the planner calls it): every tree node's cost equals the
    batched whole-path cost of its root-to-node path reversed into base -> tip order."""
    rng = np.random.default_rng(3)
    n = 3000
    lengths = rng.uniform(0.1, 30.0, n)
    curvs = rng.choice([0.0, 0.002, 0.018, 0.02, 0.011], n) * rng.choice([1.0, 0.999, 1.001], n)
    parents = np.array([-1] + [int(rng.integers(-1, i)) for i in range(1, n)], dtype=np.int64)
    for model in PRESETS.values():
        params = model.kernel_params()
        costs = _tree_costs(lengths, curvs, parents, params)
        seg_l: list[float] = []
        seg_k: list[float] = []
        offsets = [0]
        for i in range(n):
            chain = []
            j = i
            while j >= 0:
                chain.append(j)
                j = int(parents[j])
            # chain is node -> root = base -> tip (the root segment touches the target).
            seg_l.extend(lengths[chain])
            seg_k.extend(curvs[chain])
            offsets.append(len(seg_l))
        batch = kernels.peak_normal_force_batch(
            np.array(seg_l), np.array(seg_k), np.array(offsets, dtype=np.int64), params
        )
        assert np.array_equal(costs, batch)
