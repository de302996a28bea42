"""Label volumes in: NIfTI and NRRD (Slicer ``.seg.nrrd``) segmentations become closed
surfaces in LPS millimetres.

A label volume says which structure each voxel belongs to; the planner needs closed
triangle surfaces. For each structure of the label table (several labels may make one
structure, e.g. five lung lobes one boundary) the voxels are turned into a surface by
marching cubes at level 0.5 in voxel index space, mapped through the volume's own
voxel -> world matrix (oblique and mirrored ones included) into LPS, smoothed lightly with
Taubin's filter (which, unlike plain Laplacian smoothing, does not shrink the surface) and
decimated to a triangle budget with quadric edge collapse.

Every extracted surface reports its deviation: the largest distance between it and the raw
marching-cubes surface, measured both ways. It is kept at or below half the smallest voxel
spacing (the resolution the segmentation itself has): when smoothing and decimation would
move the surface further, decimation is reduced, and in the end the raw surface is used.

Header reads (:func:`read_header`) touch only the first few hundred bytes, so an upload
can be refused at once for a wrong file; reading the voxels and extracting the surfaces is
heavy and runs where the anatomy is prepared, off the request path.
"""

from __future__ import annotations

import gzip
import io
import json
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
import trimesh
from numba import njit

from services.anatomy.frames import ras_lps_matrix
from services.anatomy.ingest import ROLES, Role, Structure, describe_structure, load_mesh
from services.anatomy.triangle_bvh import exact_distance_mm

FloatArray = npt.NDArray[np.float64]

VOLUME_FORMATS: dict[str, str] = {
    ".seg.nrrd": "seg.nrrd",
    ".nii.gz": "nii.gz",
    ".nii": "nii",
    ".nrrd": "nrrd",
    ".dcm": "rtstruct",
}
"""File name endings of label volumes -> format (longest ending first). A ``.dcm`` must be
an RT Structure Set: its contours are rasterised into a label volume
(services/anatomy/rtstruct.py)."""

MAX_TABLE_ENTRIES = 256
MAX_TABLE_CHARS = 65_536

SMOOTHING_ITERATIONS = 4
"""Taubin passes: enough to take the voxel staircase off a surface, few enough to leave
room under the half-voxel tolerance for decimation (on the bundled phantom's lungs, 10
passes alone moved the surface 0.75 of the 1 mm allowed and blocked most decimation)."""

MIN_TRIANGLES_PER_STRUCTURE = 200


@dataclass(frozen=True)
class LabelRule:
    """Where the voxels of one label go: a structure (several labels may share one) and
    its role."""

    structure: str
    role: Role


def _lung_default() -> dict[int, LabelRule]:
    table = {
        label: LabelRule("lungs", "boundary")
        for label in (10, 11, 12, 13, 14)  # upper/lower left, upper/middle/lower right lobe
    }
    table[16] = LabelRule("trachea", "obstacle")
    table[53] = LabelRule("pulmonary_vein", "obstacle")
    return table


DEFAULT_LUNG_TABLE: Mapping[int, LabelRule] = _lung_default()
"""The table used when an upload gives none: TotalSegmentator's ``total`` task label
numbers (docs/formats.md). The five lung lobes (10-14) are one boundary, ``lungs``; the
trachea (16) and the pulmonary veins (53) are obstacles. Labels of the table that the
volume lacks are skipped with this table (an explicit table must find every label)."""


class VolumeError(ValueError):
    """A label volume or its table is unusable; ``message`` says what to fix (never quoting
    file content). ``field`` is ``file`` or ``label_table``."""

    def __init__(self, message: str, *, field: str = "file") -> None:
        super().__init__(message)
        self.message = message
        self.field = field


@dataclass(frozen=True)
class Segment:
    """One named segment of a Slicer ``.seg.nrrd``."""

    label: int
    name: str


