"""Display-only mesh simplification (services.display): budget, fidelity, STL encoding."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import trimesh

from services.display import binary_stl, simplify_for_display


def load_stl(data: bytes) -> trimesh.Trimesh:
    mesh = trimesh.load(io.BytesIO(data), file_type="stl")
    assert isinstance(mesh, trimesh.Trimesh)
    return mesh


@pytest.mark.parametrize("budget", [200, 2_000, 20_000])
def test_simplified_sphere_stays_on_the_surface_within_one_cell(budget: int) -> None:
    radius = 20.0
    sphere = trimesh.creation.icosphere(subdivisions=6, radius=radius)  # 81,920 triangles
    centre = np.array([5.0, -3.0, 40.0])
    dm = simplify_for_display(np.asarray(sphere.vertices) + centre, sphere.faces, budget)
    assert dm.decimated and dm.original_triangle_count == len(sphere.faces)
    assert 0.25 * budget < dm.triangle_count <= budget
    # Each vertex is the mean of vertices in one cell: within a cell diagonal of the surface.
    r = np.linalg.norm(dm.vertices_mm - centre, axis=1)
    assert np.all(np.abs(r - radius) <= dm.cell_mm * math.sqrt(3))
    assert dm.faces.min() >= 0 and dm.faces.max() < len(dm.vertices_mm)
    tri = dm.vertices_mm[dm.faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    assert np.all(area > 0)
    # The silhouette survives: total area within 15% of the sphere's.
    assert area.sum() == pytest.approx(4 * math.pi * radius**2, rel=0.15)


def test_small_mesh_is_returned_unchanged() -> None:
    box = trimesh.creation.box(extents=[1, 2, 3])
    dm = simplify_for_display(box.vertices, box.faces, 1000)
    assert not dm.decimated
    assert np.array_equal(dm.faces, box.faces) and np.array_equal(dm.vertices_mm, box.vertices)


def test_binary_stl_round_trip() -> None:
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=3.0)
    data = binary_stl(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    assert len(data) == 84 + 50 * len(mesh.faces)
    assert not data.startswith(b"solid")  # would be mistaken for ASCII STL
    back = load_stl(data)
    assert len(back.faces) == len(mesh.faces)
    assert np.allclose(np.sort(back.vertices, axis=0), np.sort(mesh.vertices, axis=0), atol=1e-5)
    assert back.is_watertight and back.volume == pytest.approx(mesh.volume, rel=1e-5)


def test_budget_must_be_positive() -> None:
    with pytest.raises(ValueError):
        simplify_for_display(np.zeros((3, 3)), np.array([[0, 1, 2]]), 0)
