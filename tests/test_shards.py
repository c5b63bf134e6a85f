"""Payload shards: per-building content in per-block files, the composed ruin unchanged."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from pxr import Sdf, Usd, UsdGeom, UsdShade

import ruinkit
from ruinkit.pipeline import layers_dir, run_record_path
from ruinkit.processor import Processor

from conftest import write_small_town
from ruin_test_processors import Lift, Wreck

PROCS = {"wreck": Wreck, "lift": Lift}


def composed(stage: Usd.Stage) -> dict:
    """Every prim's type, active state, kind, relationship targets and attribute values at the
    default time and every authored sample time: what a viewer or a pipeline reads."""
    out = {}
    for prim in stage.TraverseAll():
        key = str(prim.GetPath())
        out[key] = ("prim", prim.GetTypeName(), prim.IsActive(), Usd.ModelAPI(prim).GetKind(), prim.IsDefined())
        for prop in prim.GetProperties():
            pk = str(prop.GetPath())
            if isinstance(prop, Usd.Relationship):
                out[pk] = ("rel", tuple(prop.GetTargets()))
                continue
            times = prop.GetTimeSamples()
            out[pk] = ("attr", prop.Get(), tuple(times), tuple(_plain(prop.Get(t)) for t in times))
    return {k: _plain(v) for k, v in out.items()}


def _plain(v):
    if isinstance(v, tuple):
        return tuple(_plain(x) for x in v)
    try:
        return tuple(map(tuple, v)) if hasattr(v, "__len__") and len(v) and hasattr(v[0], "__len__") else v
    except TypeError:
        return v


def _ruin(scene, out, shards, **kw):
    kw.setdefault("block_distance", 1.0)  # the houses are 3 m apart: one block each
    return ruinkit.apply(scene, out, processors=PROCS, shards=shards, **kw)


def _tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_sharded_ruin_composes_exactly_as_the_unsharded_one(small_town, tmp_path):
    flat = tmp_path / "flat" / "town.ruin.usda"
    sharded = tmp_path / "sharded" / "town.ruin.usda"
    _ruin(small_town, flat, "none")
    result = _ruin(small_town, sharded, "block")
    assert result.shards == "block"
    a, b = composed(Usd.Stage.Open(str(flat))), composed(Usd.Stage.Open(str(sharded)))
    assert a.keys() == b.keys()
    assert a == b
    assert len(a) > 40
    files = sorted(p.relative_to(layers_dir(sharded)).as_posix() for p in layers_dir(sharded).rglob("*.usdc"))
    blocks = [blk.name for blk in result.blocks]
    assert len(blocks) == 2
    assert files == sorted(["lift.usdc", "wreck.usdc", "wreck.physics.usdc"]
                           + [f"{stem}/{blk}.usdc" for stem in ("lift", "wreck", "wreck.physics") for blk in blocks])
    record = json.loads(run_record_path(sharded).read_text())
    assert record["shards"] == "block"
    assert [len(s["shards"]) for s in record["steps"]] == [2, 4]  # lift; wreck + wreck.physics


def test_what_moves_and_what_stays(small_town, tmp_path):
    out = tmp_path / "out" / "town.ruin.usda"
    result = _ruin(small_town, out, "block")
    main = Sdf.Layer.FindOrOpen(str(layers_dir(out) / "wreck.usdc"))
    house = main.GetPrimAtPath("/World/House_0")
    blk = result.blocks.of("/World/House_0").name
    assert [p.assetPath for p in house.payloadList.prependedItems] == [f"./wreck/{blk}.usdc"]
    # the roof's points override a value the base authors: payloads are weaker, so it stays
    assert main.GetAttributeAtPath("/World/House_0/Roof.points") is not None
    # the relationship to the site-level bench leaves the building: it stays, and is reported
    assert main.GetRelationshipAtPath("/World/House_0/Debris.ruin:test:site") is not None
    assert sorted(result.leaks) == ["/World/House_0/Debris.ruin:test:site -> /World/Bench",
                                    "/World/House_1/Debris.ruin:test:site -> /World/Bench"]
    assert any("outside their building" in n for n in result.notes)
    # site-level content stays in the layer
    assert main.GetPrimAtPath("/World/RuinVegetation").specifier == Sdf.SpecifierDef
    # new prims, their values and the door's active = false moved
    assert main.GetAttributeAtPath("/World/House_0/Debris/Piece.points") is None
    assert not main.GetPrimAtPath("/World/House_0/Door")
    shard = Sdf.Layer.FindOrOpen(str(layers_dir(out) / "wreck" / f"{blk}.usdc"))
    assert shard.GetPrimAtPath("/World/House_0/Door").GetInfo("active") is False
    assert shard.GetPrimAtPath("/World/House_0/Debris").specifier == Sdf.SpecifierDef
    assert shard.GetPrimAtPath("/World/House_0/Debris").typeName == "Xform"
    assert shard.timeCodesPerSecond == main.timeCodesPerSecond  # not retimed as 24 fps
    assert shard.defaultPrim == "World" and shard.customLayerData["ruinkit"]["block"] == blk
    # the shard holds only its block's building
    assert not shard.GetPrimAtPath("/World/House_1")


def test_unloaded_buildings_hold_nothing_of_the_ruin_and_one_block_loads(small_town, tmp_path):
    """Unloaded, a building composes as the base made it (the ruin's opinions are all in the
    payload, but for what must stay strong); USD's default traversal, and so a viewer, skips
    an unloaded prim and its descendants altogether (documented in scale.md)."""
    out = tmp_path / "out" / "town.ruin.usda"
    result = _ruin(small_town, out, "block")
    stage = Usd.Stage.Open(str(out), load=Usd.Stage.LoadNone)
    house = stage.GetPrimAtPath("/World/House_0")
    assert not house.IsLoaded() and not house.GetChildren()  # the default predicate: not drawn
    assert not stage.GetPrimAtPath("/World/House_0/Debris").IsDefined()
    assert stage.GetPrimAtPath("/World/House_0/Door").IsActive()  # composed intact
    assert stage.GetPrimAtPath("/World/RuinVegetation").IsDefined()  # site level: no payload
    blk = result.blocks.of("/World/House_0")
    stage.LoadAndUnload(list(blk.buildings), [])
    assert stage.GetPrimAtPath("/World/House_0/Debris/Piece").IsDefined()
    assert not stage.GetPrimAtPath("/World/House_0/Door").IsActive()
    assert not stage.GetPrimAtPath("/World/House_1/Debris").IsDefined()  # the other block stays unloaded
    # its joints (physics sublayer, shard of their own) resolve inside the building
    joint = stage.GetPrimAtPath("/World/House_0/Debris/Joints/J0")
    assert joint.GetRelationship("physics:body0").GetTargets() == [Sdf.Path("/World/House_0/Debris/Piece")]


def test_shards_are_byte_identical_for_the_same_input_and_mutes_and_retiming_hold(small_town, tmp_path):
    one, two = tmp_path / "1" / "r.usda", tmp_path / "2" / "r.usda"
    _ruin(small_town, one, "block", seed=3)
    _ruin(small_town, two, "block", seed=3)
    assert _tree(layers_dir(one)) == _tree(layers_dir(two))
    flat = tmp_path / "flat" / "r.usda"
    _ruin(small_town, flat, "none", seed=3)
    # muting a processor layer takes its shards with it; retiming it retimes them
    for mute in ("wreck.usdc", "lift.usdc"):
        s1, s2 = Usd.Stage.Open(str(one)), Usd.Stage.Open(str(flat))
        for st, out in ((s1, one), (s2, flat)):
            st.MuteLayer(str(layers_dir(out) / mute))
        assert composed(s1) == composed(s2), mute
    views = []
    for out in (one, flat):
        root = Sdf.Layer.CreateAnonymous("view.usda")
        root.subLayerPaths = [str(out)]
        root.subLayerOffsets[0] = Sdf.LayerOffset(offset=12.0, scale=2.0)
        views.append(composed(Usd.Stage.Open(root)))
    assert views[0] == views[1]


def test_only_rerun_keeps_the_other_layers_shards_and_replaces_its_own(small_town, tmp_path):
    out = tmp_path / "out" / "r.usda"
    _ruin(small_town, out, "block")
    flat = tmp_path / "flat" / "r.usda"
    _ruin(small_town, flat, "none", settings={"lift": {"height": 3.0}})
    _ruin(small_town, out, "block", only=["lift"], settings={"lift": {"height": 3.0}})
    assert composed(Usd.Stage.Open(str(out))) == composed(Usd.Stage.Open(str(flat)))
    assert (layers_dir(out) / "wreck").is_dir()


def test_auto_keeps_small_scenes_in_one_file_per_layer(tmp_path):
    scene = write_small_town(tmp_path / "scene" / "town.usda", buildings=3)
    out = tmp_path / "out" / "r.usda"
    result = _ruin(scene, out, "auto")
    assert result.shards == "none"
    assert not [p for p in layers_dir(out).iterdir() if p.is_dir()]
    stage = Usd.Stage.Open(str(out))
    assert UsdGeom.Mesh(stage.GetPrimAtPath("/World/House_2/Debris/Piece")).GetPointsAttr().GetTimeSamples()


def test_inspect_validate_package_export_and_render_read_the_shards(small_town, tmp_path):
    from ruinkit.inspection import inspect_ruin
    from ruinkit.package import package
    from ruinkit.preview.export import export, scene_meshes
    from ruinkit.preview.frames import open_ruin
    from ruinkit.validation import validate_stage

    flat, sharded = tmp_path / "flat" / "r.usda", tmp_path / "sharded" / "r.usda"
    _ruin(small_town, flat, "none")
    _ruin(small_town, sharded, "block")
    # inspect counts what the shards hold under their layer
    a, b = inspect_ruin(flat).layers, inspect_ruin(sharded).layers
    for x, y in zip(a, b):
        assert (x.path, x.prims_defined, x.time_sampled_attributes, x.time_samples, x.types) == \
            (y.path, y.prims_defined, y.time_sampled_attributes, y.time_samples, y.types)
    assert [y.shards for y in b] == [2, 2, 2, 0]
    assert sorted(map(str, validate_stage(Usd.Stage.Open(str(flat))))) == \
        sorted(map(str, validate_stage(Usd.Stage.Open(str(sharded)))))
    want = composed(Usd.Stage.Open(str(flat)))
    # package: copied (moved elsewhere, shards travel along) and flattened
    copied = package(sharded, tmp_path / "pkg" / "deeper" / "copy")
    moved = tmp_path / "elsewhere"
    copied.output.rename(moved)
    assert any(p.startswith(("r_layers/wreck/", "wreck/")) or "/wreck/block_" in p for p in copied.layers)
    assert composed(Usd.Stage.Open(str(moved / copied.layers[0]))) == want
    flattened = package(sharded, tmp_path / "pkg" / "flat", mode="flatten")
    fstage = Usd.Stage.Open(str(flattened.output / flattened.layers[0]))
    assert fstage.GetPrimAtPath("/World/House_0/Debris/Piece").IsDefined()
    reference = package(flat, tmp_path / "pkg" / "flat-none", mode="flatten")
    assert composed(fstage) == composed(Usd.Stage.Open(str(reference.output / reference.layers[0])))
    # export and render draw the same meshes
    for out in (flat, sharded):
        export(out, tmp_path / f"{out.parent.name}.usda", year=25)
    assert (tmp_path / "flat.usda").read_text().count("def ") == (tmp_path / "sharded.usda").read_text().count("def ")
    t = 5.0

    def drawn(path):
        return sorted((name, len(np.asarray(m.vertices))) for name, m in scene_meshes(open_ruin(path, drawn_only=True), t))

    assert drawn(flat) == drawn(sharded) and len(drawn(flat)) > 8


def test_shards_are_byte_identical_across_processes(small_town, tmp_path):
    """The second process has its heap laid out otherwise and USD on all its threads: shards
    authored in address order (``Sdf.CopySpec``) would differ; ours are field by field, sorted."""
    import os
    import subprocess
    import sys

    tests = str(Path(__file__).resolve().parent)
    code = ("import sys, ruinkit; from ruin_test_processors import Lift, Wreck; "
            "ruinkit.apply(sys.argv[1], sys.argv[2], processors={'wreck': Wreck, 'lift': Lift}, "
            "shards='block', block_distance=1.0, seed=5)")
    trees = []
    for name, env in (("a", {}), ("b", {"MALLOC_MMAP_THRESHOLD_": "0", "PXR_WORK_THREAD_LIMIT": "0"})):
        out = tmp_path / name / "r.usda"
        env = {**os.environ, **env, "PYTHONPATH": os.pathsep.join([tests, os.environ.get("PYTHONPATH", "")])}
        subprocess.run([sys.executable, "-c", code, str(small_town), str(out)], check=True, timeout=300, env=env)
        trees.append(_tree(layers_dir(out)))
    assert len([f for f in trees[0] if "/block_" in f]) == 6
    assert trees[0] == trees[1]


def test_an_op_order_the_base_authors_keeps_its_ops_in_the_layer(tmp_path):
    """The base authors the wall's xformOpOrder, so the processor's longer order must stay in
    its (strong) layer; the op it names stays with it, so unloaded nothing points at an
    attribute of an unloaded shard, and loaded the wall falls as without shards."""
    scene = write_small_town(tmp_path / "scene" / "town.usda")
    stage = Usd.Stage.Open(str(scene))
    for i in range(2):
        UsdGeom.Xformable(stage.GetPrimAtPath(f"/World/House_{i}/Wall_South")).AddTranslateOp().Set((0.0, 0.0, 0.0))
    stage.GetRootLayer().Save()
    flat, sharded = tmp_path / "flat" / "r.usda", tmp_path / "sharded" / "r.usda"
    _ruin(scene, flat, "none")
    _ruin(scene, sharded, "block")
    assert composed(Usd.Stage.Open(str(flat))) == composed(Usd.Stage.Open(str(sharded)))
    main = Sdf.Layer.FindOrOpen(str(layers_dir(sharded) / "wreck.usdc"))
    assert main.GetAttributeAtPath("/World/House_0/Wall_South.xformOp:translate:wreck") is not None
    unloaded = Usd.Stage.Open(str(sharded), load=Usd.Stage.LoadNone)
    wall = UsdGeom.Xformable(unloaded.GetPrimAtPath("/World/House_0/Wall_South"))
    assert [op.GetOpName() for op in wall.GetOrderedXformOps()] == ["xformOp:translate", "xformOp:translate:wreck"]


class Looks(Processor):
    """Gives each building a textured material of its own, as fracture's interiors and moss do."""

    name = "looks"
    version = "1"

    def run(self, ctx):
        tex = ctx.output_dir / "looks_textures" / "t.png"
        tex.parent.mkdir(parents=True, exist_ok=True)
        tex.write_bytes(b"\x89PNG not read here")
        layer = ctx.layer

        def define(path, type_name):
            spec = Sdf.CreatePrimInLayer(layer, path)
            spec.specifier, spec.typeName = Sdf.SpecifierDef, type_name
            return spec

        def attr(spec, name, type_name, value, uniform=False):
            a = Sdf.AttributeSpec(spec, name, type_name, Sdf.VariabilityUniform if uniform else Sdf.VariabilityVarying)
            if value is not None:
                a.default = value
            return a

        for b in ctx.scene.buildings:
            mat = f"{b.path}/RuinMaterials/Look"
            define(f"{b.path}/RuinMaterials", "Scope")
            m = define(mat, "Material")
            surf = define(f"{mat}/Surface", "Shader")
            attr(surf, "info:id", Sdf.ValueTypeNames.Token, "UsdPreviewSurface", uniform=True)
            out = attr(surf, "outputs:surface", Sdf.ValueTypeNames.Token, None)
            tex_spec = define(f"{mat}/Texture", "Shader")
            attr(tex_spec, "info:id", Sdf.ValueTypeNames.Token, "UsdUVTexture", uniform=True)
            attr(tex_spec, "inputs:file", Sdf.ValueTypeNames.Asset, Sdf.AssetPath("looks_textures/t.png"))
            rgb = attr(tex_spec, "outputs:rgb", Sdf.ValueTypeNames.Float3, None)
            attr(surf, "inputs:diffuseColor", Sdf.ValueTypeNames.Color3f, None).connectionPathList.Prepend(rgb.path)
            attr(m, "outputs:surface", Sdf.ValueTypeNames.Token, None).connectionPathList.Prepend(out.path)


