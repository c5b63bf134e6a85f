"""Cameras of our own over a ruin of the sample town: the views docs/collapse.md shows.

    python samples/town/cameras.py out/town.ruin.usda out/cameras.usda
    ruinkit render out/cameras.usda --camera /Cameras/Street --frames 10,25,50

Writes a small root layer beside the ruin's: the ruin's sublayers (its physics layers left
out, as ``ruinkit render`` does for a ruin: nothing drawn comes from them) plus
``UsdGeom.Camera`` prims under ``/Cameras``. The ruin is not modified. A scene whose root
layer holds prims of its own (``samples/town/town.usda`` itself) is sublayered whole.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from pxr import Gf, Sdf, Usd, UsdGeom

from ruinkit.preview.frames import PHYSICS_LAYER  # importing ruinkit registers its schema

# name: (eye, point looked at, focal length in mm), world metres, Z up (the town's frame)
CAMERAS = {
    "Overview": ((40.0, -46.0, 30.0), (0.0, 0.0, 2.0), 24.0),    # the town from the south-east
    "Street": ((-9.0, -1.0, 1.7), (20.0, 0.5, 8.5), 14.0),       # eye height, the east-west street, looking east
    # 14 m from Building_03's west facade, from the north-south street's asphalt (no tree grows
    # there; one grew on the lawn at the old spot, 12 m straight out, and filled the view by year 50)
    "Facade": ((-1.0, -22.0, 1.7), (7.0, -10.4, 5.5), 18.0),
    "Heap": ((33.2, -4.6, 3.4), (31.4, -9.8, 0.2), 20.0),        # a rubble heap at Building_07's east wall, from 3.4 m
}
METADATA = ("upAxis", "metersPerUnit", "kilogramsPerUnit", "startTimeCode", "endTimeCode",
            "timeCodesPerSecond", "framesPerSecond", "defaultPrim", "customLayerData")


def write_cameras(ruin: str | Path, out: str | Path, cameras: dict = CAMERAS) -> Path:
    """Write the camera layer ``out`` over ``ruin``; returns its path."""
    ruin, out = Path(ruin).resolve(), Path(out).resolve()
    root = Sdf.Layer.FindOrOpen(str(ruin))
    if root is None:
        raise SystemExit(f"{ruin}: not a USD layer")
    if root.rootPrims:
        subs = [str(ruin)]
    else:
        subs = [root.ComputeAbsolutePath(p) for p in root.subLayerPaths if not PHYSICS_LAYER.search(p)]
    out.parent.mkdir(parents=True, exist_ok=True)
    layer = Sdf.Layer.CreateNew(str(out))
    for key in METADATA:
        if root.pseudoRoot.HasInfo(key):
            layer.pseudoRoot.SetInfo(key, root.pseudoRoot.GetInfo(key))
    layer.subLayerPaths = [Path(os.path.relpath(p, out.parent)).as_posix() for p in subs]
    stage = Usd.Stage.Open(layer)
    UsdGeom.Scope.Define(stage, "/Cameras")
    for name, (eye, target, focal) in cameras.items():
        cam = UsdGeom.Camera.Define(stage, f"/Cameras/{name}")
        # a view matrix's inverse: the camera at ``eye``, looking at ``target`` along its -Z, upright
        view = Gf.Matrix4d().SetLookAt(Gf.Vec3d(*eye), Gf.Vec3d(*target), Gf.Vec3d(0, 0, 1))
        cam.AddTransformOp().Set(view.GetInverse())
        cam.CreateFocalLengthAttr(float(focal))
        cam.CreateHorizontalApertureAttr(36.0)
        cam.CreateVerticalApertureAttr(20.25)
        cam.CreateClippingRangeAttr(Gf.Vec2f(0.1, 1000.0))
    layer.Save()
    return out


if __name__ == "__main__":
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    print(write_cameras(sys.argv[1], sys.argv[2]))