@dataclass(frozen=True)
class VolumeHeader:
    """What a label volume's header says, read without touching the voxels."""

    format: str
    shape: tuple[int, int, int]
    affine_lps: FloatArray
    """4x4: voxel index (i, j, k, 1) -> LPS mm."""
    source_frame: str
    """The world frame the file states (NIfTI: always RAS; NRRD: its ``space``)."""
    segments: tuple[Segment, ...] = ()

    @property
    def spacing_mm(self) -> tuple[float, float, float]:
        """Voxel edge lengths along i, j, k (columns of the matrix)."""
        norms = np.linalg.norm(self.affine_lps[:3, :3], axis=0)
        return (float(norms[0]), float(norms[1]), float(norms[2]))

    @property
    def voxel_count(self) -> int:
        return int(np.prod(self.shape))

    def summary(self) -> dict[str, Any]:
        """Wire form for the anatomy's ``source``."""
        return {
            "format": self.format,
            "shape": list(self.shape),
            "spacing_mm": [round(v, 6) for v in self.spacing_mm],
            "source_frame": self.source_frame,
            "affine_lps": [[round(float(v), 9) for v in row] for row in self.affine_lps],
            "segments": [{"label": s.label, "name": s.name} for s in self.segments],
        }


def volume_format(filename: str) -> str | None:
    """The label-volume format a file name ends in, or None."""
    name = filename.lower()
    for suffix, fmt in VOLUME_FORMATS.items():
        if name.endswith(suffix):
            return fmt
    return None


# ---------------------------------------------------------------------------------------
# headers


def _nifti_bytes(data: bytes, fmt: str, limit: int | None) -> bytes:
    if fmt == "nii":
        return data if limit is None else data[:limit]
    try:
        with gzip.GzipFile(fileobj=io.BytesIO(data)) as fh:
            return fh.read() if limit is None else fh.read(limit)
    except (OSError, EOFError, zlib.error):
        raise VolumeError(
            "the file name ends in .nii.gz but the file is not complete gzip data; "
            "upload the whole file (or name an uncompressed one .nii)"
        ) from None


def _nifti_header(head: bytes) -> Any:
    import nibabel as nib

    if len(head) < 348:
        raise VolumeError("not a NIfTI file: shorter than a NIfTI header")
    for cls, size in ((nib.Nifti1Header, 348), (nib.Nifti2Header, 540)):
        for order in ("<", ">"):
            if int(np.frombuffer(head[:4], dtype=f"{order}i4")[0]) == size:
                try:
                    return cls.from_fileobj(io.BytesIO(head))
                except Exception:
                    raise VolumeError("the NIfTI header is corrupt; re-export the volume") from None
    raise VolumeError("not a NIfTI-1 or NIfTI-2 file (its header size field is wrong)")


def _three_d(shape: tuple[int, ...], what: str) -> tuple[int, int, int]:
    dims = tuple(int(v) for v in shape)
    while len(dims) > 3 and dims[-1] == 1:
        dims = dims[:-1]
    if len(dims) != 3 or min(dims) < 1:
        raise VolumeError(
            f"{what} must be a 3D label volume (got dimensions {list(dims)}); save one "
            "labelmap volume (in Slicer: export the segmentation to a labelmap)"
        )
    return (dims[0], dims[1], dims[2])


def _checked_affine(affine: FloatArray, what: str) -> FloatArray:
    a = np.asarray(affine, dtype=np.float64)
    if a.shape != (4, 4) or not np.isfinite(a).all():
        raise VolumeError(f"{what}: the voxel-to-world matrix is missing or not finite")
    lin = a[:3, :3]
    norms = np.linalg.norm(lin, axis=0)
    if not (norms > 1e-6).all() or abs(np.linalg.det(lin)) <= 1e-9 * float(np.prod(norms)):
        raise VolumeError(f"{what}: the voxel-to-world matrix is singular (a zero voxel size?)")
    return a


_SPACE_SIGNS = {
    "left-posterior-superior": (1.0, 1.0, 1.0),
    "lps": (1.0, 1.0, 1.0),
    "right-anterior-superior": (-1.0, -1.0, 1.0),
    "ras": (-1.0, -1.0, 1.0),
    "left-anterior-superior": (1.0, -1.0, 1.0),
    "las": (1.0, -1.0, 1.0),
}
_SPACE_NAMES = {
    (1.0, 1.0, 1.0): "LPS",
    (-1.0, -1.0, 1.0): "RAS",
    (1.0, -1.0, 1.0): "LAS",
}


