"""Mesh ingest: parse an uploaded STL/OBJ/PLY/VTK/VTP and refuse anything the planner cannot trust.

trimesh is lenient by design (an empty Scene for random bytes, truncated binary STL or an
empty file; NaN vertices silently dropped with their faces on processing), so this module
checks the raw bytes itself before and after trimesh parses them and raises
``MeshValidationError`` with a message that says what to fix.  Messages never quote file
content: STL headers and solid names often carry patient identifiers.
"""

from __future__ import annotations

import hashlib
import io
import re
import threading
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import numpy.typing as npt
import trimesh

from services.anatomy.frames import FRAMES, to_lps

Role = Literal["obstacle", "boundary", "tissue"]
ROLES: tuple[Role, ...] = ("obstacle", "boundary", "tissue")
GEOMETRY_ROLES: tuple[Role, ...] = ("obstacle", "boundary")
"""Roles the needle must keep clear of or inside; a ``tissue`` structure is neither: it
only says which tissue parameters apply where the needle runs through it."""

if TYPE_CHECKING:
    from services.anatomy.tissue_regions import TissueRegion
FORMATS = {".stl": "stl", ".obj": "obj", ".ply": "ply", ".vtk": "vtk", ".vtp": "vtp"}
VTK_FORMATS = ("vtk", "vtp")
"""Read by services.anatomy.vtk_models (not trimesh); they may state their own frame."""

# Distinct non-zero attribute words above this are treated as colour data, not labels.
MAX_LABELS = 64
# A face whose doubled area is below this fraction of the squared bounding-box diagonal is
# degenerate: it has no usable normal and breaks inside/outside tests.
DEGENERATE_REL_AREA = 1e-12

_PARTS_LOCK = threading.Lock()
_BINARY_STL_HEADER = 84
_BINARY_STL_RECORD = 50
_STL_DTYPE = np.dtype([("normal", "<f4", (3,)), ("vertices", "<f4", (3, 3)), ("attr", "<u2")])

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


class MeshValidationError(ValueError):
    """An uploaded mesh is unusable; ``message`` tells the user what to fix.

    ``field`` names the offending request part (``file``, ``filename``, ``role``,
    ``structure``, ``max_triangles``) so the API can point at it in a 422.
    """

    def __init__(self, message: str, *, field: str = "file") -> None:
        super().__init__(message)
        self.message = message
        self.field = field


@dataclass(frozen=True, eq=False)
class Structure:
    """One validated anatomy structure (one uploaded file).

    ``face_labels`` holds the binary-STL attribute word per triangle when the file uses it
    (several structures in one file); ``label_names`` maps those words to names.
    ``notes`` records accepted-but-noteworthy facts (e.g. an open obstacle surface).
    """

    name: str
    role: Role
    mesh: trimesh.Trimesh
    triangle_count: int
    bounds_mm: tuple[tuple[float, float, float], tuple[float, float, float]]
    watertight: bool
    content_sha256: str
    source_format: str
    face_labels: npt.NDArray[np.uint16] | None = None
    label_names: tuple[tuple[int, str], ...] = ()
    notes: tuple[str, ...] = ()
    source_frame: str = "LPS"
    """Frame the file's coordinates were in; ``mesh`` is always LPS (frames.to_lps)."""
    tissue: str | None = None
    """For ``role="tissue"``: the tissue-table entry that applies inside the surface."""
    _parts: list[Part] = field(default_factory=list, init=False, repr=False)
    """:func:`structure_parts`, computed once (a label split costs ~0.2 s per 300k
    triangles, and every layer asks for the parts)."""

    def label_name(self, label: int) -> str:
        """Report name of the triangles carrying attribute word ``label``."""
        for value, name in self.label_names:
            if value == label:
                return name
        return self.name if label == 0 else f"{self.name}#{label}"


@dataclass(frozen=True, eq=False)
class Part:
    """A named, separately reported piece of geometry (a structure or one label of it).

    ``closed`` parts have a well-defined inside (watertight, outward-oriented); open
    parts only have an unsigned distance.
    """

    name: str
    structure: str
    role: Role
    vertices: FloatArray
    faces: npt.NDArray[np.int32]
    closed: bool
    enclosure_faces: npt.NDArray[np.int32] | None = None
    """For one label of a closed labelled surface whose piece alone is open: the faces of
    the closed union of the structure's open labels, which define this part's inside
    (``closed`` is then True). Distances stay those to the part's own ``faces``."""

    @property
    def triangles(self) -> FloatArray:
        """(M, 3, 3) float64 triangle corner coordinates in mm."""
        return np.ascontiguousarray(self.vertices[self.faces], dtype=np.float64)

    @property
    def inside_triangles(self) -> FloatArray:
        """Triangles of the closed surface that bounds this part's inside (closed parts)."""
        faces = self.faces if self.enclosure_faces is None else self.enclosure_faces
        return np.ascontiguousarray(self.vertices[faces], dtype=np.float64)


