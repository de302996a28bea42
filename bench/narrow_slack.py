"""Narrow-slack transbronchial cases on the bundled lung phantom, and a benchmark on them.

Why: the planner checks collisions against approximate, conservative distance fields and
certifies its plans exactly afterwards; how much room a scene leaves decides whether that
approximation can still find a path. The bundled scenes (examples/lung/*.json) are single
cases with unknown room. Here every case is a bronchoscope exit pose whose path into the lung
passes a vessel with a known 0.05-0.5 mm to spare, and its feasibility is *proven*, so a
planner that fails one has failed a solvable problem (not a possibly impossible one).

A case is a PlanningScene on examples/lung (pleura_right boundary; airways, arteries, veins
obstacles; needle 1 mm OD, 1 mm clearance, kappa_max 0.02 /mm; entry structure "airways"
exempt for the first 3-5 mm; insertion cone 30 degrees; force objective with the friction
block of examples/lung/transbronchial.json) with:

* the insertion point 0.01 mm inside an airway wall (on an outer wall: 0.3 mm outside it is
  outside every airway) and the insertion direction at most 60 degrees off the wall's outward
  normal, i.e. pointing out of the airway into the lung;
* a witness: the straight line from the entry to the target ("straight" cases, start tangent
  0-10 degrees off the insertion direction) or one constant-curvature arc with curvature
  0.008-0.019 /mm whose start tangent is 4-11 degrees off the insertion direction and whose
  chord (the straight line to the target) is outside the cone or blocked ("arc" cases);
* proof: the witness's dense polyline (0.1 mm spacing) passes
  ``services.anatomy.certify.Certifier.certify`` -- the exact python-fcl checker that
  certifies the planner's own plans -- with the scene's needle, clearance, entry structure
  and exemption (chord tolerance kappa h^2 / 8 <= 3e-5 mm added, as the planner does);
* slack = the exact minimum clearance of the needle surface to arteries and veins along the
  witness minus the required 1 mm (= centreline distance - 1.5 mm), 0.05-0.5 mm, at a tight
  spot 3-8 mm past the exemption (beyond exemption + 12 mm the search kept slack + 0.3 mm);
* the target (the witness's end, 30-90 mm along it) passes the same checker on its own: clear
  of every obstacle, inside the pleura.

How cases are found (deterministic: fixed seed, the same file every run): sample a point on
the airway mesh (area-weighted); pick a vessel surface point 3.5-7.5 mm past the exemption
distance in front of the wall; the direction straight at it collides, a direction rotated
25 degrees away does not; bisect the rotation angle until the exact clearance of the first
exemption + 12 mm of the path equals the case's slack goal (goals spread evenly over
0.06-0.48 mm per kind); then scan the rest of the path with exact point distances to find how
far it stays clear (tail margin, airways, 2 mm inside the pleura), choose the length, and
certify the whole witness.

The file (``--write``) is a JSON list of {"name", "kind", "slack_mm", "tight_structure",
"tight_at_mm", "witness": {start_mm, tangent, bend_direction, curvature_per_mm, length_mm,
end_mm, ...}, "entry": {...}, "straight_line": {...} (arc cases), "target_clearance_mm",
"problem": PlanningScene JSON, mesh paths relative to the file's directory}.

The runner (``--run``) plans every case with ``services.planning.anytime.run_anytime`` and
streams one JSON line per case: solved, time to the first solution (``found_at_s``: search
time, which starts after preparation; the preparation time from the planner's note is
recorded separately), iterations per second (final Progress: iterations / elapsed_s; a
search that ends at iteration 0 -- a direct connection proven optimal -- has none), then a
summary: solved vs feasible (all, by construction), medians per kind.

Examples:
    .venv/bin/python bench/narrow_slack.py --write examples/lung/narrow_slack.json
    .venv/bin/python bench/narrow_slack.py --run examples/lung/narrow_slack.json \
        --time-limit 10 --out /tmp/narrow.jsonl
    .venv/bin/python bench/narrow_slack.py --summarize /tmp/narrow.jsonl
"""

from __future__ import annotations

import argparse
import inspect
import json
import math
import os
import re
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

FloatArray = npt.NDArray[np.float64]