def _nrrd_header(data: bytes) -> tuple[dict[str, Any], int]:
    import nrrd

    end = data.find(b"\n\n", 0, 1 << 20)
    if not data.startswith(b"NRRD") or end < 0:
        raise VolumeError("not an NRRD file (it must start with NRRD and an attached header)")
    try:
        header = dict(nrrd.read_header(io.BytesIO(data[: end + 2])))
    except Exception:
        raise VolumeError("the NRRD header cannot be read; re-export the volume") from None
    return header, end + 2


def read_header(data: bytes, fmt: str) -> VolumeHeader:
    """The header of a label volume (cheap: reads no voxels); raises VolumeError."""
    if not data:
        raise VolumeError("file is empty")
    if fmt == "rtstruct":
        from services.anatomy import rtstruct

        return rtstruct.read_header(data)
    if fmt in ("nii", "nii.gz"):
        hdr = _nifti_header(_nifti_bytes(data, fmt, 544))
        shape = _three_d(hdr.get_data_shape(), "the NIfTI file")
        if not np.issubdtype(hdr.get_data_dtype(), np.number):
            raise VolumeError("the NIfTI voxels are not numbers; a label volume holds integers")
        # NIfTI world coordinates are RAS by definition (sform, else qform)
        affine = _checked_affine(ras_lps_matrix() @ hdr.get_best_affine(), "the NIfTI file")
        return VolumeHeader(fmt, shape, affine, "RAS")
    if fmt in ("nrrd", "seg.nrrd"):
        header, _ = _nrrd_header(data)
        if header.get("data file") or header.get("datafile"):
            raise VolumeError("detached NRRD data (.nhdr) is not accepted; save one .nrrd file")
        shape = _three_d(tuple(header.get("sizes", ())), "the NRRD file")
        if int(header.get("dimension", 0)) != 3:
            raise VolumeError(
                "the NRRD has more than one layer; save the segmentation as a single-layer "
                "labelmap (in Slicer: export to a labelmap volume)"
            )
        space = str(header.get("space", "")).strip().lower()
        if space not in _SPACE_SIGNS:
            raise VolumeError(
                "the NRRD has no patient space (its 'space' must be left-posterior-superior, "
                "right-anterior-superior or left-anterior-superior); save it with its geometry"
            )
        signs = np.array(_SPACE_SIGNS[space])
        dirs = header.get("space directions")
        origin = header.get("space origin")
        if dirs is None or origin is None:
            raise VolumeError("the NRRD lacks 'space directions' or 'space origin'")
        affine = np.eye(4)
        affine[:3, :3] = np.asarray(dirs, dtype=np.float64).T * signs[:, None]
        affine[:3, 3] = np.asarray(origin, dtype=np.float64) * signs
        segments = _segments(header)
        name = _SPACE_NAMES[_SPACE_SIGNS[space]]
        return VolumeHeader(fmt, shape, _checked_affine(affine, "the NRRD file"), name, segments)
    raise VolumeError(f"not a label-volume format: {fmt}")


def _segments(header: Mapping[str, Any]) -> tuple[Segment, ...]:
    """Slicer's segment metadata (``SegmentN_Name`` / ``SegmentN_LabelValue`` fields)."""
    out = []
    n = 0
    while f"Segment{n}_Name" in header or f"Segment{n}_LabelValue" in header:
        name = str(header.get(f"Segment{n}_Name", "")).strip()
        try:
            label = int(str(header.get(f"Segment{n}_LabelValue", "")).strip())
        except ValueError:
            raise VolumeError(f"segment {n} of the .seg.nrrd has no integer label value") from None
        out.append(Segment(label, name or f"segment{n}"))
        n += 1
    return tuple(out)


# ---------------------------------------------------------------------------------------
# the label table


