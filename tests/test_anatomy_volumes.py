"""Label volumes and coordinate frames: surfaces against analytic shapes under oblique,
mirrored voxel matrices, the NIfTI/NRRD world-frame rules, the label table, LPS/RAS."""

from __future__ import annotations

import gzip
import io
import json
from pathlib import Path

import nibabel as nib
import nrrd
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from schemas.planning import InsertionSite, PlanningProblem, SphereObstacle, Target, Workspace
from services.anatomy.frames import from_lps, problem_to_lps, to_lps
from services.anatomy.volumes import (
    DEFAULT_LUNG_TABLE,
    LabelRule,
    VolumeError,
    VolumeHeader,
    extract_surfaces,
    parse_label_table,
    read_header,
    read_labels,
    structures_from_volume,
    volume_format,
)

# An oblique, mirrored (det < 0), anisotropic voxel -> LPS matrix.
SPACING = np.array([1.5, 1.8, 1.35])
ROT = Rotation.from_euler("xyz", [20.0, 35.0, -50.0], degrees=True).as_matrix()
AFFINE = np.eye(4)
AFFINE[:3, :3] = ROT @ np.diag(SPACING) @ np.diag([1.0, -1.0, 1.0])
AFFINE[:3, 3] = [10.0, -20.0, 5.0]
SHAPE = (64, 56, 72)
HALF_VOXEL = 0.5 * float(SPACING.min())

SPHERE_C = np.array([0.0, 0.0, 0.0])
SPHERE_R = 16.0
TUBE_P = np.array([0.0, 0.0, 0.0])
TUBE_AXIS = np.array([1.0, 2.0, 0.5]) / np.linalg.norm([1.0, 2.0, 0.5])
TUBE_R = 4.0
TUBE_HALF = 30.0


def _world(affine: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1)
    return ijk @ affine[:3, :3].T + affine[:3, 3]


