"""Force-aware steerable-needle planning (docs/science.md, planner): no HTTP, no Redis.

Entry point: :func:`services.planning.anytime.run_anytime`. Call :func:`warmup` once at
worker start so no job pays numba compilation (kernels are also cached on disk).
"""

from __future__ import annotations

__all__ = ["warmup", "warmup_meshes"]


def warmup(*, meshes: bool = True) -> float:
    """Compile (or load from numba's cache) every planner kernel; returns seconds spent.

    Runs a tiny sphere problem for both objectives through the whole pipeline (search,
    pruning, certification), so the first real job starts warm. ``meshes=False`` skips the
    anatomy kernels (:func:`warmup_meshes`): some run numba's parallel thread pool, which a
    process that forks afterwards (Celery's prefork parent) must not start -- its children
    would abort in their first parallel kernel.
    """
    import time

    from schemas.forcemodel import FrictionParameters
    from schemas.planning import (
        InsertionSite,
        PlannerOptions,
        PlanningProblem,
        SphereObstacle,
        Target,
        Workspace,
    )
    from services.forcemodel.presets import get_preset
    from services.planning import rgrrt
    from services.planning.anytime import run_anytime
    from services.planning.objective import objective_named
    from services.planning.polish import polish_chain
    from services.planning.problem import prepare
    from services.planning.search import RgRrtSearch

    t0 = time.monotonic()
    friction = FrictionParameters.from_model(get_preset("shear-double"))
    for objective in ("force", "length"):
        problem = PlanningProblem(
            workspace=Workspace(min_mm=(0.0, 0.0, 0.0), max_mm=(40.0, 40.0, 60.0)),
            spheres=[SphereObstacle(center_mm=(20.0, 20.0, 30.0), radius_mm=3.0)],
            target=Target(position_mm=(20.0, 20.0, 55.0), approach_direction=(0.0, 0.0, 1.0)),
            insertion=InsertionSite(position_mm=(20.0, 20.0, 2.0)),
            objective=objective,
            friction=friction,
            time_limit_s=0.05,
            seed=0,
            options=PlannerOptions(restart_iterations=200),
        )
        run_anytime(problem)
        prep = prepare(problem)
        search = RgRrtSearch(prep, 0)
        search.step(200)
        # the two-arc connection to a fixed insertion pose, as try_root calls it
        if search.n < search.F.shape[1]:
            rgrrt.pose_connect(
                search.F, 0, search.n, prep.entries, prep.spheres_eff, prep.mesh, prep.prm,
                prep.fparams, search.rng, -1,
            )  # fmt: skip
        # compile the polishing kernels (the chain need not be valid for that)
        polish_chain(
            search.F[:, 0].copy(), 0.5 * (prep.root + prep.entries[0])[None, :],
            entries=prep.entries, spheres=prep.spheres_eff, mesh=prep.mesh, prm=prep.prm,
            fparams=prep.fparams,
            rng=search.rng, n_moves=4, sigma_mm=1.0, by_force=objective_named(objective).by_force,
        )  # fmt: skip
        search.drop(max(1, search.n - 1)) if search.n > 1 else None
        rgrrt.prune(search.F, search.parent, search.n, 1e9, 1e9, search.F[0, : search.n], False)
    # certification's whole-path force evaluation, as it is called there (SegmentPath arrays
    # are read-only, so these are other specialisations than the search's)
    import numpy as np

    from services.forcemodel.evaluate import evaluate
    from services.forcemodel.path import SegmentPath

    path = SegmentPath(
        length_mm=np.array([30.0, 20.0, 10.0]), curvature_per_mm=np.array([0.0, 0.015, 0.02])
    )
    for preset in ("shear-single", "shear-double"):
        evaluate(path, get_preset(preset).with_kappa_max(0.02), samples_per_mm=1.0)
    if meshes:
        warmup_meshes()
    try:  # the optional OMPL ALG's compiled helpers
        from services.planning.ompl_alg import warmup_kernels
    except ImportError:  # pragma: no cover - ompl not installed
        pass
    else:
        warmup_kernels(prepare(problem))
    return time.monotonic() - t0


def warmup_meshes() -> float:
    """Compile the anatomy kernels (distance grids, containment) by preparing a tiny
    two-structure anatomy, an obstacle sphere inside a boundary box; returns seconds spent.
    Runs numba's parallel thread pool: call it in the process that will run the jobs."""
    import time

    import numpy as np
    import trimesh

    from schemas.planning import InsertionSite, PlanningProblem, Target, Workspace
    from services.anatomy.ingest import Anatomy, load_mesh
    from services.anatomy.kernels import winding_number
    from services.planning.meshes import MeshFields
    from services.planning.problem import prepare
    from services.planning.search import RgRrtSearch

    t0 = time.monotonic()
    problem = PlanningProblem(
        workspace=Workspace(min_mm=(0.0, 0.0, 0.0), max_mm=(40.0, 40.0, 60.0)),
        target=Target(position_mm=(20.0, 20.0, 50.0)),
        insertion=InsertionSite(position_mm=(20.0, 20.0, 5.0)),
        objective="length",
    )
    obstacle = trimesh.creation.icosphere(subdivisions=2, radius=3.0)
    obstacle.apply_translation((20.0, 20.0, 30.0))
    boundary = trimesh.creation.box(extents=(36.0, 36.0, 56.0))
    boundary.apply_translation((20.0, 20.0, 29.0))

    def stl(mesh: trimesh.Trimesh) -> bytes:
        data = mesh.export(file_type="stl")
        assert isinstance(data, bytes)
        return data

    structures = [
        load_mesh(stl(obstacle), "o.stl", role="obstacle", structure="o", max_triangles=10_000),
        load_mesh(stl(boundary), "b.stl", role="boundary", structure="b", max_triangles=10_000),
    ]
    fields = MeshFields.build(Anatomy.from_structures(structures), problem)
    RgRrtSearch(prepare(problem, fields), 0).step(200)
    # containment tests of certification and the API (writable C arrays, unlike the grid's)
    triangles = np.array(obstacle.triangles, dtype=np.float64)  # a writable copy
    winding_number(triangles, np.zeros(3))
    return time.monotonic() - t0
