"""What the tissue report adds to a plan: the search with and without a tissue table.

Plans one scene (a pleura boundary, a vessel across the straight line, a tumour region of
``--subdivisions`` icosphere levels around the target) on the same anatomy and seed, with
and without a tissue table (alternating, ``--rounds`` times each), and prints the solutions
found, the iterations searched, and the median time of one solution's tissue report
(crossings with the region, classification, tissue-aware evaluation) timed again on every
reported path. Run:

    .venv/bin/python bench/plan_tissues.py [--time-limit 2 --subdivisions 4 --seed 3 --rounds 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import shlex
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from schemas.forcemodel import FrictionParameters
from schemas.planning import InsertionSite, PlanningProblem, Target, Workspace
from services.anatomy.ingest import Anatomy, Role, Structure, load_mesh
from services.anatomy.prepared import PreparationParameters, prepare_anatomy
from services.forcemodel.presets import get_preset
from services.planning import warmup
from services.planning.anytime import run_anytime
from services.planning.geometry import Segment
from services.planning.tissues import plan_tissues

TARGET = (80.0, 50.0, 50.0)


def _load(mesh: trimesh.Trimesh, role: Role, name: str, tissue: str | None = None) -> Structure:
    data = mesh.export(file_type="stl")
    assert isinstance(data, bytes)
    return load_mesh(
        data, f"{name}.stl", role=role, structure=name, max_triangles=10**6, tissue=tissue
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--time-limit", type=float, default=2.0)
    ap.add_argument("--subdivisions", type=int, default=4)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    print("command:", shlex.join([sys.executable, *sys.argv]))

    pleura = trimesh.creation.icosphere(subdivisions=3, radius=42.0)
    pleura.apply_translation((58.0, 50.0, 50.0))
    vessel = trimesh.creation.cylinder(
        radius=3.0, segment=np.array([[58.0, 48.0, 25.0], [58.0, 48.0, 75.0]]), sections=48
    )
    tumour = trimesh.creation.icosphere(subdivisions=args.subdivisions, radius=8.0)
    tumour.apply_translation(TARGET)
    anatomy = Anatomy.from_structures(
        [
            _load(pleura, "boundary", "pleura"),
            _load(vessel, "obstacle", "vessel"),
            _load(tumour, "tissue", "nodule", "tumour"),
        ]
    )
    prepared = prepare_anatomy(anatomy, PreparationParameters(grid_nodes=500_000))
    warmup()
    default = get_preset("shear-double").with_shear_force(20.0)
    stiff = dataclasses.replace(default, f_c_rot_mN_per_mm=3 * default.f_c_rot_mN_per_mm)
    base = PlanningProblem(
        workspace=Workspace(min_mm=(20.0, 30.0, 30.0), max_mm=(95.0, 75.0, 70.0)),
        target=Target(position_mm=TARGET),
        insertion=InsertionSite(position_mm=(26.0, 50.0, 50.0), direction=(1.0, 0.0, 0.0),
                                max_angle_deg=30.0),
        objective="force",
        friction=FrictionParameters.from_model(default),
        time_limit_s=args.time_limit,
        seed=args.seed,
    )  # fmt: skip
    with_table = base.model_copy(
        update={"tissues": {"tumour": FrictionParameters.from_model(stiff)}}
    )
    print(f"tumour region: {len(tumour.faces)} triangles")
    for _ in range(args.rounds):  # alternating, so that machine load hits both alike
        for label, problem in (("without table", base), ("with table", with_table)):
            out = run_anytime(problem, anatomy, prepared=prepared)
            print(
                f"{label:>14}: {len(out.solutions)} solutions, {out.progress.iterations} iterations"
            )
    tissues = plan_tissues(with_table, default.with_kappa_max(base.needle.kappa_max_per_mm),
                           anatomy.tissue_regions())  # fmt: skip
    assert tissues is not None
    times = []
    for sol in out.solutions:
        segments = [
            Segment(np.array(s.start_position_mm), np.array(s.start_tangent),
                    np.array(s.bend_direction), s.curvature_per_mm, s.length_mm)
            for s in sol.segments
        ]  # fmt: skip
        t0 = time.perf_counter()
        tissues.report(segments)
        times.append(time.perf_counter() - t0)
    n_seg = statistics.median(len(s.segments) for s in out.solutions)
    print(
        f"tissue report per solution: median {1e3 * statistics.median(times):.2f} ms "
        f"over {len(times)} solutions (median {n_seg:g} segments)"
    )


if __name__ == "__main__":
    main()
