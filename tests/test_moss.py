"""The moss processor on small real stages: coverage, material, primvars, textures, bad input."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

import ruinkit
from pxr import Sdf, Usd, UsdGeom, UsdShade, Vt
from ruinkit.errors import RuinkitError
from ruinkit.preview import moss_mask
from ruinkit_moss import MossProcessor
from ruinkit_moss.coverage import CoverageModel, coverage_over_time, exposure_weight, height_fraction
from test_moss_scenes import box_faces, grid_wall, write_wall_scene

PROCS = {"moss": MossProcessor}
WALL = "/World/House/Wall_Front"


def run_moss(scene: Path, out: Path, **settings):
    return ruinkit.apply(scene, out, processors=PROCS, settings={"moss": settings} if settings else None)


def samples(stage, path, step_years: float = 5.0):
    """(time codes every ``step_years``, (k, corners) coverage as readers compute it)."""
    end = stage.GetEndTimeCode()
    times = list(np.linspace(0.0, end, int(round(50 / step_years)) + 1))
    prim = stage.GetPrimAtPath(path)
    return times, np.array([moss_mask.prim_coverage(prim, t) for t in times])


def corner_points(stage, path):
    """(corners, 3) the local point of each face corner of a mesh."""
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(path))
    return np.asarray(mesh.GetPointsAttr().Get())[np.asarray(mesh.GetFaceVertexIndicesAttr().Get())]


@pytest.fixture(scope="module")
def wall_run(tmp_path_factory):
    base = tmp_path_factory.mktemp("moss_wall")
    scene = write_wall_scene(base / "scene" / "wall.usda")
    out = base / "out" / "wall.ruin.usda"
    run_moss(scene, out)
    return scene, out


# ---------------------------------------------------------------- the model itself

def test_reference_formula_is_the_special_case():
    h = np.linspace(0, 3, 7)
    h01 = height_fraction(h, 0, 3)
    model = CoverageModel(full_years=10, height_weight=1, up_weight=0, down_weight=0, occlusion_weight=0,
                          ground_weight=0, vegetation_weight=0)
    w = exposure_weight(h01, np.zeros((7, 3)), np.array([0, 0, 1.0]), None, None, None, model)
    years = np.array([0.0, 2.0, 5.0])
    f = coverage_over_time(years, np.zeros(7), np.array([0.0]), w[None], 0.8, 10)
    expected = np.clip(0.8 * (years[:, None] / 10) * (1 - h01[None]), 0, 1)
    np.testing.assert_allclose(f, expected, atol=1e-6)


def test_coverage_clamped_and_monotone_through_phase_changes():
    rng = np.random.default_rng(3)
    n = 500
    weights = rng.uniform(0, 5, size=(3, n))
    start = rng.uniform(0, 30, size=n)
    start[:10] = np.inf  # never exposed
    years = np.linspace(0, 60, 61)
    f = coverage_over_time(years, start, np.array([0.0, 12.0, 31.5]), weights, 2.0, 20)
    assert f.min() >= 0 and f.max() <= 1
    assert (np.diff(f, axis=0) >= 0).all()
    assert (f[:, :10] == 0).all()
    assert f[-1].max() == 1.0


def test_splash_zone_of_a_shaded_wall_is_a_band_not_patches():
    """groundBand: at the foot of a wall facing away from the sun the patches merge (splashed
    rain and rising damp wet all of it); a foot facing the sun, and the wall a few metres up,
    stay as patchy as the patchiness says; groundBand 0 is the old model."""
    up = np.array([0.0, 0.0, 1.0])
    nrm = np.array([[1.0, 0.0, 0.0]] * 2)
    patch = np.array([0.0, 1.0])  # bare and lush spots of the patch field

    def w(band, ground_m, sun):
        model = CoverageModel(ground_weight=6.0, ground_distance=0.5, sun_weight=0.85, patchiness=0.85,
                              ground_band=band)
        return exposure_weight(np.zeros(2), nrm, up, None, np.full(2, ground_m), None, model,
                               sun=np.full(2, sun), patch=patch)

    shaded_foot = w(1.0, 0.0, -1.0)
    assert shaded_foot[0] == pytest.approx(shaded_foot[1])  # one even band
    assert w(1.0, 0.0, 1.0)[1] / w(1.0, 0.0, 1.0)[0] == pytest.approx(1.85 / 0.15)  # sunlit foot: patches
    high = w(1.0, 4.0, -1.0)
    assert high[1] / high[0] > 10  # four metres up: patches
    np.testing.assert_allclose(w(0.0, 0.0, -1.0), w(0.0, 4.0, -1.0) * (1 + 6.0) / (1 + 6.0 * np.exp(-8.0)))
    assert w(0.0, 0.0, -1.0)[1] / w(0.0, 0.0, -1.0)[0] == pytest.approx(1.85 / 0.15)  # off: as before
    # the band's mean growth is the patch field's mean: moss is more even there, not more of it
    assert shaded_foot.mean() == pytest.approx(w(0.0, 0.0, -1.0).mean())


def test_zero_height_object_does_not_divide_by_zero():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        h = height_fraction(np.full(5, 2.0), 2.0, 2.0)
    np.testing.assert_array_equal(h, 0.0)


# ---------------------------------------------------------------- through the pipeline

def test_coverage_in_range_and_monotone_at_every_corner(wall_run):
    _, out = wall_run
    stage = Usd.Stage.Open(str(out))
    for path in (WALL, "/World/House/Ledge"):
        times, f = samples(stage, path, 1.0)
        assert f.shape[1] == len(UsdGeom.Mesh(stage.GetPrimAtPath(path)).GetFaceVertexIndicesAttr().Get())
        assert f.min() >= 0.0 and f.max() <= 1.0
        assert (np.diff(f, axis=0) >= 0).all(), path
        assert f[0].max() == 0.0 and f[-1].max() > 0.25


def test_plain_wall_bottom_gathers_more_than_top(tmp_path):
    scene = write_wall_scene(tmp_path / "s" / "plain.usda", ledge=False, textured=False)
    out = tmp_path / "o" / "plain.ruin.usda"
    run_moss(scene, out)
    stage = Usd.Stage.Open(str(out))
    _, f = samples(stage, WALL)
    z = corner_points(stage, WALL)[:, 2]
    late = f[-1]
    assert late[z < 0.5].mean() > 2 * late[z > 2.5].mean()
    # without patches and drips, coverage falls with height, row after row
    even = tmp_path / "o2" / "plain.ruin.usda"
    run_moss(scene, even, patchiness=0.0, colonisationYears=0.0, dripWeight=0.0)
    stage = Usd.Stage.Open(str(even))
    late = samples(stage, WALL)[1][5]
    x = corner_points(stage, WALL)[:, 0]
    inner = (x > 0.5) & (x < 3.5)
    rows = [late[inner & np.isclose(z, zz)].mean() for zz in np.unique(z)]
    assert all(a >= b - 1e-6 for a, b in zip(rows, rows[1:]))


def test_up_facing_ledge_gathers_more_than_under_it(wall_run):
    _, out = wall_run
    stage = Usd.Stage.Open(str(out))
    _, f = samples(stage, "/World/House/Ledge")
    # box_faces: 4 corners per face; face 0 is the bottom (down), face 1 the top (up)
    for k in range(len(f)):
        assert f[k][4:8].mean() >= f[k][0:4].mean()
    assert f[-1][4:8].mean() > 2 * f[-1][0:4].mean() > 0


def test_material_parameter_and_primvars_round_trip(wall_run, assert_valid_usd):
    _, out = wall_run
    stage = Usd.Stage.Open(str(out))
    assert_valid_usd(stage)  # MaterialX ids unknown to usd-core count as info, not errors
    mesh = stage.GetPrimAtPath(WALL)
    corners = len(UsdGeom.Mesh(mesh).GetFaceVertexIndicesAttr().Get())
    # the mask: two static faceVarying primvars, nothing on the mesh varies over time
    for name in ("ruin:moss:start", "ruin:moss:rate"):
        pv = UsdGeom.PrimvarsAPI(mesh).GetPrimvar(name)
        assert pv.GetInterpolation() == UsdGeom.Tokens.faceVarying
        assert len(pv.Get()) == corners and pv.GetAttr().GetNumTimeSamples() == 0
    assert not [a.GetName() for a in mesh.GetAttributes() if a.ValueMightBeTimeVarying()]
    assert not mesh.GetAttribute("primvars:displayColor").HasAuthoredValue()
    mat = UsdShade.MaterialBindingAPI(mesh).ComputeBoundMaterial()[0]
    assert str(mat.GetPath()) == "/World/House/RuinMaterials/Moss_Brick"
    assert mesh.HasAPI("RuinMossAPI")
    # the year the mask is read at: time-sampled on the material, linear over the timeline
    year = mat.GetInput("mossYear").GetAttr()
    assert year.GetTimeSamples() == [0.0, stage.GetEndTimeCode()]
    assert year.Get(stage.GetEndTimeCode() / 2) == pytest.approx(25.0)
    amount = mat.GetInput("mossAmount").GetAttr()
    times = amount.GetTimeSamples()
    values = [amount.Get(t) for t in times]
    assert values[0] == 0 and values[-1] > 0.05 and all(b >= a for a, b in zip(values, values[1:]))
    # the two surface outputs and the MaterialX nodes
    assert mat.GetSurfaceOutput().HasConnectedSource()
    assert mat.GetSurfaceOutput("mtlx").HasConnectedSource()
    ids = {UsdShade.Shader(c).GetIdAttr().Get() for c in mat.GetPrim().GetChildren()}
    assert {"UsdPreviewSurface", "UsdUVTexture", "ND_geompropvalue_float", "ND_subtract_float",
            "ND_multiply_float", "ND_clamp_float", "ND_mix_color3", "ND_standard_surface_surfaceshader",
            "ND_image_color3"} <= ids
    start = UsdShade.Shader(stage.GetPrimAtPath("/World/House/RuinMaterials/Moss_Brick/MtlxMossStart"))
    assert start.GetInput("geomprop").Get() == "ruin:moss:start"
    age = UsdShade.Shader(stage.GetPrimAtPath("/World/House/RuinMaterials/Moss_Brick/MtlxMossAge"))
    assert age.GetInput("in1").GetConnectedSources()[0][0].sourceName == "mossYear"
    # the base scene is untouched: its wall has no moss of its own
    base = Usd.Stage.Open(str(wall_run[0]))
    assert not base.GetPrimAtPath(WALL).GetAttribute("primvars:ruin:moss:start")


def test_baked_textures_exist_and_differ_from_source(wall_run):
    import OpenImageIO as oiio

    scene, out = wall_run
    layer = Sdf.Layer.FindOrOpen(str(out.parent / "wall.ruin_layers" / "moss.usdc"))
    attr = layer.GetAttributeAtPath("/World/House/RuinMaterials/Moss_Brick/PreviewTexture.inputs:file")
    times = layer.ListTimeSamplesForPath(attr.path)
    assert len(times) == 3
    src = oiio.ImageBuf(str(scene.parent / "tex" / "brick.png")).get_pixels(oiio.FLOAT)
    prev = None
    for t in times:
        rel = layer.QueryTimeSample(attr.path, t).path
        assert not Path(rel).is_absolute()
        path = Path(layer.ComputeAbsolutePath(rel))
        assert path.is_file()
        buf = oiio.ImageBuf(str(path))
        assert not buf.has_error
        img = buf.get_pixels(oiio.FLOAT)
        assert img.shape == src.shape
        diff = np.abs(img - src).max(axis=2)
        if t == times[-1]:  # the wall's UVs cover the whole texture: moss shows in most of it
            assert (diff > 1.5 / 255).mean() > 0.5
        if prev is not None:  # later epochs carry more moss: closer to green
            assert img[..., 1].mean() - img[..., 0].mean() >= prev[..., 1].mean() - prev[..., 0].mean()
        prev = img
    assert (out.parent / "wall.ruin_layers" / "moss_textures" / "moss_tile.png").is_file()
    default = attr.default.path
    assert Path(layer.ComputeAbsolutePath(default)).resolve() == (scene.parent / "tex" / "brick.png").resolve()


def test_generated_moss_tile_is_tileable(wall_run):
    import OpenImageIO as oiio

    _, out = wall_run
    tile = oiio.ImageBuf(str(out.parent / "wall.ruin_layers" / "moss_textures" / "moss_tile.png")).get_pixels(oiio.FLOAT)
    inner = np.abs(np.diff(tile, axis=1)).mean()
    seam = np.abs(tile[:, 0] - tile[:, -1]).mean()
    assert seam < 3 * inner + 1e-3
    assert tile[..., 1].mean() > tile[..., 2].mean()  # green, not grey


def test_same_seed_same_bytes(tmp_path):
    scene = write_wall_scene(tmp_path / "s" / "wall.usda")
    a, b = tmp_path / "a" / "w.ruin.usda", tmp_path / "b" / "w.ruin.usda"
    run_moss(scene, a)
    run_moss(scene, b)
    la, lb = a.parent / "w.ruin_layers", b.parent / "w.ruin_layers"
    files = sorted(p.relative_to(la) for p in la.rglob("*") if p.is_file())
    assert Path("moss.usdc") in files and len(files) >= 5
    for f in files:
        assert (la / f).read_bytes() == (lb / f).read_bytes(), f


def test_y_up_stage(tmp_path):
    scene = write_wall_scene(tmp_path / "s" / "wall.usda", up="Y", ledge=False, textured=False)
    out = tmp_path / "o" / "w.ruin.usda"
    run_moss(scene, out)
    stage = Usd.Stage.Open(str(out))
    _, f = samples(stage, WALL)
    y = corner_points(stage, WALL)[:, 1]
    assert f[-1][y < 0.5].mean() > 2 * f[-1][y > 2.5].mean()


def test_per_prim_override_through_ruin_moss_api(tmp_path):
    scene = write_wall_scene(tmp_path / "s" / "wall.usda", textured=False)
    stage = Usd.Stage.Open(str(scene))
    ledge = stage.GetPrimAtPath("/World/House/Ledge")
    ledge.ApplyAPI("RuinMossAPI")
    ledge.GetAttribute("ruin:moss:enabled").Set(False)
    wall = stage.GetPrimAtPath(WALL)
    wall.ApplyAPI("RuinMossAPI")
    wall.GetAttribute("ruin:moss:onset").Set(20.0)
    stage.Save()
    out = tmp_path / "o" / "w.ruin.usda"
    run_moss(scene, out)
    ruin = Usd.Stage.Open(str(out))
    assert not ruin.GetPrimAtPath("/World/House/Ledge").GetAttribute("primvars:ruin:moss:start")
    wall = ruin.GetPrimAtPath(WALL)
    assert moss_mask.prim_coverage(wall, ruin.GetTimeCodesPerSecond() * 4).max() == 0  # year 20
    assert moss_mask.prim_coverage(wall, ruin.GetEndTimeCode()).max() > 0


# ---------------------------------------------------------------- fragments from fracture/collapse

def _write_fractured(path: Path) -> Path:
    """A wall already fractured and collapsed the way the contract says: two fragments,
    frag_0001 breaks at year 20 and falls; its cut face is in an interior subset."""
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, "Z")
    world = UsdGeom.Xform.Define(stage, "/World").GetPrim()
    stage.SetDefaultPrim(world)
    _mark_building(UsdGeom.Xform.Define(stage, "/World/House").GetPrim())  # centimetres: too small to look like one
    src = UsdGeom.Mesh.Define(stage, "/World/House/Wall")
    src.GetPrim().SetActive(False)
    UsdGeom.Xform.Define(stage, "/World/House/Wall_fragments")
    outer = UsdShade.Material.Define(stage, "/World/Looks/Stone")
    inner = UsdShade.Material.Define(stage, "/World/Looks/Interior")
    for i, (lo, hi) in enumerate((((0, 0, 0), (2, 0.3, 1.5)), ((0, 0, 1.5), (2, 0.3, 3.0)))):
        pts, counts, idx = box_faces(lo, hi)
        c = pts.mean(axis=0)
        m = UsdGeom.Mesh.Define(stage, f"/World/House/Wall_fragments/frag_{i:04d}")
        m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy((pts - c).astype(np.float32)))
        m.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(counts.astype(np.int32)))
        m.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(idx.astype(np.int32)))
        prim = m.GetPrim()
        prim.ApplyAPI("RuinFragmentAPI")
        prim.CreateRelationship("ruin:fragment:source").SetTargets([src.GetPath()])
        UsdShade.MaterialBindingAPI.Apply(prim).Bind(outer)
        cut = UsdGeom.Subset.CreateGeomSubset(m, "interior", UsdGeom.Tokens.face, [1 if i == 0 else 0],
                                              UsdShade.Tokens.materialBind)
        UsdShade.MaterialBindingAPI.Apply(cut.GetPrim()).Bind(inner)
        xf = UsdGeom.Xformable(m)
        xf.AddTranslateOp(opSuffix="fracture").Set(tuple(map(float, c)))
        if i == 1:
            prim.GetAttribute("ruin:fragment:breakYear").Set(20.0)
            op = xf.AddTranslateOp(opSuffix="collapse")
            op.Set((0.0, 0.0, 0.0), 0.0)
            op.Set((0.0, 0.0, 0.0), 96.0)  # year 20
            op.Set((0.0, -2.0, -2.25), 110.0)
        else:
            prim.GetAttribute("ruin:fragment:breakYear").Set(-1.0)
    stage.GetRootLayer().Save()
    return path


def test_cut_faces_of_falling_fragments_start_at_their_break_year(tmp_path):
    scene = _write_fractured(tmp_path / "s" / "frac.usda")
    out = tmp_path / "o" / "frac.ruin.usda"
    run_moss(scene, out, bake=False)
    stage = Usd.Stage.Open(str(out))
    times, f = samples(stage, "/World/House/Wall_fragments/frag_0001", 1.0)
    years = np.asarray(times) / 240.0 * 50.0
    cut = slice(0, 4)  # face 0 (bottom of the upper fragment) is its cut face
    assert (f[years <= 20, cut] == 0).all()
    assert (f[years >= 30, cut] > 0).all()
    assert (f[years >= 25, 4:] > 0).all()  # its outer faces grow from their own start
    assert (np.diff(f, axis=0) >= 0).all()
    # both fragments share their building's height range: the lower one gathers more
    _, g = samples(stage, "/World/House/Wall_fragments/frag_0000", 1.0)
    assert g[30, 8:].mean() > f[30, 8:].mean()
    # the interior subset is rebound to a moss variant of its own material
    sub = stage.GetPrimAtPath("/World/House/Wall_fragments/frag_0001/interior")
    bound = UsdShade.MaterialBindingAPI(sub).GetDirectBinding().GetMaterialPath()
    assert str(bound) == "/World/RuinMaterials/Moss_Interior"


# ---------------------------------------------------------------- bad input

def test_meshes_without_normals_or_uvs(tmp_path):
    scene = write_wall_scene(tmp_path / "s" / "w.usda", with_normals=False, with_uvs=False)
    out = tmp_path / "o" / "w.ruin.usda"
    run_moss(scene, out)
    stage = Usd.Stage.Open(str(out))
    _, f = samples(stage, WALL)
    assert f.max() > 0 and f.max() <= 1
    assert not list((out.parent / "w.ruin_layers" / "moss_textures").glob("Moss_Brick_e*.png"))


@pytest.mark.parametrize("kind", ["missing", "unreadable"])
def test_missing_or_unreadable_base_texture(tmp_path, kind):
    scene = write_wall_scene(tmp_path / "s" / "w.usda", make_texture=False)
    if kind == "unreadable":
        (scene.parent / "tex").mkdir()
        (scene.parent / "tex" / "brick.png").write_bytes(b"not a png at all")
    out = tmp_path / "o" / "w.ruin.usda"
    with pytest.warns(UserWarning, match="missing or unreadable"):
        run_moss(scene, out)
    stage = Usd.Stage.Open(str(out))
    _, f = samples(stage, WALL)
    assert f[-1].max() > 0
    assert not list((out.parent / "w.ruin_layers" / "moss_textures").glob("Moss_Brick_e*.png"))
    mat = UsdShade.MaterialBindingAPI(stage.GetPrimAtPath(WALL)).ComputeBoundMaterial()[0]
    assert mat.GetSurfaceOutput().HasConnectedSource()


def test_missing_user_moss_texture_is_a_clear_error(tmp_path):
    scene = write_wall_scene(tmp_path / "s" / "w.usda", textured=False)
    with pytest.raises(RuinkitError, match="moss.texture .* missing"):
        run_moss(scene, tmp_path / "o" / "w.ruin.usda", texture=str(tmp_path / "nope.png"))


def test_user_moss_texture_is_used(tmp_path):
    from test_moss_scenes import write_texture

    scene = write_wall_scene(tmp_path / "s" / "w.usda")
    tile = write_texture(tmp_path / "mine.png", size=32)
    out = tmp_path / "o" / "w.ruin.usda"
    run_moss(scene, out, texture=str(tile))
    import OpenImageIO as oiio

    written = oiio.ImageBuf(str(out.parent / "w.ruin_layers" / "moss_textures" / "moss_tile.png")).get_pixels(oiio.FLOAT)
    mine = oiio.ImageBuf(str(tile)).get_pixels(oiio.FLOAT)
    np.testing.assert_allclose(written, mine, atol=1 / 255)


def test_zero_height_object_in_a_scene(tmp_path):
    path = tmp_path / "s" / "flat.usda"
    path.parent.mkdir(parents=True)
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, "Z")
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/World").GetPrim())
    _mark_building(UsdGeom.Xform.Define(stage, "/World/House").GetPrim())  # too flat to look like one
    m = UsdGeom.Mesh.Define(stage, "/World/House/Floor")
    m.CreatePointsAttr([(0, 0, 1), (2, 0, 1), (2, 2, 1), (0, 2, 1)])
    m.CreateFaceVertexCountsAttr([4])
    m.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    stage.Save()
    out = tmp_path / "o" / "flat.ruin.usda"
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        run_moss(path, out)
    ruin = Usd.Stage.Open(str(out))
    _, f = samples(ruin, "/World/House/Floor")
    assert np.isfinite(f).all() and f[-1].min() > 0 and f.max() <= 1


def _mark_building(prim):
    """Say what discovery cannot see from the geometry: this prim is a building."""
    prim.ApplyAPI("RuinRoleAPI")
    prim.GetAttribute("ruin:role").Set("building")


def test_broken_topology_is_a_clear_error(tmp_path):
    path = tmp_path / "s" / "bad.usda"
    path.parent.mkdir(parents=True)
    stage = Usd.Stage.CreateNew(str(path))
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/World").GetPrim())
    _mark_building(UsdGeom.Xform.Define(stage, "/World/House").GetPrim())  # unreadable: no shape to judge
    m = UsdGeom.Mesh.Define(stage, "/World/House/Wall")
    m.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (1, 0, 1)])
    m.CreateFaceVertexCountsAttr([4])
    m.CreateFaceVertexIndicesAttr([0, 1, 2, 7])
    stage.Save()
    with pytest.raises(RuinkitError, match="/World/House/Wall"):
        run_moss(path, tmp_path / "o" / "bad.ruin.usda")


@pytest.mark.slow
def test_a_million_faces(tmp_path):
    """A 1,000,000-triangle wall: a result within a ray budget, no crash."""
    pts, counts, idx, _ = grid_wall(1000, 500, size=(40.0, 20.0))
    quads = idx.reshape(-1, 4)
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]], axis=1).reshape(-1, 3)
    assert len(tris) == 1_000_000
    path = tmp_path / "s" / "big.usdc"
    path.parent.mkdir(parents=True)
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, "Z")
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/World").GetPrim())
    _mark_building(UsdGeom.Xform.Define(stage, "/World/House").GetPrim())  # one sheet of a wall
    m = UsdGeom.Mesh.Define(stage, "/World/House/Wall")
    m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32)))
    m.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(tris), 3, np.int32)))
    m.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(tris.astype(np.int32).ravel()))
    stage.Save()
    out = tmp_path / "o" / "big.ruin.usda"
    run_moss(path, out, rayBudget=100_000, sampleYears=50.0, bake=False)
    ruin = Usd.Stage.Open(str(out))
    _, f = samples(ruin, "/World/House/Wall", 50.0)
    assert f.shape == (2, 3 * len(tris)) and f.min() >= 0 and f.max() <= 1 and f[-1].max() > 0


def test_rasterise_interpolates_inside_and_wraps():
    from ruinkit_moss.textures import coverage_map, rasterise

    uv = np.array([[[0, 0], [1, 0], [0, 1]], [[1.0, 1.0], [2.0, 1.0], [1.0, 2.0]]])  # second wraps
    vals = np.array([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    total, count = rasterise(uv, vals, 32, 32)
    cov = coverage_map(total, count, dilate=0)[..., 0]
    assert count[31, 0] > 0 and count[0, 31] == 0  # lower-left half only (v up, row 0 at top)
    # value = u inside the triangle: increases to the right along the bottom row
    row = cov[31, :30]
    assert (np.diff(row) >= -1e-9).all() and row[-1] > 0.8
    assert count[31, 0] >= 2  # both triangles landed on the same texels


def test_height_is_normalised_over_the_whole_building(tmp_path):
    """Walls built one floor per mesh still get one gradient over the building."""
    path = tmp_path / "s" / "floors.usda"
    path.parent.mkdir(parents=True)
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, "Z")
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/World").GetPrim())
    UsdGeom.Xform.Define(stage, "/World/Tower")
    for floor in range(3):
        pts, counts, idx, _ = grid_wall(4, 3, size=(4.0, 3.0), origin=(0.0, 3.0 * floor))
        m = UsdGeom.Mesh.Define(stage, f"/World/Tower/Wall_F{floor}")
        m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32)))
        m.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(counts.astype(np.int32)))
        m.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(idx.astype(np.int32)))
    stage.Save()
    out = tmp_path / "o" / "floors.ruin.usda"
    run_moss(path, out, occlusion=False, groundWeight=0.0, patchiness=0.0, colonisationYears=0.0, dripWeight=0.0)
    ruin = Usd.Stage.Open(str(out))
    means = [samples(ruin, f"/World/Tower/Wall_F{k}")[1][-1].mean() for k in range(3)]
    assert means[0] > means[1] > means[2]


def test_baked_texture_unchanged_where_no_mesh_maps(tmp_path):
    """The wall maps onto the left half of its texture only: the right half keeps the source."""
    import OpenImageIO as oiio

    scene = write_wall_scene(tmp_path / "s" / "w.usda", st_scale=(0.5, 1.0))
    out = tmp_path / "o" / "w.ruin.usda"
    run_moss(scene, out)
    src = oiio.ImageBuf(str(scene.parent / "tex" / "brick.png")).get_pixels(oiio.FLOAT)
    baked = oiio.ImageBuf(str(out.parent / "w.ruin_layers" / "moss_textures" / "Moss_Brick_e2.png")).get_pixels(oiio.FLOAT)
    w = src.shape[1]
    diff = np.abs(baked - src).max(axis=2)
    assert (diff[:, : w // 2 - 2] > 1.5 / 255).mean() > 0.75  # patches leave some of it bare
    # (the coverage grows two texels past the UV islands, across the wrap too: textures repeat)
    np.testing.assert_allclose(baked[:, w // 2 + 4: w - 4], src[:, w // 2 + 4: w - 4], atol=1 / 255)


def test_two_phase_ramp_is_exact_where_it_starts_and_ends():
    """A fallen fragment's two growth phases stored as one ramp: 0 at its start, and the
    two-phase coverage where that reaches 1 or at the end of the timeline."""
    from ruinkit_moss.processor import _two_phase_rate

    rng = np.random.default_rng(5)
    n = 400
    start = rng.uniform(0, 30, n)
    weights = rng.uniform(0, 3, (2, n))
    phases = np.array([0.0, 21.0])
    rate = _two_phase_rate(start, phases, weights, 1.0, 40.0, 50.0)
    exact = coverage_over_time(np.arange(0.0, 51.0), start, phases, weights, 1.0, 40.0)
    ramp = np.clip((np.arange(0.0, 51.0)[:, None] - start) * rate, 0, 1)
    assert (rate >= 0).all() and (np.diff(ramp, axis=0) >= 0).all()
    done = exact[-1] >= 1.0
    np.testing.assert_allclose(ramp[-1][~done], exact[-1][~done], atol=1e-4)
    # where it fills, the ramp fills within a year of the exact curve
    first_exact = np.argmax(exact >= 1.0, axis=0)[done]
    first_ramp = np.argmax(ramp >= 1.0 - 1e-6, axis=0)[done]
    assert np.abs(first_exact - first_ramp).max() <= 1
