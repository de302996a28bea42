"""The text and mesh exports: Slicer markups curve, VTK XML polyline, binary STL tube, CSV.

Numbers are written with Python's shortest round-trip form (``repr``), so a reader gets the
stored float64 coordinates back exactly. Each file states its frame the way its reader looks
for it: ``coordinateSystem: LPS`` in the markups, a ``SPACE`` field-data string in the VTP
and ``SPACE=LPS`` in the STL header (both of which 3D Slicer reads when it loads a model).
"""

from __future__ import annotations

import csv
import io
import json
from typing import Any
from xml.sax.saxutils import quoteattr

import numpy as np
import numpy.typing as npt

from services.display import binary_stl
from services.exports.track import NeedleTrack
from services.exports.tube import tube_mesh

__all__ = ["SLICER_MARKUPS_SCHEMA", "csv_profile", "slicer_curve", "stl_tube", "vtp_polyline"]

SLICER_MARKUPS_SCHEMA = (
    "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/"
    "Resources/Schema/markups-schema-v1.0.3.json#"
)
"""The version of Slicer's markups schema the curve follows (tests/data holds a copy)."""

CURVE_COLOUR = [0.1, 0.8, 0.2]


def _point_values(track: NeedleTrack) -> list[tuple[str, str, str, npt.NDArray[np.float64]]]:
    """(array name, unit, description, values) of every per-point quantity the track has."""
    out = [("s_mm", "mm", "arc length from the entry point", track.s_mm)]
    if track.normal_force_mN_per_mm is not None:
        out.append(
            (
                "normal_force_mN_per_mm",
                "mN/mm",
                "modelled shaft-to-tissue normal force per unit length",
                track.normal_force_mN_per_mm,
            )
        )
    if track.axial_force_mN is not None:
        out.append(("axial_force_mN", "mN", "axial force in the shaft", track.axial_force_mN))
    if track.clearance_mm is not None:
        out.append(
            (
                "clearance_mm",
                "mm",
                "needle surface to the nearest sphere obstacle",
                track.clearance_mm,
            )
        )
    return out


def _numbers(values: npt.ArrayLike) -> str:
    return " ".join(repr(float(v)) for v in np.asarray(values, dtype=np.float64).reshape(-1))


def slicer_curve(track: NeedleTrack) -> bytes:
    """A Slicer markups file with one ``Curve`` in LPS: every polyline point is a control
    point (spacing <= 0.5 mm, dense enough that Slicer's spline through them follows the
    arcs), and each per-point quantity is a measurement with ``controlPointValues``, marked
    not ``enabled`` so Slicer keeps the values instead of recomputing them."""
    measurements: list[dict[str, Any]] = [
        {
            "name": "length",
            "enabled": False,
            "value": float(track.length_mm),
            "units": "mm",
            "printFormat": "%-#4.4g%s",
        }
    ]
    if track.max_normal_force_mN_per_mm is not None:
        measurements.append(
            {
                "name": "max normal force",
                "enabled": False,
                "value": float(track.max_normal_force_mN_per_mm),
                "units": "mN/mm",
                "printFormat": "%-#4.4g%s",
            }
        )
    for name, unit, description, values in _point_values(track):
        measurements.append(
            {
                "name": name,
                "enabled": False,
                "units": unit,
                "description": description,
                "printFormat": "%-#4.4g%s",
                "controlPointValues": [float(v) for v in values],
            }
        )
    doc = {
        "@schema": SLICER_MARKUPS_SCHEMA,
        "markups": [
            {
                "type": "Curve",
                "name": track.name,
                "coordinateSystem": "LPS",
                "coordinateUnits": "mm",
                "locked": True,
                "fixedNumberOfControlPoints": True,
                "labelFormat": "%N-%d",
                "lastUsedControlPointNumber": int(track.points_mm.shape[0]),
                "controlPoints": [
                    {
                        "id": str(i + 1),
                        "label": f"{track.name}-{i + 1}",
                        "position": [float(v) for v in p],
                        "positionStatus": "defined",
                        "locked": True,
                    }
                    for i, p in enumerate(track.points_mm)
                ],
                "measurements": measurements,
                "display": {
                    "visibility": True,
                    "color": CURVE_COLOUR,
                    "selectedColor": CURVE_COLOUR,
                    "pointLabelsVisibility": False,
                    "propertiesLabelVisibility": True,
                    "glyphScale": 0.5,
                    "lineThickness": 0.5,
                },
            }
        ],
    }
    return (json.dumps(doc, indent=1) + "\n").encode()


