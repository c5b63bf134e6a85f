"""Trees benchmark: tree growth and new vegetation on the sample town.

    .venv/bin/python benchmarks/bench_trees.py [--ruin RUIN [--ruin-only]]

Runs the trees processor through ``ruinkit.apply`` on ``samples/town/town.usda`` (unfractured:
ground vegetation only; rubble needs fracture and collapse first) at a few densities, and
prints wall-clock and CPU seconds and the instance counts. On a shared machine the wall clock
varies run to run; the CPU time is steadier.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import ruinkit
from pxr import Usd, UsdGeom
from ruinkit_trees import TreesProcessor

REPO = Path(__file__).resolve().parents[1]


def ruin_figures(ruin: Path) -> None:
    """What issue 12 asks of new vegetation, measured on a composed ruin: species, the tallest
    pioneers at the last year, plants on asphalt away from its edges and cracks or on a roof
    that stands, and the share of the rubble (seen from the sky) under a plant at the last year."""
    import json

    import numpy as np
    from ruinkit_trees.measure import heap_cover, plants_at, rubble_cover, surface_under

    stage = Usd.Stage.Open(str(ruin))
    end = stage.GetEndTimeCode()
    print(f"ruin {ruin}:")
    record = ruin.with_name(ruin.name.replace(".usda", ".run.json"))
    if record.exists():
        for step in json.loads(record.read_text()).get("steps", []):
            if step["processor"] == "trees" and not step.get("kept"):
                print(f"  trees step {step['seconds']:.2f} s wall, peak {step['peak_rss_mb']:.0f} MB")
    p = plants_at(stage, end)
    names = sorted(set(p.species))
    print(f"  {len(p.points)} plants, {len(names)} species: " +
          ", ".join(f"{n} {int((p.species == n).sum())}" for n in names))
    pioneers = np.isin(p.species, ("Birch", "Willow"))
    if pioneers.any():
        print(f"  tallest pioneer at the last year: {p.height[pioneers].max():.1f} m (goal: 8-15 m)")
    on, _ = surface_under(stage, p.points, end)
    roof = sum(1 for path, sub in zip(on, p.substrate) if path and "/Roof" in path and sub != "rubble")
    hard_inside = int(((p.substrate != "edge") & np.array([bool(path) and any(w in path.lower() for w in
                       ("road", "street", "asphalt")) for path in on])).sum())
    print(f"  on a standing roof: {roof}; on a road prim away from its edges and cracks: {hard_inside} "
          "(goal: 0; faces of a mixed ground mesh are checked in tests/test_town_e2e.py)")
    area, cover = rubble_cover(stage, end, end)
    print(f"  rubble seen from the sky: {area:.0f} m2, {100 * cover:.0f} % under a plant (goal: at least 50 %)")
    h_area, h_cover = heap_cover(stage, end)
    if h_area > 0:
        print(f"  collapse's rubble heaps: {h_area:.0f} m2, {100 * h_cover:.0f} % under a plant (goal: at least 50 %)")
    else:
        print("  collapse's rubble heaps: none in this ruin")


def main() -> None:
    import argparse

    ap = argparse.ArgumentParser(description="trees benchmark")
    ap.add_argument("--ruin", help="also print the issue-12 figures of an existing ruin (e.g. the demo apply's)")
    ap.add_argument("--ruin-only", action="store_true", help="only the --ruin figures")
    args = ap.parse_args()
    if args.ruin:
        ruin_figures(Path(args.ruin))
        if args.ruin_only:
            return
    town = REPO / "samples" / "town" / "town.usda"
    print(f"trees benchmark (cores: {os.cpu_count()}; timings vary on a shared machine)")
    if not town.exists():
        print("  samples/town/town.usda is missing: nothing to measure")
        return
    with tempfile.TemporaryDirectory() as tmp:
        runs = ({}, {"density": 2.0}, {"density": 4.0, "maxInstances": 50000}, {"vegetation": False})
        for k, settings in enumerate(runs):
            out = Path(tmp) / f"o{k}" / "town.ruin.usda"
            cpu = time.process_time()
            result = ruinkit.apply(town, out, processors={"trees": TreesProcessor}, settings={"trees": settings})
            cpu = time.process_time() - cpu
            stage = Usd.Stage.Open(str(out))
            counts = {p.GetName(): len(UsdGeom.PointInstancer(p).GetPositionsAttr().Get())
                      for p in stage.Traverse() if p.IsA(UsdGeom.PointInstancer)}
            trees = sum(1 for p in stage.Traverse() if p.GetAttribute("xformOp:scale:trees"))
            step = result.steps[0]
            label = ", ".join(f"{k}={v}" for k, v in settings.items()) or "defaults"
            print(f"  town, {label}: {step.seconds:.2f} s wall ({cpu:.2f} s CPU incl. composition), "
                  f"{trees} trees growing, instances {counts or 'none'}, peak RSS {step.peak_rss_mb:.0f} MB")


if __name__ == "__main__":
    main()
