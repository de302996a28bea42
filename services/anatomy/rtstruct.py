"""DICOM RT Structure Sets in, as label volumes.

An RTSTRUCT draws each region of interest (ROI) as closed planar contours, one or more per
CT slice, in patient coordinates (LPS mm). Capstan turns them into the label volume the
contours sample, and hands that to the label-volume surface path (services/anatomy/volumes.py:
marching cubes, smoothing, decimation, deviation check):

* the slices are the distinct z of the contours, which must be axial and evenly spaced (the
  slice spacing is their smallest gap, and every plane must lie on that grid);
* in-plane pixels are ``IN_PLANE_PIXEL_MM`` (at most half the slice spacing), on a grid that
  covers every contour with two empty pixels to spare;
* a pixel belongs to an ROI when its centre is inside an odd number of the ROI's contours on
  that slice (the even-odd rule DICOM uses for holes). Only the ROIs of the label table are
  drawn (structure sets overlap freely: a PTV inside a lung must not punch a hole in it),
  boundaries first, then tissue regions, then obstacles, so where they overlap an obstacle
  carves the boundary as in a label volume;
* the label of an ROI is its ``ROINumber``; its ``ROIName`` is the segment name a label
  table may use (as for a ``.seg.nrrd``). Without a table, common lung ROI names map to the
  lung case (:data:`DEFAULT_ROI_NAMES`).

The header (:func:`read_header`) parses the file and its contours but rasterises nothing, so
the request path only checks the file and the grid size; the worker rasterises.
"""

from __future__ import annotations

import io
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from services.anatomy.volumes import LabelRule, VolumeHeader

FloatArray = npt.NDArray[np.float64]

IN_PLANE_PIXEL_MM = 1.0
"""In-plane pixel edge of the rasterised grid (halved as needed to stay at most half the
slice spacing): fine enough that the pixel staircase stays well inside the half-pixel
tolerance of the surface path."""

PLANE_TOLERANCE_MM = 1e-3
"""How far a contour's points may stray from its plane, and a plane from the slice grid."""

MARGIN_PIXELS = 2

DEFAULT_ROI_NAMES: dict[str, tuple[str, str]] = {
    **{n: ("lungs", "boundary") for n in (
        "lung", "lungs", "lung_l", "lung_r", "lung_left", "lung_right", "left_lung",
        "right_lung", "lungs_total", "lung_total", "total_lung", "lung_both",
    )},
    **{n: ("airways", "obstacle") for n in (
        "trachea", "airway", "airways", "bronchus", "bronchi", "bronchial_tree",
    )},
    **{n: ("heart", "obstacle") for n in ("heart", "pericardium")},
    **{n: ("esophagus", "obstacle") for n in ("esophagus", "oesophagus")},
    **{n: ("spinal_cord", "obstacle") for n in ("spinal_cord", "spinalcord", "cord")},
    **{n: ("great_vessels", "obstacle") for n in (
        "aorta", "great_vessels", "greatves", "pulmonary_artery", "pulmonary_vein", "vena_cava",
    )},
}  # fmt: skip
"""ROI names (lower case, runs of other characters as ``_``) -> (structure, role) used when an
RTSTRUCT comes without a label table: the lungs are the boundary, the mediastinal organs at
risk obstacles. ROIs with other names are not drawn."""


class RtStructError(ValueError):
    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


@dataclass(frozen=True)
class _Roi:
    number: int
    name: str
    contours: tuple[FloatArray, ...]
    """(n, 3) LPS points of each closed planar contour."""


def _dataset(data: bytes) -> Any:
    import pydicom
    from pydicom.errors import InvalidDicomError

    try:
        ds = pydicom.dcmread(io.BytesIO(data))
    except (InvalidDicomError, EOFError, ValueError, OSError, KeyError, TypeError):
        raise RtStructError("the file is not readable DICOM (truncated or not DICOM)") from None
    if str(getattr(ds, "Modality", "")).upper() != "RTSTRUCT":
        raise RtStructError(
            "the DICOM file is not an RT Structure Set (Modality must be RTSTRUCT); only "
            "structure sets are read, not images"
        )
    return ds


def _rois(ds: Any) -> list[_Roi]:
    try:
        names = {int(r.ROINumber): str(r.ROIName).strip() for r in ds.StructureSetROISequence}
        out = []
        for item in ds.ROIContourSequence:
            number = int(item.ReferencedROINumber)
            contours = []
            for c in getattr(item, "ContourSequence", []):
                kind = str(getattr(c, "ContourGeometricType", "CLOSED_PLANAR")).upper()
                if kind != "CLOSED_PLANAR":
                    continue  # points and open curves enclose nothing
                pts = np.asarray([float(v) for v in c.ContourData], dtype=np.float64)
                if pts.size % 3 or pts.size < 9:
                    raise RtStructError(
                        f"ROI {number}: a contour has {pts.size} coordinates; a closed "
                        "contour needs at least three points (x, y, z each)"
                    )
                contours.append(pts.reshape(-1, 3))
            out.append(_Roi(number, names.get(number, f"roi{number}"), tuple(contours)))
    except AttributeError:
        raise RtStructError(
            "the RT Structure Set lacks its StructureSetROISequence or ROIContourSequence"
        ) from None
    except (TypeError, ValueError):
        raise RtStructError("the RT Structure Set has a malformed ROI or contour") from None
    return out


