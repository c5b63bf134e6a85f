"""The preview's batched mesh read (ruinkit.preview.mesh_batch) gives the world-space triangles,
materials and colours of the composed stage: checked against plain UsdGeom reads and against
the prim-by-prim path, on a small ruin laid out as fracture + collapse (+ physics) layers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ruinkit.preview import sample_scenes

END = 48.0  # last time code of the stage below
CUBE = sample_scenes.CUBE_FACES


def _write_layered_ruin(folder) -> str:
    """Base scene + fracture, collapse and collapse.physics layers, as ``ruinkit apply`` lays them out.

    /World/Building/Wall (source, deactivated by the fracture layer) -> Wall_fragments (an Xform
    with the wall's own transform) holding three fragments with interior GeomSubsets, moss
    primvars on two, uvs on all; frag_0001 and frag_0002 fall after year 10; /World/Flag has
    time-sampled points (prim-by-prim path); /World/Hidden is invisible."""
    import ruinkit  # noqa: F401
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, Vt

    from ruinkit import tokens

    folder.mkdir(parents=True, exist_ok=True)
    base = Usd.Stage.CreateNew(str(folder / "base.usda"))
    UsdGeom.SetStageUpAxis(base, UsdGeom.Tokens.z)
    base.SetDefaultPrim(UsdGeom.Xform.Define(base, "/World").GetPrim())
    building = UsdGeom.Xform.Define(base, "/World/Building")
    building.AddTranslateOp().Set(Gf.Vec3d(1, 2, 0))
    building.AddRotateZOp().Set(30.0)
    wall = sample_scenes._mesh(base, "/World/Building/Wall", sample_scenes._box_points((0, 0, 0), (3, 0.3, 2)))
    wall.AddTranslateOp().Set(Gf.Vec3d(0.5, 0, 0))
    stone = sample_scenes._material(base, "/World/Looks/Stone", (0.6, 0.5, 0.4))
    sample_scenes._material(base, "/World/Looks/Inside", (0.3, 0.3, 0.3))
    sample_scenes._bind(wall.GetPrim(), stone)
    flag = UsdGeom.Mesh.Define(base, "/World/Flag")
    flag.CreateFaceVertexCountsAttr(Vt.IntArray([4]))
    flag.CreateFaceVertexIndicesAttr(Vt.IntArray([0, 1, 2, 3]))
    for t, z in ((0.0, 0.0), (END, 1.0)):
        flag.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(
            np.array([[5, 0, z], [6, 0, z], [6, 0, z + 1], [5, 0, z + 1]], np.float32)), t)
    sample_scenes._bind(flag.GetPrim(), stone)
    hidden = sample_scenes._mesh(base, "/World/Hidden", sample_scenes._cube_points(1, (9, 9, 9)))
    hidden.CreateVisibilityAttr(UsdGeom.Tokens.invisible)
    base.SetStartTimeCode(0)
    base.SetEndTimeCode(END)
    base.GetRootLayer().Save()

    fracture = Usd.Stage.CreateNew(str(folder / "fracture.usdc"))
    fracture.OverridePrim("/World/Building/Wall").SetActive(False)
    group = UsdGeom.Xform.Define(fracture, "/World/Building/Wall_fragments")
    group.AddTranslateOp().Set(Gf.Vec3d(0.5, 0, 0))
    st = np.tile(np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32), (6, 1))
    for i in range(3):
        centroid = (0.5 + i, 0.15, 1.0)
        frag = sample_scenes._mesh(fracture, f"/World/Building/Wall_fragments/frag_{i:04d}",
                                   sample_scenes._box_points((-0.5, -0.15, -1), (0.5, 0.15, 1)))
        prim = frag.GetPrim()
        prim.ApplyAPI(tokens.FRAGMENT_API)
        prim.CreateAttribute("xformOp:translate:fracture", Sdf.ValueTypeNames.Double3).Set(Gf.Vec3d(*centroid))
        frag.GetXformOpOrderAttr().Set(Vt.TokenArray(["xformOp:translate:fracture"]))
        binding = UsdShade.MaterialBindingAPI.Apply(prim)
        binding.Bind(UsdShade.Material(fracture.OverridePrim("/World/Looks/Stone")))
        subset = binding.CreateMaterialBindSubset("interior", Vt.IntArray([1, 4] if i != 1 else [0, 2, 5]))
        UsdShade.MaterialBindingAPI.Apply(subset.GetPrim()).Bind(
            UsdShade.Material(fracture.OverridePrim("/World/Looks/Inside")))
        UsdGeom.PrimvarsAPI(prim).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                UsdGeom.Tokens.faceVarying).Set(Vt.Vec2fArray.FromNumpy(st))
        if i == 0:  # moss coverage alone: mixed over the diffuse colours
            cov = UsdGeom.PrimvarsAPI(prim).CreatePrimvar("ruin:moss", Sdf.ValueTypeNames.FloatArray,
                                                          UsdGeom.Tokens.vertex)
            for t in (0.0, END):
                cov.Set(Vt.FloatArray.FromNumpy(np.full(8, t / END, np.float32)), t)
        if i == 2:  # mossy: time-sampled displayColor and coverage per point
            pvs = UsdGeom.PrimvarsAPI(prim)
            disp = pvs.CreatePrimvar("displayColor", Sdf.ValueTypeNames.Color3fArray, UsdGeom.Tokens.vertex)
            cov = pvs.CreatePrimvar("ruin:moss", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex)
            for t in (0.0, END):
                c = np.linspace(0, t / END, 8).astype(np.float32)
                cov.Set(Vt.FloatArray.FromNumpy(c), t)
                disp.Set(Vt.Vec3fArray.FromNumpy(np.stack([1 - c, c, c * 0.5], 1).astype(np.float32)), t)
    fracture.GetRootLayer().Save()

    collapse = Sdf.Layer.CreateNew(str(folder / "collapse.usdc"))
    order = ["xformOp:translate:fracture", "xformOp:translate:collapse", "xformOp:orient:collapse"]
    for i in (1, 2):
        spec = Sdf.CreatePrimInLayer(collapse, f"/World/Building/Wall_fragments/frag_{i:04d}")
        spec.specifier = Sdf.SpecifierOver
        move = Sdf.AttributeSpec(spec, "xformOp:translate:collapse", Sdf.ValueTypeNames.Double3)
        turn = Sdf.AttributeSpec(spec, "xformOp:orient:collapse", Sdf.ValueTypeNames.Quatf)
        Sdf.AttributeSpec(spec, "xformOpOrder", Sdf.ValueTypeNames.TokenArray,
                          Sdf.VariabilityUniform).default = Vt.TokenArray(order)
        for t, fall in ((0.0, 0.0), (10.0, 0.0), (30.0, 1.0), (END, 1.0)):
            collapse.SetTimeSample(move.path, t, Gf.Vec3d(0.3 * i * fall, -1.2 * fall, -0.8 * fall))
            angle = np.radians(70 * fall * i)
            collapse.SetTimeSample(turn.path, t, Gf.Quatf(float(np.cos(angle / 2)), 0, float(np.sin(angle / 2)), 0))
    collapse.Save()

    physics = Usd.Stage.CreateNew(str(folder / "collapse.physics.usdc"))
    physics.DefinePrim("/World/Building/RuinJoints", "Scope")
    physics.DefinePrim("/World/Building/RuinJoints/joint_0000", "PhysicsFixedJoint")
    physics.GetRootLayer().Save()

    root = Sdf.Layer.CreateNew(str(folder / "ruin.usda"))
    root.subLayerPaths = ["collapse.usdc", "collapse.physics.usdc", "fracture.usdc", "base.usda"]
    root.startTimeCode, root.endTimeCode = 0, END
    root.defaultPrim = "World"
    root.Save()
    return str(folder / "ruin.usda")


@pytest.fixture
def ruin(tmp_path):
    return _write_layered_ruin(tmp_path / "ruin")


def _plain_triangles(stage, time) -> dict:
    """{(prim path, material path): (t, 3, 3) world triangles} straight from UsdGeom, fan-
    triangulated face by face, for every visible Mesh prim."""
    from pxr import Usd, UsdGeom, UsdShade

    out: dict = {}
    tc = Usd.TimeCode(time)
    for prim in stage.Traverse():
        if not prim.IsA(UsdGeom.Mesh) or UsdGeom.Imageable(prim).ComputeVisibility(tc) == UsdGeom.Tokens.invisible:
            continue
        mesh = UsdGeom.Mesh(prim)
        points = np.array(mesh.GetPointsAttr().Get(tc), np.float64)
        world = np.array(mesh.ComputeLocalToWorldTransform(tc), np.float64)
        points = points @ world[:3, :3] + world[3, :3]
        counts = list(mesh.GetFaceVertexCountsAttr().Get(tc))
        indices = list(mesh.GetFaceVertexIndicesAttr().Get(tc))
        binding = UsdShade.MaterialBindingAPI(prim)
        face_material = [str(binding.ComputeBoundMaterial()[0].GetPath())] * len(counts)
        for subset in binding.GetMaterialBindSubsets():
            material = str(UsdShade.MaterialBindingAPI(subset.GetPrim()).ComputeBoundMaterial()[0].GetPath())
            for f in subset.GetIndicesAttr().Get():
                face_material[f] = material
        start = 0
        for f, n in enumerate(counts):
            face = indices[start:start + n]
            for k in range(1, n - 1):
                out.setdefault((str(prim.GetPath()), face_material[f]), []).append(
                    points[[face[0], face[k], face[k + 1]]])
            start += n
    return {key: np.array(tris) for key, tris in out.items()}


def _read_triangles(data) -> dict:
    return {(m.path.split(":")[0], m.material): m.points[m.triangles] for m in data.meshes if len(m.triangles)}


@pytest.mark.parametrize("time", [0.0, END])
def test_batched_read_gives_the_composed_world_triangles(ruin, time):
    from pxr import UsdGeom

    from ruinkit.preview.frames import open_ruin
    from ruinkit.preview.scene_data import SceneReader

    stage = open_ruin(ruin)
    reader = SceneReader(stage)
    got = _read_triangles(reader.read(time))
    want = _plain_triangles(stage, time)
    assert sorted(got) == sorted(want)
    for key, tris in want.items():
        assert got[key].shape == tris.shape, key
        assert np.allclose(got[key], tris, atol=1e-5), key
    # the fragments went through the batch, the deforming flag prim by prim
    assert "/World/Building/Wall_fragments/frag_0001" in reader._batch.index
    assert "/World/Flag" not in reader._batch.index and ("/World/Flag", "/World/Looks/Stone") in got
    # the stage really moves: frag_0002 has fallen and turned by the end
    frag = stage.GetPrimAtPath("/World/Building/Wall_fragments/frag_0002")
    lowest = got[(str(frag.GetPath()), "/World/Looks/Stone")][..., 2].min()
    assert (lowest < 0.0) == (time == END)
    assert not UsdGeom.Imageable(stage.GetPrimAtPath("/World/Building/Wall")).GetPrim().IsActive()


def test_batched_pieces_equal_the_prim_by_prim_path(ruin, tmp_path):
    """Every array of every piece, at two times, for the layered ruin and the tiny sample ruin
    (textures, time-sampled moss and displayColor, subsets)."""
    from pxr import Usd, UsdGeom

    from ruinkit.preview.frames import open_ruin
    from ruinkit.preview.scene_data import SceneReader

    tiny = tmp_path / "tiny" / "tiny.usda"
    sample_scenes.tiny_ruin(tiny)
    for path in (ruin, tiny):
        stage = open_ruin(path)
        reader = SceneReader(stage)
        for time in (0.0, END):
            data = reader.read(time)
            cache = UsdGeom.XformCache(Usd.TimeCode(time))
            expected = []
            for prim in reader._batch.prims:
                world = np.array(cache.GetLocalToWorldTransform(prim)).reshape(4, 4)
                expected += reader._mesh_pieces(prim, world, Usd.TimeCode(time))
            batched = [m for m in data.meshes if m.path.split(":")[0] in reader._batch.index]
            assert [m.path for m in batched] == [m.path for m in expected]
            assert len(batched) >= 4
            for got, want in zip(batched, expected):
                assert np.array_equal(got.triangles, want.triangles), got.path
                assert np.allclose(got.points, want.points, atol=1e-9), got.path
                assert np.array_equal(got.corner_colors, want.corner_colors), got.path
                for name in ("corner_uvs", "corner_moss"):
                    a, b = getattr(got, name), getattr(want, name)
                    assert (a is None) == (b is None) and (a is None or np.array_equal(a, b)), (got.path, name)
                assert (got.texture, got.material, got.diffuse, got.opacity) == \
                    (want.texture, want.material, want.diffuse, want.opacity), got.path
                assert np.array_equal(got.moss_color, want.moss_color), got.path
                assert np.shape(got.moss_color) == (3,), (got.path, got.moss_color)  # a colour, whatever its material
        if path == ruin:  # the mossy fragment shows its time-sampled displayColor (greener later)
            def green(time):
                (piece,) = [m for m in reader.read(time).meshes
                            if m.path == "/World/Building/Wall_fragments/frag_0002:Stone"]
                return piece.corner_colors[..., 1].mean()

            assert green(END) > green(0.0) + 0.2
            # frag_0000 has moss coverage alone: it is mixed over both of its pieces
            pieces = [m for m in reader.read(END).meshes if m.path.startswith("/World/Building/Wall_fragments/frag_0000")]
            assert len(pieces) == 2 and all(m.corner_moss is not None and m.corner_moss.min() == 1.0 for m in pieces)


def test_drawn_only_leaves_out_the_physics_layer(ruin, tmp_path):
    from pxr import Sdf

    from ruinkit.preview.frames import open_ruin, timeline_of
    from ruinkit.preview.scene_data import SceneReader

    full, drawn = open_ruin(ruin), open_ruin(ruin, drawn_only=True)
    assert full.GetPrimAtPath("/World/Building/RuinJoints/joint_0000")
    assert not drawn.GetPrimAtPath("/World/Building/RuinJoints")
    assert [layer.identifier for layer in drawn.GetLayerStack(includeSessionLayers=False)][1:] == \
        [layer.identifier for layer in full.GetLayerStack(includeSessionLayers=False) if "physics" not in
         layer.identifier][1:]
    assert timeline_of(drawn).years == timeline_of(full).years
    a, b = _read_triangles(SceneReader(full).read(END)), _read_triangles(SceneReader(drawn).read(END))
    assert sorted(a) == sorted(b) and all(np.array_equal(a[k], b[k]) for k in a)
    # sublayer offsets stay with their layers
    root = Sdf.Layer.FindOrOpen(ruin)
    root.subLayerOffsets[0] = Sdf.LayerOffset(2.0)  # collapse
    root.subLayerOffsets[3] = Sdf.LayerOffset(0.0, 2.0)  # base
    root.Save()
    copy = open_ruin(ruin, drawn_only=True).GetRootLayer()
    assert [Path(p).name for p in copy.subLayerPaths] == ["collapse.usdc", "fracture.usdc", "base.usda"]
    assert list(copy.subLayerOffsets) == [Sdf.LayerOffset(2.0), Sdf.LayerOffset(), Sdf.LayerOffset(0.0, 2.0)]
    # a root layer with prims of its own is opened as it is
    Sdf.CreatePrimInLayer(root, "/World/Extra")
    root.Save()
    assert open_ruin(ruin, drawn_only=True).GetPrimAtPath("/World/Building/RuinJoints/joint_0000")


def test_bad_topology_names_the_prim(tmp_path):
    import ruinkit  # noqa: F401
    from pxr import Usd, Vt

    from ruinkit.errors import RuinkitError
    from ruinkit.preview.scene_data import SceneReader

    stage = Usd.Stage.CreateInMemory()
    sample_scenes._mesh(stage, "/World/Good", sample_scenes._cube_points())
    bad = sample_scenes._mesh(stage, "/World/Bad", sample_scenes._cube_points())
    bad.GetFaceVertexIndicesAttr().Set(Vt.IntArray([int(i) for f in CUBE for i in f][:-1] + [8]))
    with pytest.raises(RuinkitError, match="/World/Bad: faceVertexCounts/faceVertexIndices"):
        SceneReader(stage).read(0.0)


def test_picture_without_physics_is_the_same(ruin):
    from ruinkit.errors import RuinkitError
    from ruinkit.preview.frames import FrameRenderer, open_ruin, timeline_of
    from ruinkit.preview.render import create_context

    try:
        create_context().release()
    except RuinkitError as exc:
        pytest.skip(f"no headless OpenGL here: {exc}")
    images = []
    for drawn_only in (False, True):
        stage = open_ruin(ruin, drawn_only=drawn_only)
        end = timeline_of(stage).years  # the fragments have fallen
        fr = FrameRenderer(stage, (160, 90), samples=0, frame_years=[end])
        try:
            images.append(fr.frame(end).image)
        finally:
            fr.close()
    assert images[0].std() > 5  # something is drawn
    assert np.array_equal(images[0], images[1])
