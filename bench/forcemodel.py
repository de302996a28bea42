"""Force-model throughput: batched whole-path evaluation and the planner's incremental update.

Targets (one core): batched evaluation >= 20 M segment steps/s; incremental update
<= 0.2 us per call from compiled (numba) code. JIT compilation is warmed up before timing;
figures are medians over repeated runs. Run:

    .venv/bin/python bench/forcemodel.py [--paths 100000 --segments 20 --repeats 7]
"""

from __future__ import annotations

import argparse
import shlex
import statistics
import sys
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np
from numba import njit

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.forcemodel import kernels
from services.forcemodel.presets import get_preset

KMAX = 0.02


@njit(cache=True)
def _incremental_chain(lengths: np.ndarray, curvs: np.ndarray, params: np.ndarray) -> float:
    """Extend one long path segment by segment (state carried in registers)."""
    n_rot = 0.0
    n_norot = 0.0
    s_rot = False
    s_norot = False
    peak = 0.0
    acc = 0.0
    for i in range(lengths.shape[0]):
        if i % 32 == 0:  # restart from the root now and then, as a planner's paths do
            acc += peak
            n_rot, n_norot, s_rot, s_norot, peak = 0.0, 0.0, False, False, 0.0
        n_rot, n_norot, s_rot, s_norot, peak = kernels.extend_chain_state(
            n_rot, n_norot, s_rot, s_norot, peak, lengths[i], curvs[i], params
        )
    return acc + peak


@njit(cache=True)
def _incremental_tree(
    lengths: np.ndarray,
    curvs: np.ndarray,
    parents: np.ndarray,
    params: np.ndarray,
    n_rot: np.ndarray,
    n_norot: np.ndarray,
    s_rot: np.ndarray,
    s_norot: np.ndarray,
    peak: np.ndarray,
) -> float:
    """A backward planner's tree: each new node extends a stored parent state (memory)."""
    acc = 0.0
    for i in range(lengths.shape[0]):
        p = parents[i]
        if p < 0:
            a, b, c, d, e = kernels.extend_chain_state(
                0.0, 0.0, False, False, 0.0, lengths[i], curvs[i], params
            )
        else:
            a, b, c, d, e = kernels.extend_chain_state(
                n_rot[p], n_norot[p], s_rot[p], s_norot[p], peak[p], lengths[i], curvs[i], params
            )
        n_rot[i] = a
        n_norot[i] = b
        s_rot[i] = c
        s_norot[i] = d
        peak[i] = e
        acc += e
    return acc


def _median_time(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--paths", type=int, default=100_000)
    ap.add_argument("--segments", type=int, default=20, help="segments per path")
    ap.add_argument("--calls", type=int, default=2_000_000, help="incremental calls per run")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()

    print("command:", shlex.join([sys.executable, *sys.argv]))
    rng = np.random.default_rng(args.seed)
    n_seg = args.paths * args.segments
    lengths = rng.uniform(0.5, 20.0, n_seg)
    # Curvatures over [0, kmax] with many straight and full-curvature segments (RG-RRT arcs).
    curvs = np.where(rng.random(n_seg) < 0.3, 0.0, rng.uniform(0.0, KMAX, n_seg))
    offsets = np.arange(0, n_seg + 1, args.segments, dtype=np.int64)

    print(f"batched whole-path evaluation: {args.paths} paths x {args.segments} segments")
    for name in ("shear-single", "shear-double"):
        params = get_preset(name).kernel_params()
        kernels.peak_normal_force_batch(lengths[:100], curvs[:100], offsets[:6], params)  # JIT
        t = _median_time(
            partial(kernels.peak_normal_force_batch, lengths, curvs, offsets, params),
            args.repeats,
        )
        print(
            f"  {name:13s} median {t * 1e3:8.2f} ms  ->  {n_seg / t / 1e6:7.1f} M segment steps/s"
            f"  ({t / n_seg * 1e9:.2f} ns/step)"
        )

    calls = args.calls
    l_inc = rng.uniform(0.5, 20.0, calls)
    k_inc = np.where(rng.random(calls) < 0.3, 0.0, rng.uniform(0.0, KMAX, calls))
    # Random tree: parents among recent nodes (root with probability 1%).
    back = rng.integers(1, 1000, calls)
    parents = np.arange(calls, dtype=np.int64) - back
    parents[rng.random(calls) < 0.01] = -1
    parents[parents < 0] = -1
    st_rot, st_norot = np.zeros(calls), np.zeros(calls)
    st_srot, st_snorot = np.zeros(calls, np.bool_), np.zeros(calls, np.bool_)
    st_peak = np.zeros(calls)

    def tree(p: np.ndarray, n: int = calls) -> float:
        return float(
            _incremental_tree(
                l_inc[:n], k_inc[:n], parents[:n], p, st_rot, st_norot, st_srot, st_snorot, st_peak
            )
        )

    print(f"incremental extend_chain_state from compiled code: {calls} calls per run")
    for name in ("shear-single", "shear-double"):
        params = get_preset(name).kernel_params()
        _incremental_chain(l_inc[:10], k_inc[:10], params)  # JIT
        tree(params, 10)  # JIT
        t_chain = _median_time(partial(_incremental_chain, l_inc, k_inc, params), args.repeats)
        t_tree = _median_time(partial(tree, params), args.repeats)
        print(
            f"  {name:13s} path walk median {t_chain / calls * 1e9:6.2f} ns/call;"
            f"  tree (stored parent states) median {t_tree / calls * 1e9:6.2f} ns/call"
        )


if __name__ == "__main__":
    main()
