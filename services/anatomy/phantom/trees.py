"""Bronchial, arterial and venous trees: volume-division growth with Murray's law, collision
checks between branches, and watertight tube meshes without Boolean operations.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
import trimesh
from numpy.typing import NDArray
from scipy.spatial import ConvexHull

from services.anatomy.phantom.constants import (
    CENTROID_PULL,
    GAP_TREE_PLEURA_MM,
    GROWTH_PRIORITY,
    MAX_BRANCH_COS,
    PLANE_ROTATIONS_DEG,
)
from services.anatomy.phantom.geometry import (
    FloatArray,
    IntArray,
    SurfaceDistance,
    fcl_capsule,
    fcl_convex,
    perpendicular_frame,
    rotate,
    segment_segment_distance,
    unit,
)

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
        return unit(self.end - self.start)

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


class CapsuleIndex:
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

        mine = exact if exact is not None else fcl_capsule(a, b, r)
        for j in close:
            i = ids[j]
            if exact is None and self.exact[i] is None:
                return False
            other = self.exact[i] or fcl_capsule(self.a[i], self.b[i], self.r[i])
            d = fcl.distance(mine, other, fcl.DistanceRequest(), fcl.DistanceResult())
            if d < gaps[j]:
                return False
        return True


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


class TreeBuilder:
    """Grows one named tree (airways, arteries or veins) into the shared capsule index."""

    def __init__(
        self,
        name: str,
        index: CapsuleIndex,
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
            bid = self.commit(b, check=True)
            if bid < 0:
                raise RuntimeError(f"{self.name}: mediastinal root segment {i} collides")
            if parent >= 0 and not self.make_junction(parent, [bid]):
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
        pleura: SurfaceDistance | None,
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
            if pleura.lower_bound(pts, r + 3.0).min() - 0.5 * spacing < r + GAP_TREE_PLEURA_MM:
                self.stats["capsule_pleura"] += 1
                return False
        return True

    def commit(self, b: _Branch, check: bool) -> int:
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

    def make_junction(self, parent: int, children: list[int]) -> bool:
        geo = self._junction_geometry(parent, [self.branches[c] for c in children])
        if geo is None:
            return False
        offs, caps, ring_pts = geo
        self.junctions[parent] = _Junction(parent, children, offs[0], offs[1:], caps)
        hull = fcl_convex(ring_pts)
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
        pleura: SurfaceDistance,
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
        axis = unit(axis)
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
        side = unit(side) if np.linalg.norm(side) > 1e-9 else axis
        signs = (1.0, -1.0)
        viable = [r >= self.min_radius_mm and len(s) >= 2 for r, s in zip(radii, sets, strict=True)]
        if not any(viable):
            return []

        def child(i: int, psi: float, shrink: float) -> _Branch:
            s_dir = rotate(side, d, psi)
            murray = unit(math.cos(theta[i]) * d + signs[i] * math.sin(theta[i]) * s_dir)
            # Lean toward the centre of the region the child supplies (Kitaoka-style), so
            # branches reach their territory (e.g. an upper lobe off a descending stem).
            to_c = cents[i] - joint
            if float(np.linalg.norm(to_c)) > 1e-6:
                direction = unit((1.0 - CENTROID_PULL) * murray + CENTROID_PULL * unit(to_c))
            else:
                direction = murray
            cos_back = float(direction @ d)
            if cos_back < MAX_BRANCH_COS:  # no branch folds back past 85 degrees
                perp = unit(direction - cos_back * d)
                direction = MAX_BRANCH_COS * d + math.sqrt(1.0 - MAX_BRANCH_COS**2) * perp
            reach = float(np.linalg.norm(to_c))
            length = float(np.clip(0.5 * reach, 4.0 * radii[i], 9.0 * radii[i])) * shrink
            length = max(length, 3.0 * radii[i] + 2.0)
            return self.add_branch_from(bid, joint + length * direction, radii[i], region)

        best_single: tuple[int, _Branch] | None = None
        for psi_deg in PLANE_ROTATIONS_DEG:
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
                direction = unit(0.5 * d + 0.5 * unit(to_c))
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
        self, bid: int, children: list[_Branch | None], pleura: SurfaceDistance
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
        hull = fcl_convex(ring_pts)
        # hull vertices inside and the hull clear of the pleura => hull inside the lung
        if pleura.lower_bound(ring_pts, 3.0).min() < GAP_TREE_PLEURA_MM:
            self.stats["junction_pleura"] += 1
            return False
        if self.pleura_obj is not None:
            import fcl

            d = fcl.distance(hull, self.pleura_obj, fcl.DistanceRequest(), fcl.DistanceResult())
            if d < GAP_TREE_PLEURA_MM:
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
        self.make_junction(bid, ids)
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
            u, v = perpendicular_frame(b.direction)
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
    u, v = perpendicular_frame(direction)
    phi = 2.0 * math.pi * np.arange(sides) / sides
    out: FloatArray = centre[None, :] + radius * (
        np.cos(phi)[:, None] * u[None, :] + np.sin(phi)[:, None] * v[None, :]
    )
    return out


@dataclass
class GrowthJob:
    builder: TreeBuilder
    root: int
    points: FloatArray
    pleura: SurfaceDistance
    inside: Callable[[FloatArray], NDArray[np.bool_]]
    region: str
    pleura_obj: object


def grow_together(jobs: list[GrowthJob], rng: np.random.Generator) -> None:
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
    weight = [GROWTH_PRIORITY.get(job.builder.name, 1.0) for job in jobs]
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
