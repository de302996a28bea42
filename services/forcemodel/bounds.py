"""Plausible ranges of the friction parameters (docs/science.md, plausible ranges).

The wire contract refuses values outside them and the fits search only inside them, so a
fitted set can always be posted back. They are deliberately generous, about a factor 100
around the presets of :mod:`services.forcemodel.presets`: their job is to catch a value
typed in the wrong unit (N for mN is a factor 1000), not to judge a tissue.
"""

from __future__ import annotations

from typing import Final

PIERCE_FORCE_MIN_MN: Final = 0.5
"""Presets: 82.8 to 438.5 mN."""
PIERCE_FORCE_MAX_MN: Final = 1e5
MU_MAX: Final = 10.0
"""Presets: 0.000258 to 0.287 (dimensionless; 0 is the frictionless limit)."""
MU_F_C_MIN_MN_PER_MM: Final = 0.05
"""Lower bound of the product mu * f_c when it is not 0. Presets: 4.99 to 11.83 mN/mm.

The product is the friction per unit length of a straight shaft, what the data determine;
f_c alone is not (Force-Double's f_c is 36,000 mN/mm with mu 0.00026), so f_c gets only the
wide cap below and the unit check is on the product."""
MU_F_C_MAX_MN_PER_MM: Final = 1e4
F_C_MAX_MN_PER_MM: Final = 1e9
SHEAR_FORCE_MIN_MN_PER_MM: Final = 0.1
"""Presets: 13.1 to 17.6 mN/mm."""
SHEAR_FORCE_MAX_MN_PER_MM: Final = 2000.0


def _below(value: float, unit: str, low: float, big_unit: str) -> str:
    return (
        f"{value:g} {unit} is below the plausible minimum {low:g} {unit}: was it given in "
        f"{big_unit}? ({value:g} {big_unit} = {value * 1000:g} {unit})"
    )


def _above(value: float, unit: str, high: float, small_unit: str) -> str:
    return (
        f"{value:g} {unit} is above the plausible maximum {high:g} {unit}: was it given in "
        f"{small_unit}? ({value:g} {small_unit} = {value / 1000:g} {unit})"
    )


def pierce_force_problem(value_mN: float) -> str | None:
    """Why a pierce force is implausible (naming the likely unit mistake), or None."""
    if value_mN < PIERCE_FORCE_MIN_MN:
        return _below(value_mN, "mN", PIERCE_FORCE_MIN_MN, "N")
    if value_mN > PIERCE_FORCE_MAX_MN:
        return _above(value_mN, "mN", PIERCE_FORCE_MAX_MN, "µN")
    return None


def shear_force_problem(value_mN_per_mm: float) -> str | None:
    """Why an f_shear is implausible, or None."""
    if value_mN_per_mm < SHEAR_FORCE_MIN_MN_PER_MM:
        return _below(value_mN_per_mm, "mN/mm", SHEAR_FORCE_MIN_MN_PER_MM, "N/mm")
    if value_mN_per_mm > SHEAR_FORCE_MAX_MN_PER_MM:
        return _above(value_mN_per_mm, "mN/mm", SHEAR_FORCE_MAX_MN_PER_MM, "µN/mm")
    return None


def mu_problem(value: float) -> str | None:
    """Why a friction coefficient is implausible, or None."""
    if value > MU_MAX:
        return (
            f"{value:g} is above the plausible maximum {MU_MAX:g} for a friction coefficient "
            f"(dimensionless): was it given in percent? ({value:g} % = {value / 100:g})"
        )
    return None


def f_c_problem(value_mN_per_mm: float) -> str | None:
    """Why a squeezing pressure alone is implausible, or None."""
    if value_mN_per_mm > F_C_MAX_MN_PER_MM:
        return f"{value_mN_per_mm:g} mN/mm is above the plausible maximum {F_C_MAX_MN_PER_MM:g}"
    return None


def mu_f_c_problem(mu: float, f_c_mN_per_mm: float) -> str | None:
    """Why the friction per unit length mu * f_c is implausible, or None (0 is allowed)."""
    product = mu * f_c_mN_per_mm
    if product == 0.0:
        return None
    if product < MU_F_C_MIN_MN_PER_MM:
        return (
            f"mu * f_c = {product:g} mN/mm is below the plausible minimum "
            f"{MU_F_C_MIN_MN_PER_MM:g} mN/mm: was f_c given in N/mm? "
            f"({f_c_mN_per_mm:g} N/mm = {f_c_mN_per_mm * 1000:g} mN/mm)"
        )
    if product > MU_F_C_MAX_MN_PER_MM:
        return (
            f"mu * f_c = {product:g} mN/mm is above the plausible maximum "
            f"{MU_F_C_MAX_MN_PER_MM:g} mN/mm: was f_c given in µN/mm? "
            f"({f_c_mN_per_mm:g} µN/mm = {f_c_mN_per_mm / 1000:g} mN/mm)"
        )
    return None
