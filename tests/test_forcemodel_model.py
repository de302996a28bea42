"""FrictionModel, presets, SegmentPath validation and the wire schemas."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from schemas.forcemodel import ForceEvaluationOut, FrictionParameters, PathIn
from services.forcemodel import kernels
from services.forcemodel.evaluate import evaluate
from services.forcemodel.model import FrictionModel
from services.forcemodel.path import SegmentPath
from services.forcemodel.presets import PRESETS, get_preset


def test_presets_reproduce_table_1() -> None:
    table = {
        # F_p,rot, F_p,norot, mu_rot, mu_norot, mu_rot f_c, mu_norot f_c, f_shear
        "force-single": (122.0, 122.0, 0.0371, 0.0371, 9.48, 9.48, 13.2),
        "force-double": (123.5, 123.5, 0.000258, 0.000276, 9.27, 9.98, 13.1),
        "shear-single": (438.5, 438.5, 0.287, 0.287, 4.99, 4.99, 17.6),
        "shear-double": (82.8, 171.4, 0.232, 0.248, 11.07, 11.83, 17.6),
    }
    assert set(PRESETS) == set(table)
    for name, (fpr, fpn, mur, mun, mufr, mufn, fsh) in table.items():
        m = get_preset(name)
        assert m.kind == name.split("-")[1]
        assert (m.pierce_force_rot_mN, m.pierce_force_norot_mN) == (fpr, fpn)
        assert (m.mu_rot, m.mu_norot) == (mur, mun)
        assert m.mu_rot * m.f_c_rot_mN_per_mm == pytest.approx(mufr, rel=1e-14)
        assert m.mu_norot * m.f_c_norot_mN_per_mm == pytest.approx(mufn, rel=1e-14)
        assert m.shear_force_mN_per_mm == fsh
        assert m.kappa_max_per_mm == 0.02
    assert get_preset("Shear_Double") is PRESETS["shear-double"]
    with pytest.raises(ValueError, match="unknown parameter set 'nope'"):
        get_preset("nope")


def test_kernel_params_layout() -> None:
    m = get_preset("shear-double")
    p = m.kernel_params()
    assert p.dtype == np.float64 and p.shape == (8,)
    assert p[kernels.P_FP_ROT] == 82.8 and p[kernels.P_FP_NOROT] == 171.4
    assert p[kernels.P_MU_ROT] == 0.232 and p[kernels.P_MU_NOROT] == 0.248
    assert p[kernels.P_FC_ROT] == m.f_c_rot_mN_per_mm
    assert p[kernels.P_FC_NOROT] == m.f_c_norot_mN_per_mm
    assert p[kernels.P_KAPPA_MAX] == 0.02 and p[kernels.P_IS_DOUBLE] == 1.0
    s = get_preset("force-single").kernel_params()
    assert s[kernels.P_IS_DOUBLE] == 0.0
    assert np.array_equal(s[0:3], s[3:6])
    p[0] = -1.0  # a fresh copy each call: callers cannot corrupt the model
    assert m.kernel_params()[0] == 82.8


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("pierce_force_rot_mN", 0.0, "must be > 0"),
        ("pierce_force_norot_mN", -1.0, "must be > 0"),
        ("mu_rot", -0.1, "must be >= 0"),
        ("mu_norot", math.nan, "finite"),
        ("f_c_rot_mN_per_mm", math.inf, "finite"),
        ("f_c_norot_mN_per_mm", -2.0, "must be >= 0"),
        ("kappa_max_per_mm", 0.0, "must be > 0"),
        ("shear_force_mN_per_mm", -3.0, "must be > 0"),
    ],
)
def test_model_validation(field: str, value: float, message: str) -> None:
    good = dict(
        kind="double",
        pierce_force_rot_mN=80.0,
        pierce_force_norot_mN=170.0,
        mu_rot=0.2,
        mu_norot=0.25,
        f_c_rot_mN_per_mm=40.0,
        f_c_norot_mN_per_mm=45.0,
    )
    FrictionModel(**good)  # type: ignore[arg-type]
    bad = {**good, field: value}
    with pytest.raises(ValueError, match=f"{field} {message}|{field} must be {message}"):
        FrictionModel(**bad)  # type: ignore[arg-type]


def test_single_model_needs_equal_slots() -> None:
    with pytest.raises(ValueError, match="single-parameter"):
        FrictionModel("single", 1.0, 2.0, 0.1, 0.1, 1.0, 1.0)
    with pytest.raises(ValueError, match="kind"):
        FrictionModel("triple", 1.0, 1.0, 0.1, 0.1, 1.0, 1.0)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(length_mm=[], curvature_per_mm=[]), "at least one segment"),
        (dict(length_mm=[1.0, 0.0], curvature_per_mm=[0.0, 0.0]), r"length_mm\[1\] must be > 0"),
        (dict(length_mm=[1.0], curvature_per_mm=[-0.01]), r"curvature_per_mm\[0\] must be >= 0"),
        (dict(length_mm=[math.nan], curvature_per_mm=[0.0]), "finite"),
        (dict(length_mm=[1.0], curvature_per_mm=[math.inf]), "finite"),
        (dict(length_mm=[1.0, 2.0], curvature_per_mm=[0.0]), "one per segment"),
        (dict(length_mm=[1.0], curvature_per_mm=[0.0], mu=[-1.0]), r"mu\[0\] must be >= 0"),
        (dict(length_mm=[1.0], curvature_per_mm=[0.0], spinning=[2]), "booleans"),
    ],
)
def test_segment_path_validation(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        SegmentPath(**kwargs)  # type: ignore[arg-type]


def test_truncated_and_arrays_are_read_only() -> None:
    lengths = np.array([10.0, 20.0, 30.0])
    path = SegmentPath(length_mm=lengths, curvature_per_mm=[0.0, 0.01, 0.02], spinning=[1, 0, 1])
    lengths[0] = 99.0  # the path holds its own copy
    assert path.length_mm[0] == 10.0
    with pytest.raises(ValueError):
        path.length_mm[0] = 5.0
    cut = path.truncated(25.0)
    assert cut.length_mm.tolist() == [10.0, 15.0]
    assert cut.curvature_per_mm.tolist() == [0.0, 0.01]
    assert cut.spinning is not None and cut.spinning.tolist() == [True, False]
    assert path.truncated(30.0).length_mm.tolist() == [10.0, 20.0]
    assert path.truncated(60.0) == path
    with pytest.raises(ValueError, match="exceeds"):
        path.truncated(60.1)
    assert path.total_length_mm == 60.0
    assert path.reversed().curvature_per_mm.tolist() == [0.02, 0.01, 0.0]


def test_wire_path_round_trip_and_errors() -> None:
    doc = {
        "segments": [
            {"length_mm": 10.0, "curvature_per_mm": 0.0, "spinning": True},
            {"length_mm": 5.0, "curvature_per_mm": 0.02, "spinning": False},
        ]
    }
    p = PathIn.model_validate(doc)
    dom = p.to_domain()
    assert dom.spinning is not None and dom.spinning.tolist() == [True, False]
    assert PathIn.from_domain(dom) == p
    bad_cases = [
        ({"segments": []}, "at least 1"),
        ({"segments": [{"length_mm": 1.0}]}, "curvature_per_mm"),
        ({"segments": [{"length_mm": -1.0, "curvature_per_mm": 0.0}]}, "greater than 0"),
        ({"segments": [{"length_mm": 1.0, "curvature_per_mm": -0.1}]}, "greater than or equal"),
        ({"segments": [{"length_mm": float("nan"), "curvature_per_mm": 0.0}]}, "finite"),
        ({"segments": [{"length_mm": 1.0, "curvature_per_mm": 0.0, "x": 1}]}, "Extra inputs"),
        ({"segments": [{"length_mm": 1.0, "curvature_per_mm": 0.0, "spinning": "yes"}]}, "bool"),
        (
            {
                "segments": [
                    {"length_mm": 1.0, "curvature_per_mm": 0.0, "mu": 0.1},
                    {"length_mm": 1.0, "curvature_per_mm": 0.0},
                ]
            },
            "every segment or for none",
        ),
    ]
    for doc_bad, message in bad_cases:
        with pytest.raises(ValidationError, match=message):
            PathIn.model_validate(doc_bad)


def test_wire_parameters_round_trip_and_validation() -> None:
    for model in PRESETS.values():
        wire = FrictionParameters.from_model(model)
        assert wire.to_model() == model
        assert FrictionParameters.model_validate_json(wire.model_dump_json()).to_model() == model
    with pytest.raises(ValidationError, match="single-parameter"):
        FrictionParameters(
            kind="single",
            pierce_force_rot_mN=1.0,
            pierce_force_norot_mN=2.0,
            mu_rot=0.1,
            mu_norot=0.1,
            f_c_rot_mN_per_mm=1.0,
            f_c_norot_mN_per_mm=1.0,
        )
    with pytest.raises(ValidationError):
        FrictionParameters.model_validate(
            {**FrictionParameters.from_model(PRESETS["force-single"]).model_dump(), "mu_rot": -1}
        )


def test_evaluation_out_carries_chains_with_nulls() -> None:
    model = get_preset("shear-double")
    path = SegmentPath(length_mm=[10.0, 10.0], curvature_per_mm=[0.0, 0.02])
    out = ForceEvaluationOut.from_evaluation(evaluate(path, model, samples_per_mm=1.0), model)
    data = out.model_dump(mode="json")
    assert data["profile"]["n_rot_mN"][-1] is None  # rot chain not started on the arc
    assert data["profile"]["n_norot_mN"][-1] == 171.4
    assert len(data["profile"]["s_mm"]) == len(data["profile"]["n_mN"]) == 2 * (10 + 1)
    assert data["parameters"]["kind"] == "double"
