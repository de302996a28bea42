"""The whole phantom build, stage by stage (lungs, chest wall, mediastinal roots, tumour,
intrapulmonary growth, ribs, insertion sites); seeded and reproducible.

Every stage draws from one random generator in a fixed order, so the same arguments always
give the same phantom, byte for byte. The numbers that shape the anatomy are named in
:mod:`services.anatomy.phantom.constants`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import trimesh
from numpy.typing import NDArray

from services.anatomy.phantom import constants as c
from services.anatomy.phantom.constants import GROWTH_SUBDIV, MIN_CHEST_WALL_MM, Side
from services.anatomy.phantom.geometry import (
    FloatArray,
    SurfaceDistance,
    fcl_mesh_distance,
    fcl_object,
    fcl_segment_distance,
    star_mesh,
    unit,
)
from services.anatomy.phantom.ribs import build_ribs
from services.anatomy.phantom.scene import LungPhantom, PhantomStructure, Tumour
from services.anatomy.phantom.shapes import (
    LungShape,
    RadialGrid,
    Torso,
    make_lung,
    sample_inside,
    skin_layer,
)
from services.anatomy.phantom.sites import find_percutaneous_sites, find_transbronchial_poses
from services.anatomy.phantom.trees import CapsuleIndex, GrowthJob, TreeBuilder, grow_together

__all__ = ["generate_lung_phantom"]

SIDES: tuple[Side, Side] = ("right", "left")


def generate_lung_phantom(
    seed: int = 0,
    *,
    detail: float = 1.0,
    min_radius_mm: float = 1.0,
    target_side: Side = "right",
    points_per_lung: int = 4000,
) -> LungPhantom:
    """Build a thorax phantom; the same arguments always give the same phantom.

    ``detail`` scales the tessellation only (tube sides, surface resolution, rib sweep; the
    anatomy is the same at every detail); ``min_radius_mm`` is the smallest branch radius
    grown (~1 mm, what a CT segmentation resolves); larger values give small, fast phantoms
    for tests. ``points_per_lung`` is the volume sampling the trees divide among
    themselves. Raises ``ValueError`` for out-of-range arguments and ``RuntimeError`` if a
    seed yields no valid anatomy (not observed; reported rather than patched silently).
    """
    if not 0.2 <= detail <= 8.0:
        raise ValueError("detail must lie in [0.2, 8]")
    if not 0.5 <= min_radius_mm <= 5.0:
        raise ValueError("min_radius_mm must lie in [0.5, 5]")
    if target_side not in ("right", "left"):
        raise ValueError("target_side must be 'right' or 'left'")
    if not 500 <= points_per_lung <= 100_000:
        raise ValueError("points_per_lung must lie in [500, 100000]")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x4C554E47]))
    subdiv = 3 if detail < 0.7 else (4 if detail < 2.5 else 5)

    lungs = _build_lungs(rng, subdiv)
    torso, skin_mesh = _fit_chest_wall(lungs, subdiv, rng)
    skin_shell = skin_layer(skin_mesh, c.SKIN_THICKNESS_MM)
    roots = _mediastinal_roots(lungs, detail, min_radius_mm, rng)
    tumour = _place_tumour(lungs, target_side, roots, rng)
    _grow_intrapulmonary(lungs, roots, tumour, points_per_lung, rng)

    ribs = build_ribs(torso, lungs.shapes, detail, rng)
    airways, arteries, veins = roots.airways, roots.arteries, roots.veins
    structures = (
        PhantomStructure("skin", "obstacle", "skin", skin_shell),
        PhantomStructure("pleura_right", "boundary", "pleura", lungs.meshes["right"]),
        PhantomStructure("pleura_left", "boundary", "pleura", lungs.meshes["left"]),
        PhantomStructure("airways", "obstacle", "airway", airways.mesh()),
        PhantomStructure("arteries", "obstacle", "artery", arteries.mesh()),
        PhantomStructure("veins", "obstacle", "vein", veins.mesh()),
        PhantomStructure("ribs", "obstacle", "bone", ribs),
    )
    tside = tumour.side
    objs = {s.name: fcl_object(s.mesh) for s in structures}
    perc = find_percutaneous_sites(
        tumour, lungs.meshes[tside], skin_mesh, lungs.shapes[tside].lateral_sign, objs
    )
    trees = {b.name: b.table() for b in (airways, arteries, veins)}
    poses = find_transbronchial_poses(
        tumour, airways, trees["airways"], lungs.inside[tside], objs, rng
    )
    return LungPhantom(
        seed=seed,
        detail=detail,
        min_radius_mm=min_radius_mm,
        structures=structures,
        trees=trees,
        tumour=tumour,
        percutaneous_sites=perc,
        transbronchial_poses=poses,
        growth_stats={b.name: dict(sorted(b.stats.items())) for b in (airways, arteries, veins)},
    )


# ---------------------------------------------------------------- lungs


@dataclass(frozen=True)
class _Lungs:
    shapes: dict[Side, LungShape]
    meshes: dict[Side, trimesh.Trimesh]
    """The exported pleurae (at the export detail)."""
    growth_meshes: dict[Side, trimesh.Trimesh]
    """The pleurae at the fixed growth resolution (placement and growth checks)."""
    inside: dict[Side, Callable[[FloatArray], NDArray[np.bool_]]]
    pleura_distance: dict[Side, SurfaceDistance]


def _build_lungs(rng: np.random.Generator, subdiv: int) -> _Lungs:
    shapes: dict[Side, LungShape] = {
        "right": make_lung("right", rng),
        "left": make_lung("left", rng),
    }
    meshes: dict[Side, trimesh.Trimesh] = {}
    growth: dict[Side, trimesh.Trimesh] = {}
    inside: dict[Side, Callable[[FloatArray], NDArray[np.bool_]]] = {}
    distance: dict[Side, SurfaceDistance] = {}
    for side, lung in shapes.items():
        growth[side], _ = star_mesh(lung.f, lung.centre, GROWTH_SUBDIV, c.LUNG_RAY_MM)
        meshes[side] = (
            growth[side]
            if subdiv == GROWTH_SUBDIV
            else star_mesh(lung.f, lung.centre, subdiv, c.LUNG_RAY_MM)[0]
        )
        inside[side] = RadialGrid(lung.f, lung.centre, c.LUNG_GRID_RAY_MM).inside
        distance[side] = SurfaceDistance(growth[side])
    return _Lungs(shapes, meshes, growth, inside, distance)


# ---------------------------------------------------------------- chest wall


def _fit_chest_wall(
    lungs: _Lungs, subdiv: int, rng: np.random.Generator
) -> tuple[Torso, trimesh.Trimesh]:
    """The torso, inflated until the chest wall is thick enough everywhere, and its surface
    at the export detail."""
    both = np.concatenate([m.vertices for m in lungs.growth_meshes.values()])
    y0 = 0.5 * (both[:, 1].max() + both[:, 1].min())
    grow = c.CHEST_WALL_INFLATION_MM + float(rng.uniform(0.0, c.CHEST_WALL_INFLATION_JITTER_MM))
    for _ in range(c.CHEST_WALL_FIT_ATTEMPTS):
        torso = Torso(
            half_width=float(np.abs(both[:, 0]).max()) + grow,
            half_depth_anterior=float(y0 - both[:, 1].min()) + grow,
            half_depth_posterior=float(both[:, 1].max() - y0) + grow - c.POSTERIOR_WALL_THINNING_MM,
            y0=y0,
            z_mid=float(0.5 * (both[:, 2].max() + both[:, 2].min()))
            - c.TORSO_CENTRE_BELOW_LUNGS_MM,
            half_height=float(0.5 * (both[:, 2].max() - both[:, 2].min()))
            + c.TORSO_HEIGHT_MARGIN_MM,
        )
        skin_grow, _ = star_mesh(torso.f, torso.centre, GROWTH_SUBDIV, c.TORSO_RAY_MM)
        skin_obj = fcl_object(skin_grow)
        wall = min(fcl_mesh_distance(fcl_object(m), skin_obj) for m in lungs.growth_meshes.values())
        if wall >= MIN_CHEST_WALL_MM + 1.0:
            break
        grow += MIN_CHEST_WALL_MM + 2.0 - wall
    else:
        raise RuntimeError("could not fit the chest wall")
    skin_mesh = (
        skin_grow
        if subdiv == GROWTH_SUBDIV
        else star_mesh(torso.f, torso.centre, subdiv, c.TORSO_RAY_MM)[0]
    )
    return torso, skin_mesh


# ---------------------------------------------------------------- mediastinum


@dataclass(frozen=True)
class _Roots:
    """The three trees up to the hila, where intrapulmonary growth takes over."""

    index: CapsuleIndex
    airways: TreeBuilder
    arteries: TreeBuilder
    veins: TreeBuilder
    hilum: dict[Side, FloatArray]
    hilum_ends: dict[str, dict[Side, int]]
    """Per tree part (``airways``, ``arteries``, ``veins_sup``, ``veins_inf``) and side, the
    branch the lung's growth starts from."""