LUNG = ROOT / "examples" / "lung"
SEED = 20250611
PER_KIND = 10
SLACK_RANGE_MM = (0.05, 0.5)
SLACK_GOALS_MM = np.linspace(0.06, 0.48, PER_KIND)
"""Goal slack of the k-th case of each kind: an even spread over the admitted range."""
TIGHT_PAST_EXEMPTION_MM = (3.0, 8.0)
WINDOW_PAST_EXEMPTION_MM = 12.0
"""The near-entry window whose clearance the bisection sets (covers the tight spot)."""
TAIL_MARGIN_MM = 0.3
"""Beyond the window the path keeps slack + this, so the tight spot is the near-entry one."""
LENGTH_RANGE_MM = (30.0, 90.0)
SPACING_MM = 0.1
SCAN_SPACING_MM = 0.25
INSET_MM = 0.01
"""The insertion point lies this far inside the airway wall (on the lumen side)."""
EXEMPTIONS_MM = (3.0, 4.0, 5.0)
MAX_WALL_ANGLE_DEG = 60.0
ROTATION_DEG = 25.0
STRAIGHT_OFFSET_DEG = (0.0, 10.0)
ARC_OFFSET_DEG = (4.0, 11.0)
ARC_CURVATURE = (0.008, 0.019)
MAX_ANGLE_DEG = 30.0
PLEURA_MARGIN_MM = 2.0
ROI_MARGIN_MM = 40.0
MAX_ATTEMPTS = 20_000
NEEDLE = {
    "kappa_max_per_mm": 0.02,
    "outer_diameter_mm": 1.0,
    "clearance_mm": 1.0,
    "max_length_mm": 250.0,
}
RADIUS_MM = 0.5 * NEEDLE["outer_diameter_mm"]
REQUIRED_MM = RADIUS_MM + NEEDLE["clearance_mm"]
"""Centreline distance every non-exempt obstacle must keep (1.5 mm)."""
MESHES = [
    {"path": "meshes/pleura_right.stl", "role": "boundary", "structure": "pleura_right"},
    {"path": "meshes/airways.stl", "role": "obstacle", "structure": "airways"},
    {"path": "meshes/arteries.stl", "role": "obstacle", "structure": "arteries"},
    {"path": "meshes/veins.stl", "role": "obstacle", "structure": "veins"},
]
VESSELS = ("arteries", "veins")
CERTIFIER = "services.anatomy.certify.Certifier.certify"
MAX_TRIANGLES = 5_000_000


# ---------------------------------------------------------------- geometry


def _unit(v: FloatArray) -> FloatArray:
    return v / float(np.linalg.norm(v))


def _rotate(v: FloatArray, axis: FloatArray, angle_rad: float) -> FloatArray:
    """Rodrigues rotation of ``v`` about the unit ``axis``."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return v * c + np.cross(axis, v) * s + axis * float(axis @ v) * (1.0 - c)


def _angle_deg(a: FloatArray, b: FloatArray) -> float:
    c = float(a @ b) / float(np.linalg.norm(a) * np.linalg.norm(b))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def _random_perpendicular(v: FloatArray, rng: np.random.Generator) -> FloatArray:
    while True:
        w = rng.normal(size=3)
        w -= float(w @ v) * v
        if np.linalg.norm(w) > 1e-3:
            return _unit(w)


def _r6(v: FloatArray) -> list[float]:
    return [round(float(x), 6) for x in v]


@dataclass(frozen=True)
class Witness:
    """A straight segment (curvature 0) or one constant-curvature arc, base -> tip."""

    start: FloatArray
    tangent: FloatArray
    bend: FloatArray
    """Unit normal toward the centre of curvature (zero for a straight segment)."""
    curvature: float
    length: float

    def at(self, s: FloatArray) -> FloatArray:
        """Points at arc lengths ``s`` (closed form; exact as curvature -> 0)."""
        k = self.curvature
        s = np.asarray(s, dtype=np.float64)
        if k == 0.0:
            return self.start[None, :] + s[:, None] * self.tangent[None, :]
        along = np.sin(k * s) / k
        across = 2.0 * np.sin(0.5 * k * s) ** 2 / k
        return (
            self.start[None, :]
            + along[:, None] * self.tangent[None, :]
            + across[:, None] * self.bend[None, :]
        )

    def polyline(self, spacing_mm: float = SPACING_MM, upto_mm: float | None = None) -> FloatArray:
        """Dense polyline from s = 0 to ``upto_mm`` (default: the whole length)."""
        end = self.length if upto_mm is None else min(upto_mm, self.length)
        n = max(1, math.ceil(end / spacing_mm - 1e-9))
        return self.at(np.linspace(0.0, end, n + 1))

    def end(self) -> FloatArray:
        return self.at(np.array([self.length]))[0]

    def with_length(self, length: float) -> Witness:
        return Witness(self.start, self.tangent, self.bend, self.curvature, length)

    def to_json(self) -> dict[str, Any]:
        return {
            "start_mm": _r6(self.start),
            "tangent": [float(x) for x in self.tangent],
            "bend_direction": [float(x) for x in self.bend],
            "curvature_per_mm": float(self.curvature),
            "length_mm": float(self.length),
            "end_mm": _r6(self.end()),
            "spacing_mm": SPACING_MM,
            "certified_by": CERTIFIER,
        }


# ---------------------------------------------------------------- anatomy


def load_anatomy(case_dir: Path, meshes: list[dict[str, str]]) -> Any:
    """Load the scene's meshes (paths relative to ``case_dir``) as an Anatomy."""
    from services.anatomy.ingest import Anatomy, load_mesh

    structures = []
    for ref in meshes:
        path = Path(ref["path"])
        if not path.is_absolute():
            path = case_dir / path
        structures.append(
            load_mesh(
                path.read_bytes(),
                path.name,
                role=ref["role"],  # type: ignore[arg-type]
                structure=ref["structure"],
                max_triangles=MAX_TRIANGLES,
            )
        )
    return Anatomy.from_structures(structures)


