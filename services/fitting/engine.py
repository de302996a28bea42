"""Batched predictions of the force model over whole datasets, for fitting.

The fitter evaluates the model thousands of times on the same runs with different
parameters. Everything that does not depend on the parameters (CSR layout of all runs'
segments, the extended paths, sample offsets) is built once in :class:`RunBatch`, and
each prediction is one compiled loop over all runs calling the force model's own kernels
(:mod:`services.forcemodel.kernels`), so the fit and the planner share one definition:

* F_ins(d) (docs/science.md): n(0) of the shape truncated at d, one chain with the parameters of
  the tip segment's rotation state (``insertion_force_curve_kernel``);
* shear depth (docs/science.md): earliest d where the model's planner cost (two chains for a
  double model) of the truncated shape exceeds f_shear (``shear_depth_kernel``: exact
  segment search, then bisection to ``SHEAR_TOL_MM`` inside the segment, far below any
  finite-difference step the fitter takes).

Parameters are the contract's kernel vector float64[8] (``FrictionModel.kernel_params``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numba as nb
import numpy as np
from numpy.typing import NDArray

from services.fitting.runs import FloatArray, RunData
from services.forcemodel import kernels

IntArray = NDArray[np.int64]

#: Length by which the last segment is continued when predicting a run that would shear
#: only beyond its commanded path (keeps the residual continuous; see ``shear_depth``).
DEFAULT_EXTENSION_MM = 1000.0
#: Bisection tolerance of the shear-depth solve.
SHEAR_TOL_MM = 1e-9


@dataclass(frozen=True, eq=False)
class RunBatch:
    """Parameter-independent precomputation for a list of runs (CSR layout)."""

    run_ids: tuple[str, ...]
    seg_offsets: IntArray  # runs -> segments, size n_runs + 1
    seg_length_mm: FloatArray
    seg_curvature_per_mm: FloatArray
    seg_spinning: NDArray[np.bool_]
    ext_offsets: IntArray  # same runs, last segment continued by extension_mm
    ext_length_mm: FloatArray
    ext_curvature_per_mm: FloatArray
    extension_mm: float
    path_length_mm: FloatArray  # per run
    final_depth_mm: FloatArray  # per run
    sample_offsets: IntArray  # runs -> force samples, size n_runs + 1
    sample_depth_mm: FloatArray
    sample_force_mN: FloatArray
    sample_run: IntArray  # run index of each sample
    shear_status: tuple[str, ...]
    shear_depth_mm: FloatArray  # nan where not sheared

    @property
    def n_runs(self) -> int:
        return len(self.run_ids)

    @property
    def n_samples(self) -> int:
        return int(self.sample_depth_mm.size)

    @classmethod
    def from_runs(
        cls, runs: Sequence[RunData], *, extension_mm: float = DEFAULT_EXTENSION_MM
    ) -> RunBatch:
        if not runs:
            raise ValueError("at least one run is required")
        if not extension_mm > 0.0:
            raise ValueError("extension_mm must be > 0")
        counts = np.array([r.segment_length_mm.size for r in runs], dtype=np.int64)
        seg_offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        ext_offsets = np.concatenate([[0], np.cumsum(counts + 1)]).astype(np.int64)
        lengths = np.concatenate([r.segment_length_mm for r in runs])
        curv = np.concatenate([r.segment_curvature_per_mm for r in runs])
        ext_len = np.concatenate(
            [np.append(r.segment_length_mm, extension_mm) for r in runs]
        ).astype(np.float64)
        ext_curv = np.concatenate(
            [np.append(r.segment_curvature_per_mm, r.segment_curvature_per_mm[-1]) for r in runs]
        ).astype(np.float64)
        with_forces = [
            (i, r.force_depth_mm, r.force_mN)
            for i, r in enumerate(runs)
            if r.force_depth_mm is not None and r.force_mN is not None
        ]
        sample_counts = np.zeros(len(runs), dtype=np.int64)
        for i, d, _f in with_forces:
            sample_counts[i] = d.size
        sample_offsets = np.concatenate([[0], np.cumsum(sample_counts)]).astype(np.int64)
        if with_forces:
            depth = np.concatenate([d for _i, d, _f in with_forces]).astype(np.float64)
            force = np.concatenate([f for _i, _d, f in with_forces]).astype(np.float64)
        else:
            depth = np.empty(0, dtype=np.float64)
            force = np.empty(0, dtype=np.float64)
        return cls(
            run_ids=tuple(r.run_id for r in runs),
            seg_offsets=seg_offsets,
            seg_length_mm=np.ascontiguousarray(lengths, dtype=np.float64),
            seg_curvature_per_mm=np.ascontiguousarray(curv, dtype=np.float64),
            seg_spinning=np.concatenate([r.segment_spinning for r in runs]).astype(np.bool_),
            ext_offsets=ext_offsets,
            ext_length_mm=ext_len,
            ext_curvature_per_mm=ext_curv,
            extension_mm=float(extension_mm),
            path_length_mm=np.array([r.path_length_mm for r in runs]),
            final_depth_mm=np.array([r.final_depth_mm for r in runs]),
            sample_offsets=sample_offsets,
            sample_depth_mm=depth,
            sample_force_mN=force,
            sample_run=np.repeat(np.arange(len(runs), dtype=np.int64), sample_counts),
            shear_status=tuple(r.shear_status.value for r in runs),
            shear_depth_mm=np.array(
                [r.shear_depth_mm if r.shear_depth_mm is not None else np.nan for r in runs]
            ),
        )


@nb.njit(cache=True, nogil=True, inline="always")
def _uniform_coefficients(
    n: int, params: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Per-segment (mu_rot, fc_rot, mu_norot, fc_norot): the fitted model has one value each."""
    return (
        np.full(n, params[kernels.P_MU_ROT]),
        np.full(n, params[kernels.P_FC_ROT]),
        np.full(n, params[kernels.P_MU_NOROT]),
        np.full(n, params[kernels.P_FC_NOROT]),
    )


