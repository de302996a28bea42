"""Fitting the friction model to needle runs (docs/science.md, fitting).

Four methods: Force-Single / Force-Double (least squares on the insertion force F_ins)
and Shear-Single / Shear-Double (least squares on the shearing depth with f_shear fixed,
17.6 mN/mm by default; ranking is scale-invariant so the value only fixes the units).
All use ``scipy.optimize.least_squares(method="trf")``.

Parametrisation (why: positivity and the double-model ordering hold *by construction*
for every trial point, not just at the optimum, and TRF's bound handling keeps the
ordering parameters on their boundary exactly when the data want equality):

* single:  theta = [ln F_p, ln mu, ln(mu f_c)]
* double:  theta = [ln F_p_rot, rho_F, ln mu_rot, rho_mu, ln(mu_rot f_c)] with
  F_p_norot = F_p_rot (1 + rho_F), mu_norot = mu_rot (1 + rho_mu), rho_* >= 0 (TRF bound),
  one shared f_c = (mu_rot f_c) / mu_rot.

Every parameter is therefore strictly positive (log space), F_p_rot <= F_p_norot and
mu_rot <= mu_norot always. The parameters are also bounded, inside the plausible ranges of
``services.forcemodel.bounds``, so a trial step cannot overflow the exponentials and every
fitted set is accepted by the wire contract.

Residuals. Force fits: predicted minus measured F_ins at every sample (mN). Shear fits
(mm): for a sheared run, predicted minus labelled shear depth, where the prediction is
solved exactly by the force model on the commanded path continued beyond its end (so a
run predicted to shear "too late" still yields a finite, smooth residual); for a run that
did not shear up to its final depth, min(0, predicted - final depth) (a one-sided,
censored residual: predicting no shear before the end costs nothing). Shear depth is a
piecewise-smooth function of the parameters (it sticks to a segment start where a new
chain begins), so the shear fits use a coarse relative finite-difference step
(``diff_step`` 1e-3 in theta) and several deterministic starts.

For F_ins fits, f_shear is estimated afterwards as the mean over the fitted sheared runs
of the model's peak f_perp at their labelled shear depths (docs/science.md, fitting).
"""

from __future__ import annotations

import enum
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import OptimizeResult, least_squares

from services.fitting import engine
from services.fitting.ranking import DEFAULT_N_PERMUTATIONS, RankingResult, ranking
from services.fitting.runs import FloatArray, RunData, ShearStatus
from services.forcemodel import bounds
from services.forcemodel.model import DEFAULT_KAPPA_MAX_PER_MM, FrictionModel
from services.forcemodel.presets import PRESETS

DEFAULT_F_SHEAR_MN_PER_MM = 17.6
PARAMETRISATION_SINGLE = "theta = [ln F_p, ln mu, ln(mu f_c)]"
PARAMETRISATION_DOUBLE = (
    "theta = [ln F_p_rot, rho_F, ln mu_rot, rho_mu, ln(mu_rot f_c)]; "
    "F_p_norot = F_p_rot (1 + rho_F), mu_norot = mu_rot (1 + rho_mu), rho >= 0, shared f_c"
)

# The search box: inside the plausible ranges of services/forcemodel/bounds.py, so every fitted
# set passes the wire contract. In the double parametrisation F_p_norot = F_p_rot (1 + rho_F)
# and mu_norot = mu_rot (1 + rho_mu), so rho <= _RHO_MAX and the rot chain's upper bounds a
# factor (1 + _RHO_MAX) below the plausible maxima keep the norot chain inside them too;
# mu_norot f_c = (1 + rho_mu) mu_rot f_c likewise. f_c = (mu f_c) / mu is at most
# _MUFC_MAX / _MU_MIN <= bounds.F_C_MAX_MN_PER_MM.
_RHO_MAX = 9.0
_MU_MIN = 1e-6
_MUFC_MAX = bounds.MU_F_C_MAX_MN_PER_MM / (1.0 + _RHO_MAX)


def _ln_range(low: float, high: float) -> tuple[float, float]:
    """Log bounds shrunk by a relative 1e-9, so exp() rounding at a bound stays inside."""
    return math.log(low) + 1e-9, math.log(high) - 1e-9


