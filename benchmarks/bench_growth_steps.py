"""CPU seconds of the processors after collapse (ivy, moss, trees) on an existing ruin, and of
the one read of the standing geometry they share (ruinkit.standing).

    python benchmarks/bench_growth_steps.py SCENE RUIN [--only ivy,moss,trees] [--jobs 2]

RUIN is the root layer of an earlier `ruinkit apply SCENE -o RUIN` (its fracture and collapse
layers are kept; the processors given are run again over them, in this process, as
`ruinkit apply SCENE -o RUIN --only ...` does). Prints each processor's CPU and wall seconds,
the shared read's, and its share of the total. CPU seconds are what to compare on a shared
machine; run the same command with the code before a change for a before/after (the same
ruin copied twice).
"""

from __future__ import annotations

import argparse
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene")
    ap.add_argument("ruin")
    ap.add_argument("--only", default="ivy,moss,trees")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()

    from ruinkit import registry, standing
    from ruinkit.pipeline import apply

    only = [n for n in args.only.split(",") if n]
    times: dict[str, tuple[float, float]] = {}
    available = registry.available()
    classes = []
    for name in only:
        cls = available[name]
        orig = cls.run

        def run(self, ctx, _orig=orig, _name=name):
            c0, t0 = time.process_time(), time.perf_counter()
            try:
                return _orig(self, ctx)
            finally:
                times[_name] = (time.process_time() - c0, time.perf_counter() - t0)

        classes.append((cls, orig))
        cls.run = run
    reads: list[float] = []
    read = standing.read

    def timed_read(*a, **k):
        c0 = time.process_time()
        try:
            return read(*a, **k)
        finally:
            reads.append(time.process_time() - c0)

    standing.read = timed_read
    c0, t0 = time.process_time(), time.perf_counter()
    try:
        apply(args.scene, args.ruin, only=only, jobs=args.jobs)
    finally:
        standing.read = read
        for cls, orig in classes:
            cls.run = orig
    total_cpu, total_wall = time.process_time() - c0, time.perf_counter() - t0
    print(f"{args.ruin}: --only {','.join(only)} --jobs {args.jobs}")
    for name in only:
        cpu, wall = times.get(name, (float("nan"), float("nan")))
        print(f"  {name:8s} {cpu:7.2f} s CPU  {wall:7.2f} s wall")
    steps = sum(times.get(n, (0.0, 0.0))[0] for n in only)
    print(f"  standing geometry read {len(reads)} time(s): {sum(reads):.2f} s CPU "
          f"({100 * sum(reads) / max(steps, 1e-9):.0f} % of the steps' {steps:.2f} s)")
    print(f"  whole run {total_cpu:.2f} s CPU, {total_wall:.2f} s wall (this process)")


if __name__ == "__main__":
    main()