class _Probe:
    """Exact point-to-surface distances (python-fcl), used to *search* only (never a proof)."""

    def __init__(self, anatomy: Any) -> None:
        import fcl

        self._fcl = fcl
        self._objects: dict[str, Any] = {}
        for s in anatomy.structures:
            bvh = fcl.BVHModel()
            verts = np.asarray(s.mesh.vertices, dtype=np.float64)
            faces = np.asarray(s.mesh.faces, dtype=np.int32)
            bvh.beginModel(len(verts), len(faces))
            bvh.addSubModel(verts, faces)
            bvh.endModel()
            self._objects[s.name] = fcl.CollisionObject(bvh, fcl.Transform())

    def distances(self, name: str, points: FloatArray) -> FloatArray:
        fcl = self._fcl
        mesh = self._objects[name]
        out = np.empty(len(points))
        req = fcl.DistanceRequest()
        for i, p in enumerate(points):
            point = fcl.CollisionObject(fcl.Sphere(0.0), fcl.Transform(np.eye(3), p))
            out[i] = fcl.distance(point, mesh, req, fcl.DistanceResult())
        return out


def certify_witness(
    certifier: Any, witness: Witness, exemption_mm: float, entry_structure: str | None = "airways"
) -> Any:
    """Exact certification of the witness's dense polyline (the proof of feasibility)."""
    pts = witness.polyline()
    return certifier.certify(
        pts,
        needle_outer_diameter_mm=NEEDLE["outer_diameter_mm"],
        required_clearance_mm=NEEDLE["clearance_mm"],
        entry_structure=entry_structure,
        exemption_length_mm=exemption_mm,
        boundary_clearance_mm=0.0,
        chord_tolerance_mm=witness.curvature * SPACING_MM**2 / 8.0,
    )


def vessel_slack(cert: Any) -> tuple[float, str, float]:
    """(slack mm, tightest vessel, arc length of its tight spot) of a certification."""
    vessels = [c for c in cert.clearances if c.structure in VESSELS]
    tight = min(vessels, key=lambda c: c.min_clearance_mm)
    return tight.min_clearance_mm - NEEDLE["clearance_mm"], tight.name, tight.at_arc_length_mm


# ---------------------------------------------------------------- generator


