"""Blocks: buildings whose footprints are close form one unit of work; streets keep them apart."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pxr import Usd

import ruinkit
from ruinkit import blocks as B
from ruinkit.pipeline import run_record_path
from ruinkit.scene import discover

from ruin_test_processors import ALL, Poison


def test_group_joins_close_footprints_transitively_and_not_far_ones():
    # a row of three 5 m houses 2 m apart, and one 10 m away from the row's end
    b = np.array([[0, 0, 5, 5], [7, 0, 12, 5], [14, 0, 19, 5], [29, 0, 34, 5], [np.nan] * 4])
    labels = B.group(b, 6.0)
    assert labels[0] == labels[1] == labels[2]
    assert len({labels[2], labels[3], labels[4]}) == 3
    assert len(set(B.group(b, 1.0))) == 5  # a 2 m gap is not under 1 m
    assert len(set(B.group(b, 10.5)[:4])) == 1


def test_blocks_of_the_small_town_follow_the_distance(small_town):
    stage = Usd.Stage.Open(str(small_town))
    info = discover(stage)
    together = B.compute(stage, info, 6.0)  # the houses are 3 m apart
    assert [blk.buildings for blk in together] == [("/World/House_0", "/World/House_1")]
    apart = B.compute(stage, info, 1.0)
    assert [blk.name for blk in apart] == ["block_0000", "block_0001"]
    assert apart.of("/World/House_1/Wall_South").buildings == ("/World/House_1",)
    assert apart.of("/World/Bench") is None


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_block_that_keeps_failing_is_reported_and_the_rest_completes(small_town, tmp_path, jobs):
    out = tmp_path / "r.usda"
    result = ruinkit.apply(small_town, out, processors={**ALL, "poison": Poison}, jobs=jobs, block_distance=1.0,
                           retries=1, settings={"poison": {"paths": ["/World/House_1"]}})
    [failed] = result.failed
    assert (failed.processor, failed.unit, failed.keys, failed.attempts) == ("poison", "block_0001",
                                                                           ["/World/House_1"], 2)
    assert "House_1 is poisoned" in failed.error
    stage = Usd.Stage.Open(str(out))
    assert stage.GetPrimAtPath("/World/House_0").GetAttribute("ruin:test:visited").Get() is True
    assert not stage.GetPrimAtPath("/World/House_1").GetAttribute("ruin:test:visited")
    # the other processors are whole
    assert stage.GetPrimAtPath("/World/House_1").GetAttribute("xformOp:translate:lift").GetNumTimeSamples() == 2
    record = json.loads(run_record_path(out).read_text())
    assert [(f["unit"], f["buildings"]) for f in record["failed"]] == [("block_0001", ["/World/House_1"])]
    poison = next(s for s in record["steps"] if s["processor"] == "poison")
    assert sorted(u["unit"] for u in poison["units"]) == ["block_0000", "block_0001"]
    assert all(u["worker"] and u["seconds"] >= 0 for u in poison["units"] if "error" not in u)


def test_a_pool_worker_killed_mid_task_loses_nothing(tmp_path):
    from conftest import write_small_town

    from ruin_test_processors import DieOnce

    scene = write_small_town(tmp_path / "s" / "town.usda", buildings=4)
    marker = tmp_path / "died"
    out = tmp_path / "r.usda"
    result = ruinkit.apply(scene, out, processors={"dieonce": DieOnce}, jobs=2, block_distance=1.0,
                           settings={"dieonce": {"victim": "/World/House_2", "marker": str(marker)}})
    assert marker.exists()  # a worker did die
    assert not result.failed
    stage = Usd.Stage.Open(str(out))
    assert all(stage.GetPrimAtPath(f"/World/House_{i}").GetAttribute("ruin:test:visited").Get() for i in range(4))
    [step] = result.steps
    victim = next(u for u in step.units if u.unit == "block_0002")
    assert victim.attempts >= 2 and len(step.units) == 4
