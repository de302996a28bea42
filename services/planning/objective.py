"""The planning objective as one strategy: what a plan costs, how low a cost can go, and the
bound the next plan must beat.

Algorithm 1 (docs/science.md, planner) is the same loop for both objectives; only these
three answers differ. Every layer that needs them (the anytime loop, the searches, the
certifier, the worker that stores solutions) asks :func:`objective_named` instead of
comparing the objective's name, so a third objective is one more instance here.

* ``force``: the peak normal force per unit length along the needle (mN/mm); no plan costs
  less than 0.
* ``length``: the insertion length (mm); no plan is shorter than the straight line from the
  target to the nearest insertion candidate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from services.planning import rgrrt

__all__ = ["FORCE", "LENGTH", "Objective", "ObjectiveName", "objective_named"]

ObjectiveName = Literal["force", "length"]


@dataclass(frozen=True)
class Objective:
    name: ObjectiveName
    kernel_code: float
    """The compiled search's code for it (``rgrrt.OBJ_*`` in the parameter vector)."""
    by_force: bool
    """The cost is the force model's peak, so a plan costs nothing without friction
    parameters; the length objective never evaluates forces."""
    informed_sampling: bool
    """Samples may be restricted to the ellipsoid of points through which a path can still
    beat the bound (sound for length only: a longer detour can carry a lower force)."""

    def cost(self, length_mm: float, max_normal_force_mN_per_mm: float | None) -> float | None:
        """A plan's cost from its length and peak force; None when it cannot be known (the
        force objective without a force model)."""
        return max_normal_force_mN_per_mm if self.by_force else length_mm

    def lower_bound(self, root_mm: np.ndarray, entries_mm: np.ndarray) -> float:
        """No plan from ``root_mm`` (the target) to any of ``entries_mm`` costs less."""
        if self.by_force:
            return 0.0
        return float(np.min(np.linalg.norm(entries_mm - root_mm[None, :], axis=1)))

    @staticmethod
    def next_bound(best_cost: float, epsilon: float) -> float:
        """Algorithm 1's bound update: the next plan must cost below ``best / (1 + eps)``."""
        if math.isinf(best_cost):
            return math.inf
        return best_cost / (1.0 + epsilon)


FORCE = Objective(name="force", kernel_code=rgrrt.OBJ_FORCE, by_force=True, informed_sampling=False)
LENGTH = Objective(
    name="length", kernel_code=rgrrt.OBJ_LENGTH, by_force=False, informed_sampling=True
)

_BY_NAME: dict[str, Objective] = {o.name: o for o in (FORCE, LENGTH)}


def objective_named(name: str) -> Objective:
    """The strategy for a problem's ``objective`` field (validated by the schema)."""
    try:
        return _BY_NAME[name]
    except KeyError:
        raise ValueError(
            f"unknown objective {name!r}; expected one of {sorted(_BY_NAME)}"
        ) from None
