"""Patient coordinate frames: conversions between RAS and LPS.

Capstan plans in the anatomy's own frame, taken to be DICOM's patient frame LPS (x toward
the patient's left, y toward posterior, z toward superior), the frame CT-derived meshes and
RT structure sets use. 3D Slicer shows RAS (x right, y anterior): the same axes with x and y
negated, so the conversion is its own inverse.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import numpy.typing as npt

Frame = Literal["LPS", "RAS"]
FRAMES: tuple[Frame, ...] = ("LPS", "RAS")

_FLIP = {"LPS": np.array([1.0, 1.0, 1.0]), "RAS": np.array([-1.0, -1.0, 1.0])}


def to_lps(points_mm: npt.ArrayLike, frame: Frame) -> npt.NDArray[np.float64]:
    """Points (n, 3) or one point (3,) given in ``frame``, expressed in LPS."""
    if frame not in _FLIP:
        raise ValueError(f"unknown frame {frame!r}; use one of {', '.join(FRAMES)}")
    return np.asarray(points_mm, dtype=np.float64) * _FLIP[frame]


def from_lps(points_mm: npt.ArrayLike, frame: Frame) -> npt.NDArray[np.float64]:
    """LPS points expressed in ``frame`` (the inverse of :func:`to_lps`)."""
    return to_lps(points_mm, frame)
