"""Generate a city of N buildings: a grid of streets and blocks, the town's building types with
variation, trees and props, and (optionally) real kit buildings from the shared Kenney assets.

Run ``python samples/city/make_city.py --buildings 200 --seed 1 -o out/city``. The same
arguments give the same bytes. The buildings are made by the sample town's own code
(``samples/town/make_town.py``, imported, not copied): one asset file per building, composed
into ``city.usda`` by a **payload** on the building's prim (the town references its nine), so a
viewer opens the city unloaded (``Usd.Stage.Open(path, load=Usd.Stage.LoadNone)``) without
reading any building file and loads the buildings it looks at.

Layout of the output::

    city.usda                   /City (assembly): Looks, Ground, Buildings, Trees, Props, Camera, Sun
    materials.usda, textures/   the town's materials and procedural textures
    buildings/building_NNNN.usdc  one asset per building (component, RuinDestructibleAPI),
                                the payload of /City/Buildings/Building_NNNN
    kits/kenney/*.usda          Kenney kit buildings (converted once by ruinkit.mesh_import),
                                the payload of the buildings drawn from the kit

Z is up, one unit is one metre. Blocks are ``BLOCK_W`` x ``BLOCK_D`` m rectangles between
``STREET`` m wide streets (asphalt between pavements); each block has a row of buildings along
its south street and one along its north street, 1-2 m apart within a row, so the rubble of
neighbours can touch while the streets keep blocks apart.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "samples" / "town"))

import make_town as town  # noqa: E402  (the town's building, tree and prop code)
from pxr import Kind, Sdf, Usd, UsdGeom, UsdShade, Vt  # noqa: E402

KENNEY = REPO.parent / "shared" / "assets" / "kenney-city-builder"
KENNEY_BUILDINGS = ("building-small-a", "building-small-b", "building-small-c", "building-small-d",
                    "building-garage")
KENNEY_SCALE = 8.0  # metres per source unit: a Kenney house is about 8 m wide

BLOCK_W, BLOCK_D = 34.0, 28.0  # block size (m), x by y
STREET = 12.0  # street width between blocks: 6 m asphalt and two 3 m pavements
ASPHALT = 6.0
PER_ROW_GAP = (1.0, 2.0)  # gap between neighbours in a row (m)
WALLS = ("Brick", "BrickDark", "PlasterWhite", "PlasterOchre", "PlasterRose", "PlasterBlue", "Concrete")
AWNINGS = ("Canvas", "WoodPainted", "Metal")
FLOORS = (1, 2, 3, 4, 5, 6)
FLOOR_WEIGHTS = (0.15, 0.3, 0.25, 0.15, 0.1, 0.05)
SPECIES = ("oak", "birch", "pine")


def _plan_rows(rng, n_buildings: int, kit_share: float):
    """Buildings as (spec or kit stem, x, y, rotate_z, footprint w, d), filling blocks in a grid."""
    per_block = 2 * int(BLOCK_W // 9.0)  # about how many fit
    n_blocks = max(1, math.ceil(n_buildings / per_block))
    cols = max(1, math.ceil(math.sqrt(n_blocks * BLOCK_D / BLOCK_W)))
    placed = []
    index = 0
    block = 0
    while index < n_buildings:
        bx0 = (block % cols) * (BLOCK_W + STREET)
        by0 = (block // cols) * (BLOCK_D + STREET)
        for side in (0, 1):  # 0: south row, fronts facing -y; 1: north row, turned 180
            u = 0.0
            while index < n_buildings:
                kit = None
                if kit_share > 0 and rng.random() < kit_share:
                    kit = KENNEY_BUILDINGS[int(rng.integers(len(KENNEY_BUILDINGS)))]
                    w = d = KENNEY_SCALE
                else:
                    w = float(rng.integers(12, 27)) / 2  # 6 .. 13 m
                    d = float(rng.integers(12, 23)) / 2  # 6 .. 11 m
                if u + w > BLOCK_W:
                    break
                cx = bx0 + u + w / 2
                cy = by0 + d / 2 if side == 0 else by0 + BLOCK_D - d / 2
                rot = 0.0 if side == 0 else 180.0
                name = f"Building_{index + 1:04d}"
                if kit is None:
                    floors = int(rng.choice(FLOORS, p=FLOOR_WEIGHTS))
                    roof = "gable" if floors <= 3 and rng.random() < 0.5 else "flat"
                    spec = town.BuildingSpec(name, w, d, floors, WALLS[int(rng.integers(len(WALLS)))], roof,
                                             (cx, cy), rot, awning=AWNINGS[int(rng.integers(len(AWNINGS)))])
                    placed.append((spec, None))
                else:
                    placed.append((town.BuildingSpec(name, w, d, 1, "", "", (cx, cy), rot), kit))
                index += 1
                u += w + float(rng.uniform(*PER_ROW_GAP))
        block += 1
    rows = math.ceil(block / cols)
    extent = (cols * (BLOCK_W + STREET), rows * (BLOCK_D + STREET))
    return placed, extent


def _ground(extent) -> tuple[town.MeshData, list[int], list[int]]:
    """A flat grid over the city with its street and pavement faces listed (for material subsets).

    Block (bx, by) covers [bx, bx + BLOCK_W] x [by, by + BLOCK_D]; streets run along the gaps and
    round the outside (the city starts half a street inside the ground).
    """
    half = STREET / 2
    pave = (STREET - ASPHALT) / 2
    xs, ys = {-half, extent[0] - half}, {-half, extent[1] - half}
    for k in range(int(round(extent[0] / (BLOCK_W + STREET)))):
        x0 = k * (BLOCK_W + STREET)
        xs |= {x0 - half + pave, x0, x0 + BLOCK_W, x0 + BLOCK_W + pave, x0 + BLOCK_W + STREET - pave}
    for k in range(int(round(extent[1] / (BLOCK_D + STREET)))):
        y0 = k * (BLOCK_D + STREET)
        ys |= {y0 - half + pave, y0, y0 + BLOCK_D, y0 + BLOCK_D + pave, y0 + BLOCK_D + STREET - pave}
    xs = sorted(v for v in xs if -half <= v <= extent[0] - half)
    ys = sorted(v for v in ys if -half <= v <= extent[1] - half)

    def kind(v, period, size):
        r = (v + half) % period - half  # position relative to a block's origin
        if 0 < r < size:
            return "block"
        dist = min(abs(r), abs(r - size)) if r <= 0 or r >= size else 0
        return "pavement" if dist < pave else "asphalt"

    m = town.MeshData(closed=False)
    asphalt, paving = [], []
    for j in range(len(ys) - 1):
        for i in range(len(xs) - 1):
            xa, xb, ya, yb = xs[i], xs[i + 1], ys[j], ys[j + 1]
            kx = kind((xa + xb) / 2, BLOCK_W + STREET, BLOCK_W)
            ky = kind((ya + yb) / 2, BLOCK_D + STREET, BLOCK_D)
            fi = len(m.faces)
            m.face([(xa, ya, 0), (xb, ya, 0), (xb, yb, 0), (xa, yb, 0)], np.array([0, 0, 1.0]))
            if "asphalt" in (kx, ky):
                asphalt.append(fi)
            elif "pavement" in (kx, ky):
                paving.append(fi)
    return m, asphalt, paving


def _kit_assets(out_dir: Path, stems, kenney: Path) -> dict[str, str]:
    from ruinkit.mesh_import import write_usd_from_gltf

    if not kenney.is_dir():
        raise SystemExit(f"error: {kenney}: Kenney assets not found (need ../shared beside the repo, "
                         "or --kenney DIR), or pass --kit-share 0")
    out = {}
    for stem in sorted(set(stems)):
        dst = out_dir / "kits" / "kenney" / f"{stem}.usda"
        write_usd_from_gltf(kenney / f"{stem}.glb", dst, texture_dir=out_dir / "kits" / "kenney" / "textures",
                            scale=KENNEY_SCALE)
        out[stem] = f"./kits/kenney/{stem}.usda"
    return out


def build_city(out_dir: Path, n_buildings: int, seed: int, kit_share: float = 0.1,
               kenney: Path = KENNEY) -> dict:
    """Write the city into ``out_dir``; returns counts for the report."""
    out_dir = Path(out_dir)
    (out_dir / "buildings").mkdir(parents=True, exist_ok=True)
    (out_dir / "textures").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for name, img in town.make_textures(np.random.default_rng(20261214)).items():
        town.write_png(out_dir / "textures" / f"{name}.png", img)
    town.write_materials(out_dir / "materials.usda")
    placed, extent = _plan_rows(rng, n_buildings, kit_share)
    kits = _kit_assets(out_dir, [k for _, k in placed if k], Path(kenney)) if any(k for _, k in placed) else {}
    stats: dict = {}
    for spec, kit in placed:
        if kit is None:
            town.build_asset(spec, out_dir, stats, ext=".usdc")

    stage = town.new_stage(out_dir / "city.usda")
    city = town.xform(stage, "/City", kind=Kind.Tokens.assembly)
    stage.SetDefaultPrim(city.GetPrim())
    stage.GetRootLayer().customLayerData = {"generator": {
        "script": "samples/city/make_city.py", "buildings": n_buildings, "seed": seed, "kitShare": kit_share}}
    looks = town.reference_looks(stage, "/City", "./materials.usda")
    w = town.Writer(stage, looks)
    g, asphalt, paving = _ground(extent)
    gm = w.mesh("/City/Ground", g, "Grass")
    for name, faces, mat in (("Streets", asphalt, "Asphalt"), ("Pavements", paving, "Paving")):
        sub = UsdGeom.Subset.CreateGeomSubset(gm, name, UsdGeom.Tokens.face, Vt.IntArray(faces),
                                              UsdShade.Tokens.materialBind, UsdGeom.Tokens.nonOverlapping)
        w.bind(sub.GetPrim(), mat)
    UsdGeom.Subset.SetFamilyType(gm, UsdShade.Tokens.materialBind, UsdGeom.Tokens.nonOverlapping)

    Usd.ModelAPI(UsdGeom.Scope.Define(stage, "/City/Buildings").GetPrim()).SetKind(town.BUILDINGS_SCOPE_KIND)
    for spec, kit in placed:
        # Each building is a payload (not a reference) to its asset, so a stage opened with
        # Usd.Stage.LoadNone reads no building file; its kind is authored here too, so the model
        # hierarchy (assembly > group > component) is there before anything is loaded.
        b = town.xform(stage, f"/City/Buildings/{spec.name}", kind=Kind.Tokens.component,
                       translate=(*spec.position, 0.0), rotate_z=spec.rotate_z)
        if kit is None:
            b.GetPrim().GetPayloads().AddPayload(f"./buildings/{spec.name.lower()}.usdc")
        else:  # a Y-up kit model: stood up by a quarter turn about x
            b.AddRotateXOp().Set(90.0)
            b.GetPrim().GetPayloads().AddPayload(kits[kit])
            b.GetPrim().AddAppliedSchema("RuinDestructibleAPI")

    trees, props = _street_furniture(rng, placed, extent)
    grp = UsdGeom.Scope.Define(stage, "/City/Trees")
    Usd.ModelAPI(grp.GetPrim()).SetKind(Kind.Tokens.group)
    for name, species, x, y, h in trees:
        t = town.xform(stage, f"/City/Trees/{name}", kind=Kind.Tokens.component, translate=(x, y, 0.0))
        t.GetPrim().AddAppliedSchema("RuinGrowthAPI")
        t.GetPrim().CreateAttribute("ruin:growth:species", Sdf.ValueTypeNames.Token, custom=False,
                                    variability=Sdf.VariabilityUniform).Set(species)
        trunk, canopy = town.tree_meshes(species, h)
        w.mesh(f"/City/Trees/{name}/Trunk", trunk, "Bark")
        w.mesh(f"/City/Trees/{name}/Canopy", canopy, "Leaves")
    grp = UsdGeom.Scope.Define(stage, "/City/Props")
    Usd.ModelAPI(grp.GetPrim()).SetKind(Kind.Tokens.group)
    makers = {"bench": town.bench_meshes, "lamp": town.lamp_meshes, "car": town.car_meshes}
    for name, kind, x, y, rz in props:
        town.xform(stage, f"/City/Props/{name}", kind=Kind.Tokens.component, translate=(x, y, 0.0), rotate_z=rz)
        for part, (data, mat) in makers[kind]().items():
            w.mesh(f"/City/Props/{name}/{part}", data, mat)

    cx, cy = extent[0] / 2 - STREET / 2, extent[1] / 2 - STREET / 2
    span = max(extent)
    town.add_camera_and_sun(stage, "/City", (cx + 0.6 * span, cy - 0.7 * span, 0.5 * span), (cx, cy, 4.0),
                            10.0 * span)
    stage.GetRootLayer().Save()
    for k, v in w.stats.items():
        stats[k] = stats.get(k, 0) + v
    return {"buildings": len(placed), "kit": sum(1 for _, k in placed if k), "trees": len(trees),
            "props": len(props), "extent": extent, "total": stats}


def _street_furniture(rng, placed, extent):
    """Trees on the pavements in front of about every second building; a lamp, bench or car
    in front of some others. Positions keep clear of the facades (front = local -y)."""
    trees, props = [], []
    for spec, _ in placed:
        x, y = spec.position
        front = -1.0 if spec.rotate_z == 0.0 else 1.0  # the street side of the row
        y_walk = y + front * (spec.depth / 2 + 1.8)  # on the pavement, 1.8 m from the facade
        roll = rng.random()
        if roll < 0.5:
            n = len(trees) + 1
            trees.append((f"Tree_{n:04d}", SPECIES[int(rng.integers(len(SPECIES)))],
                          x + float(rng.uniform(-1.5, 1.5)), y_walk, float(rng.uniform(5.5, 9.0))))
        elif roll < 0.65:
            props.append((f"LampPost_{len(props) + 1:04d}", "lamp", x, y_walk, 0.0 if front < 0 else 180.0))
        elif roll < 0.75:
            props.append((f"Bench_{len(props) + 1:04d}", "bench", x, y_walk, 180.0 if front < 0 else 0.0))
        elif roll < 0.85:  # a car parked at the kerb, on the asphalt
            props.append((f"Car_{len(props) + 1:04d}", "car", x, y + front * (spec.depth / 2 + 4.2), 0.0))
    return trees, props


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--buildings", type=int, default=200, help="number of buildings (default 200)")
    ap.add_argument("--seed", type=int, default=1, help="layout and variation seed (default 1)")
    ap.add_argument("--kit-share", type=float, default=0.1,
                    help="fraction of buildings drawn from the Kenney kit (default 0.1; 0: none)")
    ap.add_argument("--kenney", default=str(KENNEY), help="folder of the Kenney kit's .glb files "
                    "(default ../shared/assets/kenney-city-builder beside the repository)")
    ap.add_argument("-o", "--out", default="out/city", help="output folder (default out/city)")
    ap.add_argument("-q", "--quiet", action="store_true")
    args = ap.parse_args(argv)
    if args.buildings < 1:
        ap.error("--buildings must be at least 1")
    if not 0.0 <= args.kit_share <= 1.0:
        ap.error("--kit-share must be in [0, 1]")
    report = build_city(Path(args.out), args.buildings, args.seed, args.kit_share, Path(args.kenney))
    if not args.quiet:
        t = report["total"]
        print(f"{report['buildings']} buildings ({report['kit']} from the Kenney kit), {report['trees']} trees, "
              f"{report['props']} props, {report['extent'][0]:.0f} x {report['extent'][1]:.0f} m; "
              f"meshes {t.get('meshes', 0)}, triangles {t.get('triangles', 0)} -> {Path(args.out) / 'city.usda'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
