"""Regenerate the malformed-mesh corpus in this directory (deterministic: same bytes each run).

    .venv/bin/python -m tests.badinput.make_corpus

Each file is one way a real upload goes wrong (exporter crash, wrong file picked, broken
pipeline). ``meshes.json`` lists, per file, the name it is uploaded under, the role, and what
the API must answer (status, problem type, field, a phrase of the fix). The files are
committed; this script documents how each was made.
"""

from __future__ import annotations

import json
import random
import struct
from collections.abc import Sequence
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
MESH_DIR = HERE / "meshes"

# A closed tetrahedron (mm), outward-facing triangles.
TETRA_V = [(0.0, 0.0, 0.0), (10.0, 0.0, 0.0), (0.0, 10.0, 0.0), (0.0, 0.0, 10.0)]
TETRA_F = [(0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3)]


def binary_stl(
    tris: Sequence[Sequence[tuple[float, float, float]]],
    header: bytes = b"",
    declared: int | None = None,
) -> bytes:
    head = header.ljust(80, b" ")[:80]
    out = bytearray(head + struct.pack("<I", len(tris) if declared is None else declared))
    for tri in tris:
        out += struct.pack("<3f", 0.0, 0.0, 0.0)
        for v in tri:
            out += struct.pack("<3f", *v)
        out += struct.pack("<H", 0)
    return bytes(out)


def tetra_tris() -> Sequence[Sequence[tuple[float, float, float]]]:
    return [tuple(TETRA_V[i] for i in f) for f in TETRA_F]


def ascii_stl(tris: Sequence[Sequence[tuple[float, float, float]]], end: bool = True) -> bytes:
    lines = ["solid corpus"]
    for tri in tris:
        lines += ["  facet normal 0 0 0", "    outer loop"]
        lines += [f"      vertex {v[0]} {v[1]} {v[2]}" for v in tri]
        lines += ["    endloop", "  endfacet"]
    if end:
        lines.append("endsolid corpus")
    return ("\n".join(lines) + "\n").encode()


def obj(verts: Sequence[tuple[float, ...]], faces: Sequence[tuple[int, ...]]) -> bytes:
    lines = [f"v {x} {y} {z}" for x, y, z in verts] + [
        "f " + " ".join(str(i + 1) for i in f) for f in faces
    ]
    return ("\n".join(lines) + "\n").encode()


def ply_ascii(
    verts: Sequence[tuple[float, ...]],
    faces: Sequence[tuple[int, ...]],
    declared_faces: int | None = None,
) -> bytes:
    n_f = len(faces) if declared_faces is None else declared_faces
    head = [
        "ply",
        "format ascii 1.0",
        f"element vertex {len(verts)}",
        "property float x",
        "property float y",
        "property float z",
        f"element face {n_f}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    body = [f"{x} {y} {z}" for x, y, z in verts] + [
        f"{len(f)} " + " ".join(map(str, f)) for f in faces
    ]
    return ("\n".join(head + body) + "\n").encode()


def ply_binary(verts: Sequence[tuple[float, ...]], faces: Sequence[tuple[int, ...]]) -> bytes:
    head = (
        "\n".join(
            [
                "ply",
                "format binary_little_endian 1.0",
                f"element vertex {len(verts)}",
                "property float x",
                "property float y",
                "property float z",
                f"element face {len(faces)}",
                "property list uchar int vertex_indices",
                "end_header",
            ]
        )
        + "\n"
    )
    out = bytearray(head.encode())
    for v in verts:
        out += struct.pack("<3f", *v)
    for f in faces:
        out += struct.pack("<B3i", 3, *f)
    return bytes(out)


def garbage(n: int, seed: int) -> bytes:
    rng = random.Random(seed)
    return bytes(rng.randrange(256) for _ in range(n))


def expect(status: int, kind: str, field: str, fix: str) -> dict[str, Any]:
    return {"status": status, "type": kind, "field": field, "detail_contains": fix}


