"""Wire contract of the planner: problem statement, solutions, progress and outcome.

Shared by the planner (services/planning), the CLI (``capstan plan``), the HTTP service and
the worker. Every model forbids unknown fields and rejects NaN/inf, so a malformed scene fails
at the boundary with a field-level message instead of deep inside the numerical core.

Conventions (docs/science.md, force model and planner):
* units mm, mN, mN/mm, radians (angles on the wire that humans type are in degrees, ``*_deg``);
* paths are reported base -> tip: s = 0 at the insertion site, s = L at the target;
* a "tangent"/"direction" is the needle's forward (insertion) direction; it is normalised on
  input, a zero vector is refused;
* clearance is measured from the needle's *surface*: an obstacle is respected when the distance
  from the centreline to it is at least ``outer_diameter_mm / 2 + clearance_mm``.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, FiniteFloat, model_validator

from schemas.forcemodel import FrictionParameters, NamedTissues, tissue_table

__all__ = [
    "MAX_COORDINATE_MM",
    "Coordinate",
    "Cost",
    "ForceProfile",
    "InsertionSite",
    "MeshRef",
    "Needle",
    "PlanOutcome",
    "PlannerOptions",
    "PlanningProblem",
    "PlanningScene",
    "Progress",
    "SegmentCommands",
    "SegmentOut",
    "Solution",
    "SolutionTissues",
    "SphereObstacle",
    "StructureClearance",
    "Target",
    "TissueIntervalOut",
    "UnitVec3",
    "Vec3",
    "Workspace",
]

MAX_COORDINATE_MM = 1e5
"""Largest coordinate magnitude accepted (100 m): far beyond any scanner's field of view, and
small enough that every distance, extent and grid size derived from it stays a finite,
exactly representable number."""

Coordinate = Annotated[
    FiniteFloat,
    Field(
        ge=-MAX_COORDINATE_MM,
        le=MAX_COORDINATE_MM,
        description=f"mm, finite, |x| <= {MAX_COORDINATE_MM:g}",
    ),
]

Vec3 = tuple[Coordinate, Coordinate, Coordinate]
"""A point or vector in mm (finite components, each of magnitude at most MAX_COORDINATE_MM)."""


def _normalise(v: tuple[float, float, float]) -> tuple[float, float, float]:
    n = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if not n > 1e-12:
        raise ValueError("direction must be a non-zero vector")
    return (v[0] / n, v[1] / n, v[2] / n)


UnitVec3 = Annotated[Vec3, AfterValidator(_normalise)]
"""A direction; normalised on input, zero refused."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class Workspace(_Model):
    """Axis-aligned box the needle (and the tree's samples) must stay in."""

    min_mm: Vec3
    max_mm: Vec3

    @model_validator(mode="after")
    def _ordered(self) -> Workspace:
        if not all(lo < hi for lo, hi in zip(self.min_mm, self.max_mm, strict=True)):
            raise ValueError("workspace min_mm must be strictly below max_mm on every axis")
        return self


class SphereObstacle(_Model):
    center_mm: Vec3
    radius_mm: float = Field(gt=0.0, le=1e4)
    name: str | None = Field(default=None, max_length=200)
    """Reported in clearance_per_structure; default ``sphere[i]``."""


class Target(_Model):
    """Where the tip must end.

    ``approach_direction`` fixes the tip's heading (goal pose); ``None`` leaves it free.
    The planner roots its tree exactly at ``position_mm``; ``position_tolerance_mm`` is the
    largest tip error a certified plan may have.
    """

    position_mm: Vec3
    approach_direction: UnitVec3 | None = None
    position_tolerance_mm: float = Field(default=0.5, ge=0.0, le=50.0)


class InsertionSite(_Model):
    """Where the needle enters (percutaneous skin point, or a bronchoscope exit on the airway wall).

    The entry point is ``position_mm`` or any of ``candidates_mm`` (a patch on the skin) — the
    planner chooses. ``direction`` with ``max_angle_deg`` bounds the insertion direction (the
    tangent at s = 0); ``None`` leaves it free. ``max_angle_deg: 0`` fixes the insertion pose
    exactly (a robot's or a bronchoscope's needle guide): every plan's first tangent equals
    ``direction`` to within 1e-9. ``entry_structure`` names an anatomy structure (or one
    label of a labelled mesh) the needle may touch or pass through during its first
    ``exemption_length_mm``; every other structure and label keeps full clearance everywhere.
    """

    position_mm: Vec3
    direction: UnitVec3 | None = None
    max_angle_deg: float = Field(default=30.0, ge=0.0, le=90.0)
    candidates_mm: list[Vec3] = Field(default_factory=list, max_length=10_000)
    entry_structure: str | None = Field(default=None, max_length=200)
    exemption_length_mm: float = Field(default=5.0, ge=0.0, le=100.0)

    def entry_points_mm(self) -> list[Vec3]:
        """All admissible entry points, ``position_mm`` first."""
        return [self.position_mm, *self.candidates_mm]


