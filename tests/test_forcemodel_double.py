"""Double-parameter model: chain start rules at the 0.1 / 0.9 kappa_max thresholds.

Expected values are hand-composed from the closed form (docs/science.md) (math.exp), chain by chain.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from services.forcemodel.evaluate import evaluate, general_profile
from services.forcemodel.model import FrictionModel
from services.forcemodel.path import SegmentPath

KMAX = 0.02
# Distinct chains so that starting a chain in the wrong place changes the answer.
MODEL = FrictionModel.double(
    pierce_force_rot_mN=60.0,
    pierce_force_norot_mN=200.0,
    mu_rot=0.15,
    mu_norot=0.35,
    f_c_rot_mN_per_mm=40.0,
    f_c_norot_mN_per_mm=25.0,
    kappa_max_per_mm=KMAX,
)
ROT = (MODEL.pierce_force_rot_mN, MODEL.mu_rot, MODEL.f_c_rot_mN_per_mm)
NOROT = (MODEL.pierce_force_norot_mN, MODEL.mu_norot, MODEL.f_c_norot_mN_per_mm)


def spec_step(n_end: float, length: float, k: float, mu: float, fc: float) -> float:
    if k == 0.0:
        return n_end + mu * fc * length
    return -fc / k + (n_end + fc / k) * math.exp(mu * k * length)


def chain_from(segments: list[tuple[float, float]], first: int, chain: tuple[float, float, float]):  # type: ignore[no-untyped-def]
    """Proximal-end n of a chain started at segment index ``first`` (base->tip indexing)."""
    fp, mu, fc = chain
    n = fp
    out = {}
    for i in range(first, -1, -1):
        length, k = segments[i]
        n = spec_step(n, length, k, mu, fc)
        out[i] = n
    return out


def peak_of(segments: list[tuple[float, float]], chains: dict[str, int | None]) -> float:
    best = 0.0
    for name, first in chains.items():
        if first is None:
            continue
        values = chain_from(segments, first, ROT if name == "rot" else NOROT)
        for i, n in values.items():
            best = max(best, segments[i][1] * n)
    return best


def constant(value: float) -> Callable[[float], float]:
    return lambda s: value


HI = 0.9 * KMAX
LO = 0.1 * KMAX
ABOVE_HI = math.nextafter(HI, math.inf)
BELOW_LO = math.nextafter(LO, 0.0)


@pytest.mark.parametrize(
    ("k_tip", "rot_starts", "norot_starts"),
    [
        (HI, True, True),  # k = 0.9 kmax: still rotating, also non-rotating
        (ABOVE_HI, False, True),  # just above: non-rotating only
        (LO, True, True),  # k = 0.1 kmax: non-rotating, also rotating
        (BELOW_LO, True, False),  # just below: rotating only
        (0.0, True, False),
        (KMAX, False, True),
        (0.5 * KMAX, True, True),
    ],
)
def test_single_segment_classification(k_tip: float, rot_starts: bool, norot_starts: bool) -> None:
    segs = [(30.0, k_tip)]
    ev = evaluate(SegmentPath.from_segments(segs), MODEL, samples_per_mm=1.0)
    prof = ev.profile
    assert prof.n_rot_mN is not None and prof.n_norot_mN is not None
    assert bool(np.all(np.isfinite(prof.n_rot_mN))) is rot_starts
    assert bool(np.all(np.isnan(prof.n_rot_mN))) is not rot_starts
    assert bool(np.all(np.isfinite(prof.n_norot_mN))) is norot_starts
    want = peak_of(segs, {"rot": 0 if rot_starts else None, "norot": 0 if norot_starts else None})
    assert ev.max_normal_force_mN_per_mm == pytest.approx(want, rel=1e-12)
    # n_mN is the larger active chain at every sample.
    both = np.fmax(prof.n_rot_mN, prof.n_norot_mN)
    assert np.array_equal(prof.n_mN, both)


def test_chains_start_at_first_segment_of_their_state_from_tip() -> None:
    # base -> tip: arc (non-rotating only), mid (both), straight (rotating only), arc tip.
    segs = [(25.0, KMAX), (15.0, 0.5 * KMAX), (20.0, 0.0), (10.0, ABOVE_HI)]
    ev = evaluate(SegmentPath.from_segments(segs), MODEL, samples_per_mm=1.0)
    # norot chain starts at the tip (segment 3); rot chain at segment 2 (the straight one).
    want = peak_of(segs, {"rot": 2, "norot": 3})
    assert ev.max_normal_force_mN_per_mm == pytest.approx(want, rel=1e-12)
    prof = ev.profile
    assert prof.n_rot_mN is not None and prof.n_norot_mN is not None
    on_tip = prof.segment_index == 3
    assert np.all(np.isnan(prof.n_rot_mN[on_tip]))
    on_straight = prof.segment_index == 2
    # The rot chain's value at the straight segment's distal end is its piercing force.
    assert prof.n_rot_mN[on_straight][-1] == MODEL.pierce_force_rot_mN
    # Each chain integrates with its own mu, f_c over every more proximal segment.
    rot_vals = chain_from(segs, 2, ROT)
    norot_vals = chain_from(segs, 3, NOROT)
    starts = np.flatnonzero(np.diff(prof.segment_index, prepend=-1) != 0)
    for i in range(4):
        p = starts[i]
        if i <= 2:
            assert prof.n_rot_mN[p] == pytest.approx(rot_vals[i], rel=1e-12)
        assert prof.n_norot_mN[p] == pytest.approx(norot_vals[i], rel=1e-12)
    assert ev.insertion_force_mN == pytest.approx(max(rot_vals[0], norot_vals[0]), rel=1e-12)


def test_chain_missing_when_no_segment_is_in_its_state() -> None:
    segs = [(40.0, KMAX), (30.0, 0.95 * KMAX)]
    ev = evaluate(SegmentPath.from_segments(segs), MODEL)
    assert ev.profile.n_rot_mN is not None
    assert np.all(np.isnan(ev.profile.n_rot_mN))
    assert ev.max_normal_force_mN_per_mm == pytest.approx(
        peak_of(segs, {"rot": None, "norot": 1}), rel=1e-12
    )


def test_kappa_max_moves_the_thresholds() -> None:
    segs = [(30.0, 0.0), (30.0, 0.015)]
    path = SegmentPath.from_segments(segs)
    # With kappa_max 0.02, k = 0.015 is both (rot chain starts at the tip).
    both = evaluate(path, MODEL).max_normal_force_mN_per_mm
    assert both == pytest.approx(peak_of(segs, {"rot": 1, "norot": 1}), rel=1e-12)
    # With kappa_max 0.016, 0.015 > 0.9 * 0.016: the rot chain starts at the straight one.
    narrow = MODEL.with_kappa_max(0.016)
    got = evaluate(path, narrow).max_normal_force_mN_per_mm
    assert got == pytest.approx(peak_of(segs, {"rot": 0, "norot": 1}), rel=1e-12)


def test_each_chain_matches_solve_ivp() -> None:
    rng = np.random.default_rng(99)
    for _ in range(5):
        m = int(rng.integers(2, 7))
        lengths = rng.uniform(2.0, 30.0, m)
        curv = rng.choice([0.0, 0.3 * KMAX, 0.7 * KMAX, KMAX], m)
        ev = evaluate(
            SegmentPath(length_mm=lengths, curvature_per_mm=curv), MODEL, samples_per_mm=1
        )
        ends = np.cumsum(lengths)
        prof = ev.profile
        for chain, arr in (("rot", prof.n_rot_mN), ("norot", prof.n_norot_mN)):
            assert arr is not None
            active = np.flatnonzero(np.isfinite(arr))
            if active.size == 0:
                continue
            first_seg = int(prof.segment_index[active[-1]])
            length = float(ends[first_seg])
            fp, mu, fc = ROT if chain == "rot" else NOROT
            s_eval = np.unique(prof.s_mm[active])

            def kappa(s: float, ends: np.ndarray = ends, curv: np.ndarray = curv) -> float:
                return float(curv[min(int(np.searchsorted(ends, s)), len(curv) - 1)])

            ref = general_profile(
                length,
                kappa,
                constant(mu),
                constant(fc),
                fp,
                s_eval_mm=s_eval,
                breakpoints_mm=list(ends[:first_seg]),
            )
            got = np.interp(s_eval, prof.s_mm[active], arr[active])
            assert np.max(np.abs(got - ref.n_mN) / ref.n_mN) < 1e-8


def test_heterogeneous_tissue_rejected_for_double_models() -> None:
    path = SegmentPath(length_mm=[10.0], curvature_per_mm=[0.01], mu=[0.2], f_c_mN_per_mm=[10.0])
    with pytest.raises(ValueError, match="single-parameter"):
        evaluate(path, MODEL)
