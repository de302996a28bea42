"""Why a planning run ended without a plan: one sentence naming what bound the search.

A run that finds nothing is only useful to its user if it says what to change. The search
itself cannot tell (a random tree that never connected looks the same whatever the cause),
so this module probes the scene afterwards with exact geometry, cheapest checks first:

1. reach: a lower bound on the length of any curvature-bounded path from an insertion pose
   within the direction cone to the target, against ``needle.max_length_mm``;
2. the insertion cone: short straight and maximum-curvature arcs leaving every usable
   insertion point within the cone, each checked exactly (spheres in closed form, meshes by
   the fcl certifier, the workspace box) -- if every one of them loses the required
   clearance, the structure blocking most of them is named with the depth and shortfall;
3. the target: probes leaving the target in every direction (or backward along the fixed
   approach direction); if all are blocked the target's neighbourhood is enclosed;
4. otherwise a neutral sentence: the scene is not provably infeasible, only hard.

Every statement is about what was probed, and worded so that it stays true: depths are
upper bounds on where the clearance is first lost, shortfalls and lengths are rounded so as
not to overstate. The probe count is bounded (a few dozen exact checks at most) so that the
diagnosis adds well under a second to a failed run, usually a few tens of milliseconds.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
import numpy.typing as npt

from services.geometry import perpendicular_frame_np
from services.planning.geometry import Segment, segment_points
from services.planning.problem import PreparedProblem

if TYPE_CHECKING:
    # type only: sphere scenes diagnose without loading the mesh stack (fcl)
    from services.anatomy.certify import Certification

__all__ = ["ExactChecker", "MeshGeometry", "explain_no_plan", "shortest_reach_mm"]

FloatArray = npt.NDArray[np.float64]

PROBE_STAGES_MM = (2.0, 4.0, 10.0)
"""Probe prefixes checked in turn: a probe blocked within the first stage costs one exact
check, and its shortfall then describes the first few millimetres only."""
TARGET_PROBE_MM = 5.0
"""Radius of the ball around the target whose exits are probed."""
MESH_SPACING_MM = 0.5
"""Polyline spacing for mesh probes (the certifier requires at most 0.5 mm)."""
SPHERE_SPACING_MM = 0.1
"""Polyline spacing for sphere probes: the first-violation depth is resolved to this."""
MAX_ENTRIES_PROBED = 8
"""Insertion points probed (nearest the target first); more would not fit the time budget."""
MAX_MESH_CHECKS = 20
"""Exact mesh certifications per diagnosis (~10-30 ms each on the lung phantom)."""
SPHERE_COUNT = 26
SPHERE_COUNT_COMPACT = 14
"""Directions over the whole sphere (insertion without a direction, target exits)."""
DEFAULT_BUDGET_S = 0.25
"""Wall-clock guard: probing stops (and claims nothing about the unprobed) past this."""
_INF = math.inf
_WORKSPACE = "the workspace"


class ExactChecker(Protocol):
    """The exact clearance check the diagnosis needs: certify one base-to-tip polyline.

    :class:`services.anatomy.certify.Certifier` satisfies it; the diagnosis calls nothing
    else, so it does not depend on how the planner's mesh fields are built.
    """

    def certify(
        self,
        points_mm: FloatArray,
        *,
        needle_outer_diameter_mm: float,
        required_clearance_mm: float,
        entry_structure: str | None = ...,
        exemption_length_mm: float = ...,
        boundary_clearance_mm: float = ...,
        chord_tolerance_mm: float = ...,
    ) -> Certification: ...


class MeshGeometry(Protocol):
    """What a caller holding the planner's mesh model (``MeshFields``) hands over: the exact
    checker and the entry structure it exempts."""

    @property
    def certifier(self) -> ExactChecker: ...

    @property
    def entry_structure(self) -> str | None: ...


@dataclass(frozen=True)
class _Violation:
    """One structure taking away the required clearance along a probe."""

    structure: str
    shortfall_mm: float
    """How far below the required clearance the probe gets (> 0)."""
    depth_mm: float
    """Arc length by which the clearance is lost (an upper bound on the first loss)."""


@dataclass(frozen=True)
class _ProbeResult:
    checked_mm: float
    """Length of the prefix that was checked (the first stage that was blocked, or all)."""
    violations: tuple[_Violation, ...]

    @property
    def blocked(self) -> bool:
        return bool(self.violations)

    @property
    def first(self) -> _Violation:
        """The structure that takes the clearance away first (ties: the deeper shortfall)."""
        return min(self.violations, key=lambda v: (v.depth_mm, -v.shortfall_mm))

    @property
    def shortfall_mm(self) -> float:
        return max(v.shortfall_mm for v in self.violations)


@dataclass(frozen=True)
class _Probe:
    start_mm: FloatArray
    tangent: FloatArray
    bend: FloatArray
    curvature_per_mm: float


class _Budget:
    """Counts exact mesh checks and wall-clock time; probing stops when either runs out."""

    def __init__(self, seconds: float) -> None:
        self.deadline = time.monotonic() + seconds
        self.mesh_checks = 0

    def exhausted(self) -> bool:
        return self.mesh_checks >= MAX_MESH_CHECKS or time.monotonic() > self.deadline


class _Scene:
    """The exact obstacle set of a prepared problem: spheres, meshes, workspace box."""

    def __init__(
        self,
        prep: PreparedProblem,
        certifier: ExactChecker | None,
        entry_structure: str | None,
        budget: _Budget,
    ) -> None:
        problem = prep.problem
        self.needle = problem.needle
        self.exemption_mm = problem.insertion.exemption_length_mm
        self.entry_structure = entry_structure
        self.certifier = certifier
        self.compact = certifier is not None
        """Exact mesh checks are costly: fewer probes (see :func:`_cone_directions`)."""
        self.budget = budget
        self.lo = np.asarray(problem.workspace.min_mm, dtype=np.float64)
        self.hi = np.asarray(problem.workspace.max_mm, dtype=np.float64)
        eff = np.asarray(prep.spheres_eff, dtype=np.float64).reshape(-1, 4)
        self.centres = eff[:, :3]
        self.radii_eff = eff[:, 3]
        """Sphere radius + needle radius + clearance + planner margin: the centreline must
        stay outside (the search's own rule, so a shortfall here is what stopped it)."""
        self.names = list(prep.sphere_names)

    # ------------------------------------------------------------------ one probe
    def check(self, probe: _Probe, stages_mm: Sequence[float], exempt: bool) -> _ProbeResult:
        """Check growing prefixes of a probe; stop at the first blocked one.

        ``exempt``: the probe starts at an insertion point, so the entry structure and the
        boundary are exempt along its first ``exemption_length_mm`` (the planner's rule).
        """
        result = _ProbeResult(0.0, ())
        for length in stages_mm:
            result = self._check_prefix(probe, length, exempt)
            if result.blocked:
                return result
        return result

    def _check_prefix(self, probe: _Probe, length_mm: float, exempt: bool) -> _ProbeResult:
        seg = Segment(probe.start_mm, probe.tangent, probe.bend, probe.curvature_per_mm, length_mm)
        fine = segment_points(seg, _stations(length_mm, SPHERE_SPACING_MM))
        found = [*self._workspace(fine, length_mm), *self._spheres(fine, length_mm)]
        if self.certifier is not None:
            pts = segment_points(seg, _stations(length_mm, MESH_SPACING_MM))
            found.extend(self._meshes(pts, exempt, probe.curvature_per_mm))
        return _ProbeResult(length_mm, tuple(found))

    def _workspace(self, pts: FloatArray, length_mm: float) -> list[_Violation]:
        excess = np.maximum(self.lo[None, :] - pts, pts - self.hi[None, :]).max(axis=1)
        out = np.flatnonzero(excess > 1e-9)
        if not len(out):
            return []
        s = _stations(length_mm, SPHERE_SPACING_MM)
        return [_Violation(_WORKSPACE, float(excess.max()), float(s[out[0]]))]

    def _spheres(self, pts: FloatArray, length_mm: float) -> list[_Violation]:
        """Exact centreline-to-centre distances over the polyline's segments."""
        if not len(self.radii_eff):
            return []
        # spheres that the probe cannot come near are skipped (cheap cull on the start)
        reach = np.linalg.norm(self.centres - pts[0][None, :], axis=1) - self.radii_eff
        near = np.flatnonzero(reach < length_mm + 1e-9)
        if not len(near):
            return []
        c = self.centres[near]
        a = pts[:-1]
        u = pts[1:] - a
        uu = np.einsum("ij,ij->i", u, u)
        w = c[None, :, :] - a[:, None, :]
        t = np.clip(np.einsum("ijk,ik->ij", w, u) / np.maximum(uu, 1e-300)[:, None], 0.0, 1.0)
        q = a[:, None, :] + t[:, :, None] * u[:, None, :]
        short = self.radii_eff[near][None, :] - np.linalg.norm(c[None, :, :] - q, axis=2)
        s = _stations(length_mm, SPHERE_SPACING_MM)
        found: list[_Violation] = []
        for j in np.flatnonzero(short.max(axis=0) > 0.0).tolist():
            first = int(np.flatnonzero(short[:, j] > 0.0)[0])
            found.append(
                _Violation(self.names[int(near[j])], float(short[:, j].max()), float(s[first + 1]))
            )
        return found

    def _meshes(self, pts: FloatArray, exempt: bool, curvature_per_mm: float) -> list[_Violation]:
        assert self.certifier is not None
        self.budget.mesh_checks += 1
        chord_mm = curvature_per_mm * MESH_SPACING_MM**2 / 8.0
        entry = self.entry_structure if exempt else None
        cert = self.certifier.certify(
            pts,
            needle_outer_diameter_mm=self.needle.outer_diameter_mm,
            required_clearance_mm=self.needle.clearance_mm,
            entry_structure=entry,
            exemption_length_mm=self.exemption_mm,
            boundary_clearance_mm=0.0,
            chord_tolerance_mm=chord_mm,
        )
        required = self.needle.clearance_mm + chord_mm
        found: list[_Violation] = []
        for c in cert.clearances:
            value = c.after_exemption_mm if c.exempt else c.min_clearance_mm
            if value < required:
                found.append(_Violation(c.structure, required - value, c.at_arc_length_mm))
        b = cert.boundary
        if b is not None and not b.inside and math.isfinite(b.min_depth_mm):
            found.append(_Violation(", ".join(b.names), -b.min_depth_mm, b.at_arc_length_mm))
        return found


def _stations(length_mm: float, spacing_mm: float) -> FloatArray:
    return np.linspace(0.0, length_mm, max(1, math.ceil(length_mm / spacing_mm)) + 1)


def _unit(v: FloatArray) -> FloatArray:
    return v / np.linalg.norm(v)


# ---------------------------------------------------------------------- reach
def shortest_reach_mm(
    entry_mm: FloatArray,
    direction: FloatArray | None,
    max_angle_rad: float,
    target_mm: FloatArray,
    kappa_max_per_mm: float,
) -> tuple[float, float]:
    """(Lower bound on the length of any path of curvature <= kappa_max that leaves
    ``entry_mm`` with a tangent within ``max_angle_rad`` of ``direction`` and reaches the
    target, angle in radians by which the target lies outside that cone).

    Paths to a point with a free final heading are shortest as one planar turn at maximum
    curvature followed by a straight line, when the target lies outside the turning circle;
    the turn is smallest from the cone direction nearest the target. Inside the turning
    circle the straight distance is returned (a weaker but still valid bound).
    """
    v = np.asarray(target_mm, dtype=np.float64) - np.asarray(entry_mm, dtype=np.float64)
    d = float(np.linalg.norm(v))
    if direction is None or d == 0.0:
        return d, 0.0
    cos_off = float(np.clip(np.dot(_unit(np.asarray(direction, dtype=np.float64)), v) / d, -1, 1))
    phi = max(0.0, math.acos(cos_off) - max_angle_rad)
    return _turn_then_straight_mm(d, phi, 1.0 / kappa_max_per_mm), phi


def _turn_then_straight_mm(d_mm: float, phi_rad: float, radius_mm: float) -> float:
    """Length of the turn-then-straight path to a point at distance d, angle phi off the
    initial tangent, turning on a circle of the given radius (in the plane of the two)."""
    x = d_mm * math.cos(phi_rad)
    y = d_mm * math.sin(phi_rad)
    centre_dist = math.hypot(x, y - radius_mm)
    if centre_dist < radius_mm:
        return d_mm
    straight = math.sqrt(max(centre_dist**2 - radius_mm**2, 0.0))
    turn = math.atan2(y - radius_mm, x) + math.asin(radius_mm / centre_dist)
    # straight ahead the two angles cancel: rounding must not turn that into a full circle
    turn = 0.0 if abs(turn) < 1e-9 else turn % (2.0 * math.pi)
    return radius_mm * turn + straight


def _reach_sentence(prep: PreparedProblem) -> str | None:
    """The target is out of reach of the needle length from every insertion pose."""
    problem = prep.problem
    ins = problem.insertion
    needle = problem.needle
    direction = None if ins.direction is None else np.asarray(ins.direction, dtype=np.float64)
    bounds = [
        shortest_reach_mm(e, direction, math.radians(ins.max_angle_deg), prep.root,
                          needle.kappa_max_per_mm)
        for e in prep.entries
    ]  # fmt: skip
    best = min(range(len(bounds)), key=lambda i: bounds[i][0])
    length_mm, off_rad = bounds[best]
    if length_mm <= needle.max_length_mm * (1.0 + 1e-9):
        return None
    d_mm = float(np.linalg.norm(prep.root - prep.entries[best]))
    every = "every insertion point" if len(prep.entries) > 1 else "the insertion point"
    if off_rad <= 0.0 or abs(length_mm - d_mm) < 1e-6:
        return (
            f"the target is {_floor(d_mm, 1)} mm from {every} but max_length_mm is "
            f"{needle.max_length_mm:g}"
        )
    radius_mm = 1.0 / needle.kappa_max_per_mm
    return (
        f"the target lies {_floor(math.degrees(off_rad), 1)} deg outside the "
        f"{ins.max_angle_deg:g} deg direction cone (nearest insertion point "
        f"{_floor(d_mm, 1)} mm away): turning toward it at kappa_max (radius "
        f"{radius_mm:.4g} mm) needs a path of at least {_floor(length_mm, 1)} mm, but "
        f"max_length_mm is {needle.max_length_mm:g}"
    )


def _single_arc_clause(prep: PreparedProblem) -> str | None:
    """Whether any one arc within the cone reaches the target (context for the fallback)."""
    ins = prep.problem.insertion
    if ins.direction is None:
        return None
    axis = _unit(np.asarray(ins.direction, dtype=np.float64))
    kmax = prep.problem.needle.kappa_max_per_mm
    cone = math.radians(ins.max_angle_deg)
    least_off = _INF
    for e in prep.entries:
        v = prep.root - e
        d = float(np.linalg.norm(v))
        phi = max(0.0, math.acos(float(np.clip(axis @ v / d, -1.0, 1.0))) - cone)
        # one forward arc from tangent t reaches x iff 2 sin(phi) / d <= kappa_max, phi < 90
        if phi < 0.5 * math.pi and 2.0 * math.sin(phi) / d <= kmax:
            return None
        least_off = min(least_off, phi)
    return (
        f"no single arc with curvature <= kappa_max leaves an insertion point within the "
        f"direction cone and reaches the target (it lies {_floor(math.degrees(least_off), 1)} "
        f"deg outside the cone), so plans must steer through several arcs"
    )


# ---------------------------------------------------------------------- probe sets
def _cone_directions(
    axis: FloatArray, half_angle_rad: float, compact: bool
) -> list[tuple[FloatArray, bool]]:
    """(unit direction, on the rim): the axis, a ring at half the angle and the rim; the
    compact set (exact mesh checks cost ~10-30 ms each) keeps the axis and a 6-point rim."""
    e2, e3 = perpendicular_frame_np(axis)
    out: list[tuple[FloatArray, bool]] = [(axis, False)]
    rings = ((half_angle_rad, 6, 0.0),) if compact else ((0.5 * half_angle_rad, 6, 0.0),
                                                          (half_angle_rad, 8, 0.5))  # fmt: skip
    for theta, count, offset in rings:
        for i in range(count):
            az = 2.0 * math.pi * (i + offset) / count
            d = math.cos(theta) * axis + math.sin(theta) * (math.cos(az) * e2 + math.sin(az) * e3)
            out.append((_unit(d), theta == half_angle_rad))
    return out


def _sphere_directions(axis: FloatArray, count: int) -> list[FloatArray]:
    """Near-uniform directions over the whole sphere (golden spiral), the first = axis."""
    e2, e3 = perpendicular_frame_np(axis)
    out = [axis]
    golden = math.pi * (3.0 - math.sqrt(5.0))
    for i in range(count - 1):
        z = 1.0 - 2.0 * (i + 0.5) / (count - 1)
        r = math.sqrt(max(0.0, 1.0 - z * z))
        az = golden * i
        out.append(_unit(z * axis + r * (math.cos(az) * e2 + math.sin(az) * e3)))
    return out


def _entry_probes(prep: PreparedProblem, entry: FloatArray, compact: bool) -> list[_Probe]:
    """Starts a plan could take from one insertion point: straight lines in the cone (all
    directions without one), maximum-curvature arcs bending outward from the rim (they sweep
    beyond the rim's lines) and, in the full set, bending off the axis."""
    ins = prep.problem.insertion
    kmax = prep.problem.needle.kappa_max_per_mm
    zero = np.zeros(3)
    if ins.direction is None:
        axis = _unit(prep.root - entry)
        count = SPHERE_COUNT_COMPACT if compact else SPHERE_COUNT
        return [_Probe(entry, d, zero, 0.0) for d in _sphere_directions(axis, count)]
    axis = _unit(np.asarray(ins.direction, dtype=np.float64))
    probes: list[_Probe] = []
    for d, rim in _cone_directions(axis, math.radians(ins.max_angle_deg), compact):
        probes.append(_Probe(entry, d, zero, 0.0))
        outward = d * float(d @ axis) - axis
        if rim and np.linalg.norm(outward) > 1e-12:
            probes.append(_Probe(entry, d, _unit(outward), kmax))
    if not compact:
        e2, e3 = perpendicular_frame_np(axis)
        probes.extend(_Probe(entry, axis, n, kmax) for n in (e2, e3, -e2, -e3))
    return probes


def _target_probes(prep: PreparedProblem, compact: bool) -> list[_Probe]:
    """Backward exits from the target: along the fixed approach, or in every direction."""
    zero = np.zeros(3)
    root = prep.root
    if prep.approach is not None:
        back = -_unit(prep.approach)
        e2, e3 = perpendicular_frame_np(back)
        kmax = prep.problem.needle.kappa_max_per_mm
        bends = (e2, e3, -e2, -e3, _unit(e2 + e3), _unit(e2 - e3))
        return [_Probe(root, back, zero, 0.0), *(_Probe(root, back, n, kmax) for n in bends)]
    toward = prep.entries[int(np.argmin(np.linalg.norm(prep.entries - root[None, :], axis=1)))]
    axis = _unit(toward - root)
    count = SPHERE_COUNT_COMPACT if compact else SPHERE_COUNT
    return [_Probe(root, d, zero, 0.0) for d in _sphere_directions(axis, count)]


# ---------------------------------------------------------------------- blocked summaries
def _all_blocked(
    scene: _Scene, probes: Sequence[_Probe], stages_mm: Sequence[float], exempt: bool
) -> list[_ProbeResult] | bool:
    """Results of every probe if all are blocked; False as soon as one is free; True if the
    budget ran out first (then nothing can be claimed about all of them)."""
    results: list[_ProbeResult] = []
    for probe in probes:
        if scene.budget.exhausted():
            return True
        r = scene.check(probe, stages_mm, exempt)
        if not r.blocked:
            return False
        results.append(r)
    return results


def _blocked_summary(results: Sequence[_ProbeResult], required_mm: float) -> str:
    """'is blocked within its first D mm, first by S (k of n); the least blocked ...'."""
    counts = Counter(r.first.structure for r in results)
    top, k = counts.most_common(1)[0]
    depth = max(r.first.depth_mm for r in results)
    best = min(results, key=lambda r: r.shortfall_mm)
    worst = max(best.violations, key=lambda v: v.shortfall_mm)
    by = "leaving the workspace" if top == _WORKSPACE else f"'{top}'"
    if worst.structure == _WORKSPACE:
        still = f"still leaves the workspace by {_floor(worst.shortfall_mm, 2)} mm"
    else:
        still = (
            f"still falls {_floor(worst.shortfall_mm, 2)} mm short of the required "
            f"{required_mm:g} mm clearance to '{worst.structure}'"
        )
    return (
        f"is blocked within its first {_ceil(depth, 1)} mm, first by {by} ({k} of "
        f"{len(results)}); the least blocked one {still} within its first "
        f"{best.checked_mm:g} mm"
    )


def _floor(x: float, digits: int) -> str:
    """Round down, so that 'at least' and 'falls short by' never overstate."""
    f = 10.0**digits
    return f"{math.floor(x * f + 1e-9) / f:.{digits}f}"


def _ceil(x: float, digits: int) -> str:
    """Round up, so that 'within the first D mm' stays true."""
    f = 10.0**digits
    return f"{math.ceil(x * f - 1e-9) / f:.{digits}f}"


def _cone_sentence(scene: _Scene, prep: PreparedProblem) -> str | bool:
    """The sentence if every probed start is blocked; False if one is free, True if the
    budget ran out before that was settled."""
    order = np.argsort(np.linalg.norm(prep.entries - prep.root[None, :], axis=1), kind="stable")
    probed = order[:MAX_ENTRIES_PROBED]
    results: list[_ProbeResult] = []
    for i in probed.tolist():
        probes = _entry_probes(prep, prep.entries[i], scene.compact)
        got = _all_blocked(scene, probes, PROBE_STAGES_MM, exempt=True)
        if isinstance(got, bool):
            return got
        results.extend(got)
    n_entries = len(prep.entries)
    if n_entries == 1:
        where = "from the insertion point"
    elif len(probed) == n_entries:
        where = f"from each of the {n_entries} insertion points"
    else:
        where = f"from the {len(probed)} insertion points nearest the target (of {n_entries})"
    ins = prep.problem.insertion
    if ins.direction is None:
        what = f"every probed direction ({len(results)} straight lines {where})"
    else:
        what = (
            f"every probed start within {ins.max_angle_deg:g} deg of the insertion direction "
            f"({len(results)} straight and maximum-curvature arcs {where})"
        )
    required = prep.problem.needle.clearance_mm
    return f"the insertion is blocked: {what} {_blocked_summary(results, required)}"


def _target_sentence(scene: _Scene, prep: PreparedProblem) -> str | bool:
    """The sentence if every probed exit from the target is blocked (else as above)."""
    got = _all_blocked(scene, _target_probes(prep, scene.compact), (TARGET_PROBE_MM,), False)
    if isinstance(got, bool):
        return got
    required = prep.problem.needle.clearance_mm
    if prep.approach is not None:
        how = f"every probed arc leaving it backward along the approach direction ({len(got)})"
    else:
        how = f"every probed direction leaving it ({len(got)} straight lines)"
    return f"the target is enclosed: {how} {_blocked_summary(got, required)}"


# ---------------------------------------------------------------------- entry point
def explain_no_plan(
    prep: PreparedProblem,
    *,
    certifier: ExactChecker | None = None,
    entry_structure: str | None = None,
    iterations: int | None = None,
    tree_size: int | None = None,
    budget_s: float = DEFAULT_BUDGET_S,
) -> str:
    """One sentence saying what kept the search from a plan, for the outcome's message.

    ``certifier``: the exact mesh checker when the scene has meshes (with the name of the
    insertion's entry structure, exempt along the first ``exemption_length_mm`` like the
    boundary); spheres and the workspace come from ``prep``. ``iterations`` / ``tree_size``
    only feed the neutral fallback. Pure: reads the problem, changes nothing.
    """
    reach = _reach_sentence(prep)
    if reach is not None:
        return reach
    scene = _Scene(prep, certifier, entry_structure, _Budget(budget_s))
    cut_short = False
    for check in (_cone_sentence, _target_sentence):
        found = check(scene, prep)
        if isinstance(found, str):
            return found
        cut_short = cut_short or found
    effort = "the search"
    if iterations is not None:
        effort = f"the search drew {iterations} samples"
        if tree_size:
            effort += f" (last tree {tree_size} nodes)"
        effort += " but"
    parts = [f"{effort} never connected the insertion region to the target"]
    hint = _single_arc_clause(prep)
    if hint is not None:
        parts.append(hint)
    if cut_short:
        parts.append("the probes of the insertion cone and the target ran out of time")
    else:
        parts.append("some probe from the insertion point and from the target keeps clearance")
    parts.append("a longer time limit or a wider direction tolerance may help")
    return "; ".join(parts)