def parse_label_table(text: str | None, header: VolumeHeader) -> tuple[dict[int, LabelRule], bool]:
    """(label -> rule, strict) from the upload's JSON table, or the lung default.

    The table is ``{"<label>": {"structure": NAME, "role": "boundary"|"obstacle"}, ...}``;
    for a ``.seg.nrrd`` a key may also be a segment's name. ``strict`` is True for an
    explicit table: every label it names must then have voxels.
    """
    if text is None or not text.strip():
        if header.format == "rtstruct":
            from services.anatomy import rtstruct

            return rtstruct.default_table(header), False
        return dict(DEFAULT_LUNG_TABLE), False
    if len(text) > MAX_TABLE_CHARS:
        raise _table_error(f"is longer than {MAX_TABLE_CHARS} characters")
    try:
        raw = json.loads(text)
    except (ValueError, RecursionError):
        raise _table_error("is not valid JSON") from None
    if not isinstance(raw, dict) or not raw:
        raise _table_error("must be a non-empty JSON object")
    if len(raw) > MAX_TABLE_ENTRIES:
        raise _table_error(f"has more than {MAX_TABLE_ENTRIES} labels")
    by_name = {s.name: s.label for s in header.segments}
    table: dict[int, LabelRule] = {}
    roles: dict[str, str] = {}
    for key, value in raw.items():
        label = _table_label(str(key), by_name)
        if not isinstance(value, dict) or set(value) - {"structure", "role"}:
            raise _table_error(f'entry {key!r} must be {{"structure": NAME, "role": ROLE}}')
        structure = value.get("structure")
        role = value.get("role")
        if not isinstance(structure, str) or not 1 <= len(structure.strip()) <= 200:
            raise _table_error(f"entry {key!r}: structure must be a name of 1-200 characters")
        if role not in ROLES:
            raise _table_error(f"entry {key!r}: role must be one of {', '.join(ROLES)}")
        structure = structure.strip()
        if roles.setdefault(structure, role) != role:
            raise _table_error(f"structure {structure!r} is given both roles")
        if label in table:
            raise _table_error(f"label {label} is listed twice")
        table[label] = LabelRule(structure, role)
    if "boundary" not in roles.values():
        raise _table_error("names no boundary structure; give at least one label the role boundary")
    if header.segments:
        known = {s.label for s in header.segments}
        missing = sorted(set(table) - known)
        if missing:
            raise _table_error(
                f"names label(s) {missing} that are not segments of this file (its "
                f"segments are {sorted(known)})"
            )
    return table, True


def _table_label(key: str, by_name: Mapping[str, int]) -> int:
    if key.isascii() and key.isdigit():
        label = int(key)
        if not 1 <= label <= 2**31 - 1:
            raise _table_error(f"label {key} is out of range (1 to 2^31-1; 0 is background)")
        return label
    if key in by_name:
        return by_name[key]
    known = ", ".join(sorted(by_name)) if by_name else "none: use label numbers"
    raise _table_error(f"key {key!r} is neither a label number nor a segment name ({known})")


def _table_error(message: str) -> VolumeError:
    return VolumeError(f"the label table {message}", field="label_table")


def table_json(table: Mapping[int, LabelRule]) -> dict[str, dict[str, str]]:
    """Stored / wire form of a table (keys as decimal strings, sorted by label)."""
    return {str(k): {"structure": r.structure, "role": r.role} for k, r in sorted(table.items())}


def table_from_json(obj: Mapping[str, Mapping[str, str]]) -> dict[int, LabelRule]:
    return {int(k): LabelRule(v["structure"], v["role"]) for k, v in obj.items()}  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------
# voxels