def _gap_for(group: str) -> Callable[[str], float]:
    """Clearance a branch of ``group`` keeps from a capsule of another group."""

    def gap(other: str) -> float:
        if other == "tumour":
            return c.GAP_TUMOUR_MM
        return c.GAP_SAME_TREE_MM if other == group else c.GAP_OTHER_TREE_MM

    return gap


def _mediastinal_roots(
    lungs: _Lungs, detail: float, min_radius_mm: float, rng: np.random.Generator
) -> _Roots:
    def jit(scale: float) -> FloatArray:
        return rng.uniform(-scale, scale, size=3)

    index = CapsuleIndex()
    ho = c.HILUM_OFFSET_MM
    hilum = {
        side: np.array([lung.medial_plane_x + lung.lateral_sign * ho[0], ho[1], ho[2]])
        + jit(c.HILUM_JITTER_MM)
        for side, lung in lungs.shapes.items()
    }
    share = {"right": c.RIGHT_LUNG_FLOW_SHARE, "left": 1 - c.RIGHT_LUNG_FLOW_SHARE}
    r_trachea = c.TRACHEA_RADIUS_MM
    r_main = {side: r_trachea * share[side] ** (1 / 3) for side in ("right", "left")}
    airways = TreeBuilder("airways", index, _gap_for("airways"), detail, min_radius_mm)
    arteries = TreeBuilder("arteries", index, _gap_for("arteries"), detail, min_radius_mm)
    veins = TreeBuilder("veins", index, _gap_for("veins"), detail, min_radius_mm)
    hilum_ends: dict[str, dict[Side, int]] = {
        "airways": {},
        "arteries": {},
        "veins_sup": {},
        "veins_inf": {},
    }

    # trachea, main bronchi, and the bronchi past the hila
    carina = np.array(c.CARINA_MM) + jit(c.CARINA_JITTER_MM)
    trachea = airways.add_root_chain(
        [carina + np.array(c.TRACHEA_TOP_FROM_CARINA_MM), carina], [r_trachea]
    )
    main_ids = []
    for side in SIDES:
        b = airways.add_branch_from(trachea, hilum[side], r_main[side])
        main_ids.append(airways.commit(b, check=False))
    if not airways.make_junction(trachea, main_ids):
        raise RuntimeError("carina junction failed")
    for side, bid in zip(SIDES, main_ids, strict=True):
        lat = np.array([lungs.shapes[side].lateral_sign, 0.0, 0.0])
        b = airways.add_branch_from(
            bid,
            hilum[side] + c.HILUM_BRONCHUS_LENGTH_MM * unit(lat + np.array(c.HILUM_BRONCHUS_TILT)),
            r_main[side] * 0.999,
            "hilum",
        )
        nid = airways.commit(b, check=False)
        if not airways.make_junction(bid, [nid]):
            raise RuntimeError("hilum junction failed")
        hilum_ends["airways"][side] = nid

    # pulmonary trunk and arteries
    r_trunk = c.PULMONARY_TRUNK_RADIUS_MM
    (p0, p1), (j0, j1) = c.PULMONARY_TRUNK_MM, c.PULMONARY_TRUNK_JITTER_MM
    trunk = arteries.add_root_chain([np.array(p0) + jit(j0), np.array(p1) + jit(j1)], [r_trunk])
    kids = []
    for side in SIDES:
        s = lungs.shapes[side].lateral_sign
        r = r_trunk * share[side] ** (1 / 3)
        mx, my = c.PULMONARY_ARTERY_MID_MM
        mid = np.array([s * mx, my, c.PULMONARY_ARTERY_MID_Z_MM[side]])
        b = arteries.add_branch_from(trunk, mid, r)
        kids.append(arteries.commit(b, check=True))
    if min(kids) < 0 or not arteries.make_junction(trunk, kids):
        raise RuntimeError("pulmonary trunk bifurcation failed")
    for side, bid in zip(SIDES, kids, strict=True):
        s = lungs.shapes[side].lateral_sign
        px, py, pz = c.PULMONARY_ARTERY_PAST_HILUM_MM
        tip = hilum[side] + np.array([s * px, py, pz]) + jit(c.PULMONARY_ARTERY_JITTER_MM)
        b = arteries.add_branch_from(bid, tip, arteries.branches[bid].radius * 0.999, "hilum")
        nid = arteries.commit(b, check=True)
        if nid < 0 or not arteries.make_junction(bid, [nid]):
            raise RuntimeError(f"{side} pulmonary artery collides with the airways")
        hilum_ends["arteries"][side] = nid

    # superior and inferior pulmonary veins
    r_vein = c.PULMONARY_VEIN_RADIUS_MM
    ox, oy, oz = c.PULMONARY_VEIN_ORIGIN_MM
    sx, sy = c.PULMONARY_VEIN_STEM_MM
    tx, ty = c.PULMONARY_VEIN_TIP_MM
    for side in SIDES:
        s = lungs.shapes[side].lateral_sign
        h = hilum[side]
        for key, dz in c.PULMONARY_VEIN_LEVELS_MM:
            start = np.array([s * ox, oy, oz + c.PULMONARY_VEIN_ORIGIN_Z_PER_LEVEL * dz])
            stem = h + np.array([s * sx, sy, dz])
            tip = h + np.array([s * tx, ty, dz * c.PULMONARY_VEIN_TIP_Z_PER_LEVEL])
            first = veins.add_root_chain([start, stem], [r_vein])
            b = veins.add_branch_from(first, tip, r_vein * 0.999, "hilum")
            nid = veins.commit(b, check=True)
            if nid < 0 or not veins.make_junction(first, [nid]):
                raise RuntimeError(f"{side} {key} collides")
            hilum_ends[key][side] = nid
    return _Roots(index, airways, arteries, veins, hilum, hilum_ends)


