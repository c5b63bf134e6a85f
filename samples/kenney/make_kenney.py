"""Build the Kenney sample: real third-party glTF assets converted to USD and set along a street.

Run ``python samples/kenney/make_kenney.py [OUTDIR] [--assets DIR]``. The source models are
Kenney's "Starter Kit City Builder" (CC0, credit "Kenney"), read from ``../shared/assets/
kenney-city-builder`` beside the repository. Each ``.glb`` becomes ``assets/<name>.usda``
through ``ruinkit.mesh_import``; ``kenney.usda`` (Y up, like the source, 1 m per unit)
references them into ``/Kenney``. The models are about one unit per city tile; they are
converted at ``SCALE`` metres per unit so a house is 8 m wide and a tile 8 m square.
The output is deterministic and checked in.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(REPO))

import ruinkit  # noqa: E402,F401  (schema registration before any stage)
from pxr import Gf, Kind, Usd, UsdGeom, UsdLux  # noqa: E402

from ruinkit.mesh_import import write_usd_from_gltf  # noqa: E402

DEFAULT_ASSETS = REPO.parent / "shared" / "assets" / "kenney-city-builder"
SCALE = 8.0  # metres per source unit (one city tile)
TILE = SCALE

# source file stem -> (scope, prim name in the street, x tile, z tile, rotation about Y in degrees)
# The road runs along z at x = 0; building fronts face +z in the source, turned to the road.
LAYOUT = [
    ("building-small-a", "Buildings", "Building_A", -1, -2, 90),
    ("building-small-b", "Buildings", "Building_B", -1, 0, 90),
    ("building-small-c", "Buildings", "Building_C", -1, 1, 90),
    ("building-garage", "Buildings", "Garage_A", 1, -2, -90),
    ("building-small-d", "Buildings", "Building_D", 1, 0, -90),
    ("grass-trees", "Trees", "Trees_01", -1, -1, 0),
    ("grass-trees-tall", "Trees", "Trees_02", 1, 1, 90),
    ("pavement-fountain", "Ground", "Plaza_01", 1, -1, 0),  # a pavement tile with a fountain
    ("pavement", "Ground", "Pavement_01", -1, 2, 0),
    ("grass", "Ground", "Grass_01", 1, 2, 0),
    ("road-straight", "Ground", "Road_00", 0, -3, 0),
    ("road-straight-lightposts", "Ground", "Road_01", 0, -2, 0),
    ("road-straight", "Ground", "Road_02", 0, -1, 0),
    ("road-straight-lightposts", "Ground", "Road_03", 0, 0, 0),
    ("road-straight", "Ground", "Road_04", 0, 1, 0),
    ("road-straight-lightposts", "Ground", "Road_05", 0, 2, 0),
    ("road-corner", "Ground", "Road_06", 0, 3, 0),
]
# /Street/Buildings is a Scope without kind: ruinkit.scene takes any model or Xform named
# with a building word for a building (see samples/town/make_town.py).
SCOPE_KINDS = {"Buildings": None, "Trees": Kind.Tokens.group,
               "Ground": Kind.Tokens.group}


def _look_at(eye, target, up=(0, 1, 0)) -> Gf.Matrix4d:
    eye, target, up = (np.asarray(v, float) for v in (eye, target, up))
    z = eye - target
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return Gf.Matrix4d(*x, 0, *y, 0, *z, 0, *eye, 1)


def build_kenney(out_dir: Path, assets_dir: Path = DEFAULT_ASSETS) -> dict:
    """Convert the models and write ``kenney.usda``; returns {asset stem: converted path}."""
    out_dir, assets_dir = Path(out_dir), Path(assets_dir)
    if not assets_dir.is_dir():
        raise ruinkit.RuinkitError(f"{assets_dir}: Kenney assets not found (need ../shared beside the repo)")
    (out_dir / "assets").mkdir(parents=True, exist_ok=True)
    converted = {}
    for stem in sorted({row[0] for row in LAYOUT}):
        dst = out_dir / "assets" / f"{stem}.usda"
        write_usd_from_gltf(assets_dir / f"{stem}.glb", dst, texture_dir=out_dir / "textures", scale=SCALE)
        converted[stem] = dst

    path = out_dir / "kenney.usda"
    if path.exists():
        path.unlink()
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.GetRootLayer().customLayerData = {
        "credits": "Models: Kenney, Starter Kit City Builder (kenney.nl), CC0 1.0. Converted by ruinkit."}
    # not "Street": discovery matches words as substrings, and "street" holds "tree"
    street = UsdGeom.Xform.Define(stage, "/Kenney")
    Usd.ModelAPI(street.GetPrim()).SetKind(Kind.Tokens.assembly)
    stage.SetDefaultPrim(street.GetPrim())
    for scope, kind in SCOPE_KINDS.items():
        s = UsdGeom.Scope.Define(stage, f"/Kenney/{scope}")
        if kind:
            Usd.ModelAPI(s.GetPrim()).SetKind(kind)
    for stem, scope, name, tx, tz, rot in LAYOUT:
        x = UsdGeom.Xform.Define(stage, f"/Kenney/{scope}/{name}")
        x.AddTranslateOp().Set(Gf.Vec3d(tx * TILE, 0.0, tz * TILE))
        if rot:
            x.AddRotateYOp().Set(float(rot))
        x.GetPrim().GetReferences().AddReference(f"./assets/{stem}.usda")
    cam = UsdGeom.Camera.Define(stage, "/Kenney/Camera")
    cam.AddTransformOp().Set(_look_at((30.0, 19.0, 31.0), (0.0, 3.0, 0.0)))
    cam.CreateFocalLengthAttr(24.0)
    cam.CreateHorizontalApertureAttr(36.0)
    cam.CreateVerticalApertureAttr(20.25)
    cam.CreateClippingRangeAttr(Gf.Vec2f(0.5, 1000.0))
    sun = UsdLux.DistantLight.Define(stage, "/Kenney/Sun")
    sun.AddRotateXYZOp().Set(Gf.Vec3f(-55.0, 30.0, 0.0))
    sun.CreateIntensityAttr(3.0)
    sun.CreateAngleAttr(0.53)
    stage.GetRootLayer().Save()
    return converted


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out_dir", nargs="?", default=str(HERE), help="output folder (default: beside this script)")
    ap.add_argument("--assets", default=str(DEFAULT_ASSETS), help="folder with the Kenney .glb files")
    args = ap.parse_args(argv)
    try:
        done = build_kenney(Path(args.out_dir), Path(args.assets))
    except ruinkit.RuinkitError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(f"converted {len(done)} models into {Path(args.out_dir) / 'assets'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
