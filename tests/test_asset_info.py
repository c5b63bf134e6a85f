"""kind and assetInfo on the prims ruinkit creates."""

from __future__ import annotations

from pxr import Kind, Sdf, Usd

import ruinkit
from ruinkit.pipeline import layers_dir

from conftest import write_small_town
from ruin_test_processors import Wreck


def kinded_town(path):
    """The small town as a published scene: /World an assembly, each house a component."""
    write_small_town(path)
    layer = Sdf.Layer.FindOrOpen(str(path))
    layer.GetPrimAtPath("/World").SetInfo("kind", Kind.Tokens.assembly)
    for spec in layer.GetPrimAtPath("/World").nameChildren:
        if spec.name.startswith("House"):
            spec.SetInfo("kind", Kind.Tokens.component)
    layer.Save()
    return path


def test_new_prims_get_asset_info_and_a_kind_the_model_hierarchy_accepts(tmp_path):
    scene = kinded_town(tmp_path / "scene" / "town.usda")
    out = tmp_path / "out" / "town.ruin.usda"
    ruinkit.apply(scene, out, processors={"wreck": Wreck})
    stage = Usd.Stage.Open(str(out))
    for path, kind in [("/World/House_0/Debris", "subcomponent"), ("/World/House_0/RuinMaterials", "subcomponent"),
                       ("/World/RuinVegetation", "group")]:
        prim = stage.GetPrimAtPath(path)
        assert Usd.ModelAPI(prim).GetKind() == kind, path
        info = prim.GetAssetInfo()
        assert info["name"] == prim.GetName() and info["version"] == ruinkit.__version__
        assert dict(info["ruinkit"]) == {"processor": "wreck", "processorVersion": "1"}
    # only the roots of what is new: not the prims under them, not the base's prims
    for path in ("/World/House_0/Debris/Piece", "/World/House_0/Door", "/World/House_0", "/World"):
        assert "ruinkit" not in stage.GetPrimAtPath(path).GetAssetInfo(), path
    assert Usd.ModelAPI(stage.GetPrimAtPath("/World/House_0")).GetKind() == "component"  # untouched
    # the model hierarchy stays contiguous: RuinVegetation is a model, the fragments are not
    assert Usd.ModelAPI(stage.GetPrimAtPath("/World/RuinVegetation")).IsModel()
    assert not Usd.ModelAPI(stage.GetPrimAtPath("/World/House_0/Debris")).IsModel()
    # the physics sublayer's new prims are under Debris, already new: nothing more to mark
    phys = Sdf.Layer.FindOrOpen(str(layers_dir(out) / "wreck.physics.usdc"))
    assert not phys.GetPrimAtPath("/World/House_0/Debris/Joints").HasInfo("assetInfo")


def test_without_kinds_in_the_base_new_prims_get_asset_info_and_no_kind(small_town, tmp_path):
    out = tmp_path / "out" / "town.ruin.usda"
    ruinkit.apply(small_town, out, processors={"wreck": Wreck})
    stage = Usd.Stage.Open(str(out))
    for path in ("/World/House_0/Debris", "/World/RuinVegetation"):
        prim = stage.GetPrimAtPath(path)
        assert not Usd.ModelAPI(prim).GetKind(), path
        assert prim.GetAssetInfo()["ruinkit"]["processor"] == "wreck"
