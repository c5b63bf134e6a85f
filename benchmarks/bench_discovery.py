"""Discovery benchmark: seconds to discover a scene of 1,000 buildings (the goal: under 2 s).

    python benchmarks/bench_discovery.py [--buildings 1000] [--repeat 3]

Writes a city of ``--buildings`` houses on a grid, each an Xform named ``Object_<i>`` holding
nine meshes named ``Mesh_<j>`` (four walls, a floor slab, a roof, a door and two windows, no
names or kinds that say what they are, so geometry decides every building and role), on one
ground plane; then the same city with every house an instanceable reference to one of five
house files (the prototype meshes are read once); then the same city as one PointInstancer of
the five houses, which discovery expands into a prim per house (``discover_split``, as
``ruinkit apply`` runs it: discover, author the discovery layer, discover again). Prints the
best of ``--repeat`` runs of
``ruinkit.scene.discover`` on the opened stage, wall-clock and CPU time of this process (on a
shared machine the wall clock counts other people's work; the CPU time does not), beside the
CPU time of a bare traversal that reads every mesh's points; the one-off import of scipy is
printed apart. Checks that every house was found with its roles. Timings depend on the machine;
on a shared machine they vary run to run.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

import ruinkit  # noqa: F401
from pxr import Gf, Sdf, Usd, UsdGeom, Vt

BOX_FACES = [0, 3, 2, 1, 4, 5, 6, 7, 0, 1, 5, 4, 1, 2, 6, 5, 2, 3, 7, 6, 3, 0, 4, 7]
ROLES = ["wall", "wall", "wall", "wall", "floor", "roof", "door", "window", "window"]


def _box(lo, hi):
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    return [(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0),
            (x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)]


def house_boxes(w=8.0, d=6.0, h=6.0, t=0.3):
    """Nine boxes of a Z-up house at the origin, in the order of ``ROLES``."""
    return [_box((0, 0, 0), (w, t, h)), _box((0, d - t, 0), (w, d, h)),
            _box((0, t, 0), (t, d - t, h)), _box((w - t, t, 0), (w, d - t, h)),
            _box((t, t, 2.9), (w - t, d - t, 3.1)), _box((-0.3, -0.3, h), (w + 0.3, d + 0.3, h + 0.4)),
            _box((3.5, -0.05, 0), (4.5, 0.05, 2.1)), _box((1.0, -0.05, 3.8), (2.2, 0.05, 5.0)),
            _box((5.8, -0.05, 3.8), (7.0, 0.05, 5.0))]


def _mesh_spec(layer, path, pts):
    spec = Sdf.CreatePrimInLayer(layer, path)
    spec.specifier = Sdf.SpecifierDef
    spec.typeName = "Mesh"
    for name, tname, value in (("points", Sdf.ValueTypeNames.Point3fArray, Vt.Vec3fArray(pts)),
                               ("faceVertexCounts", Sdf.ValueTypeNames.IntArray, Vt.IntArray([4] * 6)),
                               ("faceVertexIndices", Sdf.ValueTypeNames.IntArray, Vt.IntArray(BOX_FACES))):
        a = Sdf.AttributeSpec(spec, name, tname)
        a.default = value


def _xform_spec(layer, path, translate=None):
    spec = Sdf.CreatePrimInLayer(layer, path)
    spec.specifier = Sdf.SpecifierDef
    spec.typeName = "Xform"
    if translate is not None:
        a = Sdf.AttributeSpec(spec, "xformOp:translate", Sdf.ValueTypeNames.Double3)
        a.default = Gf.Vec3d(*translate)
        o = Sdf.AttributeSpec(spec, "xformOpOrder", Sdf.ValueTypeNames.TokenArray, variability=Sdf.VariabilityUniform)
        o.default = Vt.TokenArray(["xformOp:translate"])
    return spec


def _new_layer(path: Path) -> Sdf.Layer:
    layer = Sdf.Layer.CreateNew(str(path))
    layer.pseudoRoot.SetInfo(UsdGeom.Tokens.upAxis, "Z")
    layer.pseudoRoot.SetInfo(UsdGeom.Tokens.metersPerUnit, 1.0)
    return layer


def city(folder: Path, n: int, instanced: bool, point_instancer: bool = False) -> Path:
    side = int(np.ceil(np.sqrt(n)))
    path = folder / ("city_pi.usda" if point_instancer else "city_instanced.usda" if instanced else "city.usdc")
    layer = _new_layer(path)
    protos = []
    if instanced or point_instancer:
        for k in range(5):
            f = folder / f"house_{k}.usdc"
            protos.append(f.name)
            if f.exists():  # written for the city before
                continue
            hl = _new_layer(f)
            _xform_spec(hl, "/House")
            hl.defaultPrim = "House"
            for j, b in enumerate(house_boxes(h=5.0 + k)):
                _mesh_spec(hl, f"/House/Mesh_{j}", b)
            hl.Save()
    with Sdf.ChangeBlock():
        _xform_spec(layer, "/City")
        layer.defaultPrim = "City"
        g = 14.0 * side
        _mesh_spec(layer, "/City/Mesh_Ground", _box((-10, -10, -0.2), (g, g, 0.0)))
        boxes = house_boxes()
        if point_instancer:  # one PointInstancer placing every house: discovery expands each one it ruins
            pi = Sdf.CreatePrimInLayer(layer, "/City/Houses")
            pi.specifier, pi.typeName = Sdf.SpecifierDef, "PointInstancer"
            for k, f in enumerate(protos):
                _xform_spec(layer, f"/City/Houses/Prototypes/House_{k}").referenceList.Prepend(Sdf.Reference("./" + f))
            rel = Sdf.RelationshipSpec(pi, "prototypes")
            rel.targetPathList.explicitItems = [f"/City/Houses/Prototypes/House_{k}" for k in range(len(protos))]
            a = Sdf.AttributeSpec(pi, "protoIndices", Sdf.ValueTypeNames.IntArray)
            a.default = Vt.IntArray([i % 5 for i in range(n)])
            a = Sdf.AttributeSpec(pi, "positions", Sdf.ValueTypeNames.Point3fArray)
            a.default = Vt.Vec3fArray([Gf.Vec3f(14.0 * (i % side), 14.0 * (i // side), 0.0) for i in range(n)])
            n = 0
        for i in range(n):
            p = f"/City/Object_{i}"
            spec = _xform_spec(layer, p, (14.0 * (i % side), 14.0 * (i // side), 0.0))
            if instanced:
                spec.referenceList.Prepend(Sdf.Reference("./" + protos[i % 5]))
                spec.SetInfo("instanceable", True)
            else:
                for j, b in enumerate(boxes):
                    _mesh_spec(layer, f"{p}/Mesh_{j}", b)
    layer.Save()
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--buildings", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    from ruinkit.scene import discover

    t = time.perf_counter()
    import scipy.sparse.csgraph  # noqa: F401  (imported by discovery on first use)
    print(f"scipy import (once per process): {time.perf_counter() - t:.2f} s")
    with tempfile.TemporaryDirectory(prefix="bench-discovery-") as tmp:
        for instanced in (False, True):
            path = city(Path(tmp), args.buildings, instanced)
            stage = Usd.Stage.Open(str(path))
            best = cpu = float("inf")
            info = None
            for _ in range(args.repeat):
                t, c = time.perf_counter(), time.process_time()
                info = discover(stage)
                best = min(best, time.perf_counter() - t)
                cpu = min(cpu, time.process_time() - c)
            t = time.process_time()
            for prim in stage.Traverse(Usd.TraverseInstanceProxies()):  # the floor: every prim, every mesh's points
                if prim.IsA(UsdGeom.Mesh):
                    prim.GetAttribute("points").Get()
            floor = time.process_time() - t
            found = len(info.buildings)
            right = sum(p.role == ROLES[int(p.path.rsplit("_", 1)[1])] for b in info.buildings for p in b.parts)
            parts = sum(len(b.parts) for b in info.buildings)
            label = "instanced (5 prototypes)" if instanced else "distinct meshes"
            print(f"{args.buildings} buildings, {label}: discover {best:.2f} s wall, {cpu:.2f} s CPU (best of "
                  f"{args.repeat}; goal 2 s: {best / 2.0:.2f}x wall, {cpu / 2.0:.2f}x CPU; {cpu / floor:.0f}x a bare "
                  f"traversal reading the points, {floor:.2f} s CPU), {found} found, roles right {right}/{parts}, "
                  f"ground {info.ground}")
            assert found == args.buildings, found
        # the same city as one PointInstancer of the five houses: discover, expand every instance
        # into a prim of its own in the discovery layer, discover again (what `ruinkit apply` does)
        from ruinkit.discovery.split import discover_split, stage_over

        path = city(Path(tmp), args.buildings, False, point_instancer=True)
        best = cpu = float("inf")
        for _ in range(args.repeat):
            stage = stage_over(path)  # a fresh stage each time: the split changes it
            t, c = time.perf_counter(), time.process_time()
            info, split = discover_split(stage)
            best = min(best, time.perf_counter() - t)
            cpu = min(cpu, time.process_time() - c)
        print(f"{args.buildings} buildings, one PointInstancer of 5 prototypes, every instance expanded: discover + "
              f"split + discover {best:.2f} s wall, {cpu:.2f} s CPU (best of {args.repeat}), "
              f"{len(info.buildings)} found, {split.buildings} prims defined in the discovery layer")
        assert len(info.buildings) == args.buildings, len(info.buildings)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
