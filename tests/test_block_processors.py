"""Ivy and moss as block processors: with shards, each block's ivy and moss grow in that block's
job; the site's own ivy roots (outside every building) are grown once, by the block nearest to
them; each block's baked moss textures are its own files."""

from __future__ import annotations

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade

import ruinkit
from ruinkit.pipeline import layers_dir
from ruinkit.preview import moss_mask
from pathlib import Path

from conftest import write_small_town

SETTINGS = {"ivy": {"autoRoots": False, "maxLength": 1.5, "sampleYears": 10.0}}


def _scene(tmp_path):
    """Two houses 3 m apart (two blocks at a block distance of 1 m); two site roots of the same
    name, one by each house; one root of the user's under the first house."""
    path = write_small_town(tmp_path / "scene" / "town.usda")
    stage = Usd.Stage.Open(str(path))
    for parent, pos in (("/World/West", (-0.2, 0.15, 0.05)), ("/World/East", (13.2, 0.15, 0.05)),
                        ("/World/House_0", (2.5, -0.2, 0.05))):
        if not stage.GetPrimAtPath(parent):
            UsdGeom.Xform.Define(stage, parent)
        name = "Vine" if parent == "/World/House_0" else "Root"
        root = UsdGeom.Xform.Define(stage, f"{parent}/{name}")
        root.AddTranslateOp().Set(Gf.Vec3d(*pos))
        root.GetPrim().AddAppliedSchema("RuinIvyAPI")
    stage.GetRootLayer().Save()
    return path


def _plants(stage):
    return {str(p.GetPath()): p for p in stage.Traverse()
            if p.IsA(UsdGeom.Xform) and "RuinIvyAPI" in p.GetAppliedSchemas() and p.GetParent().GetName() in
            ("Ivy", "RuinIvy")}


def test_ivy_grows_per_block_and_each_site_root_once(tmp_path):
    scene = _scene(tmp_path)
    blocks_out, whole_out = tmp_path / "blocks" / "r.usda", tmp_path / "whole" / "r.usda"
    result = ruinkit.apply(scene, blocks_out, only=["ivy"], settings=SETTINGS, seed=1, shards="block",
                           block_distance=1.0)
    whole = ruinkit.apply(scene, whole_out, only=["ivy"], settings=SETTINGS, seed=1, shards="none",
                          block_distance=1.0)
    assert result.block_runs["processors"] == ["ivy"] and result.block_runs["jobs"] == 2
    assert not whole.block_runs
    stage = Usd.Stage.Open(str(blocks_out))
    plants, flat = _plants(stage), _plants(Usd.Stage.Open(str(whole_out)))
    site = sorted(p for p in plants if p.startswith("/World/Ivy/"))
    # two roots named "Root" from two blocks: each once, told apart by a digest of its path
    assert len(site) == 2 and all(p.startswith("/World/Ivy/Root_") for p in site) and site[0] != site[1]
    assert sorted(flat) == ["/World/House_0/RuinIvy/Vine", "/World/Ivy/Root", "/World/Ivy/Root_1"]
    assert sorted(p for p in plants if not p.startswith("/World/Ivy/")) == ["/World/House_0/RuinIvy/Vine"]
    # the building's plant is in its block's shard; the site's stay in the ivy layer
    shard_files = sorted(f.name for f in (layers_dir(blocks_out) / "ivy").glob("*.usdc"))
    assert shard_files == ["block_0000.usdc"]
    stack = plants["/World/House_0/RuinIvy/Vine"].GetPrimStack()
    assert any("/ivy/block_0000" in s.layer.identifier for s in stack)
    # both site plants grew, one from each root
    starts = []
    for path in site:
        curves = [p for p in Usd.PrimRange(stage.GetPrimAtPath(path)) if p.IsA(UsdGeom.BasisCurves)]
        pts = curves[0].GetAttribute("points").Get(stage.GetEndTimeCode())
        assert len(pts) > 5
        starts.append(round(float(pts[0][0]), 1))
    assert sorted(starts) == [-0.2, 13.2]


