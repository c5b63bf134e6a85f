"""Where moss grows, measured on real scenes at year 50: the sample town, the Kenney street
(real CC0 glTF assets) and a farm street of Quaternius buildings (real CC0 OBJ assets, open,
split by material). See ruinkit_moss.metrics for what each figure means; the issue's
thresholds: up-facing >= 2x sunlit vertical, glass 0, the bottom metre >= 1.5x the wall mean,
std-dev within a facade >= 0.15, base colour dominant (< 0.5) on >= 40 % of the wall area.

Also: the thesis formula as a parameter setting, through the pipeline, and the preview and
the GLB export showing the same coverage the mask gives.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

import ruinkit
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, Vt
from ruinkit.preview import moss_mask
from ruinkit_moss import MossProcessor
from ruinkit_moss.metrics import figures
from test_moss_scenes import write_wall_scene

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("RUINKIT_SHARED", REPO.parent / "shared")) / "assets"  # ../shared beside the repo
QUATERNIUS = SHARED / "quaternius-buildings"
PROCS = {"moss": MossProcessor}


def _moss(scene: Path, out: Path, **settings) -> Usd.Stage:
    ruinkit.apply(scene, out, processors=PROCS, settings={"moss": {"bake": False, **settings}})
    return Usd.Stage.Open(str(out))


def _at_year(stage: Usd.Stage, year: float):
    return figures(stage, year, stage.GetEndTimeCode() * year / 50.0)


def write_quaternius_street(path: Path, names=("Farm_Barn", "Farm_BigBarn", "Farm_Silo_House", "Farm_SmallBarn"),
                            scale: float = 4.0) -> Path:
    """Quaternius buildings as an artist drops them in: Y up, one Mesh per OBJ object and
    material (open, non-manifold), UsdPreviewSurface colours from the MTL (its ``d 0`` ignored,
    as viewers do), scaled to street size and set along a road, and a ground plane."""
    path.parent.mkdir(parents=True, exist_ok=True)
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, "Y")
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    world = UsdGeom.Xform.Define(stage, "/Farm").GetPrim()
    stage.SetDefaultPrim(world)
    g = UsdGeom.Mesh.Define(stage, "/Farm/Ground")
    g.CreatePointsAttr([(-40, 0, -20), (40, 0, -20), (40, 0, 20), (-40, 0, 20)])
    g.CreateFaceVertexCountsAttr([4])
    g.CreateFaceVertexIndicesAttr([0, 3, 2, 1])
    looks: dict[str, UsdShade.Material] = {}
    for k, name in enumerate(names):
        kd, current = {}, None
        for line in (QUATERNIUS / f"{name}.mtl").read_text().splitlines():
            if line.startswith("newmtl "):
                current = line.split()[1]
            elif line.startswith("Kd ") and current:
                kd[current] = tuple(float(x) for x in line.split()[1:4])
        verts, groups, obj, mat = [], {}, "body", "default"
        for line in (QUATERNIUS / f"{name}.obj").read_text().splitlines():
            if line.startswith("v "):
                verts.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("o "):
                obj = line.split()[1]
            elif line.startswith("usemtl "):
                mat = line.split()[1]
            elif line.startswith("f "):
                groups.setdefault((obj, mat), []).append([int(t.split("/")[0]) - 1 for t in line.split()[1:]])
        verts = np.asarray(verts) * scale
        bx = UsdGeom.Xform.Define(stage, f"/Farm/Building_{name}")
        bx.AddTranslateOp().Set(Gf.Vec3d(-27.0 + 18.0 * k, 0.0, -8.0 if k % 2 else 8.0))
        bx.AddRotateYOp().Set(0.0 if k % 2 else 180.0)
        for j, ((o, m), faces) in enumerate(sorted(groups.items())):
            used = np.unique(np.concatenate([np.asarray(f) for f in faces]))
            remap = np.full(len(verts), -1)
            remap[used] = np.arange(len(used))
            mesh = UsdGeom.Mesh.Define(stage, f"/Farm/Building_{name}/{o}_{m}_{j}")
            mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(verts[used].astype(np.float32)))
            mesh.CreateFaceVertexCountsAttr([len(f) for f in faces])
            mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(remap[np.concatenate(faces)].astype(np.int32)))
            if m not in looks:
                look = UsdShade.Material.Define(stage, f"/Farm/Looks/{m}")
                shader = UsdShade.Shader.Define(stage, f"/Farm/Looks/{m}/Surface")
                shader.CreateIdAttr("UsdPreviewSurface")
                shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*kd.get(m, (0.6, 0.6, 0.6))))
                look.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
                looks[m] = look
            UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(looks[m])
    stage.GetRootLayer().Save()
    return path


def _check_must_shows(f, glass_expected: bool):
    assert f.facades >= 4
    assert f.up_over_sunlit >= 2.0, f.lines()
    assert f.bottom_over_walls >= 1.5, f.lines()
    assert f.facade_std >= 0.15, f.lines()
    assert f.bare_walls >= 0.40, f.lines()
    assert f.glass == 0.0
    if glass_expected:
        assert f.glass_faces > 0


@pytest.fixture(scope="module")
def town(tmp_path_factory):
    out = tmp_path_factory.mktemp("moss_town") / "town.ruin.usda"
    return _moss(REPO / "samples" / "town" / "town.usda", out)


@pytest.mark.slow
def test_sample_town_at_year_50(town):
    _check_must_shows(_at_year(town, 50), glass_expected=True)


@pytest.mark.slow
def test_sample_town_greens_over_the_years(town):
    walls = [_at_year(town, y).walls for y in (10, 25, 50)]
    assert 0 < walls[0] < walls[1] < walls[2]


@pytest.mark.slow
def test_kenney_street_at_year_50(tmp_path):
    stage = _moss(REPO / "samples" / "kenney" / "kenney.usda", tmp_path / "k" / "kenney.ruin.usda")
    _check_must_shows(_at_year(stage, 50), glass_expected=False)


@pytest.mark.slow
@pytest.mark.skipif(not QUATERNIUS.is_dir(), reason="../shared/assets/quaternius-buildings is not here")
def test_quaternius_farm_street_at_year_50(tmp_path):
    scene = write_quaternius_street(tmp_path / "s" / "farm.usda")
    stage = _moss(scene, tmp_path / "o" / "farm.ruin.usda")
    _check_must_shows(_at_year(stage, 50), glass_expected=False)


def test_no_moss_on_glass_and_nothing_written_on_a_pane(tmp_path):
    """A window pane (a mesh bound to a glass material) gets no mask and keeps its material;
    glass faces of a mixed mesh (a subset) get rate 0."""
    scene = write_wall_scene(tmp_path / "s" / "w.usda", textured=False)
    stage = Usd.Stage.Open(str(scene))
    glass = UsdShade.Material.Define(stage, "/World/Looks/Glass")
    pane = UsdGeom.Mesh.Define(stage, "/World/House/Pane")
    pane.CreatePointsAttr([(1, -0.01, 1), (2, -0.01, 1), (2, -0.01, 2), (1, -0.01, 2)])
    pane.CreateFaceVertexCountsAttr([4])
    pane.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    UsdShade.MaterialBindingAPI.Apply(pane.GetPrim()).Bind(glass)
    wall = UsdGeom.Mesh(stage.GetPrimAtPath("/World/House/Wall_Front"))
    sub = UsdGeom.Subset.CreateGeomSubset(wall, "window", UsdGeom.Tokens.face, [0, 1, 2],
                                          UsdShade.Tokens.materialBind)
    UsdShade.MaterialBindingAPI.Apply(sub.GetPrim()).Bind(glass)
    stage.Save()
    ruin = _moss(scene, tmp_path / "o" / "w.ruin.usda")
    p = ruin.GetPrimAtPath("/World/House/Pane")
    assert not p.GetAttribute(moss_mask.START)
    assert UsdShade.MaterialBindingAPI(p).ComputeBoundMaterial()[0].GetPath() == "/World/Looks/Glass"
    w = ruin.GetPrimAtPath("/World/House/Wall_Front")
    cov = moss_mask.prim_coverage(w, ruin.GetEndTimeCode())
    assert (cov[:12] == 0).all() and cov[12:].max() > 0  # faces 0-2: the first 12 corners
    bound = UsdShade.MaterialBindingAPI(ruin.GetPrimAtPath("/World/House/Wall_Front/window"))
    assert bound.ComputeBoundMaterial()[0].GetPath() == "/World/Looks/Glass"


def test_thesis_formula_is_a_parameter_setting(tmp_path):
    """height weight 1, every other cue off, no patches or drips, T = 1 year: the mask gives
    f = s * t * (1 - h_norm), and the preview colours c = c_base + (c_moss - c_base) * f."""
    from ruinkit.preview.scene_data import SceneReader

    scene = write_wall_scene(tmp_path / "s" / "w.usda", textured=False, ledge=False)
    s = 0.02
    stage = _moss(scene, tmp_path / "o" / "w.ruin.usda", strength=s, fullYears=1.0, heightWeight=1.0,
                  upWeight=0.0, downWeight=0.0, occlusion=False, groundWeight=0.0, vegetationWeight=0.0,
                  sunWeight=0.0, dripWeight=0.0, patchiness=0.0, colonisationYears=0.0)
    wall = stage.GetPrimAtPath("/World/House/Wall_Front")
    mesh = UsdGeom.Mesh(wall)
    z = np.asarray(mesh.GetPointsAttr().Get())[np.asarray(mesh.GetFaceVertexIndicesAttr().Get())][:, 2]
    h = (z - z.min()) / (z.max() - z.min())  # the wall is the whole building here
    mat = UsdShade.MaterialBindingAPI(wall).ComputeBoundMaterial()[0]
    base = np.asarray(mat.GetInput("baseColor").Get())
    moss = np.asarray(mat.GetInput("mossColor").Get())
    reader = SceneReader(stage)
    for year in (10.0, 25.0, 50.0):
        tc = stage.GetEndTimeCode() * year / 50.0
        f = moss_mask.prim_coverage(wall, tc)
        np.testing.assert_allclose(f, np.clip(s * year * (1 - h), 0, 1), atol=1e-5)
        piece = next(m for m in reader.read(tc).meshes if m.path == "/World/House/Wall_Front")
        tri_f = piece.corner_moss  # (t, 3) per triangle corner, from the same mask
        want = base[None, None, :] + (moss - base)[None, None, :] * tri_f[..., None]
        np.testing.assert_allclose(piece.shaded_colors(), want, atol=1e-5)
        assert abs(float(tri_f.max()) - float(f.max())) < 1e-6 and float(f.max()) > 0


def test_preview_and_glb_export_show_the_mask(tmp_path):
    """The preview's per-corner moss and the GLB's colours follow the mask at the year."""
    import trimesh

    from ruinkit.preview.export import export
    from ruinkit.preview.scene_data import SceneReader

    scene = write_wall_scene(tmp_path / "s" / "w.usda", textured=False, ledge=False)
    out = tmp_path / "o" / "w.ruin.usda"
    stage = _moss(scene, out)
    wall = stage.GetPrimAtPath("/World/House/Wall_Front")
    tc = stage.GetEndTimeCode()
    f = moss_mask.prim_coverage(wall, tc)
    piece = next(m for m in SceneReader(stage).read(tc).meshes if m.path == "/World/House/Wall_Front")
    assert piece.corner_moss is not None
    # the preview's triangle corners carry exactly the mask's corner values
    assert set(np.unique(piece.corner_moss.round(5))) <= set(np.unique(f.round(5)))
    assert abs(float(piece.corner_moss.mean()) - float(f.mean())) < 0.05
    glb = tmp_path / "x" / "w.glb"
    export(out, glb, year=50.0)
    scene_glb = trimesh.load(glb)
    node = next(g for name, g in scene_glb.geometry.items() if "Wall_Front" in name)
    got = np.asarray(node.visual.vertex_colors)[:, :3] / 255.0
    base = np.asarray(piece.shaded_colors()).reshape(-1, 3)
    assert np.abs(got.mean(axis=0) - base.mean(axis=0)).max() < 0.05  # the same mossy colours
    assert got.std(axis=0).max() > 0.02  # not one flat colour: the mask shows


def test_glb_export_carries_moss_over_textures(tmp_path):
    """A textured mossy wall keeps its texture in the GLB and gets the moss as COLOR_0, the
    factor glTF multiplies into the texture: 1 where bare, below 1 (towards moss) where mossy."""
    import trimesh

    from ruinkit.preview.export import export

    scene = write_wall_scene(tmp_path / "s" / "w.usda", textured=True, ledge=False)
    out = tmp_path / "o" / "w.ruin.usda"
    stage = _moss(scene, out)
    f = moss_mask.prim_coverage(stage.GetPrimAtPath("/World/House/Wall_Front"), stage.GetEndTimeCode())
    assert f.max() > 0.3 and f.min() < 0.05
    glb = tmp_path / "x" / "w.glb"
    export(out, glb, year=50.0)
    node = next(g for name, g in trimesh.load(glb).geometry.items() if "Wall_Front" in name)
    assert node.visual.kind == "texture"
    factor = np.asarray(node.visual.vertex_attributes["color"])[:, :3] / 255.0
    assert factor.max() > 0.99  # bare corners keep the texture as it is
    assert factor[:, 0].min() < 0.8  # mossy corners lose red: the moss is green


def test_figures_leave_out_point_instancer_prototypes(tmp_path):
    """Rubble heaps, ivy leaves and new plants are PointInstancers under a building; their
    prototypes (meshes at the building's origin, the heap stones reaching 1.2 m below its foot)
    are not drawn by themselves, and the figures must not count them as the building's walls
    (on the integrated demo ruin they put every foot under the ground: bottom metre 0.000)."""
    scene = write_wall_scene(tmp_path / "s" / "wall.usda", ledge=False, textured=False)
    stage = _moss(scene, tmp_path / "o" / "wall.ruin.usda")
    before = _at_year(stage, 50)
    assert before.walls > 0 and before.bottom > before.walls
    heaps = UsdGeom.PointInstancer.Define(stage, "/World/House/RuinRubble/Heaps")
    stone = UsdGeom.Mesh.Define(stage, "/World/House/RuinRubble/Heaps/Prototypes/Stone")
    corners = [(x, y, z) for z in (-1.2, 0.8) for y in (-1.0, 1.0) for x in (-1.0, 1.0)]
    stone.CreatePointsAttr(corners)
    stone.CreateFaceVertexCountsAttr([4] * 6)
    stone.CreateFaceVertexIndicesAttr([0, 2, 3, 1, 4, 5, 7, 6, 0, 1, 5, 4, 2, 6, 7, 3, 0, 4, 6, 2, 1, 3, 7, 5])
    heaps.CreatePrototypesRel().SetTargets([stone.GetPath()])
    heaps.CreatePositionsAttr([(2.0, -2.0, 0.0)])
    heaps.CreateProtoIndicesAttr([0])
    after = _at_year(stage, 50)
    assert after.bottom == pytest.approx(before.bottom)
    assert after.walls == pytest.approx(before.walls)
    assert after.bare_walls == pytest.approx(before.bare_walls)