class Needle(_Model):
    kappa_max_per_mm: float = Field(default=0.02, gt=0.0, le=10.0)
    outer_diameter_mm: float = Field(default=1.0, gt=0.0, le=20.0)
    clearance_mm: float = Field(default=1.0, ge=0.0, le=100.0)
    max_length_mm: float = Field(default=300.0, gt=0.0, le=5000.0)

    @property
    def required_centreline_distance_mm(self) -> float:
        """Distance the centreline must keep from every obstacle surface."""
        return 0.5 * self.outer_diameter_mm + self.clearance_mm


class PlannerOptions(_Model):
    """Tuning knobs with the paper's defaults; ``algorithm`` picks the ALG inside Algorithm 1."""

    algorithm: Literal["rg-rrt", "ompl-rrt"] = "rg-rrt"
    goal_bias: float = Field(default=0.05, ge=0.0, le=1.0)
    restart_iterations: int = Field(default=10_000, ge=100, le=100_000_000)
    """Sampled tip positions without a solution before a random restart (paper: 10,000)."""
    restart_growth: float = Field(default=0.05, ge=0.0, le=10.0)
    """Growth of the restart limit per restart (paper: 5%)."""
    reuse_tree: bool = True
    """Keep the tree between rounds of Algorithm 1 (drop only nodes above the new bound)."""
    max_step_mm: float = Field(default=10.0, ge=0.0, le=10_000.0)
    """Longest edge the tree adds toward a sample (0 = extend all the way to the sample).
    10 mm measured best on the random-sphere benchmark (bench/random_spheres.py)."""
    parent_radius_mm: float = Field(default=25.0, ge=0.0, le=10_000.0)
    """Once a solution bounds the cost, a new node takes as parent the cheapest node within
    this radius that reaches it by one admissible arc (RRT*-style choose-parent, no rewiring);
    0 = plain RG-RRT (nearest reachable node) throughout."""
    informed_sampling: bool = True
    """Length objective: once a plan of length c exists, sample tip positions in the
    ellipsoid |x - target| + |x - entry| <= c (no shorter plan leaves it)."""
    guide_bias: float = Field(default=0.3, ge=0.0, le=1.0)
    """Once a solution exists, this fraction of the sampled tip positions is drawn near it
    (gaussian, 4 mm) so the search refines around the incumbent; 0 = uniform sampling."""
    max_detour: float | None = Field(default=None, ge=0.0, le=1.0)
    """Force objective: accept only plans at most (1 + max_detour) times as long as the
    shortest plan that a length search (the reference) found (0.001 = 0.1% longer). The
    reference runs alone for at least 40 ms, until its shortest plan gained less than
    max_detour over the last half of that time (that plan is the first solution), then
    alternates with the force search until it has had ``detour_reference_share`` of the time
    limit; until then plans may be no longer than its shortest plan so far. Trades force
    reduction where the gentlest route is a detour. None = no cap (the paper's force planner:
    the lowest peak force whatever the length)."""
    detour_reference_share: float = Field(default=0.05, gt=0.0, lt=1.0)
    """Share of the time limit given to the length search that sets ``max_detour``'s reference
    (on the random-sphere benchmark the length planner's plan after 0.04 s is on average
    0.055% longer than after 10 s, after 0.5 s 0.013%: 89 environments)."""
    polish_moves: int = Field(default=400, ge=0, le=1_000_000)
    """Random local moves (shift or delete one waypoint) tried on each found plan before it is
    reported, more for plans that took long to find (up to 8x); a move is kept only if every
    planning rule still holds and the plan improves (force: lower peak force, or equal peak
    force and shorter; length: shorter). 0 = report plans exactly as RG-RRT found them."""


