"""Exact certification of a finished plan against the real meshes (python-fcl) and spheres.

The planner's distance grid is conservative but approximate; nothing is reported to a
clinician until this check passes.  The needle is the dense centreline polyline swept
with the needle radius: each segment is an fcl capsule of radius 0 (a segment) checked
against each part's BVH, so distances are exact for the polyline.  fcl distance to a
closed mesh is unsigned (it reads a positive number deep inside), so containment comes
from the generalised winding number, re-evaluated only where a segment touches the
surface.

Rules: along the first ``exemption_length_mm`` of the path the needle may touch or pass
through the named entry structure only, and the boundary (stay inside the pleura) applies
after the exemption.  Every other structure keeps the full clearance over the whole path.

Labels of one closed surface that are open on their own (vessels and airways exported as
one surface) are distances to their own triangles, signed by the inside of their closed
union.  Which label a point inside the union lies in is not in the file; within the
exemption such a point is taken to be in the entry label the needle leaves (the other labels
of the union then count their unsigned distance, which must keep the full clearance), and
beyond it the needle must be outside the union.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import fcl
import numpy as np
import numpy.typing as npt

from services.anatomy.ingest import Anatomy, Part
from services.anatomy.kernels import winding_number, winding_numbers
from services.geometry import perpendicular_frame_np

FloatArray = npt.NDArray[np.float64]

DEFAULT_EXEMPTION_MM = 5.0
MAX_POINT_SPACING_MM = 0.5
_FCL_TOL_MM = 1e-5  # fcl GJK capsule distances agree with exact ones to ~1e-6 mm
_SAMPLES = np.linspace(0.0, 1.0, 9)
# Boundary depths below boundary_clearance + this are exact; deeper ones are lower bounds.
_EXACT_DEPTH_MM = 10.0
# fcl's GJK is unreliable for very thin capsules (see _segment_object).
MIN_NEEDLE_RADIUS_MM = 0.05


@dataclass(frozen=True)
class StructureClearance:
    """Clearance of the needle surface from one structure (negative: penetrates / inside).

    ``min_clearance_mm`` is over the whole path; ``after_exemption_mm`` over the path
    beyond the exemption length (equal for a structure that is not exempt).
    """

    name: str
    structure: str
    kind: str  # "obstacle" | "sphere"
    exempt: bool
    min_clearance_mm: float
    after_exemption_mm: float
    at_arc_length_mm: float


@dataclass(frozen=True)
class BoundaryCheck:
    """Depth of the needle surface inside the boundary after the exemption."""

    names: tuple[str, ...]
    inside: bool
    min_depth_mm: float
    at_arc_length_mm: float


@dataclass(frozen=True)
class Certification:
    """Outcome of certifying one path; ``ok`` only if every rule holds."""

    ok: bool
    reasons: tuple[str, ...]
    clearances: tuple[StructureClearance, ...]
    nearest_structure: str | None
    min_clearance_mm: float
    boundary: BoundaryCheck | None
    path_length_mm: float
    exemption_length_mm: float
    entry_structure: str | None


@dataclass(frozen=True)
class _PartGeometry:
    part: Part
    obj: fcl.CollisionObject
    triangles: FloatArray
    """The closed surface bounding the part's inside (the part's own, or its label union)."""


@dataclass(frozen=True)
class _Enclosure:
    """The closed union of one structure's labels that are open on their own."""

    obj: fcl.CollisionObject
    triangles: FloatArray
    labels: frozenset[str]


def _mesh_object(vertices: FloatArray, faces: npt.NDArray[np.int32]) -> fcl.CollisionObject:
    bvh = fcl.BVHModel()
    bvh.beginModel(len(vertices), len(faces))
    bvh.addSubModel(vertices, faces)
    bvh.endModel()
    return fcl.CollisionObject(bvh, fcl.Transform())