def corpus() -> list[dict[str, Any]]:
    """(file bytes, upload name, role, expectation) for every corpus entry."""
    tris = tetra_tris()
    nan_v = [(float("nan"), 0.0, 0.0), *TETRA_V[1:]]
    inf_v = [TETRA_V[0], (float("inf"), 0.0, 0.0), *TETRA_V[2:]]
    degenerate = [((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (2.0, 2.0, 2.0))] * 4  # collinear
    coincident = [(1.0, 1.0, 1.0)] * 4
    full = binary_stl(tris)
    entries: list[tuple[str, bytes, str, str, dict[str, Any]]] = [
        (
            "empty.stl",
            b"",
            "a.stl",
            "obstacle",
            expect(422, "invalid-mesh", "body.files[0]", "empty"),
        ),
        (
            "stl_truncated_binary.stl",
            full[: 84 + 50 * 2 + 17],
            "a.stl",
            "obstacle",
            expect(422, "invalid-mesh", "body.files[0]", "upload the complete file"),
        ),
        (
            "stl_truncated_ascii.stl",
            ascii_stl(tris, end=False)[:-40],
            "a.stl",
            "obstacle",
            expect(422, "invalid-mesh", "body.files[0]", "re-export"),
        ),
        (
            "stl_garbage.stl",
            garbage(3000, 1),
            "a.stl",
            "obstacle",
            expect(422, "invalid-mesh", "body.files[0]", "STL"),
        ),
        (
            "obj_garbage.obj",
            garbage(3000, 2),
            "a.obj",
            "obstacle",
            expect(422, "invalid-mesh", "body.files[0]", "OBJ"),
        ),
        (
            "ply_garbage.ply",
            garbage(3000, 3),
            "a.ply",
            "obstacle",
            expect(422, "invalid-mesh", "body.files[0]", "PLY"),
        ),
        (
            "ply_header_then_garbage.ply",
            ply_binary(TETRA_V, TETRA_F)[:200] + garbage(7, 4),
            "a.ply",
            "obstacle",
            expect(422, "invalid-mesh", "body.files[0]", "PLY"),
        ),
        (
            "obj_truncated.obj",
            obj(TETRA_V, TETRA_F)[:-12],
            "a.obj",
            "obstacle",
            expect(422, "invalid-mesh", "body.files[0]", "face"),
        ),
        (
            "ply_truncated.ply",
            ply_ascii(TETRA_V, TETRA_F[:2], declared_faces=4),
            "a.ply",
            "obstacle",
            expect(422, "invalid-mesh", "body.files[0]", "truncated"),
        ),
        (
            "stl_nan_binary.stl",
            binary_stl([tuple(nan_v[i] for i in f) for f in TETRA_F]),
            "a.stl",
            "obstacle",
            expect(422, "invalid-mesh", "body.files[0]", "NaN or infinite"),
        ),
        (
            "stl_nan_ascii.stl",
            ascii_stl([tuple(nan_v[i] for i in f) for f in TETRA_F]),
            "a.stl",
            "obstacle",
            expect(422, "invalid-mesh", "body.files[0]", "NaN"),
        ),
        (
            "obj_inf.obj",
            obj(inf_v, TETRA_F),
            "a.obj",
            "obstacle",
            expect(422, "invalid-mesh", "body.files[0]", "infinite"),
        ),
        (
            "ply_nan.ply",
            ply_ascii(nan_v, TETRA_F),
            "a.ply",
            "obstacle",
            expect(422, "invalid-mesh", "body.files[0]", "NaN"),
        ),
        (
            "stl_zero_faces.stl",
            binary_stl([]),
            "a.stl",
            "obstacle",
            expect(422, "invalid-mesh", "body.files[0]", "no triangles"),
        ),
        (
            "obj_zero_faces.obj",
            obj(TETRA_V, []),
            "a.obj",
            "obstacle",
            expect(422, "invalid-mesh", "body.files[0]", "no triangles"),
        ),
        (
            "ply_zero_faces.ply",
            ply_ascii(TETRA_V, []),
            "a.ply",
            "obstacle",
            expect(422, "invalid-mesh", "body.files[0]", "no faces"),
        ),
        (
            "stl_degenerate.stl",
            binary_stl(degenerate),
            "a.stl",
            "obstacle",
            expect(422, "invalid-mesh", "body.files[0]", "degenerate"),
        ),
        (
            "obj_degenerate.obj",
            obj(coincident, TETRA_F),
            "a.obj",
            "obstacle",
            expect(422, "invalid-mesh", "body.files[0]", "degenerate"),
        ),
        (
            "stl_declares_1e9_triangles.stl",
            binary_stl(tris, declared=1_000_000_000),
            "a.stl",
            "obstacle",
            expect(422, "invalid-mesh", "body.files[0]", "1000000000"),
        ),
        (
            "wrong_ext_stl_named_obj.obj",
            full,
            "a.obj",
            "obstacle",
            expect(422, "invalid-mesh", "body.files[0]", "rename the file"),
        ),
        (
            "wrong_ext_ply_named_stl.stl",
            ply_ascii(TETRA_V, TETRA_F),
            "a.stl",
            "obstacle",
            expect(422, "invalid-mesh", "body.files[0]", "rename the file"),
        ),
        (
            "wrong_ext_txt.txt",
            full,
            "a.txt",
            "obstacle",
            expect(415, "unsupported-media-type", "body.files[0]", "accepted: .stl, .obj, .ply"),
        ),
        (
            "open_boundary.stl",
            binary_stl(tris[:3]),
            "a.stl",
            "boundary",
            expect(422, "invalid-mesh", "body.files[0]", "close the holes"),
        ),
        (
            "open_tissue.stl",
            binary_stl(tris[:3]),
            "a.stl",
            "tissue",
            expect(422, "invalid-mesh", "body.files[0]", "tissue region must be a closed surface"),
        ),
    ]
    out = []
    for fname, data, upload_as, role, exp in entries:
        out.append(
            {"file": fname, "data": data, "upload_as": upload_as, "role": role, "expect": exp}
        )
    return out


def main() -> None:
    MESH_DIR.mkdir(exist_ok=True)
    manifest = []
    for e in corpus():
        (MESH_DIR / e["file"]).write_bytes(e["data"])
        manifest.append({k: v for k, v in e.items() if k != "data"})
    (HERE / "meshes.json").write_text(json.dumps(manifest, indent=1) + "\n")
    # Valid companions used by requests.json (a closed tetrahedron) and a CSV that is not one.
    (MESH_DIR / "tetra.stl").write_bytes(binary_stl(tetra_tris(), header=b"corpus tetra"))
    (HERE / "garbage.csv").write_bytes(b"\xff\xfe" + garbage(500, 5))
    print(f"wrote {len(manifest)} files to {MESH_DIR}")


if __name__ == "__main__":
    main()