def enclosing_surfaces(parts: Sequence[Part]) -> list[FloatArray]:
    """The distinct closed surfaces bounding the insides of ``parts`` (each once).

    Labels of one closed surface share its union: counting it per label would make a
    winding number or a crossing count read 2 inside.
    """
    out: list[FloatArray] = []
    seen: set[str] = set()
    for p in parts:
        if not p.closed:
            continue
        if p.enclosure_faces is None:
            out.append(p.inside_triangles)
        elif p.structure not in seen:
            seen.add(p.structure)
            out.append(p.inside_triangles)
    return out


@dataclass(frozen=True, eq=False)
class Anatomy:
    """An ordered set of uniquely named structures with a content hash (cache key)."""

    structures: tuple[Structure, ...]
    content_hash: str = field(default="")

    @staticmethod
    def from_structures(structures: Iterable[Structure]) -> Anatomy:
        """Build an anatomy, refusing duplicate names; the hash covers names, roles, bytes."""
        items = tuple(structures)
        if not items:
            raise MeshValidationError("an anatomy needs at least one structure", field="files")
        seen: set[str] = set()
        for s in items:
            if s.name in seen:
                raise MeshValidationError(
                    f"structure name {s.name!r} is used twice; give each file its own name",
                    field="structure",
                )
            seen.add(s.name)
        for s in items:
            for _, label in s.label_names:
                if label in seen:
                    raise MeshValidationError(
                        f"label name {label!r} of structure {s.name!r} is already the name of "
                        "another structure or label; give each its own name",
                        field="label_names",
                    )
                seen.add(label)
        digest = hashlib.sha256(b"capstan-anatomy-v1\n")
        for s in items:
            digest.update(f"{s.name}\0{s.role}\0{s.content_sha256}\0".encode())
            if s.tissue is not None:
                digest.update(f"tissue={s.tissue}\0".encode())
            for value, name in s.label_names:
                digest.update(f"{value}={name}\0".encode())
            if s.source_frame != "LPS":  # same bytes, other frame: another geometry
                digest.update(f"frame={s.source_frame}\0".encode())
            digest.update(b"\n")
        return Anatomy(items, digest.hexdigest())

    def geometry_structures(self) -> list[Structure]:
        """The obstacles and boundaries: everything the planner's geometry is built from."""
        return [s for s in self.structures if s.role in GEOMETRY_ROLES]

    def part_names(self) -> list[str]:
        """Names an ``entry_structure`` may take: every obstacle or boundary structure and
        every label part (a tissue region is not something the needle starts from)."""
        names: list[str] = []
        for s in self.geometry_structures():
            names.append(s.name)
            names.extend(p.name for p in structure_parts(s) if p.name != s.name)
        return names

    def structure(self, name: str) -> Structure:
        """The structure called ``name`` (KeyError if absent)."""
        for s in self.structures:
            if s.name == name:
                return s
        raise KeyError(name)

    def parts(self) -> list[Part]:
        """Split obstacles and boundaries into reportable parts (per label when every label
        is closed). Tissue regions are left out: they are not geometry to avoid, and every
        obstacle and boundary path (distance grids, certification, containment) starts here,
        so an anatomy plans the same with or without them."""
        out: list[Part] = []
        for s in self.geometry_structures():
            out.extend(structure_parts(s))
        return out

    def tissue_regions(self) -> list[TissueRegion]:
        """One closed surface per tissue name, in upload order; structures that name the
        same tissue (two nodules) form one region, the union of their disjoint surfaces."""
        from services.anatomy.tissue_regions import TissueRegion

        grouped: dict[str, list[FloatArray]] = {}
        for s in self.structures:
            if s.role == "tissue" and s.tissue is not None:
                verts = np.asarray(s.mesh.vertices, dtype=np.float64)
                faces = np.asarray(s.mesh.faces, dtype=np.int64)
                grouped.setdefault(s.tissue, []).append(verts[faces])
        return [TissueRegion(name, np.concatenate(tris)) for name, tris in grouped.items()]


def describe_structure(s: Structure) -> dict[str, Any]:
    """The stored, reported summary of a validated structure (JSON-ready)."""
    return {
        "name": s.name,
        "role": s.role,
        "triangle_count": s.triangle_count,
        "bounds_mm": [list(s.bounds_mm[0]), list(s.bounds_mm[1])],
        "watertight": s.watertight,
        "content_sha256": s.content_sha256,
        "format": s.source_format,
        "notes": list(s.notes),
        "labels": _labels_out(s),
        **({"tissue": s.tissue} if s.tissue is not None else {}),
    }


