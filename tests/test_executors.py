"""Executor options: clear errors for combinations that cannot work, before any work is done."""

from __future__ import annotations

import pytest

import ruinkit
from ruinkit import RuinkitError
from ruinkit.executors import Mapper, make_executor

from ruin_test_processors import ALL


@pytest.mark.parametrize("kw, message", [
    ({"executor": "spark"}, "--executor must be one of local, dask"),
    ({"executor": "dask"}, "needs --scheduler tcp://HOST:PORT or --local-cluster N"),
    ({"executor": "dask", "scheduler": "tcp://a:1", "local_cluster": 2}, "needs --scheduler"),
    ({"executor": "dask", "local_cluster": 0}, "--local-cluster must be a positive number"),
    ({"scheduler": "tcp://a:1"}, "go with --executor dask"),
    ({"retries": -1}, "--retries must be a whole number"),
    ({"block_distance": float("nan")}, "--block-distance must be a number of metres"),
])
def test_bad_executor_options_are_refused_before_any_output(small_town, tmp_path, kw, message):
    out = tmp_path / "r.usda"
    with pytest.raises(RuinkitError, match=message):
        ruinkit.apply(small_town, out, processors=ALL, **kw)
    assert not out.exists()


def test_an_unreachable_scheduler_is_one_clear_error(small_town, tmp_path, monkeypatch):
    from ruinkit import executors

    monkeypatch.setattr(executors, "CONNECT_TIMEOUT_S", 2)
    with pytest.raises(RuinkitError, match="cannot reach the Dask scheduler tcp://127.0.0.1:9"):
        ruinkit.apply(small_town, tmp_path / "r.usda", processors=ALL, executor="dask",
                      scheduler="tcp://127.0.0.1:9")
    assert not (tmp_path / "r.usda").exists()


def test_units_group_tasks_by_block_in_first_task_order():
    from ruinkit.blocks import Block, Blocks

    blocks = Blocks([Block("block_0000", ("/C/B1", "/C/B3"), (0, 0), (1, 1)),
                     Block("block_0001", ("/C/B2",), (5, 0), (6, 1))], 6.0)
    mapper = Mapper(make_executor("local"), blocks)
    keys = ["/C/B2/Wall", "/C/B1/Roof", "/C/B3", "/C/B2/Door", "/C/Bench"]
    units = mapper.units(range(5), keys)
    assert units == [("block_0001", [0, 3], ["/C/B2"]), ("block_0000", [1, 2], ["/C/B1", "/C/B3"]),
                     ("/C/Bench", [4], ["/C/Bench"])]
    assert mapper(lambda t: t * 10, range(5), keys) == [0, 10, 20, 30, 40]
    assert [(r.unit, r.tasks) for r in mapper.records] == [("block_0001", 2), ("block_0000", 2), ("/C/Bench", 1)]