def _scene_labels() -> np.ndarray:
    """Label 1: a sphere (boundary); 2: a tube through it and out (obstacle), centred in the
    volume's world box."""
    w = _world(AFFINE, SHAPE)
    centre = _world(AFFINE, SHAPE)[SHAPE[0] // 2, SHAPE[1] // 2, SHAPE[2] // 2]
    rel = w - centre
    labels = np.zeros(SHAPE, dtype=np.uint8)
    labels[np.linalg.norm(rel - SPHERE_C, axis=-1) < SPHERE_R] = 1
    along = (rel - TUBE_P) @ TUBE_AXIS
    radial = np.linalg.norm(rel - TUBE_P - along[..., None] * TUBE_AXIS, axis=-1)
    labels[(radial < TUBE_R) & (np.abs(along) < TUBE_HALF) & (labels == 0)] = 2
    return labels, centre


def test_sphere_and_tube_under_an_oblique_mirrored_matrix_are_within_half_a_voxel() -> None:
    labels, centre = _scene_labels()
    header = VolumeHeader("nii", SHAPE, AFFINE, "LPS")
    table = {1: LabelRule("ball", "boundary"), 2: LabelRule("tube", "obstacle")}
    ex = extract_surfaces(labels, header, table, strict=True, triangle_budget=4000)
    ball, tube = ex.surfaces
    assert (ball.structure, ball.role, tube.structure, tube.role) == (
        "ball", "boundary", "tube", "obstacle",
    )  # fmt: skip
    # the sphere: every vertex within half a voxel of the analytic surface
    d_ball = np.abs(np.linalg.norm(ball.vertices - centre - SPHERE_C, axis=1) - SPHERE_R)
    assert d_ball.max() <= HALF_VOXEL, d_ball.max()
    # the tube's side wall (away from its flat ends and from the sphere it touches)
    rel = tube.vertices - centre - TUBE_P
    along = rel @ TUBE_AXIS
    radial = np.linalg.norm(rel - along[:, None] * TUBE_AXIS, axis=1)
    side = (np.abs(along) < TUBE_HALF - 2.0) & (np.linalg.norm(rel, axis=1) > SPHERE_R + 2.0)
    assert side.sum() > 50
    assert np.abs(radial[side] - TUBE_R).max() <= HALF_VOXEL
    for surf in (ball, tube):
        assert 0.0 < surf.surface_deviation_mm <= HALF_VOXEL
        mesh = trimesh.Trimesh(surf.vertices, surf.faces)
        assert mesh.is_watertight and mesh.volume > 0  # closed, outward despite det < 0
    assert len(ball.faces) < ball.raw_triangle_count  # decimated
    ball_mesh = trimesh.Trimesh(ball.vertices, ball.faces)
    assert ball_mesh.volume == pytest.approx(4 / 3 * np.pi * SPHERE_R**3, rel=0.03)


def test_a_tight_budget_is_exceeded_rather_than_the_half_voxel_tolerance() -> None:
    labels, _ = _scene_labels()
    header = VolumeHeader("nii", SHAPE, AFFINE, "LPS")
    ex = extract_surfaces(
        labels, header, {1: LabelRule("ball", "boundary")}, strict=True, triangle_budget=1
    )
    (ball,) = ex.surfaces
    assert ball.surface_deviation_mm <= HALF_VOXEL
    assert len(ball.faces) > 200  # the budget share floor, or more to keep the tolerance


def _nifti(labels: np.ndarray, affine_ras: np.ndarray, compress: bool = True) -> bytes:
    img = nib.Nifti1Image(labels, affine_ras)
    img.header.set_sform(affine_ras, code=1)
    raw = img.to_bytes()
    return gzip.compress(raw) if compress else raw


def test_nifti_world_is_ras_and_becomes_lps_by_hand() -> None:
    # RAS: x = -2 i + 0.5 j - 6, y = 2 j - 30, z = 2.5 k - 40 (an oblique, mirrored matrix)
    affine_ras = np.array(
        [[-2.0, 0.5, 0.0, -6.0], [0.0, 2.0, 0.0, -30.0], [0.0, 0.0, 2.5, -40.0], [0, 0, 0, 1]]
    )
    labels = np.zeros((20, 20, 20), dtype=np.int16)
    labels[4:16, 4:16, 4:16] = 10
    data = _nifti(labels, affine_ras)
    header = read_header(data, "nii.gz")
    assert header.source_frame == "RAS"
    # voxel (3, 4, 5): RAS (-6 + 2 - 6, 8 - 30, 12.5 - 40) = (-10, -22, -27.5)
    # -> LPS (10, 22, -27.5)
    lps = header.affine_lps @ np.array([3.0, 4.0, 5.0, 1.0])
    assert lps[:3] == pytest.approx([10.0, 22.0, -27.5])
    assert header.spacing_mm == pytest.approx((2.0, np.hypot(0.5, 2.0), 2.5))
    assert np.array_equal(read_labels(data, header), labels)
    # the extracted cube's centre: voxel (9.5, 9.5, 9.5) -> RAS (-20.25, -11, -16.25)
    ex = extract_surfaces(
        read_labels(data, header), header, dict(DEFAULT_LUNG_TABLE), strict=False,
        triangle_budget=2000,
    )  # fmt: skip
    (lungs,) = ex.surfaces
    centroid = trimesh.Trimesh(lungs.vertices, lungs.faces).center_mass
    assert centroid == pytest.approx([20.25, 11.0, -16.25], abs=0.05)
    assert any("absent from the volume" in n for n in ex.notes)  # trachea, pulmonary_vein


def test_nrrd_space_decides_the_signs_and_agrees_with_nifti() -> None:
    labels = np.zeros((12, 12, 12), dtype=np.uint8)
    labels[3:9, 3:9, 3:9] = 1
    dirs = np.array([[1.0, 0.0, 0.0], [0.0, 1.5, 0.0], [0.3, 0.0, 2.0]])  # rows: axes i, j, k
    origin = np.array([5.0, -7.0, 11.0])
    headers = {}
    for space in ("left-posterior-superior", "right-anterior-superior"):
        buf = io.BytesIO()
        nrrd.write(
            buf,
            labels,
            {
                "space": space,
                "space directions": dirs,
                "space origin": origin,
                "Segment0_Name": "lung",
                "Segment0_LabelValue": "1",
            },
            index_order="F",
        )
        headers[space] = (buf.getvalue(), read_header(buf.getvalue(), "seg.nrrd"))
    data, lps = headers["left-posterior-superior"]
    _, ras = headers["right-anterior-superior"]
    assert lps.source_frame == "LPS" and ras.source_frame == "RAS"
    p = np.array([2.0, 3.0, 4.0, 1.0])
    by_hand = origin + 2.0 * dirs[0] + 3.0 * dirs[1] + 4.0 * dirs[2]  # (7.2, -2.5, 19.0)
    assert (lps.affine_lps @ p)[:3] == pytest.approx(by_hand)
    assert (ras.affine_lps @ p)[:3] == pytest.approx(by_hand * [-1.0, -1.0, 1.0])
    assert [(s.label, s.name) for s in lps.segments] == [(1, "lung")]
    assert np.array_equal(read_labels(data, lps), labels)
    # a .seg.nrrd table may name segments
    table, strict = parse_label_table('{"lung": {"structure": "lungs", "role": "boundary"}}', lps)
    assert table == {1: LabelRule("lungs", "boundary")} and strict


def _cube_header() -> VolumeHeader:
    return VolumeHeader("nii", (10, 10, 10), np.eye(4), "RAS")


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("{not json", "not valid JSON"),
        ("[]", "non-empty JSON object"),
        ('{"1": {"structure": "a", "role": "obstacle"}}', "no boundary"),
        ('{"1": {"structure": "a", "role": "organ"}}', "role must be one of"),
        ('{"x": {"structure": "a", "role": "boundary"}}', "neither a label number"),
        ('{"0": {"structure": "a", "role": "boundary"}}', "0 is background"),
        ('{"1": {"structure": "", "role": "boundary"}}', "1-200 characters"),
        (
            '{"1": {"structure": "a", "role": "boundary"}, "2": {"structure": "a", "role": '
            '"obstacle"}}',
            "both roles",
        ),
        ('{"1": "lungs"}', '"structure": NAME'),
    ],
)
def test_bad_label_tables_say_what_to_fix(text: str, needle: str) -> None:
    with pytest.raises(VolumeError, match="label table") as info:
        parse_label_table(text, _cube_header())
    assert needle in info.value.message and info.value.field == "label_table"


