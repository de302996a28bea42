"""A plan's solution in the formats hospital and research software read.

Pure functions ``NeedleTrack -> bytes``: no HTTP, no Redis. The plan route negotiates the
format and delegates here; ``capstan export`` fetches the bytes from the API. Every format
carries the solution's own coordinates, taken to be DICOM's patient frame LPS (the frame of
the anatomy the plan was made in); docs/exports.md says how each one opens in 3D Slicer.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from services.exports.formats import csv_profile, slicer_curve, stl_tube, vtp_polyline
from services.exports.rtstruct import rtstruct
from services.exports.track import NeedleTrack, needle_track

__all__ = ["EXPORT_FORMATS", "ExportFormat", "NeedleTrack", "needle_track", "render"]


@dataclass(frozen=True)
class ExportFormat:
    name: str
    """The ``?format=`` value and the CLI's ``--format``."""
    media_type: str
    suffix: str
    """File name ending (``capstan export`` and the Content-Disposition header)."""
    title: str
    render: Callable[[NeedleTrack], bytes]


EXPORT_FORMATS: dict[str, ExportFormat] = {
    f.name: f
    for f in (
        ExportFormat(
            "mrk",
            "application/vnd.slicer.markups+json",
            ".mrk.json",
            "3D Slicer markups curve (LPS) with per-point force and clearance",
            slicer_curve,
        ),
        ExportFormat(
            "vtp",
            "application/vnd.vtk.vtp+xml",
            ".vtp",
            "VTK XML PolyData polyline with per-point force and clearance",
            vtp_polyline,
        ),
        ExportFormat(
            "stl", "model/stl", ".stl", "binary STL of the needle tube (watertight)", stl_tube
        ),
        ExportFormat(
            "csv",
            "text/csv",
            ".csv",
            "force profile along the path, one row per point",
            csv_profile,
        ),
        ExportFormat(
            "rtstruct",
            "application/dicom",
            ".dcm",
            "DICOM RT Structure Set with the needle tube as one ROI",
            rtstruct,
        ),
    )
}


def render(track: NeedleTrack, format_name: str) -> bytes:
    """The track in ``format_name`` (a key of :data:`EXPORT_FORMATS`)."""
    return EXPORT_FORMATS[format_name].render(track)
