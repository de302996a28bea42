"""Ribs: elliptical tubes swept through the chest wall between the skin and the pleura."""

from __future__ import annotations

import math

import numpy as np
import trimesh

from services.anatomy.phantom.constants import Side
from services.anatomy.phantom.geometry import FloatArray, ray_exit, unit
from services.anatomy.phantom.shapes import LungShape, Torso

# ---------------------------------------------------------------- ribs


def _sweep_tube(
    path: FloatArray, half_radial: float, half_vertical: float, sides: int
) -> trimesh.Trimesh:
    """Closed elliptical tube along a polyline (flat end caps); normal axis kept near +z."""
    n_pts = len(path)
    tang = np.gradient(path, axis=0)
    tang /= np.linalg.norm(tang, axis=1)[:, None]
    up = np.array([0.0, 0.0, 1.0])
    phi = 2.0 * math.pi * np.arange(sides) / sides
    # circumscribe the ellipse: scale so the polygon contains it
    scale = 1.0 / math.cos(math.pi / sides)
    rings = []
    for i in range(n_pts):
        vert = up - float(up @ tang[i]) * tang[i]
        vert = unit(vert)
        radial = np.cross(vert, tang[i])
        rings.append(
            path[i][None, :]
            + scale
            * (
                half_radial * np.cos(phi)[:, None] * radial[None, :]
                + half_vertical * np.sin(phi)[:, None] * vert[None, :]
            )
        )
    verts = np.concatenate([*rings, path[:1], path[-1:]])
    faces = []
    k = np.arange(sides)
    k1 = (k + 1) % sides
    for i in range(n_pts - 1):
        a = i * sides + k
        a1 = i * sides + k1
        c = (i + 1) * sides + k
        c1 = (i + 1) * sides + k1
        faces.append(np.stack([a, a1, c], axis=1))
        faces.append(np.stack([a1, c1, c], axis=1))
    s0 = n_pts * sides
    faces.append(np.stack([k1, k, np.full(sides, s0)], axis=1))
    last = (n_pts - 1) * sides
    faces.append(np.stack([last + k, last + k1, np.full(sides, s0 + 1)], axis=1))
    mesh = trimesh.Trimesh(verts, np.concatenate(faces), process=False)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def build_ribs(
    torso: Torso, lungs: dict[Side, LungShape], detail: float, rng: np.random.Generator
) -> trimesh.Trimesh:
    """Ten elliptical ribs a side, in the chest wall midway between pleura and skin."""
    sides = int(np.clip(round(8 * detail), 6, 16))
    n_path = int(np.clip(round(28 * detail), 12, 60))
    parts = []
    z_top = 95.0 + float(rng.uniform(-4.0, 4.0))
    spacing = 25.0 + float(rng.uniform(-1.5, 1.5))
    half_r, half_v = 3.5, 6.0
    for lung in lungs.values():
        s = lung.lateral_sign
        for k in range(10):
            z_post = z_top - spacing * k
            phis = np.linspace(0.35, 2.55, n_path)
            pts = []
            for t, phi in enumerate(phis):
                z = z_post - 42.0 * (t / (n_path - 1)) ** 1.3
                w = np.array([s * math.sin(phi), math.cos(phi), 0.0])
                axis_pt = np.array([0.0, torso.y0, z])
                r_skin = ray_exit(torso.f, axis_pt, w, 400.0)
                if r_skin is None:
                    raise RuntimeError("rib ray misses the torso")
                r_lung = ray_exit(lung.f, axis_pt, w, r_skin)
                if r_lung is None:
                    r_mid = r_skin - 15.0
                else:
                    r_mid = max(
                        r_lung + half_r + 3.5, min(r_skin - half_r - 4.0, 0.5 * (r_lung + r_skin))
                    )
                pts.append(axis_pt + r_mid * w)
            parts.append(_sweep_tube(np.array(pts), half_r, half_v, sides))
    merged = trimesh.util.concatenate(parts)
    assert isinstance(merged, trimesh.Trimesh)
    return merged