class _Generator:
    """Deterministic search for proven narrow-slack cases (see the module docstring)."""

    def __init__(self, case_dir: Path) -> None:
        from scipy.spatial import cKDTree

        from services.anatomy.certify import Certifier
        from services.anatomy.ingest import Anatomy
        from services.anatomy.kernels import winding_numbers

        self.case_dir = case_dir
        self.anatomy = load_anatomy(case_dir, MESHES)
        self.certifier = Certifier(self.anatomy)
        self.vessel_certifier = Certifier(
            Anatomy.from_structures([self.anatomy.structure(v) for v in VESSELS])
        )
        self.probe = _Probe(self.anatomy)
        airways = self.anatomy.structure("airways").mesh
        self.airway_tri = np.ascontiguousarray(airways.triangles, dtype=np.float64)
        self.airway_normals = np.asarray(airways.face_normals, dtype=np.float64)
        pleura = self.anatomy.structure("pleura_right").mesh
        self.pleura_tri = np.ascontiguousarray(pleura.triangles, dtype=np.float64)
        # sample only airway walls in the right lung (the trachea and the left tree cannot
        # hold a right-lung entry); each sampled point is still checked on its own
        centres = np.ascontiguousarray(airways.triangles_center, dtype=np.float64)
        right = winding_numbers(self.pleura_tri, centres) > 0.5
        area = np.where(right, np.asarray(airways.area_faces, dtype=np.float64), 0.0)
        self.airway_weights = area / area.sum()
        self.pleura_bounds = np.asarray(pleura.bounds, dtype=np.float64)
        samples = []
        for v in VESSELS:
            m = self.anatomy.structure(v).mesh
            samples += [np.asarray(m.vertices), np.asarray(m.triangles_center)]
        self.vessel_points = np.vstack(samples)
        self.vessel_tree = cKDTree(self.vessel_points)
        tb = json.loads((LUNG / "transbronchial.json").read_text())
        self.friction = tb["friction"]
        self.rejected: Counter[str] = Counter()

    # -- helpers
    def _inside(self, tri: FloatArray, p: FloatArray) -> bool:
        from services.anatomy.kernels import winding_number

        return bool(winding_number(tri, np.ascontiguousarray(p, dtype=np.float64)) > 0.5)

    def _window(self, w: Witness, exemption: float) -> tuple[float, float]:
        """Exact vessel slack and its arc length over the near-entry window."""
        cert = self.vessel_certifier.certify(
            w.polyline(upto_mm=exemption + WINDOW_PAST_EXEMPTION_MM),
            needle_outer_diameter_mm=NEEDLE["outer_diameter_mm"],
            required_clearance_mm=NEEDLE["clearance_mm"],
        )
        slack, _, at = vessel_slack(cert)
        return slack, at

    def _reach(self, w: Witness, exemption: float, slack: float) -> float:
        """How far the path stays clear (searching only; the proof comes later)."""
        s = np.arange(0.0, LENGTH_RANGE_MM[1] + 1.0, SCAN_SPACING_MM)
        pts = w.at(s)
        half = 0.5 * SCAN_SPACING_MM  # a point distance d bounds its neighbourhood by d - h/2
        bad = self.probe.distances("pleura_right", pts) < PLEURA_MARGIN_MM + half
        after = s >= exemption
        bad |= after & (self.probe.distances("airways", pts) < REQUIRED_MM + 0.2 + half)
        tail = s >= exemption + WINDOW_PAST_EXEMPTION_MM
        need = REQUIRED_MM + slack + TAIL_MARGIN_MM + half
        for v in VESSELS:
            bad |= tail & (self.probe.distances(v, pts) < need)
        hit = np.flatnonzero(bad)
        return float(s[hit[0]] - 1.0) if len(hit) else float(s[-1] - 1.0)

    def _entry(self, rng: np.random.Generator) -> tuple[FloatArray, FloatArray] | None:
        """A point just inside an outer airway wall, deep in the right lung, and its normal."""
        f = int(rng.choice(len(self.airway_weights), p=self.airway_weights))
        r1, r2 = rng.random(2)
        a, b, c = self.airway_tri[f]
        sq = math.sqrt(r1)
        x = (1 - sq) * a + sq * (1 - r2) * b + sq * r2 * c
        n = self.airway_normals[f]
        p = x - INSET_MM * n
        if not self._inside(self.pleura_tri, p):
            self._reject("entry outside the right pleura")
            return None
        if self.probe.distances("pleura_right", p[None])[0] < 10.0:
            self._reject("entry within 10 mm of the pleura")
            return None
        if min(self.probe.distances(v, p[None])[0] for v in VESSELS) < REQUIRED_MM + 1.5:
            self._reject("vessel near the entry")
            return None
        if not self._inside(self.airway_tri, p) or self._inside(self.airway_tri, x + 0.3 * n):
            self._reject("not an outer airway wall")
            return None
        if self.probe.distances("airways", p[None])[0] > 0.05:
            self._reject("entry off the wall")
            return None
        return p, n

    def _reject(self, why: str) -> None:
        self.rejected[why] += 1
        return None

    # -- one attempt
    def attempt(self, kind: str, goal: float, rng: np.random.Generator) -> dict[str, Any] | None:
        got = self._entry(rng)
        if got is None:
            return None
        p, n = got
        exemption = float(rng.choice(EXEMPTIONS_MM))
        lo, hi = (
            exemption + TIGHT_PAST_EXEMPTION_MM[0] + 0.5,
            exemption + TIGHT_PAST_EXEMPTION_MM[1] - 0.5,
        )
        idx = self.vessel_tree.query_ball_point(p, hi)
        cand = [
            i
            for i in idx
            if np.linalg.norm(self.vessel_points[i] - p) >= lo
            and _angle_deg(self.vessel_points[i] - p, n) <= MAX_WALL_ANGLE_DEG - 10.0
        ]
        if not cand:
            self._reject("no vessel in front of the wall")
            return None
        q = self.vessel_points[cand[int(rng.integers(len(cand)))]]
        d1 = _unit(q - p)
        axis = _random_perpendicular(d1, rng)
        curvature = 0.0 if kind == "straight" else float(rng.uniform(*ARC_CURVATURE))
        bend1 = np.zeros(3) if kind == "straight" else _random_perpendicular(d1, rng)
        beta = math.radians(ROTATION_DEG)

        def family(theta: float, ax: FloatArray) -> Witness:
            t = _rotate(d1, ax, theta)
            b = _rotate(bend1, ax, theta) if curvature else bend1
            return Witness(p, t, b, curvature, exemption + WINDOW_PAST_EXEMPTION_MM)

        ax = None
        for sign in (1.0, -1.0):
            w_hi = family(beta, sign * axis)
            if _angle_deg(w_hi.tangent, n) > MAX_WALL_ANGLE_DEG:
                continue
            if self._window(w_hi, exemption)[0] > goal + 0.02:
                ax = sign * axis
                break
        if ax is None:
            self._reject("no clear direction 25 degrees off the vessel")
            return None
        lo_t, hi_t = 0.0, beta
        if self._window(family(lo_t, ax), exemption)[0] >= goal:
            self._reject("direction at the vessel is clear")
            return None
        slack, at = math.nan, math.nan
        for _ in range(40):
            mid = 0.5 * (lo_t + hi_t)
            slack, at = self._window(family(mid, ax), exemption)
            if abs(slack - goal) < 0.004:
                break
            if slack < goal:
                lo_t = mid
            else:
                hi_t = mid
        w = family(mid, ax)
        if not (TIGHT_PAST_EXEMPTION_MM[0] <= at - exemption <= TIGHT_PAST_EXEMPTION_MM[1]):
            self._reject("tight spot outside 3-8 mm past the exemption")
            return None
        if _angle_deg(w.tangent, n) > MAX_WALL_ANGLE_DEG:
            self._reject("direction along the wall")
            return None
        reach = min(self._reach(w, exemption, slack), LENGTH_RANGE_MM[1])
        if reach < LENGTH_RANGE_MM[0]:
            self._reject("path blocked before 30 mm")
            return None
        length = float(rng.uniform(LENGTH_RANGE_MM[0], reach))
        return self._finish(kind, p, n, w.with_length(length), exemption, rng)

    def _finish(
        self,
        kind: str,
        p: FloatArray,
        n: FloatArray,
        w: Witness,
        exemption: float,
        rng: np.random.Generator,
    ) -> dict[str, Any] | None:
        """Round to the file's precision, pick the insertion direction, prove, package."""
        from schemas.planning import PlanningScene

        start = np.array(_r6(p))
        if kind == "straight":
            target = np.array(_r6(w.end()))
            chord = target - start
            w = Witness(start, _unit(chord), np.zeros(3), 0.0, float(np.linalg.norm(chord)))
            offset = math.radians(float(rng.uniform(*STRAIGHT_OFFSET_DEG)))
        else:
            t = np.array(_r6(w.tangent))
            t = _unit(t)
            b = np.array(_r6(w.bend))
            b = _unit(b - float(b @ t) * t)
            w = Witness(start, t, b, round(w.curvature, 6), round(w.length, 6))
            target = np.array(_r6(w.end()))
            offset = math.radians(float(rng.uniform(*ARC_OFFSET_DEG)))
        direction = _unit(
            np.array(_r6(_rotate(w.tangent, _random_perpendicular(w.tangent, rng), offset)))
        )
        wall_angle = _angle_deg(direction, n)
        if wall_angle > MAX_WALL_ANGLE_DEG:
            self._reject("insertion direction along the wall")
            return None
        cert = certify_witness(self.certifier, w, exemption)
        if not cert.ok:
            self._reject("witness fails certification: " + cert.reasons[0].split(" is ")[0])
            return None
        slack, tight, at = vessel_slack(cert)
        if not (SLACK_RANGE_MM[0] <= slack <= SLACK_RANGE_MM[1]):
            self._reject("certified slack out of range")
            return None
        if not (TIGHT_PAST_EXEMPTION_MM[0] <= at - exemption <= TIGHT_PAST_EXEMPTION_MM[1]):
            self._reject("certified tight spot outside 3-8 mm past the exemption")
            return None
        tangent_offset = _angle_deg(w.tangent, direction)
        case: dict[str, Any] = {}
        if kind == "arc":
            chord = target - start
            chord_angle = _angle_deg(chord, direction)
            in_cone = chord_angle <= MAX_ANGLE_DEG
            line_cert = None
            if in_cone:
                line = Witness(start, _unit(chord), np.zeros(3), 0.0, float(np.linalg.norm(chord)))
                line_cert = certify_witness(self.certifier, line, exemption)
                if line_cert.ok:
                    self._reject("arc case whose straight line is valid")
                    return None
            case["straight_line"] = {
                "angle_to_direction_deg": round(chord_angle, 3),
                "in_cone": in_cone,
                "blocked": None if line_cert is None else True,
                "reason": None if line_cert is None else line_cert.reasons[0],
            }
        # the target on its own (as the planner checks it): clear of every obstacle, inside
        tip = np.array([target, target + np.array([1e-4, 0.0, 0.0])])
        tcert = self.certifier.certify(
            tip,
            needle_outer_diameter_mm=NEEDLE["outer_diameter_mm"],
            required_clearance_mm=NEEDLE["clearance_mm"],
        )
        if not tcert.ok:
            self._reject("target fails its own check")
            return None
        scene = {
            "workspace": self._workspace(w),
            "spheres": [],
            "target": {"position_mm": _r6(target), "position_tolerance_mm": 1.0},
            "insertion": {
                "position_mm": _r6(start),
                "direction": _r6(direction),
                "max_angle_deg": MAX_ANGLE_DEG,
                "entry_structure": "airways",
                "exemption_length_mm": exemption,
            },
            "needle": dict(NEEDLE),
            "objective": "force",
            "friction": self.friction,
            "time_limit_s": 10.0,
            "epsilon": 1e-4,
            "seed": 1,
            "meshes": [dict(m) for m in MESHES],
        }
        PlanningScene.model_validate(scene)
        wall_d = float(self.probe.distances("airways", start[None])[0])
        return {
            "kind": kind,
            "slack_mm": round(slack, 5),
            "tight_structure": tight,
            "tight_at_mm": round(at, 3),
            "tight_past_exemption_mm": round(at - exemption, 3),
            "witness": {**w.to_json(), "start_tangent_offset_deg": round(tangent_offset, 3)},
            "entry": {
                "wall_distance_mm": round(wall_d, 4),
                "inside_lumen": True,
                "wall_normal": _r6(n),
                "direction_to_wall_normal_deg": round(wall_angle, 3),
            },
            **case,
            "target_clearance_mm": round(tcert.min_clearance_mm, 4),
            "problem": scene,
        }

    def _workspace(self, w: Witness) -> dict[str, list[float]]:
        """Box around entry and target grown by 40 mm, clipped to the lung (as the phantom's
        scenes do: a smaller box gives finer distance grids), always holding the witness."""
        ends = np.vstack([w.start, w.end()])
        pts = w.polyline(spacing_mm=1.0)
        lo = np.maximum(ends.min(axis=0) - ROI_MARGIN_MM, self.pleura_bounds[0] - 2.0)
        hi = np.minimum(ends.max(axis=0) + ROI_MARGIN_MM, self.pleura_bounds[1] + 2.0)
        lo = np.minimum(lo, pts.min(axis=0) - 5.0)
        hi = np.maximum(hi, pts.max(axis=0) + 5.0)
        return {
            "min_mm": [math.floor(x * 1e4) / 1e4 for x in lo],
            "max_mm": [math.ceil(x * 1e4) / 1e4 for x in hi],
        }


