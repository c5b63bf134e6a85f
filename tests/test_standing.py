"""The core's one reader of the standing geometry (ruinkit.standing) on real stages."""

from __future__ import annotations

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom

from ruinkit import standing, tokens
from ruinkit.processor import Context, Processor
from ruinkit.progress import Progress
from ruinkit.scene import discover
from ruinkit.timeline import Timeline


def _box(stage, path, lo, hi):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    corners = np.array([[x, y, z] for z in (lo[2], hi[2]) for y in (lo[1], hi[1]) for x in (lo[0], hi[0])])
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr([Gf.Vec3f(*map(float, p)) for p in corners])
    mesh.CreateFaceVertexCountsAttr([4] * 6)
    mesh.CreateFaceVertexIndicesAttr([0, 2, 3, 1, 4, 5, 7, 6, 0, 1, 5, 4, 2, 6, 7, 3, 0, 4, 6, 2, 1, 3, 7, 5])
    return mesh


def ruin_stage():
    """A house of two fragments (one breaks in year 5 and lies 10 m away at the end) on a
    ground slab, a hidden mesh, and a PointInstancer whose prototype is a mesh."""
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, "Z")
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(240)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/World").GetPrim())
    _box(stage, "/World/Ground", (-10, -10, -0.1), (10, 10, 0))
    house = UsdGeom.Xform.Define(stage, "/World/House")
    house.AddTranslateOp().Set(Gf.Vec3d(1, 2, 0))
    UsdGeom.Xform.Define(stage, "/World/House/Wall_fragments")
    for i, year in enumerate((5.0, None)):
        m = _box(stage, f"/World/House/Wall_fragments/frag_{i}", (2 * i, 0, 0), (2 * i + 2, 0.3, 3))
        if year is not None:
            m.GetPrim().CreateAttribute(tokens.FRAGMENT_BREAK_YEAR, Sdf.ValueTypeNames.Float).Set(year)
            op = m.AddTranslateOp(opSuffix="collapse")
            op.Set(Gf.Vec3d(0, 0, 0), 0.0)
            op.Set(Gf.Vec3d(10, 0, -1), 240.0)
    _box(stage, "/World/House/Hidden", (0, 0, 0), (1, 1, 1)).MakeInvisible()
    inst = UsdGeom.PointInstancer.Define(stage, "/World/Grass")
    _box(stage, "/World/Grass/Prototypes/Blade", (0, 0, 0), (0.1, 0.1, 0.5))
    inst.CreatePrototypesRel().SetTargets([Sdf.Path("/World/Grass/Prototypes/Blade")])
    return stage


def test_reads_what_stands_and_where_it_lies():
    stage = ruin_stage()
    st = standing.read(stage, ["/World/House"])
    assert st.paths == ("/World/Ground", "/World/House/Wall_fragments/frag_0", "/World/House/Wall_fragments/frag_1")
    assert list(st.building) == [-1, 0, 0]
    assert st.break_year[1] == 5.0 and np.isinf(st.break_year[[0, 2]]).all()
    assert list(st.standing(4.0)) == [True, True, True] and list(st.standing(6.0)) == [True, False, True]
    assert list(st.moved(0.5)) == [False, True, False]
    # 6 quads -> 12 fan triangles per box, in world space at rest and at the end
    assert len(st.tri) == 36 and np.diff(st.tri_start).tolist() == [12, 12, 12]
    rest = st.triangles("rest", [1])
    end = st.triangles("end", [1])
    np.testing.assert_allclose(rest.reshape(-1, 3).min(axis=0), [1, 2, 0])
    np.testing.assert_allclose(end - rest, np.broadcast_to([10, 0, -1], rest.shape), atol=1e-9)
    # outward winding: every triangle normal points away from its box's centre
    for i in range(3):
        t = st.triangles("rest", [i])
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        centre = st.world_points("rest", [i]).mean(axis=0)
        assert (np.einsum("ij,ij->i", n, t.mean(axis=1) - centre) > 0).all()
    # a piece's own faces and corners index its own points
    counts, indices = st.piece_faces(2)
    assert len(counts) == 6 and indices.max() < len(st.piece_points(2))
    np.testing.assert_array_equal(st.indices[st.tri_corner[st.tri_rows([2])]], st.tri[st.tri_rows([2])]
                                  - st.point_start[2])


