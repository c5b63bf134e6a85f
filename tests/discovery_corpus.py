"""A corpus of scene structures built from the real CC0 kits in ../shared/assets and the sample
town, the way artists' scenes arrive: roots named with ground words, deep nesting, references,
payloads, scene-graph instancing, PointInstancers, one merged mesh for a block, Z up and Y up,
centimetres and metres, no ``kind`` and wrong ``kind``, names that say nothing.

``build_corpus(folder)`` converts the kits once (``ruinkit.mesh_import``) and writes every scene;
each ``Case`` says which buildings, ground and part roles discovery must find in it.

The hand-labelled truth for the Quaternius kit (``QUATERNIUS_TRUTH``) was written once from the
meshes: their bounds, facing and materials (``RoofBlack`` is the roof; the ``*_Door`` and
``*_Window`` objects are doors and windows; the Silo house's ``Black`` pieces are its window
panes, ``DarkGrey`` its porch roof and ``Brown`` the ladder up the silo). Nine of the fifteen
models (the "Buildings pack") are one mesh in one material, walls, roof and windows together:
such a part is labelled ``wall``, the role of most of its area.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import ruinkit  # noqa: F401  (schema registration before any stage)
from pxr import Gf, Kind, Sdf, Usd, UsdGeom, UsdShade, Vt

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("RUINKIT_SHARED", REPO.parent / "shared"))  # ../shared; a worktree elsewhere sets it
KENNEY_SRC = SHARED / "assets" / "kenney-city-builder"
QUAT_SRC = SHARED / "assets" / "quaternius-buildings"
TOWN = REPO / "samples" / "town" / "town.usda"

KENNEY_BUILDINGS = ["building-small-a", "building-small-b", "building-small-c", "building-small-d",
                    "building-garage"]
KENNEY_SCALE = 8.0  # metres per tile, as samples/kenney
FARM = ["Farm_Barn", "Farm_BigBarn", "Farm_SmallBarn", "Farm_Silo_House", "Farm_Windmill"]
PACK = ["Bank", "Flat", "Flat2", "Hospital", "House", "House2", "House3", "House4", "House5", "Shop"]
PACK_SCALE = 4.0  # the "Buildings pack" is modelled at a quarter scale (a house 1.4 units tall)

# (asset, mesh path inside the asset root) -> role; see the module docstring
QUATERNIUS_TRUTH: dict = {}
for _barn, _obj in (("Farm_Barn", "Barn"), ("Farm_BigBarn", "BigBarn"), ("Farm_SmallBarn", "Small_Barn")):
    for _m in ("DarkRed", "White", "LightRed"):
        QUATERNIUS_TRUTH[(_barn, f"{_obj}/{_m}")] = "wall"
    QUATERNIUS_TRUTH[(_barn, f"{_obj}/RoofBlack")] = "roof"
for _barn, _doors, _windows in (("Farm_Barn", ["Barn_Door", "Barn_Door2"], ["Barn_Window", "Barn_Window2"]),
                                ("Farm_BigBarn", ["BigBarn_Door", "BigBarn_Door2"], ["BigBarn_Window", "BigBarn_Window2"]),
                                ("Farm_SmallBarn", ["Small_Barn_Door"], ["SmallBarn_Window", "SmallBarn_Window2"])):
    for _d in _doors:
        for _m in ("DarkRed", "White", "LightRed"):
            QUATERNIUS_TRUTH[(_barn, f"{_d}/{_m}")] = "door"
    for _w in _windows:
        for _m in ("White", "LightRed"):
            QUATERNIUS_TRUTH[(_barn, f"{_w}/{_m}")] = "window"
QUATERNIUS_TRUTH.update({
    ("Farm_Silo_House", "Silo_House/LightRed"): "wall",   # plank walls, all vertical
    ("Farm_Silo_House", "Silo_House/Grey"): "wall",       # the silo's metal drum
    ("Farm_Silo_House", "Silo_House/DarkRed"): "wall",    # base course and frames
    ("Farm_Silo_House", "Silo_House/White"): "wall",      # the house's trim
    ("Farm_Silo_House", "Silo_House/DarkGrey"): "roof",   # the porch roof
    ("Farm_Silo_House", "Silo_House/Black"): "window",    # twelve small panes
    ("Farm_Silo_House", "Silo_House/Brown"): "stairs",    # the ladder up the silo
    ("Farm_Windmill", "Windmill/Brown"): "wall",          # the tower
    ("Farm_Windmill", "Windmill/Grey"): "part",           # the shaft to the sails
    ("Farm_Windmill", "Windmill_Blades/Brown"): "part",   # the sails
    ("Farm_Windmill", "Windmill_Blades/Grey"): "part",
})
for _p in PACK:
    _obj = {"House": "House1", "Flat": "Flat1"}.get(_p, _p)
    _mat = "Texture" if _p.startswith(("House", "Flat")) else _p
    QUATERNIUS_TRUTH[(_p, f"{_obj}/{_mat}")] = "wall"


@dataclass
class Case:
    """One scene and what discovery must find in it."""

    name: str
    path: Path
    buildings: set
    ground: set | None = None  # None: not checked
    roles: dict = field(default_factory=dict)  # part path -> role, checked exactly
    truth: dict = field(default_factory=dict)  # part path -> labelled role (Quaternius), scored by area
    trees: set | None = None
    warns: tuple = ()  # substrings of expected warnings
    quiet: bool = True  # no warnings other than the expected ones
    merged: dict = field(default_factory=dict)  # building -> clusters in its one mesh
    instanced: set = field(default_factory=set)  # buildings reported as scene-graph instances
    skipped: set = field(default_factory=set)
    split: set = field(default_factory=set)  # prims the discovery layer re-expresses (merged blocks, instancers)


# ---------------------------------------------------------------------------------------------
# Assets
# ---------------------------------------------------------------------------------------------


def convert_assets(folder: Path) -> dict:
    """The kits as USD: {asset name: file}. Kenney with and without ``kind`` on the root."""
    from ruinkit.mesh_import import write_usd_from_gltf, write_usd_from_obj

    folder.mkdir(parents=True, exist_ok=True)
    out = {}
    for stem in KENNEY_BUILDINGS + ["road-straight", "grass-trees", "pavement"]:
        dst = folder / "kenney" / f"{stem}.usdc"
        write_usd_from_gltf(KENNEY_SRC / f"{stem}.glb", dst, texture_dir=folder / "kenney" / "textures",
                            scale=KENNEY_SCALE)
        out[stem] = dst
    for stem in KENNEY_BUILDINGS:
        dst = folder / "kenney_nokind" / f"{stem}.usdc"
        write_usd_from_gltf(KENNEY_SRC / f"{stem}.glb", dst, texture_dir=folder / "kenney" / "textures",
                            scale=KENNEY_SCALE, kind=None)
        out[stem + ":nokind"] = dst
    for stem in FARM + PACK:
        dst = folder / "quaternius" / f"{stem}.usdc"
        write_usd_from_obj(QUAT_SRC / f"{stem}.obj", dst, scale=PACK_SCALE if stem in PACK else 1.0)
        out[stem] = dst
    for stem in FARM:  # names that say nothing: Asset/Object_3/Mesh_1, materials kept
        out[stem + ":anon"] = _anonymised(out[stem], folder / "quaternius_anon" / f"{stem}.usdc")
    return out


def _anonymised(src: Path, dst: Path) -> Path:
    """A copy of an imported asset whose prims are named like a careless export, with a
    ``customData`` entry on each mesh naming its original path (for the truth table)."""
    s = Usd.Stage.Open(str(src))
    dst.parent.mkdir(parents=True, exist_ok=True)
    layer = Sdf.Layer.CreateNew(str(dst))
    stage = Usd.Stage.Open(layer)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    root = s.GetDefaultPrim()
    UsdGeom.Xform.Define(stage, "/Asset")
    stage.SetDefaultPrim(stage.GetPrimAtPath("/Asset"))
    Sdf.CopySpec(s.GetRootLayer(), root.GetPath().AppendChild("Looks"), layer, Sdf.Path("/Asset/Looks"))
    for i, obj in enumerate(c for c in root.GetChildren() if c.GetName() != "Looks"):
        UsdGeom.Xform.Define(stage, f"/Asset/Object_{i}")
        for j, m in enumerate(obj.GetChildren()):
            src_mesh = UsdGeom.Mesh(m)
            mesh = UsdGeom.Mesh.Define(stage, f"/Asset/Object_{i}/Mesh_{j}")
            for name in ("points", "faceVertexCounts", "faceVertexIndices", "normals", "extent"):
                a = m.GetAttribute(name)
                if a and a.HasAuthoredValue():
                    mesh.GetPrim().CreateAttribute(name, a.GetTypeName()).Set(a.Get())
            mesh.SetNormalsInterpolation(src_mesh.GetNormalsInterpolation())
            mat, _ = UsdShade.MaterialBindingAPI(m).ComputeBoundMaterial()
            if mat:
                UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(
                    UsdShade.Material(stage.GetPrimAtPath(f"/Asset/Looks/{mat.GetPath().name}")))
            mesh.GetPrim().SetCustomDataByKey("original", f"{obj.GetName()}/{m.GetName()}")
    layer.Save()
    return dst


def baked(asset: Path, matrix=None, skip_material: str | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All meshes of an asset as one (points, counts, indices), in the asset's space times
    ``matrix``; meshes bound to a material named ``skip_material`` left out."""
    s = Usd.Stage.Open(str(asset))
    cache = UsdGeom.XformCache()
    P, C, I, off = [], [], [], 0
    for prim in s.Traverse():
        if not prim.IsA(UsdGeom.Mesh):
            continue
        if skip_material:
            mat, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
            if mat and mat.GetPath().name == skip_material:
                continue
        m = UsdGeom.Mesh(prim)
        pts = np.asarray(m.GetPointsAttr().Get(), dtype=np.float64)
        w = np.array(cache.GetLocalToWorldTransform(prim)).reshape(4, 4)
        if matrix is not None:
            w = w @ matrix
        P.append(pts @ w[:3, :3] + w[3, :3])
        C.append(np.asarray(m.GetFaceVertexCountsAttr().Get()))
        I.append(np.asarray(m.GetFaceVertexIndicesAttr().Get()) + off)
        off += len(pts)
    return np.concatenate(P), np.concatenate(C), np.concatenate(I)


