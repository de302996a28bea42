"""Where a needle can start: percutaneous skin sites and transbronchial poses on the airway
wall, ranked by how directly they reach the tumour.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import trimesh
from numpy.typing import NDArray

from services.anatomy.phantom.constants import (
    MIN_CHEST_WALL_MM,
    NEEDLE_CENTRELINE_CLEARANCE_MM,
    TRANSBRONCHIAL_ANGLE_DEG,
    TRANSBRONCHIAL_DEPTH_MM,
    TRANSBRONCHIAL_TOLERANCE_DEG,
)
from services.anatomy.phantom.geometry import (
    FloatArray,
    fcl_segment_distance,
    fibonacci_sphere,
    perpendicular_frame,
    ray_hits,
    segment_segment_distance,
    unit,
)
from services.anatomy.phantom.scene import PercutaneousSite, TransbronchialPose, Tumour
from services.anatomy.phantom.trees import BranchTable, TreeBuilder


def find_percutaneous_sites(
    tumour: Tumour,
    pleura_mesh: trimesh.Trimesh,
    body_mesh: trimesh.Trimesh,
    lateral_sign: float,
    objs: dict[str, object],
) -> tuple[PercutaneousSite, ...]:
    """Skin points whose straight line to the tumour crosses the costal pleura once.

    Points are exact ray/mesh intersections, so they lie on the exported body surface and
    pleura (not on the implicit shapes they were meshed from).
    """
    tc = tumour.centre_mm
    lateral = np.array([lateral_sign, 0.0, 0.0])
    sites = []
    for u in fibonacci_sphere(600):
        if float(u @ lateral) < 0.15 or abs(float(u[2])) > 0.6:
            continue
        t_pl_all = ray_hits(pleura_mesh, tc, u)
        t_sk_all = ray_hits(body_mesh, tc, u)
        # one pleural crossing (no re-entry into the lung) and one body-surface crossing
        if len(t_pl_all) != 1 or len(t_sk_all) != 1:
            continue
        t_pl, t_sk = float(t_pl_all[0]), float(t_sk_all[0])
        if t_sk <= t_pl + MIN_CHEST_WALL_MM * 0.8 or t_sk > 200.0:
            continue
        skin = tc + t_sk * u
        pleura = tc + t_pl * u
        rib_c = fcl_segment_distance(objs["ribs"], skin, pleura, 1e-3)
        if rib_c < NEEDLE_CENTRELINE_CLEARANCE_MM + 2.0:
            continue
        inner_end = tc + (tumour.radius_mm + 1.0) * u
        line_c = min(
            fcl_segment_distance(objs[n], pleura - 0.5 * u, inner_end, 1e-3)
            for n in ("airways", "arteries", "veins")
        )
        sites.append(
            PercutaneousSite(
                skin_point_mm=skin,
                direction=-u,
                pleura_point_mm=pleura,
                chest_wall_depth_mm=t_sk - t_pl,
                distance_to_target_mm=t_sk,
                rib_clearance_mm=rib_c,
                line_clearance_mm=line_c,
            )
        )
    # Sites whose straight line is blocked by a vessel or airway first: there the needle has
    # to steer (with a free line the straight plan is optimal for both objectives and
    # the case says nothing about force). Then the shortest insertions.
    sites.sort(key=lambda s: (not s.straight_line_blocked, s.distance_to_target_mm))
    return tuple(sites)


def find_transbronchial_poses(
    tumour: Tumour,
    builder: TreeBuilder,
    table: BranchTable,
    inside: Callable[[FloatArray], NDArray[np.bool_]],
    objs: dict[str, object],
    rng: np.random.Generator,
) -> tuple[TransbronchialPose, ...]:
    """Airway-wall poses 6-38 mm inside the pleura, 4-48 degrees off the target line."""
    tc = tumour.centre_mm
    poses = []
    lo_d, hi_d = TRANSBRONCHIAL_DEPTH_MM
    lo_a, hi_a = TRANSBRONCHIAL_ANGLE_DEG
    for bid, b in enumerate(builder.branches):
        if b.region != tumour.side or b.radius < 1.5:
            continue
        mid = 0.5 * (b.start + b.end)
        dist_mid = float(np.linalg.norm(mid - tc))
        if not 15.0 <= dist_mid <= 110.0:
            continue
        d = b.direction
        u, v = perpendicular_frame(d)
        s_off = 0.0
        if b.parent >= 0:
            jn = builder.junctions[b.parent]
            s_off = jn.offset_children[jn.children.index(bid)]
        e_off = builder.junctions[bid].offset_parent if bid in builder.junctions else 0.0
        length = float(np.linalg.norm(b.end - b.start))
        t0, t1 = s_off + 1.0, length - e_off - 1.0
        if t1 <= t0:
            continue
        t = float(rng.uniform(t0, t1))
        axis_pt = b.start + t * d
        # face of the polygon tube facing the target most directly
        k = np.arange(b.sides)
        phi = 2.0 * math.pi * (k + 0.5) / b.sides
        normals = np.cos(phi)[:, None] * u[None, :] + np.sin(phi)[:, None] * v[None, :]
        kk = int(np.argmax(normals @ unit(tc - axis_pt)))
        n_face = normals[kk]
        p = axis_pt + b.radius * n_face  # on the facet: inradius == nominal radius
        to_t = tc - p
        dist_t = float(np.linalg.norm(to_t))
        d0 = to_t / dist_t
        if float(d0 @ n_face) < math.cos(math.radians(75.0)):
            continue
        heading = d - float(d @ d0) * d0
        if np.linalg.norm(heading) < 1e-6:
            heading = n_face - float(n_face @ d0) * d0
        heading = unit(heading)
        alpha = math.radians(float(rng.uniform(lo_a + 0.5, hi_a - 0.5)))
        direction = math.cos(alpha) * d0 + math.sin(alpha) * heading
        if float(direction @ n_face) < math.sin(math.radians(10.0)):
            # tilt the other way around the target line (still alpha off it)
            direction = math.cos(alpha) * d0 - math.sin(alpha) * heading
            if float(direction @ n_face) < math.sin(math.radians(10.0)):
                continue
        if not inside(p[None, :])[0]:
            continue
        depth = fcl_segment_distance(objs[f"pleura_{tumour.side}"], p, p, 1e-3)
        if not lo_d <= depth <= hi_d:
            continue
        vessel_c = min(fcl_segment_distance(objs[n], p, p, 1e-3) for n in ("arteries", "veins"))
        if vessel_c < NEEDLE_CENTRELINE_CLEARANCE_MM + 1.0:
            continue
        # the exit point must be on the outer wall, not inside another airway
        probe = p + 0.3 * n_face
        others = [i for i in range(len(table)) if i != bid]
        dd = segment_segment_distance(probe, probe, table.start_mm[others], table.end_mm[others])
        if (dd < table.radius_mm[others] / np.cos(np.pi / table.sides[others]) + 0.3).any():
            continue
        line_a = p + 5.0 * d0
        line_b = tc - (tumour.radius_mm + 1.0) * d0
        line_c = min(
            fcl_segment_distance(objs[n], line_a, line_b, 1e-3)
            for n in ("airways", "arteries", "veins")
        )
        poses.append(
            TransbronchialPose(
                position_mm=p,
                direction=direction,
                wall_normal=n_face,
                branch=bid,
                airway_radius_mm=b.radius,
                pleura_depth_mm=depth,
                angle_to_target_deg=math.degrees(math.acos(float(np.clip(direction @ d0, -1, 1)))),
                distance_to_target_mm=dist_t,
                line_clearance_mm=line_c,
            )
        )

    # Prefer poses that make the needle steer (off the target line by more than the scene's
    # direction tolerance) at a moderate distance, then a clear straight line, then short.
    def rank(q: TransbronchialPose) -> tuple[bool, float, float]:
        steer = q.angle_to_target_deg >= TRANSBRONCHIAL_TOLERANCE_DEG + 3.0
        moderate = 25.0 <= q.distance_to_target_mm <= 80.0
        return (not (steer and moderate), -min(q.line_clearance_mm, 3.0), q.distance_to_target_mm)

    poses.sort(key=rank)
    return tuple(poses)
