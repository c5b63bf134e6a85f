"""The trees processor on small real stages: tree growth about the base, new vegetation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import ruinkit
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, Vt
from ruinkit.errors import RuinkitError
from ruinkit_trees import TreesProcessor
from ruinkit_trees.growth import plant_height, tree_scale
from ruinkit_trees.measure import plants_at, rubble_cover, surface_under
from test_moss_scenes import box_faces

PROCS = {"trees": TreesProcessor}
YEARS = 50.0


def run_trees(scene: Path, out: Path, **settings):
    return ruinkit.apply(scene, out, processors=PROCS, settings={"trees": settings} if settings else None)


def _mesh(stage, path, pts, counts, idx):
    m = UsdGeom.Mesh.Define(stage, path)
    m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(pts, dtype=np.float32)))
    m.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.asarray(counts, dtype=np.int32)))
    m.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.asarray(idx, dtype=np.int32)))
    return m


def _box(stage, path, lo, hi):
    return _mesh(stage, path, *box_faces(lo, hi))


WALLS = [((-5, -5, 0), (5, -4.5, 3)), ((-5, 4.5, 0), (5, 5, 3)), ((-5, -4.5, 0), (-4.5, 4.5, 3)),
         ((4.5, -4.5, 0), (5, 4.5, 3)), ((6, -3, 0), (10, 3, 3))]  # a courtyard house and a solid block


def write_garden(path: Path, up: str = "Z", fractured: bool = False) -> Path:
    """Ground 30 m x 30 m, a roofless courtyard house with 0.5 m walls, a solid 4 m x 6 m block,
    and two trees (one with RuinGrowthAPI). With ``fractured``, the block is a fragment that
    breaks at year 10 and lies 20 m away at the end."""
    path.parent.mkdir(parents=True, exist_ok=True)
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, "Z")
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/World").GetPrim())
    _mesh(stage, "/World/Ground", [(-15, -15, 0), (15, -15, 0), (15, 15, 0), (-15, 15, 0)], [4], [0, 1, 2, 3])
    # an asphalt street along the south edge (a ground prim by its name) and an intact
    # cottage with a pitched roof: no plant on either, but along the street's edges and cracks
    _mesh(stage, "/World/Street", [(-15, -15, 0.01), (15, -15, 0.01), (15, -10, 0.01), (-15, -10, 0.01)],
          [4], [0, 1, 2, 3])
    UsdGeom.Xform.Define(stage, "/World/Farmhouse")
    _box(stage, "/World/Farmhouse/Walls", (-14, -8, 0), (-9, -4, 2.5))
    _mesh(stage, "/World/Farmhouse/Roof", [(-14.3, -8.3, 2.5), (-8.7, -8.3, 2.5), (-8.7, -6, 4.5), (-14.3, -6, 4.5),
                                        (-8.7, -3.7, 2.5), (-14.3, -3.7, 2.5)],
          [4, 4], [0, 1, 2, 3, 3, 2, 4, 5])
    UsdGeom.Xform.Define(stage, "/World/House")
    for i, (lo, hi) in enumerate(WALLS[:4]):
        _box(stage, f"/World/House/Wall_{i}", lo, hi)
    if fractured:
        UsdGeom.Xform.Define(stage, "/World/House/Block_fragments")
        lo, hi = np.array(WALLS[4][0], float), np.array(WALLS[4][1], float)
        c = (lo + hi) / 2
        pts, counts, idx = box_faces(lo - c, hi - c)
        m = _mesh(stage, "/World/House/Block_fragments/frag_0000", pts, counts, idx)
        m.GetPrim().ApplyAPI("RuinFragmentAPI")
        m.GetPrim().GetAttribute("ruin:fragment:breakYear").Set(10.0)
        xf = UsdGeom.Xformable(m)
        xf.AddTranslateOp(opSuffix="fracture").Set(Gf.Vec3d(*c))
        op = xf.AddTranslateOp(opSuffix="collapse")
        op.Set(Gf.Vec3d(0, 0, 0), 0.0)
        op.Set(Gf.Vec3d(0, 0, 0), 48.0)  # year 10
        op.Set(Gf.Vec3d(0, 9.0, -1.5), 60.0)  # tipped off onto the ground, 3 m tall -> 1.5 m below
    else:
        _box(stage, "/World/House/Block", *WALLS[4])
    for name, x, api in (("Tree_A", -10.0, True), ("Oak_B", 12.0, False)):
        t = UsdGeom.Xform.Define(stage, f"/World/{name}")
        t.AddTranslateOp().Set(Gf.Vec3d(x, 10, 0))
        _box(stage, f"/World/{name}/Trunk", (-0.2, -0.2, 0), (0.2, 0.2, 3))
        _box(stage, f"/World/{name}/Crown", (-1, -1, 2.5), (1, 1, 5))
        if api:
            t.GetPrim().ApplyAPI("RuinGrowthAPI")
            t.GetPrim().GetAttribute("ruin:growth:rate").Set(0.05)
            t.GetPrim().GetAttribute("ruin:growth:maxScale").Set(1.8)
    stage.GetRootLayer().Save()
    if up == "Y":  # the same scene, Y up: rotate everything under /World
        stage.SetMetadata("upAxis", "Y")
        world = UsdGeom.Xformable(stage.GetPrimAtPath("/World"))
        world.AddRotateXOp().Set(-90.0)
        stage.GetRootLayer().Save()
    return path


@pytest.fixture(scope="module")
def garden_run(tmp_path_factory):
    base = tmp_path_factory.mktemp("trees")
    scene = write_garden(base / "s" / "garden.usda")
    out = base / "o" / "garden.ruin.usda"
    run_trees(scene, out, density=2.0)
    return scene, out


def world_box(stage, path, time):
    cache = UsdGeom.BBoxCache(time, [UsdGeom.Tokens.default_, UsdGeom.Tokens.render])
    r = cache.ComputeWorldBound(stage.GetPrimAtPath(path)).ComputeAlignedRange()
    return np.array(r.GetMin()), np.array(r.GetMax())


# ---------------------------------------------------------------- curves

def test_growth_curves():
    y = np.linspace(0, 200, 201)
    s = tree_scale(y, 0.05, 1.8)
    assert s[0] == 1 and (np.diff(s) >= 0).all() and s[-1] <= 1.8 and s[-1] > 1.75
    np.testing.assert_allclose((s[1] - s[0]), 0.05, rtol=0.05)
    np.testing.assert_array_equal(tree_scale(y, 0.05, 1.0), 1.0)
    h = plant_height(y - 10.0, 18.0, 0.035, 1.3)  # a birch born in year 10
    assert (h[y <= 10] == 0).all() and (np.diff(h) >= 0).all() and h[-1] < 18.0
    assert 8.0 < plant_height(45.0, 18.0, 0.035, 1.3) < 15.0  # a 45-year-old birch


# ---------------------------------------------------------------- trees

def test_trees_grow_about_their_base_up_to_a_maximum(garden_run):
    _, out = garden_run
    stage = Usd.Stage.Open(str(out))
    end = stage.GetEndTimeCode()
    for path, max_scale in (("/World/Tree_A", 1.8), ("/World/Oak_B", 2.5)):
        lo0, hi0 = world_box(stage, path, 0.0)
        lo1, hi1 = world_box(stage, path, end)
        assert abs(lo1[2] - lo0[2]) < 1e-4  # the base stays on the ground
        np.testing.assert_allclose((lo0[:2] + hi0[:2]) / 2, (lo1[:2] + hi1[:2]) / 2, atol=1e-4)
        growth = (hi1[2] - lo1[2]) / (hi0[2] - lo0[2])
        assert 1.2 < growth <= max_scale + 1e-6
        attr = stage.GetPrimAtPath(path).GetAttribute("xformOp:scale:trees")
        values = [attr.Get(t)[0] for t in attr.GetTimeSamples()]
        assert values[0] == 1.0 and all(b >= a for a, b in zip(values, values[1:]))
    order = UsdGeom.Xformable(stage.GetPrimAtPath("/World/Tree_A")).GetXformOpOrderAttr().Get()
    assert list(order) == ["xformOp:translate", "xformOp:translate:treesPivot", "xformOp:scale:trees",
                           "!invert!xformOp:translate:treesPivot"]
    # the authored rate wins: Tree_A (rate 0.05) grows faster at first than the oak (species 0.02)
    a = stage.GetPrimAtPath("/World/Tree_A").GetAttribute("xformOp:scale:trees").Get(24.0)[0]
    b = stage.GetPrimAtPath("/World/Oak_B").GetAttribute("xformOp:scale:trees").Get(24.0)[0]
    assert a > b


def test_a_kit_tile_with_trees_on_its_own_lawn_slab_does_not_grow(tmp_path):
    """Kenney sells trees on an 8 m lawn tile (grass-trees); scaled about its base, the slab
    grew over the kerb into the street. Such a prim is left as it is, with a warning; the
    other trees grow."""
    scene = write_garden(tmp_path / "s" / "g.usda")
    stage = Usd.Stage.Open(str(scene))
    tile = UsdGeom.Xform.Define(stage, "/World/Grass_Trees_Tall")
    tile.AddTranslateOp().Set(Gf.Vec3d(0, -12, 0))
    _box(stage, "/World/Grass_Trees_Tall/Lawn", (-4, -2, 0), (4, 2, 0.2))
    _box(stage, "/World/Grass_Trees_Tall/Trunk", (-0.2, -0.2, 0.2), (0.2, 0.2, 3))
    _box(stage, "/World/Grass_Trees_Tall/Crown", (-1.5, -1.5, 2.5), (1.5, 1.5, 6))
    stage.Save()
    out = tmp_path / "o" / "g.ruin.usda"
    with pytest.warns(UserWarning, match="Grass_Trees_Tall carries its own ground"):
        run_trees(scene, out, vegetation=False)
    ruin = Usd.Stage.Open(str(out))
    assert not ruin.GetPrimAtPath("/World/Grass_Trees_Tall").GetAttribute("xformOp:scale:trees")
    lo0, hi0 = world_box(ruin, "/World/Grass_Trees_Tall", 0.0)
    lo1, hi1 = world_box(ruin, "/World/Grass_Trees_Tall", ruin.GetEndTimeCode())
    np.testing.assert_allclose(np.r_[lo0, hi0], np.r_[lo1, hi1])  # the slab stays behind its kerb
    for path in ("/World/Tree_A", "/World/Oak_B"):  # a trunk is far narrower than its crown: they grow
        assert ruin.GetPrimAtPath(path).GetAttribute("xformOp:scale:trees")


def test_tree_growth_can_be_turned_off(tmp_path):
    scene = write_garden(tmp_path / "s" / "g.usda")
    out = tmp_path / "o" / "g.ruin.usda"
    run_trees(scene, out, growTrees=False)
    stage = Usd.Stage.Open(str(out))
    assert not stage.GetPrimAtPath("/World/Tree_A").GetAttribute("xformOp:scale:trees")
    assert stage.GetPrimAtPath("/World/RuinVegetation/Meadow")


def test_per_prim_growth_disabled(tmp_path):
    scene = write_garden(tmp_path / "s" / "g.usda")
    stage = Usd.Stage.Open(str(scene))
    stage.GetPrimAtPath("/World/Tree_A").GetAttribute("ruin:growth:enabled").Set(False)
    stage.Save()
    out = tmp_path / "o" / "g.ruin.usda"
    run_trees(scene, out, vegetation=False)
    ruin = Usd.Stage.Open(str(out))
    assert not ruin.GetPrimAtPath("/World/Tree_A").GetAttribute("xformOp:scale:trees")
    assert ruin.GetPrimAtPath("/World/Oak_B").GetAttribute("xformOp:scale:trees")
    assert not ruin.GetPrimAtPath("/World/RuinVegetation")


def test_y_up_trees_keep_their_base(tmp_path):
    scene = write_garden(tmp_path / "s" / "g.usda", up="Y")
    out = tmp_path / "o" / "g.ruin.usda"
    run_trees(scene, out, density=0.5)
    stage = Usd.Stage.Open(str(out))
    assert UsdGeom.GetStageUpAxis(stage) == "Y"
    lo0, hi0 = world_box(stage, "/World/Oak_B", 0.0)
    lo1, hi1 = world_box(stage, "/World/Oak_B", stage.GetEndTimeCode())
    assert abs(lo1[1] - lo0[1]) < 1e-4 and (hi1[1] - lo1[1]) > 1.2 * (hi0[1] - lo0[1])
    plants = plants_at(stage, stage.GetEndTimeCode())
    soil = plants.substrate == "soil"
    assert soil.sum() > 100
    np.testing.assert_allclose(plants.points[soil, 1], 0.0, atol=1e-4)  # on the ground, which is at y = 0
    # and upright: each tree stands on y = 0 and rises along Y to its height
    pi = UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/RuinVegetation/Trees"))
    end = stage.GetEndTimeCode()
    bound = UsdGeom.BBoxCache(end, ["default"]).ComputePointInstanceWorldBounds(
        pi, list(range(len(pi.GetProtoIndicesAttr().Get()))))
    lo = np.array([np.array(b.ComputeAlignedRange().GetMin()) for b in bound])
    hi = np.array([np.array(b.ComputeAlignedRange().GetMax()) for b in bound])
    h = np.asarray(pi.GetScalesAttr().Get(end))[:, 1]
    grown = h > 1.0
    assert grown.any()
    np.testing.assert_allclose(lo[grown, 1], 0.0, atol=0.05 * h[grown].max())
    np.testing.assert_allclose(hi[grown, 1], h[grown], rtol=0.08)


# ---------------------------------------------------------------- vegetation

LAYERS = ("Meadow", "Shrubs", "Trees")


def _instances(stage, path):
    pi = UsdGeom.PointInstancer(stage.GetPrimAtPath(path))
    pos = np.asarray(pi.GetPositionsAttr().Get())
    times = pi.GetScalesAttr().GetTimeSamples()
    scales = np.array([np.asarray(pi.GetScalesAttr().Get(t))[:, 2] for t in times])
    return pi, pos, np.asarray(times), scales


def test_succession_layers_species_and_prototypes(garden_run, assert_valid_usd):
    _, out = garden_run
    stage = Usd.Stage.Open(str(out))
    assert_valid_usd(stage)
    births, species = {}, set()
    for name in LAYERS:
        pi, pos, times, scales = _instances(stage, f"/World/RuinVegetation/{name}")
        assert len(pos) > 5, name
        assert scales.shape == (len(times), len(pos))
        assert (scales[0] == 0).all()  # nothing at year 0
        assert (np.diff(scales, axis=0) >= -1e-6).all()  # plants only grow
        assert len(pi.GetProtoIndicesAttr().Get()) == len(pos) == len(pi.GetOrientationsAttr().Get())
        births[name] = np.asarray(pi.GetPrim().GetAttribute("ruin:vegetation:birthYear").Get())
        protos = pi.GetPrototypesRel().GetTargets()
        used = {protos[i].name.rsplit("_", 1)[0] for i in pi.GetProtoIndicesAttr().Get()}
        species |= used
        variants = {protos[i].name for i in pi.GetProtoIndicesAttr().Get()}
        assert len(variants) > len(used)  # several looks per species
        for p in protos:  # small meshes with outward, face-varying normals and a material
            mesh = UsdGeom.Mesh(stage.GetPrimAtPath(p))
            pts = np.asarray(mesh.GetPointsAttr().Get())
            counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get())
            idx = np.asarray(mesh.GetFaceVertexIndicesAttr().Get())
            normals = np.asarray(mesh.GetNormalsAttr().Get())
            assert mesh.GetNormalsInterpolation() == UsdGeom.Tokens.faceVarying and len(normals) == len(idx)
            np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
            start = 0
            for c in counts:  # each face's normal agrees with its winding
                a, b, d = pts[idx[start]], pts[idx[start + 1]], pts[idx[start + 2]]
                wind = np.cross(b - a, d - a)
                if np.linalg.norm(wind) > 1e-9:
                    assert wind @ normals[start] > 0
                start += c
            assert UsdShade.MaterialBindingAPI(mesh.GetPrim()).ComputeBoundMaterial()[0]
    assert len(species) >= 4 and {"Meadow", "Shrub", "Birch"} <= species
    # succession: meadow first, then shrubs, then trees
    assert np.median(births["Meadow"]) < np.median(births["Shrubs"]) < np.median(births["Trees"])
    # heights that match real growth: the tallest pioneers (birch, willow) 8-15 m at year 50
    plants = plants_at(stage, stage.GetEndTimeCode())
    pioneers = np.isin(plants.species, ("Birch", "Willow"))
    assert pioneers.any() and 8.0 <= plants.height[pioneers].max() <= 15.0
    assert plants.height[plants.species == "Meadow"].max() < 1.0


def test_no_plant_inside_a_wall_on_a_roof_or_on_intact_asphalt(garden_run):
    _, out = garden_run
    stage = Usd.Stage.Open(str(out))
    plants = plants_at(stage, stage.GetEndTimeCode())
    pos = plants.points
    for lo, hi in WALLS + [((-14, -8, 0), (-9, -4, 2.5))]:
        lo, hi = np.array(lo, float), np.array(hi, float)
        inside = ((pos[:, :2] > lo[:2] - 0.02) & (pos[:, :2] < hi[:2] + 0.02)).all(axis=1)
        assert not inside.any(), (lo, hi, pos[inside][:3])
    on, _ = surface_under(stage, pos, stage.GetEndTimeCode())
    assert not any(p and p.startswith("/World/Farmhouse") for p in on)  # nothing on the intact roof
    courtyard = ((np.abs(pos[:, 0]) < 4.3) & (np.abs(pos[:, 1]) < 4.3)).sum()
    assert courtyard > 30  # the open ground inside the roofless house greens up
    # the street: plants only within edgeWidth of its edges or on a crack
    street = np.array([p == "/World/Street" for p in on])
    assert street.sum() > 5
    edge = np.minimum.reduce([pos[:, 0] + 15, 15 - pos[:, 0], pos[:, 1] + 15, -10 - pos[:, 1]])
    cracks = UsdGeom.BasisCurves(stage.GetPrimAtPath("/World/RuinVegetation/Cracks"))
    crack_pts = np.asarray(cracks.GetPointsAttr().Get())
    assert len(crack_pts) > 4 and np.array(cracks.GetWidthsAttr().Get(0)).max() == 0  # cracks open over time
    # the extent rule (NVIDIA ExtentsChecker): right at every widths sample and at the default time
    for t in list(cracks.GetWidthsAttr().GetTimeSamples()) + [Usd.TimeCode.Default()]:
        np.testing.assert_allclose(np.array(cracks.GetExtentAttr().Get(t)),
                                   np.array(UsdGeom.Boundable.ComputeExtentFromPlugins(cracks, t)), atol=1e-6)
    seg_a, seg_b = crack_pts[:-1], crack_pts[1:]
    counts = np.asarray(cracks.GetCurveVertexCountsAttr().Get())
    real = np.ones(len(seg_a), bool)
    real[np.cumsum(counts)[:-1] - 1] = False
    seg_a, seg_b = seg_a[real], seg_b[real]
    for p, e in zip(pos[street], edge[street]):
        if e <= 0.35 + 1e-6:
            continue
        d = seg_b - seg_a
        t = np.clip(np.einsum("ij,ij->i", p - seg_a, d) / np.maximum(np.einsum("ij,ij->i", d, d), 1e-12), 0, 1)
        dist = np.linalg.norm((seg_a + d * t[:, None] - p)[:, :2], axis=1).min()
        assert dist <= 0.061, (p, e, dist)
    assert (edge[street] > 0.35 + 1e-6).any()  # some grow in the cracks, not only at the edge


def test_density_parameter(tmp_path):
    scene = write_garden(tmp_path / "s" / "g.usda")
    counts = []
    for d in (0.5, 2.0):
        out = tmp_path / f"o{d}" / "g.ruin.usda"
        run_trees(scene, out, density=d, growTrees=False)
        counts.append(len(_instances(Usd.Stage.Open(str(out)), "/World/RuinVegetation/Meadow")[1]))
    assert 3.0 < counts[1] / counts[0] < 5.0


def test_plants_take_rubble_and_the_ground_a_wall_stood_on_only_after_it_fell(tmp_path):
    scene = write_garden(tmp_path / "s" / "g.usda", fractured=True)
    out = tmp_path / "o" / "g.ruin.usda"
    run_trees(scene, out)
    stage = Usd.Stage.Open(str(out))
    end = stage.GetEndTimeCode()
    plants = plants_at(stage, end)
    pos, birth = plants.points, plants.birth
    lo, hi = np.array(WALLS[4][0], float), np.array(WALLS[4][1], float)
    footprint = ((pos[:, :2] > lo[:2]) & (pos[:, :2] < hi[:2])).all(axis=1)
    assert footprint.sum() > 10  # the block's old footprint greens up...
    assert (birth[footprint] > 10).all()  # ...only after the block fell in year 10
    early = plants_at(stage, end * 10.0 / YEARS)
    assert (early.height[footprint] == 0).all()
    # rubble: plants on the fallen block's top, born after it settled (2 years)
    rubble = plants.substrate == "rubble"
    assert rubble.sum() > 5 and (birth[rubble] >= 12).all()
    top = world_box(stage, "/World/House/Block_fragments/frag_0000", end)[1][2]
    np.testing.assert_allclose(pos[rubble, 2], top, atol=1e-3)
    # no ground plant under the fallen block
    lo1, hi1 = world_box(stage, "/World/House/Block_fragments/frag_0000", end)
    under = ((pos[:, :2] > lo1[:2]) & (pos[:, :2] < hi1[:2])).all(axis=1) & ~rubble
    assert not under.any()
    # at least half the heap's area (as seen from the sky) is covered by year 50
    area, cover = rubble_cover(stage, end, end)
    assert 20.0 < area < 28.0  # the block's 4 m x 6 m top
    assert cover >= 0.5, cover


def test_per_instance_colour_and_plants_of_a_building_live_under_it(tmp_path):
    """Each instancer carries one foliage colour per instance (primvars:displayColor, vertex
    interpolation), varied from plant to plant; bark and flowers keep theirs (a GeomSubset
    bound to a material reading another primvar); the preview shows the instance colours.
    Plants on the house's rubble live under /World/House (with their own materials), the
    others under /World/RuinVegetation."""
    from ruinkit.preview.scene_data import SceneReader
    from ruinkit_trees.measure import holders

    scene = write_garden(tmp_path / "s" / "g.usda", fractured=True)
    out = tmp_path / "o" / "g.ruin.usda"
    run_trees(scene, out)
    stage = Usd.Stage.Open(str(out))
    homes = [str(h.GetPath()) for h in holders(stage)]
    assert homes == ["/World/RuinVegetation", "/World/House/RuinVegetation"]
    house = stage.GetPrimAtPath("/World/House/RuinVegetation")
    subs = []
    for prim in Usd.PrimRange(house):
        for rel in prim.GetRelationships():
            for target in rel.GetTargets():  # nothing of the house's plants points outside it
                assert str(target).startswith("/World/House/"), (prim.GetPath(), target)
        if prim.IsA(UsdGeom.PointInstancer):
            subs += list(prim.GetAttribute("ruin:vegetation:substrate").Get())
    assert subs and set(subs) <= {"rubble", "floor"}
    site_subs = [s for c in stage.GetPrimAtPath("/World/RuinVegetation").GetChildren()
                 if c.IsA(UsdGeom.PointInstancer) for s in c.GetAttribute("ruin:vegetation:substrate").Get()]
    assert "rubble" not in site_subs and "soil" in site_subs
    colours = []
    for h in holders(stage):
        for prim in h.GetChildren():
            if not prim.IsA(UsdGeom.PointInstancer):
                continue
            pi = UsdGeom.PointInstancer(prim)
            pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar("displayColor")
            assert pv.GetInterpolation() == UsdGeom.Tokens.vertex
            c = np.asarray(pv.Get(), float)
            assert c.shape == (len(pi.GetProtoIndicesAttr().Get()), 3) and not pv.ValueMightBeTimeVarying()
            colours.append(c)
            for proto in pi.GetPrototypesRel().GetTargets():
                fixed = stage.GetPrimAtPath(proto.AppendChild("Fixed"))
                if fixed:  # bark and flowers: their own material, reading the prototype's colour
                    mat = UsdShade.MaterialBindingAPI(fixed).ComputeBoundMaterial()[0]
                    assert mat.GetPath().name == "Trees_Vegetation_Fixed"
    colours = np.concatenate(colours)
    assert colours.std(axis=0).max() > 0.03  # no two crowns alike
    assert (colours[:, 1] >= colours[:, 2]).mean() > 0.9  # still greens and straw, not blue or red
    data = SceneReader(stage).read(stage.GetEndTimeCode())
    shown = [s for s in data.instances if "RuinVegetation" in s.path]
    assert any(s.colors is not None for s in shown)
    for s in shown:
        if s.colors is not None:  # the preview draws the per-instance colours, not the prototype's
            assert len(s.colors) == len(s.matrices)
        if s.piece.material and s.piece.material.endswith("_Fixed"):
            assert s.colors is None


HEAPS = [((3.0, -8.0, 0.0), ((10.0, 1.2), (20.0, 1.8))),  # (centre, [(year it grew, radius)])
         ((0.0, 0.0, 0.0), ((15.0, 2.0),))]  # in the roofless courtyard


def add_heaps(scene: Path) -> None:
    """Rubble heaps as the collapse processor writes them (docs/collapse.md, "Rubble heaps"):
    /World/House/RuinRubble/Heaps, a mound and five stones per heap, time-sampled radii."""
    stage = Usd.Stage.Open(str(scene))
    tl_code = 240.0 / 50.0  # time codes per year (50 years in 10 s at 24 fps)
    heaps = UsdGeom.PointInstancer.Define(stage, "/World/House/RuinRubble/Heaps")
    mound = _mesh(stage, "/World/House/RuinRubble/Heaps/Prototypes/Mound_Brick",
                  [(1, 0, 0), (0, 1, 0), (-1, 0, 0), (0, -1, 0), (0, 0, 0.45)], [3, 3, 3, 3],
                  [0, 1, 4, 1, 2, 4, 2, 3, 4, 3, 0, 4])
    stone = _box(stage, "/World/House/RuinRubble/Heaps/Prototypes/Stone_Brick", (-1, -1, -1), (1, 1, 1))
    heaps.CreatePrototypesRel().SetTargets([mound.GetPath(), stone.GetPath()])
    n = len(HEAPS)
    pos = []
    for (c, _) in HEAPS:
        pos += [c] + [(c[0] + 0.5 * k, c[1], c[2]) for k in range(1, 6)]
    heaps.CreatePositionsAttr().Set(Vt.Vec3fArray([Gf.Vec3f(*p) for p in pos]))
    heaps.CreateProtoIndicesAttr().Set(Vt.IntArray(([0] + [1] * 5) * n))
    heaps.GetPrim().CreateAttribute("ruin:rubble:heapCount", Sdf.ValueTypeNames.Int).Set(n)
    radius = heaps.GetPrim().CreateAttribute("ruin:rubble:radius", Sdf.ValueTypeNames.FloatArray)
    years = sorted({y for _, steps in HEAPS for y, _ in steps})
    radius.Set(Vt.FloatArray([0.0] * n), 0.0)
    for y in years:
        before = [max([r for yy, r in steps if yy < y], default=0.0) for _, steps in HEAPS]
        now = [max([r for yy, r in steps if yy <= y], default=0.0) for _, steps in HEAPS]
        radius.Set(Vt.FloatArray(before), y * tl_code - 0.001)
        radius.Set(Vt.FloatArray(now), y * tl_code)
    stage.GetRootLayer().Save()


def test_vegetation_takes_over_the_rubble_heaps(tmp_path):
    """Collapse's heaps (when it writes them) are rubble: at least half their area is under a
    plant by year 50; plants stand on the mound (never buried under it), only once the heap
    has grown over the spot and settled, and belong to the building."""
    from ruinkit_trees.measure import heap_cover

    scene = write_garden(tmp_path / "s" / "g.usda", fractured=True)
    out0 = tmp_path / "o0" / "g.ruin.usda"
    run_trees(scene, out0)
    assert heap_cover(Usd.Stage.Open(str(out0)), 240.0) == (0.0, 0.0)  # no heaps: nothing to measure
    add_heaps(scene)
    out = tmp_path / "o" / "g.ruin.usda"
    run_trees(scene, out)
    stage = Usd.Stage.Open(str(out))
    area, cover = heap_cover(stage, 240.0)
    assert area == pytest.approx(np.pi * (1.8 ** 2 + 2.0 ** 2), rel=0.03)
    assert cover >= 0.5, cover
    assert heap_cover(stage, 240.0)[1] > heap_cover(stage, 120.0)[1]  # it greens over the years
    plants = plants_at(stage, 240.0)
    for (c, steps) in HEAPS:
        r_end = steps[-1][1]
        d = np.linalg.norm(plants.points[:, :2] - np.array(c[:2]), axis=1)
        on = d < r_end * 0.98
        assert on.sum() >= 5
        assert (plants.substrate[on] == "rubble").all()
        mound = 0.45 * r_end * (1 - (d[on] / r_end) ** 2)
        np.testing.assert_allclose(plants.points[on, 2], mound, atol=1e-3)  # on the mound, not under it
        first = steps[0][0]
        assert (plants.birth[on] >= first + 1.0).all()  # a year for the gravel to settle
    heap_plants = [p for p in stage.GetPrimAtPath("/World/House/RuinVegetation").GetChildren()
                   if p.IsA(UsdGeom.PointInstancer)]
    assert heap_plants


def test_a_heap_sunk_into_a_floor_slab_grows_on_the_slab(tmp_path):
    """Collapse snaps a heap's base to the ground when its fragments rest within 0.3 m of it, so
    on a ground-floor slab the mound's flanks lie inside the slab: its plants stand on the slab's
    top there (not buried, not shut out as if a floor stood over them), and the heap is still
    at least half covered by year 50."""
    from ruinkit_trees.measure import heap_cover

    scene = write_garden(tmp_path / "s" / "g.usda", fractured=True)
    add_heaps(scene)
    stage = Usd.Stage.Open(str(scene))
    _box(stage, "/World/House/Floor", (-4.5, -4.5, 0.0), (4.5, 4.5, 0.5))  # the courtyard's slab, 0.5 m thick
    stage.GetRootLayer().Save()
    out = tmp_path / "o" / "g.ruin.usda"
    run_trees(scene, out)
    stage = Usd.Stage.Open(str(out))
    plants = plants_at(stage, 240.0)
    c, steps = HEAPS[1]  # the courtyard's heap, radius 2 m: its mound is under 0.5 m beyond 1.33 m
    r_end = steps[-1][1]
    d = np.linalg.norm(plants.points[:, :2] - np.array(c[:2]), axis=1)
    on = d < r_end * 0.98
    mound = 0.45 * r_end * (1 - (d / r_end) ** 2)
    flank = on & (mound < 0.49)
    assert flank.sum() >= 5
    np.testing.assert_allclose(plants.points[flank, 2], 0.5, atol=1e-3)  # on the slab's top
    top = on & (mound > 0.51)
    np.testing.assert_allclose(plants.points[top, 2], mound[top], atol=1e-3)  # on the mound where it rises above
    assert (plants.points[on, 2] >= 0.5 - 1e-3).all()  # none under the slab
    area, cover = heap_cover(stage, 240.0)
    assert cover >= 0.5, cover


def test_same_seed_same_bytes(tmp_path):
    scene = write_garden(tmp_path / "s" / "g.usda", fractured=True)
    a, b = tmp_path / "a" / "g.ruin.usda", tmp_path / "b" / "g.ruin.usda"
    run_trees(scene, a)
    run_trees(scene, b)
    la, lb = a.parent / "g.ruin_layers" / "trees.usdc", b.parent / "g.ruin_layers" / "trees.usdc"
    assert la.read_bytes() == lb.read_bytes()
    c = tmp_path / "c" / "g.ruin.usda"
    ruinkit.apply(scene, c, processors=PROCS, seed=7)
    assert (c.parent / "g.ruin_layers" / "trees.usdc").read_bytes() != la.read_bytes()


def test_no_ground_and_no_trees_writes_nothing_empty(tmp_path):
    path = tmp_path / "s" / "bare.usda"
    path.parent.mkdir(parents=True)
    stage = Usd.Stage.CreateNew(str(path))
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/World").GetPrim())
    UsdGeom.Xform.Define(stage, "/World/House")
    _box(stage, "/World/House/Wall", (0, 0, 0), (1, 1, 3))
    stage.Save()
    out = tmp_path / "o" / "bare.ruin.usda"
    run_trees(path, out)
    ruin = Usd.Stage.Open(str(out))
    for prim in ruin.Traverse():
        if prim.IsA(UsdGeom.PointInstancer):
            assert len(UsdGeom.PointInstancer(prim).GetPositionsAttr().Get()) > 0


def test_broken_tree_transform_is_a_clear_error(tmp_path):
    scene = write_garden(tmp_path / "s" / "g.usda")
    stage = Usd.Stage.Open(str(scene))
    UsdGeom.Xformable(stage.GetPrimAtPath("/World/Oak_B")).AddScaleOp().Set(Gf.Vec3f(0, 0, 0))
    stage.Save()
    with pytest.raises(RuinkitError, match="/World/Oak_B"):
        run_trees(scene, tmp_path / "o" / "g.ruin.usda")


def test_dry_run_describes_without_writing(tmp_path):
    from ruinkit_moss import MossProcessor

    scene = write_garden(tmp_path / "s" / "g.usda")
    result = ruinkit.apply(scene, None, dry_run=True,
                           processors={"trees": TreesProcessor, "moss": MossProcessor})
    assert "trees: 2 tree(s) grow" in result.plan
    assert any(line.startswith("moss: 7 mesh(es)") for line in result.plan)
    assert "trees: vegetation on 2 ground prim(s) and rubble" in result.plan
    assert not (tmp_path / "s" / "g_layers").exists()


# ---------------------------------------------------------------- real kits

QUATERNIUS = Path(__file__).resolve().parents[1].parent / "shared" / "assets" / "quaternius-buildings"


def _read_obj(path: Path):
    """The whole OBJ as one mesh: points (n, 3), counts, indices (ruinkit's own OBJ reader)."""
    from ruinkit.mesh_import import read_obj

    _, objects = read_obj(path)
    points, counts, indices, base = [], [], [], 0
    for _, meshes in objects:
        for _, pts, cnt, idx, *_ in meshes:
            points.append(pts)
            counts.append(cnt)
            indices.append(idx + base)
            base += len(pts)
    return np.concatenate(points).astype(float), np.concatenate(counts), np.concatenate(indices)


def write_quaternius_street(path: Path) -> Path:
    """Three Quaternius buildings (Y up, metres, one open mesh each) beside an asphalt street
    on a lawn, as an artist might lay them out: nested under a group, named by use."""
    path.parent.mkdir(parents=True, exist_ok=True)
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, "Y")
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/Set").GetPrim())
    _mesh(stage, "/Set/Lawn_Ground", [(-30, 0, 30), (30, 0, 30), (30, 0, -30), (-30, 0, -30)], [4], [0, 1, 2, 3])
    _mesh(stage, "/Set/Road", [(-30, 0.01, 4), (30, 0.01, 4), (30, 0.01, -4), (-30, 0.01, -4)], [4], [0, 1, 2, 3])
    UsdGeom.Xform.Define(stage, "/Set/Lot")
    for i, (name, obj, x) in enumerate((("House_A", "House.obj", -14.0), ("Shop_B", "Shop.obj", 0.0),
                                         ("Farmhouse_C", "Farm_Silo_House.obj", 14.0))):
        verts, counts, indices = _read_obj(QUATERNIUS / obj)
        x_form = UsdGeom.Xform.Define(stage, f"/Set/Lot/{name}")
        x_form.AddTranslateOp().Set(Gf.Vec3d(x, 0.0, -12.0))
        _mesh(stage, f"/Set/Lot/{name}/Geo", verts, counts, indices)
    stage.GetRootLayer().Save()
    return path


