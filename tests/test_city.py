"""samples/city/make_city.py: a deterministic city of N buildings, each from its own asset file
composed by a payload (so the city opens unloaded without reading them), cut by ruinkit.blocks
into blocks that the streets keep apart."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom

import ruinkit
from ruinkit import blocks as B
from ruinkit.scene import discover

from conftest import REPO, SHARED

KENNEY = SHARED / "assets" / "kenney-city-builder"


@pytest.fixture(scope="module")
def make_city():
    sys.path.insert(0, str(REPO / "samples" / "city"))
    import make_city

    return make_city


def _files(folder):
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_same_arguments_give_the_same_bytes_and_another_seed_another_city(make_city, tmp_path):
    make_city.build_city(tmp_path / "a", 5, seed=5, kit_share=0.0)
    make_city.build_city(tmp_path / "b", 5, seed=5, kit_share=0.0)
    make_city.build_city(tmp_path / "c", 5, seed=6, kit_share=0.0)
    a, b, c = _files(tmp_path / "a"), _files(tmp_path / "b"), _files(tmp_path / "c")
    assert a == b
    assert a.keys() != c.keys() or a != c


def test_each_building_is_its_own_asset_and_discovery_finds_all(make_city, tmp_path):
    kit = 0.4 if KENNEY.is_dir() else 0.0
    report = make_city.build_city(tmp_path, 20, seed=2, kit_share=kit, kenney=KENNEY)
    stage = Usd.Stage.Open(str(tmp_path / "city.usda"))
    info = discover(stage)
    assert len(info.buildings) == 20 == report["buildings"]
    assert info.ground == ["/City/Ground"] and info.trees and info.props
    refs = {}
    for b in info.buildings:
        prim = stage.GetPrimAtPath(b.path)
        [arc] = prim.GetPrimStack()[0].payloadList.prependedItems  # a payload, not a reference
        assert not prim.HasAuthoredReferences()
        refs[b.path] = arc.assetPath
        assert b.parts, b.path
    own = [r for r in refs.values() if r.startswith("./buildings/")]
    assert len(own) == len(set(own)) == 20 - report["kit"]  # one file per building
    if kit:
        assert report["kit"] > 0
        cache = UsdGeom.BBoxCache(Usd.TimeCode.Default(), ["default", "render"])
        for path, ref in refs.items():
            if "kits/kenney" in ref:  # Y-up kit models stood up in the Z-up city
                r = cache.ComputeWorldBound(stage.GetPrimAtPath(path)).ComputeAlignedRange()
                assert r.GetMin()[2] > -0.5 and r.GetMax()[2] > 3.0, path
    # floors vary
    cache = UsdGeom.BBoxCache(Usd.TimeCode.Default(), ["default", "render"])
    tops = {round(cache.ComputeWorldBound(stage.GetPrimAtPath(b.path)).ComputeAlignedRange().GetMax()[2])
            for b in info.buildings}
    assert len(tops) >= 3


def test_streets_keep_blocks_apart_and_rows_hold_together(make_city, tmp_path):
    make_city.build_city(tmp_path, 16, seed=1, kit_share=0.0)
    stage = Usd.Stage.Open(str(tmp_path / "city.usda"))
    info = discover(stage)
    blocks = B.compute(stage, info, 6.0)
    assert 2 <= len(blocks) < 16
    foot = B.footprints(stage, info)
    label = {p: blk.name for blk in blocks for p in blk.buildings}
    # neighbours in a row (1-2 m apart) share a block
    for i, bi in enumerate(info.buildings):
        for j, bj in enumerate(info.buildings[:i]):
            p, q = foot[i], foot[j]
            if np.hypot(*np.maximum(0, np.maximum(p[:2] - q[2:], q[:2] - p[2:]))) < 6.0:
                assert label[bi.path] == label[bj.path]
    # no block reaches across a street: all its buildings stand in one cell of the street grid
    cell_w, cell_d = make_city.BLOCK_W + make_city.STREET, make_city.BLOCK_D + make_city.STREET
    for blk in blocks:
        centres = [(foot[k, :2] + foot[k, 2:]) / 2 for k, b in enumerate(info.buildings) if b.path in blk.buildings]
        assert len({(int(x // cell_w), int(y // cell_d)) for x, y in centres}) == 1, blk


def _asset_files(stage: Usd.Stage) -> set[Path]:
    """The files of the layers ``stage`` composes, resolved."""
    return {Path(lyr.realPath).resolve() for lyr in stage.GetUsedLayers() if lyr.realPath}


def test_unloaded_city_reads_no_building_file_and_one_block_loads_its_buildings_and_shards(make_city, tmp_path):
    """A viewer opens the city (and its sharded ruin) with LoadNone without reading a single
    building file; loading one block's buildings brings in their assets (the base's payloads)
    and their ruin shards (the processor layer's payloads on the same prims) together, and
    nothing of the other blocks."""
    kit = 0.3 if KENNEY.is_dir() else 0.0
    city = tmp_path / "city"
    make_city.build_city(city, 8, seed=3, kit_share=kit, kenney=KENNEY)
    layer = Sdf.Layer.FindOrOpen(str(city / "city.usda"))
    asset_of = {}  # building path -> the asset file its payload names
    for spec in layer.GetPrimAtPath("/City/Buildings").nameChildren:
        [arc] = spec.payloadList.prependedItems
        asset_of[str(spec.path)] = (city / arc.assetPath).resolve()
    assets = set(asset_of.values())
    assert len(asset_of) == 8 and len(assets) >= 6 and all(a.is_file() for a in assets)
    del layer

    stage = Usd.Stage.Open(str(city / "city.usda"), load=Usd.Stage.LoadNone)
    assert not _asset_files(stage) & assets
    assert all(Sdf.Layer.Find(str(a)) is None for a in assets)  # not even read, not only not composed
    buildings = stage.GetPrimAtPath("/City/Buildings").GetAllChildren()  # unloaded: not default-traversed
    assert len(buildings) == 8
    for prim in buildings:  # there, unloaded, a component of the model hierarchy, placed
        assert not prim.IsLoaded() and not prim.GetChildren()
        assert prim.IsComponent() and prim.GetAttribute("xformOp:translate").Get()
    del stage, buildings

    out = tmp_path / "ruin" / "r.usda"  # discovery opens the city loaded: it finds every building
    result = ruinkit.apply(city / "city.usda", out, only=["fracture"], seed=2, shards="block",
                           settings={"fracture": {"fragmentSize": 6.0, "maxFragments": 3}})
    assert sorted(b.path for b in result.scene.buildings) == sorted(asset_of)
    assert not result.failed and len(result.blocks) >= 2
    shard_dir = out.parent / "r_layers" / "fracture"
    shards = {p.resolve() for p in shard_dir.glob("*.usdc")}
    assert len(shards) == len(result.blocks)

    ruin = Usd.Stage.Open(str(out), load=Usd.Stage.LoadNone)
    assert not _asset_files(ruin) & (assets | shards)
    blk = max(result.blocks, key=lambda b: len(b.buildings))
    others = sorted(set(asset_of) - set(blk.buildings))
    ruin.LoadAndUnload([Sdf.Path(b) for b in blk.buildings], [])
    used = _asset_files(ruin)
    assert {asset_of[b] for b in blk.buildings} <= used  # the block's buildings' assets...
    assert used & shards == {(shard_dir / f"{blk.name}.usdc").resolve()}  # ...and its shard alone
    assert not used & ({asset_of[b] for b in others} - {asset_of[b] for b in blk.buildings})
    for path in blk.buildings:  # loaded: the asset's parts and the ruin's fragments
        prim = ruin.GetPrimAtPath(path)
        assert prim.IsLoaded() and prim.GetChildren()
        assert any(p.GetName().endswith("_fragments") for p in Usd.PrimRange(prim)), path
    for path in others:
        assert not ruin.GetPrimAtPath(path).IsLoaded() and not ruin.GetPrimAtPath(path).GetChildren()
