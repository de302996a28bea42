"""Synthetic needle-robot runs from known parameters (docs/science.md, fitting).

Why: fits and rankings can only be checked end to end against data whose true parameters
are known. The generator mimics the paper's protocol: a 165 mm nitinol needle inserted at
5 mm/s, axial force sampled at 11 Hz with additive Gaussian sensor noise, a first straight
*spinning* segment of 10-100 mm, then duty-cycled segments (duty 70-95 %, curvature =
duty * kappa_max, commanded as not spinning), each run 150 mm long or stopped when it
shears. Shearing is the force model's own prediction (planner cost > f_shear), optionally
blurred by label noise; everything is drawn from one seeded generator, so a seed
reproduces a dataset bit for bit.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from services.fitting.runs import RunData, ShearStatus
from services.forcemodel.evaluate import insertion_force_curve, shear_depth
from services.forcemodel.model import FrictionModel
from services.forcemodel.path import SegmentPath
from services.forcemodel.presets import get_preset

DEFAULT_F_SHEAR_MN_PER_MM = 17.6


def _default_model() -> FrictionModel:
    return get_preset("shear-double")


@dataclass(frozen=True)
class SynthConfig:
    """How to simulate a dataset. Defaults follow the paper (docs/science.md, fitting)."""

    n_runs: int = 35
    seed: int = 0
    model: FrictionModel = field(default_factory=_default_model)
    #: Threshold for the predicted shear; defaults to the model's own, else 17.6 mN/mm.
    f_shear_mN_per_mm: float | None = None
    needle_length_mm: float = 165.0
    max_depth_mm: float = 150.0
    insertion_speed_mm_per_s: float = 5.0
    sample_rate_hz: float = 11.0
    force_noise_sd_mN: float = 10.0
    shear_label_sd_mm: float = 0.5
    straight_range_mm: tuple[float, float] = (10.0, 100.0)
    duty_range: tuple[float, float] = (0.70, 0.95)
    duty_segments_range: tuple[int, int] = (1, 3)
    min_segment_mm: float = 5.0
    stop_at_shear: bool = True
    #: Tissue variability: per-run log-normal factor (this coefficient of variation) on
    #: F_p, mu and f_c, so no single parameter set explains every run exactly.
    run_parameter_cv: float = 0.0

    def __post_init__(self) -> None:
        if not 1 <= self.n_runs <= 100_000:
            raise ValueError("n_runs must be in [1, 100000]")
        positives = {
            "needle_length_mm": self.needle_length_mm,
            "max_depth_mm": self.max_depth_mm,
            "insertion_speed_mm_per_s": self.insertion_speed_mm_per_s,
            "sample_rate_hz": self.sample_rate_hz,
            "min_segment_mm": self.min_segment_mm,
        }
        for name, value in positives.items():
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be finite and > 0")
        if self.max_depth_mm > self.needle_length_mm:
            raise ValueError("max_depth_mm cannot exceed the needle's flexible length")
        for name, value in (
            ("force_noise_sd_mN", self.force_noise_sd_mN),
            ("shear_label_sd_mm", self.shear_label_sd_mm),
            ("run_parameter_cv", self.run_parameter_cv),
        ):
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0")
        lo, hi = self.straight_range_mm
        if not (0.0 < lo <= hi and hi + self.min_segment_mm <= self.max_depth_mm):
            raise ValueError("straight_range_mm must satisfy 0 < lo <= hi < max_depth_mm")
        dlo, dhi = self.duty_range
        if not (0.0 < dlo <= dhi <= 1.0):
            raise ValueError("duty_range must satisfy 0 < lo <= hi <= 1")
        nlo, nhi = self.duty_segments_range
        if not (1 <= nlo <= nhi <= 50):
            raise ValueError("duty_segments_range must satisfy 1 <= lo <= hi <= 50")
        if self.f_shear_mN_per_mm is not None and not (
            math.isfinite(self.f_shear_mN_per_mm) and self.f_shear_mN_per_mm > 0.0
        ):
            raise ValueError("f_shear_mN_per_mm must be finite and > 0")

    @property
    def f_shear(self) -> float:
        if self.f_shear_mN_per_mm is not None:
            return self.f_shear_mN_per_mm
        if self.model.shear_force_mN_per_mm is not None:
            return self.model.shear_force_mN_per_mm
        return DEFAULT_F_SHEAR_MN_PER_MM

    def provenance(self) -> dict[str, Any]:
        """JSON-able description of how the data were made (goes into the dataset)."""
        out = asdict(self)
        out["model"] = asdict(self.model)
        out["f_shear_mN_per_mm"] = self.f_shear
        out["generator"] = "services.fitting.synthetic"
        return out


def _commanded_path(
    rng: np.random.Generator, cfg: SynthConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    kappa_max = cfg.model.kappa_max_per_mm
    straight = float(rng.uniform(*cfg.straight_range_mm))
    rest = cfg.max_depth_mm - straight
    n_max = max(1, min(cfg.duty_segments_range[1], int(rest // cfg.min_segment_mm)))
    n_duty = int(rng.integers(min(cfg.duty_segments_range[0], n_max), n_max + 1))
    # Split the rest into n_duty pieces of at least min_segment_mm each.
    slack = rest - n_duty * cfg.min_segment_mm
    cuts = np.sort(rng.uniform(0.0, slack, size=n_duty - 1))
    pieces = np.diff(np.concatenate([[0.0], cuts, [slack]])) + cfg.min_segment_mm
    duty = rng.uniform(cfg.duty_range[0], cfg.duty_range[1], size=n_duty)
    lengths = np.concatenate([[straight], pieces])
    lengths[-1] += cfg.max_depth_mm - lengths.sum()  # exact total despite rounding
    curvature = np.concatenate([[0.0], duty * kappa_max])
    spinning = np.concatenate([[True], np.zeros(n_duty, dtype=bool)])
    return lengths, curvature, spinning


def _run_model(rng: np.random.Generator, cfg: SynthConfig) -> FrictionModel:
    """The model that governs one run (the configured one, perturbed by tissue variability).

    The same factor multiplies the rot and norot values, so the ordering constraints of a
    double model survive the perturbation.
    """
    if cfg.run_parameter_cv == 0.0:
        return cfg.model
    sigma = math.sqrt(math.log1p(cfg.run_parameter_cv**2))
    f_fp, f_mu, f_fc = np.exp(sigma * rng.standard_normal(3) - 0.5 * sigma**2)
    m = cfg.model
    return dataclasses.replace(
        m,
        pierce_force_rot_mN=m.pierce_force_rot_mN * f_fp,
        pierce_force_norot_mN=m.pierce_force_norot_mN * f_fp,
        mu_rot=m.mu_rot * f_mu,
        mu_norot=m.mu_norot * f_mu,
        f_c_rot_mN_per_mm=m.f_c_rot_mN_per_mm * f_fc,
        f_c_norot_mN_per_mm=m.f_c_norot_mN_per_mm * f_fc,
    )


def simulate_run(rng: np.random.Generator, cfg: SynthConfig, run_id: str) -> RunData:
    """One run: commanded path, noisy F_ins samples up to the stop depth, shear label."""
    lengths, curvature, spinning = _commanded_path(rng, cfg)
    model = _run_model(rng, cfg)
    path = SegmentPath(length_mm=lengths, curvature_per_mm=curvature, spinning=spinning)
    true_shear = shear_depth(path, model, cfg.f_shear)
    spacing_mm = cfg.insertion_speed_mm_per_s / cfg.sample_rate_hz
    status = ShearStatus.NOT_SHEARED
    label: float | None = None
    stop = cfg.max_depth_mm
    if true_shear is not None:
        noisy = true_shear + cfg.shear_label_sd_mm * float(rng.standard_normal())
        label = float(np.clip(noisy, spacing_mm, cfg.max_depth_mm))
        status = ShearStatus.SHEARED
        if cfg.stop_at_shear:
            stop = label
    n_samples = math.floor(stop / spacing_mm + 1e-9)
    depth = spacing_mm * np.arange(1, n_samples + 1, dtype=np.float64)
    depth = depth[depth <= stop]
    clean = insertion_force_curve(path, model, depth)
    force = clean + cfg.force_noise_sd_mN * rng.standard_normal(depth.size)
    return RunData(
        run_id=run_id,
        segment_length_mm=lengths,
        segment_curvature_per_mm=curvature,
        segment_spinning=spinning,
        force_depth_mm=depth if depth.size else None,
        force_mN=force if depth.size else None,
        shear_status=status,
        shear_depth_mm=label,
        final_depth_mm=stop,
    )


def simulate_dataset(cfg: SynthConfig) -> list[RunData]:
    """``cfg.n_runs`` runs from one seeded generator (same seed, same runs)."""
    rng = np.random.default_rng(cfg.seed)
    width = max(3, len(str(cfg.n_runs)))
    return [simulate_run(rng, cfg, f"run-{i + 1:0{width}d}") for i in range(cfg.n_runs)]
