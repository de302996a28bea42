"""Labelled single meshes: one closed surface whose labels are open pieces, split by name.

The surface is an airway tube ending in a vessel (tests/labelled_tube.py): each label alone
is open, their union is closed. Expectations come from the geometry itself (edge counts,
brute-force point-triangle distances), not from the code under test.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from schemas.forcemodel import FrictionParameters
from schemas.planning import InsertionSite, PlanningProblem, PlanningScene, Target, Workspace
from services.anatomy.certify import Certifier
from services.anatomy.containment import ContainmentIndex
from services.anatomy.ingest import Anatomy, MeshValidationError, Structure, load_mesh
from services.forcemodel.presets import get_preset
from services.planning import warmup
from services.planning.anytime import run_anytime
from services.planning.problem import InvalidProblemError
from tests.labelled_tube import (
    AIRWAY,
    LABEL_NAMES,
    SPLIT_Z_MM,
    VESSEL,
    binary_stl,
    point_triangle_distances,
    tube_triangles,
)
from tests.test_planning_support import check_solution

TRIS, ATTRS = tube_triangles()
RADIUS_NEEDLE_MM = 0.5  # default needle: 1 mm outer diameter
CLEARANCE_MM = 1.0


def _load(
    data: bytes, label_names: dict[int, str] | None = LABEL_NAMES, role: str = "obstacle"
) -> Structure:
    return load_mesh(
        data, "tree.stl", role=role, structure="tree", max_triangles=100_000,  # type: ignore[arg-type]
        label_names=label_names,
    )  # fmt: skip


def _open_edges(tris: np.ndarray) -> int:
    """Edges used by exactly one triangle (vertices matched by coordinates)."""
    keys: dict[tuple[tuple[float, ...], tuple[float, ...]], int] = {}
    for t in np.round(tris, 6):
        for i in range(3):
            e = tuple(sorted((tuple(t[i]), tuple(t[(i + 1) % 3]))))
            keys[e] = keys.get(e, 0) + 1  # type: ignore[index]
    return sum(1 for n in keys.values() if n == 1)


@pytest.fixture(scope="module")
def anatomy() -> Anatomy:
    warmup()
    return Anatomy.from_structures([_load(binary_stl(TRIS, ATTRS))])


def test_fixture_pieces_are_open_alone_and_closed_together() -> None:
    assert _open_edges(TRIS) == 0
    assert _open_edges(TRIS[ATTRS == VESSEL]) > 0
    assert _open_edges(TRIS[ATTRS == AIRWAY]) > 0


def test_label_names_split_one_file_into_named_structures(anatomy: Anatomy) -> None:
    parts = {p.name: p for p in anatomy.parts()}
    assert set(parts) == {"vessels", "airways"}
    for value, name in LABEL_NAMES.items():
        p = parts[name]
        mine = np.equal(ATTRS, value)
        assert p.structure == "tree" and p.closed
        assert len(p.faces) == int(mine.sum())
        np.testing.assert_allclose(
            np.sort(p.triangles.reshape(-1)), np.sort(TRIS[mine].reshape(-1)), atol=1e-5
        )
        assert p.enclosure_faces is not None and len(p.enclosure_faces) == len(TRIS)
    assert set(anatomy.part_names()) == {"tree", "vessels", "airways"}
    # without label_names the labels that would open the closed surface are not split
    plain = Anatomy.from_structures([_load(binary_stl(TRIS, ATTRS), None)])
    assert [p.name for p in plain.parts()] == ["tree"]


def test_inside_comes_from_the_closed_union(anatomy: Anatomy) -> None:
    index = ContainmentIndex.from_anatomy(anatomy)
    assert len(index.parts) == 1  # one union, counted once
    in_vessel = (0.0, 0.0, SPLIT_Z_MM + 10.0)
    msg = index.target_problem(in_vessel)
    assert msg is not None and "vessels" in msg
    assert index.target_problem((20.0, 0.0, 50.0)) is None
    in_airway = (0.0, 0.0, SPLIT_Z_MM - 10.0)
    assert index.entries_problem([in_airway], None) is not None
    assert index.entries_problem([in_airway], "airways") is None
    assert index.entries_problem([in_airway], "tree") is None


def test_missing_label_name_is_refused_naming_the_label() -> None:
    with pytest.raises(MeshValidationError, match=r"label\(s\) \[2\]") as err:
        _load(binary_stl(TRIS, ATTRS), {VESSEL: "vessels"})
    assert err.value.field == "label_names"


def test_name_for_a_label_the_file_does_not_use_is_refused() -> None:
    with pytest.raises(MeshValidationError, match=r"\[7\]") as err:
        _load(binary_stl(TRIS, ATTRS), {**LABEL_NAMES, 7: "nerves"})
    assert err.value.field == "label_names"


def test_open_labelled_piece_outside_a_closed_union_is_refused() -> None:
    # drop the vessel's end cap: the file's surface is open, so neither label has an inside
    top_cap = np.isclose(TRIS[:, :, 2], TRIS[:, :, 2].max()).all(axis=1)
    keep = ~top_cap
    with pytest.raises(MeshValidationError, match="vessels") as err:
        _load(binary_stl(TRIS[keep], ATTRS[keep]))
    assert err.value.field == "label_names"
    assert "airways" in err.value.message  # open alone too, and in no closed union
    with pytest.raises(MeshValidationError, match="boundary") as err:
        _load(binary_stl(TRIS, ATTRS), role="boundary")
    assert err.value.field == "label_names"


def test_label_names_must_differ_from_other_structures() -> None:
    tree = _load(binary_stl(TRIS, ATTRS))
    other = load_mesh(
        binary_stl(TRIS + 100.0, np.zeros(len(TRIS), dtype=np.uint16)), "v.stl",
        role="obstacle", structure="vessels", max_triangles=100_000,
    )  # fmt: skip
    with pytest.raises(MeshValidationError, match="vessels"):
        Anatomy.from_structures([tree, other])


def test_scene_meshes_take_label_names() -> None:
    doc = {
        "workspace": {"min_mm": [0, 0, 0], "max_mm": [1, 1, 1]},
        "target": {"position_mm": [0.5, 0.5, 0.5]},
        "insertion": {"position_mm": [0.1, 0.1, 0.1]},
        "objective": "length",
        "meshes": [
            {"path": "tree.stl", "structure": "tree", "label_names": {"1": "vessels", "2": "a"}}
        ],
    }
    scene = PlanningScene.model_validate(doc)
    assert scene.meshes[0].label_names == {"1": "vessels", "2": "a"}
    doc["meshes"][0]["label_names"] = {"one": "vessels"}  # type: ignore[index]
    with pytest.raises(ValidationError, match="attribute word"):
        PlanningScene.model_validate(doc)


def _problem(entry_z_mm: float, target: tuple[float, float, float], **insertion: object):
    return PlanningProblem(
        workspace=Workspace(min_mm=(-15.0, -15.0, 15.0), max_mm=(40.0, 15.0, 85.0)),
        target=Target(position_mm=target),
        insertion=InsertionSite(
            position_mm=(4.8, 0.0, entry_z_mm),  # just inside the airway wall (radius 5)
            direction=(1.0, 0.0, 0.0),
            exemption_length_mm=5.0,
            **insertion,  # type: ignore[arg-type]
        ),
        objective="force",
        friction=FrictionParameters.from_model(get_preset("shear-double")),
        time_limit_s=1.5,
        seed=2,
    )


def test_airway_label_is_exempt_and_the_vessel_label_keeps_full_clearance(
    anatomy: Anatomy,
) -> None:
    problem = _problem(44.0, (30.0, 0.0, 56.0), entry_structure="airways", max_angle_deg=30.0)
    out = run_anytime(problem, anatomy)
    assert out.status == "succeeded", out.message
    vessel_tris = TRIS[ATTRS == VESSEL]
    airway_tris = TRIS[ATTRS == AIRWAY]
    for sol in out.solutions:
        assert check_solution(sol, problem) == []
        pts = np.array(sol.points_mm)
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        exact_vessel = float(point_triangle_distances(pts, vessel_tris).min()) - RADIUS_NEEDLE_MM
        names = {c.structure: c for c in sol.clearance_per_structure}
        assert set(names) == {"vessels", "airways"}
        # the vessel label is never exempt: full clearance over the whole path, and the
        # reported value is the exact one (polyline segments may come slightly closer
        # than its points)
        assert names["vessels"].min_clearance_mm >= CLEARANCE_MM
        assert names["vessels"].min_clearance_mm <= exact_vessel + 1e-6
        assert names["vessels"].min_clearance_mm >= exact_vessel - 0.02
        assert exact_vessel >= CLEARANCE_MM
        # the airway label is exempt near the start only
        assert names["airways"].min_clearance_mm < 0.0
        after = pts[s > 5.0]
        exact_airway_after = point_triangle_distances(after, airway_tris).min()
        assert exact_airway_after - RADIUS_NEEDLE_MM >= CLEARANCE_MM
        assert names["airways"].min_clearance_after_exemption_mm >= CLEARANCE_MM


def test_start_too_close_to_the_vessel_label_is_refused(anatomy: Anatomy) -> None:
    # 0.4 mm below the ring where the vessel label begins: within the needle radius of it
    z = SPLIT_Z_MM - 0.4
    entry = np.array([[4.8, 0.0, z]])
    assert point_triangle_distances(entry, TRIS[ATTRS == VESSEL])[0] < RADIUS_NEEDLE_MM
    fixed = {"max_angle_deg": 0.0}
    with pytest.raises(InvalidProblemError) as exc:
        run_anytime(_problem(z, (30.0, 0.0, z), entry_structure="airways", **fixed), anatomy)
    assert "insertion point" in exc.value.message and "vessels" in exc.value.message
    # naming the whole surface exempts the vessel label too: planned, and unsafe
    out = run_anytime(_problem(z, (30.0, 0.0, z), entry_structure="tree", **fixed), anatomy)
    assert out.status == "succeeded"
    names = {c.structure: c for c in out.solutions[-1].clearance_per_structure}
    assert names["vessels"].min_clearance_mm < 0.0


def test_start_inside_the_union_without_an_entry_label_is_refused(anatomy: Anatomy) -> None:
    with pytest.raises(InvalidProblemError) as exc:
        run_anytime(_problem(44.0, (30.0, 0.0, 56.0)), anatomy)
    assert "insertion point" in exc.value.message


def test_target_inside_the_vessel_label_is_refused(anatomy: Anatomy) -> None:
    problem = _problem(44.0, (0.0, 0.0, 65.0), entry_structure="airways")
    with pytest.raises(InvalidProblemError) as exc:
        run_anytime(problem, anatomy)
    assert "target" in exc.value.message and "vessels" in exc.value.message


def _polyline(*corners: tuple[float, float, float]) -> np.ndarray:
    out = [np.array(corners[0], dtype=float)]
    for a, b in itertools.pairwise(np.array(corners, dtype=float)):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / 0.25)))
        out += [a + (b - a) * t for t in np.linspace(0, 1, n + 1)[1:]]
    return np.array(out)


@pytest.mark.parametrize(("top_z_mm", "ok"), [(48.0, True), (52.0, False)])
def test_within_the_exemption_the_needle_stays_in_the_entry_labels_lumen(
    anatomy: Anatomy, top_z_mm: float, ok: bool
) -> None:
    # up the airway lumen, back, out through the airway wall, away: always more than the
    # clearance from every vessel triangle (unsigned); up to z = 52 it is nearer the vessel
    # label's wall than the airway's, i.e. in the vessel's lumen
    path = _polyline((0, 0, 46), (0, 0, top_z_mm), (0, 0, 46), (20, 0, 46))
    exact = point_triangle_distances(path, TRIS[ATTRS == VESSEL]) - RADIUS_NEEDLE_MM
    assert exact.min() > CLEARANCE_MM + 1.0
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    exemption = float(s[np.argmax(path[:, 0] >= 7.5)])  # 2.5 mm out of the wall
    cert = Certifier(anatomy).certify(
        path, needle_outer_diameter_mm=2 * RADIUS_NEEDLE_MM, required_clearance_mm=CLEARANCE_MM,
        entry_structure="airways", exemption_length_mm=exemption,
    )  # fmt: skip
    assert cert.ok is ok, cert.reasons
    if not ok:
        assert any("vessels" in r for r in cert.reasons)
        vessels = next(c for c in cert.clearances if c.name == "vessels")
        assert vessels.min_clearance_mm >= CLEARANCE_MM  # the distance rule alone passes


def test_cli_scene_splits_a_labelled_mesh_and_refuses_a_missing_name(tmp_path: Path) -> None:
    from services.cli.plan import InputError, load_scene

    (tmp_path / "tree.stl").write_bytes(binary_stl(TRIS, ATTRS))
    doc = _problem(44.0, (30.0, 0.0, 56.0), entry_structure="airways").model_dump(mode="json")
    doc["meshes"] = [
        {"path": "tree.stl", "structure": "tree", "label_names": {"1": "vessels", "2": "airways"}}
    ]
    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps(doc))
    problem, anatomy, _ = load_scene(
        scene, time_limit_s=None, objective=None, parameter_set=None, seed=None
    )
    assert {p.name for p in anatomy.parts()} == {"vessels", "airways"}
    assert problem.insertion.entry_structure == "airways"
    doc["meshes"][0]["label_names"] = {"1": "vessels"}
    scene.write_text(json.dumps(doc))
    with pytest.raises(InputError, match=r"label\(s\) \[2\]"):
        load_scene(scene, time_limit_s=None, objective=None, parameter_set=None, seed=None)
