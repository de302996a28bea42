"""The needle as a DICOM RT Structure Set: one ROI whose contours are the tube cut by
axial planes.

An RT structure set normally refers to the CT series it was drawn on. A plan has no CT, so
this one is standalone: it creates its own study, series and frame of reference (UIDs under
pydicom's root, derived from the needle's name and coordinates, so the same solution always
exports the same UIDs) and lists no referenced images. Its contours are in the patient frame
(LPS, mm), which is where the plan's coordinates are. A planning system imports it either as
a structure set of its own frame of reference, or after the user registers that frame to the
patient's CT (same coordinates when the anatomy came from that CT: an identity
registration); docs/exports.md spells this out.
"""

from __future__ import annotations

import hashlib
import io
import math

import numpy as np
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.sequence import Sequence
from pydicom.uid import UID, ExplicitVRLittleEndian, generate_uid
from pydicom.valuerep import format_number_as_ds

from services.exports.track import NeedleTrack
from services.exports.tube import slice_mesh, tube_mesh
from services.version import capstan_version

__all__ = ["RT_STRUCTURE_SET_STORAGE", "SLICE_SPACING_MM", "rtstruct"]

RT_STRUCTURE_SET_STORAGE = "1.2.840.10008.5.1.4.1.1.481.3"
SLICE_SPACING_MM = 1.0
"""Distance between contour planes (a thin-slice CT's spacing)."""
ROI_COLOUR = [25, 204, 51]


def _ds(value: float) -> str:
    """A DS (decimal string, at most 16 characters) as close to ``value`` as DICOM allows."""
    return format_number_as_ds(float(value))


def _contour_planes_mm(z: np.ndarray) -> np.ndarray:
    """Planes every SLICE_SPACING_MM, half a spacing inside the tube's extent at both ends."""
    lo, hi = float(z.min()), float(z.max())
    first = math.floor(lo / SLICE_SPACING_MM) * SLICE_SPACING_MM + 0.5 * SLICE_SPACING_MM
    planes = np.arange(first, hi, SLICE_SPACING_MM)
    return planes[(planes > lo) & (planes < hi)]


def rtstruct(track: NeedleTrack) -> bytes:
    tube = tube_mesh(track.points_mm, track.radius_mm)
    seed = hashlib.sha256(track.name.encode() + track.points_mm.tobytes()).hexdigest()

    def uid(kind: str) -> str:
        return str(generate_uid(entropy_srcs=[seed, kind]))

    study, series, instance, frame = uid("study"), uid("series"), uid("instance"), uid("frame")

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = UID(RT_STRUCTURE_SET_STORAGE)
    meta.MediaStorageSOPInstanceUID = UID(instance)
    meta.TransferSyntaxUID = ExplicitVRLittleEndian

    ds = Dataset()
    ds.file_meta = meta
    ds.SpecificCharacterSet = "ISO_IR 192"
    ds.SOPClassUID = RT_STRUCTURE_SET_STORAGE
    ds.SOPInstanceUID = instance
    # Patient and study: type 2 attributes, present and empty (the plan carries no patient data).
    ds.PatientName = ""
    ds.PatientID = ""
    ds.PatientBirthDate = ""
    ds.PatientSex = ""
    ds.StudyInstanceUID = study
    ds.StudyDate = ""  # type 2; empty keeps the export a function of the solution alone
    ds.StudyTime = ""
    ds.ReferringPhysicianName = ""
    ds.StudyID = ""
    ds.AccessionNumber = ""
    ds.Modality = "RTSTRUCT"
    ds.SeriesInstanceUID = series
    ds.SeriesNumber = 1
    ds.SeriesDescription = "Capstan needle plan"
    ds.OperatorsName = ""
    ds.Manufacturer = "Capstan"
    ds.SoftwareVersions = capstan_version()
    ds.InstanceNumber = 1
    ds.StructureSetLabel = "Needle plan"
    ds.StructureSetName = track.name[:64]
    ds.StructureSetDate = ""
    ds.StructureSetTime = ""

    ref_frame = Dataset()
    ref_frame.FrameOfReferenceUID = frame
    ds.ReferencedFrameOfReferenceSequence = Sequence([ref_frame])

    roi = Dataset()
    roi.ROINumber = 1
    roi.ReferencedFrameOfReferenceUID = frame
    roi.ROIName = "needle"
    roi.ROIDescription = f"{track.name}: tube of radius {track.radius_mm:g} mm"[:1024]
    roi.ROIGenerationAlgorithm = "AUTOMATIC"
    ds.StructureSetROISequence = Sequence([roi])

    contours = []
    planes = slice_mesh(tube.vertices_mm, tube.faces, 2, _contour_planes_mm(tube.vertices_mm[:, 2]))
    for _level, loops in planes:
        for loop in loops:
            c = Dataset()
            c.ContourGeometricType = "CLOSED_PLANAR"
            c.NumberOfContourPoints = int(loop.shape[0])
            c.ContourData = [_ds(v) for v in loop.reshape(-1)]
            contours.append(c)
    roi_contour = Dataset()
    roi_contour.ReferencedROINumber = 1
    roi_contour.ROIDisplayColor = ROI_COLOUR
    roi_contour.ContourSequence = Sequence(contours)
    ds.ROIContourSequence = Sequence([roi_contour])

    obs = Dataset()
    obs.ObservationNumber = 1
    obs.ReferencedROINumber = 1
    obs.RTROIInterpretedType = "DEVICE"
    obs.ROIInterpreter = ""
    ds.RTROIObservationsSequence = Sequence([obs])

    buf = io.BytesIO()
    ds.save_as(buf, enforce_file_format=True)
    return buf.getvalue()