def _segment_object(a: FloatArray, b: FloatArray, radius_mm: float) -> fcl.CollisionObject:
    """fcl capsule around segment ab (a sphere if a == b).

    The radius must be clearly positive: fcl's GJK returns wrong distances for
    zero-radius capsules aligned with a face normal (measured errors up to 0.5 mm).
    """
    u = b - a
    length = float(np.linalg.norm(u))
    centre = 0.5 * (a + b)
    if length <= 1e-12:
        return fcl.CollisionObject(fcl.Sphere(radius_mm), fcl.Transform(np.eye(3), centre))
    z = u / length
    e2, e3 = perpendicular_frame_np(z)
    rot = np.column_stack([-e2, -e3, z])  # x = helper x z, y = z x x
    return fcl.CollisionObject(fcl.Capsule(radius_mm, length), fcl.Transform(rot, centre))


def _point_object(p: FloatArray) -> fcl.CollisionObject:
    return fcl.CollisionObject(fcl.Sphere(0.0), fcl.Transform(np.eye(3), p))


def _distance(a: fcl.CollisionObject, mesh: fcl.CollisionObject) -> tuple[float, FloatArray]:
    """fcl distance (negative if they intersect) and the nearest point on the mesh."""
    req = fcl.DistanceRequest(enable_nearest_points=True)
    res = fcl.DistanceResult()
    d = float(fcl.distance(a, mesh, req, res))
    return d, np.asarray(res.nearest_points[0], dtype=np.float64)


def _project(a: FloatArray, b: FloatArray, q: FloatArray) -> FloatArray:
    u = b - a
    uu = float(u @ u)
    t = 0.0 if uu <= 0.0 else min(max(float((q - a) @ u) / uu, 0.0), 1.0)
    return a + t * u


