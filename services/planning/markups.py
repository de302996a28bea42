"""Planning input from 3D Slicer markups: named control points -> target, insertion point,
insertion direction and entry candidates.

Used by the plan route (``markups`` in the request body) and by ``capstan plan --markups``, so
both read a Slicer file the same way. Every point is converted to the planning frame (LPS,
see :mod:`services.anatomy.frames`) and to millimetres before it is used.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from schemas.markups import MarkupsDocument, PlanMarkups, SlicerMarkup
from services.anatomy.frames import from_lps, to_lps

__all__ = ["MarkupPoints", "MarkupsError", "apply_markups", "read_markups"]

Point = tuple[float, float, float]

_MM_PER_UNIT = {"mm": 1.0, "um": 1e-3}


class MarkupsError(ValueError):
    """Markups that cannot fill the problem; ``field`` is where (``markups.documents[0]...``)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


@dataclass(frozen=True)
class MarkupPoints:
    """What the markups said, in LPS millimetres; None (or empty) where they said nothing."""

    target_mm: Point | None = None
    insertion_mm: Point | None = None
    insertion_direction: Point | None = None
    candidates_mm: list[Point] = field(default_factory=list)


@dataclass(frozen=True)
class _Placed:
    where: str
    label: str
    position_mm: Point


def _key(name: str) -> str:
    return name.strip().casefold()


def _points(markup: SlicerMarkup, where: str) -> list[_Placed]:
    """The markup's placed points (status ``defined``), in LPS millimetres."""
    units = markup.coordinateUnits
    code = units if isinstance(units, str) else units[0]
    scale = _MM_PER_UNIT.get(code)
    if scale is None:
        raise MarkupsError(f"{where}.coordinateUnits", f"unit {code!r} is not mm or um")
    out = []
    for j, cp in enumerate(markup.controlPoints):
        if cp.position is None or cp.positionStatus != "defined":
            continue
        lps = to_lps(np.asarray(cp.position) * scale, markup.coordinateSystem)
        out.append(
            _Placed(
                f"{where}.controlPoints[{j}]",
                cp.label,
                (float(lps[0]), float(lps[1]), float(lps[2])),
            )
        )
    return out


def _one(matches: list[_Placed], role: str, name: str, prefix: str) -> Point | None:
    if not matches:
        return None
    if len(matches) > 1:
        places = ", ".join(m.where for m in matches[:4])
        raise MarkupsError(prefix, f"{len(matches)} points fill the {role} {name!r} ({places})")
    return matches[0].position_mm


def read_markups(markups: PlanMarkups, prefix: str = "markups") -> MarkupPoints:
    """The points the markups give for each role (see ``schemas.markups.MarkupRoles``)."""
    roles = markups.roles
    target, entry = _key(roles.target), _key(roles.insertion_point)
    line_name, cand_name = _key(roles.insertion_direction), _key(roles.entry_candidates)
    by_label: dict[str, list[_Placed]] = {target: [], entry: []}
    lines: list[tuple[str, list[_Placed]]] = []
    candidates: list[Point] = []
    doc: MarkupsDocument
    for i, doc in enumerate(markups.documents):
        for k, markup in enumerate(doc.markups):
            where = f"{prefix}.documents[{i}].markups[{k}]"
            placed = _points(markup, where)
            name = _key(markup.name)
            if markup.type == "Line" and name == line_name:
                lines.append((where, placed))
                continue
            if markup.type != "Fiducial":
                continue
            if name == cand_name:
                candidates.extend(p.position_mm for p in placed)
                continue
            for p in placed:
                if _key(p.label) in by_label:
                    by_label[_key(p.label)].append(p)
            if name in by_label and len(placed) == 1 and _key(placed[0].label) != name:
                by_label[name].append(placed[0])
    direction = None
    line_start = None
    if len(lines) > 1:
        raise MarkupsError(
            prefix, f"{len(lines)} Line markups are named {roles.insertion_direction!r}"
        )
    if lines:
        where, placed = lines[0]
        if len(placed) != 2:
            raise MarkupsError(where, f"a direction line needs 2 placed points, has {len(placed)}")
        a, b = (np.asarray(p.position_mm) for p in placed)
        length = float(np.linalg.norm(b - a))
        if not length > 1e-9:
            raise MarkupsError(where, "the direction line's two points coincide")
        d = (b - a) / length
        direction = (float(d[0]), float(d[1]), float(d[2]))
        line_start = placed[0].position_mm
    insertion = _one(by_label[entry], "insertion point", roles.insertion_point, prefix)
    out = MarkupPoints(
        target_mm=_one(by_label[target], "target", roles.target, prefix),
        insertion_mm=insertion if insertion is not None else line_start,
        insertion_direction=direction,
        candidates_mm=candidates,
    )
    if out == MarkupPoints():
        raise MarkupsError(
            prefix,
            f"no control point is labelled {roles.target!r} or {roles.insertion_point!r}, "
            f"and no Line {roles.insertion_direction!r} or point list "
            f"{roles.entry_candidates!r} is given",
        )
    return out


def apply_markups(
    fields: dict[str, Any], points: MarkupPoints, *, override: bool, prefix: str = ""
) -> dict[str, Any]:
    """``fields`` (a problem as JSON-like data) with the markups' points filled in.

    With ``override=False`` a value given both in ``fields`` and by the markups is refused
    (the request would be ambiguous); with ``override=True`` the markups win (the CLI's
    options override the scene file). The markups' LPS points are written in the frame
    ``fields`` states (its ``frame``, LPS by default), so that the problem's one conversion
    to LPS, later, treats them like every other point of it.
    """
    out = dict(fields)
    frame = str(out.get("frame") or "LPS")
    target = dict(out.get("target") or {})
    insertion = dict(out.get("insertion") or {})
    fills: list[tuple[dict[str, Any], str, str, Any]] = [
        (target, "target", "position_mm", points.target_mm),
        (insertion, "insertion", "position_mm", points.insertion_mm),
        (insertion, "insertion", "direction", points.insertion_direction),
        (insertion, "insertion", "candidates_mm", points.candidates_mm or None),
    ]
    for part, name, key, value in fills:
        if value is None:
            continue
        if not override and part.get(key) not in (None, []):
            raise MarkupsError(
                f"{prefix}{name}.{key}", "given both here and by the markups; give it once"
            )
        in_frame = from_lps(value, frame).tolist()
        part[key] = in_frame
    if target:
        out["target"] = target
    if insertion:
        out["insertion"] = insertion
    return out
