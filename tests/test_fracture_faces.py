"""Fracture keeps each face's look: on every sample and shared asset, every fragment face's
authored normal agrees with its winding, closed fragments are wound outward, and the UVs and
normals of exterior faces are those of the source triangle the face lies on (issue 14: walls,
windows and door frames had 18,237 inward-facing, UV-mirrored faces). The source triangle is
found by geometry (tests/fragment_faces.py), independently of the fracture's bookkeeping.

Cheap for a 2-core CI: a few sites per part through ``fracture_part`` (the worker code the
processor runs), plus one real ``apply`` of a building whose walls have windows."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

import ruinkit  # noqa: F401  (registers the schema)
from pxr import Usd, UsdGeom
from ruinkit import apply
from ruinkit.validation import check_geometry
from ruinkit_fracture import FractureProcessor
from ruinkit_fracture.core import PartTask, fracture_part
from ruinkit_fracture.processor import _corner_normals, _corner_uv

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fragment_faces import FaceReport, Source, check_fragment, check_ruin  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
# ../shared beside the repository (RUINKIT_SHARED overrides it, e.g. from a git worktree)
SHARED = Path(os.environ.get("RUINKIT_SHARED", REPO.parent / "shared"))
KENNEY = SHARED / "assets" / "kenney-city-builder"
QUATERNIUS = SHARED / "assets" / "quaternius-buildings"
BENCH = SHARED / "bench" / "buildings"

TOWN = sorted((REPO / "samples" / "town" / "buildings").glob("building_*.usda"))
ASSETS = ([pytest.param(p, id=f"town-{p.stem}") for p in TOWN]
          + [pytest.param(REPO / "samples" / "kenney" / "kenney.usda", id="kenney-sample")]
          + [pytest.param(p, id=f"kenney-{p.stem}") for p in sorted(KENNEY.glob("building-*.glb"))]
          + [pytest.param(p, id=f"quaternius-{p.stem}") for p in sorted(QUATERNIUS.glob("*.obj"))]
          + [pytest.param(p, id=f"bench-{p.stem}") for p in sorted(BENCH.glob("*.obj"))])


def _obj_stage(path: Path, dst: Path) -> Path:
    """An OBJ (+ UVs and normals where it has them) as one USD Mesh per object and material."""
    import trimesh

    scene = trimesh.load(path, force="scene", process=False, maintain_order=True)
    stage = Usd.Stage.CreateNew(str(dst))
    UsdGeom.SetStageUpAxis(stage, "Y")
    root = UsdGeom.Xform.Define(stage, "/Asset").GetPrim()
    stage.SetDefaultPrim(root)
    for k, (name, geom) in enumerate(sorted(scene.geometry.items())):
        m = UsdGeom.Mesh.Define(stage, f"/Asset/part_{k}")
        m.CreatePointsAttr(np.asarray(geom.vertices, np.float32))
        m.CreateFaceVertexCountsAttr(np.full(len(geom.faces), 3, np.int32))
        m.CreateFaceVertexIndicesAttr(np.asarray(geom.faces, np.int32).ravel())
        uv = getattr(geom.visual, "uv", None)
        if uv is not None and len(uv) == len(geom.vertices):
            pv = UsdGeom.PrimvarsAPI(m).CreatePrimvar("st", ruinkit_texcoord(), UsdGeom.Tokens.vertex)
            pv.Set(np.asarray(uv, np.float32))
        if "vertex_normals" in geom._cache or path.read_text().count("\nvn ") > 0:
            m.CreateNormalsAttr(np.asarray(geom.vertex_normals, np.float32))
            m.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    stage.Save()
    return dst


def ruinkit_texcoord():
    from pxr import Sdf

    return Sdf.ValueTypeNames.TexCoord2fArray


def _stage_of(asset: Path, tmp_path: Path) -> Usd.Stage:
    if not asset.exists():
        pytest.skip(f"{asset} not available")
    if asset.suffix == ".glb":
        from ruinkit.mesh_import import write_usd_from_gltf

        write_usd_from_gltf(asset, tmp_path / "asset.usda")
        return Usd.Stage.Open(str(tmp_path / "asset.usda"))
    if asset.suffix == ".obj":
        return Usd.Stage.Open(str(_obj_stage(asset, tmp_path / "asset.usda")))
    return Usd.Stage.Open(str(asset))


def _part_task(prim: Usd.Prim, sites: int) -> tuple[PartTask, Source]:
    mesh = UsdGeom.Mesh(prim)
    pts = np.asarray(mesh.GetPointsAttr().Get(), np.float64).reshape(-1, 3)
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(), np.int64)
    idx = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), np.int64)
    _, uv = _corner_uv(prim, counts, idx)
    nrm = _corner_normals(mesh, counts, idx)
    left = mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded
    size = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
    task = PartTask(
        path=str(prim.GetPath()), points=pts, face_counts=counts, face_indices=idx, corner_uv=uv,
        corner_normals=nrm, left_handed=left, method="auto", sites=sites, site_points=None,
        fragment_size=size, density_volume=0.0, density_area=0.0, thickness=0.02 * size, shrink=0.02,
        min_fragment_size=0.0, impact_point=None, impact_radius=0.0, max_fragments=sites, unit_m=1.0,
        seed=11)
    return task, Source(pts, counts, idx, uv, nrm, left)


@pytest.mark.parametrize("asset", ASSETS)
def test_fragment_faces_keep_their_source_normals_and_uvs(asset, tmp_path):
    stage = _stage_of(asset, tmp_path)
    total, methods = FaceReport(), set()
    parts = [p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]
    assert parts
    for prim in parts:
        task, src = _part_task(prim, sites=4)
        for k, f in enumerate(fracture_part(task).fragments):
            methods.add(f.method)
            total.add(check_fragment(f.points, f.face_counts, f.face_indices, f.normals, f.st, f.interior, src,
                                     f"{prim.GetPath()}#{k}"))
    assert total.fragments >= len(parts) // 2
    assert total.bad_normal_faces == 0 and total.bad_uv_faces == 0 and total.inside_out == 0, \
        f"{total}; e.g. {total.examples}"


def test_authored_walls_with_windows_face_outward_with_their_own_uvs(tmp_path):
    """The processor's output, as written: a town building whose walls have window openings."""
    scene = REPO / "samples" / "town" / "buildings" / "building_08.usdc"
    out = tmp_path / "ruin.usda"
    apply(scene, out, only=["fracture"], settings={"fracture": {"fragmentSize": 2.0}},
          processors={"fracture": FractureProcessor})
    ruin, base = Usd.Stage.Open(str(out)), Usd.Stage.Open(str(scene))
    report = check_ruin(ruin, base)
    assert report.fragments > 20
    methods = {p.GetAttribute("ruin:fragment:method").Get() for p in ruin.Traverse() if p.HasAPI("RuinFragmentAPI")}
    assert "volume" in methods
    assert report.bad_normal_faces == 0 and report.bad_uv_faces == 0 and report.inside_out == 0, str(report)
    bad = [f for f in check_geometry(ruin) if f.validator.endswith(("NormalsWinding", "InsideOut", "Extent", "UVs"))]
    assert not bad, bad[:5]
