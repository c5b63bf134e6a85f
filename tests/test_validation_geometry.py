"""``ruinkit validate``'s geometry checks (ruinkit/validation.py): what NVIDIA's asset validator
reports on meshes and extents, without that package, on real stages."""

from __future__ import annotations

import numpy as np
import pytest

import ruinkit  # noqa: F401
from pxr import Sdf, Usd, UsdGeom, Vt
from ruinkit.cli import main
from ruinkit.validation import check_geometry, mesh_faces, validate_stage

BOX = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
FACES = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [2, 3, 7, 6], [1, 2, 6, 5], [0, 4, 7, 3]]  # outward
OUT = np.array([[0, 0, -1], [0, 0, 1], [0, -1, 0], [0, 1, 0], [1, 0, 0], [-1, 0, 0]], float)


def _box(stage, path="/World/Box", faces=FACES, normals=OUT, st=None, extent=True):
    m = UsdGeom.Mesh.Define(stage, path)
    m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(BOX.astype(np.float32)))
    m.CreateFaceVertexCountsAttr([len(f) for f in faces])
    m.CreateFaceVertexIndicesAttr([i for f in faces for i in f])
    if normals is not None:
        m.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(normals, np.float32)))
        m.SetNormalsInterpolation(UsdGeom.Tokens.uniform)
    if st is not None:
        UsdGeom.PrimvarsAPI(m).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                             UsdGeom.Tokens.faceVarying).Set(st)
    if extent:
        m.CreateExtentAttr(UsdGeom.Boundable.ComputeExtentFromPlugins(m, Usd.TimeCode.Default()))
    return m


def _stage():
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.Xform.Define(stage, "/World")
    return stage


def _rules(stage):
    return {(f.severity, f.validator.rsplit(":", 1)[-1]) for f in check_geometry(stage)}


def test_a_clean_closed_box_has_no_findings():
    stage = _stage()
    _box(stage, st=Vt.Vec2fArray([(0.5, 0.5)] * 24))
    assert check_geometry(stage) == []


def test_normals_against_the_winding_are_an_error():
    stage = _stage()
    _box(stage, normals=-OUT)
    assert ("error", "NormalsWinding") in _rules(stage)
    mf = mesh_faces(BOX, [4] * 6, [i for f in FACES for i in f], -OUT, "uniform")
    assert (mf.normal_dot < 0).all() and mf.volume == pytest.approx(1.0)


def test_a_few_faces_against_their_winding_are_a_warning_with_a_count():
    stage = _stage()
    n = OUT.copy()
    n[0] *= -1
    _box(stage, normals=n)
    found = [f for f in check_geometry(stage) if f.validator.endswith("NormalsWinding")]
    assert [f.severity for f in found] == ["warning"] and "1 of 6 faces" in found[0].message


def test_a_closed_solid_wound_inside_out_is_an_error():
    stage = _stage()
    _box(stage, faces=[f[::-1] for f in FACES], normals=-OUT)  # normals agree with the (inward) winding
    rules = _rules(stage)
    assert ("error", "InsideOut") in rules and not any(r == "NormalsWinding" for _, r in rules)


def test_extent_that_does_not_match_the_points():
    stage = _stage()
    m = _box(stage)
    m.GetExtentAttr().Set(Vt.Vec3fArray([(0, 0, 0), (2, 1, 1)]))
    assert ("error", "Extent") in _rules(stage)
    stage2 = _stage()
    m = _box(stage2)  # right at the default time, wrong where the points move
    m.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy((BOX * 2).astype(np.float32)), 10.0)
    found = [f for f in check_geometry(stage2) if f.validator.endswith("Extent")]
    assert len(found) == 1 and "at time 10" in found[0].message


def test_degenerate_faces_and_bad_uvs():
    stage = _stage()
    faces = FACES + [[0, 1, 1]]
    _box(stage, faces=faces, normals=np.vstack([OUT, [[0, 0, 1]]]),
         st=Vt.Vec2fArray([(0.0, 0.0)] * 26 + [(float("nan"), 0.0)]))
    rules = _rules(stage)
    assert ("warning", "ZeroAreaFaces") in rules and ("error", "UVs") in rules
    stage2 = _stage()
    _box(stage2, st=Vt.Vec2fArray([(0.0, 0.0)] * 5))  # 5 faceVarying values for 24 corners
    assert ("error", "UVs") in _rules(stage2)
    stage3 = _stage()
    _box(stage3, st=Vt.Vec2fArray([(2e5, 0.0)] * 24))
    assert ("warning", "UVs") in _rules(stage3)


def test_validate_cli_reports_geometry(tmp_path, capsys):
    stage = Usd.Stage.CreateNew(str(tmp_path / "flipped.usda"))
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/World").GetPrim())
    UsdGeom.SetStageUpAxis(stage, "Z")
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    _box(stage, normals=-OUT)
    stage.Save()
    assert main(["validate", str(tmp_path / "flipped.usda")]) == 1
    out = capsys.readouterr().out
    assert "ruinkit:geometry:NormalsWinding" in out and "/World/Box" in out
    errors = [f for f in validate_stage(Usd.Stage.Open(str(tmp_path / "flipped.usda"))) if f.severity == "error"]
    assert [f.validator for f in errors] == ["ruinkit:geometry:NormalsWinding"]
