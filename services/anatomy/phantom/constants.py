"""Anatomical numbers of the phantom (millimetres, degrees) and its literal types.

One place for every number that shapes the anatomy, so a reader can see what the phantom
assumes without reading the builders.
"""

from __future__ import annotations

import math
from typing import Literal

Role = Literal["obstacle", "boundary"]
StructureKind = Literal["skin", "pleura", "airway", "artery", "vein", "bone"]
Side = Literal["left", "right"]
EntryMode = Literal["percutaneous", "transbronchial"]
MeshFormat = Literal["stl", "ply"]

# ---------------------------------------------------------------- public figures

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

# ---------------------------------------------------------------- tree growth

GROWTH_SUBDIV = 4
"""Surface resolution (icosphere subdivisions) that growth and placement use whatever the
export ``detail``, so that detail changes the tessellation and never the anatomy."""
PLANE_ROTATIONS_DEG = (0.0, 25.0, -25.0, 50.0, -50.0, 80.0, -80.0, 110.0, -110.0, 140.0, -140.0)
"""Rotations of a branching plane tried, in order, when the first one collides."""
GROWTH_PRIORITY = {"airways": 1.8, "arteries": 1.4, "veins": 1.0}
"""Weights on a branch's territory share when trees compete for room: the airways are the
scaffold (and the bronchoscope's route), the arteries run with them, the veins fill in."""
GAP_TREE_PLEURA_MM = 1.0
"""Clearance of every branch from the pleura."""
GAP_SAME_TREE_MM = 0.5
"""Clearance between non-adjacent branches of one tree."""
GAP_OTHER_TREE_MM = 1.0
"""Clearance between branches of different trees (vessels never touch airways)."""
GAP_TUMOUR_MM = 3.0
"""Clearance of every branch from the tumour."""
CENTROID_PULL = 0.55
"""How far a child branch leans from Murray's optimal angle toward its territory's centre."""
MAX_BRANCH_COS = math.cos(math.radians(85.0))
"""A child branch is never more than 85 degrees off its parent."""
NEEDLE_CENTRELINE_CLEARANCE_MM = 1.5  # 1 mm OD needle / 2 + 1 mm clearance (docs/science.md)

# ---------------------------------------------------------------- lungs and chest wall

LUNG_RAY_MM = 400.0
"""Ray length when meshing a lung from its interior centre (longer than any lung)."""
LUNG_GRID_RAY_MM = 300.0
"""Radial extent of a lung's inside test."""
TORSO_RAY_MM = 600.0
"""Ray length when meshing the torso."""
CHEST_WALL_INFLATION_MM = 26.0
"""The torso starts this much (plus up to :data:`CHEST_WALL_INFLATION_JITTER_MM`) outside the
lungs' extent and is inflated until the chest wall is :data:`MIN_CHEST_WALL_MM` thick."""
CHEST_WALL_INFLATION_JITTER_MM = 8.0
POSTERIOR_WALL_THINNING_MM = 4.0
"""The back is this much closer to the lungs than the front (the spine side)."""
TORSO_CENTRE_BELOW_LUNGS_MM = 20.0
"""The torso's centre lies below the lungs' mid-height (the abdomen continues it)."""
TORSO_HEIGHT_MARGIN_MM = 60.0
"""Torso half-height beyond the lungs' half-height."""
CHEST_WALL_FIT_ATTEMPTS = 10

# ---------------------------------------------------------------- mediastinum and hila
# Positions are relative to the carina level (z = 0), x toward the patient's left.

HILUM_OFFSET_MM = (24.0, 8.0, -28.0)
"""A hilum: lateral distance from the lung's mediastinal plane, then y and z."""
HILUM_JITTER_MM = 2.0
TRACHEA_RADIUS_MM = 9.0
RIGHT_LUNG_FLOW_SHARE = 0.55
"""Share of the flow the right lung receives; main bronchus and pulmonary artery radii follow
by Murray's law (r^3 proportional to the flow)."""
CARINA_MM = (0.0, 12.0, 0.0)
CARINA_JITTER_MM = 1.5
TRACHEA_TOP_FROM_CARINA_MM = (0.0, -14.0, 110.0)
HILUM_BRONCHUS_LENGTH_MM = 30.0
"""The main bronchus continues this far past the hilum, laterally and slightly down."""
HILUM_BRONCHUS_TILT = (0.0, 0.1, -0.25)
"""Added to the lateral unit vector to give the intrapulmonary bronchus' direction."""
PULMONARY_TRUNK_RADIUS_MM = 10.0
PULMONARY_TRUNK_MM = ((8.0, -62.0, -58.0), (6.0, -38.0, -24.0))
"""The pulmonary trunk from the right ventricle to its bifurcation."""
PULMONARY_TRUNK_JITTER_MM = (2.0, 1.0)
PULMONARY_ARTERY_MID_MM = (28.0, -28.0)
"""Lateral distance and y of a pulmonary artery's mid point; z in
:data:`PULMONARY_ARTERY_MID_Z_MM` (the left artery arches higher, over the left bronchus)."""
PULMONARY_ARTERY_MID_Z_MM = {"right": -36.0, "left": -16.0}
PULMONARY_ARTERY_PAST_HILUM_MM = (38.0, -10.0, 10.0)
"""Where a pulmonary artery enters the lung, from its hilum (x lateral)."""
PULMONARY_ARTERY_JITTER_MM = 1.5
PULMONARY_VEIN_RADIUS_MM = 6.0
PULMONARY_VEIN_LEVELS_MM = (("veins_sup", 24.0), ("veins_inf", -30.0))
"""The superior and inferior pulmonary veins of each lung: height above or below the hilum."""
PULMONARY_VEIN_ORIGIN_MM = (12.0, 40.0, -53.0)
"""Where a vein leaves the left atrium (x lateral); its z moves by
:data:`PULMONARY_VEIN_ORIGIN_Z_PER_LEVEL` times the vein's level."""
PULMONARY_VEIN_ORIGIN_Z_PER_LEVEL = 0.55
PULMONARY_VEIN_STEM_MM = (6.0, 18.0)
"""A vein's stem from its hilum (x lateral, y); z is the vein's level."""
PULMONARY_VEIN_TIP_MM = (40.0, 26.0)
"""Where a vein enters the lung, from its hilum (x lateral, y); z is 1.1 x its level."""
PULMONARY_VEIN_TIP_Z_PER_LEVEL = 1.1

# ---------------------------------------------------------------- tumour

TUMOUR_RADIUS_MM = (7.0, 11.0)
"""Drawn uniformly: a 14-22 mm nodule, the size range where biopsy is usual."""
TUMOUR_CANDIDATES = 3000
TUMOUR_MIN_HILUM_DISTANCE_MM = 70.0
TUMOUR_MIN_HEIGHT_ABOVE_DOME_MM = 25.0
TUMOUR_MIN_LATERAL_FROM_HILUM_MM = 35.0
TUMOUR_MIN_DEPTH_MM = 30.0
"""Smallest depth below the pleura of the tumour's centre, plus half its radius: deep enough
that every route to it crosses parenchyma with vessels and airways around it."""

# ---------------------------------------------------------------- territories

TERRITORY_PLEURA_GAP_MM = 2.5
"""Points a tree's branches divide among themselves stay this far inside the pleura..."""
TERRITORY_TUMOUR_GAP_MM = 4.0
"""...and this far outside the tumour."""