_LN_FP = _ln_range(bounds.PIERCE_FORCE_MIN_MN, bounds.PIERCE_FORCE_MAX_MN)
_LN_FP_ROT = _ln_range(bounds.PIERCE_FORCE_MIN_MN, bounds.PIERCE_FORCE_MAX_MN / (1.0 + _RHO_MAX))
_LN_MU = _ln_range(_MU_MIN, bounds.MU_MAX)
_LN_MU_ROT = _ln_range(_MU_MIN, bounds.MU_MAX / (1.0 + _RHO_MAX))
_LN_MUFC = _ln_range(bounds.MU_F_C_MIN_MN_PER_MM, _MUFC_MAX)
_RHO = (0.0, _RHO_MAX * (1.0 - 1e-9))
_PARAM_NAMES_SINGLE = ("F_p", "mu", "mu f_c")
_PARAM_NAMES_DOUBLE = ("F_p_rot", "rho_F", "mu_rot", "rho_mu", "mu_rot f_c")


class FitMethod(enum.StrEnum):
    FORCE_SINGLE = "force-single"
    FORCE_DOUBLE = "force-double"
    SHEAR_SINGLE = "shear-single"
    SHEAR_DOUBLE = "shear-double"

    @property
    def objective(self) -> Literal["force", "shear"]:
        return "force" if self.value.startswith("force") else "shear"

    @property
    def is_double(self) -> bool:
        return self.value.endswith("double")

    def eligible(self, run: RunData) -> bool:
        """Can this run contribute residuals to this method?"""
        if self.objective == "force":
            return run.has_forces
        return run.shear_status is not ShearStatus.UNKNOWN


class FitStopped(enum.StrEnum):
    CONVERGED = "converged"
    MAX_NFEV = "max_nfev"
    TIME_LIMIT = "time_limit"
    CANCELLED = "cancelled"


class FitError(ValueError):
    """The data cannot support the requested fit (e.g. no eligible runs)."""


@dataclass(frozen=True)
class FitOptions:
    """Options of one least-squares fit (all have sensible defaults)."""

    f_shear_mN_per_mm: float = DEFAULT_F_SHEAR_MN_PER_MM
    kappa_max_per_mm: float = DEFAULT_KAPPA_MAX_PER_MM
    time_limit_s: float = 120.0
    max_nfev: int | None = None
    n_starts: int | None = None  # default: 3 (force) / 4 (shear)
    diff_step: float | None = None  # default: scipy's (force) / 1e-3 (shear)
    ftol: float = 1e-8
    xtol: float = 1e-8
    gtol: float = 1e-8
    initial: FrictionModel | None = None  # an extra, first start

    def __post_init__(self) -> None:
        for name in ("f_shear_mN_per_mm", "kappa_max_per_mm", "time_limit_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be finite and > 0")
        if self.max_nfev is not None and self.max_nfev < 1:
            raise ValueError("max_nfev must be >= 1")
        if self.n_starts is not None and not 1 <= self.n_starts <= 20:
            raise ValueError("n_starts must be in [1, 20]")
        if self.diff_step is not None and not (0.0 < self.diff_step < 1.0):
            raise ValueError("diff_step must be in (0, 1)")
        for name in ("ftol", "xtol", "gtol"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 < value < 1.0):
                raise ValueError(f"{name} must be in (0, 1)")


@dataclass(frozen=True)
class FitProgress:
    """Reported to ``on_progress`` about once per optimiser iteration."""

    stage: str  # "fit" or "data_size"
    fraction: float  # 0..1, of the whole job
    elapsed_s: float
    nfev: int
    cost: float
    message: str


ProgressCallback = Callable[[FitProgress], None]
CancelCallback = Callable[[], bool]


@dataclass(frozen=True)
class RunResidual:
    """Residual summary of one run (units: mN for force fits, mm for shear fits)."""

    run_id: str
    n: int
    mean: float
    rms: float
    max_abs: float


@dataclass(frozen=True)
class FitResult:
    """Typed counterpart of scipy's OptimizeResult for one fit (best of all starts)."""

    method: FitMethod
    model: FrictionModel  # shear_force_mN_per_mm set (estimated or fixed), or None
    x: tuple[float, ...]  # theta at the optimum (see parametrisation)
    parametrisation: str
    cost: float  # 0.5 * sum(residual^2), as scipy
    residual_units: Literal["mN", "mm"]
    n_residuals: int
    residual_mean: float
    residual_rms: float
    residual_max_abs: float
    optimality: float
    nfev: int  # over all starts
    njev: int
    status: int  # scipy status of the best start (-2: stopped by time limit/cancel)
    message: str
    success: bool
    stopped: FitStopped
    n_starts: int
    elapsed_s: float
    run_ids: tuple[str, ...]
    per_run: tuple[RunResidual, ...]
    f_shear_estimated: bool
    active_constraints: tuple[str, ...] = ()  # ordering constraints at equality, bounds hit


