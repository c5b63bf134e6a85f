"""Ivy growth speed beside Blender's IvyGen, and ivy length over time.

Prints nodes and leaves grown per second on the one-floor house and the 23,232-triangle
facade of ``../shared/bench/buildings/`` (one root at the foot of the front wall, max length
6 m, ivy size 0.02 m: IvyGen's settings in ../shared/README.md) and on the sample town
(default settings), with where the time goes; writes a plot of ivy length over the years
to ``benchmarks/results/ivy_length.png``.

    .venv/bin/python benchmarks/bench_ivy.py [--repeat N] [--no-plot] [--ruin RUIN [--ruin-only]]

Timings are wall-clock on whatever machine runs it; on a shared machine they vary.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

import ruinkit  # noqa: F401  (registers the schema)
from pxr import Gf, Sdf, Usd, UsdGeom

from ruinkit.arrays import int_array, vec3f_array

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
BUILDINGS = SHARED / "bench" / "buildings"

# Blender IvyGen (../shared/README.md): nodes, leaves, seconds
BLENDER = {"a_house_1floor": (97_719, 99_530, 2.2), "c_facade_8floor": (85_314, 102_261, 2.3)}
# IvyGen's node count comes from its own branching rules; this many branches gives a plant
# of about its size (~100k nodes) with Luft's other defaults, so the rates compare like for like
MAX_BRANCHES = 1000
ROOTS = {"a_house_1floor": (2.8, -0.02, 0.02), "c_facade_8floor": (3.0, -0.35, 0.02)}


def read_obj(path: Path):
    """Vertices (n, 3) and triangles (t, 3) of a triangulated OBJ (v/f lines only)."""
    verts, faces = [], []
    for line in path.read_text().splitlines():
        if line.startswith("v "):
            verts.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("f "):
            idx = [int(tok.split("/")[0]) - 1 for tok in line.split()[1:]]
            for k in range(1, len(idx) - 1):
                faces.append([idx[0], idx[k], idx[k + 1]])
    return np.array(verts, float), np.array(faces, np.int64)


def house_stage(obj: Path, root=None) -> Usd.Stage:
    """An in-memory Z-up metre stage holding the OBJ as building ``/World/House`` and, if
    ``root`` is given, a user ivy root ``/World/Root`` (RuinIvyAPI) there."""
    verts, faces = read_obj(obj)
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/World").GetPrim())
    UsdGeom.Xform.Define(stage, "/World/House")
    m = UsdGeom.Mesh.Define(stage, "/World/House/Walls")
    m.CreatePointsAttr().Set(vec3f_array(verts))
    m.CreateFaceVertexCountsAttr().Set(int_array(np.full(len(faces), 3)))
    m.CreateFaceVertexIndicesAttr().Set(int_array(faces.ravel()))
    if root is not None:
        x = UsdGeom.Xform.Define(stage, "/World/Root")
        x.AddTranslateOp().Set(Gf.Vec3d(*root))
        x.GetPrim().AddAppliedSchema("RuinIvyAPI")
    return stage


def run(stage, years=50.0, seed=0, **settings):
    """The ivy processor on ``stage`` (in memory); returns its result dict."""
    from ruinkit import params as P
    from ruinkit.processor import Context
    from ruinkit.progress import Progress
    from ruinkit.scene import discover
    from ruinkit.timeline import Timeline
    from ruinkit_ivy import IvyProcessor, grow_stage

    layer = Sdf.Layer.CreateAnonymous(".usdc")
    resolved = P.resolve({"ivy": IvyProcessor}, {"ivy": settings})["ivy"]
    timeline = Timeline(years=years)
    ctx = Context(IvyProcessor(), stage, layer, resolved, seed, timeline, discover(stage), Progress(None))
    res = grow_stage(ctx)
    res["layer"] = layer
    res["timeline"] = timeline
    return res


def _line(label, res, blender=None):
    s = res["seconds"]
    grow = s["grow"]
    cpu = s["grow.cpu"]
    rate = res["nodes"] / grow
    text = (f"{label:<18} {res['nodes']:>9,} nodes {res['leaves']:>9,} leaves; growth {grow:6.2f} s wall, "
            f"{cpu:6.2f} s CPU: {rate:>9,.0f} nodes/s wall ({res['nodes'] / cpu:,.0f}/s CPU), "
            f"{res['leaves'] / grow:,.0f} leaves/s wall\n{'':<18} where the time goes: read {s['read']:.2f} s, "
            f"growth {grow:.2f} s (Embree rays {s['grow.rays']:.2f} s, BVH builds {s['grow.index']:.2f} s, "
            f"numpy {grow - s['grow.rays'] - s['grow.index']:.2f} s), leaves + USD authoring {s['write']:.2f} s; "
            f"processor {s['total']:.2f} s wall, {s['cpu']:.2f} s CPU")
    if blender:
        bn, bl, bs = blender
        text += (f"\n{'':<18} Blender IvyGen: {bn:,} nodes, {bl:,} leaves in {bs} s ({bn / bs:,.0f} nodes/s): "
                 f"ours {rate / (bn / bs):.1f}x by wall clock, {res['nodes'] / cpu / (bn / bs):.1f}x by CPU time")
    print(text, flush=True)


def length_over_time(res):
    """(years, metres of visible stem) from the authored layer."""
    stage = Usd.Stage.Open(res["layer"])
    tl = res["timeline"]
    # the layer alone: its ancestors are overs, so walk every prim
    curves = [UsdGeom.BasisCurves(p) for p in stage.TraverseAll() if p.IsA(UsdGeom.BasisCurves)]
    ys = np.linspace(0, tl.years, 51)
    total = []
    for y in ys:
        t = tl.timecode(y)
        length = 0.0
        for c in curves:
            pts = np.asarray(c.GetPointsAttr().Get(t), float)
            w = np.asarray(c.GetWidthsAttr().Get(t), float)
            counts = np.asarray(c.GetCurveVertexCountsAttr().Get())
            seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
            live = (w[1:] > 0) | (w[:-1] > 0)
            ends = np.cumsum(counts)[:-1] - 1
            seg[ends] = 0.0
            length += float(seg[live].sum())
        total.append(length)
    return ys, np.array(total)


def ruin_figures(ruin: Path) -> None:
    """What issue 12 asks of ivy, measured on a composed ruin: on every building with walls
    the highest living stem at the last year over the wall height, and living stem length at
    the last year over its maximum; with the ivy step's time from the run record."""
    import json

    from ruinkit.timeline import Timeline
    from ruinkit_ivy.measure import living_length, reach_by_building

    stage = Usd.Stage.Open(str(ruin))
    tl = Timeline.from_stage(stage)
    up = np.eye(3)[2 if UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z else 1]
    print(f"ruin {ruin}:")
    record = ruin.with_name(ruin.name.replace(".usda", ".run.json"))
    if record.exists():
        for step in json.loads(record.read_text()).get("steps", []):
            if step["processor"] == "ivy" and not step.get("kept"):
                print(f"  ivy step {step['seconds']:.2f} s wall, peak {step['peak_rss_mb']:.0f} MB")
    reach = reach_by_building(stage, tl.end, up)
    worst = min((v["ratio"] for v in reach.values()), default=0.0)
    for b, v in sorted(reach.items()):
        print(f"  {b.rsplit('/', 1)[-1]:<14} {v['plants']:>3} plants  wall {v['wall']:5.1f} m  "
              f"living ivy up to {v['reach']:5.1f} m  ({100 * v['ratio']:.0f} %)")
    print(f"  lowest reach: {100 * worst:.0f} % of wall height (goal: at least 60 %)")
    lengths = [(y, living_length(stage, tl.timecode(y))) for y in np.arange(0, tl.years + 1e-9, 5.0)]
    top = max(v for _, v in lengths) or 1.0
    print("  living stem (m): " + ", ".join(f"y{y:.0f} {v:.0f}" for y, v in lengths))
    print(f"  at year {tl.years:g}: {100 * lengths[-1][1] / top:.0f} % of its maximum (goal: at least 90 %)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=1, help="runs per scene (the best is printed)")
    ap.add_argument("--no-plot", action="store_true")
    ap.add_argument("--ruin", help="also print the issue-12 figures of an existing ruin (e.g. the demo "
                                   "apply's): reach per building, living length, the ivy step's seconds")
    ap.add_argument("--ruin-only", action="store_true", help="only the --ruin figures")
    args = ap.parse_args(argv)
    if args.ruin:
        ruin_figures(Path(args.ruin))
        if args.ruin_only:
            return 0
    import os

    print(f"ivy benchmark; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores "
          "(on a shared machine wall-clock figures vary; CPU time is steadier)")
    curves = {}
    for name in ("a_house_1floor", "c_facade_8floor"):
        obj = BUILDINGS / f"{name}.obj"
        if not obj.exists():
            print(f"{name}: {obj} not found, skipped")
            continue
        best = None
        for _ in range(args.repeat):
            res = run(house_stage(obj, ROOTS[name]), autoRoots=False, maxLength=6.0, size=0.02,
                      maxBranches=MAX_BRANCHES, startYear=0.0)
            if best is None or res["seconds"]["grow"] < best["seconds"]["grow"]:
                best = res
        _line(name, best, BLENDER[name])
        curves[name] = best
    town = REPO / "samples" / "town" / "town.usda"
    if town.exists():
        best = None
        for _ in range(args.repeat):
            res = run(Usd.Stage.Open(str(town)))
            if best is None or res["seconds"]["grow"] < best["seconds"]["grow"]:
                best = res
        _line("sample town", best)
        print(f"{'':<18} {best['plants']} plants (goal: 200,000 nodes over the town in under 4 s)")
        curves["sample town"] = best
    if not args.no_plot and curves:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 4))
        for label, res in curves.items():
            ys, total = length_over_time(res)
            ax.plot(ys, total, label=label)
        ax.set_xlabel("year")
        ax.set_ylabel("visible ivy stem (m)")
        ax.set_title("ivy length over time")
        ax.legend()
        out = REPO / "benchmarks" / "results" / "ivy_length.png"
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=100, bbox_inches="tight")
        print(f"wrote {out.relative_to(REPO)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