@pytest.mark.skipif(not QUATERNIUS.exists(), reason="../shared/assets not present")
def test_quaternius_street_gets_vegetation_and_ivy_that_climbs(tmp_path):
    from ruinkit_ivy import IvyProcessor
    from ruinkit_ivy.measure import living_length, reach_by_building

    scene = write_quaternius_street(tmp_path / "s" / "street.usda")
    out = tmp_path / "o" / "street.ruin.usda"
    ruinkit.apply(scene, out, processors={"trees": TreesProcessor, "ivy": IvyProcessor})
    stage = Usd.Stage.Open(str(out))
    end = stage.GetEndTimeCode()
    plants = plants_at(stage, end)
    assert len(set(plants.species)) >= 3
    on, _ = surface_under(stage, plants.points, end)
    assert not any(p and p.startswith("/Set/Lot/") for p in on)  # nothing on the intact buildings
    road = np.array([p == "/Set/Road" for p in on])
    assert road.any()
    edge = 4.0 - np.abs(plants.points[road, 2])
    assert ((edge <= 0.35 + 1e-6) | (plants.substrate[road] == "edge")).all()
    assert (plants.substrate[road] == "edge").all()
    # ivy: every building is climbed to at least 60 % of its wall height by year 50
    reach = reach_by_building(stage, end, np.array([0.0, 1.0, 0.0]))
    assert set(reach) == {"/Set/Lot/House_A", "/Set/Lot/Shop_B", "/Set/Lot/Farmhouse_C"}
    for b, v in reach.items():
        assert v["plants"] >= 1 and v["ratio"] >= 0.6, (b, v)
    tl = [living_length(stage, t) for t in np.linspace(0, end, 11)]
    assert tl[-1] >= 0.9 * max(tl)