def generate(case_dir: Path, seed: int = SEED) -> list[dict[str, Any]]:
    """Search the phantom for PER_KIND straight and PER_KIND arc cases (deterministic)."""
    gen = _Generator(case_dir)
    rng = np.random.default_rng(seed)
    found: dict[str, list[dict[str, Any]]] = {"straight": [], "arc": []}
    t0 = time.monotonic()
    for attempt in range(MAX_ATTEMPTS):
        short = [k for k in ("straight", "arc") if len(found[k]) < PER_KIND]
        if not short:
            break
        kind = short[attempt % len(short)]
        goal = float(SLACK_GOALS_MM[len(found[kind])])
        case = gen.attempt(kind, goal, rng)
        if case is None:
            continue
        case = {"name": f"{kind}-{len(found[kind]):02d}", **case}
        found[kind].append(case)
        print(
            f"attempt {attempt:5d} {case['name']:<12} slack {case['slack_mm']:.4f} mm "
            f"(goal {goal:.3f}) {case['tight_structure']:<8} at "
            f"{case['tight_past_exemption_mm']:.2f} mm past the exemption, length "
            f"{case['witness']['length_mm']:.1f} mm [{time.monotonic() - t0:.0f} s]",
            flush=True,
        )
    else:
        raise SystemExit(f"only {sum(map(len, found.values()))} cases in {MAX_ATTEMPTS} attempts")
    print("# rejected attempts: " + json.dumps(dict(gen.rejected.most_common())), flush=True)
    cases = [c for pair in zip(found["straight"], found["arc"], strict=True) for c in pair]
    return cases


