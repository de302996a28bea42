"""Whole-path force evaluation, insertion-force curves, shear depth (docs/science.md).

Thin numpy wrappers around :mod:`services.forcemodel.kernels`; the numbers come from the
same compiled update rule the planner uses incrementally.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from services.forcemodel import kernels
from services.forcemodel.model import FrictionModel
from services.forcemodel.path import SegmentPath

DEFAULT_SAMPLES_PER_MM = 10.0
MAX_PROFILE_POINTS = 2_000_000
"""Upper bound on dense profile size, to fail clearly instead of exhausting memory."""


@dataclass(frozen=True, eq=False)
class ForceProfile:
    """Dense samples along the shaft, base (s = 0) to tip.

    Each segment contributes its proximal end, ``intervals`` inner points and its distal
    end, so segment boundaries appear twice (n is continuous there, f_perp may jump).

    ``n_mN``: axial compression. For a single model the one chain. For a double model the
    larger of the chains active at that point (a chain is active from the segment where it
    starts toward the base), so ``normal_force_mN_per_mm = kappa * n_mN`` is exactly the
    planner's cost density max(f_perp,rot, f_perp,norot). ``n_rot_mN`` / ``n_norot_mN``
    are the individual chains (NaN where a chain has not started), double models only.
    """

    s_mm: np.ndarray
    n_mN: np.ndarray
    normal_force_mN_per_mm: np.ndarray
    segment_index: np.ndarray
    n_rot_mN: np.ndarray | None = None
    n_norot_mN: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class ForceEvaluation:
    """Result of :func:`evaluate`.

    ``max_normal_force_mN_per_mm`` is the exact peak (taken at segment proximal ends, not
    from the samples); ``insertion_force_mN`` is n(0) as defined for ``profile.n_mN``;
    ``argmax_s_mm`` the smallest arc length where the peak is attained (0 if the path is
    straight); ``segment_peak_mN_per_mm`` the peak f_perp on each segment.
    """

    max_normal_force_mN_per_mm: float
    insertion_force_mN: float
    argmax_s_mm: float
    total_length_mm: float
    segment_peak_mN_per_mm: np.ndarray
    profile: ForceProfile


@dataclass(frozen=True, eq=False)
class GeneralProfile:
    """Numerically integrated n(s) and f_perp(s) for smoothly varying mu, f_c, kappa."""

    s_mm: np.ndarray
    n_mN: np.ndarray
    normal_force_mN_per_mm: np.ndarray


def _friction_arrays(
    path: SegmentPath, model: FrictionModel
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    if path.heterogeneous and model.is_double:
        raise ValueError(
            "per-segment mu/f_c (heterogeneous tissue) is supported only with "
            "single-parameter models"
        )
    return path.friction_arrays(
        model.mu_rot, model.f_c_rot_mN_per_mm, model.mu_norot, model.f_c_norot_mN_per_mm
    )


def peak_normal_force(path: SegmentPath, model: FrictionModel) -> float:
    """The planner's cost: max f_perp over the path (mN/mm), without building a profile."""
    params = model.kernel_params()
    if not path.heterogeneous:
        return float(kernels.peak_normal_force(path.length_mm, path.curvature_per_mm, params))
    mr, fr, mn, fn = _friction_arrays(path, model)
    return float(
        kernels.truncated_peak(
            path.length_mm,
            path.curvature_per_mm,
            mr,
            fr,
            mn,
            fn,
            params,
            path.n_segments,
            float(path.length_mm[-1]),
        )
    )


def evaluate(
    path: SegmentPath,
    model: FrictionModel,
    *,
    samples_per_mm: float = DEFAULT_SAMPLES_PER_MM,
) -> ForceEvaluation:
    """Evaluate the force model on a whole path (the final shape of an insertion)."""
    mr, fr, mn, fn = _friction_arrays(path, model)
    return evaluate_arrays(
        path, model.kernel_params(), mr, fr, mn, fn, samples_per_mm=samples_per_mm
    )