@nb.njit(cache=True, nogil=True)
def _insertion_force_batch(
    seg_offsets: IntArray,
    seg_len: FloatArray,
    seg_curv: FloatArray,
    seg_spin: NDArray[np.bool_],
    sample_offsets: IntArray,
    sample_depth: FloatArray,
    params: FloatArray,
    out: FloatArray,
) -> None:
    for r in range(seg_offsets.size - 1):
        s0 = sample_offsets[r]
        s1 = sample_offsets[r + 1]
        if s1 == s0:
            continue
        a = seg_offsets[r]
        b = seg_offsets[r + 1]
        n = b - a
        out[s0:s1] = kernels.insertion_force_curve_kernel(
            seg_len[a:b],
            seg_curv[a:b],
            *_uniform_coefficients(n, params),
            seg_spin[a:b],
            params,
            sample_depth[s0:s1],
        )


@nb.njit(cache=True, nogil=True)
def _shear_depth_batch(
    seg_offsets: IntArray,
    seg_len: FloatArray,
    seg_curv: FloatArray,
    params: FloatArray,
    f_shear: float,
    tol_mm: float,
    out: FloatArray,
) -> None:
    for r in range(seg_offsets.size - 1):
        a = seg_offsets[r]
        b = seg_offsets[r + 1]
        n = b - a
        out[r] = kernels.shear_depth_kernel(
            seg_len[a:b],
            seg_curv[a:b],
            *_uniform_coefficients(n, params),
            params,
            f_shear,
            tol_mm,
        )


