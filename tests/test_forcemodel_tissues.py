"""Tissue-aware evaluation (services/forcemodel/tissues.py) against an independent ODE solve.

The reference integrates the model's ODE dn/ds = -mu f_c - mu kappa n (docs/science.md,
force model) with scipy's solve_ivp, backward from n(L) = F_p of the tip tissue, restarting
at every switch point (segment ends and tissue crossings) so that each piece has constant
coefficients. It knows nothing of the closed-form step or of how the code cuts the path.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from services.forcemodel import FrictionModel, SegmentPath, evaluate, get_preset
from services.forcemodel.tissues import (
    BOUNDARY_SNAP_MM,
    TissueInterval,
    TissueTable,
    evaluate_tissues,
    split_path,
)

WALL = FrictionModel.single(60.0, 0.05, 150.0, shear_force_mN_per_mm=20.0)
LUNG = FrictionModel.single(120.0, 0.02, 300.0, shear_force_mN_per_mm=8.0)
TUMOUR = FrictionModel.single(400.0, 0.3, 40.0, shear_force_mN_per_mm=30.0)
TABLE = TissueTable(default=LUNG, tissues={"wall": WALL, "tumour": TUMOUR})


def _ode_chain(
    lengths: list[float],
    curvatures: list[float],
    intervals: list[tuple[float, float, FrictionModel]],
    *,
    mu_of: str,
    fc_of: str,
    fp: float,
    s_query: np.ndarray,
) -> np.ndarray:
    """n(s) at s_query from solve_ivp, piecewise between all switch points (backward)."""
    seg_ends = np.cumsum(lengths)
    total = float(seg_ends[-1])
    points = sorted({0.0, total, *seg_ends.tolist(), *(iv[0] for iv in intervals)})
    points = [p for p in points if 0.0 <= p <= total]

    def coeffs(mid: float) -> tuple[float, float, float]:
        j = int(np.searchsorted(seg_ends, mid))
        model = next(m for a, b, m in intervals if a <= mid < b or (b == total and mid == b))
        return curvatures[j], getattr(model, mu_of), getattr(model, fc_of)

    out = np.full(s_query.shape, np.nan)
    n_b = fp
    for a, b in zip(points[-2::-1], points[:0:-1], strict=True):
        k, mu, fc = coeffs(0.5 * (a + b))
        inside = np.flatnonzero((s_query >= a) & (s_query <= b))
        t_eval = np.unique(np.concatenate(([a, b], s_query[inside])))[::-1]
        sol = solve_ivp(
            lambda _s, y, k=k, mu=mu, fc=fc: [-mu * fc - mu * k * y[0]],
            (b, a),
            [n_b],
            method="DOP853",
            t_eval=t_eval,
            rtol=1e-13,
            atol=1e-12,
        )
        assert sol.success
        values = dict(zip(sol.t.tolist(), sol.y[0].tolist(), strict=True))
        for i in inside:
            out[i] = values[float(s_query[i])]
        n_b = values[a]
    return out


def _intervals(bounds: list[tuple[float, float, str]]) -> list[TissueInterval]:
    return [TissueInterval(a, b, name) for a, b, name in bounds]


def _with_models(
    bounds: list[tuple[float, float, str]],
) -> list[tuple[float, float, FrictionModel]]:
    return [(a, b, TABLE.model_for(name)) for a, b, name in bounds]


@pytest.mark.parametrize("preset", ["force-single", "shear-single", "shear-double"])
def test_one_tissue_is_bit_for_bit_todays_evaluation(preset: str) -> None:
    model = get_preset(preset)
    rng = np.random.default_rng(7)
    for _ in range(5):
        m = int(rng.integers(1, 9))
        path = SegmentPath(rng.uniform(0.5, 30.0, m), rng.uniform(0.0, 0.02, m))
        total = path.total_length_mm
        ref = evaluate(path, model)
        other = dataclasses.replace(
            model,
            pierce_force_rot_mN=2.0 * model.pierce_force_rot_mN,
            pierce_force_norot_mN=2.0 * model.pierce_force_norot_mN,
        )
        cases = [
            evaluate_tissues(path, TissueTable.single(model)),
            evaluate_tissues(path, TissueTable.single(model), _intervals([(0, total, "default")])),
            # Several intervals of one tissue are one tissue: nothing is cut.
            evaluate_tissues(
                path,
                TissueTable.single(model),
                _intervals([(0, total / 3, "default"), (total / 3, total, "default")]),
            ),
            evaluate_tissues(
                path,
                TissueTable(default=other, tissues={"only": model}),
                _intervals([(0, total, "only")]),
            ),
        ]
        for got in cases:
            ev = got.evaluation
            assert ev.max_normal_force_mN_per_mm == ref.max_normal_force_mN_per_mm
            assert ev.insertion_force_mN == ref.insertion_force_mN
            assert ev.argmax_s_mm == ref.argmax_s_mm
            assert np.array_equal(ev.profile.s_mm, ref.profile.s_mm)
            assert np.array_equal(ev.profile.n_mN, ref.profile.n_mN)
            assert np.array_equal(
                ev.profile.normal_force_mN_per_mm, ref.profile.normal_force_mN_per_mm
            )
            assert np.array_equal(ev.segment_peak_mN_per_mm, ref.segment_peak_mN_per_mm)


def _check_against_ode(
    lengths: list[float],
    curvatures: list[float],
    bounds: list[tuple[float, float, str]],
) -> None:
    path = SegmentPath(lengths, curvatures)
    got = evaluate_tissues(path, TABLE, _intervals(bounds))
    ev = got.evaluation
    s = ev.profile.s_mm
    tip = TABLE.model_for(bounds[-1][2])
    ref = _ode_chain(
        lengths,
        curvatures,
        _with_models(bounds),
        mu_of="mu_rot",
        fc_of="f_c_rot_mN_per_mm",
        fp=tip.pierce_force_rot_mN,
        s_query=s,
    )
    np.testing.assert_allclose(ev.profile.n_mN, ref, rtol=1e-8, atol=0.0)
    assert ev.profile.n_mN[-1] == tip.pierce_force_rot_mN
    # f_perp from the ODE at the samples: the exact peak is attained at a piece's
    # proximal end, which is one of the samples.
    kappa = np.asarray(curvatures)[got.split.piece_segment_index[ev.profile.segment_index]]
    np.testing.assert_allclose(
        ev.max_normal_force_mN_per_mm, np.max(kappa * ref), rtol=1e-8, atol=0.0
    )
    # The tissue reported at each sample is the one named by the intervals.
    for si, name, piece in zip(
        s.tolist(), got.sample_tissue(), ev.profile.segment_index.tolist(), strict=True
    ):
        a, b = got.split.pieces.start_s_mm[piece], np.cumsum(got.split.pieces.length_mm)[piece]
        mid = 0.5 * (a + b)
        expected = next(n for lo, hi, n in bounds if lo <= mid < hi)
        assert name == expected, si


def test_three_tissues_crossing_inside_segments_match_the_ode() -> None:
    # Wall, lung, tumour: each crossing lies strictly inside a curved segment.
    _check_against_ode(
        [12.0, 25.0, 18.0, 9.0],
        [0.0, 0.012, 0.02, 0.015],
        [(0.0, 7.5, "wall"), (7.5, 48.25, "default"), (48.25, 64.0, "tumour")],
    )


def test_several_tissues_and_a_fissure_match_the_ode() -> None:
    # Several crossings in one segment and a tissue that comes back (lung, fissure, lung).
    _check_against_ode(
        [30.0, 40.0],
        [0.01, 0.018],
        [
            (0.0, 4.0, "wall"),
            (4.0, 31.0, "default"),
            (31.0, 32.5, "wall"),
            (32.5, 60.0, "default"),
            (60.0, 70.0, "tumour"),
        ],
    )


def test_a_crossing_exactly_at_a_segment_end_cuts_nothing() -> None:
    lengths = [20.0, 15.0, 10.0]
    bounds = [(0.0, 20.0, "wall"), (20.0, 35.0, "default"), (35.0, 45.0, "tumour")]
    split = split_path(SegmentPath(lengths, [0.005, 0.015, 0.02]), TABLE, _intervals(bounds))
    assert split.pieces.n_segments == 3
    assert split.piece_tissue == ("wall", "default", "tumour")
    _check_against_ode(lengths, [0.005, 0.015, 0.02], bounds)
    # A crossing a hair away from a segment end is taken at that end, not as a sliver.
    near = [
        (0.0, 20.0 + 0.1 * BOUNDARY_SNAP_MM, "wall"),
        (20.0 + 0.1 * BOUNDARY_SNAP_MM, 45.0, "tumour"),
    ]
    split = split_path(SegmentPath(lengths, [0.005, 0.015, 0.02]), TABLE, _intervals(near))
    assert split.pieces.n_segments == 3
    assert split.piece_tissue == ("wall", "tumour", "tumour")


def test_double_model_chains_follow_the_ode_in_each_tissue() -> None:
    base = get_preset("shear-double")
    stiff = FrictionModel.double(90.0, 200.0, 0.3, 0.35, 60.0, 70.0)
    soft = FrictionModel.double(50.0, 80.0, 0.1, 0.12, 30.0, 35.0)
    table = TissueTable(default=base, tissues={"stiff": stiff, "soft": soft})
    # Every curvature in the band where both chains are active from the tip.
    lengths = [20.0, 20.0, 15.0]
    curvatures = [0.005, 0.012, 0.01]
    bounds = [(0.0, 10.0, "soft"), (10.0, 42.0, "default"), (42.0, 55.0, "stiff")]
    got = evaluate_tissues(SegmentPath(lengths, curvatures), table, _intervals(bounds))
    prof = got.evaluation.profile
    with_models = [(a, b, table.model_for(n)) for a, b, n in bounds]
    for chain, values, fp in (
        ("rot", prof.n_rot_mN, stiff.pierce_force_rot_mN),
        ("norot", prof.n_norot_mN, stiff.pierce_force_norot_mN),
    ):
        ref = _ode_chain(
            lengths,
            curvatures,
            with_models,
            mu_of=f"mu_{chain}",
            fc_of=f"f_c_{chain}_mN_per_mm",
            fp=fp,
            s_query=prof.s_mm,
        )
        assert values is not None
        np.testing.assert_allclose(values, ref, rtol=1e-8, atol=0.0)


def test_force_margin_is_the_peak_ratio_to_the_local_shear_threshold() -> None:
    path = SegmentPath([12.0, 25.0, 18.0], [0.01, 0.02, 0.015])
    bounds = [(0.0, 6.0, "wall"), (6.0, 40.0, "default"), (40.0, 55.0, "tumour")]
    got = evaluate_tissues(path, TABLE, _intervals(bounds))
    shear = {"wall": 20.0, "default": 8.0, "tumour": 30.0}
    ratios = got.evaluation.profile.normal_force_mN_per_mm / np.array(
        [shear[n] for n in got.sample_tissue()]
    )
    assert got.force_margin == pytest.approx(float(np.max(ratios)), rel=1e-12)
    no_shear = TissueTable(default=LUNG.with_shear_force(None), tissues={"wall": WALL})
    assert (
        evaluate_tissues(
            path, no_shear, _intervals([(0, 6, "wall"), (6, 55, "default")])
        ).force_margin
        is None
    )


@pytest.mark.parametrize(
    ("bounds", "message"),
    [
        ([(1.0, 55.0, "wall")], "start at s = 0"),
        ([(0.0, 10.0, "wall"), (11.0, 55.0, "default")], "contiguous"),
        ([(0.0, 10.0, "wall"), (9.0, 55.0, "default")], "contiguous"),
        ([(0.0, 50.0, "wall")], "cover the whole path"),
        ([(0.0, 60.0, "wall")], "cover the whole path"),
        ([(0.0, 55.0, "bone")], "unknown tissue 'bone'"),
    ],
)
def test_bad_intervals_are_refused_clearly(
    bounds: list[tuple[float, float, str]], message: str
) -> None:
    path = SegmentPath([30.0, 25.0], [0.0, 0.01])
    with pytest.raises(ValueError, match=message):
        evaluate_tissues(path, TABLE, _intervals(bounds))


def test_bad_tables_and_intervals_are_refused_clearly() -> None:
    with pytest.raises(ValueError, match="of one kind"):
        TissueTable(default=LUNG, tissues={"t": get_preset("shear-double")})
    with pytest.raises(ValueError, match="kappa_max"):
        TissueTable(default=LUNG, tissues={"t": WALL.with_kappa_max(0.05)})
    with pytest.raises(ValueError, match="default entry"):
        TissueTable(default=LUNG, tissues={"default": WALL})
    with pytest.raises(ValueError, match="tissue name"):
        TissueTable(default=LUNG, tissues={"Bad Name": WALL})
    with pytest.raises(ValueError, match="s_end_mm > s_start_mm"):
        TissueInterval(5.0, 5.0, "wall")
    with pytest.raises(ValueError, match="finite"):
        TissueInterval(0.0, float("nan"), "wall")
    path = SegmentPath([10.0], [0.01], mu=[0.1])
    with pytest.raises(ValueError, match="one or the other"):
        evaluate_tissues(path, TABLE)
