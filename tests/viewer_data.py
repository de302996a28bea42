"""Plans with stored solutions for the viewer tests, written the way a worker writes them.

Solutions are real: the geometry is exact constant-curvature arcs and the profile is the force
model's own evaluation (``services.forcemodel.evaluate``) of the same segments, so the page is
shown what the planner would report, without running a planner for seconds per test.
"""

from __future__ import annotations

import io
import itertools
import math
from collections.abc import Sequence

import numpy as np
import redis
import trimesh

from schemas.forcemodel import FrictionParameters
from schemas.planning import (
    Cost,
    ForceProfile,
    PlanningProblem,
    SegmentCommands,
    SegmentOut,
    Solution,
)
from services.forcemodel.evaluate import evaluate
from services.forcemodel.path import SegmentPath
from services.forcemodel.presets import get_preset
from services.stores.keys import new_id
from services.stores.plans import PlanStore

MODEL = get_preset("shear-double")
ENTRY_MM = (30.0, 30.0, 4.0)


def problem(objective: str = "force") -> PlanningProblem:
    friction = FrictionParameters.from_model(MODEL).model_dump() if objective == "force" else None
    return PlanningProblem.model_validate(
        {
            "workspace": {"min_mm": [0, 0, 0], "max_mm": [60, 60, 100]},
            "spheres": [{"center_mm": [38, 30, 50], "radius_mm": 5.0}],
            "target": {"position_mm": [30, 30, 92], "approach_direction": [0, 0, 1]},
            "insertion": {"position_mm": list(ENTRY_MM), "max_angle_deg": 45},
            "objective": objective,
            "friction": friction,
            "time_limit_s": 60.0,
            "seed": 1,
        }
    )


def arc_solution(
    index: int,
    found_at_s: float,
    segments: Sequence[tuple[float, float]],
    bend: tuple[float, float, float] = (1.0, 0.0, 0.0),
) -> Solution:
    """A path of (length_mm, curvature_per_mm) from ENTRY_MM along +z, bending toward ``bend``
    (rotated to stay perpendicular to the tangent, in one plane)."""
    p = np.array(ENTRY_MM)
    t = np.array([0.0, 0.0, 1.0])
    b0 = np.array(bend, dtype=float)
    b = b0 - b0.dot(t) * t
    b /= np.linalg.norm(b)
    points = [p.copy()]
    segs: list[SegmentOut] = []
    for length, k in segments:
        segs.append(
            SegmentOut(
                start_position_mm=(float(p[0]), float(p[1]), float(p[2])),
                start_tangent=(float(t[0]), float(t[1]), float(t[2])),
                bend_direction=(float(b[0]), float(b[1]), float(b[2]))
                if k > 0
                else (0.0, 0.0, 0.0),
                length_mm=length,
                curvature_per_mm=k,
                commands=SegmentCommands(
                    bevel_angle_change_rad=0.0,
                    duty_cycle=min(1.0, k / MODEL.kappa_max_per_mm),
                    spinning=k < MODEL.kappa_max_per_mm,
                ),
            )
        )
        n = max(1, math.ceil(length / 0.5))
        for j in range(1, n + 1):
            s = length * j / n
            if k > 0:
                a = k * s
                points.append(p + t * math.sin(a) / k + b * (1 - math.cos(a)) / k)
            else:
                points.append(p + t * s)
        if k > 0:
            a = k * length
            p = p + t * math.sin(a) / k + b * (1 - math.cos(a)) / k
            t, b = t * math.cos(a) + b * math.sin(a), b * math.cos(a) - t * math.sin(a)
        else:
            p = p + t * length
    path = SegmentPath(
        length_mm=np.array([s[0] for s in segments]),
        curvature_per_mm=np.array([s[1] for s in segments]),
    )
    ev = evaluate(path, MODEL)
    prof = ev.profile
    return Solution(
        index=index,
        found_at_s=found_at_s,
        iteration=100 * (index + 1),
        objective="force",
        segments=segs,
        points_mm=[(float(q[0]), float(q[1]), float(q[2])) for q in points],
        cost=Cost(
            max_normal_force_mN_per_mm=ev.max_normal_force_mN_per_mm,
            length_mm=float(sum(s[0] for s in segments)),
            min_clearance_mm=2.0,
        ),
        profile=ForceProfile(
            s_mm=prof.s_mm.tolist(),
            n_mN=prof.n_mN.tolist(),
            normal_force_mN_per_mm=prof.normal_force_mN_per_mm.tolist(),
        ),
        clearance_per_structure=[],
        entry_point_mm=ENTRY_MM,
        insertion_direction=(0.0, 0.0, 1.0),
        insertion_angle_deg=0.0,
        reference_bevel_direction=(float(b0[0]), float(b0[1]), float(b0[2])),
    )