class Certifier:
    """Exact checker for one anatomy (and/or a sphere set); build once, certify many plans."""

    def __init__(
        self,
        anatomy: Anatomy | None = None,
        *,
        sphere_centres_mm: FloatArray | None = None,
        sphere_radii_mm: FloatArray | None = None,
    ) -> None:
        self._parts: list[_PartGeometry] = []
        self._enclosures: dict[str, _Enclosure] = {}
        if anatomy is not None:
            parts = anatomy.parts()
            for part in parts:
                obj = _mesh_object(part.vertices, part.faces)
                self._parts.append(_PartGeometry(part, obj, part.inside_triangles))
                if part.enclosure_faces is not None and part.structure not in self._enclosures:
                    self._enclosures[part.structure] = _Enclosure(
                        _mesh_object(part.vertices, part.enclosure_faces),
                        part.inside_triangles,
                        frozenset(
                            p.name
                            for p in parts
                            if p.structure == part.structure and p.enclosure_faces is not None
                        ),
                    )
        if (sphere_centres_mm is None) != (sphere_radii_mm is None):
            raise ValueError("give both sphere centres and radii, or neither")
        self._centres = np.zeros((0, 3))
        self._radii = np.zeros(0)
        if sphere_centres_mm is not None and sphere_radii_mm is not None:
            self._centres = np.asarray(sphere_centres_mm, dtype=np.float64).reshape(-1, 3)
            self._radii = np.asarray(sphere_radii_mm, dtype=np.float64).reshape(-1)
            if len(self._centres) != len(self._radii):
                raise ValueError("sphere centres and radii differ in count")
            if not (np.all(np.isfinite(self._centres)) and np.all(self._radii > 0)):
                raise ValueError("spheres need finite centres and positive radii")

    @property
    def names(self) -> list[str]:
        """Reportable names: mesh parts, then ``sphere[i]``."""
        return [g.part.name for g in self._parts] + [
            f"sphere[{i}]" for i in range(len(self._radii))
        ]

    def _contains(self, geom: _PartGeometry, point: FloatArray) -> bool:
        return bool(winding_number(geom.triangles, np.ascontiguousarray(point)) > 0.5)

    def _points_in_enclosure(self, enc: _Enclosure, pts: FloatArray) -> npt.NDArray[np.bool_]:
        """Per point: does it lie inside the closed union ``enc``?

        Winding numbers are evaluated at the first point and at both ends of every segment
        that may cross the union's surface (exact point distances bound it away from the
        others); along the rest the side cannot change, so it is carried forward.
        """
        dist = np.array([_distance(_point_object(p), enc.obj)[0] for p in pts])
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        may_cross = _pair_bounds(dist[:-1], dist[1:], seg) <= 0.0
        need = np.zeros(len(pts), dtype=bool)
        need[0] = True
        need[:-1] |= may_cross
        need[1:] |= may_cross
        inside = np.zeros(len(pts), dtype=bool)
        idx = np.flatnonzero(need)
        inside[idx] = winding_numbers(enc.triangles, np.ascontiguousarray(pts[idx])) > 0.5
        for i in range(len(pts) - 1):
            if not need[i + 1]:
                inside[i + 1] = inside[i]
        return inside

    def _signed_segments(
        self,
        geom: _PartGeometry,
        pts: FloatArray,
        radius_mm: float,
        *,
        exact_subsets: Sequence[npt.NDArray[np.bool_]] = (),
        exact_depth_below_mm: float | None = None,
        enclosed: npt.NDArray[np.bool_] | None = None,
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Per segment of the needle (centreline swept with ``radius_mm``): signed
        clearance of the needle surface (negative inside a closed part), the needle
        surface's depth inside the part (for boundaries) and the segment point nearest it.

        Exact values come from fcl capsule queries; segments that cannot matter keep a
        certified lower bound from the exact end-point distances (Lipschitz), so the
        minimum over each of ``exact_subsets`` is exact (branch and bound) and depths
        below ``exact_depth_below_mm`` are exact.  Where the needle intersects the
        surface the value is an estimate (<= 0) from samples, and the segment fails.
        ``enclosed`` gives the side per segment instead of the part's own winding number
        (a label whose inside is its union's, which it can leave without touching itself).
        """
        n = len(pts) - 1
        closed = geom.part.closed and enclosed is None
        dist_pt = np.array([_distance(_point_object(p), geom.obj)[0] for p in pts])
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        lb = _pair_bounds(dist_pt[:-1], dist_pt[1:], seg)  # centreline distance lower bound
        signed = lb - radius_mm
        depth_in = lb - radius_mm
        nearest = pts[:-1].copy()
        queried = np.zeros(n, dtype=bool)
        touching = np.zeros(n, dtype=bool)
        inside_seg = np.zeros(n, dtype=bool)

        def query(i: int) -> float:
            d, q = _distance(_segment_object(pts[i], pts[i + 1], radius_mm), geom.obj)
            nearest[i] = _project(pts[i], pts[i + 1], q)
            queried[i] = True
            return d - _FCL_TOL_MM

        inside = self._contains(geom, pts[0]) if closed else False
        for i in range(n):
            if enclosed is not None:
                inside = bool(enclosed[i])
            d = query(i) if lb[i] <= radius_mm else np.inf
            if d > 0.0:
                if d < np.inf:
                    signed[i] = depth_in[i] = d
                if inside:
                    inside_seg[i] = True
                    signed[i] = -max(dist_pt[i], dist_pt[i + 1]) - radius_mm
                else:
                    depth_in[i] = -max(dist_pt[i], dist_pt[i + 1]) - radius_mm
                continue
            # the needle touches the surface: estimate the centreline's signed distance on
            # samples (exact point distances + winding numbers); containment re-evaluated
            touching[i] = True
            best = shallowest = np.inf
            a, b = pts[i], pts[i + 1]
            for t in _SAMPLES:
                p = a + t * (b - a)
                dist = _distance(_point_object(p), geom.obj)[0]
                flag = inside if t == 0.0 else (self._contains(geom, p) if closed else False)
                value = -dist if flag else dist
                if value < best:
                    best = value
                    nearest[i] = p
                shallowest = min(shallowest, -value)
                if t == 1.0:
                    inside = flag
            signed[i] = min(best, 0.0) - radius_mm
            depth_in[i] = min(shallowest, 0.0) - radius_mm
        outside = ~inside_seg & ~touching
        settled = queried | ~outside  # signed value final (exact, or an in/through estimate)
        for subset in exact_subsets:
            best = float(signed[subset & settled].min()) if (subset & settled).any() else np.inf
            todo = np.flatnonzero(subset & ~settled)
            for i in todo[np.argsort(lb[todo])].tolist():
                if lb[i] - radius_mm >= best:
                    break
                signed[i] = query(i)
                settled[i] = True
                best = min(best, float(signed[i]))
        if exact_depth_below_mm is not None:
            todo = np.flatnonzero(inside_seg & ~queried & (depth_in < exact_depth_below_mm))
            for i in todo.tolist():
                depth_in[i] = query(i)
        return signed, depth_in, nearest

    def _other_label_lumen(
        self,
        structure: str,
        entry_label: str,
        pts: FloatArray,
        s: FloatArray,
        inside_pt: npt.NDArray[np.bool_],
        exemption_mm: float,
    ) -> str | None:
        """Why a path inside a labelled union within the exemption may be in another label.

        The file does not say where the entry label's inside ends and another label's
        begins; a point of the path inside the union that is nearer another label's
        triangles than the entry label's is taken to be inside that other label.
        """
        mine = [g for g in self._parts if g.part.structure == structure]
        entry = [g for g in mine if g.part.name == entry_label]
        others = [
            g for g in mine if g.part.name != entry_label and g.part.enclosure_faces is not None
        ]
        for i in np.flatnonzero(inside_pt & (s <= exemption_mm + 1e-12)).tolist():
            p = pts[i]
            d_entry = min(_distance(_point_object(p), g.obj)[0] for g in entry)
            for g in others:
                if _distance(_point_object(p), g.obj)[0] < d_entry:
                    return (
                        f"the needle is inside the labelled surface {structure!r} nearer to "
                        f"{g.part.name} than to {entry_label} at {float(s[i]):.1f} mm along the "
                        f"path: it may be inside {g.part.name}"
                    )
        return None

    def _sphere_segments(self, j: int, pts: FloatArray) -> tuple[FloatArray, FloatArray]:
        c = self._centres[j]
        a = pts[:-1]
        u = pts[1:] - a
        uu = np.einsum("ij,ij->i", u, u)
        t = np.where(uu > 0, np.einsum("ij,ij->i", c - a, u) / np.where(uu > 0, uu, 1.0), 0.0)
        t = np.clip(t, 0.0, 1.0)
        q = a + t[:, None] * u
        return np.linalg.norm(q - c, axis=1) - self._radii[j], q

    def certify(
        self,
        points_mm: FloatArray,
        *,
        needle_outer_diameter_mm: float,
        required_clearance_mm: float,
        entry_structure: str | None = None,
        exemption_length_mm: float = DEFAULT_EXEMPTION_MM,
        boundary_clearance_mm: float = 0.0,
        max_point_spacing_mm: float = MAX_POINT_SPACING_MM,
        chord_tolerance_mm: float = 0.0,
    ) -> Certification:
        """Certify a base-to-tip centreline polyline (N, 3) in mm.

        Clearances are from the needle surface (centreline distance minus the outer
        radius).  ``chord_tolerance_mm`` is added to every requirement when the polyline
        samples curved arcs (kappa * spacing^2 / 8 covers the chord sag).
        """
        pts = np.asarray(points_mm, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 2:
            raise ValueError("points_mm must be an (N, 3) array with N >= 2")
        if not np.all(np.isfinite(pts)):
            raise ValueError("points_mm contains NaN or infinite values")
        for label, value in (
            ("needle_outer_diameter_mm", needle_outer_diameter_mm),
            ("required_clearance_mm", required_clearance_mm),
            ("exemption_length_mm", exemption_length_mm),
            ("chord_tolerance_mm", chord_tolerance_mm),
            ("boundary_clearance_mm", boundary_clearance_mm),
        ):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{label} must be a finite number >= 0")
        names = self.names
        structures = {g.part.structure for g in self._parts}
        if entry_structure is not None and entry_structure not in names + sorted(structures):
            raise ValueError(f"entry structure {entry_structure!r} is not in the anatomy")
        radius = 0.5 * needle_outer_diameter_mm
        if radius < MIN_NEEDLE_RADIUS_MM:
            raise ValueError(
                f"needle outer diameter must be at least {2 * MIN_NEEDLE_RADIUS_MM} mm"
            )
        required = required_clearance_mm + chord_tolerance_mm
        reasons: list[str] = []

        seg_len = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        if seg_len.max() > max_point_spacing_mm + 1e-9:
            reasons.append(
                f"polyline too coarse: a {seg_len.max():.3f} mm step exceeds "
                f"{max_point_spacing_mm} mm"
            )
        exemption = exemption_length_mm if entry_structure is not None else 0.0
        pts, s = _split_at(pts, exemption)
        total = float(s[-1])
        seg_after = s[1:] > exemption + 1e-12  # segment ends beyond the exemption
        seg_s0 = s[:-1]

        def arc_at(i: int, q: FloatArray) -> float:
            return float(seg_s0[i] + np.linalg.norm(q - pts[i]))

        clearances: list[StructureClearance] = []
        boundary_depth = np.full(len(pts) - 1, -np.inf)
        boundary_geoms = [g for g in self._parts if g.part.role == "boundary"]
        in_union: dict[str, npt.NDArray[np.bool_]] = {}
        for g in self._parts:
            if g.part.role == "boundary":
                _, depth_in, _ = self._signed_segments(
                    g, pts, radius, exact_depth_below_mm=boundary_clearance_mm + _EXACT_DEPTH_MM
                )
                # inside the union of boundary parts: the deepest containing part counts
                boundary_depth = np.maximum(boundary_depth, depth_in)
                continue
            exempt = entry_structure is not None and entry_structure in (
                g.part.name,
                g.part.structure,
            )
            every = np.ones(len(seg_after), dtype=bool)
            enc = self._enclosures.get(g.part.structure)
            if g.part.enclosure_faces is None or enc is None:
                signed, _, nearest = self._signed_segments(
                    g, pts, radius, exact_subsets=(every, seg_after)
                )
            else:
                if g.part.structure not in in_union:
                    in_union[g.part.structure] = self._points_in_enclosure(enc, pts)
                inside_pt = in_union[g.part.structure]
                signed, _, nearest = self._signed_segments(
                    g, pts, radius, exact_subsets=(every, seg_after),
                    enclosed=inside_pt[:-1] | inside_pt[1:],
                )  # fmt: skip
                if not exempt and entry_structure in enc.labels and exemption > 0.0:
                    # within the exemption the needle is in the entry label, not in this one
                    within = ~seg_after
                    unsigned, _, near_u = self._signed_segments(
                        g, pts, radius, exact_subsets=(every, within),
                        enclosed=np.zeros(len(seg_after), dtype=bool),
                    )  # fmt: skip
                    signed = np.where(within, unsigned, signed)
                    nearest = np.where(within[:, None], near_u, nearest)
            clearances.append(
                _summarise(g.part.name, g.part.structure, "obstacle", exempt, signed,
                           nearest, seg_after, arc_at)
            )  # fmt: skip
        for j in range(len(self._radii)):
            signed, nearest = self._sphere_segments(j, pts)
            name = f"sphere[{j}]"
            exempt = entry_structure == name
            clearances.append(
                _summarise(
                    name, name, "sphere", exempt, signed - radius, nearest, seg_after, arc_at
                )
            )

        for structure, inside_pt in in_union.items():
            if exemption > 0.0 and entry_structure in self._enclosures[structure].labels:
                reason = self._other_label_lumen(
                    structure, entry_structure, pts, s, inside_pt, exemption
                )
                if reason is not None:
                    reasons.append(reason)
        for c in clearances:
            value = c.after_exemption_mm if c.exempt else c.min_clearance_mm
            if value < required:
                where = "after the exemption " if c.exempt else ""
                reasons.append(
                    f"clearance to {c.name} {where}is {value:.3f} mm at "
                    f"{c.at_arc_length_mm:.1f} mm along the path (< {required:.3f} mm required)"
                )
        boundary = None
        if boundary_geoms:
            depth = boundary_depth
            idx = np.flatnonzero(seg_after)
            if len(idx):
                k = int(idx[np.argmin(depth[idx])])
                min_depth = float(depth[k])
                at = float(seg_s0[k])
            else:
                min_depth, at = math.inf, total
            boundary = BoundaryCheck(
                names=tuple(g.part.name for g in boundary_geoms),
                inside=min_depth >= boundary_clearance_mm,
                min_depth_mm=min_depth,
                at_arc_length_mm=at,
            )
            if not boundary.inside:
                reasons.append(
                    f"needle leaves the boundary ({', '.join(boundary.names)}) or comes within "
                    f"{boundary_clearance_mm:.3f} mm of it: depth {min_depth:.3f} mm at "
                    f"{at:.1f} mm along the path"
                )

        checked = [
            (c.after_exemption_mm if c.exempt else c.min_clearance_mm, c) for c in clearances
        ]
        nearest_name = None
        min_clearance = math.inf
        if checked:
            min_clearance, best = min(checked, key=lambda item: item[0])
            nearest_name = best.name
        return Certification(
            ok=not reasons,
            reasons=tuple(reasons),
            clearances=tuple(clearances),
            nearest_structure=nearest_name,
            min_clearance_mm=float(min_clearance),
            boundary=boundary,
            path_length_mm=total,
            exemption_length_mm=float(exemption),
            entry_structure=entry_structure,
        )


def _pair_bounds(da: FloatArray, db: FloatArray, length: FloatArray) -> FloatArray:
    """Lower bound of a 1-Lipschitz distance along segments with end values da, db."""
    mid = 0.5 * (da + db - length)
    return np.maximum(mid, np.maximum(da, db) - length)


def _split_at(pts: FloatArray, s_split: float) -> tuple[FloatArray, FloatArray]:
    """Insert a vertex at arc length ``s_split`` (if inside the path); return points and s."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    if not (0.0 < s_split < s[-1]) or np.any(np.abs(s - s_split) < 1e-9):
        return pts, s
    i = int(np.searchsorted(s, s_split)) - 1
    t = (s_split - s[i]) / (s[i + 1] - s[i])
    p = pts[i] + t * (pts[i + 1] - pts[i])
    return np.insert(pts, i + 1, p, axis=0), np.insert(s, i + 1, s_split)


def _summarise(
    name: str,
    structure: str,
    kind: str,
    exempt: bool,
    clearance: FloatArray,
    nearest: FloatArray,
    seg_after: npt.NDArray[np.bool_],
    arc_at: Callable[[int, FloatArray], float],
) -> StructureClearance:
    k = int(np.argmin(clearance))
    after = clearance[seg_after]
    ka = int(np.flatnonzero(seg_after)[np.argmin(after)]) if len(after) else k
    at_index = ka if exempt else k
    return StructureClearance(
        name=name,
        structure=structure,
        kind=kind,
        exempt=exempt,
        min_clearance_mm=float(clearance[k]),
        after_exemption_mm=float(after.min()) if len(after) else math.inf,
        at_arc_length_mm=arc_at(at_index, nearest[at_index]),
    )


def certify_path(
    points_mm: FloatArray,
    *,
    needle_outer_diameter_mm: float,
    required_clearance_mm: float,
    anatomy: Anatomy | None = None,
    sphere_centres_mm: FloatArray | None = None,
    sphere_radii_mm: FloatArray | None = None,
    entry_structure: str | None = None,
    exemption_length_mm: float = DEFAULT_EXEMPTION_MM,
    boundary_clearance_mm: float = 0.0,
    chord_tolerance_mm: float = 0.0,
) -> Certification:
    """One-shot certification (builds the BVHs each call; keep a ``Certifier`` to reuse)."""
    return Certifier(
        anatomy, sphere_centres_mm=sphere_centres_mm, sphere_radii_mm=sphere_radii_mm
    ).certify(
        points_mm,
        needle_outer_diameter_mm=needle_outer_diameter_mm,
        required_clearance_mm=required_clearance_mm,
        entry_structure=entry_structure,
        exemption_length_mm=exemption_length_mm,
        boundary_clearance_mm=boundary_clearance_mm,
        chord_tolerance_mm=chord_tolerance_mm,
    )


def parts_by_role(anatomy: Anatomy, role: str) -> Sequence[Part]:
    """Convenience: the anatomy's parts with the given role."""
    return [p for p in anatomy.parts() if p.role == role]