def baked_with_looks(assets, offsets):
    """Several assets baked into one mesh, as an exporter merges a block: (points, counts,
    indices, {material name: face ids}, faceVarying normals). Materials by name, as bound in
    the assets."""
    P, C, I, N, faces, off, nface = [], [], [], [], {}, 0, 0
    for asset, (dx, dz) in zip(assets, offsets):
        s = Usd.Stage.Open(str(asset))
        cache = UsdGeom.XformCache()
        for prim in s.Traverse():
            if not prim.IsA(UsdGeom.Mesh):
                continue
            m = UsdGeom.Mesh(prim)
            pts = np.asarray(m.GetPointsAttr().Get(), dtype=np.float64)
            w = np.array(cache.GetLocalToWorldTransform(prim)).reshape(4, 4) @ _translation(dx, 0.0, dz)
            c = np.asarray(m.GetFaceVertexCountsAttr().Get())
            i = np.asarray(m.GetFaceVertexIndicesAttr().Get())
            n = m.GetNormalsAttr().Get()
            n = np.asarray(n, dtype=np.float64) if n is not None and len(n) == len(i) else np.tile([0.0, 1.0, 0.0], (len(i), 1))
            mat, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
            faces.setdefault(mat.GetPath().name if mat else "Default", []).extend(range(nface, nface + len(c)))
            P.append(pts @ w[:3, :3] + w[3, :3])
            C.append(c)
            I.append(i + off)
            N.append(n @ w[:3, :3])
            off += len(pts)
            nface += len(c)
    return np.concatenate(P), np.concatenate(C), np.concatenate(I), faces, np.concatenate(N)


