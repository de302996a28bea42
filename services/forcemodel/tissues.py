"""Tissue-aware force evaluation: per-tissue friction parameters along the needle.

A biopsy needle crosses several tissues (chest or airway wall, parenchyma, a fissure, the
tumour), each with its own mu, f_c, F_p and f_shear. The model's general solution
(docs/science.md, tissue along the needle) stays in closed form as long as the parameters
are constant on each piece, so the path is cut at every tissue boundary and the existing
per-segment step is applied piece by piece. F_p is the force that pierces the tissue *at
the tip*, so it comes from the tissue the tip is in.

With a single tissue along the whole path nothing is cut and the evaluation is the very
same arithmetic as :func:`services.forcemodel.evaluate.evaluate` with that tissue's model.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from services.forcemodel.evaluate import (
    DEFAULT_SAMPLES_PER_MM,
    ForceEvaluation,
    evaluate_arrays,
)
from services.forcemodel.model import FrictionModel
from services.forcemodel.path import SegmentPath

DEFAULT_TISSUE = "default"
"""Name of the table's default entry: the tissue wherever no other one is named."""
MAX_TISSUES = 64
"""Named entries per table; a thorax has a handful of tissues, not hundreds."""
BOUNDARY_SNAP_MM = 1e-9
"""A tissue boundary this close to a segment end is taken at that end (no sliver piece)."""
END_TOLERANCE = 1e-9
"""Relative tolerance between the last interval's end and the path's summed length."""

_NAME = re.compile(r"^[a-z0-9][a-z0-9._-]{0,63}$")


def is_valid_tissue_name(name: str) -> bool:
    """1-64 chars of lowercase letters, digits, '.', '_' or '-', starting alphanumeric."""
    return isinstance(name, str) and _NAME.fullmatch(name) is not None


@dataclass(frozen=True)
class TissueTable:
    """A default friction model plus named per-tissue models.

    All entries share the model kind (single or double) and the needle's curvature limit
    kappa_max: the double model's chain classification is a property of the needle and its
    duty cycle, not of the tissue, so it must not change at a tissue boundary.
    """

    default: FrictionModel
    tissues: Mapping[str, FrictionModel] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.default, FrictionModel):
            raise ValueError("the default tissue entry must be a FrictionModel")
        if len(self.tissues) > MAX_TISSUES:
            raise ValueError(f"a tissue table has at most {MAX_TISSUES} named tissues")
        for name, model in self.tissues.items():
            if not is_valid_tissue_name(name):
                raise ValueError(
                    f"tissue name {name!r} must be 1-64 chars of lowercase letters, digits, "
                    "'.', '_' or '-', starting with a letter or digit"
                )
            if name == DEFAULT_TISSUE:
                raise ValueError(
                    f"'{DEFAULT_TISSUE}' is the table's default entry, not a named tissue"
                )
            if not isinstance(model, FrictionModel):
                raise ValueError(f"tissue {name!r} must be a FrictionModel")
            if model.kind != self.default.kind:
                raise ValueError(
                    f"tissue {name!r} is a {model.kind} model but the default is "
                    f"{self.default.kind}; all entries of a table must be of one kind"
                )
            if model.kappa_max_per_mm != self.default.kappa_max_per_mm:
                raise ValueError(
                    f"tissue {name!r} has kappa_max_per_mm {model.kappa_max_per_mm!r} but "
                    f"the default has {self.default.kappa_max_per_mm!r}; kappa_max is the "
                    "needle's and must be the same in every entry"
                )
        object.__setattr__(self, "tissues", MappingProxyType(dict(self.tissues)))

    @classmethod
    def single(cls, model: FrictionModel) -> TissueTable:
        """A table with only the default entry (today's one-tissue evaluation)."""
        return cls(default=model)

    @property
    def names(self) -> tuple[str, ...]:
        """The default entry first, then the named tissues in table order."""
        return (DEFAULT_TISSUE, *self.tissues)

    def model_for(self, tissue: str) -> FrictionModel:
        """The model of one tissue; ValueError naming the known tissues if unknown."""
        if tissue == DEFAULT_TISSUE:
            return self.default
        try:
            return self.tissues[tissue]
        except KeyError:
            raise ValueError(
                f"unknown tissue {tissue!r}; the table has: {', '.join(self.names)}"
            ) from None


