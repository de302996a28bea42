"""Procedural, seeded thoracic phantom for lung-biopsy planning (issues 7 and 8).

Why: the paper's lung case comes from a segmented CT we cannot ship. This module builds a
scene with the same ingredients — chest wall with ribs, a closed pleural surface per lung,
bronchial, arterial and venous trees as watertight tube meshes, a tumour deep in a lung —
so the whole pipeline (meshes -> distance grids -> planner -> certification) runs on a
realistic problem, and so the lung benchmark can be repeated on many phantoms.

Coordinates: millimetres, DICOM patient axes (LPS: +x patient left, +y posterior,
+z superior), origin on the midline at the level of the carina.

Anatomy model (deliberately simple, but physically consistent):

* Lungs: star-shaped implicit surfaces (asymmetric ellipsoid narrowed at the apex, cut by a
  diaphragm dome, a mediastinal plane and the heart), meshed by ray casting from an interior
  centre, so each pleura is a closed genus-0 surface by construction.
* Skin: rounded superelliptic torso, inflated until the chest wall is at least
  ``MIN_CHEST_WALL_MM`` thick everywhere, exported as a closed 2.5 mm layer (an obstacle the
  percutaneous needle crosses inside its entry exemption); ribs are elliptical tubes in the
  chest wall.
* Trees: trachea / pulmonary trunk / pulmonary veins start in the mediastinum and enter the
  lungs at the hilum; inside a lung each branch owns a set of points sampled in the lung and
  splits it in two along its widest cross direction (a Kitaoka-style volume-division model).
  Radii follow Murray's law (r^3 proportional to the volume served, so
  r_parent^3 = r_1^3 + r_2^3 exactly); a child starts at Murray's optimal angle
  cos(theta_1) = (r0^4 + r1^4 - r2^4) / (2 r0^2 r1^2) and leans toward the centre of the
  territory it supplies (never more than 85 degrees off its parent). The three trees grow
  together, widest territories first; a branch is placed only where it stays inside the
  pleura and clear of every branch placed so far (vessels never touch airways), and not
  below ``min_radius_mm``. All growth checks use a fixed resolution, so ``detail`` changes
  the tessellation and never the anatomy.
* Tube meshes are watertight without Boolean operations: every branch is a polygonal tube
  whose rings *circumscribe* the nominal circle (the mesh contains the nominal tube), and
  each bifurcation is the convex hull of its three rings with the ring caps removed — the
  ring planes are made supporting planes of that hull, so the hull boundary is exactly the
  three ring polygons.

The public entry points are :func:`generate_lung_phantom`, :meth:`LungPhantom.scene`,
:func:`export_phantom`.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import trimesh
from numpy.typing import NDArray
from scipy.spatial import ConvexHull, cKDTree

from services.geometry import perpendicular_frame_np

__all__ = [
    "MIN_CHEST_WALL_MM",
    "BranchTable",
    "EntryMode",
    "LungPhantom",
    "PercutaneousSite",
    "PhantomExport",
    "PhantomStructure",
    "StructureKind",
    "TransbronchialPose",
    "Tumour",
    "export_phantom",
    "generate_lung_phantom",
    "segment_segment_distance",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
Role = Literal["obstacle", "boundary"]
StructureKind = Literal["skin", "pleura", "airway", "artery", "vein", "bone"]
Side = Literal["left", "right"]
EntryMode = Literal["percutaneous", "transbronchial"]
MeshFormat = Literal["stl", "ply"]

MIN_CHEST_WALL_MM = 15.0
"""Smallest skin-to-pleura distance of a phantom (adult chest walls are 15-45 mm)."""

TRANSBRONCHIAL_DEPTH_MM = (6.0, 38.0)
"""Depth of a transbronchial insertion pose inside the pleura (public segmented cases)."""

TRANSBRONCHIAL_ANGLE_DEG = (4.0, 48.0)
"""Angle between the pose's direction and the straight line to the target (same cases)."""

SKIN_THICKNESS_MM = 2.5
"""The skin is a closed layer (outer body surface + dermis underside), an obstacle that a
percutaneous plan may cross only as its entry structure."""

TRANSBRONCHIAL_TOLERANCE_DEG = 10.0
"""Insertion-direction tolerance of a transbronchial scene: the needle leaves the
bronchoscope's working channel close to the channel's axis."""

_GROWTH_SUBDIV = 4
_PLANE_ROTATIONS_DEG = (0.0, 25.0, -25.0, 50.0, -50.0, 80.0, -80.0, 110.0, -110.0, 140.0, -140.0)
_GROWTH_PRIORITY = {"airways": 1.8, "arteries": 1.4, "veins": 1.0}
"""Weights on a branch's territory share when trees compete for room: the airways are the
scaffold (and the bronchoscope's route), the arteries run with them, the veins fill in."""
_GAP_TREE_PLEURA_MM = 1.0
_GAP_SAME_TREE_MM = 0.5
_GAP_OTHER_TREE_MM = 1.0
_GAP_TUMOUR_MM = 3.0
_CENTROID_PULL = 0.55
_MAX_BRANCH_COS = math.cos(math.radians(85.0))
_NEEDLE_CENTRELINE_CLEARANCE_MM = 1.5  # 1 mm OD needle / 2 + 1 mm clearance (docs/science.md)


# ---------------------------------------------------------------- geometry helpers


def _unit(v: FloatArray) -> FloatArray:
    n = float(np.linalg.norm(v))
    if not n > 1e-12:
        raise ValueError("zero vector")
    return v / n