KENNEY = Path(__file__).resolve().parents[1] / "samples" / "kenney" / "kenney.usda"


@pytest.mark.skipif(not KENNEY.exists(), reason="samples/kenney not built")
def test_kenney_street_gets_vegetation_and_ivy_that_climbs(tmp_path):
    """The Kenney street (real glTF kit, Y up, referenced assets, roads as tiles)."""
    from ruinkit_ivy import IvyProcessor
    from ruinkit_ivy.measure import living_length, reach_by_building

    out = tmp_path / "o" / "kenney.ruin.usda"
    ruinkit.apply(KENNEY, out, processors={"trees": TreesProcessor, "ivy": IvyProcessor})
    stage = Usd.Stage.Open(str(out))
    end = stage.GetEndTimeCode()
    plants = plants_at(stage, end)
    assert len(set(plants.species)) >= 3
    on, _ = surface_under(stage, plants.points, end)
    assert not any(p and "/Buildings/" in p for p in on)  # nothing on the buildings (roofs included)
    road = np.array([bool(p) and "/Road_" in p for p in on])
    assert road.any() and (plants.substrate[road] == "edge").all()  # on the road tiles only at edges
    reach = reach_by_building(stage, end, np.array([0.0, 1.0, 0.0]))
    assert len(reach) == 5
    for b, v in reach.items():
        assert v["ratio"] >= 0.6, (b, v)
    lengths = [living_length(stage, t) for t in np.linspace(0, end, 11)]
    assert lengths[-1] >= 0.9 * max(lengths)