# ----------------------------------------------------------------------------- params


def _n_params(double: bool) -> int:
    return 5 if double else 3


def _bounds(double: bool) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    if double:
        lo = [_LN_FP_ROT[0], _RHO[0], _LN_MU_ROT[0], _RHO[0], _LN_MUFC[0]]
        hi = [_LN_FP_ROT[1], _RHO[1], _LN_MU_ROT[1], _RHO[1], _LN_MUFC[1]]
    else:
        lo = [_LN_FP[0], _LN_MU[0], _LN_MUFC[0]]
        hi = [_LN_FP[1], _LN_MU[1], _LN_MUFC[1]]
    return np.array(lo, dtype=np.float64), np.array(hi, dtype=np.float64)


def theta_to_kernel(theta: FloatArray, double: bool, kappa_max: float) -> FloatArray:
    """Kernel parameter vector (contract layout) for a parameter point."""
    if double:
        fp_rot = math.exp(theta[0])
        fp_norot = fp_rot * (1.0 + theta[1])
        mu_rot = math.exp(theta[2])
        mu_norot = mu_rot * (1.0 + theta[3])
        f_c = math.exp(theta[4]) / mu_rot
        return np.array([fp_rot, mu_rot, f_c, fp_norot, mu_norot, f_c, kappa_max, 1.0])
    fp = math.exp(theta[0])
    mu = math.exp(theta[1])
    f_c = math.exp(theta[2]) / mu
    return np.array([fp, mu, f_c, fp, mu, f_c, kappa_max, 0.0])


def theta_to_model(
    theta: FloatArray, double: bool, kappa_max: float, f_shear: float | None
) -> FrictionModel:
    p = theta_to_kernel(theta, double, kappa_max)
    if double:
        return FrictionModel.double(
            float(p[0]),
            float(p[3]),
            float(p[1]),
            float(p[4]),
            float(p[2]),
            float(p[5]),
            kappa_max_per_mm=kappa_max,
            shear_force_mN_per_mm=f_shear,
        )
    return FrictionModel.single(
        float(p[0]),
        float(p[1]),
        float(p[2]),
        kappa_max_per_mm=kappa_max,
        shear_force_mN_per_mm=f_shear,
    )


def model_to_theta(model: FrictionModel, double: bool) -> FloatArray:
    """Nearest admissible parameter point to a model (clipped into the bounds).

    A model violating the ordering is projected onto it (rho = 0); a double model given
    to a single fit uses its rot values; an unshared f_c uses the rot chain's.
    """
    fp_rot = max(model.pierce_force_rot_mN, bounds.PIERCE_FORCE_MIN_MN)
    mu_rot = max(model.mu_rot, _MU_MIN)
    mufc = max(mu_rot * model.f_c_rot_mN_per_mm, bounds.MU_F_C_MIN_MN_PER_MM)
    if double:
        rho_f = max(model.pierce_force_norot_mN / fp_rot - 1.0, 0.0)
        rho_mu = max(max(model.mu_norot, _MU_MIN) / mu_rot - 1.0, 0.0)
        theta = np.array([math.log(fp_rot), rho_f, math.log(mu_rot), rho_mu, math.log(mufc)])
    else:
        theta = np.array([math.log(fp_rot), math.log(mu_rot), math.log(mufc)])
    lo, hi = _bounds(double)
    return np.clip(theta, lo, hi)


# -------------------------------------------------------------------------- residuals