@nb.njit(cache=True, nogil=True)
def _max_normal_force_batch(
    seg_offsets: IntArray,
    seg_len: FloatArray,
    seg_curv: FloatArray,
    query_run: IntArray,
    query_depth: FloatArray,
    params: FloatArray,
    out: FloatArray,
) -> None:
    for q in range(query_run.size):
        r = query_run[q]
        a = seg_offsets[r]
        b = seg_offsets[r + 1]
        n = b - a
        d = query_depth[q]
        # tip segment: the first whose end is >= d (the completed one on a boundary)
        j = n - 1
        start = 0.0
        acc = 0.0
        for i in range(n):
            acc += seg_len[a + i]
            if acc >= d:
                j = i
                break
            start = acc
        tip = min(max(d - start, 0.0), seg_len[a + j])
        out[q] = kernels.truncated_peak(
            seg_len[a:b],
            seg_curv[a:b],
            *_uniform_coefficients(n, params),
            params,
            j + 1,
            tip,
        )


def insertion_force(batch: RunBatch, params: FloatArray) -> FloatArray:
    """Predicted F_ins (mN) at every force sample of the batch (flattened order)."""
    out = np.empty(batch.n_samples, dtype=np.float64)
    if batch.n_samples:
        _insertion_force_batch(
            batch.seg_offsets,
            batch.seg_length_mm,
            batch.seg_curvature_per_mm,
            batch.seg_spinning,
            batch.sample_offsets,
            batch.sample_depth_mm,
            np.ascontiguousarray(params, dtype=np.float64),
            out,
        )
    return out


def shear_depth(
    batch: RunBatch,
    params: FloatArray,
    f_shear_mN_per_mm: float,
    *,
    extended: bool = True,
    tol_mm: float = SHEAR_TOL_MM,
) -> FloatArray:
    """Earliest depth (mm) at which the model's peak f_perp exceeds f_shear, per run.

    ``extended``: solve on the path whose last segment continues ``batch.extension_mm``
    beyond the commanded end, so a run predicted to shear "later than its path" gets a
    finite value that varies smoothly with the parameters; NaN only if even that never
    shears. Without it, NaN means "no shear within the commanded path".
    """
    out = np.empty(batch.n_runs, dtype=np.float64)
    if extended:
        offsets, lengths, curv = batch.ext_offsets, batch.ext_length_mm, batch.ext_curvature_per_mm
    else:
        offsets, lengths, curv = batch.seg_offsets, batch.seg_length_mm, batch.seg_curvature_per_mm
    _shear_depth_batch(
        offsets,
        lengths,
        curv,
        np.ascontiguousarray(params, dtype=np.float64),
        float(f_shear_mN_per_mm),
        float(tol_mm),
        out,
    )
    return out


def max_normal_force_at(
    batch: RunBatch, run_index: IntArray, depth_mm: FloatArray, params: FloatArray
) -> FloatArray:
    """The model's peak f_perp (mN/mm) over the inserted shape at the given run depths."""
    out = np.empty(np.size(depth_mm), dtype=np.float64)
    _max_normal_force_batch(
        batch.seg_offsets,
        batch.seg_length_mm,
        batch.seg_curvature_per_mm,
        np.ascontiguousarray(run_index, dtype=np.int64),
        np.ascontiguousarray(depth_mm, dtype=np.float64),
        np.ascontiguousarray(params, dtype=np.float64),
        out,
    )
    return out


def warmup() -> None:
    """Compile (or load from cache) the batch kernels: call at worker start, not in a job."""
    from services.forcemodel.model import FrictionModel

    run = RunData(
        run_id="warmup",
        segment_length_mm=np.array([10.0, 20.0]),
        segment_curvature_per_mm=np.array([0.0, 0.02]),
        segment_spinning=np.array([True, False]),
        force_depth_mm=np.array([5.0, 25.0]),
        force_mN=np.array([100.0, 200.0]),
    )
    batch = RunBatch.from_runs([run])
    params = FrictionModel.double(100.0, 120.0, 0.1, 0.1, 10.0, 10.0).kernel_params()
    insertion_force(batch, params)
    shear_depth(batch, params, 1.0)
    max_normal_force_at(batch, np.array([0]), np.array([25.0]), params)
