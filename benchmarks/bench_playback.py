"""Playback benchmark: what a viewer pays to open a ruin and to play one frame of it.

    .venv/bin/python benchmarks/bench_playback.py [RUIN] [--frames N]

RUIN defaults to out/town.ruin.usda (``make demo``). Printed:

* opening: ``Usd.Stage.Open`` of the whole ruin, and for viewing (the physics sublayers left
  out, as ``ruinkit render`` does) — target < 0.5 s; prims in each;
* one frame: a ``Usd.AttributeQuery`` per time-varying attribute (as a viewer's scene delegate
  caches them), then ``Get`` of every query at one time code, the median over N frames spread
  over the timeline — target < 40 ms; the number of time-varying attributes;
* what dominates: the frame's time per attribute name (the six largest);
* samples that never change: time-sampled attributes whose samples all hold one value (these
  could be a default and cost a viewer an interpolation per frame for nothing).

Timings are wall-clock on whatever machine runs it (the figures depend on its load); the frame
is also given in CPU time of the process, which load changes much less.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

OPEN_TARGET_S = 0.5
FRAME_TARGET_MS = 40.0


def _timed(func, repeat=3):
    best, out = float("inf"), None
    for _ in range(repeat):
        t = time.perf_counter()
        out = func()
        best = min(best, time.perf_counter() - t)
    return best, out


def constant_samples(stage) -> tuple[int, int]:
    """(time-sampled attribute specs whose samples are all equal, time-sampled specs), over the
    layers of the stage's layer stack."""
    from pxr import Sdf

    same = total = 0
    for layer in stage.GetLayerStack(includeSessionLayers=False):
        paths = []

        def visit(path, layer=layer, paths=paths):
            if path.IsPropertyPath() and layer.GetNumTimeSamplesForPath(path) > 1:
                paths.append(path)

        layer.Traverse(Sdf.Path.absoluteRootPath, visit)
        for path in paths:
            total += 1
            times = layer.ListTimeSamplesForPath(path)
            first = layer.QueryTimeSample(path, times[0])
            if all(layer.QueryTimeSample(path, t) == first for t in times[1:]):
                same += 1
    return same, total


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ruin", nargs="?", default=str(ROOT / "out" / "town.ruin.usda"))
    parser.add_argument("--frames", type=int, default=12)
    args = parser.parse_args(argv)
    import ruinkit  # noqa: F401
    from pxr import Usd

    from ruinkit.preview.frames import open_ruin

    ruin = Path(args.ruin)
    if not ruin.exists():
        print(f"{ruin} does not exist: make it with `ruinkit apply samples/town/town.usda -o {ruin}`")
        return 1
    t_full, full = _timed(lambda: Usd.Stage.Open(str(ruin)), 2)
    n_full = sum(1 for _ in full.Traverse())
    t_view, view = _timed(lambda: open_ruin(ruin, drawn_only=True), 2)
    n_view = sum(1 for _ in view.Traverse())
    print(f"open, whole ruin:      {t_full:7.3f} s   {n_full:8d} prims")
    print(f"open, for viewing:     {t_view:7.3f} s   {n_view:8d} prims   "
          f"(target < {OPEN_TARGET_S} s: {t_view / OPEN_TARGET_S:.2f} x target)")
    t0 = time.perf_counter()
    queries = [Usd.AttributeQuery(a) for p in view.Traverse() for a in p.GetAttributes()
               if a.ValueMightBeTimeVarying()]
    t_q = time.perf_counter() - t0
    start, end = view.GetStartTimeCode(), view.GetEndTimeCode()
    frames = [start + (end - start) * (k + 0.5) / args.frames for k in range(args.frames)]
    per, cpu = [], []
    for tc in frames:
        t, c = time.perf_counter(), time.process_time()
        for q in queries:
            q.Get(tc)
        per.append((time.perf_counter() - t) * 1000)
        cpu.append((time.process_time() - c) * 1000)
    med = statistics.median(per)
    print(f"time-varying attributes: {len(queries)} (queries built in {t_q:.3f} s)")
    print(f"one frame, all queries: {med:7.1f} ms median over {len(frames)} frames "
          f"(min {min(per):.1f}, max {max(per):.1f}; target < {FRAME_TARGET_MS:g} ms: "
          f"{med / FRAME_TARGET_MS:.2f} x target)")
    # CPU time of this (single-threaded) loop: what the frame costs when the machine is shared
    print(f"one frame, CPU time:    {statistics.median(cpu):7.1f} ms median "
          f"({statistics.median(cpu) / FRAME_TARGET_MS:.2f} x target)")
    groups: dict[str, list] = {}
    for q in queries:
        groups.setdefault(q.GetAttribute().GetName(), []).append(q)
    share = []
    for name, qs in groups.items():
        t = time.perf_counter()
        for tc in frames:
            for q in qs:
                q.Get(tc)
        share.append(((time.perf_counter() - t) * 1000 / len(frames), name, len(qs)))
    print("what one frame spends its time on (attribute name: ms per frame, attributes):")
    for ms, name, n in sorted(share, reverse=True)[:6]:
        print(f"  {name:32s} {ms:7.1f} ms  {n:6d}")
    same, total = constant_samples(full)
    print(f"time-sampled attributes whose samples never change: {same} of {total}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
