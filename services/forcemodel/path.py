"""Piecewise-constant needle paths (segments base -> tip)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt


def _as_float_array(name: str, values: npt.ArrayLike, n: int | None) -> np.ndarray:
    try:
        arr = np.array(values, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be an array of numbers") from exc
    if arr.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"{name} has {arr.shape[0]} entries, expected {n} (one per segment)")
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.isfinite(arr))[0])
        raise ValueError(f"{name}[{bad}] must be finite, got {arr[bad]!r}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False, init=False)
class SegmentPath:
    """A needle path as constant-curvature segments ordered from the base to the tip.

    ``mu`` and ``f_c_mN_per_mm`` optionally override the model's friction per segment
    (heterogeneous tissue; single-parameter models only). ``spinning`` is the commanded
    rotation state per segment of a robot run (used by the insertion-force curve). Arrays
    are copied to read-only float64 (bool for ``spinning``) on construction.
    """

    length_mm: np.ndarray
    curvature_per_mm: np.ndarray
    mu: np.ndarray | None
    f_c_mN_per_mm: np.ndarray | None
    spinning: np.ndarray | None

    def __init__(
        self,
        length_mm: npt.ArrayLike,
        curvature_per_mm: npt.ArrayLike,
        mu: npt.ArrayLike | None = None,
        f_c_mN_per_mm: npt.ArrayLike | None = None,
        spinning: npt.ArrayLike | None = None,
    ) -> None:
        length = _as_float_array("length_mm", length_mm, None)
        n = length.shape[0]
        if n == 0:
            raise ValueError("a path needs at least one segment")
        if not np.all(length > 0.0):
            bad = int(np.flatnonzero(~(length > 0.0))[0])
            raise ValueError(f"length_mm[{bad}] must be > 0, got {length[bad]!r}")
        curvature = _as_float_array("curvature_per_mm", curvature_per_mm, n)
        if not np.all(curvature >= 0.0):
            bad = int(np.flatnonzero(~(curvature >= 0.0))[0])
            raise ValueError(f"curvature_per_mm[{bad}] must be >= 0, got {curvature[bad]!r}")
        object.__setattr__(self, "length_mm", length)
        object.__setattr__(self, "curvature_per_mm", curvature)
        for name, values in (("mu", mu), ("f_c_mN_per_mm", f_c_mN_per_mm)):
            arr: np.ndarray | None = None
            if values is not None:
                arr = _as_float_array(name, values, n)
                if not np.all(arr >= 0.0):
                    bad = int(np.flatnonzero(~(arr >= 0.0))[0])
                    raise ValueError(f"{name}[{bad}] must be >= 0, got {arr[bad]!r}")
            object.__setattr__(self, name, arr)
        spin_arr: np.ndarray | None = None
        if spinning is not None:
            spin = np.asarray(spinning)
            if spin.ndim != 1 or spin.shape[0] != n:
                raise ValueError(f"spinning must have one entry per segment ({n})")
            if spin.dtype != np.bool_ and not np.all(np.isin(spin, (0, 1))):
                raise ValueError("spinning entries must be booleans")
            spin_arr = np.array(spin, dtype=np.bool_, copy=True)
            spin_arr.setflags(write=False)
        object.__setattr__(self, "spinning", spin_arr)

    @classmethod
    def from_segments(cls, segments: list[tuple[float, float]] | list[list[float]]) -> SegmentPath:
        """Convenience constructor from (length_mm, curvature_per_mm) pairs, base -> tip."""
        arr = np.asarray(segments, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != 2:
            raise ValueError("segments must be (length_mm, curvature_per_mm) pairs")
        return cls(length_mm=arr[:, 0], curvature_per_mm=arr[:, 1])

    @property
    def n_segments(self) -> int:
        return int(self.length_mm.shape[0])

    @property
    def total_length_mm(self) -> float:
        return float(np.sum(self.length_mm))

    @property
    def heterogeneous(self) -> bool:
        """True if the path carries its own per-segment friction values."""
        return self.mu is not None or self.f_c_mN_per_mm is not None

    @property
    def start_s_mm(self) -> np.ndarray:
        """Arc length at each segment's proximal (base-side) end."""
        ends = np.cumsum(self.length_mm)
        return np.concatenate(([0.0], ends[:-1]))

    def truncated(self, depth_mm: float) -> SegmentPath:
        """The first ``depth_mm`` of the path (the inserted shape at that insertion depth)."""
        depth = float(depth_mm)
        total = self.total_length_mm
        if not (np.isfinite(depth) and depth > 0.0):
            raise ValueError(f"depth_mm must be > 0, got {depth_mm!r}")
        if depth > total * (1.0 + 1e-12):
            raise ValueError(f"depth_mm {depth} exceeds the path length {total}")
        ends = np.cumsum(self.length_mm)
        j = min(int(np.searchsorted(ends, depth, side="left")), self.n_segments - 1)
        start = float(ends[j - 1]) if j > 0 else 0.0
        tip = min(depth - start, float(self.length_mm[j]))
        if tip <= 0.0:  # depth on a boundary after rounding: keep the completed segment
            j -= 1
            tip = float(self.length_mm[j])
        lengths = np.array(self.length_mm[: j + 1], dtype=np.float64)
        lengths[j] = tip

        def cut(values: np.ndarray | None) -> np.ndarray | None:
            return None if values is None else np.array(values[: j + 1])

        return dataclasses.replace(
            self,
            length_mm=lengths,
            curvature_per_mm=np.array(self.curvature_per_mm[: j + 1]),
            mu=cut(self.mu),
            f_c_mN_per_mm=cut(self.f_c_mN_per_mm),
            spinning=cut(self.spinning),
        )

    def reversed(self) -> SegmentPath:
        """Same segments in tip -> base order (e.g. a backward planner's tree path)."""

        def rev(values: np.ndarray | None) -> np.ndarray | None:
            return None if values is None else np.array(values[::-1])

        return SegmentPath(
            length_mm=np.array(self.length_mm[::-1]),
            curvature_per_mm=np.array(self.curvature_per_mm[::-1]),
            mu=rev(self.mu),
            f_c_mN_per_mm=rev(self.f_c_mN_per_mm),
            spinning=rev(self.spinning),
        )

    def friction_arrays(
        self,
        mu_rot: float,
        f_c_rot: float,
        mu_norot: float,
        f_c_norot: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per-segment (mu_rot, f_c_rot, mu_norot, f_c_norot), path overrides taking precedence."""
        n = self.n_segments
        mr = np.full(n, mu_rot) if self.mu is None else np.array(self.mu)
        mn = np.full(n, mu_norot) if self.mu is None else np.array(self.mu)
        fr = np.full(n, f_c_rot) if self.f_c_mN_per_mm is None else np.array(self.f_c_mN_per_mm)
        fn = np.full(n, f_c_norot) if self.f_c_mN_per_mm is None else np.array(self.f_c_mN_per_mm)
        return mr, fr, mn, fn

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SegmentPath):
            return NotImplemented

        def same(a: np.ndarray | None, b: np.ndarray | None) -> bool:
            if a is None or b is None:
                return a is None and b is None
            return bool(np.array_equal(a, b))

        return (
            same(self.length_mm, other.length_mm)
            and same(self.curvature_per_mm, other.curvature_per_mm)
            and same(self.mu, other.mu)
            and same(self.f_c_mN_per_mm, other.f_c_mN_per_mm)
            and same(self.spinning, other.spinning)
        )

    __hash__ = None  # type: ignore[assignment]