def vtp_polyline(track: NeedleTrack) -> bytes:
    """VTK XML PolyData (ASCII): the polyline as one line cell, each per-point quantity a
    Float64 point-data array, and a ``SPACE`` string field naming the frame (LPS)."""
    n = int(track.points_mm.shape[0])
    arrays = "".join(
        f'        <DataArray type="Float64" Name={quoteattr(name)} format="ascii">'
        f"{_numbers(values)}</DataArray>\n"
        for name, _unit, _desc, values in _point_values(track)
    )
    scalars = "normal_force_mN_per_mm" if track.normal_force_mN_per_mm is not None else "s_mm"
    space = " ".join(str(b) for b in b"LPS") + " 0"
    text = (
        '<?xml version="1.0"?>\n'
        '<VTKFile type="PolyData" version="1.0" byte_order="LittleEndian" header_type="UInt64">\n'
        "  <PolyData>\n"
        "    <FieldData>\n"
        '      <Array type="String" Name="SPACE" NumberOfTuples="1" format="ascii">'
        f"{space}</Array>\n"
        "    </FieldData>\n"
        f'    <Piece NumberOfPoints="{n}" NumberOfVerts="0" NumberOfLines="1" '
        'NumberOfStrips="0" NumberOfPolys="0">\n'
        f"      <PointData Scalars={quoteattr(scalars)}>\n{arrays}      </PointData>\n"
        "      <Points>\n"
        '        <DataArray type="Float64" Name="Points" NumberOfComponents="3" format="ascii">'
        f"{_numbers(track.points_mm)}</DataArray>\n"
        "      </Points>\n"
        "      <Lines>\n"
        '        <DataArray type="Int64" Name="connectivity" format="ascii">'
        f"{' '.join(str(i) for i in range(n))}</DataArray>\n"
        f'        <DataArray type="Int64" Name="offsets" format="ascii">{n}</DataArray>\n'
        "      </Lines>\n"
        "    </Piece>\n"
        "  </PolyData>\n"
        "</VTKFile>\n"
    )
    return text.encode()


def stl_tube(track: NeedleTrack) -> bytes:
    """Binary STL of the needle: a closed tube of the needle's outer radius (float32, as STL
    stores it) around the centreline; the header says ``SPACE=LPS``."""
    tube = tube_mesh(track.points_mm, track.radius_mm)
    header = f"SPACE=LPS capstan needle {track.name}"
    return binary_stl(tube.vertices_mm, tube.faces, header=header)


def csv_profile(track: NeedleTrack) -> bytes:
    """One row per polyline point: arc length, LPS coordinates, then each per-point quantity
    the track has (empty cells for none); the first row is the header."""
    columns: list[tuple[str, npt.NDArray[np.float64] | None]] = [
        ("s_mm", track.s_mm),
        ("x_mm", track.points_mm[:, 0]),
        ("y_mm", track.points_mm[:, 1]),
        ("z_mm", track.points_mm[:, 2]),
        ("normal_force_mN_per_mm", track.normal_force_mN_per_mm),
        ("axial_force_mN", track.axial_force_mN),
        ("clearance_mm", track.clearance_mm),
    ]
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow([name for name, _ in columns])
    for i in range(track.points_mm.shape[0]):
        writer.writerow(["" if v is None else repr(float(v[i])) for _, v in columns])
    return buf.getvalue().encode()
