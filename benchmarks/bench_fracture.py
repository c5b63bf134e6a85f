"""Fracture benchmark: the three thesis-like buildings, both variants, shell and volume.

    .venv/bin/python benchmarks/bench_fracture.py [--repeat N] [--profile NAME]

Each run goes through ``ruinkit.apply`` (only the fracture processor) on a USD scene made
from ``../shared/bench/buildings/*.obj``; the volume runs use the very sites of the Blender
Cell Fracture runs in ``../shared/bench/sites/``. Printed: vertices, triangles, fragments,
seconds of the fracture itself (geometry) and of the whole processor (reading, adjacency,
authoring included), and the ratios against the thesis and Blender figures of
``../shared/README.md``. Timings are wall-clock and depend on the machine's load.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"

THESIS = {"a_house_1floor": 1.39, "b_house_2floor": 1.95, "c_facade_8floor": 300.47}
BLENDER_LAPTOP = {"a_house_1floor": 10.19, "b_house_2floor": 11.35, "c_facade_8floor": 37.25}
BLENDER_CELLS = {  # 2-core machine, gap6mm meshes: 100 cells, 250 cells (exact), 250 cells (fast)
    "a_house_1floor": (0.5, 1.4, 0.9),
    "b_house_2floor": (0.55, 1.65, 0.9),
    "c_facade_8floor": (15.0, 27.0, 7.4),
}
TARGETS = {("c_facade_8floor", "shell"): 2.0, ("c_facade_8floor", "volume 250"): 2.5,
           ("a_house_1floor", "volume 250"): 0.15, ("b_house_2floor", "volume 250"): 0.15}


def load_obj(path: Path):
    verts, faces = [], []
    for line in path.read_text().splitlines():
        if line.startswith("v "):
            verts.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("f "):
            faces.append([int(tok.split("/")[0]) - 1 for tok in line.split()[1:]])
    return np.array(verts), faces


def make_scene(name: str, folder: Path) -> Path:
    import ruinkit  # noqa: F401
    from pxr import Usd, UsdGeom, Vt

    verts, faces = load_obj(SHARED / "bench" / "buildings" / f"{name}.obj")
    stage = Usd.Stage.CreateNew(str(folder / f"{name}.usda"))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    UsdGeom.Xform.Define(stage, "/World/Building")
    mesh = UsdGeom.Mesh.Define(stage, "/World/Building/walls")
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(verts.astype(np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray([len(f) for f in faces]))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray([i for f in faces for i in f]))
    mesh.CreateSubdivisionSchemeAttr("none")
    stage.Save()
    return folder / f"{name}.usda", len(verts), len(faces)


def run_one(scene: Path, out: Path, settings: dict, repeat: int):
    from ruinkit import apply
    from ruinkit_fracture.processor import FractureProcessor, last_timings

    best = None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        apply(scene, out, only=["fracture"], settings={"fracture": settings},
              processors={"fracture": FractureProcessor})
        total, cpu = time.perf_counter() - t0, time.process_time() - c0
        t = dict(last_timings, total=total, cpu=cpu)
        if best is None or t["total"] < best["total"]:  # the targets are on the whole call
            best = t
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3, help="runs per case; the fastest (total) is shown")
    ap.add_argument("--only", default="", help="substring of the building names to run")
    ap.add_argument("--patterns", action="store_true",
                    help="also run each building with the material break patterns (fracture.pattern = uniform, "
                         "courses, chunky, planks; sites from fragmentSize) to compare their cost")
    ap.add_argument("--profile", default="", help="profile one case, e.g. 'c_facade_8floor_gap6mm:volume 250'")
    args = ap.parse_args(argv)
    if not (SHARED / "bench" / "buildings").is_dir():
        print(f"shared bench data not found at {SHARED}; nothing to run")
        return 0
    import warnings

    warnings.filterwarnings("ignore")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for base in THESIS:
            for variant in ("", "_gap6mm"):
                name = base + variant
                if args.only and args.only not in name:
                    continue
                scene, nv, nt = make_scene(name, tmp)
                cases = [("shell", {"method": "shell"})]
                for n in (100, 250):
                    sites = json.loads((SHARED / "bench" / "sites" / f"{base}_gap6mm_bbox_{n}_seed1.json").read_text())
                    cases.append((f"volume {n}", {"method": "volume", "sitePoints": sites["points"],
                                                  "minFragmentSize": 0.0, "maxFragments": 100000}))
                if args.patterns:
                    for pat in ("uniform", "courses", "chunky", "planks"):
                        cases.append((f"vol {pat}", {"method": "volume", "pattern": pat}))
                    cases.append(("shell course", {"method": "shell", "pattern": "courses"}))
                for label, settings in cases:
                    key = f"{name}:{label}"
                    if args.profile and args.profile != key:
                        continue
                    if args.profile:
                        import cProfile
                        import pstats

                        prof = cProfile.Profile()
                        prof.enable()
                        t = run_one(scene, tmp / "out.usda", settings, 1)
                        prof.disable()
                        pstats.Stats(prof).sort_stats("cumulative").print_stats(35)
                    else:
                        t = run_one(scene, tmp / "out.usda", settings, args.repeat)
                    rows.append((name, label, nv, nt, t))
    hdr = (f"{'building':26s} {'method':11s} {'verts':>6s} {'tris':>6s} {'frags':>6s} {'fracture s':>10s} "
           f"{'adjacency':>9s} {'author':>7s} {'total s':>8s} {'cpu s':>6s} {'thesis x':>9s} {'Blender x':>9s} {'target':>9s}")
    print(hdr)
    print("-" * len(hdr))
    for name, label, nv, nt, t in rows:
        base = name.replace("_gap6mm", "")
        geo = t["fracture"]
        if label.startswith("shell"):
            ref_t, ref_b = THESIS[base], BLENDER_LAPTOP[base]
        else:
            ref_t = THESIS[base]
            cells = BLENDER_CELLS[base]
            ref_b = cells[0] if label.endswith("100") else cells[1]  # vol <pattern> rows: as 250 cells
        target = TARGETS.get((base, label))
        ok = "" if target is None else (f"<{target:g} " + ("ok" if t["total"] < target else "MISS"))
        print(f"{name:26s} {label:11s} {nv:6d} {nt:6d} {t['fragments']:6d} {geo:10.3f} {t['adjacency']:9.3f} "
              f"{t['author']:7.3f} {t['total']:8.3f} {t['cpu']:6.2f} {ref_t / t['total']:8.1f}x "
              f"{ref_b / t['total']:8.1f}x {ok:>9s}")
    print("\nfracture s: the geometry (pieces, cells, fragment arrays, in-piece contacts); adjacency: contacts")
    print("across pieces and anchoring; author: Sdf writes; total: the whole ruinkit.apply call, layer file")
    print("written; cpu s: process CPU time of that call (less sensitive to other jobs than wall time).")
    print("thesis x / Blender x: reference seconds divided by our total seconds (higher is faster).")
    print("Blender reference: shell rows use Cell Fracture on the thesis laptop; volume rows the 2-core runs of")
    print("../shared/README.md with the same sites (exact boolean). Machine shared with other jobs: timings are noisy.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