def _grid(rois: list[_Roi]) -> tuple[FloatArray, tuple[int, int, int]]:
    """The voxel -> LPS matrix and shape covering every contour."""
    contours = [c for r in rois for c in r.contours]
    if not contours:
        raise RtStructError("the RT Structure Set has no closed planar contours")
    allpts = np.vstack(contours)
    if not np.isfinite(allpts).all():
        raise RtStructError("a contour coordinate is NaN or infinite")
    zs = []
    for c in contours:
        if np.ptp(c[:, 2]) > PLANE_TOLERANCE_MM:
            raise RtStructError(
                "a contour is not in an axial plane (its z varies); only axial contours are read"
            )
        zs.append(float(c[0, 2]))
    planes = np.unique(np.round(zs, 3))
    if planes.size < 2:
        raise RtStructError("the contours lie in one plane; a surface needs two slices or more")
    dz = float(np.diff(planes).min())
    steps = (planes - planes[0]) / dz
    if np.abs(steps - np.rint(steps)).max() * dz > PLANE_TOLERANCE_MM:
        raise RtStructError("the contour planes are not evenly spaced slices")
    px = min(IN_PLANE_PIXEL_MM, dz / 2)
    lo = allpts[:, :2].min(axis=0) - MARGIN_PIXELS * px
    hi = allpts[:, :2].max(axis=0) + MARGIN_PIXELS * px
    nx, ny = (np.ceil((hi - lo) / px).astype(int) + 1).tolist()
    nz = int(np.rint(steps[-1])) + 1
    affine = np.diag([px, px, dz, 1.0])
    affine[:3, 3] = [lo[0], lo[1], planes[0]]
    return affine, (nx, ny, nz)


def read_header(data: bytes) -> VolumeHeader:
    """The grid the contours are rasterised on and the ROIs as segments; raises
    VolumeError."""
    from services.anatomy.volumes import Segment, VolumeError, VolumeHeader

    try:
        rois = _rois(_dataset(data))
        affine, shape = _grid(rois)
    except RtStructError as exc:
        raise VolumeError(exc.message) from None
    numbers = [r.number for r in rois]
    if len(set(numbers)) != len(numbers) or min(numbers) < 1:
        raise VolumeError("the RT Structure Set's ROI numbers must be distinct and positive")
    segments = tuple(Segment(r.number, r.name) for r in rois)
    return VolumeHeader("rtstruct", shape, affine, "LPS", segments)


_DRAW_ORDER = {"boundary": 0, "tissue": 1, "obstacle": 2}


def read_labels(
    data: bytes, header: VolumeHeader, table: Mapping[int, LabelRule]
) -> npt.NDArray[np.int32]:
    """The label volume the contours of the table's ROIs describe (ROI numbers as labels,
    0 elsewhere)."""
    from skimage.draw import polygon

    from services.anatomy.volumes import VolumeError

    try:
        rois = _rois(_dataset(data))
    except RtStructError as exc:
        raise VolumeError(exc.message) from None
    labels = np.zeros(header.shape, dtype=np.int32)
    inv = np.linalg.inv(header.affine_lps)
    drawn = sorted(
        (r for r in rois if r.number in table), key=lambda r: _DRAW_ORDER[table[r.number].role]
    )
    for roi in drawn:
        mask = np.zeros(header.shape, dtype=bool)
        for c in roi.contours:
            ijk = (inv @ np.c_[c, np.ones(len(c))].T)[:3].T
            k = int(np.rint(ijk[0, 2]))
            if not 0 <= k < header.shape[2]:
                raise VolumeError("a contour lies outside the structure set's own grid")
            rr, cc = polygon(ijk[:, 0], ijk[:, 1], shape=header.shape[:2])
            mask[rr, cc, k] ^= True  # even-odd: an inner contour is a hole
        labels[mask] = roi.number
    return labels


def _key(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_")


def default_table(header: VolumeHeader) -> dict[int, LabelRule]:
    """The lung table by ROI name (:data:`DEFAULT_ROI_NAMES`); raises VolumeError when no
    ROI is named like a lung."""
    from services.anatomy.volumes import LabelRule, VolumeError

    table = {
        s.label: LabelRule(*DEFAULT_ROI_NAMES[_key(s.name)])  # type: ignore[arg-type]
        for s in header.segments
        if _key(s.name) in DEFAULT_ROI_NAMES
    }
    if not any(rule.role == "boundary" for rule in table.values()):
        raise VolumeError(
            "no ROI is named like a lung (e.g. Lung_L, Lung_R, Lungs), so there is no "
            "boundary; send a label_table mapping ROI names to structures and roles",
            field="label_table",
        )
    return table