def _perpendicular_frame(d: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Right-handed (u, v) with u x v = d; deterministic for a given d.

    u = unit(h x d), v = d x u with helper axis h = z (x if d is near z).
    """
    e2, e3 = perpendicular_frame_np(d, first_axis=2)
    return -e2, -e3


def _rotate(v: FloatArray, axis: FloatArray, angle_rad: float) -> FloatArray:
    """Rodrigues rotation of v about the unit axis."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return v * c + np.cross(axis, v) * s + axis * float(axis @ v) * (1.0 - c)


def segment_segment_distance(
    p1: FloatArray, q1: FloatArray, p2: FloatArray, q2: FloatArray
) -> FloatArray:
    """Distances between segment [p1, q1] and each segment [p2[i], q2[i]] (vectorised).

    Closest points of two segments by clamped parameters (the standard construction);
    degenerate (zero-length) segments are handled, so a sphere is a segment with p = q.
    """
    p2 = np.atleast_2d(p2)
    q2 = np.atleast_2d(q2)
    d1 = q1 - p1
    d2 = q2 - p2
    r = p1 - p2
    a = float(d1 @ d1)
    e = np.einsum("ij,ij->i", d2, d2)
    f = np.einsum("ij,ij->i", d2, r)
    c = r @ d1
    b = d2 @ d1
    eps = 1e-12
    s = np.zeros(len(p2))
    t = np.zeros(len(p2))
    if a <= eps:
        t = np.where(e > eps, np.clip(f / np.maximum(e, eps), 0.0, 1.0), 0.0)
    else:
        denom = a * e - b * b
        s = np.where(denom > eps, np.clip((b * f - c * e) / np.maximum(denom, eps), 0.0, 1.0), 0.0)
        t = np.where(e > eps, (b * s + f) / np.maximum(e, eps), 0.0)
        low = t < 0.0
        high = t > 1.0
        s = np.where(low, np.clip(-c / a, 0.0, 1.0), s)
        s = np.where(high, np.clip((b - c) / a, 0.0, 1.0), s)
        t = np.clip(t, 0.0, 1.0)
        point2 = e <= eps  # second segment degenerate: closest point of segment 1 to it
        s = np.where(point2, np.clip(-c / a, 0.0, 1.0), s)
        t = np.where(point2, 0.0, t)
    c1 = p1[None, :] + s[:, None] * d1[None, :]
    c2 = p2 + t[:, None] * d2
    out: FloatArray = np.linalg.norm(c1 - c2, axis=1)
    return out


def _smooth_max(values: Sequence[FloatArray], sharpness: float) -> FloatArray:
    """Log-sum-exp maximum (smooth union of 'outside' regions)."""
    stack = np.stack(values)
    m = stack.max(axis=0)
    out: FloatArray = m + np.log(np.exp((stack - m) * sharpness).sum(axis=0)) / sharpness
    return out


Implicit = Callable[[FloatArray], FloatArray]


def _first_crossing(
    f: Implicit, centre: FloatArray, dirs: FloatArray, t_max_mm: float, step_mm: float = 2.0
) -> FloatArray:
    """Distance along each ray from ``centre`` to the first point where f >= 0.

    The meshes built on these radii are star-shaped about ``centre``, so they are closed and
    never self-intersect whatever the implicit function looks like.
    """
    if not f(centre[None, :])[0] < 0.0:
        raise ValueError("ray-casting centre lies outside the shape")
    ts = np.arange(step_mm, t_max_mm + step_mm, step_mm)
    out = np.empty(len(dirs))
    for lo in range(0, len(dirs), 2048):
        chunk = dirs[lo : lo + 2048]
        pts = centre[None, None, :] + ts[None, :, None] * chunk[:, None, :]
        vals = f(pts.reshape(-1, 3)).reshape(len(chunk), len(ts))
        outside = vals >= 0.0
        if not outside.any(axis=1).all():
            raise ValueError("shape is not bounded within t_max_mm")
        k = outside.argmax(axis=1)
        a = np.where(k > 0, ts[np.maximum(k - 1, 0)], 0.0)
        b = ts[k]
        for _ in range(28):
            mid = 0.5 * (a + b)
            v = f(centre[None, :] + mid[:, None] * chunk)
            inside = v < 0.0
            a = np.where(inside, mid, a)
            b = np.where(inside, b, mid)
        out[lo : lo + len(chunk)] = 0.5 * (a + b)
    return out


def _icosphere(subdivisions: int) -> tuple[FloatArray, IntArray]:
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    verts = np.asarray(sphere.vertices, dtype=np.float64)
    verts /= np.linalg.norm(verts, axis=1)[:, None]
    return verts, np.asarray(sphere.faces, dtype=np.int64)


def _star_mesh(
    f: Implicit, centre: FloatArray, subdivisions: int, t_max_mm: float
) -> tuple[trimesh.Trimesh, FloatArray]:
    dirs, faces = _icosphere(subdivisions)
    radii = _first_crossing(f, centre, dirs, t_max_mm)
    mesh = trimesh.Trimesh(centre[None, :] + radii[:, None] * dirs, faces, process=False)
    return mesh, radii


class _SurfaceDistance:
    """Conservative (lower-bound) distance to a triangle mesh from dense surface samples.

    Every surface point lies within ``cover_mm`` of a sample, so ``kd_distance - cover_mm``
    never overestimates the true distance; used while growing trees (many small queries),
    where an exact query per candidate would be too slow.
    """

    def __init__(self, mesh: trimesh.Trimesh, spacing_mm: float = 1.2) -> None:
        tri = np.asarray(mesh.triangles, dtype=np.float64)
        edges = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2)
        m = max(1, math.ceil(float(edges.max()) / spacing_mm))
        bary = [(i / m, j / m) for i in range(m + 1) for j in range(m + 1 - i)]
        w = np.array([(1.0 - a - b, a, b) for a, b in bary])
        samples = np.einsum("kw,fwc->fkc", w, tri).reshape(-1, 3)
        self.tree = cKDTree(samples)
        self.cover_mm = float(edges.max()) / m / math.sqrt(3.0)
        # Far from a surface a nearest-sample search visits many leaves; a first pass over the
        # vertices alone (covering radius <= longest edge / sqrt(3)) settles those cheaply.
        self.coarse = cKDTree(np.asarray(mesh.vertices, dtype=np.float64))
        self.coarse_cover_mm = float(edges.max()) / math.sqrt(3.0)

    def lower_bound(self, points: FloatArray, cap_mm: float) -> FloatArray:
        """Lower bound of the distance, capped at ``cap_mm`` (keep the cap small: cost grows
        with it)."""
        points = np.atleast_2d(points)
        dc, _ = self.coarse.query(points)
        out: FloatArray = np.minimum(np.asarray(dc) - self.coarse_cover_mm, cap_mm)
        near = np.nonzero(out < cap_mm)[0]
        if len(near):
            d, _ = self.tree.query(points[near], distance_upper_bound=cap_mm + self.cover_mm)
            out[near] = np.minimum(np.asarray(d) - self.cover_mm, cap_mm)
        return out


# ---------------------------------------------------------------- anatomy shapes


@dataclass(frozen=True)
class _LungShape:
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
        out: FloatArray = _smooth_max([ell + noise, dome, medial, heart * 0.8], 40.0)
        return out