def _labels_out(s: Structure) -> list[dict[str, Any]]:
    if not s.label_names or s.face_labels is None:
        return []
    parts = {p.name: p for p in structure_parts(s)}
    return [
        {
            "label": value,
            "name": name,
            "triangle_count": int((s.face_labels == value).sum()),
            "closed_alone": bool(name in parts and parts[name].enclosure_faces is None),
        }
        for value, name in s.label_names
    ]


def structure_parts(s: Structure) -> list[Part]:
    """Parts of one structure: one per label when the labels can be told apart safely.

    Without ``label_names`` a label split is done only if every labelled piece is itself
    closed (splitting would otherwise lose the inside); the whole structure is one part
    then.  With ``label_names`` an obstacle is always split: a piece that is open alone
    takes its inside from the closed union of the open pieces (:func:`load_mesh` has
    refused the file if that union is not closed).  A boundary is one surface and is never
    split into open pieces.
    """
    if not s._parts:
        parts = _split(s)
        with _PARTS_LOCK:
            if not s._parts:
                s._parts.extend(parts)
    return list(s._parts)


def _split(s: Structure) -> list[Part]:
    verts = np.asarray(s.mesh.vertices, dtype=np.float64)
    faces = np.asarray(s.mesh.faces, dtype=np.int32)
    whole = Part(s.name, s.name, s.role, verts, faces, s.watertight)
    if s.face_labels is None:
        return [whole]
    labels = np.unique(s.face_labels)
    if len(labels) < 2:
        return [Part(s.label_name(int(labels[0])), s.name, s.role, verts, faces, s.watertight)]
    alone_closed = {int(v): _closed(verts, faces[s.face_labels == v]) for v in labels}
    if not all(alone_closed.values()) and (
        not s.label_names or s.role == "boundary" or not s.watertight
    ):
        return [whole] if s.watertight else _open_pieces(s, verts, faces, labels)
    open_mask = np.isin(s.face_labels, [v for v, c in alone_closed.items() if not c])
    enclosure = faces[open_mask] if open_mask.any() else None
    pieces: list[Part] = []
    for label in labels:
        sub_faces = faces[s.face_labels == label]
        if alone_closed[int(label)]:
            pieces.append(Part(s.label_name(int(label)), s.name, s.role, verts, sub_faces, True))
        else:
            pieces.append(
                Part(s.label_name(int(label)), s.name, s.role, verts, sub_faces, True, enclosure)
            )
    return pieces


def _open_pieces(
    s: Structure, verts: FloatArray, faces: npt.NDArray[np.int32], labels: npt.NDArray[np.uint16]
) -> list[Part]:
    assert s.face_labels is not None
    return [
        Part(
            s.label_name(int(v)),
            s.name,
            s.role,
            verts,
            faces[s.face_labels == v],
            _closed(verts, faces[s.face_labels == v]),
        )
        for v in labels
    ]


def _closed(verts: FloatArray, faces: npt.NDArray[np.int32]) -> bool:
    return bool(trimesh.Trimesh(verts, faces, process=False).is_watertight)


# ---------------------------------------------------------------------------------------
# raw-byte checks per format


def _fail(message: str, field: str = "file") -> MeshValidationError:
    return MeshValidationError(message, field=field)


def _sniff(data: bytes) -> str:
    """Guess the format from content alone: 'stl-binary', 'stl-ascii', 'ply', 'obj', '?'."""
    if len(data) >= _BINARY_STL_HEADER:
        count = int(np.frombuffer(data, dtype="<u4", count=1, offset=80)[0])
        if _BINARY_STL_HEADER + _BINARY_STL_RECORD * count == len(data):
            return "stl-binary"
    head = data[:4096].lstrip()
    if re.match(rb"ply\r?\n", head):
        return "ply"
    if head[:5].lower() == b"solid" and re.search(rb"\bfacet\b", data[:65536], re.IGNORECASE):
        return "stl-ascii"
    if re.search(rb"(?m)^[ \t]*v[ \t]+[-+0-9.nNiI]", data[:65536]):
        return "obj"
    return "?"


_KIND_NAMES = {
    "stl-binary": "binary STL",
    "stl-ascii": "ASCII STL",
    "ply": "PLY",
    "obj": "OBJ",
    "vtk": "legacy VTK",
    "vtp": "VTK XML PolyData",
}


def _decode_text(data: bytes, what: str) -> str:
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise _fail(
            f"{what} file is not valid text (it contains non-UTF-8 bytes); "
            "re-export it as plain ASCII or binary"
        ) from None


def _floats(tokens: Sequence[bytes] | Sequence[str], what: str) -> FloatArray:
    try:
        return np.asarray(tokens, dtype=np.float64)
    except ValueError:
        raise _fail(f"{what}: a vertex coordinate is not a number; re-export the mesh") from None


