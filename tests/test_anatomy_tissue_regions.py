"""Tissue along a needle path from nested closed surfaces (services/anatomy/tissue_regions.py).

Expected crossings are closed forms: planes x = c for nested cubes (exact), and for nested
spheres the analytic sphere crossing, which the triangulated sphere must bracket: a point on
the polyhedron lies between its smallest face-plane distance and its radius from the centre.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from services.anatomy.tissue_regions import (
    PathArc,
    TissueRegion,
    arc_crossings,
    tissue_at,
    tissue_intervals,
)
from services.forcemodel import FrictionModel, SegmentPath, TissueTable, evaluate_tissues


def _cube(tissue: str, half_mm: float) -> TissueRegion:
    box = trimesh.creation.box(extents=(2 * half_mm,) * 3)
    return TissueRegion.from_mesh(tissue, box.vertices, box.faces)


def _sphere(tissue: str, radius_mm: float) -> tuple[TissueRegion, float]:
    ico = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    verts = np.asarray(ico.vertices) / np.linalg.norm(ico.vertices, axis=1)[:, None] * radius_mm
    region = TissueRegion.from_mesh(tissue, verts, ico.faces)
    tri = region.triangles
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.linalg.norm(normals, axis=1)[:, None]
    r_min = float(np.min(np.abs(np.einsum("ij,ij->i", normals, tri[:, 0]))))
    return region, r_min


def _ends(intervals: list) -> list[tuple[float, float, str]]:
    return [(iv.s_start_mm, iv.s_end_mm, iv.tissue) for iv in intervals]


def test_straight_segment_through_nested_cubes() -> None:
    regions = [_cube("lobe", 30.0), _cube("tumour", 10.0)]
    seg = PathArc((-50.0, 1.0, 2.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), 0.0, 100.0)
    got = _ends(tissue_intervals([seg], regions))
    assert [name for *_, name in got] == ["default", "lobe", "tumour", "lobe", "default"]
    np.testing.assert_allclose(
        [e for _, e, _ in got], [20.0, 40.0, 60.0, 80.0, 100.0], rtol=0, atol=1e-12
    )


def test_arc_through_nested_cubes_crosses_where_sin_ks_says() -> None:
    k = 0.004
    length = math.asin(95.0 * k) / k  # ends at x = 45
    regions = [_cube("lobe", 30.0), _cube("tumour", 10.0)]
    arc = PathArc((-50.0, 0.5, 0.3), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), k, length)
    got = _ends(tissue_intervals([arc], regions))
    # x(s) = -50 + sin(k s) / k meets the face x = c at s = asin((c + 50) k) / k.
    expected = [math.asin((c + 50.0) * k) / k for c in (-30.0, -10.0, 10.0, 30.0)]
    assert [name for *_, name in got] == ["default", "lobe", "tumour", "lobe", "default"]
    np.testing.assert_allclose([e for _, e, _ in got[:-1]], expected, rtol=0, atol=1e-10)
    assert got[-1][1] == length


def test_nested_spheres_bracket_the_analytic_crossings() -> None:
    lobe, lobe_rmin = _sphere("lobe", 30.0)
    tumour, tumour_rmin = _sphere("tumour", 10.0)
    # A straight segment off the centre by d crosses a sphere of radius r at
    # x = +-sqrt(r^2 - d^2); the polyhedron's crossing lies between the radii r_min and R.
    d = math.hypot(0.3, 0.2)
    seg = PathArc((-50.0, 0.3, 0.2), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), 0.0, 100.0)
    got = _ends(tissue_intervals([seg], [lobe, tumour]))
    assert [name for *_, name in got] == ["default", "lobe", "tumour", "lobe", "default"]
    for (_, s_end, _), (r_face, r) in zip(
        got[:-1],
        [(lobe_rmin, 30.0), (tumour_rmin, 10.0), (tumour_rmin, 10.0), (lobe_rmin, 30.0)],
        strict=True,
    ):
        x = abs(s_end - 50.0)
        assert math.sqrt(r_face**2 - d**2) - 1e-9 <= x <= math.sqrt(r**2 - d**2) + 1e-9
    # An arc from the centre: |p(s)|^2 = 2 (1 - cos k s) / k^2, so radius r at
    # s = acos(1 - r^2 k^2 / 2) / k; the crossings must give radii in [r_min, R].
    k = 0.01
    arc = PathArc((0.0, 0.0, 0.0), (0.0, 0.6, 0.8), (1.0, 0.0, 0.0), k, 40.0)
    got = _ends(tissue_intervals([arc], [lobe, tumour]))
    assert [name for *_, name in got] == ["tumour", "lobe", "default"]
    for (_, s_end, _), (r_face, r) in zip(
        got[:-1], [(tumour_rmin, 10.0), (lobe_rmin, 30.0)], strict=True
    ):
        radius = math.sqrt(2.0 * (1.0 - math.cos(k * s_end))) / k
        assert r_face - 1e-9 <= radius <= r + 1e-9
        s_sphere = math.acos(1.0 - r * r * k * k / 2.0) / k
        s_face = math.acos(1.0 - r_face * r_face * k * k / 2.0) / k
        assert s_face - 1e-9 <= s_end <= s_sphere + 1e-9


def test_chained_arcs_feed_the_tissue_aware_force_model() -> None:
    regions = [_cube("lobe", 30.0), _cube("tumour", 10.0)]
    straight = PathArc((-50.0, 0.5, 0.3), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), 0.0, 30.0)
    k = 0.004
    arc = PathArc((-20.0, 0.5, 0.3), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), k, 25.0)
    got = tissue_intervals([straight, arc], regions)
    assert _ends(got)[0] == (0.0, 20.0, "default")
    assert [iv.tissue for iv in got] == ["default", "lobe", "tumour"]
    assert got[1].s_end_mm == pytest.approx(30.0 + math.asin(10.0 * k) / k, abs=1e-10)
    lung = FrictionModel.single(120.0, 0.02, 300.0)
    table = TissueTable(
        default=lung,
        tissues={"lobe": lung, "tumour": FrictionModel.single(400.0, 0.3, 40.0)},
    )
    ev = evaluate_tissues(SegmentPath([30.0, 25.0], [0.0, k]), table, got)
    assert ev.tip_tissue == "tumour" and ev.evaluation.profile.n_mN[-1] == 400.0


def test_innermost_wins_and_bad_regions_are_refused() -> None:
    regions = [_cube("lobe", 30.0), _cube("tumour", 10.0)]
    assert tissue_at(np.zeros(3), regions) == "tumour"
    assert tissue_at(np.array([20.0, 0.0, 0.0]), regions) == "lobe"
    assert tissue_at(np.array([40.0, 0.0, 0.0]), regions) == "default"
    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
    with pytest.raises(ValueError, match="no positive volume"):
        TissueRegion.from_mesh("inverted", box.vertices, box.faces[:, ::-1])
    with pytest.raises(ValueError, match="other than 'default'"):
        TissueRegion.from_mesh("default", box.vertices, box.faces)
    with pytest.raises(ValueError, match="distinct"):
        tissue_intervals([PathArc((0, 0, 0), (1, 0, 0), (0, 1, 0), 0.0, 1.0)], regions * 2)
    seg = PathArc((-50.0, 1.0, 2.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), 0.0, 100.0)
    assert arc_crossings(seg, regions[1].triangles).size >= 2