class PlanningProblem(_Model):
    """One planning job (the anatomy's meshes travel separately, see ``PlanningScene``)."""

    workspace: Workspace
    spheres: list[SphereObstacle] = Field(default_factory=list, max_length=100_000)
    target: Target
    insertion: InsertionSite
    needle: Needle = Field(default_factory=Needle)
    objective: Literal["force", "length"] = "force"
    friction: FrictionParameters | None = None
    """Force-model parameters; required for ``objective="force"``; with ``length`` they are
    used only to report each plan's force."""
    tissues: NamedTissues | None = None
    """Named tissues over ``friction`` (its default tissue): a tissue table. With an anatomy
    that has tissue regions, every solution is also evaluated along its tissues
    (``Solution.tissues``); the search itself optimises the default tissue's force."""
    time_limit_s: float = Field(default=10.0, gt=0.0, le=86_400.0)
    epsilon: float = Field(default=1e-4, gt=0.0, le=10.0)
    seed: int = Field(default=0, ge=0, le=2**63 - 1)
    options: PlannerOptions = Field(default_factory=PlannerOptions)
    frame: Literal["LPS", "RAS"] = "LPS"
    """Patient frame of every point and direction above (docs/formats.md): ``LPS`` (DICOM,
    the default) or ``RAS`` (NIfTI world, Slicer's display frame). A RAS problem is turned
    into LPS on submission (x and y negated); the stored problem and all results are LPS."""

    @model_validator(mode="after")
    def _consistent(self) -> PlanningProblem:
        if self.objective == "force" and self.friction is None:
            raise ValueError("objective 'force' needs friction parameters")
        if self.tissues:
            if self.friction is None:
                raise ValueError("tissues need friction parameters (the default tissue)")
            tissue_table(self.friction.to_model(), self.tissues)
        if self.objective != "force" and self.options.max_detour is not None:
            raise ValueError("options.max_detour applies to the force objective only")
        lo, hi = self.workspace.min_mm, self.workspace.max_mm
        for label, p in (
            ("target.position_mm", self.target.position_mm),
            ("insertion.position_mm", self.insertion.position_mm),
        ):
            if not all(a <= x <= b for a, x, b in zip(lo, p, hi, strict=True)):
                raise ValueError(f"{label} {tuple(p)} lies outside the workspace")
        return self


def _label_word(text: str) -> str:
    if not (text.isascii() and text.isdigit() and 0 <= int(text) <= 0xFFFF):
        raise ValueError("a label is a binary STL attribute word: a decimal integer 0-65535")
    return str(int(text))


LabelWord = Annotated[str, AfterValidator(_label_word)]
"""A binary STL attribute word written as a decimal string (a JSON object key)."""


class MeshRef(_Model):
    """A mesh file named by a CLI scene (the HTTP API uploads meshes instead)."""

    path: str = Field(min_length=1, max_length=4096)
    """Relative paths are resolved against the scene file's directory."""
    role: Literal["obstacle", "boundary", "tissue"] = "obstacle"
    structure: str = Field(min_length=1, max_length=200)
    tissue: str | None = Field(default=None, min_length=1, max_length=64)
    """For ``role: tissue``: the tissue inside the closed surface (default: ``structure``)."""
    label_names: dict[LabelWord, Annotated[str, Field(min_length=1, max_length=200)]] | None = (
        Field(default=None, max_length=64)
    )
    """Names of the binary STL attribute words (e.g. ``{"1": "vessels", "2": "airways"}``):
    each label becomes a structure of its own (an ``insertion.entry_structure`` may name
    one). Every label the file uses needs a name; a label whose triangles are open on their
    own must be part of the file's closed surface, which then gives its inside."""


class PlanningScene(PlanningProblem):
    """``capstan plan SCENE.json``: the problem with spheres inline and meshes as file paths."""

    meshes: list[MeshRef] = Field(default_factory=list, max_length=1000)


# ---------------------------------------------------------------- results


class SegmentCommands(_Model):
    """What the robot does to execute one segment.

    ``bevel_angle_change_rad``: signed rotation of the bevel about the tangent, at the
    segment's start, from the bevel's current direction (carried along the path; the first
    curved segment is measured from ``Solution.reference_bevel_direction``) to
    ``bend_direction``; 0 for straight segments. ``duty_cycle`` = k / kappa_max (fraction of
    time not spinning); ``spinning`` is True when the needle spins at all (duty cycle < 1).
    """

    bevel_angle_change_rad: float
    duty_cycle: float = Field(ge=0.0, le=1.0)
    spinning: bool