def read_labels(
    data: bytes, header: VolumeHeader, table: Mapping[int, LabelRule] | None = None
) -> npt.NDArray[np.integer[Any]]:
    """The label of every voxel, indexed [i, j, k] like the header's matrix; raises
    VolumeError for a truncated file or non-integer labels. An RT Structure Set is drawn
    from its contours, only the ROIs of ``table``."""
    if header.format == "rtstruct":
        from services.anatomy import rtstruct

        return rtstruct.read_labels(data, header, table or {})
    try:
        if header.format in ("nii", "nii.gz"):
            import nibabel as nib

            raw = _nifti_bytes(data, header.format, None)
            head = _nifti_header(raw[:544])
            cls = nib.Nifti2Image if isinstance(head, nib.Nifti2Header) else nib.Nifti1Image
            img = cls.from_bytes(raw)
            values = np.asanyarray(img.dataobj)
        else:
            import nrrd

            hdr, start = _nrrd_header(data)
            values = nrrd.read_data(hdr, io.BytesIO(data[start:]), index_order="F")
    except VolumeError:
        raise
    except Exception:
        raise VolumeError(
            "the volume's voxels cannot be read (truncated or corrupt file); re-export it"
        ) from None
    values = np.asarray(values).reshape(header.shape)
    if np.issubdtype(values.dtype, np.integer):
        return values  # the file's own type: a CT-sized volume of uint8 stays small
    if not np.isfinite(values).all() or not np.array_equal(values, np.rint(values)):
        raise VolumeError("the volume holds non-integer values: it is an image, not a label volume")
    if values.min(initial=0) < -(2**31) or values.max(initial=0) > 2**31 - 1:
        raise VolumeError("the volume's labels do not fit 32-bit integers")
    return values.astype(np.int32)


# ---------------------------------------------------------------------------------------
# surfaces


@dataclass(frozen=True)
class VolumeSurface:
    """One structure extracted from a label volume (vertices in LPS mm)."""

    structure: str
    role: Role
    labels: tuple[int, ...]
    vertices: FloatArray
    faces: npt.NDArray[np.int64]
    raw_triangle_count: int
    surface_deviation_mm: float
    """Largest distance between this surface and the raw marching-cubes surface."""
    notes: tuple[str, ...] = ()


@dataclass(frozen=True)
class Extraction:
    surfaces: tuple[VolumeSurface, ...]
    notes: tuple[str, ...] = field(default=())
    """Volume-wide facts (labels present but not in the table, skipped default labels)."""


def extract_surfaces(
    labels: npt.NDArray[np.integer[Any]],
    header: VolumeHeader,
    table: Mapping[int, LabelRule],
    *,
    strict: bool,
    triangle_budget: int,
) -> Extraction:
    """Closed LPS surfaces for every structure of ``table`` (see the module docstring).

    ``triangle_budget`` is shared between the structures in proportion to their raw
    surfaces. Raises VolumeError when a listed label is empty (``strict``) or no boundary
    structure has voxels.
    """
    present = {int(v) for v in np.unique(labels) if v != 0}
    groups: dict[str, tuple[Role, list[int]]] = {}
    for label, rule in sorted(table.items()):
        groups.setdefault(rule.structure, (rule.role, []))[1].append(label)
    notes: list[str] = []
    empty = sorted(set(table) - present)
    if empty and strict:
        listed = ", ".join(f"{v} ({table[v].structure})" for v in empty)
        raise VolumeError(
            f"label(s) {listed} of the label table have no voxels in the volume (its labels "
            f"are {sorted(present)[:64]})",
            field="label_table",
        )
    if empty:
        notes.append(f"default table: label(s) {empty} are absent from the volume, skipped")
    unlisted = sorted(present - set(table))
    if unlisted:
        notes.append(f"label(s) {unlisted[:64]} are not in the label table: ignored")
    if not any(role == "boundary" and set(ls) & present for role, ls in groups.values()):
        raise VolumeError(
            "no boundary label of the label table has voxels in the volume, so the anatomy "
            f"has no boundary (the volume's labels are {sorted(present)[:64]})",
            field="label_table",
        )
    raw: list[tuple[str, Role, tuple[int, ...], trimesh.Trimesh]] = []
    for structure, (role, group) in groups.items():
        used = tuple(v for v in group if v in present)
        if used:
            raw.append((structure, role, used, _marching_cubes(labels, used, header)))
    total = sum(len(m.faces) for *_, m in raw)
    tol = 0.5 * min(header.spacing_mm)
    surfaces = []
    for structure, role, used, mesh in raw:
        share = max(MIN_TRIANGLES_PER_STRUCTURE, int(triangle_budget * len(mesh.faces) / total))
        surfaces.append(_simplified(structure, role, used, mesh, share, tol))
    return Extraction(tuple(surfaces), tuple(notes))