# ---------------------------------------------------------------------------------------------
# Writing scenes
# ---------------------------------------------------------------------------------------------


class Scene:
    """A stage being written: up axis, units, and placement helpers in metres."""

    def __init__(self, path: Path, up: str = "Y", mpu: float = 1.0, root: str = "World", root_kind=None):
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path, self.up, self.mpu = path, up, mpu
        if path.exists():
            path.unlink()
        self.stage = Usd.Stage.CreateNew(str(path))
        UsdGeom.SetStageUpAxis(self.stage, up)
        UsdGeom.SetStageMetersPerUnit(self.stage, mpu)
        self.root = f"/{root}"
        r = UsdGeom.Xform.Define(self.stage, self.root).GetPrim()
        if root_kind:
            Usd.ModelAPI(r).SetKind(root_kind)
        self.stage.SetDefaultPrim(r)

    def xform(self, path: str, kind=None, scope: bool = False):
        p = (UsdGeom.Scope if scope else UsdGeom.Xform).Define(self.stage, path).GetPrim()
        if kind:
            Usd.ModelAPI(p).SetKind(kind)
        return p

    def groups(self, group: str | None, kind=None) -> str:
        """Nested Xforms ``"A/B"`` under the root (each of ``kind``); the innermost path."""
        parent = self.root
        for g in (group.split("/") if group else ()):
            parent = f"{parent}/{g}"
            self.xform(parent, kind=kind)
        return parent

    def place(self, path: str, x_m: float, z_m: float, asset: Path | None = None, *, payload=False,
              instanceable=False, kind=None, rot=0.0):
        """An Xform at ground position (x, z) metres (z is the second horizontal axis) holding
        ``asset`` (Y up, metres) by reference or payload, turned and scaled into this scene."""
        x = UsdGeom.Xform.Define(self.stage, path)
        s = 1.0 / self.mpu
        if self.up == "Y":
            x.AddTranslateOp().Set(Gf.Vec3d(x_m * s, 0.0, z_m * s))
        else:
            x.AddTranslateOp().Set(Gf.Vec3d(x_m * s, -z_m * s, 0.0))
            x.AddRotateXOp().Set(90.0)  # the asset's Y up becomes Z up
        if rot:
            x.AddRotateYOp().Set(float(rot))
        if s != 1.0:
            x.AddScaleOp().Set(Gf.Vec3f(s, s, s))
        prim = x.GetPrim()
        if asset is not None:
            rel = "./" + str(Path(asset).relative_to(self.path.parent)) if _inside(asset, self.path.parent) else str(asset)
            if payload:
                prim.GetPayloads().AddPayload(rel)
            else:
                prim.GetReferences().AddReference(rel)
        if instanceable:
            prim.SetInstanceable(True)
        if kind:
            Usd.ModelAPI(prim).SetKind(kind)
        return prim

    def mesh(self, path: str, points_m: np.ndarray, counts, indices, *, y_up_source: bool = True):
        """A mesh from Y-up metre points, converted to this scene's axis and unit."""
        p = np.asarray(points_m, dtype=np.float64) / self.mpu
        if self.up == "Z" and y_up_source:
            p = np.stack([p[:, 0], -p[:, 2], p[:, 1]], axis=1)
        m = UsdGeom.Mesh.Define(self.stage, path)
        m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(p.astype(np.float32)))
        m.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.asarray(counts, dtype=np.int32)))
        m.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.asarray(indices, dtype=np.int32)))
        m.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([p.min(0), p.max(0)]).astype(np.float32)))
        return m.GetPrim()

    def plane(self, path: str, lo_m=(-60.0, -60.0), hi_m=(60.0, 60.0), y_m: float = 0.0, thick_m: float = 0.0):
        """A ground plane (or a slab ``thick_m`` deep below ``y_m``) over x, z in metres."""
        (x0, z0), (x1, z1) = lo_m, hi_m
        top = [(x0, y_m, z0), (x0, y_m, z1), (x1, y_m, z1), (x1, y_m, z0)]
        if not thick_m:
            return self.mesh(path, np.array(top), [4], [0, 1, 2, 3])
        b = y_m - thick_m
        pts = top + [(x0, b, z0), (x1, b, z0), (x1, b, z1), (x0, b, z1)]
        faces = [[0, 1, 2, 3], [4, 5, 6, 7], [0, 3, 5, 4], [3, 2, 6, 5], [2, 1, 7, 6], [1, 0, 4, 7]]
        return self.mesh(path, np.array(pts), [4] * 6, [i for f in faces for i in f])

    def save(self) -> Path:
        self.stage.GetRootLayer().Save()
        return self.path


def _inside(path: Path, folder: Path) -> bool:
    try:
        Path(path).relative_to(folder)
        return True
    except ValueError:
        return False


def _translation(x, y, z):
    m = np.eye(4)
    m[3, :3] = (x, y, z)
    return m


# ---------------------------------------------------------------------------------------------
# The scenes
# ---------------------------------------------------------------------------------------------