@dataclass(frozen=True)
class TissueInterval:
    """The tissue on [s_start_mm, s_end_mm] of arc length (base s = 0 toward the tip)."""

    s_start_mm: float
    s_end_mm: float
    tissue: str

    def __post_init__(self) -> None:
        for name in ("s_start_mm", "s_end_mm"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"{name} must be a number")
            if not math.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value!r}")
        if not self.s_end_mm > self.s_start_mm:
            raise ValueError(
                f"a tissue interval needs s_end_mm > s_start_mm, got "
                f"[{self.s_start_mm!r}, {self.s_end_mm!r}]"
            )
        if not isinstance(self.tissue, str):
            raise ValueError("tissue must be a name")


@dataclass(frozen=True, eq=False)
class TissueSplit:
    """A path cut at its tissue boundaries.

    ``pieces`` are the constant-parameter pieces base -> tip; ``piece_segment_index[i]``
    is the segment of the original path piece i lies on and ``piece_tissue[i]`` its tissue.
    """

    pieces: SegmentPath
    piece_segment_index: np.ndarray
    piece_tissue: tuple[str, ...]


def _merged(
    intervals: Sequence[TissueInterval], total_mm: float, table: TissueTable
) -> list[tuple[float, str]]:
    """Inner tissue boundaries as (s_mm, tissue distal of s), base first, same-tissue
    neighbours merged; the first entry is (0, tissue at the base)."""
    if not intervals:
        return [(0.0, DEFAULT_TISSUE)]
    for k, iv in enumerate(intervals):
        if not isinstance(iv, TissueInterval):
            raise ValueError(f"tissue interval {k} must be a TissueInterval")
        table.model_for(iv.tissue)
    if intervals[0].s_start_mm != 0.0:
        raise ValueError(
            f"the tissue intervals must start at s = 0 (the base), got {intervals[0].s_start_mm!r}"
        )
    for k in range(1, len(intervals)):
        if intervals[k].s_start_mm != intervals[k - 1].s_end_mm:
            raise ValueError(
                f"tissue interval {k} starts at {intervals[k].s_start_mm!r} but interval "
                f"{k - 1} ends at {intervals[k - 1].s_end_mm!r}; intervals must be contiguous "
                "and in order"
            )
    end = intervals[-1].s_end_mm
    if abs(end - total_mm) > END_TOLERANCE * max(1.0, total_mm):
        raise ValueError(
            f"the tissue intervals end at s = {end!r} but the path is {total_mm!r} mm long; "
            "they must cover the whole path"
        )
    out = [(0.0, intervals[0].tissue)]
    for iv in intervals[1:]:
        if iv.tissue != out[-1][1]:
            out.append((iv.s_start_mm, iv.tissue))
    return out