def test_the_default_table_is_totalsegmentators_lung_labels() -> None:
    table, strict = parse_label_table(None, _cube_header())
    assert not strict
    assert {k for k, r in table.items() if r.role == "boundary"} == {10, 11, 12, 13, 14}
    assert {r.structure for r in table.values()} == {"lungs", "trachea", "pulmonary_vein"}
    assert table[16] == LabelRule("trachea", "obstacle")
    assert table[53] == LabelRule("pulmonary_vein", "obstacle")


def test_empty_labels_and_a_missing_boundary_are_refused() -> None:
    labels = np.zeros((10, 10, 10), dtype=np.uint8)
    labels[3:7, 3:7, 3:7] = 2
    header = _cube_header()
    explicit = {1: LabelRule("lungs", "boundary"), 2: LabelRule("vessel", "obstacle")}
    with pytest.raises(VolumeError, match=r"label\(s\) 1 \(lungs\) .* no voxels"):
        extract_surfaces(labels, header, explicit, strict=True, triangle_budget=1000)
    with pytest.raises(VolumeError, match="no boundary"):
        extract_surfaces(labels, header, explicit, strict=False, triangle_budget=1000)


@pytest.mark.parametrize(
    ("data", "fmt", "needle"),
    [
        (b"", "nii.gz", "empty"),
        (b"\x1f\x8b\x08garbage", "nii.gz", "gzip"),
        (b"x" * 400, "nii", "NIfTI"),
        (b"NRRD0004\ntype: uint8\ndimension: 3\nsizes: 2 2 2\n\n", "nrrd", "patient space"),
        (b"hello", "nrrd", "not an NRRD"),
    ],
)
def test_unreadable_headers_are_refused_without_quoting_them(
    data: bytes, fmt: str, needle: str
) -> None:
    with pytest.raises(VolumeError, match=needle):
        read_header(data, fmt)


