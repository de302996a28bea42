"""Domain form of experimental needle runs used for fitting (no HTTP, no Redis).

A run is one insertion of the needle robot: the commanded path over insertion depth
(piecewise-constant segments base -> tip, each with a curvature and a spinning state),
optional axial insertion-force samples and a shearing outcome. Invariants are checked on
construction so that the numerical code downstream never sees a malformed run.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Depth tolerance when checking samples/labels against the commanded path length.
DEPTH_TOLERANCE_MM = 1e-6


class ShearStatus(enum.StrEnum):
    """Shearing outcome of a run.

    ``unknown`` exists because "no shear depth given" is ambiguous: a force-only dataset
    says nothing about shearing and must not be read as "did not shear".
    """

    SHEARED = "sheared"
    NOT_SHEARED = "not_sheared"
    UNKNOWN = "unknown"


class RunValidationError(ValueError):
    """A run violates an invariant; ``field`` names the offending field (dotted path)."""

    def __init__(self, message: str, field: str, index: int | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.field = field
        self.index = index


def _as_float_array(values: Sequence[float] | FloatArray, name: str) -> FloatArray:
    arr = np.ascontiguousarray(np.asarray(values, dtype=np.float64))
    if arr.ndim != 1:
        raise RunValidationError(f"{name} must be a 1-D sequence", name)
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise RunValidationError(f"{name}[{bad[0]}] is not a finite number", name, int(bad[0]))
    return arr


@dataclass(frozen=True, eq=False)
class RunData:
    """One experimental (or synthetic) run, validated on construction.

    Arrays are copied and made read-only so a run cannot be mutated after validation.
    """

    run_id: str
    segment_length_mm: FloatArray
    segment_curvature_per_mm: FloatArray
    segment_spinning: BoolArray
    force_depth_mm: FloatArray | None = None
    force_mN: FloatArray | None = None
    shear_status: ShearStatus = ShearStatus.UNKNOWN
    shear_depth_mm: float | None = None
    final_depth_mm: float = field(default=math.nan)

    def __post_init__(self) -> None:
        if not self.run_id or len(self.run_id) > 200:
            raise RunValidationError("run_id must be a non-empty string of <= 200 chars", "run_id")
        lengths = _as_float_array(self.segment_length_mm, "segments.length_mm")
        curv = _as_float_array(self.segment_curvature_per_mm, "segments.curvature_per_mm")
        spin = np.ascontiguousarray(np.asarray(self.segment_spinning, dtype=np.bool_))
        if lengths.size == 0:
            raise RunValidationError("a run needs at least one segment", "segments")
        if not (lengths.size == curv.size == spin.size):
            raise RunValidationError("segment arrays differ in length", "segments")
        bad = np.flatnonzero(lengths <= 0.0)
        if bad.size:
            raise RunValidationError(
                f"segments[{bad[0]}].length_mm must be > 0", "segments.length_mm", int(bad[0])
            )
        bad = np.flatnonzero(curv < 0.0)
        if bad.size:
            raise RunValidationError(
                f"segments[{bad[0]}].curvature_per_mm must be >= 0",
                "segments.curvature_per_mm",
                int(bad[0]),
            )
        total = float(lengths.sum())
        depth: FloatArray | None = None
        force: FloatArray | None = None
        if (self.force_depth_mm is None) != (self.force_mN is None):
            raise RunValidationError(
                "force samples need both depth_mm and force_mN", "force_samples"
            )
        if self.force_depth_mm is not None and self.force_mN is not None:
            depth = _as_float_array(self.force_depth_mm, "force_samples.depth_mm")
            force = _as_float_array(self.force_mN, "force_samples.force_mN")
            if depth.size != force.size:
                raise RunValidationError(
                    "force_samples.depth_mm and force_mN differ in length", "force_samples"
                )
            if depth.size == 0:
                raise RunValidationError("force_samples must not be empty", "force_samples")
            bad = np.flatnonzero(depth < 0.0)
            if bad.size:
                raise RunValidationError(
                    f"force_samples.depth_mm[{bad[0]}] is negative",
                    "force_samples.depth_mm",
                    int(bad[0]),
                )
            bad = np.flatnonzero(depth > total + DEPTH_TOLERANCE_MM)
            if bad.size:
                raise RunValidationError(
                    f"force_samples.depth_mm[{bad[0]}] = {depth[bad[0]]:.6g} mm exceeds the "
                    f"commanded path length {total:.6g} mm",
                    "force_samples.depth_mm",
                    int(bad[0]),
                )
            bad = np.flatnonzero(np.diff(depth) < 0.0)
            if bad.size:
                raise RunValidationError(
                    f"force_samples.depth_mm[{bad[0] + 1}] decreases (depths must be "
                    "non-decreasing; retraction is not modelled)",
                    "force_samples.depth_mm",
                    int(bad[0] + 1),
                )
        status = ShearStatus(self.shear_status)
        shear = self.shear_depth_mm
        if status is ShearStatus.SHEARED:
            if shear is None:
                raise RunValidationError(
                    "shear_status 'sheared' requires shear_depth_mm", "shear_depth_mm"
                )
            shear = float(shear)
            if not math.isfinite(shear) or shear <= 0.0:
                raise RunValidationError("shear_depth_mm must be finite and > 0", "shear_depth_mm")
            if shear > total + DEPTH_TOLERANCE_MM:
                raise RunValidationError(
                    f"shear_depth_mm {shear:.6g} exceeds the commanded path length {total:.6g}",
                    "shear_depth_mm",
                )
        elif shear is not None:
            raise RunValidationError(
                f"shear_depth_mm given but shear_status is '{status.value}'", "shear_depth_mm"
            )
        final = float(self.final_depth_mm)
        if math.isnan(final):
            if shear is not None:
                final = shear
            elif depth is not None:
                final = float(depth[-1])
            else:
                final = total
        if not math.isfinite(final) or final <= 0.0 or final > total + DEPTH_TOLERANCE_MM:
            raise RunValidationError(
                f"final_depth_mm must be in (0, {total:.6g}]", "final_depth_mm"
            )
        if shear is not None and final < shear - DEPTH_TOLERANCE_MM:
            raise RunValidationError(
                "final_depth_mm is smaller than shear_depth_mm", "final_depth_mm"
            )
        if depth is not None and depth[-1] > final + DEPTH_TOLERANCE_MM:
            raise RunValidationError(
                "force samples extend beyond final_depth_mm", "force_samples.depth_mm"
            )
        if depth is None and status is ShearStatus.UNKNOWN:
            raise RunValidationError(
                "a run needs force samples or a shearing outcome (sheared/not_sheared)",
                "force_samples",
            )
        for arr in (lengths, curv, spin, depth, force):
            if arr is not None:
                arr.setflags(write=False)
        object.__setattr__(self, "segment_length_mm", lengths)
        object.__setattr__(self, "segment_curvature_per_mm", curv)
        object.__setattr__(self, "segment_spinning", spin)
        object.__setattr__(self, "force_depth_mm", depth)
        object.__setattr__(self, "force_mN", force)
        object.__setattr__(self, "shear_status", status)
        object.__setattr__(self, "shear_depth_mm", shear)
        object.__setattr__(self, "final_depth_mm", final)

    @property
    def path_length_mm(self) -> float:
        return float(self.segment_length_mm.sum())

    @property
    def has_forces(self) -> bool:
        return self.force_depth_mm is not None

    @property
    def sheared(self) -> bool:
        return self.shear_status is ShearStatus.SHEARED
