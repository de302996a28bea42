"""Arc geometry against closed forms (docs/science.md, "The ALG: backward RG-RRT")."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.planning.arcs import (
    arc_frame_at,
    arc_point_distance_py,
    arc_to_point_py,
    end_tangent_of_chord,
    is_reachable,
    sample_arc,
)
from services.planning.geometry import Segment, bevel_commands, dense_points, segment_end
from services.planning.verify import sphere_arc_distances
from tests.test_planning_support import arc_state


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def test_circle_through_point_has_the_closed_form_curvature_and_length() -> None:
    # point on a circle of radius R tangent to +z at the origin, after turning theta
    R, theta = 80.0, 0.7
    x = np.array([R * (1 - math.cos(theta)), 0.0, R * math.sin(theta)])
    arc = arc_to_point_py(np.zeros(3), np.array([0.0, 0.0, 1.0]), x)
    assert arc.curvature_per_mm == pytest.approx(1.0 / R, rel=1e-12)
    assert arc.length_mm == pytest.approx(R * theta, rel=1e-12)
    assert arc.phi_rad == pytest.approx(theta / 2, rel=1e-12)  # chord angle = half the turn
    np.testing.assert_allclose(arc.bend_direction, [1.0, 0.0, 0.0], atol=1e-15)
    d = np.linalg.norm(x)
    assert arc.curvature_per_mm == pytest.approx(2 * math.sin(arc.phi_rad) / d, rel=1e-12)
    assert arc.length_mm == pytest.approx(2 * arc.phi_rad / arc.curvature_per_mm, rel=1e-12)


def test_random_arcs_end_at_the_point_with_the_reflected_tangent() -> None:
    rng = np.random.default_rng(3)
    for _ in range(200):
        p = rng.uniform(-50, 50, 3)
        t = _unit(rng.normal(size=3))
        x = p + rng.uniform(0.5, 120) * _unit(t + rng.normal(size=3) * rng.uniform(0, 2))
        arc = arc_to_point_py(p, t, x)
        if not arc.phi_rad < math.pi / 2:
            continue
        q, tq = np.empty(3), np.empty(3)
        arc_frame_at(p, t, arc.bend_direction, arc.curvature_per_mm, arc.length_mm, q, tq)
        np.testing.assert_allclose(q, x, atol=1e-9)
        # independent rotation formula gives the same end point
        q2, t2 = arc_state(p, t, arc.bend_direction, arc.curvature_per_mm, arc.length_mm)
        np.testing.assert_allclose(q2, x, atol=1e-9)
        np.testing.assert_allclose(tq, t2, atol=1e-9)
        d = x - p
        np.testing.assert_allclose(end_tangent_of_chord(*t, *d), tq, atol=1e-9)


def test_reachability_is_curvature_bound_and_forward_half_space() -> None:
    p = np.zeros(3)
    t = np.array([0.0, 0.0, 1.0])
    kmax = 0.02
    # on the boundary: sin(phi) = kmax d / 2
    d = 60.0
    phi = math.asin(kmax * d / 2)
    inside = arc_to_point_py(p, t, d * np.array([math.sin(phi * 0.999), 0, math.cos(phi * 0.999)]))
    outside = arc_to_point_py(p, t, d * np.array([math.sin(phi * 1.001), 0, math.cos(phi * 1.001)]))
    assert is_reachable(inside.curvature_per_mm, inside.phi_rad, kmax)
    assert not is_reachable(outside.curvature_per_mm, outside.phi_rad, kmax)
    # far away but behind (phi >= pi/2) is never reachable even with tiny curvature
    behind = arc_to_point_py(p, t, np.array([1000.0, 0.0, -1.0]))
    assert behind.curvature_per_mm < kmax
    assert not is_reachable(behind.curvature_per_mm, behind.phi_rad, kmax)
    straight = arc_to_point_py(p, t, np.array([0.0, 0.0, 7.0]))
    assert straight.curvature_per_mm == 0.0 and straight.length_mm == 7.0
    assert np.all(straight.bend_direction == 0.0)


def test_tiny_curvature_loses_no_precision() -> None:
    p = np.zeros(3)
    t = np.array([0.0, 0.0, 1.0])
    x = np.array([1e-9, 0.0, 100.0])
    arc = arc_to_point_py(p, t, x)
    assert arc.curvature_per_mm == pytest.approx(2e-9 / (100.0**2 + 1e-18), rel=1e-9)
    assert arc.length_mm == pytest.approx(100.0, rel=1e-12)
    q, tq = np.empty(3), np.empty(3)
    arc_frame_at(p, t, arc.bend_direction, arc.curvature_per_mm, arc.length_mm, q, tq)
    np.testing.assert_allclose(q, x, atol=1e-12)


def test_a_point_ahead_up_to_rounding_is_reached_straight() -> None:
    """x = p + s t computed in floating point lies off the tangent line only by rounding; the
    offset is then noise, and taking it for a bend direction gave a 'bend' nearly parallel to
    the tangent (a polished plan from a free tip heading failed certification that way)."""
    rng = np.random.default_rng(3)
    for _ in range(500):
        p = rng.uniform(-100.0, 100.0, 3)
        t = rng.normal(size=3)
        t /= np.linalg.norm(t)
        s = float(rng.uniform(1.0, 150.0))
        arc = arc_to_point_py(p, t, p + s * t)
        assert arc.curvature_per_mm == 0.0
        assert np.array_equal(arc.bend_direction, np.zeros(3))
        assert arc.length_mm == pytest.approx(s, rel=1e-12)


@pytest.mark.parametrize("k", [0.0, 1e-9, 0.004, 0.02, 0.5])
def test_point_to_arc_distance_matches_dense_sampling(k: float) -> None:
    rng = np.random.default_rng(int(k * 1e9) + 1)
    p = np.array([1.0, 2.0, 3.0])
    t = _unit(np.array([0.2, -0.3, 1.0]))
    n = _unit(np.cross(t, [1.0, 0.0, 0.0]))
    length = min(60.0, math.pi / k) if k > 0 else 60.0
    m = 12000
    pts = np.array([arc_state(p, t, n, k, s)[0] for s in np.linspace(0, length, m + 1)])
    # the rotation about a centre 1e9 mm away is itself only good to ~1e-7 mm
    ref_tol = 1e-6 if 0 < k < 1e-6 else 1e-9
    centres = p + rng.uniform(-40, 80, size=(40, 3))
    seg = Segment(p, t, n, k, length)
    closed = sphere_arc_distances(seg, centres)
    for c, dv in zip(centres, closed, strict=True):
        sampled = float(np.min(np.linalg.norm(pts - c, axis=1)))
        planner = arc_point_distance_py(p, t, n, k, length, c)
        step = length / m
        assert sampled - step - ref_tol <= planner <= sampled + ref_tol
        assert planner == pytest.approx(dv, abs=1e-9)


def test_sampling_and_dense_polyline_spacing() -> None:
    p = np.zeros(3)
    t = np.array([0.0, 0.0, 1.0])
    n = np.array([1.0, 0.0, 0.0])
    pts = sample_arc(p, t, n, 0.02, 33.3, 0.5)
    assert np.max(np.linalg.norm(np.diff(pts, axis=0), axis=1)) <= 0.5
    segs = [Segment(p, t, n, 0.02, 33.3)]
    end, tend, _ = segment_end(segs[0])
    segs.append(Segment(end, tend, np.zeros(3), 0.0, 10.01))
    dense, s = dense_points(segs, 0.5)
    gaps = np.linalg.norm(np.diff(dense, axis=0), axis=1)
    assert gaps.max() <= 0.5 and s[-1] == pytest.approx(43.31)
    np.testing.assert_allclose(dense[0], p)
    np.testing.assert_allclose(dense[-1], end + 10.01 * tend, atol=1e-12)


def test_bevel_rotation_between_two_bend_planes() -> None:
    t = np.array([0.0, 0.0, 1.0])
    first = Segment(np.zeros(3), t, np.array([1.0, 0.0, 0.0]), 0.01, 20.0)
    end, tend, nend = segment_end(first)
    # second segment bends 90 degrees about the tangent from the carried bevel (= nend)
    bend2 = np.cross(tend, nend)
    straight = Segment(end, tend, np.zeros(3), 0.0, 5.0)
    second = Segment(end + 5.0 * tend, tend, bend2, 0.015, 10.0)
    ref, changes = bevel_commands([first, straight, second])
    np.testing.assert_allclose(ref, [1.0, 0.0, 0.0], atol=1e-12)
    assert changes[0] == pytest.approx(0.0, abs=1e-12)
    assert changes[1] == 0.0
    assert changes[2] == pytest.approx(math.pi / 2, abs=1e-9)