def evaluate_arrays(
    path: SegmentPath,
    params: np.ndarray,
    mu_rot: np.ndarray,
    f_c_rot_mN_per_mm: np.ndarray,
    mu_norot: np.ndarray,
    f_c_norot_mN_per_mm: np.ndarray,
    *,
    samples_per_mm: float = DEFAULT_SAMPLES_PER_MM,
) -> ForceEvaluation:
    """:func:`evaluate` with the per-segment friction and the kernel parameters given.

    The one evaluation body behind :func:`evaluate` and the tissue-aware evaluation of
    :mod:`services.forcemodel.tissues`, so a path in one tissue goes through exactly the
    same arithmetic either way. ``path``'s own friction overrides are ignored here.
    """
    if not (math.isfinite(samples_per_mm) and samples_per_mm > 0.0):
        raise ValueError(f"samples_per_mm must be finite and > 0, got {samples_per_mm!r}")
    mr, fr, mn, fn = mu_rot, f_c_rot_mN_per_mm, mu_norot, f_c_norot_mN_per_mm
    is_double = params[kernels.P_IS_DOUBLE] != 0.0
    lengths = path.length_mm
    curv = path.curvature_per_mm
    n_dist, _n_prox, active, seg_peak, peak = kernels.chain_states(
        lengths, curv, mr, fr, mn, fn, params
    )
    intervals = np.maximum(1, np.ceil(lengths * samples_per_mm)).astype(np.int64)
    n_points = int(np.sum(intervals + 1))
    if n_points > MAX_PROFILE_POINTS:
        raise ValueError(
            f"profile would have {n_points} points (limit {MAX_PROFILE_POINTS}); "
            "lower samples_per_mm"
        )
    s, n_chains, seg_index = kernels.dense_profile(
        lengths, curv, mr, fr, mn, fn, n_dist, active, intervals
    )
    if is_double:
        n_rot = n_chains[0]
        n_norot = n_chains[1]
        # At least one chain is active on every segment (the thresholds overlap).
        n = np.fmax(n_rot, n_norot)
    else:
        n_rot = None
        n_norot = None
        n = n_chains[0]
    normal = curv[seg_index] * n
    hits = np.flatnonzero(seg_peak == peak)
    argmax_s = float(path.start_s_mm[hits[0]]) if peak > 0.0 and hits.size else 0.0
    for arr in (s, n, normal, seg_index, seg_peak):
        arr.setflags(write=False)
    if n_rot is not None and n_norot is not None:
        n_rot.setflags(write=False)
        n_norot.setflags(write=False)
    profile = ForceProfile(
        s_mm=s,
        n_mN=n,
        normal_force_mN_per_mm=normal,
        segment_index=seg_index,
        n_rot_mN=n_rot,
        n_norot_mN=n_norot,
    )
    return ForceEvaluation(
        max_normal_force_mN_per_mm=float(peak),
        insertion_force_mN=float(n[0]),
        argmax_s_mm=argmax_s,
        total_length_mm=float(s[-1]),
        segment_peak_mN_per_mm=seg_peak,
        profile=profile,
    )


def _spinning_for(run_path: SegmentPath, model: FrictionModel) -> np.ndarray:
    if run_path.spinning is not None:
        return np.asarray(run_path.spinning, dtype=np.bool_)
    if model.is_double:
        raise ValueError(
            "a double-parameter model needs the commanded 'spinning' state of every segment"
        )
    return np.ones(run_path.n_segments, dtype=np.bool_)


def insertion_force_curve(
    run_path: SegmentPath,
    model: FrictionModel,
    depths_mm: Sequence[float] | np.ndarray,
) -> np.ndarray:
    """Predicted axial insertion force F_ins (mN) at each insertion depth (docs/science.md).

    At depth d the shape is the run path truncated at d, and one chain covers the whole
    inserted shape with the parameters of the tip segment's rotation state at d
    (``spinning`` -> rot parameters, else norot). On a segment boundary the tip segment is
    the one just completed; at depth 0 F_ins is the first segment's piercing force.
    """
    depths = np.array(depths_mm, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(depths)):
        raise ValueError("depths_mm must be finite")
    total = run_path.total_length_mm
    if depths.size and (depths.min() < 0.0 or depths.max() > total * (1.0 + 1e-12)):
        raise ValueError(f"depths_mm must lie in [0, {total}] (the run's length)")
    mr, fr, mn, fn = _friction_arrays(run_path, model)
    spinning = _spinning_for(run_path, model)
    return np.asarray(
        kernels.insertion_force_curve_kernel(
            run_path.length_mm,
            run_path.curvature_per_mm,
            mr,
            fr,
            mn,
            fn,
            spinning,
            model.kernel_params(),
            np.minimum(depths, total),
        )
    )


