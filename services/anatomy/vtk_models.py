"""Surface models in VTK's two polydata formats, read without the VTK library.

3D Slicer saves models as legacy ``.vtk`` or XML ``.vtp`` polydata. Both are small enough to
read directly, and doing so keeps the 100 MB VTK wheel out of the runtime image:

* legacy: ASCII or BINARY (big-endian), the classic cell layout (``POLYGONS n size`` then
  ``k i0 .. ik-1`` per cell) and the offsets/connectivity layout of file version 5;
* XML PolyData: ``ascii``, inline ``binary`` (base64) and ``appended`` data (``raw`` or
  ``base64``), uncompressed or compressed with ``vtkZLibDataCompressor``, 32- or 64-bit
  block headers, either byte order, any number of pieces.

Only the surface is kept: polygons are split into triangle fans (exact for the convex
polygons surface writers emit) and triangle strips into their triangles; vertices and lines
are skipped. Point and cell data are not read.

The frame: Slicer states it as ``SPACE=LPS`` (or ``SPACE=RAS``) in a legacy file's title
line, and as a ``SPACE`` string in a ``.vtp``'s field data (or in an XML comment).
:attr:`VtkModel.space` is what the file says, or None when it says nothing.

Every problem is a :class:`VtkModelError` whose message says what is wrong without quoting
file content (titles and field data may carry patient identifiers).
"""

from __future__ import annotations

import base64
import binascii
import re
import zlib
from dataclasses import dataclass
from xml.etree import ElementTree

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


class VtkModelError(ValueError):
    """The file is not polydata this reader can use; ``message`` says what to fix."""

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


@dataclass(frozen=True)
class VtkModel:
    vertices_mm: FloatArray
    """(n, 3) point coordinates as stored (the file's frame, see ``space``)."""
    faces: IntArray
    """(m, 3) triangles, indices into ``vertices_mm``."""
    space: str | None
    """``LPS`` or ``RAS`` when the file states its frame, else None."""


_SPACE = re.compile(rb"SPACE\s*=\s*(LPS|RAS)\b", re.IGNORECASE)


def read_vtk_model(data: bytes, fmt: str, max_triangles: int) -> VtkModel:
    """Parse ``fmt`` (``vtk`` or ``vtp``) polydata; more than ``max_triangles`` triangles
    is refused before they are built."""
    if fmt == "vtk":
        return _LegacyReader(data, max_triangles).read()
    if fmt == "vtp":
        return _read_vtp(data, max_triangles)
    raise VtkModelError(f"unknown VTK model format {fmt!r}")


def _check_triangles(count: int, max_triangles: int) -> None:
    if count > max_triangles:
        raise VtkModelError(
            f"mesh has {count} triangles, more than the allowed {max_triangles}; "
            "decimate it (e.g. quadric edge collapse) and upload again"
        )


def _triangles(
    offsets: IntArray, connectivity: IntArray, strips: bool, max_triangles: int, already: int
) -> IntArray:
    """Triangles of cells given as start offsets (len = cells + 1) into ``connectivity``;
    ``already`` triangles came from earlier sections."""
    if offsets.size <= 1:
        return np.zeros((0, 3), dtype=np.int64)
    if offsets[0] != 0 or np.any(np.diff(offsets) < 0) or offsets[-1] != connectivity.size:
        raise VtkModelError("the cell offsets do not match the connectivity; re-export it")
    sizes = np.diff(offsets)
    if np.any(sizes < 3):
        what = "a triangle strip" if strips else "a polygon"
        raise VtkModelError(f"{what} has fewer than three points; re-export the model")
    _check_triangles(already + int((sizes - 2).sum()), max_triangles)
    out: list[IntArray] = []
    for k in np.unique(sizes):
        starts = offsets[:-1][sizes == k]
        cells = connectivity[starts[:, None] + np.arange(k)]
        j = np.arange(k - 2)
        if strips:
            a, b, c = cells[:, j], cells[:, j + 1], cells[:, j + 2]
            odd = (j % 2) == 1  # every other strip triangle is wound the other way
            a, b = np.where(odd, b, a), np.where(odd, a, b)
        else:
            a, b, c = cells[:, np.zeros_like(j)], cells[:, j + 1], cells[:, j + 2]
        out.append(np.stack([a, b, c], axis=-1).reshape(-1, 3))
    return np.concatenate(out).astype(np.int64)


# ------------------------------------------------------------------------------- legacy