# Three solutions whose peak force strictly decreases: curvature moved away from the base
# (docs/science.md: curvature near the base costs more) and then lowered.
SOLUTION_SEGMENTS: list[list[tuple[float, float]]] = [
    [(10.0, 0.0), (20.0, 0.02), (58.0, 0.0)],
    [(30.0, 0.0), (30.0, 0.015), (28.0, 0.0)],
    [(50.0, 0.0), (30.0, 0.008), (8.0, 0.0)],
]


def sample_solutions() -> list[Solution]:
    bends = [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (-1.0, -1.0, 0.0)]
    sols = [
        arc_solution(i, 0.4 + 1.1 * i, segs, bends[i]) for i, segs in enumerate(SOLUTION_SEGMENTS)
    ]
    peaks = [s.cost.max_normal_force_mN_per_mm for s in sols]
    assert all(a is not None and b is not None and b < a for a, b in itertools.pairwise(peaks)), (
        peaks
    )
    return sols


def stl_bytes(mesh: trimesh.Trimesh) -> bytes:
    buf = io.BytesIO()
    mesh.export(buf, file_type="stl")
    return buf.getvalue()


def anatomy_files() -> list[tuple[str, bytes, str, str]]:
    """(filename, data, role, structure): a vessel-like obstacle and a closed boundary."""
    vessel = trimesh.creation.cylinder(radius=3.0, height=40.0, sections=48)
    vessel.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, [1, 0, 0]))
    vessel.apply_translation([18.0, 30.0, 60.0])
    boundary = trimesh.creation.box(extents=[56.0, 56.0, 96.0])
    boundary.apply_translation([30.0, 30.0, 50.0])
    return [
        ("vessel.stl", stl_bytes(vessel), "obstacle", "vessel"),
        ("lung.stl", stl_bytes(boundary), "boundary", "lung surface"),
    ]


class SeededPlan:
    """A running plan (attempt 1) in the store; add solutions and finish it like a worker."""

    def __init__(
        self, client: redis.Redis, tenant: str, anatomy_id: str | None, objective: str = "force"
    ) -> None:
        self.store = PlanStore(client)
        self.tenant = tenant
        self.anatomy_id = anatomy_id
        self.id = new_id("plan")
        prob = problem(objective)
        self.objective = objective
        res = self.store.submit(
            tenant,
            self.id,
            problem_json=prob.model_dump_json(),
            objective=prob.objective,
            time_limit_s=prob.time_limit_s,
            body_sha256="0" * 64,
            anatomy_id=anatomy_id,
            parameter_set=None,
            max_active=100,
            idempotency_key_sha256=None,
            idempotency_ttl_s=60,
        )
        assert res.outcome == "ok", res
        start = self.store.start(tenant, self.id, anatomy_id, "viewer-test@host:1", 3)
        assert start.outcome == "run", start
        self.attempt = start.attempt
        self.count = 0

    def add(self, sol: Solution) -> None:
        force = sol.cost.max_normal_force_mN_per_mm
        cost = force if self.objective == "force" else sol.cost.length_mm
        assert cost is not None
        code, _ = self.store.add_solution(
            self.tenant,
            self.id,
            self.attempt,
            self.count,
            cost,
            sol.model_dump_json(),
            force,
            sol.cost.length_mm,
        )
        assert code == 1, code
        self.count += 1

    def finish(self) -> None:
        assert (
            self.store.finish(
                self.tenant,
                self.id,
                self.anatomy_id,
                self.attempt,
                "succeeded",
                "time limit reached",
            )
            == 1
        )
