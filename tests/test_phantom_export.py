"""Phantom export: reproducible files, scenes the planner accepts, meshes the ingest accepts.

Also the ``capstan phantom`` command and the committed bundled example (examples/lung).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from schemas.planning import PlanningScene
from services.anatomy.ingest import load_mesh
from services.anatomy.phantom import LungPhantom, export_phantom, generate_lung_phantom
from services.cli.main import app

SEED = 11
CHEAP = {"detail": 0.2, "min_radius_mm": 3.0}
REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "lung"


@pytest.fixture(scope="module")
def cheap() -> LungPhantom:
    return generate_lung_phantom(SEED, **CHEAP)


def _digests(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_same_seed_gives_byte_identical_files(cheap: LungPhantom, tmp_path: Path) -> None:
    export_phantom(cheap, tmp_path / "a")
    export_phantom(generate_lung_phantom(SEED, **CHEAP), tmp_path / "b")
    a, b = _digests(tmp_path / "a"), _digests(tmp_path / "b")
    assert a == b
    assert {"percutaneous.json", "transbronchial.json", "phantom.json"} <= set(a)
    assert sum(k.startswith("meshes/") and k.endswith(".stl") for k in a) == 7


def test_different_seed_gives_a_different_tree(cheap: LungPhantom) -> None:
    other = generate_lung_phantom(SEED + 1, **CHEAP)
    for name in ("airways", "arteries", "veins"):
        mine, theirs = cheap.trees[name], other.trees[name]
        n = min(len(mine), len(theirs))
        same = len(mine) == len(theirs) and np.allclose(mine.end_mm[:n], theirs.end_mm[:n])
        assert not same, name
    assert not np.allclose(cheap.tumour.centre_mm, other.tumour.centre_mm)


def test_detail_changes_the_tessellation_not_the_anatomy(cheap: LungPhantom) -> None:
    finer = generate_lung_phantom(SEED, detail=0.8, min_radius_mm=CHEAP["min_radius_mm"])
    assert finer.triangle_count > 1.3 * cheap.triangle_count
    for name in ("airways", "arteries", "veins"):
        a, b = cheap.trees[name], finer.trees[name]
        assert len(a) == len(b)
        assert np.array_equal(a.start_mm, b.start_mm) and np.array_equal(a.radius_mm, b.radius_mm)
        assert (b.sides >= a.sides).all() and (b.sides > a.sides).any()
    assert np.array_equal(cheap.tumour.centre_mm, finer.tumour.centre_mm)


def test_left_lung_target(tmp_path: Path) -> None:
    ph = generate_lung_phantom(4, detail=0.2, min_radius_mm=5.0, target_side="left")
    assert ph.tumour.side == "left" and ph.tumour.centre_mm[0] > 0  # LPS: +x is patient left
    assert all(s.skin_point_mm[0] > 0 for s in ph.percutaneous_sites)
    out = export_phantom(ph, tmp_path)
    for rel in out.scene_files.values():
        scene = PlanningScene.model_validate_json((tmp_path / rel).read_text())
        assert [m.structure for m in scene.meshes if m.role == "boundary"] == ["pleura_left"]


def test_binary_stl_per_structure_reloads_through_ingest(
    cheap: LungPhantom, tmp_path: Path
) -> None:
    out = export_phantom(cheap, tmp_path)
    for s in cheap.structures:
        data = (tmp_path / out.mesh_files[s.name]).read_bytes()
        assert len(data) == 84 + 50 * s.triangle_count  # binary STL, one file per structure
        loaded = load_mesh(
            data, f"{s.name}.stl", role=s.role, structure=s.name, max_triangles=2_000_000
        )
        assert loaded.triangle_count == s.triangle_count
        assert loaded.watertight
        assert np.allclose(loaded.bounds_mm, s.mesh.bounds, atol=1e-3)


def test_ply_export(cheap: LungPhantom, tmp_path: Path) -> None:
    out = export_phantom(cheap, tmp_path, mesh_format="ply")
    s = cheap.structure("airways")
    data = (tmp_path / out.mesh_files["airways"]).read_bytes()
    assert data.startswith(b"ply\nformat binary_little_endian")
    loaded = load_mesh(
        data, "airways.ply", role="obstacle", structure="airways", max_triangles=10**6
    )
    assert loaded.triangle_count == s.triangle_count


def test_scenes_state_both_entry_modes(cheap: LungPhantom, tmp_path: Path) -> None:
    out = export_phantom(cheap, tmp_path, time_limit_s=3.0)
    assert set(out.scene_files) == {"percutaneous", "transbronchial"}
    for mode, rel in out.scene_files.items():
        scene = PlanningScene.model_validate_json((tmp_path / rel).read_text())
        assert scene.time_limit_s == 3.0
        assert scene.friction is not None and scene.objective == "force"
        roles = {m.structure: m.role for m in scene.meshes}
        for m in scene.meshes:
            assert (tmp_path / m.path).is_file()
        assert roles[cheap.target_pleura] == "boundary"
        assert all(roles[n] == "obstacle" for n in ("airways", "arteries", "veins"))
        assert sum(r == "boundary" for r in roles.values()) == 1  # boundaries are unioned
        ins = scene.insertion
        assert ins.entry_structure in roles
        lo, hi = np.array(scene.workspace.min_mm), np.array(scene.workspace.max_mm)
        for p in [*ins.entry_points_mm(), scene.target.position_mm]:
            assert (lo <= np.array(p)).all() and (np.array(p) <= hi).all()
        if mode == "percutaneous":
            assert ins.entry_structure == "skin" and roles["ribs"] == "obstacle"
            sites = {tuple(np.round(s.skin_point_mm, 4)): s for s in cheap.percutaneous_sites}
            depths = [
                sites[tuple(np.round(p, 4))].chest_wall_depth_mm for p in ins.entry_points_mm()
            ]
            # the pleural boundary starts to apply only once the needle is through the chest wall
            assert ins.exemption_length_mm >= max(depths)
        else:
            assert ins.entry_structure == "airways" and ins.exemption_length_mm == 5.0
            pose = cheap.transbronchial_poses[0]
            assert np.allclose(ins.position_mm, pose.position_mm, atol=1e-4)
            assert np.allclose(ins.direction, pose.direction, atol=1e-4)


def test_cli_writes_the_phantom(tmp_path: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(
        app,
        [
            "phantom",
            "--seed",
            str(SEED),
            "--detail",
            "0.2",
            "--min-radius",
            "3",
            "--out",
            str(tmp_path),
        ],
    )
    assert res.exit_code == 0, res.output
    assert "percutaneous.json" in res.output and "triangles" in res.output
    manifest = json.loads((tmp_path / "phantom.json").read_text())
    assert manifest["seed"] == SEED
    for rel, digest in manifest["sha256"].items():
        assert hashlib.sha256((tmp_path / rel).read_bytes()).hexdigest() == digest


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--detail", "50"], "--detail"),
        (["--format", "obj"], "--format"),
        (["--target-side", "middle"], "--target-side"),
        (["--seed", "-1"], "--seed"),
    ],
)
def test_cli_refuses_bad_options(tmp_path: Path, args: list[str], needle: str) -> None:
    res = CliRunner().invoke(app, ["phantom", "--out", str(tmp_path), *args])
    assert res.exit_code == 2
    assert needle in res.output
    assert not any(tmp_path.iterdir())


def test_bundled_example_is_consistent() -> None:
    """examples/lung holds what its README's command generates (checked by digests)."""
    manifest = json.loads((EXAMPLE / "phantom.json").read_text())
    for rel, digest in manifest["sha256"].items():
        assert hashlib.sha256((EXAMPLE / rel).read_bytes()).hexdigest() == digest, rel
    total = sum(s["triangles"] for s in manifest["structures"])
    assert total <= 150_000
    assert sum(p.stat().st_size for p in EXAMPLE.rglob("*") if p.is_file()) < 8 * 2**20
    for mode in ("percutaneous", "transbronchial"):
        scene = PlanningScene.model_validate_json((EXAMPLE / f"{mode}.json").read_text())
        assert all((EXAMPLE / m.path).is_file() for m in scene.meshes)
    readme = (EXAMPLE / "README.md").read_text()
    assert f"--seed {manifest['seed']}" in readme


@pytest.mark.slow
def test_full_resolution_trees_taper_from_10_to_1_mm() -> None:
    """The default tree depth (1 mm branches) at the lowest tessellation."""
    ph = generate_lung_phantom(2, detail=0.3)
    for name, tb in ph.trees.items():
        assert tb.radius_mm.max() <= 10.0
        assert tb.radius_mm.max() >= 6.0, name
        assert tb.radius_mm.min() < 1.3, name
        assert int(tb.generation.max()) >= 8, name
        assert len(tb) >= 150, name
        # monotone along every root-to-leaf path
        for i, p in enumerate(tb.parent):
            if p >= 0:
                assert tb.radius_mm[i] < tb.radius_mm[p]
    assert all(s.mesh.is_watertight for s in ph.structures)
