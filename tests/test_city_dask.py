"""The city on a real dask.distributed LocalCluster (2 workers): the same ruin as the local run,
a worker killed mid-run loses nothing, a block that keeps failing is reported and the rest done.

A 12-building city from samples/city/make_city.py, with few fragments (fragmentSize 3 m, at
most 6 per part) and short falls, so the whole file takes about a minute on two cores.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from importlib.metadata import EntryPoint
from pathlib import Path

import pytest
from pxr import Sdf, Usd

import ruinkit
from ruinkit import registry
from ruinkit.cli import main
from ruinkit.pipeline import layers_dir, run_record_path

distributed = pytest.importorskip("distributed")

from conftest import REPO, SHARED  # noqa: E402


SETTINGS = {"fracture": {"fragmentSize": 3.0, "maxFragments": 6},
            "collapse": {"maxFallSeconds": 1.0}}


@pytest.fixture(scope="module")
def city(tmp_path_factory) -> Path:
    sys.path.insert(0, str(REPO / "samples" / "city"))
    import make_city

    kenney = SHARED / "assets" / "kenney-city-builder"
    out = tmp_path_factory.mktemp("city")
    make_city.build_city(out, 12, seed=3, kit_share=0.3 if kenney.is_dir() else 0.0, kenney=kenney)
    return out / "city.usda"


@pytest.fixture(scope="module")
def cluster():
    """Two worker processes (with nannies, so a killed worker is replaced), which can import
    the test processors."""
    tests = str(Path(__file__).resolve().parent)
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join([tests] + ([old] if old else []))
    try:
        c = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
    finally:
        if old is None:
            os.environ.pop("PYTHONPATH")
        else:
            os.environ["PYTHONPATH"] = old
    yield c
    c.close()


@pytest.fixture(scope="module")
def local_run(city, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("local") / "r.usda"
    ruinkit.apply(city, out, only=["fracture", "collapse"], settings=SETTINGS, seed=4, shards="block")
    return out


def _layers(out: Path) -> dict[str, bytes]:
    """Every file of the layers folder: the processor layers and their per-block shards."""
    return {f.relative_to(layers_dir(out)).as_posix(): f.read_bytes()
            for f in sorted(layers_dir(out).rglob("*")) if f.is_file()}


def _values(out: Path) -> dict:
    """Every prim's type and every attribute's value at every authored time (and default)."""
    stage = Usd.Stage.Open(str(out))
    values = {}
    for prim in stage.Traverse():
        values[str(prim.GetPath())] = prim.GetTypeName()
        for attr in prim.GetAuthoredAttributes():
            times = attr.GetTimeSamples()
            values[str(attr.GetPath())] = [attr.Get()] + [attr.Get(t) for t in times]
    return values


def test_dask_cluster_gives_the_local_ruin(city, cluster, local_run, tmp_path):
    out = tmp_path / "r.usda"
    result = ruinkit.apply(city, out, only=["fracture", "collapse"], settings=SETTINGS, seed=4,
                           executor="dask", scheduler=cluster.scheduler_address, shards="block")
    assert not result.failed
    layers = _layers(out)
    assert sum(f.startswith("fracture/block_") for f in layers) == len(result.blocks)  # one shard per block
    assert layers == _layers(local_run)  # byte-identical layers and shards
    a, b = _values(out), _values(local_run)
    assert len(a) > 3000 and a == b  # and the same composed values, prim by prim
    record = json.loads(run_record_path(out).read_text())
    assert record["executor"]["kind"] == "dask" and record["executor"]["workers"] == 2
    for step in record["steps"]:
        assert len(step["units"]) == record["blocks"]["count"] == len(result.blocks) > 1
        assert all(u["worker"].split("@")[1].startswith("tcp://") and u["seconds"] > 0 for u in step["units"])
    assert len({u["worker"] for s in record["steps"] for u in s["units"]}) == 2  # both workers took work


def _opinions(path: Path) -> dict:
    """Every spec of a layer file with its fields and time samples (not the order they are
    stored in): what a layer says, not how its bytes are laid out."""
    layer = Sdf.Layer.OpenAsAnonymous(str(path))
    out = {"/": {k: layer.pseudoRoot.GetInfo(k) for k in layer.pseudoRoot.ListInfoKeys()}}

    def visit(p):
        spec = layer.GetObjectAtPath(p)
        if spec is None:  # a target or connection path: listed with its property
            return
        out[str(p)] = {k: spec.GetInfo(k) for k in spec.ListInfoKeys()}
        if p.IsPropertyPath():
            out[str(p)]["@samples"] = {t: layer.QueryTimeSample(p, t) for t in layer.ListTimeSamplesForPath(p)}

    layer.Traverse(Sdf.Path.absoluteRootPath, visit)
    out.pop(str(Sdf.Path.absoluteRootPath), None)
    return out


def test_block_runs_write_the_shards_a_whole_run_split_afterwards_writes(city, local_run, tmp_path, monkeypatch):
    """Running fracture and collapse per block changes where they run, not what they write:
    with their scope set back to "scene" (one run over the city, split by the client after),
    every shard and the fracture layer hold the same opinions. (Not the same bytes: a block job
    cuts its layer the other way round, ruinkit.shards.split_block_layer, and the fields of a
    spec keep the order they were authored in.)"""
    from ruinkit_collapse import CollapseProcessor
    from ruinkit_fracture import FractureProcessor

    monkeypatch.setattr(FractureProcessor, "scope", "scene")
    monkeypatch.setattr(CollapseProcessor, "scope", "scene")
    out = tmp_path / "r.usda"
    result = ruinkit.apply(city, out, only=["fracture", "collapse"], settings=SETTINGS, seed=4, shards="block")
    assert not [s for s in result.steps if s.in_blocks] and not result.block_runs
    whole, blocks = _layers(out), _layers(local_run)
    assert whole.keys() == blocks.keys()
    for name in [f for f in whole if "/" in f] + ["fracture.usdc"]:
        assert _opinions(layers_dir(out) / name) == _opinions(layers_dir(local_run) / name), name
    # collapse's layers hold the same opinions; their prims come in block order, not city order
    assert _values(out) == _values(local_run)


def test_the_sharded_city_composes_as_the_unsharded_one(city, local_run, tmp_path):
    flat = tmp_path / "r.usda"
    ruinkit.apply(city, flat, only=["fracture", "collapse"], settings=SETTINGS, seed=4, shards="none")
    assert not [p for p in layers_dir(flat).iterdir() if p.is_dir()]
    a, b = _values(flat), _values(local_run)
    assert len(a) > 3000 and a == b
    unloaded = Usd.Stage.Open(str(local_run), load=Usd.Stage.LoadNone)
    assert len(list(unloaded.Traverse())) < len(list(Usd.Stage.Open(str(flat)).Traverse())) / 4


def test_a_worker_killed_mid_run_loses_nothing(city, cluster, local_run, tmp_path):
    client = distributed.Client(cluster)
    pids = client.run(os.getpid)
    killed = []

    def kill_one_busy_worker():
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not killed:
            for addr, keys in client.processing().items():
                if any(str(k).startswith("ruinkit-blocks") for k in keys) and addr in pids:
                    os.kill(pids[addr], signal.SIGKILL)
                    killed.append(addr)
                    return
            time.sleep(0.05)

    killer = threading.Thread(target=kill_one_busy_worker)
    killer.start()
    out = tmp_path / "r.usda"
    try:
        result = ruinkit.apply(city, out, only=["fracture"], settings=SETTINGS, seed=4, executor="dask",
                               scheduler=cluster.scheduler_address, shards="block")
    finally:
        killer.join()
        client.close()
    assert killed, "no worker was busy with a block job to kill"
    assert not result.failed
    mine, local = _layers(out), _layers(local_run)
    assert {f: b for f, b in mine.items() if f.startswith("fracture")} == \
        {f: b for f, b in local.items() if f.startswith("fracture")}
    # (the nanny starts a replacement; on a loaded box that can take minutes, and the next
    # test does not need it, so it is not waited for)


POISONED = "/City/Buildings/Building_0004"


def _poisoned_run(city, cluster, out, monkeypatch, capsys, eps, args):
    """``ruinkit apply`` on the cluster with only the processors ``eps`` installed: its exit
    code, stderr, run record and the one unit it gave up."""
    monkeypatch.setattr(registry, "entry_points", lambda group: [e for e in eps if e.group == group])
    code = main(["-q", "apply", str(city), "-o", str(out), "--seed", "4", "--executor", "dask",
                 "--scheduler", cluster.scheduler_address, "--retries", "1"] + args)
    err = capsys.readouterr().err
    record = json.loads(run_record_path(out).read_text())
    [failed] = record["failed"]
    return code, err, record, failed


def test_a_poisoned_block_is_reported_and_the_rest_of_the_city_completes(city, cluster, tmp_path, monkeypatch,
                                                                         capsys):
    stage = Usd.Stage.Open(str(city))
    out = tmp_path / "r.usda"
    code, err, record, failed = _poisoned_run(
        city, cluster, out, monkeypatch, capsys, [EntryPoint("poison", "ruin_test_processors:Poison", registry.GROUP)],
        ["--set", f'poison.paths=["{POISONED}"]'])
    target = POISONED
    assert code == 3
    assert failed["processor"] == "poison" and target in failed["buildings"]
    assert f"{target} is poisoned" in failed["error"] and failed["unit"] in err and target in err
    ruin = Usd.Stage.Open(str(out))
    buildings = [p.GetPath() for p in stage.GetPrimAtPath("/City/Buildings").GetChildren()]
    visited = {str(p) for p in buildings if ruin.GetPrimAtPath(p).GetAttribute("ruin:test:visited")}
    assert len(buildings) == 12 and 1 <= len(failed["buildings"]) < 12
    assert visited == {str(p) for p in buildings} - set(failed["buildings"])  # all the others done
    units = next(s for s in record["steps"] if s["processor"] == "poison")["units"]
    assert len(units) == record["blocks"]["count"] and sum(u["tasks"] for u in units) == 12


def test_workers_read_their_block_and_write_its_shards(city, cluster, local_run, tmp_path):
    """fracture and collapse run per block on the workers (scope "block"): each job reads its
    block, and with workers_write writes its shards into the output's folder itself; the
    client only merges what stays local, so the layers are the local run's, byte for byte."""
    out = tmp_path / "r.usda"
    result = ruinkit.apply(city, out, only=["fracture", "collapse"], settings=SETTINGS, seed=4,
                           executor="dask", scheduler=cluster.scheduler_address, shards="block",
                           workers_write=True)
    assert not result.failed
    assert _layers(out) == _layers(local_run)
    record = json.loads(run_record_path(out).read_text())
    assert record["blockRuns"]["processors"] == ["fracture", "collapse"]
    assert record["blockRuns"]["jobs"] == len(result.blocks) and record["blockRuns"]["workersWrite"] is True
    assert all(s["inBlocks"] for s in record["steps"])
    # the client's own layers hold no fragment: only payloads and what must stay local
    main = Usd.Stage.Open(str(layers_dir(out) / "fracture.usdc"))
    assert not [p for p in main.Traverse() if p.GetTypeName() == "Mesh"]