class _Objective:
    """Residual function over a fixed batch (precomputed once)."""

    def __init__(self, method: FitMethod, batch: engine.RunBatch, options: FitOptions) -> None:
        self.method = method
        self.batch = batch
        self.options = options
        self.double = method.is_double
        self.kappa_max = options.kappa_max_per_mm
        if method.objective == "shear":
            status = np.array(batch.shear_status)
            self.sheared = status == ShearStatus.SHEARED.value
            self.censored = status == ShearStatus.NOT_SHEARED.value
            self.cap_mm = batch.path_length_mm + batch.extension_mm
            self.n_res = int(self.sheared.sum() + self.censored.sum())
        else:
            self.n_res = batch.n_samples
        self.nfev = 0

    def predict_shear(self, kparams: FloatArray) -> FloatArray:
        pred = engine.shear_depth(self.batch, kparams, self.options.f_shear_mN_per_mm)
        return np.where(np.isnan(pred), self.cap_mm, pred)

    def __call__(self, theta: FloatArray) -> FloatArray:
        self.nfev += 1
        kp = theta_to_kernel(theta, self.double, self.kappa_max)
        if self.method.objective == "force":
            return engine.insertion_force(self.batch, kp) - self.batch.sample_force_mN
        pred = self.predict_shear(kp)
        res_sheared = pred[self.sheared] - self.batch.shear_depth_mm[self.sheared]
        res_censored = np.minimum(
            0.0, pred[self.censored] - self.batch.final_depth_mm[self.censored]
        )
        return np.concatenate([res_sheared, res_censored])

    def per_run(self, residuals: FloatArray) -> tuple[RunResidual, ...]:
        out: list[RunResidual] = []
        b = self.batch
        if self.method.objective == "force":
            for i, rid in enumerate(b.run_ids):
                r = residuals[b.sample_offsets[i] : b.sample_offsets[i + 1]]
                if r.size:
                    out.append(_summary(rid, r))
            return tuple(out)
        idx_sheared = np.flatnonzero(self.sheared)
        idx_censored = np.flatnonzero(self.censored)
        by_run: dict[int, float] = {}
        for pos, run_index in enumerate(idx_sheared):
            by_run[int(run_index)] = float(residuals[pos])
        for pos, run_index in enumerate(idx_censored):
            by_run[int(run_index)] = float(residuals[idx_sheared.size + pos])
        for key in sorted(by_run):
            out.append(_summary(b.run_ids[key], np.array([by_run[key]])))
        return tuple(out)


def _summary(run_id: str, r: FloatArray) -> RunResidual:
    return RunResidual(
        run_id=run_id,
        n=int(r.size),
        mean=float(np.mean(r)),
        rms=float(np.sqrt(np.mean(r * r))),
        max_abs=float(np.max(np.abs(r))),
    )


# ----------------------------------------------------------------------------- starts


def _force_starts(batch: engine.RunBatch, double: bool, n: int) -> list[FloatArray]:
    """Data-driven starts: F_p and mu f_c from a line through the straight spinning part."""
    d = batch.sample_depth_mm
    f = batch.sample_force_mN
    # Samples whose shape is still straight: depth within the run's first segment if straight.
    first_len = batch.seg_length_mm[batch.seg_offsets[:-1]]
    first_k = batch.seg_curvature_per_mm[batch.seg_offsets[:-1]]
    straight = (first_k[batch.sample_run] == 0.0) & (d <= first_len[batch.sample_run])
    if np.count_nonzero(straight) >= 2 and np.ptp(d[straight]) > 0.0:
        slope, intercept = np.polyfit(d[straight], f[straight], 1)
    else:
        slope, intercept = np.polyfit(d, f, 1) if np.ptp(d) > 0.0 else (1.0, float(np.mean(f)))
    fp = float(np.clip(intercept, 1.0, 1e5))
    mufc = float(np.clip(slope, 1e-3, 1e4))
    starts = []
    for mu in (0.05, 0.005, 0.3, 0.001, 1.0)[:n]:
        if double:
            starts.append(np.array([math.log(fp), 0.1, math.log(mu), 0.1, math.log(mufc)]))
        else:
            starts.append(np.array([math.log(fp), math.log(mu), math.log(mufc)]))
    return starts


def _shear_starts(double: bool, f_shear: float, n: int) -> list[FloatArray]:
    """Starts from the paper's Table 1, rescaled to the fixed f_shear.

    Scaling F_p and f_c by a together with f_shear leaves every shear depth unchanged, so
    a preset fitted with f_shear f0 maps to our f_shear by a = f_shear / f0.
    """
    order = ("shear-double", "shear-single", "force-single", "force-double")
    if not double:
        order = ("shear-single", "shear-double", "force-single", "force-double")
    starts = []
    for name in order:
        preset = PRESETS[name]
        f0 = preset.shear_force_mN_per_mm or DEFAULT_F_SHEAR_MN_PER_MM
        a = f_shear / f0
        scaled = FrictionModel.double(
            preset.pierce_force_rot_mN * a,
            preset.pierce_force_norot_mN * a,
            preset.mu_rot,
            preset.mu_norot,
            preset.f_c_rot_mN_per_mm * a,
            preset.f_c_norot_mN_per_mm * a,
        )
        starts.append(model_to_theta(scaled, double))
    while len(starts) < n:  # perturbed copies of the first, deterministic
        k = len(starts)
        starts.append(starts[0] + 0.3 * np.sin(np.arange(starts[0].size) + k))
    return starts[:n]


