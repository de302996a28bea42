"""The implicit shapes the phantom is built from: the two lungs, the torso, uniform volume
sampling inside a star-shaped surface, and the skin layer.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import trimesh
from numpy.typing import NDArray

from services.anatomy.phantom.constants import Side
from services.anatomy.phantom.geometry import FloatArray, Implicit, first_crossing, smooth_max

# ---------------------------------------------------------------- anatomy shapes


@dataclass(frozen=True)
class LungShape:
    side: Side
    centre: FloatArray
    semi_lateral: float
    semi_medial: float
    semi_anterior: float
    semi_posterior: float
    semi_up: float
    semi_down: float
    medial_plane_x: float
    dome_top_z: float
    dome_height: float
    noise_k: FloatArray  # (n, 3) wave vectors (1/mm)
    noise_phase: FloatArray
    noise_amp: FloatArray

    @property
    def lateral_sign(self) -> float:
        return 1.0 if self.side == "left" else -1.0

    def f(self, p: FloatArray) -> FloatArray:
        """Implicit lung: < 0 inside (normalised units, ~1/80 mm)."""
        c = self.centre
        s = self.lateral_sign
        dx = (p[:, 0] - c[0]) * s  # > 0 lateral
        dy = p[:, 1] - c[1]
        dz = p[:, 2] - c[2]
        taper = 1.0 - 0.55 * np.clip(dz / self.semi_up, 0.0, 1.0) ** 2
        ax = np.where(dx > 0, self.semi_lateral, self.semi_medial) * taper
        by = np.where(dy > 0, self.semi_posterior, self.semi_anterior) * taper
        cz = np.where(dz > 0, self.semi_up, self.semi_down)
        ell = np.sqrt((dx / ax) ** 2 + (dy / by) ** 2 + (dz / cz) ** 2) - 1.0
        noise = (self.noise_amp[None, :] * np.sin(p @ self.noise_k.T + self.noise_phase)).sum(1)
        # Diaphragm dome, lower at the back (posterior costophrenic recess).
        rx = dx / (self.semi_lateral + self.semi_medial)
        ry = dy / (self.semi_anterior + self.semi_posterior)
        z_dome = self.dome_top_z - self.dome_height * (4.0 * rx**2 + 4.0 * ry**2)
        z_dome = z_dome - 25.0 * np.clip(dy / self.semi_posterior, 0.0, 1.0) ** 2
        dome = (z_dome - p[:, 2]) / 80.0
        medial = s * (self.medial_plane_x - p[:, 0]) / 80.0
        heart = 1.0 - np.sqrt(
            ((p[:, 0] - 15.0) / 70.0) ** 2
            + ((p[:, 1] + 35.0) / 55.0) ** 2
            + ((p[:, 2] + 75.0) / 60.0) ** 2
        )
        out: FloatArray = smooth_max([ell + noise, dome, medial, heart * 0.8], 40.0)
        return out


def make_lung(side: Side, rng: np.random.Generator) -> LungShape:
    s = 1.0 if side == "left" else -1.0
    j = lambda: float(rng.uniform(0.95, 1.05))  # noqa: E731 - local jitter helper
    right = side == "right"
    n_waves = 6
    dirs = rng.normal(size=(n_waves, 3))
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    k = dirs * (2.0 * math.pi / rng.uniform(90.0, 160.0, size=n_waves))[:, None]
    return LungShape(
        side=side,
        centre=np.array([s * (80.0 if right else 82.0), 12.0, -20.0]),
        semi_lateral=(64.0 if right else 58.0) * j(),
        semi_medial=(60.0 if right else 56.0) * j(),
        semi_anterior=80.0 * j(),
        semi_posterior=82.0 * j(),
        semi_up=(122.0 if right else 126.0) * j(),
        semi_down=115.0 * j(),
        medial_plane_x=s * (14.0 if right else 20.0),
        dome_top_z=(-95.0 if right else -105.0) + float(rng.uniform(-6.0, 6.0)),
        dome_height=28.0 * j(),
        noise_k=k,
        noise_phase=rng.uniform(0.0, 2.0 * math.pi, size=n_waves),
        noise_amp=rng.uniform(0.004, 0.012, size=n_waves),
    )


@dataclass(frozen=True)
class Torso:
    half_width: float
    half_depth_anterior: float
    half_depth_posterior: float
    y0: float
    z_mid: float
    half_height: float

    @property
    def centre(self) -> FloatArray:
        return np.array([0.0, self.y0, self.z_mid])

    def f(self, p: FloatArray) -> FloatArray:
        dz = (p[:, 2] - self.z_mid) / self.half_height
        narrowing = 1.0 - 0.22 * np.clip(dz - 0.2, 0.0, 1.0) ** 2
        dy = p[:, 1] - self.y0
        b = np.where(dy > 0, self.half_depth_posterior, self.half_depth_anterior) * narrowing
        a = self.half_width * narrowing
        expo = 2.6
        rho = ((np.abs(p[:, 0]) / a) ** expo + (np.abs(dy) / b) ** expo) ** (1.0 / expo)
        out: FloatArray = (rho**6 + np.abs(dz) ** 6) ** (1.0 / 6.0) - 1.0
        return out


# ---------------------------------------------------------------- generation


def sample_inside(
    lung: LungShape,
    mesh_radius: Callable[[FloatArray], NDArray[np.bool_]],
    n: int,
    rng: np.random.Generator,
    keep: Callable[[FloatArray], NDArray[np.bool_]],
) -> FloatArray:
    lo = lung.centre - np.array([140.0, 110.0, 150.0])
    hi = lung.centre + np.array([140.0, 110.0, 150.0])
    out: list[FloatArray] = []
    total = 0
    for _ in range(200):
        cand = rng.uniform(lo, hi, size=(4 * n, 3))
        ok = mesh_radius(cand)
        cand = cand[ok]
        cand = cand[keep(cand)]
        out.append(cand)
        total += len(cand)
        if total >= n:
            break
    pts = np.concatenate(out)[:n]
    if len(pts) < n:
        raise RuntimeError("could not sample the lung volume")
    return pts


class RadialGrid:
    """Inside test of a star-shaped surface by its radius on a 1.5-degree direction grid.

    Tabulating the first-crossing radius once makes each query a bilinear lookup; the
    tessellation difference to the mesh is far below the tree clearances (which are checked
    against the mesh itself).
    """

    def __init__(self, f: Implicit, centre: FloatArray, t_max_mm: float) -> None:
        self.centre = centre
        self.n_theta, self.n_phi = 91, 180
        theta = np.linspace(0.0, math.pi, self.n_theta)
        phi = np.linspace(0.0, 2.0 * math.pi, self.n_phi, endpoint=False)
        tt, pp = np.meshgrid(theta, phi, indexing="ij")
        dirs = np.stack(
            [np.sin(tt) * np.cos(pp), np.sin(tt) * np.sin(pp), np.cos(tt)], axis=-1
        ).reshape(-1, 3)
        self.radius = first_crossing(f, centre, dirs, t_max_mm, step_mm=4.0).reshape(
            self.n_theta, self.n_phi
        )

    def radius_towards(self, p: FloatArray) -> tuple[FloatArray, FloatArray]:
        rel = p - self.centre
        dist = np.linalg.norm(rel, axis=1)
        cz = np.clip(rel[:, 2] / np.maximum(dist, 1e-9), -1.0, 1.0)
        th = np.arccos(cz) / math.pi * (self.n_theta - 1)
        ph = np.mod(np.arctan2(rel[:, 1], rel[:, 0]), 2.0 * math.pi) / (2.0 * math.pi) * self.n_phi
        i0 = np.clip(np.floor(th).astype(int), 0, self.n_theta - 2)
        j0 = np.floor(ph).astype(int) % self.n_phi
        j1 = (j0 + 1) % self.n_phi
        a = th - i0
        b = ph - np.floor(ph)
        r = (
            (1 - a) * (1 - b) * self.radius[i0, j0]
            + (1 - a) * b * self.radius[i0, j1]
            + a * (1 - b) * self.radius[i0 + 1, j0]
            + a * b * self.radius[i0 + 1, j1]
        )
        return dist, r

    def inside(self, p: FloatArray, margin_mm: float = 0.3) -> NDArray[np.bool_]:
        dist, r = self.radius_towards(p)
        out: NDArray[np.bool_] = dist < r - margin_mm
        return out


def skin_layer(outer: trimesh.Trimesh, thickness_mm: float) -> trimesh.Trimesh:
    """Closed shell between the body surface and a copy offset inward along the normals.

    Why a layer and not the body surface as a boundary: boundaries are unioned (stay inside
    any of them), so a body boundary would void the pleural one; as an obstacle layer the
    skin is crossed once, at the entry, inside the exemption.
    """
    normals = np.asarray(outer.vertex_normals, dtype=np.float64)
    inner = np.asarray(outer.vertices) - thickness_mm * normals
    faces = np.asarray(outer.faces, dtype=np.int64)
    n = len(outer.vertices)
    verts = np.concatenate([np.asarray(outer.vertices), inner])
    shell = trimesh.Trimesh(verts, np.concatenate([faces, faces[:, ::-1] + n]), process=False)
    return shell
