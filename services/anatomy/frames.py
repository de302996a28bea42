"""Patient coordinate frames: everything inside Capstan is LPS millimetres.

LPS (x to the patient's Left, y Posterior, z Superior) is the DICOM patient frame and the
one 3D Slicer stores segmentations in; RAS (Right, Anterior, Superior) is the NIfTI world
frame and what Slicer shows. The two differ by a half turn about the superior axis (x and y
negated), a proper rotation: surfaces keep their orientation and distances do not change.

Inputs that say they are RAS are converted here once, at the edge (upload, problem
submission, command line), so stored meshes, planning and every response are in LPS. Keeping
the conversion in one module means every path applies the same sign rule.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import numpy.typing as npt

from schemas.planning import PlanningProblem

Frame = Literal["LPS", "RAS"]
FRAMES: tuple[Frame, ...] = ("LPS", "RAS")
CANONICAL_FRAME: Frame = "LPS"

_RAS_SIGNS = np.array([-1.0, -1.0, 1.0])

__all__ = [
    "CANONICAL_FRAME",
    "FRAMES",
    "Frame",
    "from_lps",
    "problem_to_lps",
    "ras_lps_matrix",
    "to_lps",
]


def _signs(frame: str) -> npt.NDArray[np.float64] | None:
    if frame == "LPS":
        return None
    if frame == "RAS":
        return _RAS_SIGNS
    raise ValueError(f"unknown coordinate frame {frame!r} (use one of {', '.join(FRAMES)})")


def to_lps(points_mm: npt.ArrayLike, frame: str) -> npt.NDArray[np.float64]:
    """Points or directions (..., 3) given in ``frame``, in LPS (a new array)."""
    arr = np.array(points_mm, dtype=np.float64)
    signs = _signs(frame)
    if signs is not None:
        arr = arr * signs
    return arr


def from_lps(points_mm: npt.ArrayLike, frame: str) -> npt.NDArray[np.float64]:
    """LPS points or directions (..., 3) expressed in ``frame`` (a new array).

    The half turn is its own inverse, so this is the same sign rule as :func:`to_lps`; it
    has its own name so callers say which way they convert.
    """
    return to_lps(points_mm, frame)


def ras_lps_matrix() -> npt.NDArray[np.float64]:
    """The 4x4 homogeneous matrix taking RAS to LPS (and back)."""
    return np.diag([-1.0, -1.0, 1.0, 1.0])


def _vec(v: tuple[float, float, float], frame: str) -> tuple[float, float, float]:
    x, y, z = to_lps(v, frame).tolist()
    return (x, y, z)


def problem_to_lps(problem: PlanningProblem, frame: str) -> PlanningProblem:
    """``problem`` with every point, direction and the workspace box moved into LPS.

    The workspace is an axis-aligned box in either frame (the half turn maps axes to axes),
    so its corners are re-sorted after the sign change. The copy is not re-validated: a
    sign change keeps every validated value valid (unit vectors stay unit, bit for bit), so
    a problem posted in RAS plans exactly like the same problem posted in LPS.
    """
    if _signs(frame) is None:
        return problem.model_copy(update={"frame": CANONICAL_FRAME})
    ws = problem.workspace
    a, b = to_lps(ws.min_mm, frame), to_lps(ws.max_mm, frame)
    lo = tuple(float(v) for v in np.minimum(a, b))
    hi = tuple(float(v) for v in np.maximum(a, b))
    target = problem.target
    ins = problem.insertion
    return problem.model_copy(
        update={
            "frame": CANONICAL_FRAME,
            "workspace": ws.model_copy(update={"min_mm": lo, "max_mm": hi}),
            "spheres": [
                s.model_copy(update={"center_mm": _vec(s.center_mm, frame)})
                for s in problem.spheres
            ],
            "target": target.model_copy(
                update={
                    "position_mm": _vec(target.position_mm, frame),
                    "approach_direction": None
                    if target.approach_direction is None
                    else _vec(target.approach_direction, frame),
                }
            ),
            "insertion": ins.model_copy(
                update={
                    "position_mm": _vec(ins.position_mm, frame),
                    "direction": None if ins.direction is None else _vec(ins.direction, frame),
                    "candidates_mm": [_vec(c, frame) for c in ins.candidates_mm],
                }
            ),
        }
    )