def _require_finite(values: FloatArray, what: str) -> None:
    bad = ~np.isfinite(values)
    if bad.any():
        rows = np.flatnonzero(bad.reshape(len(values), -1).any(axis=1))
        raise _fail(
            f"{what}: {len(rows)} vertex coordinate(s) are NaN or infinite "
            f"(first at vertex {int(rows[0])}); repair or re-export the mesh"
        )


def _check_count(count: int, max_triangles: int) -> None:
    if count > max_triangles:
        raise _fail(
            f"mesh has {count} triangles, more than the allowed {max_triangles}; "
            "decimate it (e.g. quadric edge collapse) and upload again",
            field="file",
        )


def _binary_stl_raw(data: bytes, max_triangles: int) -> tuple[int, npt.NDArray[np.uint16]]:
    count = int(np.frombuffer(data, dtype="<u4", count=1, offset=80)[0])
    _check_count(count, max_triangles)
    records = np.frombuffer(data, dtype=_STL_DTYPE, count=count, offset=_BINARY_STL_HEADER)
    _require_finite(records["vertices"].reshape(-1, 3).astype(np.float64), "binary STL")
    return count, records["attr"].copy()


def _ascii_stl_raw(data: bytes, max_triangles: int) -> int:
    text = _decode_text(data, "ASCII STL").lower()
    if "endsolid" not in text:
        raise _fail("ASCII STL is truncated: no 'endsolid' line; re-export the mesh")
    facets = len(re.findall(r"\bfacet\s+normal\b", text))
    ends = len(re.findall(r"\bendfacet\b", text))
    if facets != ends:
        raise _fail("ASCII STL is malformed: facet/endfacet lines do not pair up")
    _check_count(facets, max_triangles)
    coords = re.findall(r"\bvertex[ \t]+(\S+)[ \t]+(\S+)[ \t]+(\S+)", text)
    vertex_lines = len(re.findall(r"\bvertex\b", text))
    if vertex_lines != len(coords) or len(coords) != 3 * facets:
        raise _fail("ASCII STL is malformed: every facet needs exactly three 'vertex x y z' lines")
    if coords:
        _require_finite(_floats(coords, "ASCII STL"), "ASCII STL")
    return facets


_OBJ_V = re.compile(r"(?m)^[ \t]*v[ \t]+([^\r\n#]*)")
_OBJ_F = re.compile(r"(?m)^[ \t]*f[ \t]+([^\r\n#]*)")


def _obj_raw(data: bytes, max_triangles: int) -> int:
    text = _decode_text(data, "OBJ")
    rows = [line.split() for line in _OBJ_V.findall(text)]
    if not rows:
        raise _fail("OBJ has no vertices ('v x y z' lines)")
    if any(len(r) < 3 for r in rows):
        raise _fail("OBJ is malformed: a 'v' line has fewer than three coordinates")
    nv = len(rows)
    coords = _floats([r[:3] for r in rows], "OBJ")
    _require_finite(coords, "OBJ")
    # colours or w after xyz must be numbers too; a NaN there still signals corruption
    extra = [tok for r in rows for tok in r[3:]]
    if extra:
        _require_finite(_floats(extra, "OBJ").reshape(-1, 1), "OBJ")
    triangles = 0
    for line in _OBJ_F.findall(text):
        refs = line.split()
        if len(refs) < 3:
            raise _fail("OBJ is malformed: a face ('f' line) has fewer than three vertices")
        for ref in refs:
            head = ref.split("/", 1)[0]
            try:
                idx = int(head)
            except ValueError:
                raise _fail("OBJ is malformed: a face refers to a non-integer vertex") from None
            if idx == 0 or idx > nv or idx < -nv:
                raise _fail(
                    f"OBJ face refers to vertex {idx} but the file has {nv} vertices; "
                    "re-export the mesh"
                )
        triangles += len(refs) - 2
    _check_count(triangles, max_triangles)
    return triangles


