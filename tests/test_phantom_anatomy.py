"""Physical plausibility of the procedural lung phantom (services/anatomy/phantom/).

Every check here is made against the *exported meshes* with independent tools — generalized
winding numbers (exact inside test of a closed mesh), python-fcl exact distances and
collisions, trimesh's edge-manifold test — not against the generator's own bookkeeping.
A low-detail phantom keeps the module fast; the full-resolution tree is checked once (slow).
"""

from __future__ import annotations

import math

import fcl
import numpy as np
import pytest
import trimesh

from services.anatomy.phantom import (
    TRANSBRONCHIAL_ANGLE_DEG,
    TRANSBRONCHIAL_DEPTH_MM,
    LungPhantom,
    generate_lung_phantom,
    segment_segment_distance,
)

SEED = 3
FAST = {"detail": 0.3, "min_radius_mm": 2.0}


@pytest.fixture(scope="module")
def phantom() -> LungPhantom:
    return generate_lung_phantom(SEED, **FAST)


# ---------------------------------------------------------------- independent geometry


def winding_number(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Generalized winding number (solid angle sum / 4 pi): 1 inside, 0 outside a closed mesh."""
    tri = np.asarray(mesh.triangles, dtype=np.float64)
    out = np.empty(len(points))
    for lo in range(0, len(points), 256):
        p = points[lo : lo + 256]
        a = tri[None, :, 0, :] - p[:, None, :]
        b = tri[None, :, 1, :] - p[:, None, :]
        c = tri[None, :, 2, :] - p[:, None, :]
        la, lb, lc = (np.linalg.norm(x, axis=2) for x in (a, b, c))
        det = np.einsum("ijk,ijk->ij", a, np.cross(b, c))
        den = (
            la * lb * lc
            + np.einsum("ijk,ijk->ij", a, b) * lc
            + np.einsum("ijk,ijk->ij", b, c) * la
            + np.einsum("ijk,ijk->ij", c, a) * lb
        )
        out[lo : lo + 256] = (2.0 * np.arctan2(det, den)).sum(axis=1) / (4.0 * math.pi)
    return out


def fcl_mesh(mesh: trimesh.Trimesh) -> fcl.CollisionObject:
    bvh = fcl.BVHModel()
    bvh.beginModel(len(mesh.vertices), len(mesh.faces))
    bvh.addSubModel(np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int32))
    bvh.endModel()
    return fcl.CollisionObject(bvh, fcl.Transform())


def sphere_distance(obj: fcl.CollisionObject, centre: np.ndarray, radius: float) -> float:
    s = fcl.CollisionObject(fcl.Sphere(radius), fcl.Transform(np.eye(3), np.asarray(centre)))
    return float(fcl.distance(s, obj, fcl.DistanceRequest(), fcl.DistanceResult()))


def surface_distance(obj: fcl.CollisionObject, point: np.ndarray) -> float:
    """Distance from a point to a mesh surface (0 when within 1e-3 mm)."""
    return max(0.0, sphere_distance(obj, point, 1e-3))


def meshes_collide(a: trimesh.Trimesh, b: trimesh.Trimesh) -> bool:
    req = fcl.CollisionRequest()
    res = fcl.CollisionResult()
    return bool(fcl.collide(fcl_mesh(a), fcl_mesh(b), req, res))


# ---------------------------------------------------------------- tests


def test_winding_number_helper_matches_a_sphere() -> None:
    sphere = trimesh.creation.icosphere(3, radius=10.0)
    w = winding_number(sphere, np.array([[0.0, 0, 0], [9.0, 0, 0], [11.0, 0, 0], [0, 30.0, 0]]))
    assert np.allclose(w, [1, 1, 0, 0], atol=1e-6)


def test_segment_distance_matches_dense_sampling() -> None:
    rng = np.random.default_rng(5)
    for _ in range(50):
        p1, q1 = rng.normal(size=3) * 10, rng.normal(size=3) * 10
        p2, q2 = rng.normal(size=(4, 3)) * 10, rng.normal(size=(4, 3)) * 10
        if rng.random() < 0.2:
            q2[0] = p2[0]  # a point (sphere centre)
        got = segment_segment_distance(p1, q1, p2, q2)
        s = np.linspace(0, 1, 801)
        a = p1[None] + s[:, None] * (q1 - p1)
        for i in range(4):
            b = p2[i][None] + s[:, None] * (q2[i] - p2[i])
            brute = np.min(np.linalg.norm(a[:, None] - b[None], axis=2))
            assert got[i] <= brute + 1e-9
            assert got[i] >= brute - 0.05


def test_every_structure_is_a_closed_outward_surface(phantom: LungPhantom) -> None:
    names = {s.name for s in phantom.structures}
    assert names == {
        "skin",
        "pleura_right",
        "pleura_left",
        "airways",
        "arteries",
        "veins",
        "ribs",
    }
    for s in phantom.structures:
        m = s.mesh
        assert m.is_watertight, s.name
        assert m.is_winding_consistent, s.name
        assert m.volume > 0, s.name  # outward normals
        assert s.role == ("boundary" if s.kind == "pleura" else "obstacle")
    # lungs and chest wall have adult dimensions (mm)
    for side in ("right", "left"):
        ext = phantom.structure(f"pleura_{side}").mesh.extents
        assert 90 < ext[0] < 160 and 130 < ext[1] < 200 and 170 < ext[2] < 280, ext
        vol_l = phantom.structure(f"pleura_{side}").mesh.volume / 1e6
        assert 1.0 < vol_l < 3.5  # litres
    skin = fcl_mesh(phantom.structure("skin").mesh)
    for side in ("right", "left"):
        lung = phantom.structure(f"pleura_{side}").mesh
        d = fcl.distance(fcl_mesh(lung), skin, fcl.DistanceRequest(), fcl.DistanceResult())
        assert d >= 15.0 - 2.5 - 0.5  # chest wall to the dermis underside


def test_trees_follow_murray_and_taper(phantom: LungPhantom) -> None:
    for name, tb in phantom.trees.items():
        assert len(tb) > 20, name
        assert tb.radius_mm.max() <= 10.0 + 1e-9
        assert tb.radius_mm.min() >= FAST["min_radius_mm"] - 1e-9
        children: dict[int, list[int]] = {}
        for i, p in enumerate(tb.parent):
            if p >= 0:
                children.setdefault(int(p), []).append(i)
                assert tb.radius_mm[i] < tb.radius_mm[p], (name, i)
                assert tb.generation[i] == tb.generation[p] + 1
                assert np.allclose(tb.start_mm[i], tb.end_mm[p])
        bifurcations = [(p, c) for p, c in children.items() if len(c) == 2]
        assert len(bifurcations) >= 5, name
        for p, (a, b) in bifurcations:
            # Murray's law: r0^3 = r1^3 + r2^3
            assert tb.radius_mm[p] ** 3 == pytest.approx(
                tb.radius_mm[a] ** 3 + tb.radius_mm[b] ** 3, rel=1e-9
            )
            # children diverge from each other and never fold back onto the parent
            dp, da, db = (
                (tb.end_mm[k] - tb.start_mm[k]) / np.linalg.norm(tb.end_mm[k] - tb.start_mm[k])
                for k in (p, a, b)
            )
            assert da @ db < 0.97
            assert da @ dp > math.cos(math.radians(100)) and db @ dp > math.cos(math.radians(100))
        assert all(len(c) <= 2 for c in children.values())


def test_intrapulmonary_trees_stay_inside_the_pleura(phantom: LungPhantom) -> None:
    """Tube surfaces of lung branches lie inside their lung; only the roots (mediastinal part
    and hilar stem) leave it."""
    rng = np.random.default_rng(0)
    for tb in phantom.trees.values():
        for side in ("right", "left"):
            rows = [i for i, r in enumerate(tb.region) if r == side]
            assert rows, (tb.name, side)
            pts = []
            for i in rows:
                d = tb.end_mm[i] - tb.start_mm[i]
                d /= np.linalg.norm(d)
                w = np.cross(d, rng.normal(size=(3, 3)))
                w /= np.linalg.norm(w, axis=1)[:, None]
                t = rng.uniform(0.2, 1.0, size=3)[:, None]
                axis = tb.start_mm[i] + t * (tb.end_mm[i] - tb.start_mm[i])
                pts.append(axis + tb.radius_mm[i] * w)
            pts_a = np.concatenate(pts)
            lung = phantom.structure(f"pleura_{side}").mesh
            assert (winding_number(lung, pts_a) > 0.5).all(), (tb.name, side)
    # every mesh vertex outside both lungs belongs to a mediastinal root
    lungs = [phantom.structure(f"pleura_{s}").mesh for s in ("right", "left")]
    for tb in phantom.trees.values():
        mesh = phantom.structure(tb.name).mesh
        v = np.asarray(mesh.vertices)
        outside = (winding_number(lungs[0], v) < 0.5) & (winding_number(lungs[1], v) < 0.5)
        med = [i for i, r in enumerate(tb.region) if r in ("mediastinum", "hilum")]
        for p in v[outside]:
            dist = segment_segment_distance(p, p, tb.start_mm[med], tb.end_mm[med])
            # within a mediastinal tube or its bifurcation hull (<= 2.5 radii from the axis)
            assert (dist <= 2.5 * tb.radius_mm[med] + 1.0).any(), (tb.name, p)


def test_vessels_never_touch_airways(phantom: LungPhantom) -> None:
    airways = phantom.structure("airways").mesh
    arteries = phantom.structure("arteries").mesh
    veins = phantom.structure("veins").mesh
    assert not meshes_collide(arteries, airways)
    assert not meshes_collide(veins, airways)
    assert not meshes_collide(veins, arteries)
    # and no vessel lies wholly inside an airway (sample points of the vessel surfaces)
    for vessel in (arteries, veins):
        pts, _ = trimesh.sample.sample_surface(vessel, 400, seed=1)
        assert (np.abs(winding_number(airways, np.asarray(pts))) < 0.5).all()


def test_tumour_is_deep_in_the_lung_and_clear_of_vessels(phantom: LungPhantom) -> None:
    t = phantom.tumour
    pleura = phantom.structure(phantom.target_pleura).mesh
    assert winding_number(pleura, t.centre_mm[None])[0] > 0.5
    depth = surface_distance(fcl_mesh(pleura), t.centre_mm)
    assert depth == pytest.approx(t.pleura_depth_mm, abs=0.05)
    assert depth >= 25.0 + t.radius_mm * 0.5 - 0.5
    assert 5.0 <= t.radius_mm <= 15.0
    for name in ("arteries", "veins", "airways"):
        clearance = sphere_distance(
            fcl_mesh(phantom.structure(name).mesh), t.centre_mm, t.radius_mm
        )
        assert clearance >= 2.0, name
        assert abs(winding_number(phantom.structure(name).mesh, t.centre_mm[None])[0]) < 0.5


def test_percutaneous_sites_on_the_skin_between_ribs(phantom: LungPhantom) -> None:
    sites = phantom.percutaneous_sites
    assert len(sites) >= 3
    skin = fcl_mesh(phantom.structure("skin").mesh)
    pleura_m = phantom.structure(phantom.target_pleura).mesh
    pleura = fcl_mesh(pleura_m)
    ribs = fcl_mesh(phantom.structure("ribs").mesh)
    tc = phantom.tumour.centre_mm
    for s in sites[:10]:
        assert surface_distance(skin, s.skin_point_mm) < 1e-3
        assert surface_distance(pleura, s.pleura_point_mm) < 1e-3
        to_t = tc - s.skin_point_mm
        assert np.allclose(s.direction, to_t / np.linalg.norm(to_t), atol=1e-9)
        depth = float(np.linalg.norm(s.pleura_point_mm - s.skin_point_mm))
        assert depth == pytest.approx(s.chest_wall_depth_mm, abs=1e-6)
        assert 12.0 <= depth <= 80.0
        # the straight chest-wall segment keeps the needle's clearance from every rib
        mid = 0.5 * (s.skin_point_mm + s.pleura_point_mm)
        axis = s.pleura_point_mm - s.skin_point_mm
        z = axis / np.linalg.norm(axis)
        u = np.cross(z, [0.0, 0.0, 1.0] if abs(z[2]) < 0.9 else [1.0, 0.0, 0.0])
        u /= np.linalg.norm(u)
        rot = np.stack([u, np.cross(z, u), z], axis=1)
        cap = fcl.CollisionObject(
            fcl.Capsule(1.5, float(np.linalg.norm(axis))), fcl.Transform(rot, mid)
        )
        assert fcl.distance(cap, ribs, fcl.DistanceRequest(), fcl.DistanceResult()) > 0.0
        # the pleura point is where the line enters the lung: just beyond it is inside
        inside = s.pleura_point_mm + 1.0 * s.direction
        outside = s.pleura_point_mm - 1.0 * s.direction
        w = winding_number(pleura_m, np.array([inside, outside]))
        assert w[0] > 0.5 and w[1] < 0.5


def test_transbronchial_poses_on_the_airway_wall(phantom: LungPhantom) -> None:
    poses = phantom.transbronchial_poses
    assert len(poses) >= 1
    airways_m = phantom.structure("airways").mesh
    airways = fcl_mesh(airways_m)
    pleura_m = phantom.structure(phantom.target_pleura).mesh
    pleura = fcl_mesh(pleura_m)
    vessels = [fcl_mesh(phantom.structure(n).mesh) for n in ("arteries", "veins")]
    tc = phantom.tumour.centre_mm
    lo_d, hi_d = TRANSBRONCHIAL_DEPTH_MM
    lo_a, hi_a = TRANSBRONCHIAL_ANGLE_DEG
    for q in poses[:10]:
        p = q.position_mm
        assert surface_distance(airways, p) < 1e-3  # on the airway wall
        depth = surface_distance(pleura, p)
        assert lo_d <= depth <= hi_d
        assert depth == pytest.approx(q.pleura_depth_mm, abs=0.01)
        line = (tc - p) / np.linalg.norm(tc - p)
        angle = math.degrees(math.acos(float(np.clip(q.direction @ line, -1, 1))))
        assert lo_a <= angle <= hi_a
        assert angle == pytest.approx(q.angle_to_target_deg, abs=1e-6)
        probe = np.array([p + 1.0 * q.direction, p - 0.5 * q.wall_normal])
        w = winding_number(airways_m, probe)
        assert w[0] < 0.5 < w[1]  # the needle leaves the airway, the lumen is behind it
        assert winding_number(pleura_m, p[None])[0] > 0.5
        for v in vessels:
            assert surface_distance(v, p) >= 1.5  # vessels are never exempt