def test_a_truncated_or_image_volume_fails_when_its_voxels_are_read() -> None:
    affine = np.diag([2.0, 2.0, 2.0, 1.0])
    full = _nifti(np.ones((8, 8, 8), dtype=np.int16), affine, compress=False)
    header = read_header(full, "nii")
    with pytest.raises(VolumeError, match="truncated"):
        read_labels(full[:-100], header)
    ct = _nifti(np.full((8, 8, 8), 0.37, dtype=np.float32), affine, compress=False)
    with pytest.raises(VolumeError, match="not a label volume"):
        read_labels(ct, read_header(ct, "nii"))


def test_structures_from_volume_are_validated_like_uploads() -> None:
    labels = np.zeros((24, 24, 24), dtype=np.uint8)
    labels[2:22, 2:22, 2:22] = 10
    labels[9:14, 9:14, 9:14] = 53
    data = _nifti(labels, np.diag([-2.0, -2.0, 2.0, 1.0]))  # RAS with L/P flips = LPS axes
    table, strict = parse_label_table(None, read_header(data, "nii.gz"))
    out, _ = structures_from_volume(
        data, "nii.gz", table, strict=strict, triangle_budget=3000, max_triangles=100_000
    )
    assert [(e.structure.name, e.structure.role) for e in out] == [
        ("lungs", "boundary"), ("pulmonary_vein", "obstacle"),
    ]  # fmt: skip
    lungs = out[0].structure
    assert lungs.watertight
    lo, hi = np.asarray(lungs.bounds_mm)
    # voxels 2..21 at 2 mm along +x LPS: surface at the half-voxel faces 3 mm .. 43 mm
    assert lo == pytest.approx([3.0, 3.0, 3.0], abs=1.0)
    assert hi == pytest.approx([43.0, 43.0, 43.0], abs=1.0)


def test_volume_formats_by_name() -> None:
    assert volume_format("Case.SEG.NRRD") == "seg.nrrd"
    assert volume_format("a.nii.gz") == "nii.gz"
    assert volume_format("a.nii") == "nii"
    assert volume_format("a.nrrd") == "nrrd"
    assert volume_format("a.stl") is None and volume_format("a.gz") is None


def test_lps_ras_conversion_is_the_half_turn_and_its_own_inverse() -> None:
    p = np.array([[1.5, -2.0, 3.0], [0.0, 4.0, -1.0]])
    assert to_lps(p, "RAS") == pytest.approx(np.array([[-1.5, 2.0, 3.0], [0.0, -4.0, -1.0]]))
    assert from_lps(to_lps(p, "RAS"), "RAS") == pytest.approx(p)
    assert to_lps(p, "LPS") == pytest.approx(p)
    with pytest.raises(ValueError, match="unknown coordinate frame"):
        to_lps(p, "XYZ")


def _problem(frame: str, sign: float) -> PlanningProblem:
    s = np.array([sign, sign, 1.0])
    return PlanningProblem(
        workspace=Workspace(
            min_mm=tuple(np.minimum(s * [0, -30, -45], s * [70, 30, 45])),
            max_mm=tuple(np.maximum(s * [0, -30, -45], s * [70, 30, 45])),
        ),
        spheres=[SphereObstacle(center_mm=tuple(s * [34.0, 1.0, 0.0]), radius_mm=5.0)],
        target=Target(position_mm=tuple(s * [50.0, 2.0, 26.0]), approach_direction=(0, 0, 1)),
        insertion=InsertionSite(
            position_mm=tuple(s * [50.0, -1.0, -28.0]),
            direction=tuple(s * [0.1, 0.05, 1.0]),
            candidates_mm=[tuple(s * [49.0, -1.0, -28.0])],
        ),
        objective="length",
        frame=frame,
    )