def _ply_raw(data: bytes, max_triangles: int) -> tuple[int, bool]:
    """Check the PLY header; for ASCII bodies scan every vertex number.

    Returns (declared face count, exact) where exact means the declared faces are all
    triangles (so trimesh's count must match), else a lower bound.
    """
    end = re.search(rb"end_header[ \t]*\r?\n", data)
    if end is None:
        raise _fail("PLY header is incomplete (no 'end_header'); re-export the mesh")
    try:
        header = data[: end.start()].decode("ascii")
    except UnicodeDecodeError:
        raise _fail("PLY header is not ASCII text; re-export the mesh") from None
    fmt = None
    elements: list[tuple[str, int, list[list[str]]]] = []
    for raw in header.splitlines()[1:]:
        words = raw.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format" and len(words) >= 2:
            fmt = words[1]
        elif words[0] == "element" and len(words) == 3:
            try:
                elements.append((words[1], int(words[2]), []))
            except ValueError:
                raise _fail("PLY header declares a non-integer element count") from None
        elif words[0] == "property" and elements:
            elements[-1][2].append(words[1:])
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise _fail("PLY header has no valid 'format' line")
    by_name = {name: (count, props) for name, count, props in elements}
    if "vertex" not in by_name or by_name["vertex"][0] == 0:
        raise _fail("PLY declares no vertices")
    if "face" not in by_name or by_name["face"][0] == 0:
        raise _fail("PLY declares no faces; upload a triangle mesh, not a point cloud")
    face_count = by_name["face"][0]
    _check_count(face_count, max_triangles)
    if fmt != "ascii":
        return face_count, False
    body = _decode_text(data[end.end() :], "PLY").splitlines()
    lines = [ln for ln in body if ln.strip()]
    cursor = 0
    exact = True
    triangles = 0
    for name, count, props in elements:
        chunk = lines[cursor : cursor + count]
        if len(chunk) != count:
            raise _fail(f"PLY is truncated: the header declares {count} '{name}' rows")
        cursor += count
        if name == "vertex":
            xyz = [i for i, p in enumerate(props) if p and p[-1] in ("x", "y", "z")]
            if len(xyz) != 3:
                raise _fail("PLY vertices lack x, y, z properties")
            try:
                rows = [ln.split() for ln in chunk]
                coords = np.asarray([[r[i] for i in xyz] for r in rows], dtype=np.float64)
            except (ValueError, IndexError):
                raise _fail("PLY vertex rows are malformed; re-export the mesh") from None
            _require_finite(coords, "PLY")
        elif name == "face":
            try:
                sizes = [int(ln.split(None, 1)[0]) for ln in chunk]
            except ValueError:
                raise _fail("PLY face rows are malformed; re-export the mesh") from None
            if any(k < 3 for k in sizes):
                raise _fail("PLY has a face with fewer than three vertices")
            triangles = sum(k - 2 for k in sizes)
    _check_count(triangles, max_triangles)
    return triangles, exact


# ---------------------------------------------------------------------------------------
# the public entry point


def _as_single_mesh(loaded: object) -> trimesh.Trimesh:
    if isinstance(loaded, trimesh.Trimesh):
        return loaded
    if isinstance(loaded, trimesh.Scene):
        meshes = [g for g in loaded.geometry.values() if isinstance(g, trimesh.Trimesh)]
        meshes = [m for m in meshes if len(m.faces)]
        if not meshes:
            raise _fail("the file contains no triangles; upload a surface mesh")
        if len(meshes) == 1:
            return meshes[0]
        verts: list[FloatArray] = []
        faces: list[IntArray] = []
        offset = 0
        for m in meshes:
            verts.append(np.asarray(m.vertices, dtype=np.float64))
            faces.append(np.asarray(m.faces, dtype=np.int64) + offset)
            offset += len(m.vertices)
        return trimesh.Trimesh(np.vstack(verts), np.vstack(faces), process=False)
    raise _fail("the file contains no triangle mesh (only points, lines or images)")


def load_mesh(
    data: bytes,
    filename: str,
    *,
    role: Role,
    structure: str,
    max_triangles: int,
    label_names: Mapping[int, str] | None = None,
    frame: str = "LPS",
    tissue: str | None = None,
) -> Structure:
    """Parse and validate one uploaded mesh file (units: mm) given in ``frame``; the
    returned mesh is in LPS (services.anatomy.frames).

    Format comes from the extension and must match the content.  Rejects: empty, garbage
    or truncated files, NaN/inf coordinates, no faces, out-of-range indices, degenerate
    (zero-area) triangles, more than ``max_triangles`` triangles, and open (non-watertight)
    surfaces for ``role="boundary"``.  Open obstacles are accepted and noted.

    ``label_names`` names the binary STL attribute words (see :func:`structure_parts`);
    every reader of a stored anatomy passes the names stored with its upload (the content
    hash covers them, so a reader that dropped them would fail with a hash mismatch).

    ``tissue`` names the tissue inside a ``role="tissue"`` surface (default: the structure
    name); such a surface must be closed and carry no labels, and no other role takes one.
    """
    if role not in ROLES:
        raise _fail(f"role must be one of {', '.join(ROLES)}", field="role")
    tissue = _tissue_name(role, structure, tissue)
    if not structure or not structure.strip() or len(structure) > 200:
        raise _fail("structure name must be 1-200 characters", field="structure")
    if max_triangles <= 0:
        raise _fail("max_triangles must be positive", field="max_triangles")
    if frame not in FRAMES:
        raise _fail(f"frame must be one of {', '.join(FRAMES)}", field="frame")
    ext = "." + filename.rsplit(".", 1)[-1].lower() if "." in filename else ""
    if ext not in FORMATS:
        raise _fail("file name must end in .stl, .obj, .ply, .vtk or .vtp", field="filename")
    fmt = FORMATS[ext]
    if not data:
        raise _fail("file is empty")
    attrs: npt.NDArray[np.uint16] | None = None
    if fmt in VTK_FORMATS:
        kind = fmt
        verts, faces, frame = _read_vtk(data, fmt, frame, max_triangles)
    else:
        kind, verts, faces, attrs = _read_with_trimesh(data, fmt, ext, max_triangles)
    got = len(faces)
    if got == 0:
        raise _fail("the file contains no triangles; upload a surface mesh")
    _check_count(got, max_triangles)
    if verts.ndim != 2 or verts.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise _fail("the file does not describe a triangle mesh")
    _require_finite(verts, _KIND_NAMES[kind])
    verts = to_lps(verts, frame)
    if faces.min() < 0 or faces.max() >= len(verts):
        raise _fail("a face refers to a vertex that does not exist; re-export the mesh")
    _check_degenerate(verts, faces)
    return _validated(verts, faces, data, kind, role, structure, tissue, attrs, label_names, frame)