def test_leaves_out_what_is_not_drawn_or_cannot_be_read():
    """Hidden ancestors, guides and proxies, materials, instancer prototypes and broken face
    lists are left out; instance proxies and a left-handed mesh are read; the skip rules hold
    whichever prim sets them (mesh or ancestor) and on a walk from a root below the top."""
    stage = ruin_stage()
    UsdGeom.Xform.Define(stage, "/World/Off").MakeInvisible()
    _box(stage, "/World/Off/Deep/Box", (0, 0, 0), (1, 1, 1))
    guide = UsdGeom.Xform.Define(stage, "/World/Guides")
    guide.CreatePurposeAttr(UsdGeom.Tokens.guide)
    _box(stage, "/World/Guides/Box", (0, 0, 0), (1, 1, 1))
    _box(stage, "/World/Proxy", (0, 0, 0), (1, 1, 1)).CreatePurposeAttr(UsdGeom.Tokens.proxy)
    _box(stage, "/World/Render", (0, 0, 0), (1, 1, 1)).CreatePurposeAttr(UsdGeom.Tokens.render)
    stage.DefinePrim("/World/Looks/Mat", "Material")
    _box(stage, "/World/Looks/Mat/Preview", (0, 0, 0), (1, 1, 1))
    bad = _box(stage, "/World/Bad", (0, 0, 0), (1, 1, 1))
    bad.CreateFaceVertexIndicesAttr([0, 2, 3, 99] + [0] * 20)  # an index past the points
    nan = _box(stage, "/World/NaN", (0, 0, 0), (1, 1, 1))
    nan.CreatePointsAttr([Gf.Vec3f(float("nan"), 0, 0)] + [Gf.Vec3f(1, 1, 1)] * 7)
    lefty = _box(stage, "/World/Lefty", (0, 0, 0), (1, 1, 1))
    lefty.CreateOrientationAttr(UsdGeom.Tokens.leftHanded)
    proto = UsdGeom.Xform.Define(stage, "/Kit/Crate").GetPrim()
    _box(stage, "/Kit/Crate/Box", (0, 0, 0), (1, 1, 1))
    for name in ("CrateA", "CrateB"):
        prim = stage.DefinePrim(f"/World/{name}", "Xform")
        prim.GetReferences().AddInternalReference(proto.GetPath())
        prim.SetInstanceable(True)
    st = standing.read(stage, ["/World/House"])
    assert set(st.paths) == {"/World/Ground", "/World/House/Wall_fragments/frag_0",
                             "/World/House/Wall_fragments/frag_1", "/World/Render", "/World/Lefty",
                             "/World/CrateA/Box", "/World/CrateB/Box", "/Kit/Crate/Box"}
    assert [st.left_handed[st.paths.index(p)] for p in ("/World/Lefty", "/World/Render")] == [True, False]
    # a walk from below the top: the hidden ancestor above the root is not the walk's business
    assert standing.read(stage, roots=["/World/Off/Deep"]).paths == ("/World/Off/Deep/Box",)
    assert standing.read(stage, roots=["/World/Off"]).paths == ()


def test_subset_is_the_same_geometry():
    st = standing.read(ruin_stage(), ["/World/House"])
    sub = st.subset(st.of_building("/World/House"))
    assert sub.paths == st.paths[1:]
    for pose in ("rest", "end"):
        np.testing.assert_array_equal(sub.triangles(pose), st.triangles(pose, [1, 2]))
    np.testing.assert_array_equal(sub.indices[sub.tri_corner], sub.tri - sub.point_start[sub.tri_piece][:, None])


class _Reader(Processor):
    name = "reader"


def _ctx(stage, layer, shared):
    return Context(_Reader(), stage, layer, {}, 0, Timeline(years=50.0, seconds=10.0, fps=24.0), discover(stage),
                   Progress(None), shared=shared)


def test_one_read_per_run_until_a_layer_moves_geometry():
    base = ruin_stage()
    root = Sdf.Layer.CreateAnonymous("root.usda")
    root.subLayerPaths = [base.GetRootLayer().identifier]
    stage = Usd.Stage.Open(root)
    shared: dict = {}
    first = Sdf.Layer.CreateAnonymous("first.usda")
    root.subLayerPaths = [first.identifier] + list(root.subLayerPaths)
    stage.SetEditTarget(Usd.EditTarget(first))
    a = standing.of(_ctx(stage, first, shared))
    # the first reader writes curves, an instancer with a mesh prototype and primvars on a mesh
    UsdGeom.BasisCurves.Define(stage, "/World/House/RuinIvy/P/Stems")
    UsdGeom.PointInstancer.Define(stage, "/World/House/RuinIvy/P/Leaves")
    _box(stage, "/World/House/RuinIvy/P/Leaves/Prototypes/Leaf", (0, 0, 0), (0.1, 0.1, 0.1))
    UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/World/Ground")).CreatePrimvar(
        "ruin:moss:rate", Sdf.ValueTypeNames.FloatArray).Set([0.1])
    second = Sdf.Layer.CreateAnonymous("second.usda")
    root.subLayerPaths = [second.identifier] + list(root.subLayerPaths)
    stage.SetEditTarget(Usd.EditTarget(second))
    assert standing.of(_ctx(stage, second, shared)) is a  # nothing changed the meshes: the same read
    # a layer that moves a mesh makes the next reader read again, and see the move
    UsdGeom.Xformable(stage.GetPrimAtPath("/World/Ground")).AddTranslateOp(opSuffix="quake").Set(Gf.Vec3d(0, 0, -1))
    third = Sdf.Layer.CreateAnonymous("third.usda")
    root.subLayerPaths = [third.identifier] + list(root.subLayerPaths)
    stage.SetEditTarget(Usd.EditTarget(third))
    b = standing.of(_ctx(stage, third, shared))
    assert b is not a
    assert b.triangles("rest", [0])[..., 2].min() == a.triangles("rest", [0])[..., 2].min() - 1.0


def test_the_run_record_books_the_shared_read_to_the_step_that_made_it(small_town, tmp_path):
    """The first processor to read the standing geometry pays for the read; the run record
    says how much of its seconds that was (``shared_seconds``), and the next reader, which
    gets the same read, pays nothing."""
    import json

    import ruinkit
    from ruin_test_processors import READERS
    from ruinkit.pipeline import run_record_path

    out = tmp_path / "out" / "ruin.usda"
    result = ruinkit.apply(small_town, out, processors=READERS)
    first, again = (s for s in result.steps if s.processor in READERS)
    assert 0 < first.shared_seconds <= first.seconds
    assert again.shared_seconds == 0
    stage = Usd.Stage.Open(str(out))
    world = stage.GetPrimAtPath("/World")
    assert world.GetAttribute("ruin:test:lookPieces").Get() == world.GetAttribute("ruin:test:lookagainPieces").Get() > 0
    record = {s["processor"]: s for s in json.loads(run_record_path(out).read_text())["steps"]}
    assert record["look"]["shared_seconds"] == round(first.shared_seconds, 4) > 0
    assert record["lookagain"]["shared_seconds"] == 0
