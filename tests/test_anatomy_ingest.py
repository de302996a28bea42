"""Mesh ingest: accepts good files with the right facts, refuses broken ones clearly."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import trimesh

from services.anatomy.ingest import Anatomy, MeshValidationError, load_mesh

# --- writers independent of trimesh's exporters -----------------------------------------


def box_mesh(extents: tuple[float, float, float] = (10.0, 20.0, 30.0)) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents)


def binary_stl(
    tris: np.ndarray, header: bytes = b"capstan test", attrs: np.ndarray | None = None
) -> bytes:
    n = len(tris)
    rec = np.zeros(n, dtype=np.dtype([("n", "<f4", (3,)), ("v", "<f4", (3, 3)), ("a", "<u2")]))
    rec["v"] = tris
    if attrs is not None:
        rec["a"] = attrs
    return header.ljust(80, b" ")[:80] + np.uint32(n).tobytes() + rec.tobytes()


def ascii_stl(tris: np.ndarray, name: str = "part", fmt: str = "{:.6f}") -> bytes:
    lines = [f"solid {name}"]
    for t in tris:
        lines += ["  facet normal 0 0 0", "    outer loop"]
        lines += [f"      vertex {fmt.format(x)} {fmt.format(y)} {fmt.format(z)}" for x, y, z in t]
        lines += ["    endloop", "  endfacet"]
    lines.append(f"endsolid {name}")
    return ("\n".join(lines) + "\n").encode()


def obj_text(verts: np.ndarray, faces: np.ndarray) -> bytes:
    out = [f"v {x!r} {y!r} {z!r}" for x, y, z in verts.tolist()]
    out += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces.tolist()]
    return ("\n".join(out) + "\n").encode()


def ply_ascii(verts: np.ndarray, faces: np.ndarray) -> bytes:
    head = [
        "ply",
        "format ascii 1.0",
        f"element vertex {len(verts)}",
        "property float x",
        "property float y",
        "property float z",
        f"element face {len(faces)}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    body = [f"{x!r} {y!r} {z!r}" for x, y, z in verts.tolist()]
    body += [f"3 {a} {b} {c}" for a, b, c in faces.tolist()]
    return ("\n".join(head + body) + "\n").encode()


def ply_binary(verts: np.ndarray, faces: np.ndarray) -> bytes:
    head = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(verts)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    ).encode()
    vbytes = np.asarray(verts, dtype="<f4").tobytes()
    frec = np.zeros(len(faces), dtype=np.dtype([("k", "u1"), ("i", "<i4", (3,))]))
    frec["k"] = 3
    frec["i"] = faces
    return head + vbytes + frec.tobytes()


def load(data: bytes, name: str, role: str = "obstacle", cap: int = 10_000, **kw: object):
    return load_mesh(data, name, role=role, structure="s", max_triangles=cap, **kw)  # type: ignore[arg-type]


BOX = box_mesh()
BOX_TRIS = BOX.vertices[BOX.faces]


# --- accepted ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "data"),
    [
        ("box.stl", binary_stl(BOX_TRIS)),
        ("box.STL", ascii_stl(BOX_TRIS)),
        ("box.obj", obj_text(BOX.vertices, BOX.faces)),
        ("box.ply", ply_ascii(BOX.vertices, BOX.faces)),
        ("box.ply", ply_binary(BOX.vertices, BOX.faces)),
    ],
)
def test_good_box_in_every_format(name: str, data: bytes) -> None:
    s = load(data, name, role="boundary")
    assert s.triangle_count == 12
    assert len(s.mesh.faces) == 12
    assert s.watertight
    np.testing.assert_allclose(s.bounds_mm, [[-5, -10, -15], [5, 10, 15]], atol=1e-6)
    assert s.content_sha256 == hashlib.sha256(data).hexdigest()
    assert s.mesh.volume == pytest.approx(10 * 20 * 30, rel=1e-6)
    assert s.face_labels is None


def test_binary_stl_whose_header_starts_with_solid_is_read_as_binary() -> None:
    data = binary_stl(BOX_TRIS, header=b"solid exported by a CAD tool")
    s = load(data, "box.stl")
    assert s.source_format == "stl-binary"
    assert s.triangle_count == 12


def test_inverted_closed_mesh_is_oriented_outward() -> None:
    inverted = BOX_TRIS[:, ::-1, :]
    s = load(binary_stl(inverted), "inv.stl", role="boundary")
    assert s.mesh.volume > 0
    assert s.mesh.is_winding_consistent


def test_each_closed_component_is_oriented_outward() -> None:
    far = box_mesh((2.0, 2.0, 2.0))
    far.apply_translation([40.0, 0.0, 0.0])
    tris = np.concatenate([BOX_TRIS, far.vertices[far.faces][:, ::-1, :]])  # second inverted
    s = load(binary_stl(tris), "two.stl", role="boundary")
    comps = s.mesh.split(only_watertight=False)
    assert sorted(round(float(c.volume)) for c in comps) == [8, 6000]
    assert not s.notes


def test_enclosed_inward_surface_is_kept_as_a_cavity() -> None:
    inner = box_mesh((4.0, 4.0, 4.0))
    tris = np.concatenate([BOX_TRIS, inner.vertices[inner.faces][:, ::-1, :]])
    s = load(binary_stl(tris), "hollow.stl", role="obstacle")
    assert s.mesh.volume == pytest.approx(6000 - 64)
    assert any("cavit" in n for n in s.notes)


def test_sphere_counts_and_bounds() -> None:
    m = trimesh.creation.icosphere(subdivisions=3, radius=7.5)
    m.apply_translation([1.0, 2.0, 3.0])
    s = load(binary_stl(m.vertices[m.faces]), "ball.stl", role="boundary")
    assert s.triangle_count == 1280
    lo, hi = np.asarray(s.bounds_mm)
    np.testing.assert_allclose(lo, np.array([1, 2, 3]) - 7.5, atol=1e-5)
    np.testing.assert_allclose(hi, np.array([1, 2, 3]) + 7.5, atol=1e-5)


def test_open_obstacle_accepted_and_flagged_but_open_boundary_refused() -> None:
    data = binary_stl(BOX_TRIS[:-1])
    s = load(data, "open.stl", role="obstacle")
    assert not s.watertight
    assert any("open surface" in n for n in s.notes)
    with pytest.raises(MeshValidationError, match="closed") as err:
        load(data, "open.stl", role="boundary")
    assert err.value.field == "file"


def test_obj_with_two_objects_is_concatenated() -> None:
    other = box_mesh((2.0, 2.0, 2.0))
    other.apply_translation([50.0, 0.0, 0.0])
    text = b"o first\n" + obj_text(BOX.vertices, BOX.faces)
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in other.vertices.tolist()]
    lines += [f"f {a + 9} {b + 9} {c + 9}" for a, b, c in other.faces.tolist()]
    text += ("o second\n" + "\n".join(lines) + "\n").encode()
    s = load(text, "two.obj", role="boundary")
    assert s.triangle_count == 24
    assert s.watertight
    assert s.bounds_mm[1][0] == pytest.approx(51.0)


def test_stl_attribute_words_become_named_labels_and_parts() -> None:
    a = box_mesh((4.0, 4.0, 4.0))
    b = box_mesh((4.0, 4.0, 4.0))
    b.apply_translation([10.0, 0.0, 0.0])
    tris = np.concatenate([a.vertices[a.faces], b.vertices[b.faces]])
    attrs = np.array([3] * 12 + [7] * 12, dtype=np.uint16)
    s = load(binary_stl(tris, attrs=attrs), "multi.stl", label_names={3: "artery", 7: "vein"})
    assert s.face_labels is not None
    assert sorted(set(s.face_labels.tolist())) == [3, 7]
    parts = Anatomy.from_structures([s]).parts()
    assert sorted(p.name for p in parts) == ["artery", "vein"]
    assert all(p.closed for p in parts)
    assert all(len(p.faces) == 12 for p in parts)
    # names default to structure#label when not given
    s2 = load(binary_stl(tris, attrs=attrs), "multi.stl")
    assert sorted(p.name for p in Anatomy.from_structures([s2]).parts()) == ["s#3", "s#7"]


def test_labels_that_would_open_a_closed_surface_keep_one_part() -> None:
    attrs = np.array([1] * 6 + [2] * 6, dtype=np.uint16)
    s = load(binary_stl(BOX_TRIS, attrs=attrs), "split.stl")
    parts = Anatomy.from_structures([s]).parts()
    assert [p.name for p in parts] == ["s"]
    assert parts[0].closed


def test_anatomy_hash_depends_on_content_and_names_and_refuses_duplicates() -> None:
    a = load(binary_stl(BOX_TRIS), "a.stl")
    b = load_mesh(
        binary_stl(BOX_TRIS + 1.0), "b.stl", role="obstacle", structure="t", max_triangles=99
    )
    h1 = Anatomy.from_structures([a, b]).content_hash
    assert h1 == Anatomy.from_structures([a, b]).content_hash
    b2 = load_mesh(
        binary_stl(BOX_TRIS + 2.0), "b.stl", role="obstacle", structure="t", max_triangles=99
    )
    assert Anatomy.from_structures([a, b2]).content_hash != h1
    with pytest.raises(MeshValidationError, match="used twice"):
        Anatomy.from_structures([a, a])


# --- refused ----------------------------------------------------------------------------


def _refused(data: bytes, name: str, match: str, role: str = "obstacle", cap: int = 10_000):
    with pytest.raises(MeshValidationError, match=match) as err:
        load(data, name, role=role, cap=cap)
    return err.value


@pytest.mark.parametrize("name", ["e.stl", "e.obj", "e.ply"])
def test_empty_file(name: str) -> None:
    _refused(b"", name, "empty")


@pytest.mark.parametrize("name", ["g.stl", "g.obj", "g.ply"])
def test_garbage_bytes(name: str) -> None:
    rng = np.random.default_rng(7)
    _refused(rng.integers(0, 256, 3000, dtype=np.uint8).tobytes(), name, "not a readable")


def test_truncated_binary_stl() -> None:
    data = binary_stl(BOX_TRIS)
    err = _refused(data[: len(data) - 30], "t.stl", "truncated")
    assert "12 triangles" in err.message


def test_truncated_ascii_stl() -> None:
    data = ascii_stl(BOX_TRIS)
    _refused(data[: len(data) // 2], "t.stl", "truncated|malformed")


def test_wrong_extension() -> None:
    err = _refused(binary_stl(BOX_TRIS), "box.obj", "binary STL but the name ends in .obj")
    assert err.field == "filename"
    _refused(ply_ascii(BOX.vertices, BOX.faces), "box.stl", "PLY but the name ends in .stl")
    _refused(obj_text(BOX.vertices, BOX.faces), "box.ply", "OBJ but the name ends in .ply")
    err = _refused(binary_stl(BOX_TRIS), "box.step", r"\.stl, \.obj, \.ply, \.vtk or \.vtp")
    assert err.field == "filename"


@pytest.mark.parametrize("bad", ["nan", "inf", "-Infinity", "NaN"])
def test_non_finite_vertex_ascii_stl(bad: str) -> None:
    text = ascii_stl(BOX_TRIS).decode().replace("vertex", f"vertex {bad}", 1)
    # keep three numbers on the line: drop the original first coordinate
    lines = text.splitlines()
    for i, line in enumerate(lines):
        if line.strip().startswith("vertex"):
            parts = line.split()
            lines[i] = "      vertex " + " ".join([bad, parts[3], parts[4]])
            break
    _refused(("\n".join(lines) + "\n").encode(), "n.stl", "NaN or infinite")


def test_non_finite_vertex_binary_stl() -> None:
    tris = BOX_TRIS.copy()
    tris[5, 1, 2] = np.nan
    _refused(binary_stl(tris), "n.stl", "NaN or infinite")
    tris[5, 1, 2] = np.inf
    _refused(binary_stl(tris), "n.stl", "NaN or infinite")


@pytest.mark.parametrize("bad", ["nan", "inf"])
def test_non_finite_vertex_obj(bad: str) -> None:
    verts = BOX.vertices.astype(object)
    verts[3, 1] = bad
    lines = [f"v {x} {y} {z}" for x, y, z in verts.tolist()]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in BOX.faces.tolist()]
    _refused(("\n".join(lines) + "\n").encode(), "n.obj", "NaN or infinite")


def test_non_finite_vertex_ply_ascii_and_binary() -> None:
    verts = BOX.vertices.copy()
    verts[2, 0] = np.nan
    _refused(ply_ascii(verts, BOX.faces), "n.ply", "NaN or infinite")
    verts[2, 0] = -np.inf
    _refused(ply_binary(verts, BOX.faces), "n.ply", "NaN or infinite")


def test_zero_faces() -> None:
    _refused(b"solid empty\nendsolid empty\n", "z.stl", "no triangles|not a readable")
    _refused(binary_stl(np.zeros((0, 3, 3))), "z.stl", "no triangles")
    _refused(obj_text(BOX.vertices, np.zeros((0, 3), int)), "z.obj", "no triangles")
    _refused(ply_ascii(BOX.vertices, np.zeros((0, 3), int)), "z.ply", "no faces")


def test_degenerate_triangles() -> None:
    tris = BOX_TRIS.copy()
    tris[4, 2] = 0.5 * (tris[4, 0] + tris[4, 1])  # collinear
    err = _refused(binary_stl(tris), "d.stl", "zero area")
    assert "triangle 4" in err.message
    faces = BOX.faces.copy()
    faces[0] = [0, 0, 1]  # repeated index
    _refused(obj_text(BOX.vertices, faces), "d.obj", "zero area")


def test_triangle_cap() -> None:
    err = _refused(binary_stl(BOX_TRIS), "c.stl", "more than the allowed 11", cap=11)
    assert err.field == "file"
    load(binary_stl(BOX_TRIS), "c.stl", cap=12)


def test_obj_face_index_out_of_range() -> None:
    faces = BOX.faces.copy()
    faces[3, 1] = 99
    _refused(obj_text(BOX.vertices, faces), "r.obj", "refers to vertex 100")


def test_bad_arguments() -> None:
    with pytest.raises(MeshValidationError) as err:
        load_mesh(binary_stl(BOX_TRIS), "a.stl", role="skin", structure="s", max_triangles=9)  # type: ignore[arg-type]
    assert err.value.field == "role"
    with pytest.raises(MeshValidationError) as err:
        load_mesh(binary_stl(BOX_TRIS), "a.stl", role="obstacle", structure=" ", max_triangles=9)
    assert err.value.field == "structure"


def test_messages_never_quote_header_or_solid_name() -> None:
    secret = "PATIENT DOE^JANE 1970-01-01"
    tris = BOX_TRIS.copy()
    tris[0, 0, 0] = np.nan
    bad_binary = binary_stl(tris, header=secret.encode())
    cases = [
        (bad_binary, "a.stl"),
        (bad_binary[:-7], "a.stl"),
        (ascii_stl(BOX_TRIS, name=secret)[:300], "a.stl"),
        (ascii_stl(BOX_TRIS[:-1], name=secret), "a.stl"),
        (ascii_stl(BOX_TRIS, name=secret), "a.obj"),
    ]
    for data, name in cases:
        with pytest.raises(MeshValidationError) as err:
            load(data, name, role="boundary")
        assert "DOE" not in str(err.value) and "PATIENT" not in str(err.value)
        assert err.value.__cause__ is None