def _read_vtk(
    data: bytes, fmt: str, frame: str, max_triangles: int
) -> tuple[FloatArray, IntArray, str]:
    """Vertices, triangles and frame of a VTK model. The file's own ``SPACE`` wins over the
    upload's default LPS; an upload that says RAS for a file stating LPS is refused."""
    from services.anatomy.vtk_models import VtkModelError, read_vtk_model

    try:
        model = read_vtk_model(data, fmt, max_triangles)
    except VtkModelError as exc:
        raise _fail(exc.message) from None
    if model.space is not None:
        if frame != "LPS" and frame != model.space:
            raise _fail(
                f"the file states SPACE={model.space}, not {frame}; leave frame out for a "
                "model that states its own frame",
                field="frame",
            )
        frame = model.space
    return model.vertices_mm, model.faces, frame


def _read_with_trimesh(
    data: bytes, fmt: str, ext: str, max_triangles: int
) -> tuple[str, FloatArray, IntArray, npt.NDArray[np.uint16] | None]:
    """STL, OBJ and PLY: the raw bytes checked here, then parsed by trimesh."""
    kind = _sniff(data)
    expected_kinds = {"stl": ("stl-binary", "stl-ascii"), "obj": ("obj",), "ply": ("ply",)}[fmt]
    if kind not in expected_kinds:
        if kind != "?":
            raise _fail(
                f"file content is {_KIND_NAMES[kind]} but the name ends in {ext}; "
                "rename the file to match its format",
                field="filename",
            )
        if fmt == "stl" and len(data) >= _BINARY_STL_HEADER:
            count = int(np.frombuffer(data, dtype="<u4", count=1, offset=80)[0])
            need = _BINARY_STL_HEADER + _BINARY_STL_RECORD * count
            raise _fail(
                f"not a readable STL: as binary STL the header declares {count} triangles "
                f"({need} bytes) but the file has {len(data)} bytes (truncated or corrupt), "
                "and it is not ASCII STL either; upload the complete file"
            )
        raise _fail(f"file is not a readable {fmt.upper()} mesh (corrupt or wrong format)")

    attrs: npt.NDArray[np.uint16] | None = None
    exact_count = True
    if kind == "stl-binary":
        expected, attrs = _binary_stl_raw(data, max_triangles)
    elif kind == "stl-ascii":
        expected = _ascii_stl_raw(data, max_triangles)
    elif kind == "obj":
        expected = _obj_raw(data, max_triangles)
    else:
        expected, exact_count = _ply_raw(data, max_triangles)
    if expected == 0:
        raise _fail("the file contains no triangles; upload a surface mesh")

    try:
        loaded = trimesh.load(io.BytesIO(data), file_type=fmt, process=False)
    except Exception:
        # never echo the parser's message: it may quote header text
        raise _fail(f"the {_KIND_NAMES[kind]} file could not be parsed; re-export it") from None
    raw = _as_single_mesh(loaded)
    verts = np.asarray(raw.vertices, dtype=np.float64)
    faces = np.asarray(raw.faces, dtype=np.int64)
    got = len(faces)
    if (exact_count and got != expected) or got < expected:
        raise _fail(
            f"only {got} of the {expected} declared triangles could be read; "
            "the file is inconsistent, re-export it"
        )
    return kind, verts, faces, attrs


