"""Shaft-to-tissue force model (docs/science.md, force model): pure numpy/numba, no I/O."""

from services.forcemodel.evaluate import (
    ForceEvaluation,
    ForceProfile,
    GeneralProfile,
    evaluate,
    general_profile,
    insertion_force_curve,
    peak_normal_force,
    shear_depth,
)
from services.forcemodel.model import DEFAULT_KAPPA_MAX_PER_MM, FrictionModel
from services.forcemodel.path import SegmentPath
from services.forcemodel.presets import PRESET_NAMES, PRESETS, get_preset
from services.forcemodel.tissues import (
    DEFAULT_TISSUE,
    TissueEvaluation,
    TissueInterval,
    TissueTable,
    evaluate_tissues,
)

__all__ = [
    "DEFAULT_KAPPA_MAX_PER_MM",
    "DEFAULT_TISSUE",
    "PRESETS",
    "PRESET_NAMES",
    "ForceEvaluation",
    "ForceProfile",
    "FrictionModel",
    "GeneralProfile",
    "SegmentPath",
    "TissueEvaluation",
    "TissueInterval",
    "TissueTable",
    "evaluate",
    "evaluate_tissues",
    "general_profile",
    "get_preset",
    "insertion_force_curve",
    "peak_normal_force",
    "shear_depth",
]
