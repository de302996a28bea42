"""Friction model parameters (docs/science.md, single and double models)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from services.forcemodel import kernels

DEFAULT_KAPPA_MAX_PER_MM = 0.02
"""The paper's measured maximum curvature of the needle (1/mm)."""

ModelKind = Literal["single", "double"]


def _check_finite(name: str, value: float) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name} must be a number, got {type(value).__name__}")
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")


def _check_positive(name: str, value: float) -> None:
    _check_finite(name, value)
    if not value > 0.0:
        raise ValueError(f"{name} must be > 0, got {value!r}")


def _check_non_negative(name: str, value: float) -> None:
    _check_finite(name, value)
    if not value >= 0.0:
        raise ValueError(f"{name} must be >= 0, got {value!r}")


@dataclass(frozen=True)
class FrictionModel:
    """Parameters of the single- or double-parameter kinetic friction model.

    For ``kind == "single"`` the rot and norot fields must be equal (one parameter set for
    the whole insertion); :meth:`single` builds that. Units: forces mN, f_c mN/mm,
    curvature 1/mm. ``shear_force_mN_per_mm`` is the f_shear threshold above which the
    shaft is predicted to shear through tissue (None if unknown).
    """

    kind: ModelKind
    pierce_force_rot_mN: float
    pierce_force_norot_mN: float
    mu_rot: float
    mu_norot: float
    f_c_rot_mN_per_mm: float
    f_c_norot_mN_per_mm: float
    kappa_max_per_mm: float = DEFAULT_KAPPA_MAX_PER_MM
    shear_force_mN_per_mm: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("single", "double"):
            raise ValueError(f"kind must be 'single' or 'double', got {self.kind!r}")
        _check_positive("pierce_force_rot_mN", self.pierce_force_rot_mN)
        _check_positive("pierce_force_norot_mN", self.pierce_force_norot_mN)
        _check_non_negative("mu_rot", self.mu_rot)
        _check_non_negative("mu_norot", self.mu_norot)
        _check_non_negative("f_c_rot_mN_per_mm", self.f_c_rot_mN_per_mm)
        _check_non_negative("f_c_norot_mN_per_mm", self.f_c_norot_mN_per_mm)
        _check_positive("kappa_max_per_mm", self.kappa_max_per_mm)
        if self.shear_force_mN_per_mm is not None:
            _check_positive("shear_force_mN_per_mm", self.shear_force_mN_per_mm)
        if self.kind == "single" and (
            self.pierce_force_rot_mN != self.pierce_force_norot_mN
            or self.mu_rot != self.mu_norot
            or self.f_c_rot_mN_per_mm != self.f_c_norot_mN_per_mm
        ):
            raise ValueError(
                "a single-parameter model needs equal rot and norot values "
                "(use FrictionModel.single or kind='double')"
            )

    @classmethod
    def single(
        cls,
        pierce_force_mN: float,
        mu: float,
        f_c_mN_per_mm: float,
        *,
        kappa_max_per_mm: float = DEFAULT_KAPPA_MAX_PER_MM,
        shear_force_mN_per_mm: float | None = None,
    ) -> FrictionModel:
        """One (F_p, mu, f_c) for the whole insertion."""
        return cls(
            kind="single",
            pierce_force_rot_mN=pierce_force_mN,
            pierce_force_norot_mN=pierce_force_mN,
            mu_rot=mu,
            mu_norot=mu,
            f_c_rot_mN_per_mm=f_c_mN_per_mm,
            f_c_norot_mN_per_mm=f_c_mN_per_mm,
            kappa_max_per_mm=kappa_max_per_mm,
            shear_force_mN_per_mm=shear_force_mN_per_mm,
        )

    @classmethod
    def double(
        cls,
        pierce_force_rot_mN: float,
        pierce_force_norot_mN: float,
        mu_rot: float,
        mu_norot: float,
        f_c_rot_mN_per_mm: float,
        f_c_norot_mN_per_mm: float,
        *,
        kappa_max_per_mm: float = DEFAULT_KAPPA_MAX_PER_MM,
        shear_force_mN_per_mm: float | None = None,
    ) -> FrictionModel:
        """Separate parameters for a spinning (rot) and a non-spinning (norot) needle."""
        return cls(
            kind="double",
            pierce_force_rot_mN=pierce_force_rot_mN,
            pierce_force_norot_mN=pierce_force_norot_mN,
            mu_rot=mu_rot,
            mu_norot=mu_norot,
            f_c_rot_mN_per_mm=f_c_rot_mN_per_mm,
            f_c_norot_mN_per_mm=f_c_norot_mN_per_mm,
            kappa_max_per_mm=kappa_max_per_mm,
            shear_force_mN_per_mm=shear_force_mN_per_mm,
        )

    @property
    def is_double(self) -> bool:
        return self.kind == "double"

    def with_kappa_max(self, kappa_max_per_mm: float) -> FrictionModel:
        """Same friction parameters, another needle curvature limit."""
        return dataclasses.replace(self, kappa_max_per_mm=kappa_max_per_mm)

    def with_shear_force(self, shear_force_mN_per_mm: float | None) -> FrictionModel:
        return dataclasses.replace(self, shear_force_mN_per_mm=shear_force_mN_per_mm)

    def kernel_params(self) -> np.ndarray:
        """Fresh float64 parameter vector for :mod:`services.forcemodel.kernels`."""
        params = np.empty(kernels.N_PARAMS, dtype=np.float64)
        params[kernels.P_FP_ROT] = self.pierce_force_rot_mN
        params[kernels.P_MU_ROT] = self.mu_rot
        params[kernels.P_FC_ROT] = self.f_c_rot_mN_per_mm
        params[kernels.P_FP_NOROT] = self.pierce_force_norot_mN
        params[kernels.P_MU_NOROT] = self.mu_norot
        params[kernels.P_FC_NOROT] = self.f_c_norot_mN_per_mm
        params[kernels.P_KAPPA_MAX] = self.kappa_max_per_mm
        params[kernels.P_IS_DOUBLE] = 1.0 if self.is_double else 0.0
        return params
