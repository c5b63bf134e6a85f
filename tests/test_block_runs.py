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


def test_site_content_belongs_to_the_nearest_block_and_overlapping_blocks_know_each_other():
    import numpy as np

    from ruinkit.blocks import Blocks, nearest

    blocks = Blocks([Block("block_0000", ("/C/A",), (0, 0), (10, 10)),
                     Block("block_0001", ("/C/B",), (20, 0), (30, 10)),
                     Block("block_0002", ("/C/L",), (8, 8), (14, 14))], 3.0)
    fp = blocks.footprints()
    assert fp.tolist() == [[0, 0, 10, 10], [20, 0, 30, 10], [8, 8, 14, 14]]
    # (x, y, z), Z up: west of A, between A and B (nearer B), inside A and L both (the first wins)
    points = np.array([[-50.0, 5, 0], [17.0, 5, 0], [9.0, 9, 0]])
    assert nearest(fp, points, up_index=2).tolist() == [0, 1, 0]
    assert nearest(fp, points[:, [0, 2, 1]], up_index=1).tolist() == [0, 1, 0]  # Y up
    assert blocks.overlapping() == [[2], [], [0]]


def test_the_blocks_share_the_site_out_tile_by_tile_and_a_whole_run_owns_it_all():
    import numpy as np

    from ruinkit.blocks import Blocks, site_shares
    from ruinkit.processor import Context, Processor

    info = SceneInfo(up_axis="Z", buildings=[])
    blocks = Blocks([Block("block_0000", ("/C/A",), (0, 0), (10, 10)),
                     Block("block_0001", ("/C/B",), (20, 0), (30, 10))], 4.0)
    ground = np.array([[-40.0, -20, 70, 30]])  # a wide site round the two blocks
    shares = site_shares(blocks, ground, 2, 4.0)
    # a grid over the whole site: every point (off the grid too) is in exactly one block's share
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-60, 90, 5000), rng.uniform(-40, 50, 5000), np.zeros(5000)])
    owned = np.stack([s.contains(pts) for s in shares])
    assert (owned.sum(axis=0) == 1).all()
    # the nearer block owns a point: far west is A's, far east B's, the street between split
    assert owned[:, pts[:, 0] < -5].all(axis=1).tolist() == [True, False]
    assert owned[:, pts[:, 0] > 35].all(axis=1).tolist() == [False, True]
    on_grid = (pts[:, 0] > -40) & (pts[:, 0] < 70) & (pts[:, 1] > -20) & (pts[:, 1] < 30)
    for s in shares:  # a job keeps only its crop of the grid, and its points on the grid lie in it
        lo, hi = s.box()
        mine = pts[s.contains(pts) & on_grid][:, :2]
        assert len(mine) and (mine >= lo).all() and (mine <= hi).all()
    assert shares[0].mask.size < 28 * 13

    def ctx(**kw):
        return Context(Processor(), None, None, {}, 0, None, info, None, **kw)

    two = np.array([[-5.0, 0, 0], [35.0, 0, 0]])
    assert ctx().owns_site(two).tolist() == [True, True]
    assert ctx(site=shares[0]).owns_site(two).tolist() == [True, False]
    assert ctx(site=shares[1]).owns_site(two).tolist() == [False, True]


def test_the_site_grid_asks_a_kd_tree_and_gets_the_rows_the_whole_list_gives():
    import numpy as np

    from ruinkit.blocks import _nearest_2d, _rect_argmin

    rng = np.random.default_rng(7)
    for n, size in ((3, 20.0), (40, 5.0), (300, 60.0), (300, 150.0)):
        lo = rng.uniform(0, 300, (n, 2))
        fp = np.column_stack([lo, lo + rng.uniform(0.5, size, (n, 2))])
        fp = np.concatenate([fp, fp[: n // 3]])  # equal footprints: ties go to the first row
        pts = np.concatenate([rng.uniform(-50, 350, (5000, 2)), np.round(rng.uniform(0, 300, (500, 2)))])
        every = np.broadcast_to(np.arange(len(fp)), (len(pts), len(fp)))  # the whole list
        assert (_nearest_2d(fp, pts) == _rect_argmin(fp, pts, every)).all()
