"""Playback benchmark: what a viewer pays per frame to read a ruin's time-varying values.

    .venv/bin/python benchmarks/bench_playback.py RUIN.usda [RUIN2.usda ...] [--frames 5]

For each ruin: opens it, counts the attributes whose value might vary over time (what a
viewer's scene delegate must read again every frame), makes one ``Usd.AttributeQuery`` per
such attribute, as Hydra's delegate does, and times reading all of them at a few frames
(the median is printed). The counts are split by what the attribute is (transforms, moss,
visibility, curves and instancers, other), so a change in one processor shows where it is.
Timings depend on the machine; on a shared machine they vary run to run.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections import Counter

import numpy as np
from pxr import Usd


def kind(attr: Usd.Attribute) -> str:
    name = attr.GetName()
    if name.startswith("xformOp:"):
        return "transforms"
    if "moss" in name.lower() or name == "primvars:displayColor":
        return "moss/colour"
    if name == "visibility":
        return "visibility"
    if name in ("points", "widths", "positions", "orientations", "scales", "protoIndices", "curveVertexCounts"):
        return "curves/instancers"
    if name.startswith("inputs:"):
        return "material inputs"
    return "other"


def measure(path: str, frames: int) -> dict:
    t = time.perf_counter()
    stage = Usd.Stage.Open(path)
    opened = time.perf_counter() - t
    queries, kinds = [], Counter()
    for prim in stage.TraverseAll():
        for attr in prim.GetAttributes():
            if attr.ValueMightBeTimeVarying():
                queries.append(Usd.AttributeQuery(attr))
                kinds[kind(attr)] += 1
    start, end = stage.GetStartTimeCode(), stage.GetEndTimeCode()
    times = np.linspace(start, end, frames + 2)[1:-1]  # between samples, where values interpolate
    costs = []
    for tc in times:
        code = Usd.TimeCode(float(tc))
        t = time.perf_counter()
        for q in queries:
            q.Get(code)
        costs.append(time.perf_counter() - t)
    return {"open": opened, "varying": len(queries), "kinds": kinds, "frame": statistics.median(costs)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("ruins", nargs="+")
    ap.add_argument("--frames", type=int, default=5)
    args = ap.parse_args()
    rows = [(path, measure(path, args.frames)) for path in args.ruins]
    for path, r in rows:
        split = ", ".join(f"{k} {v:,}" for k, v in sorted(r["kinds"].items()))
        print(f"{path}: {r['varying']:,} time-varying attributes ({split}); reading one frame "
              f"{r['frame'] * 1000:.1f} ms (median of {args.frames}); stage open {r['open']:.2f} s")
    if len(rows) > 1:
        a, b = rows[0][1], rows[-1][1]
        print(f"last vs first: {b['varying'] / max(a['varying'], 1):.2f}x the attributes, "
              f"{b['frame'] / max(a['frame'], 1e-9):.2f}x the time per frame")


if __name__ == "__main__":
    main()
