"""Procedural, seeded thoracic phantom for lung-biopsy planning.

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
:func:`export_phantom`. The modules, from the bottom up:

* :mod:`.constants`: the anatomical numbers and the package's literal types;
* :mod:`.geometry`: vectors, frames, star-shaped surface meshing, distance queries (fcl);
* :mod:`.shapes`: the implicit lung and torso shapes, volume sampling, the skin layer;
* :mod:`.trees`: the branching trees (growth, Murray's law, watertight tube meshes);
* :mod:`.ribs`: the ribs swept through the chest wall;
* :mod:`.scene`: the generated phantom and the planning scenes it hands out;
* :mod:`.sites`: percutaneous insertion sites and transbronchial poses;
* :mod:`.generate`: the whole build, stage by stage;
* :mod:`.export`: mesh files, scenes and a manifest on disk.
"""

from services.anatomy.phantom.constants import (
    MIN_CHEST_WALL_MM,
    SKIN_THICKNESS_MM,
    TRANSBRONCHIAL_ANGLE_DEG,
    TRANSBRONCHIAL_DEPTH_MM,
    TRANSBRONCHIAL_TOLERANCE_DEG,
    EntryMode,
    StructureKind,
)
from services.anatomy.phantom.export import export_phantom
from services.anatomy.phantom.generate import generate_lung_phantom
from services.anatomy.phantom.geometry import segment_segment_distance
from services.anatomy.phantom.scene import (
    LungPhantom,
    PercutaneousSite,
    PhantomExport,
    PhantomStructure,
    TransbronchialPose,
    Tumour,
)
from services.anatomy.phantom.trees import BranchTable

__all__ = [
    "MIN_CHEST_WALL_MM",
    "SKIN_THICKNESS_MM",
    "TRANSBRONCHIAL_ANGLE_DEG",
    "TRANSBRONCHIAL_DEPTH_MM",
    "TRANSBRONCHIAL_TOLERANCE_DEG",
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
