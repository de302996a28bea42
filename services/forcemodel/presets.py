"""The paper's fitted parameter sets (Table 1; docs/science.md, presets), by name.

The table gives the products mu * f_c; f_c is derived per chain as (mu f_c) / mu.
"""

from __future__ import annotations

from services.forcemodel.model import DEFAULT_KAPPA_MAX_PER_MM, FrictionModel

_TABLE_1: dict[str, tuple[float, float, float, float, float, float, float]] = {
    # name: (F_p,rot, F_p,norot, mu_rot, mu_norot, mu_rot f_c, mu_norot f_c, f_shear)
    "force-single": (122.0, 122.0, 0.0371, 0.0371, 9.48, 9.48, 13.2),
    "force-double": (123.5, 123.5, 0.000258, 0.000276, 9.27, 9.98, 13.1),
    "shear-single": (438.5, 438.5, 0.287, 0.287, 4.99, 4.99, 17.6),
    "shear-double": (82.8, 171.4, 0.232, 0.248, 11.07, 11.83, 17.6),
}


def _build(name: str) -> FrictionModel:
    fp_rot, fp_norot, mu_rot, mu_norot, mufc_rot, mufc_norot, f_shear = _TABLE_1[name]
    fc_rot = mufc_rot / mu_rot
    fc_norot = mufc_norot / mu_norot
    if name.endswith("-single"):
        return FrictionModel.single(
            fp_rot,
            mu_rot,
            fc_rot,
            kappa_max_per_mm=DEFAULT_KAPPA_MAX_PER_MM,
            shear_force_mN_per_mm=f_shear,
        )
    return FrictionModel.double(
        fp_rot,
        fp_norot,
        mu_rot,
        mu_norot,
        fc_rot,
        fc_norot,
        kappa_max_per_mm=DEFAULT_KAPPA_MAX_PER_MM,
        shear_force_mN_per_mm=f_shear,
    )


PRESETS: dict[str, FrictionModel] = {name: _build(name) for name in _TABLE_1}
"""Preset name -> model (kappa_max 0.02 /mm, f_shear from Table 1)."""

PRESET_NAMES: tuple[str, ...] = tuple(PRESETS)


def get_preset(name: str) -> FrictionModel:
    """Preset by name (case-insensitive, '_' accepted for '-'); ValueError if unknown."""
    key = name.strip().lower().replace("_", "-")
    try:
        return PRESETS[key]
    except KeyError:
        raise ValueError(
            f"unknown parameter set {name!r}; choose one of: {', '.join(PRESET_NAMES)}"
        ) from None
