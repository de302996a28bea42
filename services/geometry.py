"""Small geometry helpers shared by the numerical core's packages.

The planner, the certifier and the phantom generator all need the same frames; keeping them
here lets each package use them without importing another package's internals (the core's
packages import each other in one direction only: planning -> anatomy -> forcemodel).
"""

from __future__ import annotations

import numpy as np

__all__ = ["perpendicular_frame_np"]


def perpendicular_frame_np(a: np.ndarray, first_axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The frame of :func:`services.planning.arcs.perpendicular_frame` for numpy callers:
    arrays (e2, e3).

    ``first_axis`` is the helper axis tried first, the next one cyclically the fallback
    (0: x then y, as in the kernel; 2: z then x). Numpy arithmetic (division by the norm),
    not the kernel's, so the numpy code this replaced keeps its last bits (phantom meshes
    stay byte-identical).
    """
    a = np.asarray(a, dtype=np.float64)
    h = np.zeros(3)
    h[first_axis if abs(a[first_axis]) < 0.9 else (first_axis + 1) % 3] = 1.0
    e2 = np.cross(a, h)
    e2 = e2 / np.linalg.norm(e2)
    return e2, np.cross(a, e2)