def test_a_block_that_keeps_failing_in_a_block_run_is_left_intact(city, cluster, tmp_path, monkeypatch, capsys):
    out = tmp_path / "r.usda"
    code, err, record, failed = _poisoned_run(
        city, cluster, out, monkeypatch, capsys,
        [EntryPoint("fracture", "ruinkit_fracture:FractureProcessor", registry.GROUP),
         EntryPoint("poisonblock", "ruin_test_processors:PoisonBlock", registry.GROUP)],
        ["--shards", "block", "--workers-write", "--set", "fracture.fragmentSize=3",
         "--set", "fracture.maxFragments=6", "--set", f'poisonblock.paths=["{POISONED}"]'])
    target = POISONED
    assert code == 3
    assert failed["processor"] == "poisonblock" and target in failed["buildings"]
    assert f"{target} is poisoned" in failed["error"] and failed["unit"] in err
    ruin = Usd.Stage.Open(str(out))
    base = Usd.Stage.Open(str(city))
    buildings = [str(p.GetPath()) for p in base.GetPrimAtPath("/City/Buildings").GetChildren()]
    visited = {p for p in buildings if ruin.GetPrimAtPath(p).GetAttribute("ruin:test:visited")}
    assert visited == set(buildings) - set(failed["buildings"])
    shards = {Path(f).stem for s in record["steps"] if s["processor"] == "fracture" for f in s["shards"]}
    assert failed["unit"] not in shards and len(shards) == record["blocks"]["count"] - 1
    assert record["blockRuns"]["workersWrite"] is True
    assert not list(layers_dir(out).glob(f"*/{failed['unit']}.usdc"))  # nothing of it on disk
    for path in failed["buildings"]:  # its buildings are the intact asset: no part broken
        assert not [p for p in Usd.PrimRange(ruin.GetPrimAtPath(path)) if p.GetName().endswith("_fragments")]
