"""Benchmark: the bundled lung phantom as a label volume, and its surfaces extracted again.

Rasterises the phantom's closed meshes (examples/lung/meshes) on a regular LPS grid of
``--voxel-mm`` voxels by scanline parity along z (a voxel centre is inside a closed surface
when a ray from it crosses the surface an odd number of times), labels them with the
numbers of docs/formats.md and examples/lung/README.md, then runs the worker's extraction
(services.anatomy.volumes) with the labels' table and prints, per structure, the raw and the
decimated triangle counts, the surface deviation against half a voxel, and the wall time.
``--out`` also writes the volume as gzip-compressed NIfTI (RAS world, as the format says).

    .venv/bin/python bench/volume_surfaces.py [--voxel-mm 2] [--budget 60000] [--out PATH]

``--out examples/lung/labels.nii.gz`` (2 mm, the defaults) rewrites the bundled volume.
"""

from __future__ import annotations

import argparse
import gzip
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import trimesh

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

MESHES = ROOT / "examples" / "lung" / "meshes"

# file -> (label, structure, role); later entries overwrite earlier ones where they overlap
# (TotalSegmentator numbers where the default table has one; 201-203 are outside its range)
PHANTOM_LABELS: list[tuple[str, int, str, str]] = [
    ("skin.stl", 201, "skin", "obstacle"),
    ("pleura_left.stl", 10, "lungs", "boundary"),
    ("pleura_right.stl", 12, "lungs", "boundary"),
    ("ribs.stl", 202, "ribs", "obstacle"),
    ("airways.stl", 16, "airways", "obstacle"),
    ("arteries.stl", 203, "pulmonary_artery", "obstacle"),
    ("veins.stl", 53, "pulmonary_vein", "obstacle"),
]


def scanline_fill(
    mesh: trimesh.Trimesh, origin: np.ndarray, voxel: float, shape: tuple[int, int, int]
) -> np.ndarray:
    """Voxel centres (origin + index * voxel) inside the closed ``mesh``, by z-ray parity."""
    tri = np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces)]
    # columns at voxel centres; a tiny irrational shift keeps rays off edges and vertices
    shift = np.array([1e-4 * np.sqrt(2.0), 1e-4 * np.sqrt(3.0)]) * voxel
    xs = origin[0] + shift[0] + voxel * np.arange(shape[0])
    ys = origin[1] + shift[1] + voxel * np.arange(shape[1])
    hits: dict[tuple[int, int], list[float]] = {}
    for a, b, c in tri:
        lo = np.minimum(np.minimum(a, b), c)
        hi = np.maximum(np.maximum(a, b), c)
        i0, i1 = np.searchsorted(xs, lo[0]), np.searchsorted(xs, hi[0])
        j0, j1 = np.searchsorted(ys, lo[1]), np.searchsorted(ys, hi[1])
        if i0 >= i1 or j0 >= j1:
            continue
        gx, gy = np.meshgrid(xs[i0:i1], ys[j0:j1], indexing="ij")
        det = (b[1] - c[1]) * (a[0] - c[0]) + (c[0] - b[0]) * (a[1] - c[1])
        if abs(det) < 1e-15:
            continue
        l1 = ((b[1] - c[1]) * (gx - c[0]) + (c[0] - b[0]) * (gy - c[1])) / det
        l2 = ((c[1] - a[1]) * (gx - c[0]) + (a[0] - c[0]) * (gy - c[1])) / det
        l3 = 1.0 - l1 - l2
        inside = (l1 >= 0) & (l2 >= 0) & (l3 >= 0)
        for ii, jj in zip(*np.nonzero(inside), strict=True):
            z = l1[ii, jj] * a[2] + l2[ii, jj] * b[2] + l3[ii, jj] * c[2]
            hits.setdefault((i0 + int(ii), j0 + int(jj)), []).append(float(z))
    out = np.zeros(shape, dtype=bool)
    zs = origin[2] + voxel * np.arange(shape[2])
    for (i, j), crossings in hits.items():
        crossings.sort()
        for k in range(0, len(crossings) - 1, 2):
            out[i, j, (zs > crossings[k]) & (zs < crossings[k + 1])] = True
    return out


def phantom_labels(voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """(labels indexed [i, j, k], the voxel -> LPS matrix)."""
    meshes = [(trimesh.load(MESHES / f, process=True), lab) for f, lab, _, _ in PHANTOM_LABELS]
    lo = np.min([m.bounds[0] for m, _ in meshes], axis=0) - voxel
    hi = np.max([m.bounds[1] for m, _ in meshes], axis=0) + voxel
    shape = tuple(int(n) for n in np.ceil((hi - lo) / voxel) + 1)
    labels = np.zeros(shape, dtype=np.uint8)
    for mesh, label in meshes:
        labels[scanline_fill(mesh, lo, voxel, shape)] = label  # type: ignore[arg-type]
    affine = np.diag([voxel, voxel, voxel, 1.0])
    affine[:3, 3] = lo
    return labels, affine


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--voxel-mm", type=float, default=2.0)
    ap.add_argument("--budget", type=int, default=60_000, help="triangle budget for the volume")
    ap.add_argument("--out", type=Path, help="also write the label volume (NIfTI, gzip)")
    args = ap.parse_args()

    import nibabel as nib

    from services.anatomy.volumes import (
        LabelRule,
        VolumeHeader,
        extract_surfaces,
        read_header,
        read_labels,
    )

    t0 = time.perf_counter()
    labels, affine_lps = phantom_labels(args.voxel_mm)
    t_raster = time.perf_counter() - t0
    affine_ras = np.diag([-1.0, -1.0, 1.0, 1.0]) @ affine_lps
    img = nib.Nifti1Image(labels, affine_ras)
    img.header.set_sform(affine_ras, code=1)
    img.header.set_qform(affine_ras, code=1)
    data = gzip.compress(img.to_bytes(), mtime=0)
    if args.out:
        args.out.write_bytes(data)
    header = read_header(data, "nii.gz")
    assert np.allclose(header.affine_lps, affine_lps)
    assert np.array_equal(read_labels(data, header), labels)
    table = {lab: LabelRule(s, role) for _, lab, s, role in PHANTOM_LABELS}  # type: ignore[arg-type]
    t1 = time.perf_counter()
    ex = extract_surfaces(
        labels, VolumeHeader("nii.gz", header.shape, affine_lps, "RAS"), table, strict=True,
        triangle_budget=args.budget,
    )  # fmt: skip
    t_extract = time.perf_counter() - t1
    print(f"volume: shape {list(labels.shape)}, {args.voxel_mm:g} mm voxels, {len(data)} bytes "
          f"gzip NIfTI, rasterised in {t_raster:.1f} s")  # fmt: skip
    print(
        f"{'structure':18s} {'labels':10s} {'raw tri':>8s} {'tri':>7s} {'dev mm':>7s} {'<= mm':>6s}"
    )
    half = 0.5 * args.voxel_mm
    for s in ex.surfaces:
        labs = ",".join(map(str, s.labels))
        print(
            f"{s.structure:18s} {labs:10s} {s.raw_triangle_count:8d} {len(s.faces):7d} "
            f"{s.surface_deviation_mm:7.3f} {half:6.2f}"
        )
    for n in ex.notes:
        print("note:", n)
    print(f"extraction (marching cubes, smoothing, decimation, deviation): {t_extract:.1f} s")
    print("command: .venv/bin/python " + shlex.join(["bench/volume_surfaces.py", *sys.argv[1:]]))


if __name__ == "__main__":
    main()
