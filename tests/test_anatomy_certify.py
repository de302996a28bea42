"""Exact certification against closed forms, exemption rules and the boundary rule."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from services.anatomy.certify import Certifier, certify_path
from services.anatomy.ingest import Anatomy, Structure, load_mesh
from services.anatomy.kernels import segments_mesh_distances


def structure(mesh: trimesh.Trimesh, name: str, role: str = "obstacle") -> Structure:
    data = mesh.export(file_type="stl")
    return load_mesh(data, f"{name}.stl", role=role, structure=name, max_triangles=10**6)  # type: ignore[arg-type]


def line(a: list[float], b: list[float], step: float = 0.5) -> np.ndarray:
    a_, b_ = np.asarray(a, float), np.asarray(b, float)
    n = max(1, math.ceil(np.linalg.norm(b_ - a_) / step))
    return a_ + np.linspace(0.0, 1.0, n + 1)[:, None] * (b_ - a_)


BOX = trimesh.creation.box(bounds=[[0, 0, 0], [10, 10, 10]])


@pytest.fixture(scope="module")
def box_certifier() -> Certifier:
    return Certifier(Anatomy.from_structures([structure(BOX, "box")]))


@pytest.mark.parametrize("gap", [0.9, 1.6, 3.0, 7.25])
def test_line_parallel_to_box_face(box_certifier: Certifier, gap: float) -> None:
    pts = line([-5, 5, 10 + gap], [15, 5, 10 + gap])
    r = box_certifier.certify(pts, needle_outer_diameter_mm=1.0, required_clearance_mm=1.0)
    (c,) = r.clearances
    assert c.name == "box"
    assert c.min_clearance_mm == pytest.approx(gap - 0.5, abs=2e-5)
    assert c.min_clearance_mm <= gap - 0.5  # never optimistic
    assert r.ok == (gap - 0.5 >= 1.0)
    assert r.nearest_structure == "box"
    if not r.ok:
        assert "clearance to box" in r.reasons[0]


def test_segment_along_face_normal_is_exact(box_certifier: Certifier) -> None:
    # regression: fcl's GJK is wrong for zero-radius capsules aligned with a face normal
    pts = line([-8.0, 5.0, 5.0], [-30.0, 5.0, 5.0])
    r = box_certifier.certify(pts, needle_outer_diameter_mm=1.0, required_clearance_mm=1.0)
    assert r.clearances[0].min_clearance_mm == pytest.approx(8.0 - 0.5, abs=2e-5)
    assert r.clearances[0].at_arc_length_mm == pytest.approx(0.0, abs=1e-6)


def test_path_through_box_fails_with_negative_clearance(box_certifier: Certifier) -> None:
    pts = line([-5, 5, 5], [15, 5, 5])
    r = box_certifier.certify(pts, needle_outer_diameter_mm=1.0, required_clearance_mm=1.0)
    assert not r.ok
    c = r.clearances[0]
    assert c.min_clearance_mm <= -5.0 + 1e-6  # centreline 5 mm deep at the centre
    assert 5.0 <= c.at_arc_length_mm <= 15.0


def test_start_deep_inside_closed_obstacle_is_detected(box_certifier: Certifier) -> None:
    # a path that never touches the surface but lies wholly inside
    pts = line([4, 5, 5], [6, 5, 5])
    r = box_certifier.certify(pts, needle_outer_diameter_mm=1.0, required_clearance_mm=0.0)
    assert not r.ok
    assert r.clearances[0].min_clearance_mm == pytest.approx(-(5.0 + 0.5), abs=1e-6)


def test_random_polylines_match_brute_force() -> None:
    ball = trimesh.creation.icosphere(subdivisions=3, radius=8.0)
    anatomy = Anatomy.from_structures([structure(ball, "ball")])
    cert = Certifier(anatomy)
    part = anatomy.parts()[0]
    rng = np.random.default_rng(0)
    for _ in range(6):
        a = rng.uniform(-20, 20, 3)
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        pts = line(list(a), list(a + 25 * d), 0.45)
        seg = segments_mesh_distances(part.triangles, pts)
        if seg.min() < 0.3:  # brute force is unsigned: keep paths outside the ball
            continue
        r = cert.certify(pts, needle_outer_diameter_mm=0.4, required_clearance_mm=0.0)
        assert r.clearances[0].min_clearance_mm == pytest.approx(seg.min() - 0.2, abs=2e-5)


def test_analytic_spheres_closed_form_and_location() -> None:
    centres = np.array([[0.0, 12.0, 0.0], [30.0, -20.0, 0.0]])
    radii = np.array([4.0, 2.0])
    pts = line([-20, 0, 0], [40, 0, 0])
    r = certify_path(
        pts,
        needle_outer_diameter_mm=1.0,
        required_clearance_mm=1.0,
        sphere_centres_mm=centres,
        sphere_radii_mm=radii,
    )
    s0, s1 = r.clearances
    assert s0.name == "sphere[0]" and s0.kind == "sphere"
    assert s0.min_clearance_mm == pytest.approx(12 - 4 - 0.5)
    assert s0.at_arc_length_mm == pytest.approx(20.0)
    assert s1.min_clearance_mm == pytest.approx(20 - 2 - 0.5)
    assert r.nearest_structure == "sphere[0]"
    assert r.ok


def test_entry_structure_exemption() -> None:
    # airway wall: a closed tube-like box the needle starts inside and leaves within 3 mm;
    # a vessel runs alongside
    airway = trimesh.creation.box(bounds=[[-3, -3, -20], [3, 3, 20]])
    vessel = trimesh.creation.box(bounds=[[-3, 6, -20], [3, 9, 20]])
    anatomy = Anatomy.from_structures([structure(airway, "airway"), structure(vessel, "vessel")])
    cert = Certifier(anatomy)
    pts = line([0, 0, 0], [-40, 0, 0])  # exits the airway at 3 mm, away from the vessel
    kwargs = {"needle_outer_diameter_mm": 1.0, "required_clearance_mm": 1.0}
    ok = cert.certify(pts, entry_structure="airway", exemption_length_mm=5.0, **kwargs)
    assert ok.ok, ok.reasons
    air = next(c for c in ok.clearances if c.name == "airway")
    assert air.exempt
    assert air.min_clearance_mm < 0  # starts inside: reported over the whole path
    assert air.after_exemption_mm == pytest.approx(2.0 - 0.5, abs=2e-5)  # at 5 mm: 2 mm out
    assert ok.nearest_structure == "airway"
    # a shorter exemption ends while the needle is still in the wall
    short = cert.certify(pts, entry_structure="airway", exemption_length_mm=2.0, **kwargs)
    assert not short.ok and "airway after the exemption" in short.reasons[0]
    # exemption 0 / no entry structure: the start itself is refused
    none = cert.certify(pts, entry_structure="airway", exemption_length_mm=0.0, **kwargs)
    assert not none.ok
    assert not cert.certify(pts, **kwargs).ok
    # the vessel is never exempt, even inside the exemption length
    toward_vessel = (
        line([0, 0, 0], [0, 5.2, 0]).tolist() + line([0, 5.2, 0], [-40, 5.2, 0])[1:].tolist()
    )
    bad = cert.certify(
        np.array(toward_vessel), entry_structure="airway", exemption_length_mm=10.0, **kwargs
    )
    assert not bad.ok
    assert any("clearance to vessel" in reason for reason in bad.reasons)
    with pytest.raises(ValueError, match="not in the anatomy"):
        cert.certify(pts, entry_structure="bronchi", **kwargs)


def test_boundary_rule_applies_after_the_exemption() -> None:
    pleura = trimesh.creation.box(bounds=[[-30, -30, -30], [30, 30, 30]])
    ball = trimesh.creation.icosphere(subdivisions=2, radius=3.0)
    ball.apply_translation([0, 15, 0])
    skin = trimesh.creation.box(bounds=[[-45, -45, -45], [-31, 45, 45]])
    anatomy = Anatomy.from_structures(
        [structure(pleura, "pleura", "boundary"), structure(ball, "ball"), structure(skin, "skin")]
    )
    cert = Certifier(anatomy)
    kwargs = {"needle_outer_diameter_mm": 1.0, "required_clearance_mm": 1.0}
    inside = cert.certify(line([-20, 0, 0], [20, 0, 0]), **kwargs)
    assert inside.ok, inside.reasons
    assert inside.boundary is not None and inside.boundary.inside
    assert inside.boundary.min_depth_mm == pytest.approx(10 - 0.5, abs=2e-5)
    leaving = cert.certify(line([-20, 0, 0], [35, 0, 0]), **kwargs)
    assert not leaving.ok
    assert leaving.boundary is not None and not leaving.boundary.inside
    assert any("leaves the boundary" in reason for reason in leaving.reasons)
    # percutaneous: start in the chest wall (skin), cross the pleura within the exemption
    entry = line([-33, 0, 0], [0, 0, 0])
    perc = cert.certify(entry, entry_structure="skin", exemption_length_mm=5.0, **kwargs)
    assert perc.ok, perc.reasons
    late = cert.certify(entry, entry_structure="skin", exemption_length_mm=1.0, **kwargs)
    assert not late.ok


def test_labelled_parts_reported_by_name() -> None:
    a = trimesh.creation.box(bounds=[[0, 10, 0], [4, 14, 4]])
    b = trimesh.creation.box(bounds=[[20, 3, 0], [24, 7, 4]])
    tris = np.concatenate([a.vertices[a.faces], b.vertices[b.faces]]).astype("<f4")
    rec = np.zeros(24, dtype=np.dtype([("n", "<f4", (3,)), ("v", "<f4", (3, 3)), ("a", "<u2")]))
    rec["v"] = tris
    rec["a"] = [1] * 12 + [2] * 12
    data = b"labelled".ljust(80) + np.uint32(24).tobytes() + rec.tobytes()
    s = load_mesh(
        data, "v.stl", role="obstacle", structure="vessels", max_triangles=99,
        label_names={1: "artery", 2: "vein"},
    )  # fmt: skip
    r = certify_path(
        line([-5, 2, 2], [30, 2, 2]),
        needle_outer_diameter_mm=1.0,
        required_clearance_mm=0.4,
        anatomy=Anatomy.from_structures([s]),
    )
    names = {c.name: c for c in r.clearances}
    assert set(names) == {"artery", "vein"}
    assert names["artery"].min_clearance_mm == pytest.approx(8 - 0.5, abs=2e-5)
    assert names["vein"].min_clearance_mm == pytest.approx(1 - 0.5, abs=2e-5)
    assert names["vein"].structure == "vessels"
    assert r.nearest_structure == "vein" and r.ok


def test_input_checks(box_certifier: Certifier) -> None:
    coarse = line([-5, 5, 14], [15, 5, 14], step=2.0)
    r = box_certifier.certify(coarse, needle_outer_diameter_mm=1.0, required_clearance_mm=1.0)
    assert not r.ok and "too coarse" in r.reasons[0]
    with pytest.raises(ValueError, match="NaN"):
        box_certifier.certify(
            np.array([[0, 0, 20.0], [np.nan, 0, 20]]),
            needle_outer_diameter_mm=1,
            required_clearance_mm=1,
        )
    with pytest.raises(ValueError):
        box_certifier.certify(np.zeros((1, 3)), needle_outer_diameter_mm=1, required_clearance_mm=1)
    with pytest.raises(ValueError, match="diameter"):
        box_certifier.certify(coarse, needle_outer_diameter_mm=0.0, required_clearance_mm=1)
    with pytest.raises(ValueError):
        Certifier(sphere_centres_mm=np.zeros((1, 3)))