# -------------------------------------------------------------------------------- fit


class _IterationCallback:
    """least_squares callback: progress, cancellation and the time limit (StopIteration)."""

    def __init__(
        self,
        start: int,
        n_starts: int,
        t0: float,
        end: float,
        obj: _Objective,
        on_progress: ProgressCallback | None,
        should_cancel: CancelCallback | None,
        span: tuple[float, float],
    ) -> None:
        self.start = start
        self.n_starts = n_starts
        self.t0 = t0
        self.end = end
        self.obj = obj
        self.on_progress = on_progress
        self.should_cancel = should_cancel
        self.span = span
        self.iteration = 0

    def __call__(self, intermediate_result: OptimizeResult) -> None:
        self.iteration += 1
        now = time.monotonic()
        if self.on_progress is not None:
            within = (self.start + min(self.iteration / 50.0, 0.95)) / self.n_starts
            self.on_progress(
                FitProgress(
                    stage="fit",
                    fraction=self.span[0] + (self.span[1] - self.span[0]) * within,
                    elapsed_s=now - self.t0,
                    nfev=self.obj.nfev,
                    cost=float(intermediate_result.cost),
                    message=f"start {self.start + 1}/{self.n_starts}, iteration {self.iteration}",
                )
            )
        if self.should_cancel is not None and self.should_cancel():
            raise StopIteration("cancelled")
        if now > self.end:
            raise StopIteration("time limit")


def fit(
    runs: Sequence[RunData],
    method: FitMethod | str,
    options: FitOptions | None = None,
    *,
    on_progress: ProgressCallback | None = None,
    should_cancel: CancelCallback | None = None,
    deadline: float | None = None,
    progress_span: tuple[float, float] = (0.0, 1.0),
) -> FitResult:
    """Fit one method to the eligible runs; best of several deterministic starts.

    ``deadline`` (``time.monotonic()`` value) overrides ``options.time_limit_s``; when it
    passes, the best point so far is returned with ``stopped == TIME_LIMIT``.
    """
    method = FitMethod(method)
    options = options or FitOptions()
    t0 = time.monotonic()
    end = deadline if deadline is not None else t0 + options.time_limit_s
    eligible = [r for r in runs if method.eligible(r)]
    if not eligible:
        need = "force samples" if method.objective == "force" else "a shearing outcome"
        raise FitError(f"{method.value} needs runs with {need}; none of {len(runs)} has one")
    batch = engine.RunBatch.from_runs(eligible)
    obj = _Objective(method, batch, options)
    if method.objective == "shear" and not np.any(obj.sheared):
        raise FitError(f"{method.value} needs at least one run that sheared")
    double = method.is_double
    n_params = _n_params(double)
    if obj.n_res < n_params:
        raise FitError(
            f"{method.value} has {obj.n_res} residuals for {n_params} parameters; add runs"
        )
    n_starts = options.n_starts or (3 if method.objective == "force" else 4)
    if method.objective == "force":
        starts = _force_starts(batch, double, n_starts)
    else:
        starts = _shear_starts(double, options.f_shear_mN_per_mm, n_starts)
    if options.initial is not None:
        starts = [model_to_theta(options.initial, double), *starts[: n_starts - 1]]
    lo, hi = _bounds(double)
    diff_step = options.diff_step
    if diff_step is None and method.objective == "shear":
        diff_step = 1e-3
    best: OptimizeResult | None = None
    best_cost = math.inf
    stopped = FitStopped.CONVERGED
    njev = 0
    span0, span1 = progress_span
    for k, x0 in enumerate(starts):
        callback = _IterationCallback(
            k, len(starts), t0, end, obj, on_progress, should_cancel, (span0, span1)
        )
        res = least_squares(
            obj,
            np.clip(x0, lo, hi),
            method="trf",
            bounds=(lo, hi),
            x_scale=1.0,
            diff_step=diff_step,
            ftol=options.ftol,
            xtol=options.xtol,
            gtol=options.gtol,
            max_nfev=options.max_nfev,
            callback=callback,
        )
        njev += int(res.njev or 0)
        if np.all(np.isfinite(res.fun)) and res.cost < best_cost:
            best, best_cost = res, float(res.cost)
        if res.status == -2:
            cancelled = should_cancel is not None and should_cancel()
            stopped = FitStopped.CANCELLED if cancelled else FitStopped.TIME_LIMIT
            break
        if res.status == 0 and (best is res):
            stopped = FitStopped.MAX_NFEV
        if time.monotonic() > end:
            stopped = FitStopped.TIME_LIMIT
            break
    if best is None:
        raise FitError(f"{method.value}: no start produced finite residuals")
    theta = np.asarray(best.x, dtype=np.float64)
    residuals = np.asarray(best.fun, dtype=np.float64)
    if method.objective == "force":
        kp = theta_to_kernel(theta, double, options.kappa_max_per_mm)
        f_shear = estimate_f_shear(eligible, kp)
        estimated = True
    else:
        f_shear = options.f_shear_mN_per_mm
        estimated = False
    model = theta_to_model(theta, double, options.kappa_max_per_mm, f_shear)
    active: list[str] = []
    if double:
        if theta[1] <= 1e-12:
            active.append("F_p_rot == F_p_norot")
        if theta[3] <= 1e-12:
            active.append("mu_rot == mu_norot")
    # A log parameter on its plausibility bound means the data do not determine it (e.g.
    # mu -> 0 with mu f_c fixed: the linear limit of the model); say so instead of hiding it.
    names = _PARAM_NAMES_DOUBLE if double else _PARAM_NAMES_SINGLE
    for i, name in enumerate(names):
        if name.startswith("rho"):
            continue
        if theta[i] <= lo[i] + 1e-6:
            active.append(f"{name} at lower bound {math.exp(lo[i]):.3g}")
        elif theta[i] >= hi[i] - 1e-6:
            active.append(f"{name} at upper bound {math.exp(hi[i]):.3g}")
    return FitResult(
        method=method,
        model=model,
        x=tuple(float(v) for v in theta),
        parametrisation=PARAMETRISATION_DOUBLE if double else PARAMETRISATION_SINGLE,
        cost=float(best.cost),
        residual_units="mN" if method.objective == "force" else "mm",
        n_residuals=int(residuals.size),
        residual_mean=float(np.mean(residuals)),
        residual_rms=float(np.sqrt(np.mean(residuals * residuals))),
        residual_max_abs=float(np.max(np.abs(residuals))),
        optimality=float(best.optimality),
        nfev=obj.nfev,
        njev=njev,
        status=int(best.status),
        message=str(best.message),
        success=bool(best.success) and stopped is FitStopped.CONVERGED,
        stopped=stopped,
        n_starts=len(starts),
        elapsed_s=time.monotonic() - t0,
        run_ids=batch.run_ids,
        per_run=obj.per_run(residuals),
        f_shear_estimated=estimated,
        active_constraints=tuple(active),
    )