class SegmentOut(_Model):
    start_position_mm: Vec3
    start_tangent: Vec3
    bend_direction: Vec3
    """Unit vector from the segment's start toward its centre of curvature; zero if straight."""
    length_mm: float = Field(ge=0.0)
    curvature_per_mm: float = Field(ge=0.0)
    commands: SegmentCommands


class Cost(_Model):
    max_normal_force_mN_per_mm: float | None
    """Peak modelled shaft-to-tissue normal force; None without friction parameters."""
    length_mm: float
    min_clearance_mm: float | None
    """Smallest distance from the needle's surface to any obstacle surface, over the whole
    path (structures exempt near the entry are excluded during their exemption); None if
    the scene has no obstacles."""


class ForceProfile(_Model):
    """Axial force and normal force along the final shape, base -> tip, at segment ends."""

    s_mm: list[float]
    n_mN: list[float]
    normal_force_mN_per_mm: list[float]


class StructureClearance(_Model):
    structure: str
    role: Literal["obstacle", "boundary", "sphere"]
    min_clearance_mm: float
    """Over the whole path (needle surface to structure surface; for a boundary, to the
    inside of the closed surface)."""
    min_clearance_after_exemption_mm: float
    """Over the path beyond the entry exemption length (equals the above when not exempt)."""


class TissueIntervalOut(_Model):
    """The tissue on [s_start_mm, s_end_mm] of the path's arc length (base s = 0)."""

    s_start_mm: float
    s_end_mm: float
    tissue: str


class SolutionTissues(_Model):
    """A certified solution evaluated along the tissues it runs through (the anatomy's
    tissue regions, the plan's tissue table). The planner's search optimised the default
    tissue's force (``Cost``); these figures re-evaluate the same path tissue by tissue."""

    intervals: list[TissueIntervalOut]
    """Contiguous, base -> tip, from s = 0 to the path's length; ``default`` outside every
    region."""
    max_normal_force_mN_per_mm: float
    """Peak modelled normal force with each tissue's parameters where the path is in it."""
    force_margin: float | None
    """Peak over s of f_perp(s) / f_shear(tissue at s); above 1 the model predicts the shaft
    shears through tissue. None if a tissue on the path has no ``shear_force_mN_per_mm``."""
    tip_tissue: str
    """The tissue at the tip, whose pierce force F_p applies."""


class Solution(_Model):
    index: int = Field(ge=0)
    """0, 1, 2, ... in the order found; each strictly improves on the previous one."""
    found_at_s: float = Field(ge=0.0)
    iteration: int = Field(ge=0)
    objective: Literal["force", "length"]
    segments: list[SegmentOut]
    points_mm: list[Vec3]
    """Dense polyline base -> tip, spacing <= 0.5 mm."""
    cost: Cost
    profile: ForceProfile | None
    clearance_per_structure: list[StructureClearance]
    nearest_structure: str | None = None
    """The obstacle (structure or sphere) closest to the needle, exemptions applied."""
    entry_point_mm: Vec3
    insertion_direction: Vec3
    insertion_angle_deg: float | None
    """Angle between the insertion direction used and ``InsertionSite.direction`` (None if free)."""
    reference_bevel_direction: Vec3
    """Bevel direction at insertion (perpendicular to the insertion direction)."""
    certified: bool = True
    """Always True: a plan failing the independent re-check is never reported."""
    frame: Literal["LPS"] = "LPS"
    """Every point and direction of a solution is in LPS millimetres, whatever the frame
    the problem was posted in."""
    tissues: SolutionTissues | None = None
    """Tissue-aware evaluation; None unless the plan has a tissue table and its anatomy has
    tissue regions."""


class Progress(_Model):
    elapsed_s: float
    iterations: int
    restarts: int
    solution_count: int
    best_max_normal_force_mN_per_mm: float | None
    best_length_mm: float | None
    tree_size: int = 0
    round: int = 0
    """Round of Algorithm 1 (number of cost bounds tried so far)."""


class PlanOutcome(_Model):
    status: Literal["succeeded", "no_solution", "cancelled"]
    """``succeeded`` if at least one solution was found and the job ran to its time limit;
    ``cancelled`` if stopped on request (``solutions`` keeps what was found)."""
    message: str
    solutions: list[Solution]
    progress: Progress
