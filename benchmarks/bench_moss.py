"""Moss benchmark: speed, and where the moss is, on real scenes.

    .venv/bin/python benchmarks/bench_moss.py [--vertices 1000000] [--skip-town] [--skip-street]
                                              [--ruin RUIN.usda ...]

* Speed: a synthetic street of gridded walls with the requested number of vertices, and the
  sample town (unfractured), run through ``ruinkit.apply`` with the moss processor alone;
  prints the wall-clock time of each phase and the process's CPU time (on a shared machine
  wall clock varies run to run; CPU time less so).
* Where the moss is (``ruinkit_moss.metrics``) at years 10, 25 and 50 with the issue's
  thresholds: on the sample town, the Kenney street (samples/kenney) and a Quaternius farm
  street built from ../shared/assets, and on any ruin given with ``--ruin`` (the demo ruin,
  fractured and collapsed, say).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

import ruinkit
from pxr import Usd, UsdGeom, Vt
from ruinkit_moss import MossProcessor

REPO = Path(__file__).resolve().parents[1]


def synthetic_street(path: Path, vertices: int) -> int:
    """Walls of 250 x 200 quads (50,451 vertices each) on a ground plane, facing each other."""
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, "Z")
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/World").GetPrim())
    g = UsdGeom.Mesh.Define(stage, "/World/Ground")
    g.CreatePointsAttr([(-100, -20, 0), (100, -20, 0), (100, 20, 0), (-100, 20, 0)])
    g.CreateFaceVertexCountsAttr([4])
    g.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    nx, nz = 250, 200
    per = (nx + 1) * (nz + 1)
    walls = max(1, int(round(vertices / per)))
    xs, zs = np.linspace(0, 12, nx + 1), np.linspace(0, 9, nz + 1)
    X, Z = np.meshgrid(xs, zs)
    a = (np.arange(nz)[:, None] * (nx + 1) + np.arange(nx)[None, :]).ravel()
    quads = np.stack([a, a + 1, a + nx + 2, a + nx + 1], axis=1).ravel().astype(np.int32)
    for w in range(walls):
        side = w % 2
        x0 = (w // 2) * 13.0 - 80
        y = -4.0 if side == 0 else 4.0
        pts = np.stack([X.ravel() + x0, np.full(X.size, y), Z.ravel()], axis=1)
        # a relief so occlusion has something to find: bricks out by 2 cm every other course
        pts[:, 1] += (-1 if side == 0 else 1) * 0.02 * ((np.floor(Z.ravel() / 0.3) % 2) == 0)
        UsdGeom.Xform.Define(stage, f"/World/House_{w:03d}")
        m = UsdGeom.Mesh.Define(stage, f"/World/House_{w:03d}/Wall")
        m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts.astype(np.float32)))
        m.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(nx * nz, 4, np.int32)))
        idx = quads if side == 1 else quads.reshape(-1, 4)[:, ::-1].ravel().copy()
        m.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(idx))
    stage.Save()
    return walls * per


def timed_apply(scene, out, settings):
    marks = {}
    start = time.perf_counter()
    cpu = time.process_time()

    def progress(label, done, total, finished):
        if finished:
            marks[label] = time.perf_counter() - start

    result = ruinkit.apply(scene, out, processors={"moss": MossProcessor}, settings={"moss": settings},
                           progress=progress)
    step = result.steps[0]
    marks["cpu"] = time.process_time() - cpu
    return step.seconds, step.peak_rss_mb, marks


def phases(marks):
    prev, parts = 0.0, []
    for label, t in sorted(((k, v) for k, v in marks.items() if k != "cpu"), key=lambda kv: kv[1]):
        parts.append(f"{label.removeprefix('moss: ')} {t - prev:.2f}s")
        prev = t
    return ", ".join(parts) + f" (wall clock); CPU time of the process {marks['cpu']:.2f}s"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--vertices", type=int, default=1_000_000)
    ap.add_argument("--skip-town", action="store_true")
    ap.add_argument("--skip-street", action="store_true")
    ap.add_argument("--ruin", nargs="*", default=[])
    args = ap.parse_args()
    print(f"moss benchmark (cores: {os.cpu_count()}; timings vary on a shared machine)")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        n = synthetic_street(tmp / "street.usda", args.vertices)
        for label, settings in () if args.skip_street else (("occlusion off", {"occlusion": False, "bake": False}),
                                ("occlusion on (16 rays/vertex, 8M ray budget)", {"bake": False}),
                                ("occlusion on, 32M ray budget", {"bake": False, "rayBudget": 32_000_000})):
            secs, rss, marks = timed_apply(tmp / "street.usda", tmp / "o" / "street.ruin.usda", settings)
            print(f"  synthetic street, {n:,} vertices, {label}: {secs:.2f} s = "
                  f"{secs / (n / 1e6):.2f} s per million vertices, peak RSS {rss:.0f} MB")
            print(f"      {phases(marks)}")
        town = REPO / "samples" / "town" / "town.usda"
        if town.exists() and not args.skip_town:
            stage = Usd.Stage.Open(str(town))
            verts = sum(len(UsdGeom.Mesh(p).GetPointsAttr().Get() or []) for p in stage.Traverse()
                        if p.IsA(UsdGeom.Mesh))
            secs, rss, marks = timed_apply(town, tmp / "t" / "town.ruin.usda", {})
            print(f"  sample town (unfractured, {verts:,} vertices in the scene), defaults with baking: "
                  f"{secs:.2f} s, peak RSS {rss:.0f} MB")
            print(f"      {phases(marks)}")
            where_moss("sample town (unfractured, moss alone)", tmp / "t" / "town.ruin.usda")
        if not args.skip_town:
            kenney = REPO / "samples" / "kenney" / "kenney.usda"
            timed_apply(kenney, tmp / "k" / "kenney.ruin.usda", {"bake": False})
            where_moss("Kenney street (samples/kenney)", tmp / "k" / "kenney.ruin.usda")
            import sys

            sys.path.insert(0, str(REPO / "tests"))
            from test_moss_look import QUATERNIUS, write_quaternius_street

            if QUATERNIUS.is_dir():
                farm = write_quaternius_street(tmp / "q" / "farm.usda")
                timed_apply(farm, tmp / "q" / "farm.ruin.usda", {"bake": False})
                where_moss("Quaternius farm street (../shared/assets)", tmp / "q" / "farm.ruin.usda")
        for ruin in args.ruin:
            where_moss(ruin, Path(ruin))


def where_moss(label: str, ruin: Path) -> None:
    """The issue's must-show figures at years 10, 25 and 50 (the timeline's 50 years)."""
    from ruinkit_moss.metrics import figures

    stage = Usd.Stage.Open(str(ruin))
    end = stage.GetEndTimeCode()
    print(f"  where the moss is: {label}")
    for year in (10, 25, 50):
        f = figures(stage, year, end * year / 50.0)
        print(f"    year {year}: " + "; ".join(f.lines()))


if __name__ == "__main__":
    main()