def test_cracks_stay_on_the_hard_surface():
    """Crack lines end where they would leave the asphalt: on a 3 m wide strip (cracks walk
    up to 8 m) every corner and step middle lies over the strip, many lines are cut short,
    and the same draw gives the same lines."""
    from ruinkit_trees import sites as S

    # a 40 x 3 m strip of two triangles, z up, 5 cm above the origin
    quad = np.array([[0, 0, 0.05], [40, 0, 0.05], [40, 3, 0.05], [0, 3, 0.05]], float)
    tris = np.stack([quad[[0, 1, 2]], quad[[0, 2, 3]]])
    up = np.array([0, 0, 1.0])
    lines = S.cracks(tris, up, 0.5, 1.0, np.random.default_rng(4))
    assert len(lines) > 20
    pts = np.concatenate([np.concatenate([ln, 0.5 * (ln[1:] + ln[:-1])]) for ln in lines])
    assert (pts[:, 0] >= 0).all() and (pts[:, 0] <= 40).all() and (pts[:, 1] >= 0).all() and (pts[:, 1] <= 3).all()
    assert min(len(ln) for ln in lines) >= 2
    assert np.mean([len(ln) for ln in lines]) < 6  # uncut lines have 5-10 corners
    np.testing.assert_allclose(pts[:, 2], 0.051)
    again = S.cracks(tris, up, 0.5, 1.0, np.random.default_rng(4))
    assert all(np.array_equal(x, y) for x, y in zip(lines, again)) and len(lines) == len(again)