def shear_depth(
    run_path: SegmentPath,
    model: FrictionModel,
    f_shear_mN_per_mm: float | None = None,
    *,
    tol_mm: float = 1e-10,
) -> float | None:
    """Earliest insertion depth (mm) at which the peak f_perp of the inserted shape exceeds
    f_shear (docs/science.md, fitting), or None if the run never reaches it.

    The cost is the model's planner cost (two chains for a double model) of the shape
    truncated at that depth. ``f_shear_mN_per_mm`` defaults to the model's threshold.
    """
    threshold = model.shear_force_mN_per_mm if f_shear_mN_per_mm is None else f_shear_mN_per_mm
    if threshold is None:
        raise ValueError("no f_shear given and the model has no shear_force_mN_per_mm")
    if not (math.isfinite(threshold) and threshold > 0.0):
        raise ValueError(f"f_shear must be finite and > 0, got {threshold!r}")
    if not (math.isfinite(tol_mm) and tol_mm > 0.0):
        raise ValueError(f"tol_mm must be finite and > 0, got {tol_mm!r}")
    mr, fr, mn, fn = _friction_arrays(run_path, model)
    depth = float(
        kernels.shear_depth_kernel(
            run_path.length_mm,
            run_path.curvature_per_mm,
            mr,
            fr,
            mn,
            fn,
            model.kernel_params(),
            float(threshold),
            float(tol_mm),
        )
    )
    return None if math.isnan(depth) else depth


def general_profile(
    length_mm: float,
    kappa_per_mm: Callable[[float], float],
    mu: Callable[[float], float],
    f_c_mN_per_mm: Callable[[float], float],
    pierce_force_mN: float,
    *,
    s_eval_mm: Sequence[float] | np.ndarray | None = None,
    breakpoints_mm: Sequence[float] = (),
    rtol: float = 1e-12,
    atol_mN: float = 1e-10,
) -> GeneralProfile:
    """Integrate dn/ds = -mu f_c - mu kappa n backward from n(L) = F_p with scipy.

    The general (heterogeneous) model of docs/science.md (force model) for arbitrary mu(s), f_c(s),
    kappa(s); used to cross-check the closed form. ``breakpoints_mm`` are arc lengths
    where the functions may jump: integration restarts there and each piece evaluates the
    functions strictly inside itself, so piecewise-constant inputs are integrated exactly
    up to the tolerance. ``s_eval_mm`` defaults to 1001 evenly spaced points.
    """
    from scipy.integrate import solve_ivp  # deferred: keeps CLI and worker start-up fast

    if not (math.isfinite(length_mm) and length_mm > 0.0):
        raise ValueError(f"length_mm must be finite and > 0, got {length_mm!r}")
    if s_eval_mm is None:
        s_eval = np.linspace(0.0, length_mm, 1001)
    else:
        s_eval = np.array(s_eval_mm, dtype=np.float64)
        if s_eval.size and (s_eval.min() < 0.0 or s_eval.max() > length_mm):
            raise ValueError("s_eval_mm must lie in [0, length_mm]")
    cuts = sorted({0.0, float(length_mm), *(float(b) for b in breakpoints_mm if 0 < b < length_mm)})
    n_out = np.full(s_eval.shape, np.nan)
    n_b = float(pierce_force_mN)
    for a, b in zip(cuts[-2::-1], cuts[:0:-1], strict=True):
        inset = 1e-9 * (b - a)

        def rhs(
            s: float, y: np.ndarray, a: float = a, b: float = b, inset: float = inset
        ) -> list[float]:
            sc = min(max(s, a + inset), b - inset)
            m = mu(sc)
            return [-m * f_c_mN_per_mm(sc) - m * kappa_per_mm(sc) * y[0]]

        idx = np.flatnonzero((s_eval >= a) & (s_eval <= b))
        t_eval = np.unique(np.concatenate((s_eval[idx], [a])))[::-1]
        sol = solve_ivp(rhs, (b, a), [n_b], method="DOP853", t_eval=t_eval, rtol=rtol, atol=atol_mN)
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed on [{a}, {b}]: {sol.message}")
        values = sol.y[0]
        n_out[idx] = np.interp(s_eval[idx], t_eval[::-1], values[::-1])
        n_b = float(values[-1])
    kappa_vals = np.array([kappa_per_mm(float(s)) for s in s_eval])
    return GeneralProfile(s_mm=s_eval, n_mN=n_out, normal_force_mN_per_mm=kappa_vals * n_out)
