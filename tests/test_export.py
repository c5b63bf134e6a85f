"""Export: glTF/OBJ at a year carry that year's fragment transforms; flattened USD keeps the
prims and (baked or kept) samples; usdz packs textures; bad input fails clearly."""

from __future__ import annotations

import numpy as np
import pytest

from ruinkit.preview import sample_scenes

Z_TO_Y = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float)


@pytest.fixture
def tiny(tmp_path):
    sample_scenes.tiny_ruin(tmp_path / "src" / "tiny.usda")
    return tmp_path / "src" / "tiny.usda"


def _expected(stage, tc):
    """World points of every untextured, non-instanced mesh at ``tc``, straight from usd-core."""
    from pxr import Usd, UsdGeom

    out = {}
    for prim in stage.Traverse():
        if prim.IsA(UsdGeom.Mesh) and "Prototypes" not in str(prim.GetPath()) and "Textured" not in prim.GetName():
            pts = np.array(UsdGeom.Mesh(prim).GetPointsAttr().Get(Usd.TimeCode(tc)), float)
            m = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode(tc)))
            out[str(prim.GetPath())] = (pts @ m[:3, :3] + m[3, :3]) @ Z_TO_Y
    return out


def _arr(value) -> np.ndarray:
    """A USD value as floats (quaternions as w, x, y, z)."""
    from pxr import Gf

    quats = (Gf.Quatf, Gf.Quatd, Gf.Quath)
    if isinstance(value, quats):
        return np.array([value.GetReal(), *value.GetImaginary()], float)
    try:
        items = list(value)
    except TypeError:
        return np.asarray(value, float)
    if items and isinstance(items[0], quats):
        return np.array([_arr(q) for q in items])
    return np.asarray(value, float)


def _parse_obj(path):
    """{object name: (n, 3) vertices} from an OBJ's ``o`` groups (a reader independent of trimesh)."""
    objects, name, verts = {}, None, []
    for line in path.read_text().splitlines():
        if line.startswith("o "):
            if name is not None:
                objects[name] = np.array(verts)
            name, verts = line[2:].strip(), []
        elif line.startswith("v "):
            verts.append([float(x) for x in line.split()[1:4]])
    if name is not None:
        objects[name] = np.array(verts)
    return objects


@pytest.mark.parametrize("suffix", [".glb", ".gltf"])
def test_gltf_has_fragment_transforms_of_that_year(tiny, tmp_path, suffix):
    import trimesh

    from ruinkit.preview.export import export
    from ruinkit.preview.frames import open_ruin

    stage = open_ruin(tiny)
    out = tmp_path / "out" / f"ruin{suffix}"
    export(tiny, out, year=30)
    scene = trimesh.load(out, process=False)
    expected = _expected(stage, 30 * 48 / 50)
    moved = _expected(stage, 0.0)
    for path, pts in expected.items():
        geom = scene.geometry[path]
        assert len(geom.vertices) == len(pts), path
        assert np.allclose(geom.bounds, [pts.min(0), pts.max(0)], atol=1e-5), path
    # fragment 1 broke in year 10 and lies elsewhere by year 30; fragment 0 stands
    f1, f0 = "/World/Building/Wall_fragments/frag_0001", "/World/Building/Wall_fragments/frag_0000"
    assert not np.allclose(expected[f1], moved[f1], atol=1e-3)
    assert np.allclose(expected[f0], moved[f0])
    # textured wall: texture packed, uv per corner
    wall = scene.geometry["/World/Building/TexturedWall"]
    assert wall.visual.material.baseColorTexture is not None and wall.visual.uv.shape == (36, 2)
    # leaves and ivy stems come along as geometry
    assert any("Leaves" in k for k in scene.geometry) and "/World/Ivy/Stems" in scene.geometry
    # materials: the brick colour survives
    frag = scene.geometry[f0].visual.material
    assert np.allclose(np.asarray(frag.baseColorFactor[:3]) / (255 if np.max(frag.baseColorFactor) > 1 else 1),
                       [0.6, 0.3, 0.2], atol=0.01)