_LEGACY_TYPES = {
    "bit": None,
    "unsigned_char": "u1",
    "char": "i1",
    "signed_char": "i1",
    "unsigned_short": "u2",
    "short": "i2",
    "unsigned_int": "u4",
    "int": "i4",
    "unsigned_long": "u8",
    "long": "i8",
    "vtktypeint64": "i8",
    "vtktypeuint64": "u8",
    "vtkidtype": "i4",  # the legacy writer narrows ids to 32 bits
    "float": "f4",
    "double": "f8",
}
_CELL_SECTIONS = ("VERTICES", "LINES", "POLYGONS", "TRIANGLE_STRIPS")


class _LegacyReader:
    """A cursor over a legacy file: keyword lines, then ASCII tokens or big-endian bytes."""

    def __init__(self, data: bytes, max_triangles: int) -> None:
        self.data = data
        self.pos = 0
        self.max_triangles = max_triangles
        self.binary = False
        self.version = (0, 0)

    def _line(self) -> bytes:
        end = self.data.find(b"\n", self.pos)
        if end < 0:
            end = len(self.data)
        line = self.data[self.pos : end]
        self.pos = end + 1
        return line.rstrip(b"\r")

    def _keyword_line(self) -> list[str] | None:
        """The next non-blank line's words, None at the end of the file."""
        while self.pos < len(self.data):
            line = self._line().strip()
            if line:
                try:
                    return line.decode("ascii").split()
                except UnicodeDecodeError:
                    raise VtkModelError(
                        "the legacy VTK file is malformed (a section line is not ASCII text)"
                    ) from None
        return None

    def _values(self, count: int, vtk_type: str) -> npt.NDArray[np.generic]:
        code = _LEGACY_TYPES.get(vtk_type.lower())
        if code is None:
            raise VtkModelError(f"the legacy VTK data type {vtk_type!r} is not supported")
        if self.binary:
            size = np.dtype(code).itemsize * count
            if self.pos + size > len(self.data):
                raise VtkModelError("the legacy VTK file is truncated; upload the complete file")
            out = np.frombuffer(self.data, dtype=">" + code, count=count, offset=self.pos)
            self.pos += size
            return out.astype(code)
        parts = self.data[self.pos :].split(None, count)
        if len(parts) < count:
            raise VtkModelError("the legacy VTK file is truncated; upload the complete file")
        rest = parts[count] if len(parts) > count else b""
        self.pos = len(self.data) - len(rest)
        try:
            return np.asarray(parts[:count], dtype=np.float64 if code[0] == "f" else np.int64)
        except ValueError:
            raise VtkModelError("the legacy VTK file has a value that is not a number") from None

    def _count(self, word: str) -> int:
        try:
            n = int(word)
        except ValueError:
            raise VtkModelError("the legacy VTK file declares a non-integer count") from None
        if n < 0:
            raise VtkModelError("the legacy VTK file declares a negative count")
        return n

    def _skip_metadata(self) -> None:
        """``METADATA`` blocks (file version 5) run to the next blank line."""
        while self.pos < len(self.data) and self._line().strip():
            pass

    def _skip_field(self, words: list[str]) -> None:
        if len(words) != 3:
            raise VtkModelError("the legacy VTK file has a malformed FIELD line")
        for _ in range(self._count(words[2])):
            head = self._keyword_line()
            if head is None or len(head) != 4:
                raise VtkModelError("the legacy VTK file has a malformed field-data array")
            n = self._count(head[1]) * self._count(head[2])
            if head[3].lower() == "string":
                if self.binary:
                    raise VtkModelError(
                        "binary legacy VTK field data with strings is not supported; save "
                        "the model as .vtp or as ASCII"
                    )
                parts = self.data[self.pos :].split(None, n)
                self.pos = len(self.data) - len(parts[n]) if len(parts) > n else len(self.data)
            else:
                self._values(n, head[3])

    def _cells(self, words: list[str]) -> tuple[IntArray, IntArray]:
        """(start offsets with the end appended, connectivity) of one cell section."""
        if len(words) != 3:
            raise VtkModelError(f"the legacy VTK {words[0]} line is malformed")
        a, b = self._count(words[1]), self._count(words[2])
        if self.version >= (5, 0):
            head = self._keyword_line()
            if not head or head[0] != "OFFSETS" or len(head) != 2:
                raise VtkModelError(f"the legacy VTK {words[0]} section lacks its OFFSETS")
            offsets = self._values(a, head[1]).astype(np.int64)
            head = self._keyword_line()
            if not head or head[0] != "CONNECTIVITY" or len(head) != 2:
                raise VtkModelError(f"the legacy VTK {words[0]} section lacks its CONNECTIVITY")
            return offsets, self._values(b, head[1]).astype(np.int64)
        flat = self._values(b, "int").astype(np.int64)
        offsets = np.zeros(a + 1, dtype=np.int64)
        conn: list[IntArray] = []
        i = 0
        for c in range(a):
            if i >= flat.size:
                raise VtkModelError(f"the legacy VTK {words[0]} section is shorter than declared")
            k = int(flat[i])
            if k < 0 or i + 1 + k > flat.size:
                raise VtkModelError(f"the legacy VTK {words[0]} section is inconsistent")
            conn.append(flat[i + 1 : i + 1 + k])
            offsets[c + 1] = offsets[c] + k
            i += 1 + k
        if i != flat.size:
            raise VtkModelError(f"the legacy VTK {words[0]} section is longer than declared")
        return offsets, np.concatenate(conn) if conn else np.zeros(0, dtype=np.int64)

    def read(self) -> VtkModel:
        first = self._line()
        m = re.match(rb"#\s*vtk DataFile Version (\d+)\.(\d+)", first)
        if m is None:
            raise VtkModelError(
                "not a legacy VTK file (the first line must be '# vtk DataFile Version x.y')"
            )
        self.version = (int(m.group(1)), int(m.group(2)))
        title = self._line()
        found = _SPACE.search(title)
        space = found.group(1).decode().upper() if found else None
        encoding = self._line().strip().upper()
        if encoding not in (b"ASCII", b"BINARY"):
            raise VtkModelError("the legacy VTK file's third line must be ASCII or BINARY")
        self.binary = encoding == b"BINARY"
        dataset = self._keyword_line()
        if dataset != ["DATASET", "POLYDATA"]:
            raise VtkModelError(
                "the legacy VTK file is not POLYDATA (a surface model); export the model's "
                "surface as polydata"
            )
        points: FloatArray | None = None
        tris: list[IntArray] = []
        while (words := self._keyword_line()) is not None:
            key = words[0].upper()
            if key == "POINTS":
                if len(words) != 3:
                    raise VtkModelError("the legacy VTK POINTS line is malformed")
                n = self._count(words[1])
                points = self._values(3 * n, words[2]).astype(np.float64).reshape(n, 3)
            elif key == "METADATA":
                self._skip_metadata()
            elif key == "FIELD":
                self._skip_field(words)
            elif key in _CELL_SECTIONS:
                offsets, conn = self._cells(words)
                if key in ("POLYGONS", "TRIANGLE_STRIPS"):
                    already = sum(len(t) for t in tris)
                    strips = key == "TRIANGLE_STRIPS"
                    tris.append(_triangles(offsets, conn, strips, self.max_triangles, already))
            elif key in ("POINT_DATA", "CELL_DATA"):
                break  # attributes follow; the surface is complete
            else:
                raise VtkModelError("the legacy VTK file has an unknown section")
        if points is None:
            raise VtkModelError("the legacy VTK file has no POINTS")
        faces = np.concatenate(tris) if tris else np.zeros((0, 3), dtype=np.int64)
        return VtkModel(points, faces, space)


