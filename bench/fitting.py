"""Fit time per method for 12, 35 and 200 synthetic runs (target: 35-run Force-Double < 5 s).

Runs on one core (BLAS / numba threads pinned to 1 before numpy loads). Data: the paper's
protocol (``services.fitting.synthetic``), Shear-Double truth, 10 % per-run tissue
variability. Reports the median (and min/max) wall time of ``fit()`` over repeats, after
one warm-up fit that loads the compiled kernels; also the whole job (split 12 / rest,
tau_D with 10,000-permutation p-values) for 35 runs.

    .venv/bin/python bench/fitting.py [--repeats 5] [--sizes 12,35,200]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import shlex  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

from services.fitting import engine  # noqa: E402
from services.fitting.fit import FitJobOptions, FitMethod, fit, run_fit_job  # noqa: E402
from services.fitting.synthetic import SynthConfig, simulate_dataset  # noqa: E402
from services.forcemodel.presets import get_preset  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--sizes", default="12,35,200")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    print("command:", shlex.join([sys.executable, *sys.argv]))
    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover
        affinity = os.cpu_count() or 1
    print(f"threads pinned to 1 (cpus visible: {affinity}); repeats={args.repeats}")
    t0 = time.perf_counter()
    engine.warmup()
    print(f"kernel load/compile: {time.perf_counter() - t0:.2f} s (excluded)")
    data = {
        n: simulate_dataset(
            SynthConfig(
                n_runs=n, seed=args.seed, model=get_preset("shear-double"), run_parameter_cv=0.1
            )
        )
        for n in sizes
    }
    print()
    print(
        f"{'method':<14}{'runs':>6}{'samples':>9}{'median s':>10}{'min s':>8}{'max s':>8}"
        f"{'nfev':>7}  stopped"
    )
    for method in FitMethod:
        fit(data[sizes[0]], method)  # warm-up of this code path
        for n in sizes:
            runs = data[n]
            n_samples = sum(0 if r.force_mN is None else r.force_mN.size for r in runs)
            times = []
            res = None
            for _ in range(args.repeats):
                t = time.perf_counter()
                res = fit(runs, method)
                times.append(time.perf_counter() - t)
            assert res is not None
            print(
                f"{method.value:<14}{n:>6}{n_samples:>9}{statistics.median(times):>10.3f}"
                f"{min(times):>8.3f}{max(times):>8.3f}{res.nfev:>7}  {res.stopped.value}"
            )
    if 35 in data:
        print()
        print("whole job, 35 runs (12 fit / 23 held out, tau_D + 10k-permutation p-values):")
        for method in FitMethod:
            times = []
            for _ in range(args.repeats):
                t = time.perf_counter()
                rep = run_fit_job(data[35], FitJobOptions(method=method, n_fit_runs=12, seed=1))
                times.append(time.perf_counter() - t)
            hold = rep.ranking_holdout
            tau = f"{hold.tau_d:.3f} (p={hold.p_value:.4f})" if hold else "n/a"
            median = statistics.median(times)
            print(f"  {method.value:<14} median {median:.3f} s, hold-out tau_D {tau}")


if __name__ == "__main__":
    main()
