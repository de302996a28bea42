"""The generated phantom (:class:`LungPhantom`) and the planning scenes it hands out."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import trimesh

from services.anatomy.phantom.constants import (
    TRANSBRONCHIAL_TOLERANCE_DEG,
    EntryMode,
    Role,
    Side,
    StructureKind,
)
from services.anatomy.phantom.geometry import FloatArray, vec
from services.anatomy.phantom.trees import BranchTable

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
                "position_mm": vec(best.skin_point_mm),
                "direction": vec(best.direction),
                "max_angle_deg": 30.0,
                "candidates_mm": [vec(s.skin_point_mm) for s in near],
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
                "position_mm": vec(pose.position_mm),
                "direction": vec(pose.direction),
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
            "workspace": {"min_mm": vec(lo), "max_mm": vec(hi)},
            "spheres": [],
            "target": {
                "position_mm": vec(self.tumour.centre_mm),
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