def _validated(
    verts: FloatArray,
    faces: IntArray,
    data: bytes,
    kind: str,
    role: Role,
    structure: str,
    tissue: str | None,
    attrs: npt.NDArray[np.uint16] | None,
    label_names: Mapping[int, str] | None,
    frame: str,
) -> Structure:
    """The topology checks shared by every format, on LPS vertices."""
    got = len(faces)
    mesh = trimesh.Trimesh(verts, faces, process=True)  # merge duplicates for topology
    if len(mesh.faces) != got:
        raise _fail("internal error: triangle count changed while merging vertices")
    merged = np.asarray(mesh.faces)
    repeated = (
        (merged[:, 0] == merged[:, 1])
        | (merged[:, 1] == merged[:, 2])
        | (merged[:, 0] == merged[:, 2])
    )
    if repeated.any():
        idx = np.flatnonzero(repeated)
        raise _fail(
            f"{len(idx)} triangle(s) collapse to a line or point once coincident vertices "
            f"are merged (first at triangle {int(idx[0])}); remove degenerate faces"
        )

    notes: list[str] = []
    watertight = bool(mesh.is_watertight)
    if watertight:
        _orient_outward(mesh, notes)
    if role == "boundary" and not watertight:
        raise _fail(
            "a boundary surface must be closed (watertight: every edge shared by exactly two "
            "triangles) so its inside is defined; close the holes (e.g. 'fill holes') and "
            "upload again"
        )
    if role == "tissue" and not watertight:
        raise _fail(
            "a tissue region must be a closed surface (watertight: every edge shared by "
            "exactly two triangles) so that its inside, where the tissue applies, is defined; "
            "close the holes and upload again"
        )
    if not watertight:
        notes.append("open surface: no inside is defined; only its distance is used")

    if role == "tissue" and label_names:
        raise _fail(
            "a tissue region is one closed surface of one tissue: upload it without "
            "label_names (one file per tissue region)",
            field="label_names",
        )
    face_labels, names = _labels(attrs, label_names, structure, notes)
    if role == "tissue":
        face_labels, names = None, ()
    if label_names and face_labels is not None:
        _check_label_pieces(mesh, face_labels, dict(names), role, watertight)
    bounds = np.asarray(mesh.bounds, dtype=np.float64)
    return Structure(
        name=structure,
        role=role,
        mesh=mesh,
        triangle_count=len(mesh.faces),
        bounds_mm=(
            (float(bounds[0, 0]), float(bounds[0, 1]), float(bounds[0, 2])),
            (float(bounds[1, 0]), float(bounds[1, 1]), float(bounds[1, 2])),
        ),
        watertight=watertight,
        content_sha256=hashlib.sha256(data).hexdigest(),
        source_format=kind,
        face_labels=face_labels,
        label_names=names,
        notes=tuple(notes),
        source_frame=frame,
        tissue=tissue,
    )


def _tissue_name(role: str, structure: str, tissue: str | None) -> str | None:
    """The tissue of a ``tissue`` structure, checked against the tissue-table name rules."""
    from services.forcemodel.tissues import DEFAULT_TISSUE, is_valid_tissue_name

    if role != "tissue":
        if tissue:
            raise _fail(
                f"only a structure with role 'tissue' takes a tissue name (this one is {role})",
                field="tissue",
            )
        return None
    name = tissue or structure
    if not is_valid_tissue_name(name) or name == DEFAULT_TISSUE:
        given = "the tissue name" if tissue else "without a tissue name, the structure name"
        shown = repr(name) if len(name) <= 64 else repr(name[:64]) + "..."
        raise _fail(
            f"{given} {shown} is not a tissue name: 1-64 characters of lowercase letters, "
            "digits, '.', '_' or '-', starting with a letter or digit, and not "
            f"'{DEFAULT_TISSUE}' (the tissue outside every region)",
            field="tissue",
        )
    return name


def _check_degenerate(verts: FloatArray, faces: IntArray) -> None:
    tri = verts[faces]
    doubled_area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    diag = float(np.linalg.norm(verts.max(axis=0) - verts.min(axis=0)))
    repeated = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2])
    repeated |= faces[:, 0] == faces[:, 2]
    bad = repeated | (doubled_area <= DEGENERATE_REL_AREA * diag * diag)
    if bad.any():
        idx = np.flatnonzero(bad)
        raise _fail(
            f"{len(idx)} triangle(s) have zero area (first at triangle {int(idx[0])}); "
            "remove degenerate faces (e.g. MeshLab 'Remove Zero Area Faces') and re-export"
        )