def test_obj_has_fragment_transforms_and_materials(tiny, tmp_path):
    import trimesh

    from ruinkit.preview.export import export
    from ruinkit.preview.frames import open_ruin

    stage = open_ruin(tiny)
    out = tmp_path / "out" / "ruin.obj"
    result = export(tiny, out, year=50)
    objects = _parse_obj(out)
    expected = _expected(stage, 48.0)
    for path, pts in expected.items():
        assert objects[path].shape == pts.shape, path
        assert np.allclose(objects[path], pts, atol=1e-6), path  # same points, same order
    mtl = (out.parent / "ruin.mtl").read_text()
    assert "newmtl Brick" in mtl and "Kd 0.6" in mtl and "map_Kd" in mtl
    loaded = trimesh.load(out, process=False)
    assert sum(len(g.vertices) for g in loaded.geometry.values()) >= sum(len(p) for p in expected.values())
    all_pts = np.concatenate(list(expected.values()))
    assert np.all(loaded.bounds[0] <= all_pts.min(0) + 1e-6) and np.all(loaded.bounds[1] >= all_pts.max(0) - 1e-6)
    assert result.nodes == len(objects)


def test_flattened_usd_is_static_at_the_year(tiny, tmp_path):
    from pxr import Usd

    from ruinkit.preview.export import export
    from ruinkit.preview.frames import open_ruin

    stage = open_ruin(tiny)
    out = tmp_path / "out" / "ruin.usda"
    export(tiny, out, year=25)
    flat = Usd.Stage.Open(str(out))
    src_prims = [str(p.GetPath()) for p in stage.Traverse()]
    assert [str(p.GetPath()) for p in flat.Traverse()] == src_prims
    tc = Usd.TimeCode(24.0)
    sampled = 0
    for prim in stage.Traverse():
        for attr in prim.GetAttributes():
            other = flat.GetPrimAtPath(prim.GetPath()).GetAttribute(attr.GetName())
            assert other, attr.GetPath()
            assert not other.GetNumTimeSamples(), attr.GetPath()
            if attr.GetNumTimeSamples():
                sampled += 1
                a, b = attr.Get(tc), other.Get()
                assert np.allclose(_arr(a), _arr(b), atol=1e-6), attr.GetPath()
    assert sampled >= 8
    # the texture reference still resolves from the exported file
    tex = flat.GetAttributeAtPath("/World/Looks/Checker/Texture.inputs:file").Get()
    assert tex.resolvedPath.endswith("checker.png")


def test_flattened_usd_animated_keeps_samples(tiny, tmp_path):
    from pxr import Usd

    from ruinkit.preview.export import export
    from ruinkit.preview.frames import open_ruin

    stage = open_ruin(tiny)
    out = tmp_path / "ruin_anim.usdc"
    export(tiny, out, animated=True)
    flat = Usd.Stage.Open(str(out))
    assert [str(p.GetPath()) for p in flat.Traverse()] == [str(p.GetPath()) for p in stage.Traverse()]
    for prim in stage.Traverse():
        for attr in prim.GetAttributes():
            times = attr.GetTimeSamples()
            other = flat.GetAttributeAtPath(attr.GetPath())
            assert other.GetTimeSamples() == times, attr.GetPath()
            for t in times:
                assert np.allclose(_arr(attr.Get(t)), _arr(other.Get(t))), (attr.GetPath(), t)
    assert flat.GetEndTimeCode() == stage.GetEndTimeCode()


def test_usdz_packs_textures(tiny, tmp_path):
    import zipfile

    from pxr import Usd

    from ruinkit.preview.export import export

    out = tmp_path / "ruin.usdz"
    export(tiny, out, year=10)
    names = zipfile.ZipFile(out).namelist()
    assert names[0].endswith(".usdc") and any(n.endswith("checker.png") for n in names)
    stage = Usd.Stage.Open(str(out))
    tex = stage.GetAttributeAtPath("/World/Looks/Checker/Texture.inputs:file").Get()
    assert "ruin.usdz[" in tex.resolvedPath


@pytest.mark.parametrize("argv, message", [
    (["-o", "{tmp}/x.fbx"], "unknown export type '.fbx'"),
    (["-o", "{tmp}/x"], "unknown export type"),
    (["-o", "{tmp}/x.glb", "--time", "51"], "outside the ruin's timeline"),
    (["-o", "{tmp}/x.glb", "--animated"], "--animated needs a USD output"),
    (["-o", "{tmp}/x.usda", "--animated", "--time", "3"], "leave out --time"),
    (["-o", "{tmp}/blocker/x.usda"], "cannot write"),
])
def test_export_bad_input(tiny, tmp_path, capsys, argv, message):
    from ruinkit.cli import main

    (tmp_path / "blocker").write_text("a file, not a folder")
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    rc = main(["export", str(tiny), *argv])
    err = capsys.readouterr().err
    assert rc == 1 and message in err and err.count("\n") == 1
    assert not [p for p in tmp_path.iterdir() if p.name.startswith("x")]


