"""Write a phantom to disk: one mesh file per structure, the two scenes and a manifest with
hashes, byte-reproducible.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import trimesh

from services.anatomy.phantom.constants import EntryMode, MeshFormat
from services.anatomy.phantom.geometry import vec
from services.anatomy.phantom.scene import LungPhantom, PhantomExport

# ---------------------------------------------------------------- export


def _mesh_bytes(mesh: trimesh.Trimesh, fmt: MeshFormat) -> bytes:
    if fmt == "stl":
        data = trimesh.exchange.stl.export_stl(mesh)
    else:
        data = trimesh.exchange.ply.export_ply(mesh, encoding="binary")
    return bytes(data)


def export_phantom(
    phantom: LungPhantom,
    out_dir: str | Path,
    *,
    mesh_format: MeshFormat = "stl",
    time_limit_s: float = 10.0,
) -> PhantomExport:
    """Write one mesh file per structure, the two scenes and a manifest; byte-reproducible."""
    out = Path(out_dir)
    (out / "meshes").mkdir(parents=True, exist_ok=True)
    mesh_files: dict[str, str] = {}
    digests: dict[str, str] = {}
    for s in phantom.structures:
        rel = f"meshes/{s.name}.{mesh_format}"
        data = _mesh_bytes(s.mesh, mesh_format)
        (out / rel).write_bytes(data)
        mesh_files[s.name] = rel
        digests[rel] = hashlib.sha256(data).hexdigest()
    scene_files: dict[str, str] = {}
    modes: tuple[EntryMode, EntryMode] = ("percutaneous", "transbronchial")
    for mode in modes:
        try:
            scene = phantom.scene(mode, mesh_files, time_limit_s=time_limit_s)
        except ValueError:
            continue
        rel = f"{mode}.json"
        text = json.dumps(scene, indent=2) + "\n"
        (out / rel).write_text(text)
        scene_files[mode] = rel
        digests[rel] = hashlib.sha256(text.encode()).hexdigest()
    t = phantom.tumour
    manifest = {
        "generator": "services.anatomy.phantom.generate_lung_phantom",
        "seed": phantom.seed,
        "detail": phantom.detail,
        "min_radius_mm": phantom.min_radius_mm,
        "units": "mm",
        "axes": "LPS (+x patient left, +y posterior, +z superior), origin at carina level",
        "structures": [
            {
                "name": s.name,
                "role": s.role,
                "kind": s.kind,
                "file": mesh_files[s.name],
                "triangles": s.triangle_count,
            }
            for s in phantom.structures
        ],
        "trees": {
            name: {
                "branches": len(tb),
                "max_generation": int(tb.generation.max()),
                "radius_mm": [
                    round(float(tb.radius_mm.min()), 3),
                    round(float(tb.radius_mm.max()), 3),
                ],
            }
            for name, tb in phantom.trees.items()
        },
        "tumour": {
            "centre_mm": vec(t.centre_mm),
            "radius_mm": round(t.radius_mm, 3),
            "side": t.side,
            "pleura_depth_mm": round(t.pleura_depth_mm, 3),
        },
        "percutaneous_sites": [
            {
                "skin_point_mm": vec(s.skin_point_mm),
                "direction": vec(s.direction),
                "chest_wall_depth_mm": round(s.chest_wall_depth_mm, 3),
                "distance_to_target_mm": round(s.distance_to_target_mm, 3),
                "rib_clearance_mm": round(s.rib_clearance_mm, 3),
                "line_clearance_mm": round(s.line_clearance_mm, 3),
            }
            for s in phantom.percutaneous_sites[:20]
        ],
        "transbronchial_poses": [
            {
                "position_mm": vec(q.position_mm),
                "direction": vec(q.direction),
                "airway_radius_mm": round(q.airway_radius_mm, 3),
                "pleura_depth_mm": round(q.pleura_depth_mm, 3),
                "angle_to_target_deg": round(q.angle_to_target_deg, 3),
                "distance_to_target_mm": round(q.distance_to_target_mm, 3),
                "line_clearance_mm": round(q.line_clearance_mm, 3),
            }
            for q in phantom.transbronchial_poses[:20]
        ],
        "sha256": digests,
    }
    (out / "phantom.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return PhantomExport(out, mesh_files, scene_files, "phantom.json")
