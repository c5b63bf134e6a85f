"""Collapse benchmark: the sample town's bake, and 5,000 fragments falling for 10 simulated s.

    .venv/bin/python benchmarks/bench_collapse.py [--jobs N] [--skip-town] [--fragments 5000]
    .venv/bin/python benchmarks/bench_collapse.py --metrics RUIN.usda [RUIN2.usda ...]

``--metrics`` prints how existing ruins read (ruinkit_collapse.metrics: roof and top floor
gone, wall outlines, fragments flagged broken that never moved, fragments in the air at each
year, inside other buildings, under the ground) against the targets of docs/collapse.md.

Prints the bake time of the sample town's collapse (its fracture is run first and not
counted), fragments x frames per second, and where the time goes (a profile of a
single-process run: MuJoCo stepping, model compiles, support graph, reading, authoring).
Figures depend on the machine and on what else runs on it.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
TOWN = REPO / "samples" / "town" / "town.usda"


def _profile_rows(prof: cProfile.Profile) -> dict[str, float]:
    st = pstats.Stats(prof)
    rows = {}
    want = {"mj_step": "MuJoCo stepping", "compile": "MuJoCo model compile", "settle": "support graph",
            "read_building": "reading the stage", "write_bake": "writing the bake (Sdf)",
            "write_physics": "writing the physics layer (Sdf)", "fall": "falls (all of simulate.py)",
            "collapse_building": "buildings (graph + falls)"}
    for (file, line, name), (cc, nc, tt, ct, callers) in st.stats.items():
        if file == "~":  # built-ins: "<built-in method mujoco._functions.mj_step>"
            key = "mj_step" if "mj_step" in name else "compile" if "_specs.compile" in name else None
        else:
            key = name if "ruinkit_collapse" in file else None
        if key in want:
            rows[want[key]] = rows.get(want[key], 0.0) + ct
    return rows


def bench_town(jobs: int) -> None:
    import ruinkit
    from pxr import Sdf

    if not TOWN.exists():
        print("sample town not found; skipped")
        return
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "town.ruin.usda"
        t0 = time.perf_counter()
        ruinkit.apply(TOWN, out, only=["fracture"], jobs=jobs)
        print(f"town fracture (not counted): {time.perf_counter() - t0:.1f} s")
        t0 = time.perf_counter()
        res = ruinkit.apply(TOWN, out, only=["collapse"], jobs=jobs)
        wall = time.perf_counter() - t0
        step = [s for s in res.steps if s.processor == "collapse"][0]
        layer = Sdf.Layer.FindOrOpen(str(out.parent / "town.ruin_layers" / "collapse.usdc"))
        info = dict(layer.customLayerData["ruinkitCollapse"])
        buildings = {k: dict(v) for k, v in dict(info["buildings"]).items()}
        fell = sum(v["fell"] for v in buildings.values())
        frags = fell + sum(v["standing"] for v in buildings.values())
        sim_s = sum(v["simulatedSeconds"] for v in buildings.values())
        samples = _count_samples(layer)
        print(f"town collapse, --jobs {jobs}: {step.seconds:.1f} s in the processor ({wall:.1f} s with the "
              f"pipeline), {len(buildings)} buildings, {frags} fragments, {fell} fell, {sim_s:.0f} simulated s "
              f"in all, {samples} translate samples written")
        print(f"  fragments x frames baked per second: {samples / step.seconds:,.0f}")
        for path, v in sorted(buildings.items()):
            print(f"  {path}: onset {v['onset']:.1f}, world {v.get('world', '-')}, {v['events']} falls, "
                  f"{v['fell']} fell, {v.get('putBack', 0)} rested in place, {v['simulatedSeconds']:.0f} "
                  f"simulated s, {v.get('mujocoWarnings', 0)} MuJoCo warnings")
        print_metrics(out)
        prof = cProfile.Profile()
        prof.enable()
        t0 = time.perf_counter()
        ruinkit.apply(TOWN, out, only=["collapse"], jobs=1)
        one = time.perf_counter() - t0
        prof.disable()
        print(f"where the time goes (one process, profiled, {one:.1f} s wall):")
        for name, secs in sorted(_profile_rows(prof).items(), key=lambda x: -x[1]):
            print(f"  {name:34s} {secs:7.1f} s")


def print_metrics(path) -> dict:
    """Print the must-show metrics of one ruin (see ruinkit_collapse.metrics) and return them."""
    from pxr import Usd

    from ruinkit_collapse import metrics

    t0 = time.perf_counter()
    stage = Usd.Stage.Open(str(path))
    m = metrics.measure(stage)
    s = metrics.summary(m)
    print(f"{path} at year {m['year']:g} (fall window {m['window']:g} years; measured in "
          f"{time.perf_counter() - t0:.1f} s):")
    print(f"  {'building':40s} onset  roof>0.3m topfloor outlineStd  broke stuck inOther under embedded far farthest")
    for b, v in m["buildings"].items():
        def f(x, fmt="{:5.0%}"):
            return " " * (len(fmt.format(0.5)) - 1) + "-" if x is None else fmt.format(x)
        print(f"  {b:40s} {v['onset']:5.1f}  {f(v['roofMoved'])}    {f(v['topFloorMoved'])}   "
              f"{f(v['outlineStd'], '{:5.2f} m')}  {v['broke']:5d} {v['stuck']:5d} {v['inOther']:7d} "
              f"{v['underGround']:5d} {v['embedded']:8d} {v['far']:3d} {v['farthest']:6.1f} m")
    years = ", ".join(f"{y}: {a:.1%}" for y, a in m["airborne"].items() if y % 5 == 0)
    print(f"  in the air (share of all fragments) by year: {years}; worst year {m['airborneMax']:.1%}")
    print(f"  must-shows, {s['early']} buildings with onset < 25: roof >= 50 % moved {s['roofHalfGone']} "
          f"(target 2 of 3), top floor >= 30 % {s['topFloor30']} (of those with a floor above the ground), a facade outline std >= 0.5 m "
          f"{s['outline05']}; breakYear but within 5 cm {s['stuckShare']:.1%} (target <= 10 %); "
          f"in the air at worst {s['airborneMax']:.1%} (<= 2 %); inside another building {s['inOther']}, "
          f"> 2 cm under ground {s['underGround']}, > 10 m away {s['far']} (all 0); standing but under the "
          f"ground as the scene was built {s['embedded']}")
    return m


def _count_samples(layer) -> int:
    count = 0

    def visit(path):
        nonlocal count
        if path.IsPropertyPath() and path.name == "xformOp:transform:collapse":
            count += layer.GetNumTimeSamplesForPath(path)

    layer.Traverse(layer.pseudoRoot.path, visit)
    return count


def bench_fall(n: int) -> None:
    from pxr import Sdf

    from ruinkit_collapse import author
    from ruinkit_collapse.simulate import Body, SimSettings, fall

    rng = np.random.default_rng(0)
    side = int(np.ceil(np.sqrt(n / 10)))
    shapes, pos = [], []
    for i in range(n):  # 10 layers of random convex hulls (8 jittered box corners), 0.4 m apart
        corners = np.array([[x, y, z] for x in (-.18, .18) for y in (-.18, .18) for z in (-.18, .18)])
        shapes.append(corners + rng.uniform(-0.03, 0.03, corners.shape))
        pos.append([(i % side) * 0.45, ((i // side) % side) * 0.45, 0.3 + (i // (side * side)) * 0.45
                    + rng.uniform(0, 0.05)])
    pos = np.array(pos, float)
    rot = np.repeat(np.eye(3)[None], n, axis=0)
    bodies = [Body(np.array([i]), rng.normal(0, 0.3, 3), np.zeros(3)) for i in range(n)]
    s = SimSettings(max_seconds=10.0, rest_time=1e9)
    t0 = time.perf_counter()
    f = fall(shapes, pos, rot, bodies, np.zeros(0, np.int64), 0.0, np.array([0, 0, 1.0]), s)
    sim = time.perf_counter() - t0
    frames = len(next(iter(f.pos.values())))
    print(f"{n} fragments falling for {f.seconds:.1f} simulated s ({frames} frames at 24 fps): {sim:.1f} s, "
          f"{n * frames / sim:,.0f} fragments x frames per second")
    layer = Sdf.Layer.CreateAnonymous(".usdc")
    records = []
    for i in range(n):
        d, q = author.to_parent_space(np.eye(3), f.pos[i], f.quat[i])
        records.append((f"/W/f{i:05d}", 1.0, np.arange(len(d), dtype=float), d, q, None))
    t0 = time.perf_counter()
    written = author.write_bake(layer, records)
    wr = time.perf_counter() - t0
    print(f"  writing its {written:,} time samples (Sdf, in a change block): {wr:.2f} s, "
          f"{n * frames / wr:,.0f} fragments x frames per second")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--fragments", type=int, default=5000)
    ap.add_argument("--skip-town", action="store_true")
    ap.add_argument("--skip-fall", action="store_true")
    ap.add_argument("--metrics", nargs="+", metavar="RUIN", help="print the metrics of these ruins and stop")
    args = ap.parse_args(argv)
    import ruinkit  # noqa: F401

    if args.metrics:
        for path in args.metrics:
            print_metrics(path)
        return 0

    if not args.skip_fall:
        bench_fall(args.fragments)
    if not args.skip_town:
        bench_town(args.jobs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