def test_prototype_normals_are_each_faces_newell_normal_and_smooth_where_asked():
    """The prototypes' corner normals (vectorised): on a flat face each corner carries the
    face's Newell normal (checked face by face), on a smooth face the area-weighted mean of
    the smooth faces' normals around its vertex; every prototype's normals are unit."""
    from ruinkit_trees.processor import BUILDERS
    from ruinkit_trees.prototypes import corner_normals, face_normals

    for name, builder in BUILDERS.items():
        pts, counts, idx, _, _, smooth = builder()
        flat = face_normals(pts, counts, idx)
        at = 0
        for c in counts:
            ring = pts[idx[at:at + c]]
            n = np.cross(ring - ring.mean(axis=0), np.roll(ring, -1, axis=0) - ring.mean(axis=0)).sum(axis=0)
            if np.linalg.norm(n) > 1e-9:
                np.testing.assert_allclose(flat[at:at + c], np.tile(n / np.linalg.norm(n), (c, 1)), atol=1e-9)
            at += c
        normals = corner_normals(pts, counts, idx, smooth)
        np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-9)
        corner_smooth = np.repeat(smooth, counts)
        assert np.array_equal(normals[~corner_smooth], flat[~corner_smooth]), name
    # a smooth closed box: each corner's normal is the mean of its three faces' (a diagonal)
    pts, counts, idx = box_faces((0, 0, 0), (1, 1, 1))
    shared = np.unique(pts, axis=0, return_inverse=True)[1].ravel()
    normals = corner_normals(pts[np.unique(shared, return_index=True)[1]], counts, shared, np.ones(6, bool))
    np.testing.assert_allclose(np.abs(normals), 1 / np.sqrt(3), atol=1e-12)
    assert (np.einsum("ij,ij->i", normals, pts - 0.5) > 0).all()  # outward