def build_corpus(folder: Path) -> list[Case]:
    folder = Path(folder)
    A = convert_assets(folder / "assets")
    cases: list[Case] = []

    def kenney_parts(bpath: str, stem: str) -> dict:
        return {f"{bpath}/{stem.replace('-', '_')}": "wall"}

    def quat_truth(bpath: str, asset: str, stage_path: Path | None = None, anon=False) -> dict:
        if not anon:
            return {f"{bpath}/{k[1]}": v for k, v in QUATERNIUS_TRUTH.items() if k[0] == asset}
        s = Usd.Stage.Open(str(A[asset + ":anon"]))
        out = {}
        for prim in s.Traverse():
            orig = prim.GetCustomDataByKey("original")
            if orig:
                rel = str(prim.GetPath())[len("/Asset/"):]
                out[f"{bpath}/{rel}"] = QUATERNIUS_TRUTH[(asset, orig)]
        return out

    def street(name, root="World", up="Y", mpu=1.0, group=None, group_kind=None, names=None, kind_each=None,
               payload=False, instanceable=False, assets=None, ground_path=None, ground_name="Ground",
               root_kind=None, nokind=False):
        """Five Kenney buildings in a row (optionally inside ``group``) and a ground plane."""
        sc = Scene(folder / name / "scene.usda", up, mpu, root, root_kind)
        parent = sc.groups(group, kind=group_kind)
        stems = assets or KENNEY_BUILDINGS
        names = names or [f"Building_{i:02d}" for i in range(len(stems))]
        exp, roles = set(), {}
        for i, (stem, n) in enumerate(zip(stems, names)):
            bpath = f"{parent}/{n}"
            sc.place(bpath, 12.0 * i - 24.0, 10.0, A[stem + (":nokind" if nokind else "")], payload=payload,
                     instanceable=instanceable, kind=kind_each)
            exp.add(bpath)
            roles.update(kenney_parts(bpath, stem))
        gp = ground_path or f"{sc.root}/{ground_name}"
        sc.plane(gp)
        sc.save()
        return sc, exp, roles, gp

    # 1. the street: the default prim, holding the ground and every building, is named "Ground"
    sc, exp, roles, gp = street("k_root_named_ground", root="Ground", ground_name="Terrain")
    cases.append(Case("k_root_named_ground", sc.path, exp, {gp}, roles))
    # 2. generic export names: World / SM_Bldg_xx, flat
    sc, exp, roles, gp = street("k_world_sm_names", names=[f"SM_Bldg_{i:02d}" for i in range(5)], ground_name="Plane")
    cases.append(Case("k_world_sm_names", sc.path, exp, {gp}, roles))
    # 3. deep nesting, names that say nothing (Mesh_012), Scene root
    sc, exp, roles, gp = street("k_nested_mesh_names", root="Scene", group="District_A/Block_1/Lot",
                                names=[f"Mesh_{i:03d}" for i in range(10, 15)], ground_name="Mesh_001")
    cases.append(Case("k_nested_mesh_names", sc.path, exp, {gp}, roles))
    # 4. a group named Ground that holds the buildings as well as the ground: never swallowed
    sc, exp, roles, gp = street("k_ground_group_holds_buildings", root="Level_01", group="Ground",
                                ground_path="/Level_01/Ground/Ground_Plane")
    cases.append(Case("k_ground_group_holds_buildings", sc.path, exp, {gp}, roles))
    # 5. payloads, Environment root, Street group of kind group
    sc, exp, roles, gp = street("k_payloads", root="Environment", group="Street", group_kind=Kind.Tokens.group,
                                payload=True)
    cases.append(Case("k_payloads", sc.path, exp, {gp}, roles))
    # 6. scene-graph instancing: each house an instanceable reference
    sc, exp, roles, gp = street("k_instanceable", root="Map", group="Houses", instanceable=True,
                                assets=["building-small-a", "building-small-a", "building-garage", "building-small-a",
                                        "building-garage"])
    cases.append(Case("k_instanceable", sc.path, exp, {gp}, roles, instanced=exp))
    # 7. Z up
    sc, exp, roles, gp = street("k_zup", up="Z")
    cases.append(Case("k_zup", sc.path, exp, {gp}, roles))
    # 8. centimetres, Z up
    sc, exp, roles, gp = street("k_cm_zup", up="Z", mpu=0.01, root="root")
    cases.append(Case("k_cm_zup", sc.path, exp, {gp}, roles))
    # 9. centimetres, Y up, no kind anywhere
    sc, exp, roles, gp = street("k_cm_nokind", mpu=0.01, nokind=True)
    cases.append(Case("k_cm_nokind", sc.path, exp, {gp}, roles))
    # 10. wrong kind: the street is a component, each house a group
    sc, exp, roles, gp = street("k_wrong_kind", group="Street", group_kind=Kind.Tokens.component,
                                kind_each=Kind.Tokens.group)
    cases.append(Case("k_wrong_kind", sc.path, exp, {gp}, roles))
    # 11. buildings named in other languages, no building word among them in English
    sc, exp, roles, gp = street("k_other_languages", names=["Casa_01", "Haus_02", "Maison_3", "Edificio_4", "Gebaeude_5"])
    cases.append(Case("k_other_languages", sc.path, exp, {gp}, roles))
    # 12. names that mislead: a "Tree" group holds a house, a "Road" group too
    sc, exp, roles, gp = street("k_misleading_names", names=["Road_Block", "Street_01", "Landscape_2", "Terrain_3",
                                                               "Ground_4"])
    cases.append(Case("k_misleading_names", sc.path, exp, {gp}, roles))

    # 13. the ground as Kenney tiles under a kind-group, trees, a street lamp-less road
    sc = Scene(folder / "k_tiles_trees" / "scene.usda", root="Street")
    sc.xform("/Street/Tiles", kind=Kind.Tokens.group)
    for i in range(6):
        sc.place(f"/Street/Tiles/Road_{i}", 8.0 * i - 24.0, 0.0, A["road-straight"], rot=90)
        sc.place(f"/Street/Tiles/Pavement_{i}", 8.0 * i - 24.0, 8.0, A["pavement"])
    sc.xform("/Street/Vegetation", kind=Kind.Tokens.group)
    sc.place("/Street/Vegetation/Trees_1", -24.0, -8.0, A["grass-trees"])
    sc.place("/Street/Vegetation/Trees_2", 16.0, -8.0, A["grass-trees"])
    exp, roles = set(), {}
    for i, stem in enumerate(KENNEY_BUILDINGS):
        b = f"/Street/Lot_{i}"
        sc.place(b, 8.0 * i - 20.0, 16.0, A[stem])
        exp.add(b)
        roles.update(kenney_parts(b, stem))
    sc.save()
    cases.append(Case("k_tiles_trees", sc.path, exp, {"/Street/Tiles"}, roles,
                      trees={"/Street/Vegetation/Trees_1", "/Street/Vegetation/Trees_2"}))

    # 14. bare meshes: each building one Mesh prim straight under the root (baked transforms)
    sc = Scene(folder / "k_bare_meshes" / "scene.usda")
    exp = set()
    for i, stem in enumerate(KENNEY_BUILDINGS):
        P, C, I = baked(A[stem], _translation(12.0 * i - 24.0, 0.0, 10.0))
        p = f"/World/Mesh_{i:03d}"
        sc.mesh(p, P, C, I)
        exp.add(p)
    sc.plane("/World/Mesh_100")
    sc.save()
    cases.append(Case("k_bare_meshes", sc.path, exp, {"/World/Mesh_100"}, {p: "wall" for p in exp}))

    # 15. a merged block: four buildings in one mesh, on a ground slab
    sc = Scene(folder / "k_merged_block" / "scene.usda", root="City")
    parts = [baked(A[s], _translation(11.0 * i, 0.0, 0.0)) for i, s in enumerate(KENNEY_BUILDINGS[:4])]
    P, C, I = _concat(parts)
    sc.mesh("/City/Block_Merged_001", P, C, I)
    sc.plane("/City/Slab", thick_m=0.3)
    sc.save()
    split = [f"/City/Block_Merged_001_split/Building_{k:02d}" for k in range(4)]
    cases.append(Case("k_merged_block", sc.path, set(split), {"/City/Slab"}, {f"{b}/Geom": "wall" for b in split},
                      split={"/City/Block_Merged_001"}))

    # 16. a PointInstancer of buildings: refused with a message, never ruined once for all copies
    sc = Scene(folder / "k_point_instancer" / "scene.usda", root="root")
    pi = UsdGeom.PointInstancer.Define(sc.stage, "/root/Town_PI")
    sc.xform("/root/Town_PI/Prototypes")
    sc.place("/root/Town_PI/Prototypes/Proto_0", 0.0, 0.0, A["building-small-a"])
    sc.place("/root/Town_PI/Prototypes/Proto_1", 0.0, 0.0, A["building-garage"])
    pi.CreatePrototypesRel().SetTargets([Sdf.Path("/root/Town_PI/Prototypes/Proto_0"),
                                         Sdf.Path("/root/Town_PI/Prototypes/Proto_1")])
    pi.CreateProtoIndicesAttr([0, 1, 0, 1, 0, 0])
    pi.CreatePositionsAttr([Gf.Vec3f(12.0 * i, 0, 20) for i in range(6)])
    sc.plane("/root/Ground")
    sc.save()
    cases.append(Case("k_point_instancer", sc.path, {f"/root/Town_PI_instances/Proto_{p}_{i}" for i, p in
                                                     enumerate([0, 1, 0, 1, 0, 0])},
                      {"/root/Ground"}, roles={f"/root/Town_PI_instances/Proto_{p}_{i}/{n}": "wall" for i, (p, n) in
                                               enumerate(zip([0, 1, 0, 1, 0, 0], ["building_small_a", "building_garage"] * 3))
                                               if (p == 0) == (n == "building_small_a")},
                      skipped={"/root/Town_PI"}, split={"/root/Town_PI"}))

    # 16b. a PointInstancer of buildings, Z up, one instance kept out with --exclude (checked in the tests)
    sc = Scene(folder / "k_point_instancer_zup" / "scene.usda", up="Z", root="World")
    pi = UsdGeom.PointInstancer.Define(sc.stage, "/World/Houses")
    sc.place("/World/Houses/Prototypes/House_A", 0.0, 0.0, A["building-small-b"])
    sc.place("/World/Houses/Prototypes/House_B", 0.0, 0.0, A["building-small-c"])
    pi.CreatePrototypesRel().SetTargets([Sdf.Path("/World/Houses/Prototypes/House_A"),
                                         Sdf.Path("/World/Houses/Prototypes/House_B")])
    pi.CreateProtoIndicesAttr([0, 1, 1, 0])
    pi.CreateIdsAttr([10, 11, 12, 13])
    pi.CreatePositionsAttr([Gf.Vec3f(14.0 * i, -20.0, 0) for i in range(4)])
    pi.CreateOrientationsAttr([Gf.Quath(1, 0, 0, 0)] * 4)
    sc.plane("/World/Ground")
    sc.save()
    cases.append(Case("k_point_instancer_zup", sc.path, {f"/World/Houses_instances/{n}" for n in (
        "House_A_10", "House_B_11", "House_B_12", "House_A_13")}, {"/World/Ground"}, skipped={"/World/Houses"},
        split={"/World/Houses"}))

    # 17. an instanceable block of three buildings, referenced twice: the instance root sits above them
    blk = Scene(folder / "k_instanced_blocks" / "block.usda", root="Block")
    for i, stem in enumerate(KENNEY_BUILDINGS[:3]):
        blk.place(f"/Block/Unit_{i}", 10.0 * i, 0.0, A[stem])
    blk.save()
    sc = Scene(folder / "k_instanced_blocks" / "scene.usda", root="World")
    exp, roles = set(), {}
    for j in range(2):
        sc.place(f"/World/Block_{j}", 0.0, 20.0 * j, blk.path, instanceable=True)
        for i, stem in enumerate(KENNEY_BUILDINGS[:3]):
            b = f"/World/Block_{j}/Unit_{i}"
            exp.add(b)
            roles.update(kenney_parts(b, stem))
    sc.plane("/World/Ground")
    sc.save()
    cases.append(Case("k_instanced_blocks", sc.path, exp, {"/World/Ground"}, roles, instanced=exp))

    # 18. the Kenney sample street, wrapped under a root named with a ground word
    sc = Scene(folder / "k_sample_wrapped" / "scene.usda", root="Street_Ground")
    sc.place("/Street_Ground/Kenney", 0.0, 0.0, REPO / "samples" / "kenney" / "kenney.usda")
    sc.save()
    exp = {f"/Street_Ground/Kenney/Buildings/{n}" for n in ("Building_A", "Building_B", "Building_C",
                                                             "Building_D", "Garage_A")}
    cases.append(Case("k_sample_wrapped", sc.path, exp, {"/Street_Ground/Kenney/Ground"},
                      trees={"/Street_Ground/Kenney/Trees/Trees_01", "/Street_Ground/Kenney/Trees/Trees_02"}))

    # -- Quaternius ---------------------------------------------------------------------------
    def farm(name, root="Farm", up="Y", mpu=1.0, anon=False, group=None, root_kind=None, kind_each=None,
             instanceable=False, payload=False, names=None, ground="Ground"):
        sc = Scene(folder / name / "scene.usda", up, mpu, root, root_kind)
        parent = sc.groups(group)
        exp, truth = set(), {}
        names = names or FARM
        for i, (stem, n) in enumerate(zip(FARM, names)):
            b = f"{parent}/{n}"
            sc.place(b, 14.0 * i - 28.0, 0.0, A[stem + (":anon" if anon else "")], kind=kind_each,
                     instanceable=instanceable, payload=payload)
            exp.add(b)
            truth.update(quat_truth(b, stem, anon=anon))
        gp = f"{sc.root}/{ground}"
        sc.plane(gp, thick_m=0.2)
        sc.save()
        return sc, exp, truth, gp

    sc, exp, truth, gp = farm("qf_farm")
    cases.append(Case("qf_farm", sc.path, exp, {gp}, truth=truth))
    sc, exp, truth, gp = farm("qf_farm_anonymous", root="Scene", anon=True, names=[f"Mesh_{i:03d}" for i in range(5)],
                              ground="Mesh_999")
    cases.append(Case("qf_farm_anonymous", sc.path, exp, {gp}, truth=truth))
    sc, exp, truth, gp = farm("qf_farm_zup_cm", up="Z", mpu=0.01, anon=True, root="Farmland_Ground")
    cases.append(Case("qf_farm_zup_cm", sc.path, exp, {gp}, truth=truth))
    sc, exp, truth, gp = farm("qf_farm_wrong_kind", root_kind=Kind.Tokens.component, kind_each=Kind.Tokens.subcomponent,
                              group="Landscape")
    cases.append(Case("qf_farm_wrong_kind", sc.path, exp, {gp}, truth=truth))
    sc, exp, truth, gp = farm("qf_farm_instanced_payload", root="Map", payload=True, instanceable=True, anon=True)
    cases.append(Case("qf_farm_instanced_payload", sc.path, exp, {gp}, truth=truth, instanced=exp))

    def pack(name, root="Town", up="Y", mpu=1.0, group=None, instanceable=False, payload=False, names=None,
             ground="Terrain", ground_group=None):
        sc = Scene(folder / name / "scene.usda", up, mpu, root)
        parent = sc.groups(group)
        exp, truth = set(), {}
        names = names or PACK
        for i, (stem, n) in enumerate(zip(PACK, names)):
            b = f"{parent}/{n}"
            sc.place(b, 14.0 * (i % 5) - 28.0, 16.0 * (i // 5), A[stem], instanceable=instanceable, payload=payload)
            exp.add(b)
            truth.update(quat_truth(b, stem))
        gp = f"{sc.root}/{ground}"
        if ground_group:
            sc.xform(f"{sc.root}/{ground_group}")
            sc.plane(f"{sc.root}/{ground_group}/{ground}")
            gp = f"{sc.root}/{ground_group}"  # the group holds only the ground: it is the ground
        else:
            sc.plane(gp)
        sc.save()
        return sc, exp, truth, gp

    sc, exp, truth, gp = pack("qp_town_root_ground", root="Town_Ground")
    cases.append(Case("qp_town_root_ground", sc.path, exp, {gp}, truth=truth))
    sc, exp, truth, gp = pack("qp_nested_generic", root="Scene", group="Level/Street/Left",
                              names=[f"Object_{i}" for i in range(10)], ground_group="Environment")
    cases.append(Case("qp_nested_generic", sc.path, exp, {gp}, truth=truth))
    sc, exp, truth, gp = pack("qp_instanced_zup", up="Z", instanceable=True)
    cases.append(Case("qp_instanced_zup", sc.path, exp, {gp}, truth=truth, instanced=exp))
    sc, exp, truth, gp = pack("qp_payload_cm", mpu=0.01, payload=True, root="Environment")
    cases.append(Case("qp_payload_cm", sc.path, exp, {gp}, truth=truth))

    # a row of pack houses merged into one mesh: one building reported, with a warning
    sc = Scene(folder / "qp_merged_row" / "scene.usda", root="Map")
    P, C, I = _concat([baked(A[s], _translation(12.0 * i, 0.0, 0.0)) for i, s in enumerate(PACK[4:8])])
    sc.mesh("/Map/Mesh_0", P, C, I)
    sc.plane("/Map/Mesh_1")
    sc.save()
    split = [f"/Map/Mesh_0_split/Building_{k:02d}" for k in range(4)]
    cases.append(Case("qp_merged_row", sc.path, set(split), {"/Map/Mesh_1"}, {f"{b}/Geom": "wall" for b in split},
                      split={"/Map/Mesh_0"}))
    # three farm buildings merged into one mesh, Z up, in cm, with material GeomSubsets, UVs and
    # faceVarying normals (what an exporter's "merge by block" gives): split, everything carried over
    sc = Scene(folder / "qf_merged_block_subsets" / "scene.usda", up="Z", mpu=0.01, root="Farm")
    sc.xform("/Farm/Looks", scope=True)
    for stem in ("Farm_Barn", "Farm_SmallBarn", "Farm_Silo_House"):
        src = Sdf.Layer.FindOrOpen(str(A[stem]))
        for look in src.GetPrimAtPath(f"/{stem}/Looks").nameChildren:
            if not sc.stage.GetPrimAtPath(f"/Farm/Looks/{look.name}"):
                Sdf.CopySpec(src, look.path, sc.stage.GetRootLayer(), f"/Farm/Looks/{look.name}")
    P, C, I, faces, N = baked_with_looks([A["Farm_Barn"], A["Farm_SmallBarn"], A["Farm_Silo_House"]],
                                         [(-20.0, 0.0), (0.0, 0.0), (20.0, 0.0)])
    prim = sc.mesh("/Farm/Block", P, C, I)
    m = UsdGeom.Mesh(prim)
    n = N if sc.up == "Y" else np.stack([N[:, 0], -N[:, 2], N[:, 1]], axis=1)
    m.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(n.astype(np.float32)))
    m.SetNormalsInterpolation(UsdGeom.Tokens.faceVarying)
    st = UsdGeom.PrimvarsAPI(prim).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying)
    st.Set(Vt.Vec2fArray.FromNumpy((P[I][:, [0, 2]] / 10.0).astype(np.float32)))
    # which corner and face of the merged mesh each one was (the tests follow them through the split)
    pv = UsdGeom.PrimvarsAPI(prim)
    pv.CreatePrimvar("cornerId", Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.faceVarying).Set(
        Vt.IntArray.FromNumpy(np.arange(len(I), dtype=np.int32)))
    pv.CreatePrimvar("faceId", Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.uniform).Set(
        Vt.IntArray.FromNumpy(np.arange(len(C), dtype=np.int32)))
    for name, ids in sorted(faces.items()):
        looks = sc.stage.GetPrimAtPath(f"/Farm/Looks/{name}")
        sub = UsdShade.MaterialBindingAPI(prim).CreateMaterialBindSubset(name, Vt.IntArray(ids))
        if looks:
            UsdShade.MaterialBindingAPI.Apply(sub.GetPrim()).Bind(UsdShade.Material(looks))
    sc.plane("/Farm/Field", lo_m=(-40, -20), hi_m=(40, 20), thick_m=0.2)
    sc.save()
    split = [f"/Farm/Block_split/Building_{k:02d}" for k in range(3)]
    roles = {f"{b}/{m}": "wall" for b in split for m in ("DarkRed", "LightRed", "White")}  # one Mesh per material
    roles.update({f"{b}/RoofBlack": "roof" for b in split[:2]})
    roles.update({f"{split[2]}/Black": "window", f"{split[2]}/DarkGrey": "roof", f"{split[2]}/Grey": "wall"})
    cases.append(Case("qf_merged_block_subsets", sc.path, set(split), {"/Farm/Field"}, roles, split={"/Farm/Block"}))
    # every pack building baked into a bare mesh, Z up, centimetres
    sc = Scene(folder / "qp_bare_zup_cm" / "scene.usda", up="Z", mpu=0.01)
    exp = set()
    for i, stem in enumerate(PACK):
        P, C, I = baked(A[stem], _translation(14.0 * (i % 5), 0.0, 16.0 * (i // 5)))
        sc.mesh(f"/World/Mesh_{i:03d}", P, C, I)
        exp.add(f"/World/Mesh_{i:03d}")
    sc.plane("/World/Ground_Mesh")
    sc.save()
    cases.append(Case("qp_bare_zup_cm", sc.path, exp, {"/World/Ground_Mesh"}, {p: "wall" for p in exp}))

    # -- mixed kits, a scatter of trees by PointInstancer (not buildings: no warning) -------------
    sc = Scene(folder / "mixed_kits" / "scene.usda", root="Environment")
    exp, roles, truth = set(), {}, {}
    for i, stem in enumerate(KENNEY_BUILDINGS[:3]):
        b = f"/Environment/Street/House_{i}"
        sc.place(b, 12.0 * i, 0.0, A[stem])
        exp.add(b)
        roles.update(kenney_parts(b, stem))
    for i, stem in enumerate(FARM[:3]):
        b = f"/Environment/Farm/Barn_{i}"
        sc.place(b, 14.0 * i, 30.0, A[stem + ":anon"])
        exp.add(b)
        truth.update(quat_truth(b, stem, anon=True))
    pi = UsdGeom.PointInstancer.Define(sc.stage, "/Environment/Forest")
    sc.place("/Environment/Forest/Prototypes/Tree_A", 0.0, 0.0, A["grass-trees"])
    pi.CreatePrototypesRel().SetTargets([Sdf.Path("/Environment/Forest/Prototypes/Tree_A")])
    pi.CreateProtoIndicesAttr([0, 0, 0])
    pi.CreatePositionsAttr([Gf.Vec3f(-20.0, 0, 10.0 * i) for i in range(3)])
    sc.plane("/Environment/Ground", lo_m=(-40, -20), hi_m=(60, 60))
    sc.save()
    cases.append(Case("mixed_kits", sc.path, exp, {"/Environment/Ground"}, roles, truth=truth))

    # -- the sample town ----------------------------------------------------------------------
    town_b = [f"Building_{i:02d}" for i in range(1, 10)]
    sc = Scene(folder / "town_ground_root" / "scene.usda", up="Z", root="Ground_Level")
    sc.place("/Ground_Level/Town", 0.0, 0.0, TOWN)
    sc.stage.GetPrimAtPath("/Ground_Level/Town").GetAttribute("xformOp:rotateX").Set(0.0)  # already Z up
    sc.save()
    cases.append(Case("town_ground_root", sc.path, {f"/Ground_Level/Town/Buildings/{n}" for n in town_b},
                      {"/Ground_Level/Town/Ground"}))
    # without the schema: RuinDestructibleAPI deleted in a stronger layer, geometry and names decide
    sc = Scene(folder / "town_no_schema" / "scene.usda", up="Z", root="World")
    sc.place("/World/Town", 0.0, 0.0, TOWN)
    sc.stage.GetPrimAtPath("/World/Town").GetAttribute("xformOp:rotateX").Set(0.0)
    for n in town_b:
        spec = Sdf.CreatePrimInLayer(sc.stage.GetRootLayer(), f"/World/Town/Buildings/{n}")
        spec.SetInfo("apiSchemas", Sdf.TokenListOp.Create(deletedItems=["RuinDestructibleAPI"]))
    sc.save()
    cases.append(Case("town_no_schema", sc.path, {f"/World/Town/Buildings/{n}" for n in town_b},
                      {"/World/Town/Ground"}))
    # Y up, centimetres: the town turned and scaled into a Y-up cm scene
    sc = Scene(folder / "town_yup_cm" / "scene.usda", up="Y", mpu=0.01, root="Scene")
    x = UsdGeom.Xform.Define(sc.stage, "/Scene/Town")
    x.AddRotateXOp().Set(-90.0)
    x.AddScaleOp().Set(Gf.Vec3f(100, 100, 100))
    x.GetPrim().GetReferences().AddReference(str(TOWN))
    sc.save()
    cases.append(Case("town_yup_cm", sc.path, {f"/Scene/Town/Buildings/{n}" for n in town_b}, {"/Scene/Town/Ground"}))

    # -- doubtful scenes: warnings with candidates ---------------------------------------------
    sc = Scene(folder / "only_ground_and_trees" / "scene.usda", root="World")
    sc.plane("/World/Terrain")
    sc.place("/World/Trees_1", 0.0, 0.0, A["grass-trees"])
    sc.save()
    cases.append(Case("only_ground_and_trees", sc.path, set(), {"/World/Terrain"}, trees={"/World/Trees_1"},
                      warns=("found no building",)))
    # a building too low for geometry and named nothing: the warning names it as the candidate
    sc = Scene(folder / "tiny_unscaled_house" / "scene.usda", root="World")
    sc.place("/World/Thing_1", 0.0, 0.0, None)
    P, C, I = baked(A["House2"], np.diag([0.25, 0.25, 0.25, 1.0]))  # the pack's own 1.35 m scale
    sc.mesh("/World/Thing_1/Geo", P, C, I)
    sc.plane("/World/Terrain", lo_m=(-10, -10), hi_m=(10, 10))
    sc.save()
    cases.append(Case("tiny_unscaled_house", sc.path, set(), {"/World/Terrain"}, warns=("/World/Thing_1",)))
    # a terrain with a quarry pit 8 m deep: the buildings stand on the terrain, not on the pit's floor
    sc = Scene(folder / "terrain_with_pit" / "scene.usda", root="World")
    exp, truth = set(), {}
    for i, stem in enumerate(FARM[:3]):
        b = f"/World/Item_{i}"
        sc.place(b, 14.0 * i - 14.0, 10.0, A[stem + ":anon"])
        exp.add(b)
        truth.update(quat_truth(b, stem, anon=True))
    xs = np.linspace(-60, 60, 13)
    grid = np.array([(x, -8.0 if (abs(x) < 15 and abs(z + 30) < 15) else 0.0, z) for z in xs for x in xs])
    quads = [(r * 13 + c, (r + 1) * 13 + c, (r + 1) * 13 + c + 1, r * 13 + c + 1) for r in range(12) for c in range(12)]
    sc.mesh("/World/Mesh_Terrain", grid, [4] * len(quads), [i for q in quads for i in q])
    sc.save()
    cases.append(Case("terrain_with_pit", sc.path, exp, {"/World/Mesh_Terrain"}, truth=truth))
    return cases


def _concat(parts):
    P, C, I, off = [], [], [], 0
    for p, c, i in parts:
        P.append(p)
        C.append(c)
        I.append(i + off)
        off += len(p)
    return np.concatenate(P), np.concatenate(C), np.concatenate(I)
