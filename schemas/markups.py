"""Wire contract of 3D Slicer markups read as planning input (``.mrk.json``).

Only the members Capstan reads are typed (type, name, coordinate system and units, control
point labels, positions and status); every other member of Slicer's schema (display
properties, measurements, orientation) is accepted and ignored, so a file saved by Slicer can
be sent as it is. ``PlanMarkups`` names which control points fill which part of the problem;
docs/exports.md describes the convention.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from schemas.planning import Vec3

__all__ = [
    "MarkupControlPoint",
    "MarkupRoles",
    "MarkupsDocument",
    "PlanMarkups",
    "SlicerMarkup",
]


class _Slicer(BaseModel):
    """Slicer's own members, camelCase as in its files; unknown members are ignored."""

    model_config = ConfigDict(extra="ignore", allow_inf_nan=False, frozen=True)


class MarkupControlPoint(_Slicer):
    label: str = Field(default="", max_length=200)
    position: Vec3 | None = None
    """In the markup's coordinate system and units; absent for a point not placed yet."""
    positionStatus: Literal["undefined", "preview", "defined"] = "defined"


class SlicerMarkup(_Slicer):
    type: Literal["Fiducial", "Line", "Angle", "Curve", "ClosedCurve", "Plane", "ROI"]
    name: str = Field(default="", max_length=200)
    coordinateSystem: Literal["LPS", "RAS"] = "LPS"
    """Slicer's default when a file does not say."""
    coordinateUnits: Literal["mm", "um"] | tuple[str, str, str] = "mm"
    """A UCUM code, or a DICOM code triple whose first item is the code (``["mm", "UCUM",
    "millimeter"]``)."""
    controlPoints: list[MarkupControlPoint] = Field(default_factory=list, max_length=10_000)


class MarkupsDocument(_Slicer):
    """One ``.mrk.json`` file as Slicer writes it."""

    schema_url: str = Field(alias="@schema", max_length=500)
    markups: list[SlicerMarkup] = Field(max_length=100)


class MarkupRoles(BaseModel):
    """Which name fills which part of the problem (compared without case or outer spaces).

    A point role (``target``, ``insertion_point``) is filled by the one control point whose
    label is that name, or by the only point of a point list of that name. The direction is
    a ``Line`` markup of that name, from its first point to its second (the needle's forward
    direction); its first point is also the insertion point when no point has that role.
    Entry candidates are every point of a point list of that name.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    target: str = Field(default="target", min_length=1, max_length=200)
    insertion_point: str = Field(default="entry", min_length=1, max_length=200)
    insertion_direction: str = Field(default="insertion", min_length=1, max_length=200)
    entry_candidates: str = Field(default="candidates", min_length=1, max_length=200)


class PlanMarkups(BaseModel):
    """Slicer markups whose named points fill the target position, the insertion point, the
    insertion direction and the entry candidates of a planning problem. Coordinates are
    converted to the planning frame (LPS) from each markup's own coordinate system."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    documents: list[MarkupsDocument] = Field(min_length=1, max_length=16)
    roles: MarkupRoles = Field(default_factory=MarkupRoles)
