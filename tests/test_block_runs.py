"""Block runs (ruinkit.block_runs): the client's side of merging what blocks leave local.

The jobs themselves run on a real LocalCluster in tests/test_city_dask.py; these are the small
rules the client applies to what comes back."""

from __future__ import annotations

import pytest
from pxr import Sdf

from ruinkit import block_runs as BR
from ruinkit.blocks import Block
from ruinkit.errors import RuinkitError
from ruinkit.scene import Building, SceneInfo


def _remainder(building: str, gravity: tuple) -> Sdf.Layer:
    layer = Sdf.Layer.CreateAnonymous(".usda")
    spec = Sdf.CreatePrimInLayer(layer, building)
    spec.payloadList.Prepend(Sdf.Payload("./fracture/block_0000.usdc", building))
    scene = Sdf.CreatePrimInLayer(layer, "/City/RuinPhysics/PhysicsScene")
    scene.specifier = Sdf.SpecifierDef
    scene.typeName = "PhysicsScene"
    attr = Sdf.AttributeSpec(scene, "physics:gravityDirection", Sdf.ValueTypeNames.Vector3f)
    attr.default = gravity
    return layer


def test_remainders_merge_in_order_and_one_site_opinion_from_every_block_is_one():
    main = Sdf.Layer.CreateAnonymous(".usda")
    BR.merge_into(main, _remainder("/City/B1", (0, 0, -1)), "fracture (block_0000)")
    BR.merge_into(main, _remainder("/City/B2", (0, 0, -1)), "fracture (block_0001)")
    assert [c.name for c in main.GetPrimAtPath("/City").nameChildren] == ["B1", "RuinPhysics", "B2"]
    assert main.GetPrimAtPath("/City/B2").payloadList.prependedItems[0].primPath == Sdf.Path("/City/B2")
    scene = main.GetPrimAtPath("/City/RuinPhysics/PhysicsScene")
    assert scene.specifier == Sdf.SpecifierDef and scene.typeName == "PhysicsScene"
    again = Sdf.Layer.CreateAnonymous(".usda")
    BR.merge_into(again, _remainder("/City/B1", (0, 0, -1)), "x")
    BR.merge_into(again, _remainder("/City/B2", (0, 0, -1)), "x")
    assert again.ExportToString() == main.ExportToString()  # the same order gives the same text


def test_two_blocks_writing_different_opinions_is_refused_by_name():
    main = Sdf.Layer.CreateAnonymous(".usda")
    BR.merge_into(main, _remainder("/City/B1", (0, 0, -1)), "collapse (block_0000)")
    with pytest.raises(RuinkitError, match=r"collapse \(block_0001\).*gravityDirection.*outside its block"):
        BR.merge_into(main, _remainder("/City/B2", (0, -1, 0)), "collapse (block_0001)")


def test_a_block_job_sees_its_own_buildings_and_the_ground_only():
    info = SceneInfo(up_axis="Z", buildings=[Building(path=p, parts=[]) for p in ("/C/A", "/C/B", "/C/D")],
                     ground=["/C/Ground"], trees=["/C/Tree"], props=["/C/Bench"])
    mine = BR.block_info(info, Block("block_0001", ("/C/B", "/C/D"), (0, 0), (1, 1)))
    assert [b.path for b in mine.buildings] == ["/C/B", "/C/D"]
    assert mine.ground == ["/C/Ground"] and mine.trees == [] and mine.props == [] and mine.up_axis == "Z"
    assert [b.path for b in info.buildings] == ["/C/A", "/C/B", "/C/D"]  # the run's own is untouched


def test_a_failed_job_is_reported_under_the_processor_that_raised():
    names = ["fracture", "collapse"]
    assert BR.job_error_step("BlockStepError: collapse: ValueError: bad", names) == "collapse"
    assert BR.job_error_step("KilledWorker: ('ruinkit-blocks-1', <worker>)", names) == "fracture"