def estimate_f_shear(runs: Sequence[RunData], kernel_params: FloatArray) -> float | None:
    """Mean predicted peak f_perp at the labelled shear depths (None: no sheared run, or a
    mean outside the plausible f_shear range, which no posted parameter set may carry)."""
    sheared = [r for r in runs if r.sheared and r.shear_depth_mm is not None]
    if not sheared:
        return None
    batch = engine.RunBatch.from_runs(sheared)
    depth = np.array([r.shear_depth_mm for r in sheared], dtype=np.float64)
    values = engine.max_normal_force_at(batch, np.arange(len(sheared)), depth, kernel_params)
    value = float(np.mean(values))
    if not math.isfinite(value) or bounds.shear_force_problem(value) is not None:
        return None
    return value


# ---------------------------------------------------------------------------- ranking


@dataclass(frozen=True)
class RunPrediction:
    run_id: str
    shear_status: str
    actual_shear_depth_mm: float | None
    predicted_shear_depth_mm: float | None  # on the extended path; None: never


def predict_shear_depths(
    runs: Sequence[RunData], model: FrictionModel
) -> tuple[RunPrediction, ...]:
    """Predicted shear depth of every run (on its path continued beyond the end)."""
    if model.shear_force_mN_per_mm is None:
        raise ValueError("the model has no f_shear; cannot predict shear depths")
    batch = engine.RunBatch.from_runs(runs)
    pred = engine.shear_depth(batch, model.kernel_params(), model.shear_force_mN_per_mm)
    return tuple(
        RunPrediction(
            run_id=r.run_id,
            shear_status=r.shear_status.value,
            actual_shear_depth_mm=r.shear_depth_mm,
            predicted_shear_depth_mm=None if math.isnan(p) else float(p),
        )
        for r, p in zip(runs, pred, strict=True)
    )