def test_export_empty_stage(tmp_path, capsys):
    from ruinkit.cli import main

    empty = tmp_path / "empty.usda"
    empty.write_text("#usda 1.0\n")
    assert main(["export", str(empty), "-o", str(tmp_path / "e.glb")]) == 1
    assert "nothing to export" in capsys.readouterr().err
    assert not (tmp_path / "e.glb").exists()


@pytest.fixture
def sampled_texture_ruin(tmp_path):
    """The tiny ruin under a root whose sublayer (in another folder) time-samples a texture
    file with paths relative to itself, as the moss processor's baked textures are."""
    from pxr import Sdf

    from ruinkit.preview.sample_scenes import write_checker_png

    src = tmp_path / "src"
    sample_scenes.tiny_ruin(src / "tiny.usda")
    layers = src / "ruin_layers"
    write_checker_png(layers / "baked" / "early.png", colors=((1, 0, 0), (0, 0, 0)))
    write_checker_png(layers / "baked" / "late.png", colors=((0, 1, 0), (0, 0, 0)))
    over = Sdf.Layer.CreateNew(str(layers / "moss.usda"))
    path = Sdf.Path("/World/Looks/Checker/Texture.inputs:file")
    spec = Sdf.CreatePrimInLayer(over, path.GetPrimPath())
    attr = Sdf.AttributeSpec(spec, "inputs:file", Sdf.ValueTypeNames.Asset)
    over.SetTimeSample(attr.path, 0.0, Sdf.AssetPath("./baked/early.png"))
    over.SetTimeSample(attr.path, 24.0, Sdf.AssetPath("./baked/late.png"))
    over.Save()
    root = Sdf.Layer.CreateNew(str(src / "ruin.usda"))
    base = Sdf.Layer.FindOrOpen(str(src / "tiny.usda"))
    root.subLayerPaths = ["./ruin_layers/moss.usda", "./tiny.usda"]
    root.customLayerData = base.customLayerData
    root.timeCodesPerSecond = base.timeCodesPerSecond
    root.startTimeCode, root.endTimeCode = 0, 48
    root.Save()
    return src / "ruin.usda"


@pytest.mark.parametrize("name", ["static.usda", "static.usdz"])
def test_time_sampled_textures_resolve_after_export(sampled_texture_ruin, tmp_path, name):
    from pxr import Usd

    from ruinkit.preview.export import export

    out = tmp_path / "elsewhere" / name
    export(sampled_texture_ruin, out, year=40)
    stage = Usd.Stage.Open(str(out))
    tex = stage.GetAttributeAtPath("/World/Looks/Checker/Texture.inputs:file").Get()
    assert tex.resolvedPath and "late.png" in tex.resolvedPath
    if name.endswith(".usdz"):
        import zipfile

        assert any(n.endswith("late.png") for n in zipfile.ZipFile(out).namelist())


def test_time_sampled_textures_resolve_in_animated_export(sampled_texture_ruin, tmp_path):
    from pxr import Usd

    from ruinkit.preview.export import export

    out = tmp_path / "elsewhere" / "anim.usdc"
    export(sampled_texture_ruin, out, animated=True)
    stage = Usd.Stage.Open(str(out))
    attr = stage.GetAttributeAtPath("/World/Looks/Checker/Texture.inputs:file")
    assert attr.GetTimeSamples() == [0.0, 24.0]
    assert "early.png" in attr.Get(0).resolvedPath and "late.png" in attr.Get(30).resolvedPath


@pytest.mark.parametrize("animated", [False, True])
def test_exported_usd_holds_no_absolute_asset_paths(sampled_texture_ruin, tmp_path, animated):
    """Textures outside the output folder are linked by relative paths: the file moves with
    the scene's folder, and names no path of the machine that wrote it."""
    import os
    import shutil

    from pxr import Sdf, Usd, UsdUtils

    from ruinkit.preview.export import export

    out = tmp_path / "elsewhere" / "flat.usda"
    export(sampled_texture_ruin, out, **({"animated": True} if animated else {"year": 40}))
    paths = []
    UsdUtils.ModifyAssetPaths(Sdf.Layer.FindOrOpen(str(out)), lambda p: paths.append(p) or p)
    assert paths and not any(os.path.isabs(p) for p in paths), paths
    shutil.move(str(tmp_path), str(tmp_path.parent / (tmp_path.name + "_moved")))  # both folders move
    moved = tmp_path.parent / (tmp_path.name + "_moved") / "elsewhere" / "flat.usda"
    stage = Usd.Stage.Open(str(moved))
    tex = stage.GetAttributeAtPath("/World/Looks/Checker/Texture.inputs:file").Get(30)
    assert "late.png" in tex.resolvedPath and os.path.exists(tex.resolvedPath)