def test_a_ras_problem_becomes_exactly_the_lps_problem() -> None:
    lps = _problem("LPS", 1.0)
    ras = _problem("RAS", -1.0)
    assert ras != lps
    assert problem_to_lps(ras, "RAS") == lps  # bit for bit: it plans identically
    assert problem_to_lps(lps, "LPS") == lps
    # and the planner refuses a problem that was not converted
    from services.planning.problem import InvalidProblemError, prepare

    with pytest.raises(InvalidProblemError, match="convert it to LPS"):
        prepare(ras)


def test_a_mesh_uploaded_in_ras_is_stored_in_lps_and_hashed_apart() -> None:
    from services.anatomy.ingest import Anatomy, load_mesh

    m = trimesh.creation.box(extents=(2.0, 4.0, 6.0))
    m.apply_translation([10.0, 20.0, 30.0])
    data = m.export(file_type="stl")
    ras = load_mesh(data, "b.stl", role="boundary", structure="b", max_triangles=100, frame="RAS")
    lps = load_mesh(data, "b.stl", role="boundary", structure="b", max_triangles=100)
    assert np.asarray(ras.bounds_mm) == pytest.approx(
        np.array([[-11.0, -22.0, 27.0], [-9.0, -18.0, 33.0]])
    )
    assert ras.mesh.volume > 0  # a proper rotation keeps the outward orientation
    a, b = Anatomy.from_structures([ras]), Anatomy.from_structures([lps])
    assert a.content_hash != b.content_hash


def test_the_bundled_phantom_volume_lines_up_with_its_meshes() -> None:
    lung = Path(__file__).resolve().parents[1] / "examples" / "lung"
    data = (lung / "labels.nii.gz").read_bytes()
    assert len(data) < 2 * 2**20
    header = read_header(data, "nii.gz")
    labels = read_labels(data, header)
    assert set(np.unique(labels).tolist()) == {0, 10, 12, 16, 53, 201, 202, 203}
    table, strict = parse_label_table((lung / "label_table.json").read_text(), header)
    assert strict and set(table) == {10, 12, 16, 53, 201, 202, 203}
    # the left lung's voxel centres lie within the left pleura mesh's box and span it to
    # within two voxels (a rounded apex may end between two voxel centres)
    ijk = np.argwhere(labels == 10)
    lps = ijk @ header.affine_lps[:3, :3].T + header.affine_lps[:3, 3]
    mesh = trimesh.load(lung / "meshes" / "pleura_left.stl")
    voxel = max(header.spacing_mm)
    assert (lps.min(axis=0) >= mesh.bounds[0]).all() and (lps.max(axis=0) <= mesh.bounds[1]).all()
    assert lps.min(axis=0) == pytest.approx(mesh.bounds[0], abs=2 * voxel)
    assert lps.max(axis=0) == pytest.approx(mesh.bounds[1], abs=2 * voxel)


def test_capstan_plan_applies_the_scene_frame_to_its_problem_and_meshes(tmp_path: Path) -> None:
    from services.cli.plan import load_scene

    box = trimesh.creation.box(extents=(40.0, 40.0, 60.0))
    box.apply_translation([-30.0, 10.0, 0.0])  # RAS: x -50..-10, y -10..30, z -30..30
    (tmp_path / "lung.stl").write_bytes(box.export(file_type="stl"))
    lps = _problem("LPS", 1.0).model_dump(mode="json", exclude={"spheres", "frame"})
    ras = _problem("RAS", -1.0).model_dump(mode="json", exclude={"spheres"})
    ras["meshes"] = [{"path": "lung.stl", "role": "boundary", "structure": "lung"}]
    (tmp_path / "scene.json").write_text(json.dumps(ras))
    problem, anatomy, _ = load_scene(
        tmp_path / "scene.json", time_limit_s=None, objective=None, parameter_set=None, seed=None
    )
    assert problem == PlanningProblem.model_validate(lps)
    bounds = np.asarray(anatomy.structure("lung").bounds_mm)
    assert bounds == pytest.approx(np.array([[10.0, -30.0, -30.0], [50.0, 10.0, 30.0]]))
