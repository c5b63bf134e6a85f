"""Shards benchmark: what a viewer pays to open a sharded ruin unloaded and to load one block.

    .venv/bin/python benchmarks/bench_shards.py RUIN [--blocks N] [--all]
    .venv/bin/python benchmarks/bench_shards.py RUIN --synthetic CITY [--pieces 40]

RUIN is a ruin written with ``--shards block`` (a city: ``ruinkit apply city.usda -o
ruin.usda --shards block``). ``--synthetic CITY`` first writes RUIN from CITY with a stand-in
processor that gives every building ``--pieces`` moving meshes (24 points, 11 transform
samples each: about what coarse fracture + collapse give), to measure the shards alone
without hours of real processors. Printed:

* opening unloaded: ``Usd.Stage.Open(RUIN, load=Usd.Stage.LoadNone)`` (best of 3) and the
  prims it composes — target < 2 s for a 1,000-building city;
* loading one block: ``stage.LoadAndUnload(block's buildings, [])`` on that unloaded stage,
  for N blocks (the smallest, the median, the largest by shard bytes, ...) — target < 1 s.
  Where the base composes its buildings by payload (``make_city.py`` does), this one call
  loads both the buildings' assets and their ruin shards (the base's payload and the
  processor layer's sit on the same prim); the files each load reads are counted;
* with ``--all``: opening everything loaded, for comparison;
* this process's peak memory (VmHWM).

Blocks and their buildings are read from the processor layers' payload arcs, so nothing
but the ruin is needed; how the base composes its buildings (payload or reference) is read
from the base layer and printed, as it decides the open: a base that references its building
assets directly is read whole even with every shard unloaded. Timings are wall-clock on
whatever machine runs it, with this process's CPU time beside them (wall time is noisy on a
shared machine).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

OPEN_TARGET_S = 2.0
LOAD_TARGET_S = 1.0


def blocks_of(ruin: Path) -> dict[str, tuple[list[str], int]]:
    """block name -> (building paths, bytes of its shard files), from the processor layers'
    payload arcs (the root's sublayers but the last, the base scene, whose own payloads are
    its buildings' assets)."""
    from pxr import Sdf

    root = Sdf.Layer.FindOrOpen(str(ruin))
    out: dict[str, tuple[list[str], int]] = {}
    for sub in root.subLayerPaths[:-1]:
        layer = Sdf.Layer.FindOrOpenRelativeToLayer(root, sub)
        stack = list(layer.rootPrims)
        while stack:
            spec = stack.pop()
            for payload in spec.payloadList.GetAddedOrExplicitItems():
                block = Path(payload.assetPath).stem
                shard = Path(layer.realPath).parent / payload.assetPath
                paths, size = out.get(block, ([], 0))
                if str(spec.path) not in paths:
                    paths.append(str(spec.path))
                out[block] = (paths, size + (shard.stat().st_size if shard.exists() and
                                             str(spec.path) == paths[0] else 0))
            stack.extend(spec.nameChildren)
    return out


def base_arcs(ruin: Path, buildings: list[str]) -> dict[str, int]:
    """How the base scene (the root's last sublayer: ``apply`` puts it under the processor
    layers) composes the buildings: {"payload": n, "reference": m} over their prim specs."""
    from pxr import Sdf

    root = Sdf.Layer.FindOrOpen(str(ruin))
    base = Sdf.Layer.FindOrOpenRelativeToLayer(root, root.subLayerPaths[-1])
    counts = {"payload": 0, "reference": 0}
    for path in buildings:
        spec = base.GetPrimAtPath(path)
        counts["payload"] += bool(spec and spec.payloadList.GetAddedOrExplicitItems())
        counts["reference"] += bool(spec and spec.referenceList.GetAddedOrExplicitItems())
    return counts


def synthetic_ruin(city: Path, ruin: Path, pieces: int) -> None:
    """Write ``ruin`` from ``city`` with :class:`Debris` only, sharded."""
    import ruinkit

    t = time.perf_counter()
    result = ruinkit.apply(city, ruin, processors={"debris": Debris}, settings={"debris": {"pieces": pieces}},
                           shards="block")
    print(f"synthetic ruin of {len(result.scene.buildings)} buildings, {len(result.blocks)} blocks: "
          f"{time.perf_counter() - t:.1f} s (of it the split into shards {result.shard_seconds:.1f} s)")


def _debris_class():
    import numpy as np
    from pxr import Sdf, Vt

    from ruinkit import Param, Processor

    class Debris(Processor):
        """Stand-in for fracture + collapse: ``pieces`` small moving meshes per building."""

        name = "debris"
        version = "1"
        params = (Param("pieces", int, 40, "Meshes per building.", min=1, max=10_000),)

        def run(self, ctx):
            cube = np.array([(x, y, z) for x in (0, 1) for y in (0, 1) for z in (0, 1)] * 3, np.float32) * 0.3
            times = np.linspace(ctx.timeline.start, ctx.timeline.end, 11)
            with Sdf.ChangeBlock():
                for i, b in enumerate(ctx.scene.buildings):
                    root = Sdf.CreatePrimInLayer(ctx.layer, f"{b.path}/Debris")
                    root.specifier, root.typeName = Sdf.SpecifierDef, "Xform"
                    for k in range(ctx.params["pieces"]):
                        m = Sdf.PrimSpec(root, f"piece_{k:04d}", Sdf.SpecifierDef, "Mesh")
                        Sdf.AttributeSpec(m, "points", Sdf.ValueTypeNames.Point3fArray).default = \
                            Vt.Vec3fArray.FromNumpy(cube + np.float32(k * 0.01))
                        Sdf.AttributeSpec(m, "faceVertexCounts", Sdf.ValueTypeNames.IntArray).default = [4] * 6
                        Sdf.AttributeSpec(m, "faceVertexIndices", Sdf.ValueTypeNames.IntArray).default = \
                            [0, 1, 3, 2, 4, 6, 7, 5, 0, 4, 5, 1, 2, 3, 7, 6, 0, 2, 6, 4, 1, 5, 7, 3]
                        op = Sdf.AttributeSpec(m, "xformOp:translate", Sdf.ValueTypeNames.Double3)
                        for j, t in enumerate(times):
                            ctx.layer.SetTimeSample(op.path, float(t), (0.0, 0.0, 3.0 - 0.3 * j - 0.001 * i))
                        Sdf.AttributeSpec(m, "xformOpOrder", Sdf.ValueTypeNames.TokenArray,
                                          Sdf.VariabilityUniform).default = ["xformOp:translate"]

    return Debris


def peak_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ruin")
    parser.add_argument("--blocks", type=int, default=3, help="how many blocks to load, one at a time (default 3)")
    parser.add_argument("--all", action="store_true", help="also open the ruin with everything loaded")
    parser.add_argument("--synthetic", metavar="CITY", help="first write RUIN from CITY with a stand-in processor")
    parser.add_argument("--pieces", type=int, default=40, help="meshes per building with --synthetic (default 40)")
    args = parser.parse_args(argv)
    import ruinkit  # noqa: F401
    from pxr import Sdf, Usd

    ruin = Path(args.ruin)
    if args.synthetic:
        global Debris
        Debris = _debris_class()
        synthetic_ruin(Path(args.synthetic), ruin, args.pieces)
    blocks = blocks_of(ruin)
    if not blocks:
        print(f"{ruin} has no payload shards: write it with --shards block")
        return 1
    n_buildings = sum(len(b) for b, _ in blocks.values())
    arcs = base_arcs(ruin, [p for paths, _ in blocks.values() for p in paths])
    times, cpus, stage = [], [], None
    for _ in range(3):
        t, c = time.perf_counter(), time.process_time()
        stage = Usd.Stage.Open(str(ruin), load=Usd.Stage.LoadNone)
        times.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    n_prims = sum(1 for _ in stage.Traverse())
    n_files = len(stage.GetUsedLayers())
    print(f"{len(blocks)} blocks, {n_buildings} buildings with payloads; the base composes "
          f"{arcs['payload']} of them by payload, {arcs['reference']} by reference"
          + ("  (referenced assets are read at open)" if arcs["reference"] else ""))
    print(f"open unloaded:      {times[0]:7.3f} s first (files read; CPU {cpus[0]:.3f} s), {min(times[1:]):.3f} s "
          f"again (CPU {min(cpus[1:]):.3f} s)  {n_prims:8d} prims  {n_files:5d} layers  "
          f"(target < {OPEN_TARGET_S:g} s: {times[0] / OPEN_TARGET_S:.2f} x target)")
    order = sorted(blocks, key=lambda b: (blocks[b][1], b))
    picks = [order[round(k * (len(order) - 1) / max(1, args.blocks - 1))] for k in range(args.blocks)] \
        if args.blocks > 1 else [order[len(order) // 2]]
    for name in dict.fromkeys(picks):
        paths, size = blocks[name]
        before = set(stage.GetUsedLayers())
        t, c = time.perf_counter(), time.process_time()
        stage.LoadAndUnload([Sdf.Path(p) for p in paths], [])
        dt, dc = time.perf_counter() - t, time.process_time() - c
        n = sum(1 for p in paths for _ in Usd.PrimRange(stage.GetPrimAtPath(p)))
        read = len(set(stage.GetUsedLayers()) - before)
        print(f"load {name}: {dt:7.3f} s (CPU {dc:.3f} s)  {len(paths):3d} buildings  {size / 1024:8.1f} KiB of "
              f"shards  {read:3d} layers read  {n:7d} prims under them  "
              f"(target < {LOAD_TARGET_S:g} s: {dt / LOAD_TARGET_S:.2f} x target)")
        stage.LoadAndUnload([], [Sdf.Path(p) for p in paths])
    if args.all:
        t, c = time.perf_counter(), time.process_time()
        full = Usd.Stage.Open(str(ruin))
        dt, dc = time.perf_counter() - t, time.process_time() - c
        print(f"open loaded:        {dt:7.3f} s (CPU {dc:.3f} s)  {sum(1 for _ in full.Traverse()):8d} prims")
    print(f"peak memory of this process: {peak_mb():.0f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