def _orient_outward(mesh: trimesh.Trimesh, notes: list[str]) -> None:
    """Make a closed mesh consistently wound with outward normals (inside tests need it).

    Each connected component is oriented on its own: files that concatenate several
    closed surfaces (two lungs, a vessel tree) often have some of them inverted.  A
    component enclosed by another keeps an inward orientation if it has one: it is a
    cavity (a hollow organ), not an inverted solid.
    """
    if not mesh.is_winding_consistent:
        trimesh.repair.fix_winding(mesh)
    faces = np.asarray(mesh.faces)
    tri = np.asarray(mesh.vertices, dtype=np.float64)[faces]
    signed6 = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))
    components = trimesh.graph.connected_components(
        mesh.face_adjacency, nodes=np.arange(len(faces)), min_len=1
    )
    volumes = [float(signed6[c].sum()) for c in components]
    if all(v >= 0 for v in volumes):
        return
    if all(v <= 0 for v in volumes):
        mesh.invert()
        return
    from services.anatomy.kernels import winding_number  # numba: import only when needed

    flip = np.zeros(len(faces), dtype=bool)
    cavities = 0
    for c, vol in zip(components, volumes, strict=True):
        if vol >= 0:
            continue
        probe = np.ascontiguousarray(tri[c[0]].mean(axis=0))
        others = np.setdiff1d(np.arange(len(faces)), c)
        enclosed = abs(winding_number(np.ascontiguousarray(tri[others]), probe)) > 0.5
        if enclosed:
            cavities += 1
        else:
            flip[c] = True
    if flip.any():
        new_faces = faces.copy()
        new_faces[flip] = new_faces[flip][:, ::-1]
        mesh.faces = new_faces
    if cavities:
        notes.append(f"{cavities} inward-facing enclosed surface(s) kept as cavities")


def _labels(
    attrs: npt.NDArray[np.uint16] | None,
    label_names: Mapping[int, str] | None,
    structure: str,
    notes: list[str],
) -> tuple[npt.NDArray[np.uint16] | None, tuple[tuple[int, str], ...]]:
    names = tuple(sorted((int(k), str(v)) for k, v in (label_names or {}).items()))
    if attrs is None or not attrs.any():
        if label_names:
            raise _fail(
                "label names were given but the file carries no per-triangle labels "
                "(binary STL attribute words are all zero)",
                field="label_names",
            )
        return None, ()
    distinct = np.unique(attrs)
    if label_names:
        bad = [k for k, v in label_names.items() if not (0 <= int(k) <= 0xFFFF) or not v]
        if bad or any(len(str(v)) > 200 or not str(v).strip() for v in label_names.values()):
            raise _fail(
                "label_names maps attribute words 0-65535 to names of 1-200 characters",
                field="label_names",
            )
        absent = sorted(int(k) for k in label_names if int(k) not in set(distinct.tolist()))
        if absent:
            raise _fail(
                f"label_names names label(s) {absent} that no triangle carries "
                f"(the file's labels are {[int(v) for v in distinct]})",
                field="label_names",
            )
    if len(distinct) > MAX_LABELS and not label_names:
        notes.append(
            f"binary STL attribute words look like colours ({len(distinct)} distinct values);"
            " ignored as labels"
        )
        return None, ()
    unknown = [int(v) for v in distinct if label_names and int(v) not in label_names]
    if label_names and unknown:
        raise _fail(
            f"triangles carry label(s) {unknown} that have no name in label_names; name "
            "every label the file uses",
            field="label_names",
        )
    used = [n for _, n in names] + [structure]
    if len(set(used)) != len(used):
        raise _fail(
            "label names must be unique and differ from the structure name", field="label_names"
        )
    return attrs.astype(np.uint16), names


def _check_label_pieces(
    mesh: trimesh.Trimesh,
    face_labels: npt.NDArray[np.uint16],
    names: Mapping[int, str],
    role: Role,
    watertight: bool,
) -> None:
    """Refuse named labels whose inside would be undefined.

    A label's piece that is open alone is usable only as one label of a closed surface:
    the closed union of the file's open pieces gives its inside.  Otherwise a needle could
    run inside the structure unnoticed, so the file is refused, naming the labels.
    """
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int32)
    open_labels = [
        int(v) for v in np.unique(face_labels) if not _closed(verts, faces[face_labels == v])
    ]
    if not open_labels:
        return
    listed = ", ".join(f"{v} ({names.get(v, '?')!r})" for v in open_labels)
    if role == "boundary":
        raise _fail(
            f"label(s) {listed} of this boundary are open surfaces on their own; a boundary "
            "is one closed surface and cannot be split into labels: upload it without "
            "label_names",
            field="label_names",
        )
    if not watertight or not _closed(verts, faces[np.isin(face_labels, open_labels)]):
        raise _fail(
            f"label(s) {listed} form open surfaces that are not part of a closed labelled "
            "surface, so no inside is defined for them; close the file's surface (every "
            "edge shared by exactly two triangles) or upload each label closed on its own",
            field="label_names",
        )