def rank_runs(
    predictions: Sequence[RunPrediction],
    *,
    seed: int = 0,
    n_permutations: int = DEFAULT_N_PERMUTATIONS,
) -> RankingResult | None:
    """tau_D and p-value over the sheared runs (censored runs have no actual depth).

    A run predicted never to shear (even on its extended path) ranks after all others.
    None when fewer than two sheared runs are available.
    """
    usable = [p for p in predictions if p.actual_shear_depth_mm is not None]
    if len(usable) < 2:
        return None
    actual = np.array([p.actual_shear_depth_mm for p in usable], dtype=np.float64)
    finite = [p.predicted_shear_depth_mm for p in usable if p.predicted_shear_depth_mm is not None]
    never = (max(finite) if finite else 0.0) * 2.0 + 1.0
    pred = np.array(
        [
            p.predicted_shear_depth_mm if p.predicted_shear_depth_mm is not None else never
            for p in usable
        ],
        dtype=np.float64,
    )
    return ranking(actual, pred, seed=seed, n_permutations=n_permutations)


# ------------------------------------------------------------------------ fit job


@dataclass(frozen=True)
class DataSizeOptions:
    """Fig. 9 of the paper: fit on d random runs, repeat, tau_D on the runs left out."""

    sizes: tuple[int, ...] = (2, 4, 6, 8, 12, 16, 20)
    repeats: int = 10

    def __post_init__(self) -> None:
        if not self.sizes or any(s < 1 for s in self.sizes):
            raise ValueError("sizes must be positive integers")
        if not 1 <= self.repeats <= 100:
            raise ValueError("repeats must be in [1, 100]")


@dataclass(frozen=True)
class DataSizePoint:
    n_fit_runs: int
    repeats: int  # repeats that produced a tau_D
    tau_d_median: float | None
    tau_d_q1: float | None
    tau_d_q3: float | None
    tau_d: tuple[float, ...]


@dataclass(frozen=True)
class FitJobOptions:
    """A whole fitting job: split, fit, evaluate, optional data-size curve."""

    method: FitMethod
    fit: FitOptions = field(default_factory=FitOptions)
    n_fit_runs: int | None = None  # None: all eligible runs, no hold-out
    seed: int = 0
    n_permutations: int = DEFAULT_N_PERMUTATIONS
    data_size: DataSizeOptions | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "method", FitMethod(self.method))
        if self.n_fit_runs is not None and self.n_fit_runs < 1:
            raise ValueError("n_fit_runs must be >= 1")
        if not 1 <= self.n_permutations <= 1_000_000:
            raise ValueError("n_permutations must be in [1, 1000000]")


@dataclass(frozen=True)
class FitReport:
    result: FitResult
    fit_run_ids: tuple[str, ...]
    holdout_run_ids: tuple[str, ...]
    ranking_all: RankingResult | None
    ranking_holdout: RankingResult | None
    ranking_fit: RankingResult | None
    predictions: tuple[RunPrediction, ...]
    data_size_curve: tuple[DataSizePoint, ...] | None
    data_size_complete: bool
    elapsed_s: float


def split_runs(
    runs: Sequence[RunData], method: FitMethod, n_fit: int | None, seed: int
) -> tuple[list[RunData], list[RunData]]:
    """Seeded fit/hold-out split among the runs eligible for ``method``."""
    eligible = [r for r in runs if method.eligible(r)]
    if n_fit is None or n_fit >= len(eligible):
        fit_ids = {r.run_id for r in eligible}
    else:
        order = np.random.default_rng(seed).permutation(len(eligible))
        fit_ids = {eligible[i].run_id for i in order[:n_fit]}
    fit_set = [r for r in runs if r.run_id in fit_ids]
    holdout = [r for r in runs if r.run_id not in fit_ids]
    return fit_set, holdout


