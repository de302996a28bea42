"""Exact point-in-structure tests for plan submission: refuse a target inside a closed obstacle
(or outside the boundary) and an insertion site inside a non-entry obstacle at once, with a
message saying what to fix, instead of accepting the job and failing it in the worker.

Generalised winding number (services/anatomy/kernels.py) per closed part: exact away from the
surface, one O(triangles) pass per point (a few ms for 300k triangles). Open parts have no
inside and are left to the planner's clearance checks. The labels of one closed surface that
are open on their own share one inside, the closed union: a point inside it lies in one of
those labels, and an insertion point there is usable when one of them is the entry structure
(the needle starts in the structure it leaves). :class:`ContainmentCache` keeps the
parsed triangles per anatomy content hash (immutable), so an API process parses each anatomy
once rather than per request.

The index is also an artefact of its own (:meth:`ContainmentIndex.to_bytes`): the worker that
prepares an anatomy writes it beside the prepared anatomy, so the API reads a few arrays
instead of parsing every mesh on the plan request.
"""

from __future__ import annotations

import io
import json
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from services.anatomy.ingest import Anatomy, Role
from services.anatomy.kernels import FloatArray, winding_number

__all__ = ["ContainmentCache", "ContainmentFormatError", "ContainmentIndex"]

_FORMAT = "capstan-containment/1"


class ContainmentFormatError(ValueError):
    """Bytes that are not a containment artefact of this format (damaged, or another one)."""


@dataclass(frozen=True)
class _ClosedPart:
    name: str
    structure: str
    role: Role
    triangles: FloatArray
    labels: tuple[str, ...]
    """For the closed union of a structure's open labels: those labels (inside it, a point
    lies in one of them; which one the file does not say)."""


def _fmt(p: FloatArray) -> str:
    return "(" + ", ".join(f"{float(v):g}" for v in p) + ")"