# ---------------------------------------------------------------- tumour


def _place_tumour(lungs: _Lungs, side: Side, roots: _Roots, rng: np.random.Generator) -> Tumour:
    """Deep in the target lung, away from the hilum; its capsule joins the growth index."""
    tl = lungs.shapes[side]
    hilum = roots.hilum[side]
    lo, hi = c.TUMOUR_RADIUS_MM
    tumour_r = float(rng.uniform(lo, hi))
    cand = sample_inside(
        tl, lungs.inside[side], c.TUMOUR_CANDIDATES, rng, lambda p: np.ones(len(p), dtype=bool)
    )
    far_hilum = np.linalg.norm(cand - hilum, axis=1)
    ok = (far_hilum >= c.TUMOUR_MIN_HILUM_DISTANCE_MM) & (
        cand[:, 2] > tl.dome_top_z + c.TUMOUR_MIN_HEIGHT_ABOVE_DOME_MM
    )
    ok &= np.abs(cand[:, 0] - hilum[0]) >= c.TUMOUR_MIN_LATERAL_FROM_HILUM_MM
    grow_obj = fcl_object(lungs.growth_meshes[side])
    need_depth = c.TUMOUR_MIN_DEPTH_MM + tumour_r * 0.5
    # first admissible sample, by exact distance to the pleura
    pick: int | None = next(
        (
            int(i)
            for i in np.nonzero(ok)[0]
            if fcl_segment_distance(grow_obj, cand[i], cand[i], 1e-6) >= need_depth
        ),
        None,
    )
    if pick is None:
        raise RuntimeError("no deep tumour location")
    tc = cand[pick]
    # depth reported on the exported pleura; placement used the growth mesh
    tumour_depth = fcl_segment_distance(fcl_object(lungs.meshes[side]), tc, tc, 1e-6)
    roots.index.add(tc, tc, tumour_r, ("tumour", 0), "tumour")
    return Tumour(tc, tumour_r, side, tumour_depth)