def _make_lung(side: Side, rng: np.random.Generator) -> _LungShape:
    s = 1.0 if side == "left" else -1.0
    j = lambda: float(rng.uniform(0.95, 1.05))  # noqa: E731 - local jitter helper
    right = side == "right"
    n_waves = 6
    dirs = rng.normal(size=(n_waves, 3))
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    k = dirs * (2.0 * math.pi / rng.uniform(90.0, 160.0, size=n_waves))[:, None]
    return _LungShape(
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
class _Torso:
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


# ---------------------------------------------------------------- trees


@dataclass
class _Branch:
    start: FloatArray
    end: FloatArray
    radius: float
    generation: int
    parent: int
    region: str  # "mediastinum" | "left" | "right"
    sides: int
    children: list[int] = field(default_factory=list)

    @property
    def direction(self) -> FloatArray:
        return _unit(self.end - self.start)

    @property
    def circumradius(self) -> float:
        """Radius of the mesh's ring vertices (the polygon contains the nominal circle)."""
        return self.radius / math.cos(math.pi / self.sides)

    @property
    def collision_radius(self) -> float:
        """Radius used while growing: the circumradius of the coarsest (6-sided) tube, so the
        grown tree is the same at every ``detail`` and contains every tessellation."""
        return self.radius / math.cos(math.pi / 6)


@dataclass
class _Junction:
    """Where ``parent`` ends and ``children`` start; offsets of each ring from the joint."""

    parent: int
    children: list[int]
    offset_parent: float
    offset_children: list[float]
    capsules: list[tuple[FloatArray, FloatArray, float]]
    """Capsules covering the hull: conv(ring centres) inflated by the largest ring radius."""


@dataclass(frozen=True)
class BranchTable:
    """Centrelines of one tree, one row per straight branch (for tests, viewers, analysis).

    ``parent`` is -1 at a root; ``region`` is "mediastinum" for the extrapulmonary part
    (trachea, pulmonary trunk, mediastinal veins), "hilum" for the stem that enters the lung
    through the hilum, else the lung side ("right"/"left") of an intrapulmonary branch.
    """

    name: str
    start_mm: FloatArray
    end_mm: FloatArray
    radius_mm: FloatArray
    generation: IntArray
    parent: IntArray
    region: tuple[str, ...]
    sides: IntArray

    def __len__(self) -> int:
        return len(self.radius_mm)


class _CapsuleIndex:
    """Spatial hash of capsules (segment + radius) with owner keys, for clearance queries."""

    def __init__(self, cell_mm: float = 8.0) -> None:
        self.cell = cell_mm
        self.cells: dict[tuple[int, int, int], list[int]] = {}
        self.a: list[FloatArray] = []
        self.b: list[FloatArray] = []
        self.r: list[float] = []
        self.key: list[tuple[str, int]] = []
        self.group: list[str] = []
        self.exact: list[object | None] = []

    def _cells(self, lo: FloatArray, hi: FloatArray) -> Iterable[tuple[int, int, int]]:
        i0 = np.floor(lo / self.cell).astype(int)
        i1 = np.floor(hi / self.cell).astype(int)
        for x in range(i0[0], i1[0] + 1):
            for y in range(i0[1], i1[1] + 1):
                for z in range(i0[2], i1[2] + 1):
                    yield (x, y, z)

    def add(
        self,
        a: FloatArray,
        b: FloatArray,
        r: float,
        key: tuple[str, int],
        group: str,
        exact: object | None = None,
    ) -> None:
        """Store a capsule; ``exact`` (an fcl object inside the capsule) refines near misses."""
        idx = len(self.r)
        self.exact.append(exact)
        self.a.append(a.copy())
        self.b.append(b.copy())
        self.r.append(r)
        self.key.append(key)
        self.group.append(group)
        lo = np.minimum(a, b) - r
        hi = np.maximum(a, b) + r
        for c in self._cells(lo, hi):
            self.cells.setdefault(c, []).append(idx)

    def clear_of(
        self,
        a: FloatArray,
        b: FloatArray,
        r: float,
        gap_for: Callable[[str], float],
        exclude: set[tuple[str, int]],
        max_gap: float,
        exact: object | None = None,
    ) -> bool:
        """True if the capsule keeps each stored capsule's group gap (surface to surface).

        Capsule pairs closer than the gap are re-checked exactly (fcl) when either side has
        a tighter exact shape (bifurcation hulls), so bounding capsules never over-reject.
        """
        lo = np.minimum(a, b) - r - max_gap
        hi = np.maximum(a, b) + r + max_gap
        found: set[int] = set()
        for c in self._cells(lo, hi):
            found.update(self.cells.get(c, ()))
        ids = sorted(i for i in found if self.key[i] not in exclude)
        if not ids:
            return True
        a2 = np.array([self.a[i] for i in ids])
        b2 = np.array([self.b[i] for i in ids])
        gaps = np.array([gap_for(self.group[i]) for i in ids])
        need = np.array([self.r[i] for i in ids]) + r + gaps
        close = np.nonzero(segment_segment_distance(a, b, a2, b2) < need)[0]
        if len(close) == 0:
            return True
        import fcl

        mine = exact if exact is not None else _fcl_capsule(a, b, r)
        for j in close:
            i = ids[j]
            if exact is None and self.exact[i] is None:
                return False
            other = self.exact[i] or _fcl_capsule(self.a[i], self.b[i], self.r[i])
            d = fcl.distance(mine, other, fcl.DistanceRequest(), fcl.DistanceResult())
            if d < gaps[j]:
                return False
        return True


def _fcl_capsule(a: FloatArray, b: FloatArray, radius: float) -> object:
    import fcl

    axis = b - a
    length = float(np.linalg.norm(axis))
    if length < 1e-9:
        return fcl.CollisionObject(fcl.Sphere(radius), fcl.Transform(np.eye(3), a.copy()))
    z = axis / length
    u, v = _perpendicular_frame(z)
    rot = np.stack([u, v, z], axis=1)
    return fcl.CollisionObject(fcl.Capsule(radius, length), fcl.Transform(rot, 0.5 * (a + b)))


def _fcl_convex(points: FloatArray) -> object:
    import fcl

    hull = ConvexHull(points)
    faces = np.hstack([np.full((len(hull.simplices), 1), 3), hull.simplices]).ravel()
    return fcl.CollisionObject(
        fcl.Convex(np.asarray(points, dtype=np.float64), len(hull.simplices), faces),
        fcl.Transform(),
    )


def _sides_for(radius_mm: float, detail: float) -> int:
    return int(np.clip(round(detail * (4.0 + 1.25 * radius_mm)), 6, 40))


def _murray_angles(r0: float, r1: float, r2: float) -> tuple[float, float]:
    """Murray's optimal branching angles (radians) of children r1, r2 off parent r0."""
    c1 = (r0**4 + r1**4 - r2**4) / (2.0 * r0**2 * r1**2)
    c2 = (r0**4 + r2**4 - r1**4) / (2.0 * r0**2 * r2**2)
    return math.acos(float(np.clip(c1, -1.0, 1.0))), math.acos(float(np.clip(c2, -1.0, 1.0)))


def _ring_offsets(
    joint: FloatArray,
    normals: list[FloatArray],
    radii: list[float],
    ends: list[FloatArray],
) -> list[float] | None:
    """Distances of each ring from the joint so every ring plane supports the hull.

    Ring i (outward normal n_i, circumradius R_i) must keep every other ring's points
    strictly below its plane: off_i > off_j (n_i.n_j) + R_j sin(angle_ij). Tubes leaving two
    rings must also not overlap. Returns None when no moderate offsets exist.
    """
    k = len(normals)
    off = [r * 0.8 for r in radii]
    n = np.array(normals)
    cos = np.clip(n @ n.T, -1.0, 1.0)
    sin = np.sqrt(1.0 - cos**2)
    for _ in range(200):
        changed = False
        for i in range(k):
            need = 0.0
            for jj in range(k):
                if jj != i:
                    need = max(need, off[jj] * cos[i, jj] + radii[jj] * sin[i, jj])
            need += 0.04 * radii[i] + 0.02
            if need > off[i] + 1e-9:
                off[i] = need
                changed = True
        # tube separation (surface gap >= 0.1 mm) between any two rings' tubes
        for i in range(k):
            for jj in range(i + 1, k):
                a_i = joint + off[i] * n[i]
                a_j = joint + off[jj] * n[jj]
                dist = segment_segment_distance(a_i, ends[i], a_j[None, :], ends[jj][None, :])[0]
                if dist < radii[i] + radii[jj] + 0.1:
                    off[i] *= 1.05
                    off[jj] *= 1.05
                    changed = True
        if not changed:
            break
        if max(o / r for o, r in zip(off, radii, strict=True)) > 6.0:
            return None
    else:
        return None
    return off


class _TreeBuilder:
    """Grows one named tree (airways, arteries or veins) into the shared capsule index."""

    def __init__(
        self,
        name: str,
        index: _CapsuleIndex,
        gap_for: Callable[[str], float],
        detail: float,
        min_radius_mm: float,
    ) -> None:
        self.name = name
        self.index = index
        self.gap_for = gap_for
        self.detail = detail
        self.min_radius_mm = min_radius_mm
        self.branches: list[_Branch] = []
        self.junctions: dict[int, _Junction] = {}
        self.stats: Counter[str] = Counter()
        self.continuations: dict[int, int] = {}
        """Branch id -> how many undivided continuations precede it."""
        self.pleura_obj: object | None = None
        """fcl object of the pleura the current growth stays in (exact hull checks)."""

    # -- placement

    def add_root_chain(
        self, points: Sequence[FloatArray], radii: Sequence[float], region: str = "mediastinum"
    ) -> int:
        """A mediastinal path of straight branches (capped at its first point); last id."""
        parent = -1
        for i in range(len(points) - 1):
            b = _Branch(
                start=np.asarray(points[i], dtype=float),
                end=np.asarray(points[i + 1], dtype=float),
                radius=float(radii[i]),
                generation=i if parent < 0 else self.branches[parent].generation + 1,
                parent=parent,
                region=region,
                sides=_sides_for(float(radii[i]), self.detail),
            )
            bid = self._commit(b, check=True)
            if bid < 0:
                raise RuntimeError(f"{self.name}: mediastinal root segment {i} collides")
            if parent >= 0 and not self._make_junction(parent, [bid]):
                raise RuntimeError(f"{self.name}: cannot join mediastinal segments")
            parent = bid
        return parent

    def add_branch_from(
        self, parent: int, end: FloatArray, radius: float, region: str = "mediastinum"
    ) -> _Branch:
        p = self.branches[parent]
        return _Branch(
            start=p.end.copy(),
            end=np.asarray(end, dtype=float),
            radius=radius,
            generation=p.generation + 1,
            parent=parent,
            region=region,
            sides=_sides_for(radius, self.detail),
        )

    def _capsule_ok(
        self,
        b: _Branch,
        exclude: set[tuple[str, int]],
        pleura: _SurfaceDistance | None,
        inside: Callable[[FloatArray], NDArray[np.bool_]] | None,
    ) -> bool:
        r = b.collision_radius
        if not self.index.clear_of(b.start, b.end, r, self.gap_for, exclude, 2.0):
            self.stats["capsule_collision"] += 1
            return False
        if pleura is not None and inside is not None:
            length = float(np.linalg.norm(b.end - b.start))
            n = max(2, math.ceil(length / 1.0) + 1)
            pts = b.start[None, :] + np.linspace(0.0, 1.0, n)[:, None] * (b.end - b.start)
            if not inside(pts).all():
                self.stats["capsule_outside"] += 1
                return False
            spacing = length / (n - 1)
            if pleura.lower_bound(pts, r + 3.0).min() - 0.5 * spacing < r + _GAP_TREE_PLEURA_MM:
                self.stats["capsule_pleura"] += 1
                return False
        return True

    def _commit(self, b: _Branch, check: bool) -> int:
        bid = len(self.branches)
        if check and not self._capsule_ok(b, self._exclusions(b), None, None):
            return -1
        self.branches.append(b)
        if b.parent >= 0:
            self.branches[b.parent].children.append(bid)
        self.index.add(b.start, b.end, b.collision_radius, (self.name, bid), self.name)
        return bid

    def _exclusions(self, b: _Branch) -> set[tuple[str, int]]:
        ex: set[tuple[str, int]] = set()
        if b.parent >= 0:
            ex.add((self.name, b.parent))
            ex.add((self.name + "/J", b.parent))
            gp = self.branches[b.parent].parent
            if gp >= 0:
                ex.add((self.name + "/J", gp))
            for sib in self.branches[b.parent].children:
                ex.add((self.name, sib))
        return ex

    def _junction_geometry(
        self, pid: int, children: list[_Branch]
    ) -> tuple[list[float], list[tuple[FloatArray, FloatArray, float]], FloatArray] | None:
        parent = self.branches[pid]
        joint = parent.end
        normals = [-parent.direction] + [c.direction for c in children]
        radii = [parent.collision_radius] + [c.collision_radius for c in children]
        ends = [parent.start] + [c.end for c in children]
        offs = _ring_offsets(joint, normals, radii, ends)
        if offs is None:
            return None
        # each ring must leave room on its branch (start ring .. end ring)
        p_len = float(np.linalg.norm(parent.end - parent.start))
        p_start_off = 0.0
        if parent.parent >= 0 and parent.parent in self.junctions:
            jn = self.junctions[parent.parent]
            p_start_off = jn.offset_children[jn.children.index(pid)]
        if offs[0] + p_start_off > p_len - 0.3 * parent.radius:
            return None
        for c, o in zip(children, offs[1:], strict=True):
            if o > float(np.linalg.norm(c.end - c.start)) - 1.2 * c.radius:
                return None
        # Every hull point is a convex combination of ring points, so it lies within the
        # largest ring radius of the triangle (or segment) of ring centres.
        # The exact check uses 12-gons around discs of the collision radius: they contain
        # the rings of any tessellation, so the outcome does not depend on ``detail``.
        cs = [joint + o * nrm for nrm, o in zip(normals, offs, strict=True)]
        widen = 1.0 / math.cos(math.pi / 12)
        r_max = max(radii) * widen
        ring_pts = np.concatenate(
            [
                _ring_points(c, br.direction, rad * widen, 12)
                for c, rad, br in zip(cs, radii, [parent, *children], strict=True)
            ]
        )
        if len(cs) == 2:
            return offs, [(cs[0], cs[1], r_max)], ring_pts
        e = [float(np.linalg.norm(cs[i] - cs[(i + 1) % 3])) for i in range(3)]
        area = 0.5 * float(np.linalg.norm(np.cross(cs[1] - cs[0], cs[2] - cs[0])))
        r_in = 2.0 * area / max(sum(e), 1e-9)
        return offs, [(cs[i], cs[(i + 1) % 3], r_max + r_in) for i in range(3)], ring_pts

    def _make_junction(self, parent: int, children: list[int]) -> bool:
        geo = self._junction_geometry(parent, [self.branches[c] for c in children])
        if geo is None:
            return False
        offs, caps, ring_pts = geo
        self.junctions[parent] = _Junction(parent, children, offs[0], offs[1:], caps)
        hull = _fcl_convex(ring_pts)
        for a, b, r in caps:
            self.index.add(a, b, r, (self.name + "/J", parent), self.name, exact=hull)
        return True

    # -- growth

    def _split(
        self,
        bid: int,
        owned: IntArray,
        points: FloatArray,
        r_ref: float,
        n_ref: int,
        rng: np.random.Generator,
        pleura: _SurfaceDistance,
        inside: Callable[[FloatArray], NDArray[np.bool_]],
        region: str,
    ) -> list[tuple[int, IntArray]]:
        parent = self.branches[bid]
        if len(owned) < 4:
            return []
        d = parent.direction
        joint = parent.end
        q = points[owned]
        x = q - q.mean(axis=0)
        x_perp = x - np.outer(x @ d, d)
        _, vecs = np.linalg.eigh(x_perp.T @ x_perp)
        axis = vecs[:, -1]
        axis = axis - float(axis @ d) * d
        axis = _unit(axis)
        if axis[int(np.argmax(np.abs(axis)))] < 0:
            axis = -axis
        proj = x_perp @ axis
        frac = float(rng.uniform(0.28, 0.5))
        thr = float(np.quantile(proj, frac))
        minor_mask = proj <= thr
        sets = [owned[~minor_mask], owned[minor_mask]]  # major first
        counts = [len(s) for s in sets]
        if min(counts) == 0:
            return []
        radii = [r_ref * (c / n_ref) ** (1.0 / 3.0) for c in counts]
        theta = _murray_angles(parent.radius, radii[0], radii[1])
        cents = [points[s].mean(axis=0) for s in sets]
        side = cents[0] - cents[1]
        side = side - float(side @ d) * d
        side = _unit(side) if np.linalg.norm(side) > 1e-9 else axis
        signs = (1.0, -1.0)
        viable = [r >= self.min_radius_mm and len(s) >= 2 for r, s in zip(radii, sets, strict=True)]
        if not any(viable):
            return []

        def child(i: int, psi: float, shrink: float) -> _Branch:
            s_dir = _rotate(side, d, psi)
            murray = _unit(math.cos(theta[i]) * d + signs[i] * math.sin(theta[i]) * s_dir)
            # Lean toward the centre of the region the child supplies (Kitaoka-style), so
            # branches reach their territory (e.g. an upper lobe off a descending stem).
            to_c = cents[i] - joint
            if float(np.linalg.norm(to_c)) > 1e-6:
                direction = _unit((1.0 - _CENTROID_PULL) * murray + _CENTROID_PULL * _unit(to_c))
            else:
                direction = murray
            cos_back = float(direction @ d)
            if cos_back < _MAX_BRANCH_COS:  # no branch folds back past 85 degrees
                perp = _unit(direction - cos_back * d)
                direction = _MAX_BRANCH_COS * d + math.sqrt(1.0 - _MAX_BRANCH_COS**2) * perp
            reach = float(np.linalg.norm(to_c))
            length = float(np.clip(0.5 * reach, 4.0 * radii[i], 9.0 * radii[i])) * shrink
            length = max(length, 3.0 * radii[i] + 2.0)
            return self.add_branch_from(bid, joint + length * direction, radii[i], region)

        best_single: tuple[int, _Branch] | None = None
        for psi_deg in _PLANE_ROTATIONS_DEG:
            psi = math.radians(psi_deg)
            for shrink in (1.0, 0.7, 0.5):
                cands = [child(i, psi, shrink) if viable[i] else None for i in range(2)]
                ok = []
                for i, c in enumerate(cands):
                    if c is None:
                        continue
                    ex = {(self.name, bid), (self.name + "/J", bid)}
                    if parent.parent >= 0:
                        ex.add((self.name + "/J", parent.parent))
                    if self._capsule_ok(c, ex, pleura, inside):
                        ok.append(i)
                if len(ok) == 2 and self._try_commit(bid, [cands[0], cands[1]], pleura):
                    return [(self.branches[bid].children[k], sets[k]) for k in range(2)]
                if ok and best_single is None:
                    first = cands[ok[0]]
                    assert first is not None
                    best_single = (ok[0], first)
        if best_single is not None:
            i, c = best_single
            if self._try_commit(bid, [c], pleura):
                return [(self.branches[bid].children[0], sets[i])]
        # Blocked where it would divide: a wide branch first bends toward its territory and
        # tries again further on (at most twice in a row), rather than giving it up whole.
        if self.continuations.get(bid, 0) < 2 and parent.radius >= 2.0 * self.min_radius_mm:
            to_c = q.mean(axis=0) - joint
            reach = float(np.linalg.norm(to_c))
            if reach > 1e-6:
                direction = _unit(0.5 * d + 0.5 * _unit(to_c))
                for shrink in (1.0, 0.6):
                    length = float(np.clip(0.4 * reach, 3.0 * parent.radius, 8.0 * parent.radius))
                    ext = self.add_branch_from(
                        bid, joint + shrink * length * direction, parent.radius * 0.995, region
                    )
                    ex = {(self.name, bid), (self.name + "/J", bid)}
                    if parent.parent >= 0:
                        ex.add((self.name + "/J", parent.parent))
                    if self._capsule_ok(ext, ex, pleura, inside) and self._try_commit(
                        bid, [ext], pleura
                    ):
                        cid = self.branches[bid].children[0]
                        self.continuations[cid] = self.continuations.get(bid, 0) + 1
                        self.stats["continuation"] += 1
                        return [(cid, owned)]
        return []

    def _try_commit(
        self, bid: int, children: list[_Branch | None], pleura: _SurfaceDistance
    ) -> bool:
        kids = [c for c in children if c is not None]
        parent = self.branches[bid]
        geo = self._junction_geometry(bid, kids)
        if geo is None:
            self.stats["junction_geometry"] += 1
            return False
        _, caps, ring_pts = geo
        ex = {(self.name, bid), (self.name + "/J", bid)}
        if parent.parent >= 0:
            ex.add((self.name + "/J", parent.parent))
        hull = _fcl_convex(ring_pts)
        # hull vertices inside and the hull clear of the pleura => hull inside the lung
        if pleura.lower_bound(ring_pts, 3.0).min() < _GAP_TREE_PLEURA_MM:
            self.stats["junction_pleura"] += 1
            return False
        if self.pleura_obj is not None:
            import fcl

            d = fcl.distance(hull, self.pleura_obj, fcl.DistanceRequest(), fcl.DistanceResult())
            if d < _GAP_TREE_PLEURA_MM:
                self.stats["junction_pleura"] += 1
                return False
        for a, b, r in caps:
            if not self.index.clear_of(a, b, r, self.gap_for, ex, 2.0, exact=hull):
                self.stats["junction_collision"] += 1
                return False
        # the two children's capsules were checked against the index without each other
        ids = []
        for c in kids:
            ids.append(len(self.branches))
            self.branches.append(c)
            parent.children.append(ids[-1])
            self.index.add(c.start, c.end, c.collision_radius, (self.name, ids[-1]), self.name)
        self._make_junction(bid, ids)
        return True

    # -- output

    def table(self) -> BranchTable:
        bs = self.branches
        return BranchTable(
            name=self.name,
            start_mm=np.array([b.start for b in bs]),
            end_mm=np.array([b.end for b in bs]),
            radius_mm=np.array([b.radius for b in bs]),
            generation=np.array([b.generation for b in bs], dtype=np.int64),
            parent=np.array([b.parent for b in bs], dtype=np.int64),
            region=tuple(b.region for b in bs),
            sides=np.array([b.sides for b in bs], dtype=np.int64),
        )

    def mesh(self) -> trimesh.Trimesh:
        """Watertight tube mesh: branch tubes + bifurcation hulls + end caps."""
        verts: list[FloatArray] = []
        faces: list[IntArray] = []
        count = 0

        def ring(b: _Branch, centre: FloatArray) -> IntArray:
            nonlocal count
            u, v = _perpendicular_frame(b.direction)
            phi = 2.0 * math.pi * np.arange(b.sides) / b.sides
            pts = centre[None, :] + b.circumradius * (
                np.cos(phi)[:, None] * u[None, :] + np.sin(phi)[:, None] * v[None, :]
            )
            verts.append(pts)
            ids = np.arange(count, count + b.sides, dtype=np.int64)
            count += b.sides
            return ids

        def point(p: FloatArray) -> int:
            nonlocal count
            verts.append(p[None, :])
            count += 1
            return count - 1

        start_rings: dict[int, IntArray] = {}
        end_rings: dict[int, IntArray] = {}
        for bid, b in enumerate(self.branches):
            d = b.direction
            s_off = 0.0
            if b.parent >= 0:
                jn = self.junctions[b.parent]
                s_off = jn.offset_children[jn.children.index(bid)]
            e_off = self.junctions[bid].offset_parent if bid in self.junctions else 0.0
            a = ring(b, b.start + s_off * d)
            c = ring(b, b.end - e_off * d)
            start_rings[bid], end_rings[bid] = a, c
            n = b.sides
            k = np.arange(n)
            k1 = (k + 1) % n
            faces.append(np.stack([a[k], a[k1], c[k]], axis=1))
            faces.append(np.stack([a[k1], c[k1], c[k]], axis=1))
            if b.parent < 0:
                centre = point(b.start)
                faces.append(np.stack([a[k1], a[k], np.full(n, centre)], axis=1))
            if bid not in self.junctions:
                apex = point(b.end + 0.5 * b.radius * d)
                faces.append(np.stack([c[k], c[k1], np.full(n, apex)], axis=1))
        all_verts = np.concatenate(verts)
        for pid, jn in self.junctions.items():
            rings = [end_rings[pid]] + [start_rings[c] for c in jn.children]
            faces.append(_junction_faces(all_verts, rings))
        mesh = trimesh.Trimesh(all_verts, np.concatenate(faces), process=False)
        return mesh


def _ring_points(
    centre: FloatArray, direction: FloatArray, radius: float, sides: int
) -> FloatArray:
    """Polygon ring exactly as the mesh builds it (frame from the branch direction)."""
    u, v = _perpendicular_frame(direction)
    phi = 2.0 * math.pi * np.arange(sides) / sides
    out: FloatArray = centre[None, :] + radius * (
        np.cos(phi)[:, None] * u[None, :] + np.sin(phi)[:, None] * v[None, :]
    )
    return out


@dataclass
class _GrowthJob:
    builder: _TreeBuilder
    root: int
    points: FloatArray
    pleura: _SurfaceDistance
    inside: Callable[[FloatArray], NDArray[np.bool_]]
    region: str
    pleura_obj: object


def _grow_together(jobs: list[_GrowthJob], rng: np.random.Generator) -> None:
    """Volume-division growth of all trees at once, widest branches first.

    Growing one tree to completion would let it take all the room; handing out space by
    decreasing radius lets arteries and veins claim their large hilar branches before the
    airways' small peripheral ones fill the lung (as the bundles develop together).
    """
    import heapq

    heap: list[tuple[float, int, int, int, IntArray]] = []
    seq = 0
    # priority: share of the lung a branch supplies (fair between trees of any root radius)
    lung_n = {job.region: 0 for job in jobs}
    for job in jobs:
        lung_n[job.region] = max(lung_n[job.region], len(job.points))
    weight = [_GROWTH_PRIORITY.get(job.builder.name, 1.0) for job in jobs]
    for j, job in enumerate(jobs):
        share = weight[j] * len(job.points) / lung_n[job.region]
        heapq.heappush(heap, (-share, seq, j, job.root, np.arange(len(job.points))))
        seq += 1
    refs = [(job.builder.branches[job.root].radius, len(job.points)) for job in jobs]
    while heap:
        _, _, j, bid, owned = heapq.heappop(heap)
        job = jobs[j]
        job.builder.pleura_obj = job.pleura_obj
        r_ref, n_ref = refs[j]
        placed = job.builder._split(
            bid, owned, job.points, r_ref, n_ref, rng, job.pleura, job.inside, job.region
        )
        for cid, sub in placed:
            heapq.heappush(heap, (-weight[j] * len(sub) / lung_n[job.region], seq, j, cid, sub))
            seq += 1


def _junction_faces(verts: FloatArray, rings: list[IntArray]) -> IntArray:
    """Convex hull of the rings with each ring's cap removed (see module docstring)."""
    ids = np.concatenate(rings)
    owner = np.concatenate([np.full(len(r), i) for i, r in enumerate(rings)])
    hull = ConvexHull(verts[ids])
    if len(hull.vertices) != len(ids):
        raise RuntimeError("junction ring vertex not on the hull")
    simp = hull.simplices.copy()
    keep = ~((owner[simp[:, 0]] == owner[simp[:, 1]]) & (owner[simp[:, 1]] == owner[simp[:, 2]]))
    simp = simp[keep]
    normals = hull.equations[keep, :3]
    p = verts[ids][simp]
    geo_n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    flip = np.einsum("ij,ij->i", geo_n, normals) < 0
    simp[flip] = simp[flip][:, ::-1]
    out: IntArray = ids[simp]
    # the boundary of the piece must be exactly the ring polygons
    edges = np.sort(np.concatenate([out[:, [0, 1]], out[:, [1, 2]], out[:, [2, 0]]]), axis=1)
    uniq, cnt = np.unique(edges, axis=0, return_counts=True)
    boundary = {tuple(e) for e in uniq[cnt == 1]}
    expected = set()
    for r in rings:
        for i in range(len(r)):
            e = sorted((int(r[i]), int(r[(i + 1) % len(r)])))
            expected.add((e[0], e[1]))
    if boundary != expected or (cnt > 2).any():
        raise RuntimeError("junction hull boundary is not the ring polygons")
    return out


def _skin_layer(outer: trimesh.Trimesh, thickness_mm: float) -> trimesh.Trimesh:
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
        vert = _unit(vert)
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


def _ray_exit(
    f: Implicit, origin: FloatArray, direction: FloatArray, t_max: float, step: float = 1.0
) -> float | None:
    """Largest t in (0, t_max] with f(origin + t d) < 0 (last exit), or None."""
    ts = np.arange(0.0, t_max + step, step)
    vals = f(origin[None, :] + ts[:, None] * direction[None, :])
    ins = np.nonzero(vals < 0.0)[0]
    if len(ins) == 0:
        return None
    k = int(ins[-1])
    lo = ts[k]
    hi = ts[min(k + 1, len(ts) - 1)]
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if f((origin + mid * direction)[None, :])[0] < 0.0:
            lo = mid
        else:
            hi = mid
    return float(lo)


def _ribs(
    torso: _Torso, lungs: dict[Side, _LungShape], detail: float, rng: np.random.Generator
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
                r_skin = _ray_exit(torso.f, axis_pt, w, 400.0)
                if r_skin is None:
                    raise RuntimeError("rib ray misses the torso")
                r_lung = _ray_exit(lung.f, axis_pt, w, r_skin)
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


# ---------------------------------------------------------------- public result types


@dataclass(frozen=True)
class PhantomStructure:
    """One anatomical structure: a closed mesh with its planning role and anatomical kind."""

    name: str
    role: Role
    kind: StructureKind
    mesh: trimesh.Trimesh

    @property
    def triangle_count(self) -> int:
        return len(self.mesh.faces)


@dataclass(frozen=True)
class Tumour:
    """The biopsy target: a spherical lesion."""

    centre_mm: FloatArray
    radius_mm: float
    side: Side
    pleura_depth_mm: float
    """Distance from the centre to the pleural surface."""


@dataclass(frozen=True)
class PercutaneousSite:
    """A skin entry point whose straight line to the target passes between the ribs."""

    skin_point_mm: FloatArray
    direction: FloatArray
    """Unit vector from the skin point to the tumour centre."""
    pleura_point_mm: FloatArray
    """Where that straight line crosses the pleura."""
    chest_wall_depth_mm: float
    distance_to_target_mm: float
    rib_clearance_mm: float
    """Distance from the straight chest-wall segment to the nearest rib."""
    line_clearance_mm: float
    """Distance from the straight line inside the lung to the nearest airway or vessel."""

    @property
    def straight_line_blocked(self) -> bool:
        """Does the straight insertion pass within 1 mm of a vessel or airway (or through one)?

        A 1 mm needle keeping 1 mm clearance needs 1.5 mm; below 1 mm the line is clearly
        blocked and a plan must steer around.
        """
        return self.line_clearance_mm < 1.0


@dataclass(frozen=True)
class TransbronchialPose:
    """A bronchoscope exit pose on the airway wall (docs/geometry.md, the entry structure)."""

    position_mm: FloatArray
    direction: FloatArray
    wall_normal: FloatArray
    branch: int
    """Row of the airway ``BranchTable`` whose wall carries the pose."""
    airway_radius_mm: float
    pleura_depth_mm: float
    angle_to_target_deg: float
    distance_to_target_mm: float
    line_clearance_mm: float
    """Distance from the straight line (beyond 5 mm) to the target to the nearest vessel."""


@dataclass(frozen=True)
class PhantomExport:
    """Files written by :func:`export_phantom` (paths relative to the output directory)."""

    directory: Path
    mesh_files: dict[str, str]
    scene_files: dict[str, str]
    manifest_file: str


@dataclass(frozen=True)
class LungPhantom:
    """A generated thorax: structures, centreline tables, target and insertion candidates."""

    seed: int
    detail: float
    min_radius_mm: float
    structures: tuple[PhantomStructure, ...]
    trees: dict[str, BranchTable]
    tumour: Tumour
    percutaneous_sites: tuple[PercutaneousSite, ...]
    transbronchial_poses: tuple[TransbronchialPose, ...]
    growth_stats: dict[str, dict[str, int]] = field(default_factory=dict)
    """Rejected growth proposals per tree and reason (explains sparse regions)."""

    def structure(self, name: str) -> PhantomStructure:
        for s in self.structures:
            if s.name == name:
                return s
        raise KeyError(name)

    @property
    def triangle_count(self) -> int:
        return sum(s.triangle_count for s in self.structures)

    @property
    def target_pleura(self) -> str:
        return f"pleura_{self.tumour.side}"

    def scene_structures(self, mode: EntryMode) -> list[PhantomStructure]:
        """Structures a scene of the given entry mode hands the planner."""
        names = [self.target_pleura, "airways", "arteries", "veins"]
        if mode == "percutaneous":
            names = ["skin", *names, "ribs"]
        return [self.structure(n) for n in names]

    def scene(
        self,
        mode: EntryMode,
        mesh_paths: dict[str, str],
        *,
        objective: Literal["force", "length"] = "force",
        friction_preset: str = "shear-double",
        time_limit_s: float = 10.0,
        planner_seed: int = 1,
        max_candidates: int = 6,
        roi_margin_mm: float = 40.0,
    ) -> dict[str, object]:
        """The scene (``schemas.planning.PlanningScene`` JSON) for one entry mode.

        Percutaneous: entry on the skin (``entry_structure = "skin"``, the skin layer), with
        the best site first and nearby sites with similar directions as ``candidates_mm``;
        the exemption covers the chest wall up to the pleura (the pleural boundary applies
        after it; ribs and vessels never are exempt). Transbronchial: the best airway-wall
        pose, ``entry_structure = "airways"``, 5 mm exemption, direction tolerance
        ``TRANSBRONCHIAL_TOLERANCE_DEG``. The workspace is the box
        around entries and target grown by ``roi_margin_mm``, clipped to the lung.
        """
        from schemas.forcemodel import FrictionParameters
        from schemas.planning import PlanningScene
        from services.forcemodel.presets import get_preset

        meshes = []
        for s in self.scene_structures(mode):
            if s.name not in mesh_paths:
                raise KeyError(f"no file for structure {s.name!r}")
            meshes.append({"path": mesh_paths[s.name], "role": s.role, "structure": s.name})
        if mode == "percutaneous":
            if not self.percutaneous_sites:
                raise ValueError("this phantom has no percutaneous site")
            best = self.percutaneous_sites[0]
            near = [
                s
                for s in self.percutaneous_sites[1:]
                if float(np.linalg.norm(s.skin_point_mm - best.skin_point_mm)) <= 35.0
                and float(s.direction @ best.direction) >= math.cos(math.radians(15.0))
                and s.straight_line_blocked == best.straight_line_blocked
            ][: max(0, max_candidates - 1)]
            sites = [best, *near]
            insertion: dict[str, object] = {
                "position_mm": _vec(best.skin_point_mm),
                "direction": _vec(best.direction),
                "max_angle_deg": 30.0,
                "candidates_mm": [_vec(s.skin_point_mm) for s in near],
                "entry_structure": "skin",
                "exemption_length_mm": round(
                    min(100.0, max(s.chest_wall_depth_mm for s in sites) + 5.0), 3
                ),
            }
            entry_points = [s.skin_point_mm for s in sites]
        else:
            if not self.transbronchial_poses:
                raise ValueError("this phantom has no transbronchial pose")
            pose = self.transbronchial_poses[0]
            insertion = {
                "position_mm": _vec(pose.position_mm),
                "direction": _vec(pose.direction),
                "max_angle_deg": TRANSBRONCHIAL_TOLERANCE_DEG,
                "entry_structure": "airways",
                "exemption_length_mm": 5.0,
            }
            entry_points = [pose.position_mm]
        # Region of interest: entries and target with a margin far beyond what a needle of
        # kappa_max 0.02 /mm can bow out (L^2 kappa / 8 ~ 12 mm over 100 mm), clipped to the
        # lung: a smaller box gives the planner's distance grids a finer spacing.
        pleura = self.structure(self.target_pleura).mesh
        pts = np.vstack([*entry_points, self.tumour.centre_mm])
        lo = np.maximum(pts.min(axis=0) - roi_margin_mm, pleura.bounds[0] - 2.0)
        hi = np.minimum(pts.max(axis=0) + roi_margin_mm, pleura.bounds[1] + 2.0)
        lo = np.minimum(lo, pts.min(axis=0) - 5.0)
        hi = np.maximum(hi, pts.max(axis=0) + 5.0)
        scene = {
            "workspace": {"min_mm": _vec(lo), "max_mm": _vec(hi)},
            "spheres": [],
            "target": {
                "position_mm": _vec(self.tumour.centre_mm),
                "position_tolerance_mm": 1.0,
            },
            "insertion": insertion,
            "needle": {
                "kappa_max_per_mm": 0.02,
                "outer_diameter_mm": 1.0,
                "clearance_mm": 1.0,
                "max_length_mm": 250.0,
            },
            "objective": objective,
            "friction": FrictionParameters.from_model(get_preset(friction_preset)).model_dump(
                mode="json"
            ),
            "time_limit_s": time_limit_s,
            "epsilon": 1e-4,
            "seed": planner_seed,
            "meshes": meshes,
        }
        PlanningScene.model_validate(scene)  # fail here, not in the planner
        return scene


def _vec(v: FloatArray) -> list[float]:
    return [round(float(x), 4) for x in v]


# ---------------------------------------------------------------- generation


def _sample_inside(
    lung: _LungShape,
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


class _RadialGrid:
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
        self.radius = _first_crossing(f, centre, dirs, t_max_mm, step_mm=4.0).reshape(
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


def _fcl_object(mesh: trimesh.Trimesh) -> object:
    import fcl

    bvh = fcl.BVHModel()
    bvh.beginModel(len(mesh.vertices), len(mesh.faces))
    bvh.addSubModel(
        np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int32)
    )
    bvh.endModel()
    return fcl.CollisionObject(bvh, fcl.Transform())


def _fcl_mesh_distance(a: object, b: object) -> float:
    """Exact distance between two mesh surfaces (<= 0 if they touch)."""
    import fcl

    return float(fcl.distance(a, b, fcl.DistanceRequest(), fcl.DistanceResult()))


def _fcl_segment_distance(obj: object, a: FloatArray, b: FloatArray, radius: float) -> float:
    """Exact distance from a capsule (segment a-b, radius) to a mesh surface (<= 0 if touching)."""
    import fcl

    cap = _fcl_capsule(a, b, radius)
    return float(fcl.distance(cap, obj, fcl.DistanceRequest(), fcl.DistanceResult()))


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

    # -- lungs
    lungs: dict[Side, _LungShape] = {
        "right": _make_lung("right", rng),
        "left": _make_lung("left", rng),
    }
    lung_mesh: dict[Side, trimesh.Trimesh] = {}
    inside: dict[Side, Callable[[FloatArray], NDArray[np.bool_]]] = {}
    pleura_dist: dict[Side, _SurfaceDistance] = {}
    # Growth and placement use one fixed resolution so that ``detail`` changes only the
    # exported tessellation, never the anatomy.
    lung_grow: dict[Side, trimesh.Trimesh] = {}
    for side, lung in lungs.items():
        lung_grow[side], _ = _star_mesh(lung.f, lung.centre, _GROWTH_SUBDIV, 400.0)
        lung_mesh[side] = (
            lung_grow[side]
            if subdiv == _GROWTH_SUBDIV
            else _star_mesh(lung.f, lung.centre, subdiv, 400.0)[0]
        )
        inside[side] = _RadialGrid(lung.f, lung.centre, 300.0).inside
        pleura_dist[side] = _SurfaceDistance(lung_grow[side])

    # -- skin: inflate until the chest wall is thick enough everywhere
    both = np.concatenate([m.vertices for m in lung_grow.values()])
    y0 = 0.5 * (both[:, 1].max() + both[:, 1].min())
    grow = 26.0 + float(rng.uniform(0.0, 8.0))
    for _ in range(10):
        torso = _Torso(
            half_width=float(np.abs(both[:, 0]).max()) + grow,
            half_depth_anterior=float(y0 - both[:, 1].min()) + grow,
            half_depth_posterior=float(both[:, 1].max() - y0) + grow - 4.0,
            y0=y0,
            z_mid=float(0.5 * (both[:, 2].max() + both[:, 2].min())) - 20.0,
            half_height=float(0.5 * (both[:, 2].max() - both[:, 2].min())) + 60.0,
        )
        skin_grow, _ = _star_mesh(torso.f, torso.centre, _GROWTH_SUBDIV, 600.0)
        skin_obj = _fcl_object(skin_grow)
        wall = min(_fcl_mesh_distance(_fcl_object(m), skin_obj) for m in lung_grow.values())
        if wall >= MIN_CHEST_WALL_MM + 1.0:
            break
        grow += MIN_CHEST_WALL_MM + 2.0 - wall
    else:
        raise RuntimeError("could not fit the chest wall")

    skin_mesh = (
        skin_grow
        if subdiv == _GROWTH_SUBDIV
        else _star_mesh(torso.f, torso.centre, subdiv, 600.0)[0]
    )
    skin_shell = _skin_layer(skin_mesh, SKIN_THICKNESS_MM)

    # -- mediastinal roots and hilum
    def gap_for(group: str) -> Callable[[str], float]:
        def g(other: str) -> float:
            if other == "tumour":
                return _GAP_TUMOUR_MM
            return _GAP_SAME_TREE_MM if other == group else _GAP_OTHER_TREE_MM

        return g

    index = _CapsuleIndex()
    jit = lambda scale: rng.uniform(-scale, scale, size=3)  # noqa: E731
    hilum = {
        side: np.array([lung.medial_plane_x + lung.lateral_sign * 24.0, 8.0, -28.0]) + jit(2.0)
        for side, lung in lungs.items()
    }
    r_trachea = 9.0
    right_share = 0.55
    r_main = {
        "right": r_trachea * right_share ** (1 / 3),
        "left": r_trachea * (1 - right_share) ** (1 / 3),
    }
    airways = _TreeBuilder("airways", index, gap_for("airways"), detail, min_radius_mm)
    arteries = _TreeBuilder("arteries", index, gap_for("arteries"), detail, min_radius_mm)
    veins = _TreeBuilder("veins", index, gap_for("veins"), detail, min_radius_mm)

    carina = np.array([0.0, 12.0, 0.0]) + jit(1.5)
    trachea = airways.add_root_chain([carina + np.array([0.0, -14.0, 110.0]), carina], [r_trachea])
    hilum_ends: dict[str, dict[Side, int]] = {
        "airways": {},
        "arteries": {},
        "veins_sup": {},
        "veins_inf": {},
    }
    main_ids = []
    sides: tuple[Side, Side] = ("right", "left")
    for side in sides:
        b = airways.add_branch_from(trachea, hilum[side], r_main[side])
        main_ids.append(airways._commit(b, check=False))
    if not airways._make_junction(trachea, main_ids):
        raise RuntimeError("carina junction failed")
    for side, bid in zip(sides, main_ids, strict=True):
        lat = np.array([lungs[side].lateral_sign, 0.0, 0.0])
        b = airways.add_branch_from(
            bid,
            hilum[side] + 30.0 * _unit(lat + np.array([0, 0.1, -0.25])),
            r_main[side] * 0.999,
            "hilum",
        )
        nid = airways._commit(b, check=False)
        if not airways._make_junction(bid, [nid]):
            raise RuntimeError("hilum junction failed")
        hilum_ends["airways"][side] = nid

    r_trunk = 10.0
    trunk = arteries.add_root_chain(
        [np.array([8.0, -62.0, -58.0]) + jit(2.0), np.array([6.0, -38.0, -24.0]) + jit(1.0)],
        [r_trunk],
    )
    kids = []
    for side in sides:
        s = lungs[side].lateral_sign
        r = r_trunk * (right_share if side == "right" else 1 - right_share) ** (1 / 3)
        mid = np.array([s * 28.0, -28.0, -36.0 if side == "right" else -16.0])
        b = arteries.add_branch_from(trunk, mid, r)
        kids.append(arteries._commit(b, check=True))
    if min(kids) < 0 or not arteries._make_junction(trunk, kids):
        raise RuntimeError("pulmonary trunk bifurcation failed")
    for side, bid in zip(sides, kids, strict=True):
        s = lungs[side].lateral_sign
        tip = hilum[side] + np.array([s * 38.0, -10.0, 10.0]) + jit(1.5)
        b = arteries.add_branch_from(bid, tip, arteries.branches[bid].radius * 0.999, "hilum")
        nid = arteries._commit(b, check=True)
        if nid < 0 or not arteries._make_junction(bid, [nid]):
            raise RuntimeError(f"{side} pulmonary artery collides with the airways")
        hilum_ends["arteries"][side] = nid
    r_vein = 6.0
    for side in sides:
        s = lungs[side].lateral_sign
        h = hilum[side]
        for key, dz in (("veins_sup", 24.0), ("veins_inf", -30.0)):
            start = np.array([s * 12.0, 40.0, -53.0 + 0.55 * dz])
            stem = h + np.array([s * 6.0, 18.0, dz])
            tip = h + np.array([s * 40.0, 26.0, dz * 1.1])
            first = veins.add_root_chain([start, stem], [r_vein])
            b = veins.add_branch_from(first, tip, r_vein * 0.999, "hilum")
            nid = veins._commit(b, check=True)
            if nid < 0 or not veins._make_junction(first, [nid]):
                raise RuntimeError(f"{side} {key} collides")
            hilum_ends[key][side] = nid

    # -- tumour deep in the target lung, away from the hilum
    tside: Side = target_side
    tl = lungs[tside]
    tumour_r = float(rng.uniform(7.0, 11.0))
    cand = _sample_inside(tl, inside[tside], 3000, rng, lambda p: np.ones(len(p), dtype=bool))
    far_hilum = np.linalg.norm(cand - hilum[tside], axis=1)
    ok = (far_hilum >= 70.0) & (cand[:, 2] > tl.dome_top_z + 25.0)
    ok &= np.abs(cand[:, 0] - hilum[tside][0]) >= 35.0
    grow_obj = _fcl_object(lung_grow[tside])
    need_depth = 30.0 + tumour_r * 0.5
    # first admissible sample, by exact distance to the pleura
    pick: int | None = next(
        (
            int(i)
            for i in np.nonzero(ok)[0]
            if _fcl_segment_distance(grow_obj, cand[i], cand[i], 1e-6) >= need_depth
        ),
        None,
    )
    if pick is None:
        raise RuntimeError("no deep tumour location")
    tc = cand[pick]
    tumour_depth = _fcl_segment_distance(_fcl_object(lung_mesh[tside]), tc, tc, 1e-6)
    # (depth reported on the exported pleura; placement used the growth mesh)
    index.add(tc, tc, tumour_r, ("tumour", 0), "tumour")

    # -- intrapulmonary growth
    jobs: list[_GrowthJob] = []
    for side in sides:
        pl_obj = _fcl_object(lung_grow[side])

        def keep(p: FloatArray, sd: _SurfaceDistance = pleura_dist[side]) -> NDArray[np.bool_]:
            far: NDArray[np.bool_] = sd.lower_bound(p, 3.0) > 2.5
            return far & (np.linalg.norm(p - tc, axis=1) > tumour_r + 4.0)

        common = (pleura_dist[side], inside[side], side, pl_obj)
        for builder, key in ((airways, "airways"), (arteries, "arteries")):
            pts = _sample_inside(lungs[side], inside[side], points_per_lung, rng, keep)
            jobs.append(_GrowthJob(builder, hilum_ends[key][side], pts, *common))
        pts = _sample_inside(lungs[side], inside[side], points_per_lung, rng, keep)
        split_z = hilum[side][2]
        for key, mask in (("veins_sup", pts[:, 2] >= split_z), ("veins_inf", pts[:, 2] < split_z)):
            jobs.append(_GrowthJob(veins, hilum_ends[key][side], pts[mask], *common))
    _grow_together(jobs, rng)

    ribs = _ribs(torso, lungs, detail, rng)
    structures = (
        PhantomStructure("skin", "obstacle", "skin", skin_shell),
        PhantomStructure("pleura_right", "boundary", "pleura", lung_mesh["right"]),
        PhantomStructure("pleura_left", "boundary", "pleura", lung_mesh["left"]),
        PhantomStructure("airways", "obstacle", "airway", airways.mesh()),
        PhantomStructure("arteries", "obstacle", "artery", arteries.mesh()),
        PhantomStructure("veins", "obstacle", "vein", veins.mesh()),
        PhantomStructure("ribs", "obstacle", "bone", ribs),
    )
    tumour = Tumour(tc, tumour_r, tside, tumour_depth)
    objs = {s.name: _fcl_object(s.mesh) for s in structures}
    perc = _percutaneous_sites(tumour, lung_mesh[tside], skin_mesh, lungs[tside].lateral_sign, objs)
    trees = {b.name: b.table() for b in (airways, arteries, veins)}
    poses = _transbronchial_poses(tumour, airways, trees["airways"], inside[tside], objs, rng)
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


def _fibonacci_sphere(n: int) -> FloatArray:
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = math.pi * (1.0 + math.sqrt(5.0)) * i
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _ray_hits(mesh: trimesh.Trimesh, origin: FloatArray, direction: FloatArray) -> FloatArray:
    """Sorted distances t > 0 at which the ray crosses the mesh (Moller-Trumbore, all faces)."""
    tri = np.asarray(mesh.triangles, dtype=np.float64)
    v0 = tri[:, 0]
    e1 = tri[:, 1] - v0
    e2 = tri[:, 2] - v0
    pvec = np.cross(direction[None, :], e2)
    det = np.einsum("ij,ij->i", e1, pvec)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tvec = origin[None, :] - v0
    u = np.einsum("ij,ij->i", tvec, pvec) * inv
    qvec = np.cross(tvec, e1)
    v = (qvec @ direction) * inv
    t = np.einsum("ij,ij->i", e2, qvec) * inv
    hit = ok & (u >= 0.0) & (v >= 0.0) & (u + v <= 1.0) & (t > 1e-9)
    out: FloatArray = np.sort(t[hit])
    return out


def _percutaneous_sites(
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
    for u in _fibonacci_sphere(600):
        if float(u @ lateral) < 0.15 or abs(float(u[2])) > 0.6:
            continue
        t_pl_all = _ray_hits(pleura_mesh, tc, u)
        t_sk_all = _ray_hits(body_mesh, tc, u)
        # one pleural crossing (no re-entry into the lung) and one body-surface crossing
        if len(t_pl_all) != 1 or len(t_sk_all) != 1:
            continue
        t_pl, t_sk = float(t_pl_all[0]), float(t_sk_all[0])
        if t_sk <= t_pl + MIN_CHEST_WALL_MM * 0.8 or t_sk > 200.0:
            continue
        skin = tc + t_sk * u
        pleura = tc + t_pl * u
        rib_c = _fcl_segment_distance(objs["ribs"], skin, pleura, 1e-3)
        if rib_c < _NEEDLE_CENTRELINE_CLEARANCE_MM + 2.0:
            continue
        inner_end = tc + (tumour.radius_mm + 1.0) * u
        line_c = min(
            _fcl_segment_distance(objs[n], pleura - 0.5 * u, inner_end, 1e-3)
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


def _transbronchial_poses(
    tumour: Tumour,
    builder: _TreeBuilder,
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
        u, v = _perpendicular_frame(d)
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
        kk = int(np.argmax(normals @ _unit(tc - axis_pt)))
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
        heading = _unit(heading)
        alpha = math.radians(float(rng.uniform(lo_a + 0.5, hi_a - 0.5)))
        direction = math.cos(alpha) * d0 + math.sin(alpha) * heading
        if float(direction @ n_face) < math.sin(math.radians(10.0)):
            # tilt the other way around the target line (still alpha off it)
            direction = math.cos(alpha) * d0 - math.sin(alpha) * heading
            if float(direction @ n_face) < math.sin(math.radians(10.0)):
                continue
        if not inside(p[None, :])[0]:
            continue
        depth = _fcl_segment_distance(objs[f"pleura_{tumour.side}"], p, p, 1e-3)
        if not lo_d <= depth <= hi_d:
            continue
        vessel_c = min(_fcl_segment_distance(objs[n], p, p, 1e-3) for n in ("arteries", "veins"))
        if vessel_c < _NEEDLE_CENTRELINE_CLEARANCE_MM + 1.0:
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
            _fcl_segment_distance(objs[n], line_a, line_b, 1e-3)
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


# ---------------------------------------------------------------- export


def _mesh_bytes(mesh: trimesh.Trimesh, fmt: MeshFormat) -> bytes:
    if fmt == "stl":
        data = trimesh.exchange.stl.export_stl(mesh)
    else:
        data = trimesh.exchange.ply.export_ply(mesh, encoding="binary")
    return bytes(data)


def export_phantom(
    phantom: LungPhantom,
    out_dir: str | Path,
    *,
    mesh_format: MeshFormat = "stl",
    time_limit_s: float = 10.0,
) -> PhantomExport:
    """Write one mesh file per structure, the two scenes and a manifest; byte-reproducible."""
    out = Path(out_dir)
    (out / "meshes").mkdir(parents=True, exist_ok=True)
    mesh_files: dict[str, str] = {}
    digests: dict[str, str] = {}
    for s in phantom.structures:
        rel = f"meshes/{s.name}.{mesh_format}"
        data = _mesh_bytes(s.mesh, mesh_format)
        (out / rel).write_bytes(data)
        mesh_files[s.name] = rel
        digests[rel] = hashlib.sha256(data).hexdigest()
    scene_files: dict[str, str] = {}
    modes: tuple[EntryMode, EntryMode] = ("percutaneous", "transbronchial")
    for mode in modes:
        try:
            scene = phantom.scene(mode, mesh_files, time_limit_s=time_limit_s)
        except ValueError:
            continue
        rel = f"{mode}.json"
        text = json.dumps(scene, indent=2) + "\n"
        (out / rel).write_text(text)
        scene_files[mode] = rel
        digests[rel] = hashlib.sha256(text.encode()).hexdigest()
    t = phantom.tumour
    manifest = {
        "generator": "services.anatomy.phantom.generate_lung_phantom",
        "seed": phantom.seed,
        "detail": phantom.detail,
        "min_radius_mm": phantom.min_radius_mm,
        "units": "mm",
        "axes": "LPS (+x patient left, +y posterior, +z superior), origin at carina level",
        "structures": [
            {
                "name": s.name,
                "role": s.role,
                "kind": s.kind,
                "file": mesh_files[s.name],
                "triangles": s.triangle_count,
            }
            for s in phantom.structures
        ],
        "trees": {
            name: {
                "branches": len(tb),
                "max_generation": int(tb.generation.max()),
                "radius_mm": [
                    round(float(tb.radius_mm.min()), 3),
                    round(float(tb.radius_mm.max()), 3),
                ],
            }
            for name, tb in phantom.trees.items()
        },
        "tumour": {
            "centre_mm": _vec(t.centre_mm),
            "radius_mm": round(t.radius_mm, 3),
            "side": t.side,
            "pleura_depth_mm": round(t.pleura_depth_mm, 3),
        },
        "percutaneous_sites": [
            {
                "skin_point_mm": _vec(s.skin_point_mm),
                "direction": _vec(s.direction),
                "chest_wall_depth_mm": round(s.chest_wall_depth_mm, 3),
                "distance_to_target_mm": round(s.distance_to_target_mm, 3),
                "rib_clearance_mm": round(s.rib_clearance_mm, 3),
                "line_clearance_mm": round(s.line_clearance_mm, 3),
            }
            for s in phantom.percutaneous_sites[:20]
        ],
        "transbronchial_poses": [
            {
                "position_mm": _vec(q.position_mm),
                "direction": _vec(q.direction),
                "airway_radius_mm": round(q.airway_radius_mm, 3),
                "pleura_depth_mm": round(q.pleura_depth_mm, 3),
                "angle_to_target_deg": round(q.angle_to_target_deg, 3),
                "distance_to_target_mm": round(q.distance_to_target_mm, 3),
                "line_clearance_mm": round(q.line_clearance_mm, 3),
            }
            for q in phantom.transbronchial_poses[:20]
        ],
        "sha256": digests,
    }
    (out / "phantom.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return PhantomExport(out, mesh_files, scene_files, "phantom.json")