def _textured(tmp_path):
    """The two houses with one textured brick look on every wall (the look a kit's houses share)."""
    from ruinkit_moss import textures as T

    if not T.have_oiio():
        pytest.skip("OpenImageIO is needed to bake moss textures")
    path = write_small_town(tmp_path / "scene" / "town.usda")
    T.write_image(path.parent / "brick.png", np.full((16, 16, 3), 0.6))
    stage = Usd.Stage.Open(str(path))
    mat = UsdShade.Material.Define(stage, "/World/Looks/Brick")
    surf = UsdShade.Shader.Define(stage, "/World/Looks/Brick/Surface")
    surf.CreateIdAttr("UsdPreviewSurface")
    tex = UsdShade.Shader.Define(stage, "/World/Looks/Brick/Texture")
    tex.CreateIdAttr("UsdUVTexture")
    tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set("./brick.png")
    rgb = tex.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
    surf.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(rgb)
    mat.CreateSurfaceOutput().ConnectToSource(surf.CreateOutput("surface", Sdf.ValueTypeNames.Token))
    for house in ("House_0", "House_1"):
        for wall in ("Wall_South", "Wall_North"):
            prim = stage.GetPrimAtPath(f"/World/{house}/{wall}")
            UsdGeom.PrimvarsAPI(prim).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                   UsdGeom.Tokens.vertex).Set([(k % 2, k // 4) for k in range(8)])
            UsdShade.MaterialBindingAPI.Apply(prim).Bind(mat)
    stage.GetRootLayer().Save()
    return path


def test_moss_bakes_each_blocks_textures_into_a_folder_of_its_own(tmp_path):
    scene = _textured(tmp_path)
    out = tmp_path / "blocks" / "r.usda"
    result = ruinkit.apply(scene, out, only=["moss"], settings={"moss": {"bakeResolution": 16}}, seed=1,
                           shards="block", block_distance=1.0)
    assert result.block_runs["processors"] == ["moss"]
    folder = layers_dir(out) / "moss_textures"
    assert sorted(p.name for p in folder.iterdir()) == ["block_0000", "block_0001"]
    stage = Usd.Stage.Open(str(out))
    for k, house in enumerate(("House_0", "House_1")):
        wall = stage.GetPrimAtPath(f"/World/{house}/Wall_South")
        assert len(wall.GetAttribute(moss_mask.START).Get()) > 0
        mat, _ = UsdShade.MaterialBindingAPI(wall).ComputeBoundMaterial()
        assert str(mat.GetPath()).startswith(f"/World/{house}/RuinMaterials/")
        assets = [a for p in Usd.PrimRange(mat.GetPrim()) for a in p.GetAttributes()
                  if a.GetTypeName() == Sdf.ValueTypeNames.Asset]
        files = [v for a in assets for t in [Usd.TimeCode.Default()] + a.GetTimeSamples()
                 if (v := a.Get(t)) is not None]
        baked = [f for f in files if "moss_textures" in f.path]
        assert baked and all(f"moss_textures/block_000{k}/" in f.path for f in baked)
        assert all(f.resolvedPath and Path(f.resolvedPath).is_file() for f in baked)
    # a setting that reaches past the block (moss on the site's ground) runs over the whole scene
    whole = ruinkit.apply(scene, tmp_path / "ground" / "r.usda", only=["moss"],
                          settings={"moss": {"bakeResolution": 16, "ground": True}}, seed=1, shards="block",
                          block_distance=1.0)
    assert not whole.block_runs


def test_trees_sow_each_blocks_share_of_the_site_once(tmp_path):
    """The ground round two houses (two blocks) is sown by two block jobs, each its own share
    (the tiles nearest to its house): together as densely as one whole run, nowhere twice."""
    scene = write_small_town(tmp_path / "scene" / "town.usda")
    settings = {"trees": {"sampleYears": 10.0}}
    blocks_out, whole_out = tmp_path / "blocks" / "r.usda", tmp_path / "whole" / "r.usda"
    result = ruinkit.apply(scene, blocks_out, only=["trees"], settings=settings, seed=1, shards="block",
                           block_distance=1.0)
    ruinkit.apply(scene, whole_out, only=["trees"], settings=settings, seed=1, shards="none", block_distance=1.0)
    assert result.block_runs["processors"] == ["trees"] and result.block_runs["jobs"] == 2

    def meadow(out):
        stage = Usd.Stage.Open(str(out))
        return {str(p.GetPath()): np.array(UsdGeom.PointInstancer(p).GetPositionsAttr().Get())
                for p in stage.Traverse() if p.IsA(UsdGeom.PointInstancer) and p.GetName() == "Meadow"}

    per_block, whole = meadow(blocks_out), meadow(whole_out)
    assert sorted(per_block) == ["/World/RuinVegetation/block_0000/Meadow", "/World/RuinVegetation/block_0001/Meadow"]
    assert list(whole) == ["/World/RuinVegetation/Meadow"]
    n_blocks, n_whole = sum(len(v) for v in per_block.values()), len(whole["/World/RuinVegetation/Meadow"])
    assert n_whole > 200 and abs(n_blocks - n_whole) < 0.15 * n_whole

    def gap(pts, lo, hi):  # horizontal distance to a house's footprint
        d = np.maximum(0.0, np.maximum(np.array(lo) - pts[:, :2], pts[:, :2] - np.array(hi)))
        return np.hypot(d[:, 0], d[:, 1])

    houses = [((0.0, 0.0), (5.0, 5.0)), ((8.0, -0.05), (13.0, 5.0))]
    tile_diag = 0.25 * 2 ** 0.5  # tiles of a quarter of the block distance
    for k, (path, pts) in enumerate(sorted(per_block.items())):
        mine, other = gap(pts, *houses[k]), gap(pts, *houses[1 - k])
        assert (mine <= other + tile_diag).all()  # each block sows the ground nearest to it
    both = np.concatenate(list(per_block.values()))
    assert len(np.unique(np.round(both, 4), axis=0)) == len(both)  # no plant twice