def test_shaders_and_textures_in_shards_read_as_in_the_flat_ruin(small_town, tmp_path):
    """A shader's info:id is a token C++ readers (renderers, NVIDIA's validator) read typed, and a
    texture path is anchored at the layer that holds it: both must survive the move to a shard
    one folder down (a copied default once turned tokens into strings, and textures pointed
    beside the shard)."""
    looks = {"looks": Looks}
    flat, sharded = tmp_path / "flat" / "r.usda", tmp_path / "sharded" / "r.usda"
    ruinkit.apply(small_town, flat, processors=looks, shards="none", block_distance=1.0)
    ruinkit.apply(small_town, sharded, processors=looks, shards="block", block_distance=1.0)
    assert list((layers_dir(sharded) / "looks").glob("*.usdc"))  # the looks did move
    a, b = Usd.Stage.Open(str(flat)), Usd.Stage.Open(str(sharded))
    shaders = [p for p in b.Traverse() if p.IsA(UsdShade.Shader)]
    assert len(shaders) == 4
    for prim in shaders:
        path = prim.GetPath()
        assert prim.GetPrimStack()[0].layer.identifier.endswith(".usdc")
        assert "/looks/" in prim.GetPrimStack()[0].layer.identifier
        assert UsdShade.Shader(prim).GetShaderId() == UsdShade.Shader(a.GetPrimAtPath(path)).GetShaderId()
        assert UsdShade.Shader(prim).GetShaderId() in ("UsdPreviewSurface", "UsdUVTexture")
        file = prim.GetAttribute("inputs:file")
        if file:
            resolved = file.Get().resolvedPath
            assert resolved and Path(resolved).is_file()
            flat_file = Path(a.GetPrimAtPath(path).GetAttribute("inputs:file").Get().resolvedPath)
            assert Path(resolved).relative_to(sharded.parent) == flat_file.relative_to(flat.parent)