class ContainmentIndex:
    """The closed parts of one anatomy, ready for single-point inside tests."""

    def __init__(self, parts: Sequence[_ClosedPart]) -> None:
        self.parts = tuple(parts)

    @staticmethod
    def from_anatomy(anatomy: Anatomy) -> ContainmentIndex:
        closed: list[_ClosedPart] = []
        unions: dict[str, list[str]] = {}
        parts = anatomy.parts()
        for p in parts:
            if p.closed and p.enclosure_faces is not None:
                unions.setdefault(p.structure, []).append(p.name)
        done: set[str] = set()
        for p in parts:
            if not p.closed:
                continue
            if p.enclosure_faces is None:
                closed.append(_ClosedPart(p.name, p.structure, p.role, p.inside_triangles, ()))
            elif p.structure not in done:
                done.add(p.structure)
                labels = tuple(unions[p.structure])
                closed.append(
                    _ClosedPart(
                        " or ".join(labels), p.structure, p.role, p.inside_triangles, labels
                    )
                )
        return ContainmentIndex(closed)

    def to_bytes(self) -> bytes:
        """An uncompressed npz: the parts' names, roles and labels as JSON, one float32
        triangle array per part (mesh files carry float32 or are read into float64 from text
        with far fewer digits than float32 keeps at anatomical scales). No pickled objects."""
        meta = {
            "format": _FORMAT,
            "parts": [
                {"name": p.name, "structure": p.structure, "role": p.role, "labels": p.labels}
                for p in self.parts
            ],
        }
        arrays: dict[str, np.ndarray] = {
            f"t{i}": p.triangles.astype(np.float32) for i, p in enumerate(self.parts)
        }
        arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
        buf = io.BytesIO()
        np.savez(buf, **arrays)  # type: ignore[arg-type]
        return buf.getvalue()

    @staticmethod
    def from_bytes(data: bytes) -> ContainmentIndex:
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as npz:
                meta = json.loads(npz["meta"].tobytes())
                if meta.get("format") != _FORMAT:
                    raise ContainmentFormatError(f"not {_FORMAT}: {meta.get('format')!r}")
                parts = [
                    _ClosedPart(
                        m["name"],
                        m["structure"],
                        m["role"],
                        np.ascontiguousarray(npz[f"t{i}"], dtype=np.float64),
                        tuple(m["labels"]),
                    )
                    for i, m in enumerate(meta["parts"])
                ]
        except ContainmentFormatError:
            raise
        except Exception as exc:  # zip, JSON or key errors of a damaged copy
            raise ContainmentFormatError(f"unreadable containment artefact: {exc}") from None
        return ContainmentIndex(parts)

    @property
    def triangle_count(self) -> int:
        return sum(int(p.triangles.shape[0]) for p in self.parts)

    def _inside(self, part: _ClosedPart, point: FloatArray) -> bool:
        return bool(winding_number(part.triangles, point) > 0.5)

    def target_problem(self, target_mm: Sequence[float]) -> str | None:
        """Why the target cannot be planned to (inside an obstacle / outside the boundary)."""
        p = np.ascontiguousarray(target_mm, dtype=np.float64)
        for part in self.parts:
            if part.role == "obstacle" and self._inside(part, p):
                return (
                    f"target.position_mm {_fmt(p)} lies inside the obstacle structure "
                    f"{part.name!r}; move the target out of it (or check that the target and "
                    "the meshes use the same coordinate frame, in mm)"
                )
        boundary = [part for part in self.parts if part.role == "boundary"]
        if boundary and not any(self._inside(part, p) for part in boundary):
            names = ", ".join(repr(b.name) for b in boundary)
            return (
                f"target.position_mm {_fmt(p)} lies outside the boundary ({names}); move the "
                "target inside it (or check that the target and the meshes use the same "
                "coordinate frame, in mm)"
            )
        return None

    def entries_problem(
        self, entries_mm: Sequence[Sequence[float]], entry_structure: str | None
    ) -> str | None:
        """Why no insertion point is usable: each lies inside an obstacle other than the
        named entry structure (the planner drops individual unusable candidates itself)."""
        reasons: list[str] = []
        for e in entries_mm:
            p = np.ascontiguousarray(e, dtype=np.float64)
            hit = next(
                (
                    part
                    for part in self.parts
                    if part.role == "obstacle"
                    and entry_structure not in (part.name, part.structure, *part.labels)
                    and self._inside(part, p)
                ),
                None,
            )
            if hit is None:
                return None
            reasons.append(f"{_fmt(p)} lies inside the obstacle structure {hit.name!r}")
        if not reasons:
            return None
        return (
            "insertion: no usable insertion point: "
            + "; ".join(reasons)
            + ". Move the insertion point out of the structure, or name the structure the "
            "needle enters through in insertion.entry_structure"
        )


class ContainmentCache:
    """Parsed anatomies by content hash, least recently used evicted (memory bound); one
    parse per hash even under concurrent requests."""

    def __init__(self, max_entries: int = 4) -> None:
        self.max_entries = max_entries
        self._items: OrderedDict[str, ContainmentIndex] = OrderedDict()
        self._lock = threading.Lock()
        self._loading: dict[str, threading.Lock] = {}

    def get(self, content_hash: str, load: Callable[[], Anatomy]) -> ContainmentIndex:
        """The index of the anatomy ``load`` parses (checked against ``content_hash``)."""

        def build() -> ContainmentIndex:
            anatomy = load()
            if anatomy.content_hash != content_hash:
                raise RuntimeError("stored mesh bytes do not match the anatomy's content hash")
            return ContainmentIndex.from_anatomy(anatomy)

        return self.get_index(content_hash, build)

    def get_index(
        self, content_hash: str, load: Callable[[], ContainmentIndex]
    ) -> ContainmentIndex:
        """The cached index, else ``load()`` once (concurrent callers wait for it)."""
        with self._lock:
            hit = self._items.get(content_hash)
            if hit is not None:
                self._items.move_to_end(content_hash)
                return hit
            gate = self._loading.setdefault(content_hash, threading.Lock())
        with gate:
            with self._lock:
                hit = self._items.get(content_hash)
            if hit is not None:
                return hit
            index = load()
            with self._lock:
                self._items[content_hash] = index
                self._items.move_to_end(content_hash)
                while len(self._items) > self.max_entries:
                    self._items.popitem(last=False)
                self._loading.pop(content_hash, None)
            return index