# ---------------------------------------------------------------- growth


def _grow_intrapulmonary(
    lungs: _Lungs, roots: _Roots, tumour: Tumour, points_per_lung: int, rng: np.random.Generator
) -> None:
    """Grow the three trees together inside both lungs from their hilum branches."""
    tc, tumour_r = tumour.centre_mm, tumour.radius_mm
    jobs: list[GrowthJob] = []
    for side in SIDES:
        pl_obj = fcl_object(lungs.growth_meshes[side])

        def keep(
            p: FloatArray, sd: SurfaceDistance = lungs.pleura_distance[side]
        ) -> NDArray[np.bool_]:
            far: NDArray[np.bool_] = (
                sd.lower_bound(p, c.TERRITORY_PLEURA_GAP_MM + 0.5) > c.TERRITORY_PLEURA_GAP_MM
            )
            return far & (np.linalg.norm(p - tc, axis=1) > tumour_r + c.TERRITORY_TUMOUR_GAP_MM)

        common = (lungs.pleura_distance[side], lungs.inside[side], side, pl_obj)
        for builder, key in ((roots.airways, "airways"), (roots.arteries, "arteries")):
            pts = sample_inside(lungs.shapes[side], lungs.inside[side], points_per_lung, rng, keep)
            jobs.append(GrowthJob(builder, roots.hilum_ends[key][side], pts, *common))
        pts = sample_inside(lungs.shapes[side], lungs.inside[side], points_per_lung, rng, keep)
        split_z = roots.hilum[side][2]
        for key, mask in (("veins_sup", pts[:, 2] >= split_z), ("veins_inf", pts[:, 2] < split_z)):
            jobs.append(GrowthJob(roots.veins, roots.hilum_ends[key][side], pts[mask], *common))
    grow_together(jobs, rng)