# ---------------------------------------------------------------------------------- XML

_XML_TYPES = {
    "Int8": "i1",
    "UInt8": "u1",
    "Int16": "i2",
    "UInt16": "u2",
    "Int32": "i4",
    "UInt32": "u4",
    "Int64": "i8",
    "UInt64": "u8",
    "Float32": "f4",
    "Float64": "f8",
    "String": "u1",
}


@dataclass(frozen=True)
class _Encoding:
    order: str
    """``<`` or ``>``."""
    header: str
    """numpy code of a block-header word: ``u4`` or ``u8``."""
    zlib: bool


def _b64(text: bytes, start: int, nbytes: int) -> tuple[bytes, int]:
    """``nbytes`` decoded from the base64 text at ``start``; the position after them."""
    chars = 4 * -(-nbytes // 3)
    chunk = text[start : start + chars]
    if len(chunk) < chars:
        raise VtkModelError("a base64 data array is truncated; upload the complete file")
    try:
        return base64.b64decode(chunk, validate=True)[:nbytes], start + chars
    except (binascii.Error, ValueError):
        raise VtkModelError("a base64 data array is malformed; re-export the model") from None


def _header_words(raw: bytes, enc: _Encoding, count: int) -> list[int]:
    words = np.frombuffer(raw, dtype=enc.order + enc.header, count=count)
    return [int(w) for w in words]


def _decode_base64(text: bytes, enc: _Encoding) -> bytes:
    """The payload of one array in VTK's base64 layout (header block, then data; each
    usually encoded on its own, sometimes both in one stream)."""
    w = np.dtype(enc.header).itemsize
    n_words = 1
    if enc.zlib:
        first, _ = _b64(text, 0, w)
        n_words = 3 + _header_words(first, enc, 1)[0]
    head_bytes = n_words * w
    head, after = _b64(text, 0, head_bytes)
    words = _header_words(head, enc, n_words)
    payload = sum(words[3:]) if enc.zlib else words[0]
    if head_bytes % 3 and text[after - 1 : after] != b"=":  # one stream for both
        body = _b64(text, 0, head_bytes + payload)[0][head_bytes:]
    else:
        body = _b64(text, after, payload)[0]
    return _inflate(body, words, enc) if enc.zlib else body


def _decode_raw(blob: bytes, start: int, enc: _Encoding) -> bytes:
    """The payload of one array of raw appended data at byte ``start``."""
    w = np.dtype(enc.header).itemsize
    if start < 0 or start + w > len(blob):
        raise VtkModelError("an appended data offset lies outside the appended data")
    n_words = 3 + _header_words(blob[start : start + w], enc, 1)[0] if enc.zlib else 1
    end = start + n_words * w
    if end > len(blob):
        raise VtkModelError("the appended data is truncated; upload the complete file")
    words = _header_words(blob[start:end], enc, n_words)
    payload = sum(words[3:]) if enc.zlib else words[0]
    if end + payload > len(blob):
        raise VtkModelError("the appended data is truncated; upload the complete file")
    body = blob[end : end + payload]
    return _inflate(body, words, enc) if enc.zlib else body


def _inflate(body: bytes, words: list[int], enc: _Encoding) -> bytes:
    n_blocks, block, last = words[0], words[1], words[2]
    sizes = words[3:]
    out = []
    pos = 0
    try:
        for i, size in enumerate(sizes):
            part = zlib.decompress(body[pos : pos + size])
            pos += size
            want = last if (i == n_blocks - 1 and last) else block
            if len(part) != want:
                raise VtkModelError("a compressed data block has the wrong size; re-export it")
            out.append(part)
    except zlib.error:
        raise VtkModelError("a compressed data block is corrupt; re-export the model") from None
    return b"".join(out)


class _XmlArrays:
    """Decodes the DataArray elements of one VTKFile."""

    def __init__(self, enc: _Encoding, appended: bytes | None, appended_base64: bool) -> None:
        self.enc = enc
        self.appended = appended
        self.appended_base64 = appended_base64

    def values(self, el: ElementTree.Element) -> npt.NDArray[np.generic]:
        vtk_type = el.get("type", "")
        code = _XML_TYPES.get(vtk_type)
        if code is None:
            raise VtkModelError(f"the .vtp data type {vtk_type!r} is not supported")
        fmt = el.get("format", "ascii")
        if fmt == "ascii":
            tokens = (el.text or "").split()
            if vtk_type == "String":
                return np.asarray([int(t) for t in tokens], dtype=np.uint8)
            try:
                return np.asarray(tokens, dtype=np.float64 if code[0] == "f" else np.int64)
            except ValueError:
                raise VtkModelError("a .vtp data array has a value that is not a number") from None
        if fmt == "binary":
            raw = _decode_base64(b"".join((el.text or "").encode("ascii").split()), self.enc)
        elif fmt == "appended":
            if self.appended is None:
                raise VtkModelError("a .vtp array refers to appended data the file lacks")
            try:
                offset = int(el.get("offset", ""))
            except ValueError:
                raise VtkModelError("a .vtp appended array has no valid offset") from None
            if self.appended_base64:
                if not 0 <= offset < len(self.appended):
                    raise VtkModelError("an appended data offset lies outside the appended data")
                raw = _decode_base64(self.appended[offset:], self.enc)
            else:
                raw = _decode_raw(self.appended, offset, self.enc)
        else:
            raise VtkModelError(f"the .vtp array format {fmt!r} is not supported")
        item = np.dtype(code).itemsize
        if len(raw) % item:
            raise VtkModelError("a .vtp data array's size is not a whole number of values")
        return np.frombuffer(raw, dtype=self.enc.order + code).astype(code)


def _split_appended(data: bytes) -> tuple[bytes, bytes | None, bool]:
    """(the XML without its appended block, the block's bytes after ``_``, base64?)."""
    at = data.find(b"<AppendedData")
    if at < 0:
        return data, None, False
    tag_end = data.find(b">", at)
    mark = data.find(b"_", tag_end)
    close = data.rfind(b"</AppendedData>")
    if tag_end < 0 or mark < 0 or close < mark:
        raise VtkModelError("the .vtp appended data block is malformed or truncated")
    m = re.search(rb'encoding\s*=\s*"([^"]*)"', data[at:tag_end])
    encoding = m.group(1) if m else b"raw"
    if encoding not in (b"raw", b"base64"):
        raise VtkModelError("the .vtp appended data encoding must be raw or base64")
    blob = data[mark + 1 : close]
    if encoding == b"base64":
        blob = b"".join(blob.split())
    return data[:at] + data[close + len(b"</AppendedData>") :], blob, encoding == b"base64"


def _read_vtp(data: bytes, max_triangles: int) -> VtkModel:
    xml, appended, appended_base64 = _split_appended(data)
    if b"<!DOCTYPE" in xml or b"<!ENTITY" in xml:
        raise VtkModelError("the .vtp file declares a DOCTYPE or entities, which VTK never writes")
    head = data[:4096].lstrip()
    if not (head.startswith(b"<?xml") or head.startswith(b"<VTKFile")):
        raise VtkModelError("not a VTK XML file (.vtp files begin with <?xml or <VTKFile)")
    try:
        root = ElementTree.fromstring(xml)
    except ElementTree.ParseError:
        raise VtkModelError("the .vtp file is not well-formed XML; re-export it") from None
    if root.tag != "VTKFile" or root.get("type") != "PolyData":
        raise VtkModelError("the .vtp file is not VTK PolyData (a surface model)")
    compressor = root.get("compressor")
    if compressor not in (None, "", "vtkZLibDataCompressor"):
        raise VtkModelError(
            "the .vtp file is compressed with a compressor other than zlib; save it "
            "uncompressed or with zlib compression"
        )
    enc = _Encoding(
        order=">" if root.get("byte_order") == "BigEndian" else "<",
        header="u8" if root.get("header_type") == "UInt64" else "u4",
        zlib=bool(compressor),
    )
    arrays = _XmlArrays(enc, appended, appended_base64)
    poly = root.find("PolyData")
    if poly is None:
        raise VtkModelError("the .vtp file has no PolyData element")
    space = _vtp_space(poly, arrays, data)
    verts: list[FloatArray] = []
    faces: list[IntArray] = []
    base = 0
    for piece in poly.findall("Piece"):
        try:
            n = int(piece.get("NumberOfPoints", "0"))
        except ValueError:
            raise VtkModelError("a .vtp piece has a non-integer NumberOfPoints") from None
        pts_el = piece.find("Points/DataArray")
        if pts_el is None:
            raise VtkModelError("a .vtp piece has no Points array")
        pts = arrays.values(pts_el).astype(np.float64)
        if pts.size != 3 * n:
            raise VtkModelError("a .vtp piece's Points array does not hold NumberOfPoints points")
        for section in ("Polys", "Strips"):
            el = piece.find(section)
            if el is None:
                continue
            conn_el = el.find("DataArray[@Name='connectivity']")
            off_el = el.find("DataArray[@Name='offsets']")
            if conn_el is None or off_el is None:
                raise VtkModelError(f"a .vtp {section} section lacks connectivity or offsets")
            conn = arrays.values(conn_el).astype(np.int64)
            ends = arrays.values(off_el).astype(np.int64)
            offsets = np.concatenate([[0], ends]).astype(np.int64)
            already = sum(len(f) for f in faces)
            strips = section == "Strips"
            faces.append(_triangles(offsets, conn, strips, max_triangles, already) + base)
        verts.append(pts.reshape(n, 3))
        base += n
    if not verts:
        raise VtkModelError("the .vtp file has no Piece")
    all_faces = np.concatenate(faces) if faces else np.zeros((0, 3), dtype=np.int64)
    return VtkModel(np.concatenate(verts), all_faces, space)


def _vtp_space(poly: ElementTree.Element, arrays: _XmlArrays, data: bytes) -> str | None:
    for el in poly.findall("FieldData/Array") + poly.findall("FieldData/DataArray"):
        if el.get("Name", "").upper() == "SPACE" and el.get("type") == "String":
            text = bytes(arrays.values(el).astype(np.uint8)).split(b"\0", 1)[0]
            value = text.decode("ascii", "replace").strip().upper()
            if value in ("LPS", "RAS"):
                return value
            raise VtkModelError("the .vtp SPACE field must be LPS or RAS")
    found = _SPACE.search(b" ".join(re.findall(rb"<!--(.*?)-->", data[:65536], re.DOTALL)))
    return found.group(1).decode().upper() if found else None