# ---------------------------------------------------------------- runner


def _code_note() -> str:
    """Which code the figures come from (the imports may not be this file's checkout)."""
    import services

    src = Path(services.__file__).resolve().parents[1]
    try:
        rev = subprocess.run(
            ["git", "-C", str(src), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(src), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        rev += " (uncommitted changes)" if dirty else ""
    except (OSError, subprocess.CalledProcessError):
        rev = "unknown"
    return f"services from {src}, git {rev}"


def _parameters(fn: Any) -> set[str]:
    return set(inspect.signature(fn).parameters)


_PREP_NOTE = re.compile(r"anatomy prepared in ([0-9.]+) s")


def anatomy_workspace(anatomy: Any, pad_mm: float = 5.0) -> dict[str, list[float]]:
    """The whole segmentation's box: how a hospital that does not crop the workspace plans."""
    lo = np.min([s.bounds_mm[0] for s in anatomy.structures], axis=0) - pad_mm
    hi = np.max([s.bounds_mm[1] for s in anatomy.structures], axis=0) + pad_mm
    return {"min_mm": [float(v) for v in lo], "max_mm": [float(v) for v in hi]}


def run_case(
    case: dict[str, Any],
    anatomy: Any,
    time_limit: float,
    grid_cache: str,
    prepared: Any = None,
    workspace: str = "case",
) -> dict[str, Any]:
    """Plan one case; one result row. ``prepared``: the anatomy's stored preparation, for a
    planner that takes one (then preparation is not repeated per case). ``workspace``:
    ``case`` (the case's own box around its witness) or ``anatomy`` (the whole segmentation)."""
    from schemas.planning import PlanningProblem
    from services.planning.anytime import InvalidProblemError, run_anytime

    data = {k: v for k, v in case["problem"].items() if k != "meshes"}
    data["time_limit_s"] = time_limit
    if workspace == "anatomy":
        data["workspace"] = anatomy_workspace(anatomy)
    problem = PlanningProblem.model_validate(data)
    row: dict[str, Any] = {
        "name": case["name"],
        "kind": case["kind"],
        "slack_mm": case["slack_mm"],
        "time_limit_s": time_limit,
    }
    # the planner took a grid cache directory up to 626bb66, a prepared anatomy since
    extra: dict[str, Any] = {}
    if prepared is not None:
        extra["prepared"] = prepared
    elif "grid_cache_dir" in _parameters(run_anytime):
        extra["grid_cache_dir"] = grid_cache
    t0 = time.monotonic()
    try:
        out = run_anytime(problem, anatomy, **extra)
    except InvalidProblemError as exc:
        row.update(status="invalid", solved=False, message=exc.message, wall_s=0.0)
        return row
    wall = time.monotonic() - t0
    prog = out.progress
    prep = _PREP_NOTE.search(out.message)
    row.update(
        status=out.status,
        solved=bool(out.solutions),
        first_solution_s=out.solutions[0].found_at_s if out.solutions else None,
        solutions=len(out.solutions),
        best_force_mN_per_mm=(
            out.solutions[-1].cost.max_normal_force_mN_per_mm if out.solutions else None
        ),
        best_length_mm=out.solutions[-1].cost.length_mm if out.solutions else None,
        best_min_clearance_mm=out.solutions[-1].cost.min_clearance_mm if out.solutions else None,
        iterations=prog.iterations,
        search_s=prog.elapsed_s,
        iterations_per_s=prog.iterations / prog.elapsed_s if prog.elapsed_s > 0 else None,
        restarts=prog.restarts,
        tree_size=prog.tree_size,
        prep_s=float(prep.group(1)) if prep else None,
        wall_s=wall,
        message=out.message,
    )
    return row


def _median(values: list[float]) -> str:
    return f"{statistics.median(values):.4g}" if values else "n/a"


def summarize(rows: list[dict[str, Any]]) -> str:
    """Solved vs feasible, median time to first solution and iteration rate, per kind."""
    lines = []
    for label, keep in (("all", None), ("straight", "straight"), ("arc", "arc")):
        sel = [r for r in rows if keep is None or r["kind"] == keep]
        if not sel:
            continue
        ok = [r for r in sel if r.get("solved")]
        first = [r["first_solution_s"] for r in ok]
        rates = [r["iterations_per_s"] for r in sel if r.get("iterations_per_s")]
        prep = [r["prep_s"] for r in sel if r.get("prep_s") is not None]
        limits = sorted({r["time_limit_s"] for r in sel})
        lines.append(
            f"{label:<8}: solved {len(ok)}/{len(sel)} (feasible {len(sel)}/{len(sel)}, proven); "
            f"time limit {', '.join(f'{t:g}' for t in limits)} s; median first solution "
            f"{_median(first)} s (solved cases); median iterations/s {_median(rates)} "
            f"(n={len(rates)} that searched); "
            f"median preparation {_median(prep)} s (not search time)"
        )
    unsolved = [f"{r['name']} ({r['slack_mm']:.3f})" for r in rows if not r.get("solved")]
    lines.append("unsolved (slack mm): " + (", ".join(unsolved) if unsolved else "none"))
    return "\n".join(lines)


def _prepare(anatomy: Any, cache: str) -> Any:
    """The anatomy's stored preparation if this planner has one (else None), built once."""
    from services.planning.anytime import run_anytime

    if "prepared" not in _parameters(run_anytime):
        return None
    from services.stores.prepared import LocalPreparedCache

    t0 = time.monotonic()
    prepared = LocalPreparedCache(cache, 8 * 1024**3).get_or_prepare(anatomy)
    print(f"# anatomy preparation {time.monotonic() - t0:.1f} s (once, not search time)")
    return prepared


def run(
    path: Path,
    time_limit: float,
    out: Path | None,
    grid_cache: Path | None,
    workspace: str = "case",
) -> None:
    """Plan every case in ``path`` and stream result rows."""
    from services.planning import warmup

    cases = json.loads(path.read_text())
    print(f"# {_code_note()}", flush=True)
    print(f"# warmup {warmup():.1f} s", flush=True)
    cache = str(grid_cache or Path(tempfile.mkdtemp(prefix="capstan-narrow-grids-")))
    anatomies: dict[str, Any] = {}
    rows = []
    fh = open(out, "a") if out else None  # noqa: SIM115 - streamed
    for case in cases:
        key = json.dumps(case["problem"]["meshes"], sort_keys=True)
        if key not in anatomies:
            anatomy = load_anatomy(path.resolve().parent, case["problem"]["meshes"])
            anatomies[key] = (anatomy, _prepare(anatomy, cache))
        anatomy, prepared = anatomies[key]
        row = run_case(case, anatomy, time_limit, cache, prepared, workspace)
        row["workspace"] = workspace
        rows.append(row)
        print(json.dumps(row), flush=True)
        if fh:
            fh.write(json.dumps(row) + "\n")
            fh.flush()
    if fh:
        fh.close()
    print(summarize(rows), flush=True)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    mode = ap.add_mutually_exclusive_group(required=True)
    mode.add_argument("--write", type=Path, help="generate the cases into this JSON file")
    mode.add_argument("--run", type=Path, help="plan every case of this file")
    mode.add_argument("--summarize", type=Path, help="re-print the summary of a results file")
    ap.add_argument("--time-limit", type=float, default=10.0, help="seconds per plan (10)")
    ap.add_argument("--out", type=Path, default=None, help="JSON-lines results (appended)")
    ap.add_argument("--grid-cache", type=Path, default=None, help="planner grid cache dir")
    ap.add_argument("--seed", type=int, default=SEED, help=f"generator seed ({SEED})")
    ap.add_argument(
        "--workspace",
        choices=("case", "anatomy"),
        default="case",
        help="plan in each case's own box, or in the whole segmentation's box",
    )
    args = ap.parse_args(argv)
    print("# command: " + shlex.join([sys.executable, *sys.argv]), flush=True)
    if args.summarize is not None:
        rows = [json.loads(x) for x in args.summarize.read_text().splitlines() if x.strip()]
        print(summarize(rows))
    elif args.write is not None:
        cases = generate(LUNG, args.seed)
        out_dir = args.write.resolve().parent
        for case in cases:  # mesh paths relative to the file (examples/lung: meshes/...)
            for ref in case["problem"]["meshes"]:
                ref["path"] = os.path.relpath(LUNG / ref["path"], out_dir)
        args.write.write_text(json.dumps(cases, indent=1) + "\n")
        slacks = sorted(c["slack_mm"] for c in cases)
        print(f"# wrote {len(cases)} cases to {args.write}; slack mm: {slacks}")
    else:
        if not args.time_limit > 0:
            raise SystemExit("--time-limit must be > 0")
        run(args.run, args.time_limit, args.out, args.grid_cache, args.workspace)


if __name__ == "__main__":
    main()
