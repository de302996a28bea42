"""Cost of tissue-aware evaluation against the one-tissue evaluation of the same paths.

For random paths of ``--segments`` segments and ``--crossings`` tissue crossings each, times
``evaluate`` (one tissue) and ``evaluate_tissues`` (the path cut at the crossings), and the
tissue intervals of a straight segment and an arc through two nested triangulated spheres
(``tissue_intervals``), as medians over ``--repeats`` runs after a warm-up. Run:

    .venv/bin/python bench/tissues.py [--paths 200 --segments 20 --crossings 4 --repeats 5]
"""

from __future__ import annotations

import argparse
import shlex
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.anatomy.tissue_regions import PathArc, TissueRegion, tissue_intervals
from services.forcemodel import SegmentPath, evaluate, get_preset
from services.forcemodel.model import FrictionModel
from services.forcemodel.tissues import TissueInterval, TissueTable, evaluate_tissues


def _median_s(fn: Callable[[], object], repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--paths", type=int, default=200)
    ap.add_argument("--segments", type=int, default=20)
    ap.add_argument("--crossings", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    print("command:", shlex.join([sys.executable, *sys.argv]))

    rng = np.random.default_rng(args.seed)
    model = get_preset("shear-single")
    other = FrictionModel.single(400.0, 0.3, 40.0, shear_force_mN_per_mm=30.0)
    table = TissueTable(default=model, tissues={"a": other, "b": model.with_shear_force(9.0)})
    cases = []
    for _ in range(args.paths):
        path = SegmentPath(
            rng.uniform(1.0, 10.0, args.segments), rng.uniform(0.0, 0.02, args.segments)
        )
        total = path.total_length_mm
        cuts = np.sort(rng.uniform(0.0, total, args.crossings))
        bounds = [0.0, *cuts.tolist(), total]
        names = ["default", "a", "b"]
        intervals = [
            TissueInterval(bounds[i], bounds[i + 1], names[i % 3]) for i in range(len(bounds) - 1)
        ]
        cases.append((path, intervals))

    one = _median_s(lambda: [evaluate(p, model) for p, _ in cases], args.repeats)
    many = _median_s(lambda: [evaluate_tissues(p, table, iv) for p, iv in cases], args.repeats)
    print(
        f"evaluate, one tissue:       {one / args.paths * 1e6:9.1f} us per path "
        f"({args.segments} segments)"
    )
    print(
        f"evaluate_tissues:           {many / args.paths * 1e6:9.1f} us per path "
        f"({args.crossings} crossings; ratio {many / one:.2f})"
    )

    ico = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    dirs = np.asarray(ico.vertices) / np.linalg.norm(ico.vertices, axis=1)[:, None]
    regions = [
        TissueRegion.from_mesh("lobe", dirs * 30.0, ico.faces),
        TissueRegion.from_mesh("tumour", dirs * 10.0, ico.faces),
    ]
    arcs = [
        PathArc((-50.0, 0.3, 0.2), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), 0.0, 40.0),
        PathArc((-10.0, 0.3, 0.2), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), 0.01, 40.0),
    ]
    n_tri = sum(r.triangles.shape[0] for r in regions)
    t_regions = _median_s(lambda: tissue_intervals(arcs, regions), args.repeats)
    print(
        f"tissue_intervals:           {t_regions * 1e3:9.2f} ms for 2 arcs, 2 regions, "
        f"{n_tri} triangles"
    )


if __name__ == "__main__":
    main()