def _marching_cubes(
    labels: npt.NDArray[np.integer[Any]], used: tuple[int, ...], header: VolumeHeader
) -> trimesh.Trimesh:
    from skimage.measure import marching_cubes

    mask = np.isin(labels, used)
    lo = [
        int(np.flatnonzero(mask.any(axis=tuple(a for a in range(3) if a != d)))[0])
        for d in range(3)
    ]
    hi = [
        int(np.flatnonzero(mask.any(axis=tuple(a for a in range(3) if a != d)))[-1])
        for d in range(3)
    ]
    # one empty voxel all round so a structure touching the volume's edge still closes
    sub = np.pad(mask[lo[0] : hi[0] + 1, lo[1] : hi[1] + 1, lo[2] : hi[2] + 1], 1)
    verts, faces, _, _ = marching_cubes(sub.astype(np.float32), level=0.5, allow_degenerate=False)
    ijk = verts.astype(np.float64) + (np.asarray(lo, dtype=np.float64) - 1.0)
    a = header.affine_lps
    world = ijk @ a[:3, :3].T + a[:3, 3]
    mesh = trimesh.Trimesh(world, faces.astype(np.int64), process=True)
    if mesh.volume < 0:  # a mirrored matrix turns the winding inside out
        mesh.invert()
    return mesh


def _simplified(
    structure: str,
    role: Role,
    used: tuple[int, ...],
    raw: trimesh.Trimesh,
    budget: int,
    tol_mm: float,
) -> VolumeSurface:
    """The smoothed, decimated surface closest to ``budget`` triangles within ``tol_mm``."""
    smooth = raw.copy()
    trimesh.smoothing.filter_taubin(smooth, lamb=0.5, nu=0.53, iterations=SMOOTHING_ITERATIONS)
    notes: list[str] = []
    candidates: list[trimesh.Trimesh] = []
    target = budget
    while target < len(smooth.faces):
        candidates.append(smooth.simplify_quadric_decimation(face_count=target))
        target = int(target * 1.6) + 1
    candidates.append(smooth)
    chosen: trimesh.Trimesh | None = None
    deviation = 0.0
    for cand in candidates:
        if not cand.is_watertight or len(cand.faces) == 0:
            continue
        deviation = surface_deviation_mm(cand, raw)
        if deviation <= tol_mm:
            chosen = cand
            break
    if chosen is None:
        chosen, deviation = raw, 0.0
        notes.append("smoothing would move the surface more than half a voxel: raw surface kept")
    if len(chosen.faces) > budget:
        notes.append(
            f"{len(chosen.faces)} triangles, above the budget share of {budget}, to stay "
            f"within {tol_mm:.3g} mm of the voxel surface"
        )
    if chosen.volume < 0:
        chosen.invert()
    return VolumeSurface(
        structure=structure,
        role=role,
        labels=used,
        vertices=np.asarray(chosen.vertices, dtype=np.float64),
        faces=np.asarray(chosen.faces, dtype=np.int64),
        raw_triangle_count=len(raw.faces),
        surface_deviation_mm=float(deviation),
        notes=tuple(notes),
    )