def run_fit_job(
    runs: Sequence[RunData],
    options: FitJobOptions,
    *,
    on_progress: ProgressCallback | None = None,
    should_cancel: CancelCallback | None = None,
) -> FitReport:
    """Split, fit, rank (all / hold-out / fit runs), optional data-size curve."""
    t0 = time.monotonic()
    deadline = t0 + options.fit.time_limit_s
    ids = [r.run_id for r in runs]
    if len(set(ids)) != len(ids):
        raise FitError("run IDs must be unique within a dataset")
    method = options.method
    n_eligible = sum(1 for r in runs if method.eligible(r))
    if options.n_fit_runs is not None and options.n_fit_runs > n_eligible:
        # Refused, not capped: the caller asked for held-out runs, and a hold-out score over
        # none would read as a result.
        raise FitError(
            f"n_fit_runs = {options.n_fit_runs} but only {n_eligible} runs are eligible for "
            f"{method.value}; give at most {n_eligible} (or none to fit all, holding none out)"
        )
    fit_set, holdout = split_runs(runs, method, options.n_fit_runs, options.seed)
    main_span = (0.0, 0.4 if options.data_size else 1.0)
    result = fit(
        fit_set,
        method,
        options.fit,
        on_progress=on_progress,
        should_cancel=should_cancel,
        deadline=deadline,
        progress_span=main_span,
    )
    predictions: tuple[RunPrediction, ...] = ()
    r_all = r_hold = r_fit = None
    if result.model.shear_force_mN_per_mm is not None:
        predictions = predict_shear_depths(runs, result.model)
        hold_ids = {r.run_id for r in holdout}
        fit_ids = {r.run_id for r in fit_set}
        kw = {"seed": options.seed, "n_permutations": options.n_permutations}
        r_all = rank_runs(predictions, **kw)
        r_hold = rank_runs([p for p in predictions if p.run_id in hold_ids], **kw)
        r_fit = rank_runs([p for p in predictions if p.run_id in fit_ids], **kw)
    curve: tuple[DataSizePoint, ...] | None = None
    complete = True
    if options.data_size is not None and result.stopped is FitStopped.CONVERGED:
        curve, complete = _data_size_curve(
            runs, options, deadline, on_progress, should_cancel, t0, main_span[1]
        )
    elif options.data_size is not None:
        complete = False
    return FitReport(
        result=result,
        fit_run_ids=tuple(r.run_id for r in fit_set),
        holdout_run_ids=tuple(r.run_id for r in holdout),
        ranking_all=r_all,
        ranking_holdout=r_hold,
        ranking_fit=r_fit,
        predictions=predictions,
        data_size_curve=curve,
        data_size_complete=complete,
        elapsed_s=time.monotonic() - t0,
    )


def _data_size_curve(
    runs: Sequence[RunData],
    options: FitJobOptions,
    deadline: float,
    on_progress: ProgressCallback | None,
    should_cancel: CancelCallback | None,
    t0: float,
    frac0: float,
) -> tuple[tuple[DataSizePoint, ...], bool]:
    assert options.data_size is not None
    method = options.method
    eligible = [r for r in runs if method.eligible(r)]
    sizes = [s for s in options.data_size.sizes if s < len(eligible)]
    repeats = options.data_size.repeats
    rng = np.random.default_rng(np.random.SeedSequence([options.seed, 9]))
    total = max(1, len(sizes) * repeats)
    done = 0
    points: list[DataSizePoint] = []
    complete = True
    # Subsets fit faster with fewer starts; perm tests are not needed for the curve.
    sub_opts = options.fit
    for size in sizes:
        taus: list[float] = []
        for _rep in range(repeats):
            if time.monotonic() > deadline or (should_cancel is not None and should_cancel()):
                complete = False
                break
            pick = rng.choice(len(eligible), size=size, replace=False)
            chosen = {eligible[i].run_id for i in pick}
            subset = [r for r in eligible if r.run_id in chosen]
            rest = [r for r in runs if r.run_id not in chosen]
            try:
                res = fit(subset, method, sub_opts, deadline=deadline)
            except FitError:
                done += 1
                continue
            if res.model.shear_force_mN_per_mm is not None and rest:
                preds = predict_shear_depths(rest, res.model)
                rr = rank_runs(preds, n_permutations=1)
                if rr is not None and math.isfinite(rr.tau_d):
                    taus.append(rr.tau_d)
            done += 1
            if on_progress is not None:
                on_progress(
                    FitProgress(
                        stage="data_size",
                        fraction=frac0 + (1.0 - frac0) * done / total,
                        elapsed_s=time.monotonic() - t0,
                        nfev=res.nfev,
                        cost=res.cost,
                        message=f"data-size curve: {size} runs, repeat {_rep + 1}/{repeats}",
                    )
                )
        arr = np.array(taus)
        points.append(
            DataSizePoint(
                n_fit_runs=size,
                repeats=len(taus),
                tau_d_median=float(np.median(arr)) if arr.size else None,
                tau_d_q1=float(np.percentile(arr, 25)) if arr.size else None,
                tau_d_q3=float(np.percentile(arr, 75)) if arr.size else None,
                tau_d=tuple(float(t) for t in taus),
            )
        )
        if not complete:
            break
    return tuple(points), complete