def split_path(
    path: SegmentPath, table: TissueTable, intervals: Sequence[TissueInterval] | None
) -> TissueSplit:
    """Cut ``path`` at the tissue boundaries of ``intervals`` (None or empty: all default).

    Intervals must be contiguous, start at 0 and end at the path's length (relative
    tolerance ``END_TOLERANCE``); adjacent intervals of one tissue count as one. A
    boundary within ``BOUNDARY_SNAP_MM`` of a segment end is taken at that end.
    """
    if path.heterogeneous:
        raise ValueError(
            "a path with its own per-segment mu/f_c cannot also take a tissue table; "
            "give one or the other"
        )
    ends = np.cumsum(path.length_mm)
    starts = path.start_s_mm
    bounds = _merged(list(intervals or ()), float(ends[-1]), table)
    lengths: list[float] = []
    curvatures: list[float] = []
    spinning: list[bool] = []
    seg_index: list[int] = []
    tissues: list[str] = []
    b = 0  # bounds[b] is the boundary at or before the current position
    for j in range(path.n_segments):
        a_mm = float(starts[j])
        e_mm = float(ends[j])
        while b + 1 < len(bounds) and bounds[b + 1][0] <= a_mm + BOUNDARY_SNAP_MM:
            b += 1
        cuts = [a_mm]
        names = [bounds[b][1]]
        while b + 1 < len(bounds) and bounds[b + 1][0] < e_mm - BOUNDARY_SNAP_MM:
            b += 1
            cuts.append(bounds[b][0])
            names.append(bounds[b][1])
        cuts.append(e_mm)
        if len(names) == 1:
            piece_lengths = [float(path.length_mm[j])]
        else:
            piece_lengths = [cuts[i + 1] - cuts[i] for i in range(len(names))]
        for length, name in zip(piece_lengths, names, strict=True):
            lengths.append(length)
            curvatures.append(float(path.curvature_per_mm[j]))
            if path.spinning is not None:
                spinning.append(bool(path.spinning[j]))
            seg_index.append(j)
            tissues.append(name)
    index = np.array(seg_index, dtype=np.int64)
    index.setflags(write=False)
    pieces = (
        path
        if len(lengths) == path.n_segments
        else SegmentPath(
            length_mm=np.array(lengths),
            curvature_per_mm=np.array(curvatures),
            spinning=None if path.spinning is None else np.array(spinning, dtype=np.bool_),
        )
    )
    return TissueSplit(pieces=pieces, piece_segment_index=index, piece_tissue=tuple(tissues))


@dataclass(frozen=True, eq=False)
class TissueEvaluation:
    """Result of :func:`evaluate_tissues`.

    ``evaluation`` is over the pieces of ``split`` (its profile's ``segment_index`` and
    ``segment_peak_mN_per_mm`` index pieces). ``force_margin`` is the peak over s of
    f_perp(s) / f_shear(tissue at s), > 1 where the model predicts the shaft shears through
    tissue; None if a tissue on the path has no f_shear.
    """

    evaluation: ForceEvaluation
    split: TissueSplit
    tip_tissue: str
    force_margin: float | None

    def sample_tissue(self) -> list[str]:
        """The tissue at each profile sample (a sample on a boundary appears once per side)."""
        names = self.split.piece_tissue
        return [names[i] for i in self.evaluation.profile.segment_index.tolist()]


def tissue_friction_arrays(
    split: TissueSplit, table: TissueTable
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-piece (mu_rot, f_c_rot, mu_norot, f_c_norot) and the kernel parameter vector
    (F_p from the tip tissue) for the compiled kernels."""
    models = [table.model_for(name) for name in split.piece_tissue]
    mr = np.array([m.mu_rot for m in models], dtype=np.float64)
    fr = np.array([m.f_c_rot_mN_per_mm for m in models], dtype=np.float64)
    mn = np.array([m.mu_norot for m in models], dtype=np.float64)
    fn = np.array([m.f_c_norot_mN_per_mm for m in models], dtype=np.float64)
    return mr, fr, mn, fn, models[-1].kernel_params()


def evaluate_tissues(
    path: SegmentPath,
    table: TissueTable,
    intervals: Sequence[TissueInterval] | None = None,
    *,
    samples_per_mm: float = DEFAULT_SAMPLES_PER_MM,
) -> TissueEvaluation:
    """Evaluate the force model on ``path`` with the tissue along it (see :func:`split_path`)."""
    split = split_path(path, table, intervals)
    mr, fr, mn, fn, params = tissue_friction_arrays(split, table)
    ev = evaluate_arrays(split.pieces, params, mr, fr, mn, fn, samples_per_mm=samples_per_mm)
    shear = [table.model_for(name).shear_force_mN_per_mm for name in split.piece_tissue]
    margin: float | None = None
    if all(f is not None for f in shear):
        # f_perp = k n is largest at each piece's proximal end, which seg_peak holds.
        ratios = ev.segment_peak_mN_per_mm / np.array(shear, dtype=np.float64)
        margin = float(np.max(ratios))
    return TissueEvaluation(
        evaluation=ev, split=split, tip_tissue=split.piece_tissue[-1], force_margin=margin
    )
