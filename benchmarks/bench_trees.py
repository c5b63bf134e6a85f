"""Trees benchmark: tree growth and new vegetation on the sample town.

    .venv/bin/python benchmarks/bench_trees.py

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


def main() -> None:
    town = REPO / "samples" / "town" / "town.usda"
    print(f"trees benchmark (cores: {os.cpu_count()}; timings vary on a shared machine)")
    if not town.exists():
        print("  samples/town/town.usda is missing: nothing to measure")
        return
    with tempfile.TemporaryDirectory() as tmp:
        runs = ({}, {"density": 1.0}, {"density": 3.0, "maxInstances": 50000}, {"vegetation": False})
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