def _probe_points(mesh: trimesh.Trimesh) -> FloatArray:
    """Vertices, edge midpoints and centroids: where a flat triangle can be farthest from a
    curved reference surface is at one of these or between them by far less."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    tri = v[np.asarray(mesh.faces)]
    mids = 0.5 * (tri + np.roll(tri, -1, axis=1))
    return np.vstack([v, mids.reshape(-1, 3), tri.mean(axis=1)])


def distances_to_surface_mm(points: FloatArray, mesh: trimesh.Trimesh) -> FloatArray:
    """Exact unsigned distance from each point to the triangles of ``mesh``."""
    from services.anatomy.triangle_bvh import build_triangle_bvh

    tris = np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces)]
    bvh = build_triangle_bvh(
        tris, np.zeros(len(tris), dtype=np.int32), np.zeros(1, dtype=np.int32), ("s",), ("s",), 1
    )
    return _distances(
        np.ascontiguousarray(points, dtype=np.float64), bvh.triangles, bvh.triangle_part,
        bvh.field_range, bvh.field_root, bvh.node_lo, bvh.node_hi, bvh.node_a, bvh.node_b,
        bvh.node_count,
    )  # fmt: skip


@njit(cache=True, nogil=True)
def _distances(
    points: FloatArray,
    triangles: FloatArray,
    triangle_part: npt.NDArray[np.int32],
    field_range: npt.NDArray[np.int32],
    field_root: npt.NDArray[np.int32],
    node_lo: FloatArray,
    node_hi: FloatArray,
    node_a: npt.NDArray[np.int32],
    node_b: npt.NDArray[np.int32],
    node_count: npt.NDArray[np.int32],
) -> FloatArray:
    skip = np.zeros(1, dtype=np.uint8)
    out = np.empty(points.shape[0])
    hint = -1
    for n in range(points.shape[0]):
        d, hint = exact_distance_mm(
            triangles, triangle_part, skip, False, field_range, field_root, node_lo, node_hi,
            node_a, node_b, node_count, 0, points[n, 0], points[n, 1], points[n, 2], np.inf,
            hint,
        )  # fmt: skip
        out[n] = d
    return out


def surface_deviation_mm(a: trimesh.Trimesh, b: trimesh.Trimesh) -> float:
    """Largest distance from either surface to the other (a two-sided Hausdorff distance,
    probed at vertices, edge midpoints and centroids)."""
    ab = distances_to_surface_mm(_probe_points(a), b)
    ba = distances_to_surface_mm(_probe_points(b), a)
    return float(max(ab.max(initial=0.0), ba.max(initial=0.0)))


def binary_stl(vertices: FloatArray, faces: npt.NDArray[np.int64]) -> bytes:
    """A binary STL of the surface (how extracted surfaces are stored, like uploads)."""
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    data = mesh.export(file_type="stl")
    assert isinstance(data, bytes)
    return data


@dataclass(frozen=True)
class ExtractedStructure:
    """A surface of a label volume, stored as binary STL and validated like an upload."""

    stl: bytes
    structure: Structure
    surface: VolumeSurface


def structures_from_volume(
    data: bytes,
    fmt: str,
    table: Mapping[int, LabelRule],
    *,
    strict: bool,
    triangle_budget: int,
    max_triangles: int,
) -> tuple[list[ExtractedStructure], tuple[str, ...]]:
    """Read, extract and validate: the structures of an uploaded label volume and the
    volume-wide notes. Raises VolumeError, or MeshValidationError for a surface the mesh
    checks refuse (the same checks as an uploaded mesh)."""
    header = read_header(data, fmt)
    labels = read_labels(data, header, table)
    extraction = extract_surfaces(
        labels, header, table, strict=strict, triangle_budget=triangle_budget
    )
    del labels
    out = []
    budget = max_triangles
    for surf in extraction.surfaces:
        stl = binary_stl(surf.vertices, surf.faces)
        s = load_mesh(
            stl,
            "surface.stl",
            role=surf.role,
            structure=surf.structure,
            max_triangles=max(1, budget),
        )
        budget -= s.triangle_count
        out.append(ExtractedStructure(stl, s, surf))
    return out, extraction.notes


def describe_extracted(e: ExtractedStructure) -> dict[str, Any]:
    """:func:`describe_structure` plus where the surface came from and how far it is from
    the voxels."""
    meta = describe_structure(e.structure)
    meta["format"] = "label-volume"
    meta["source_labels"] = list(e.surface.labels)
    meta["surface_deviation_mm"] = round(e.surface.surface_deviation_mm, 6)
    meta["notes"] = [
        f"extracted from label(s) {list(e.surface.labels)}: {e.surface.raw_triangle_count} "
        f"marching-cubes triangles, smoothed and decimated to {e.structure.triangle_count}",
        *e.surface.notes,
        *meta["notes"],
    ]
    return meta
