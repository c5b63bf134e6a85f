"""The bundled samples (samples/town, samples/kenney) and the glTF converter behind the second."""

from __future__ import annotations

import base64
import importlib.util
import json
import os
import struct
import sys
from pathlib import Path

import numpy as np
import pytest

import ruinkit  # noqa: F401  (registers the schema before any stage)
from pxr import Pcp, Sdf, Usd, UsdGeom, UsdLux, UsdShade

from ruinkit import scene
from ruinkit.arrays import triangulate
from ruinkit.errors import RuinkitError
from ruinkit.validation import validate_stage

REPO = Path(__file__).resolve().parents[1]
TOWN_DIR = REPO / "samples" / "town"
TOWN = TOWN_DIR / "town.usda"
KENNEY_DIR = REPO / "samples" / "kenney"
KENNEY = KENNEY_DIR / "kenney.usda"
KENNEY_SRC = REPO.parent / "shared" / "assets" / "kenney-city-builder"
FLOORS = {"Building_01": 8, "Building_02": 6, "Building_03": 4, "Building_04": 3, "Building_05": 3,
          "Building_06": 2, "Building_07": 2, "Building_08": 1, "Building_09": 1}

needs_kenney = pytest.mark.skipif(not KENNEY_SRC.is_dir(), reason="../shared/assets/kenney-city-builder absent")


def _load_script(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def town():
    return Usd.Stage.Open(str(TOWN))


@pytest.fixture(scope="module")
def town_meshes(town):
    return [p for p in town.Traverse() if p.IsA(UsdGeom.Mesh)]


def _texture_files(material: UsdShade.Material) -> list[Path]:
    files = []
    for p in Usd.PrimRange(material.GetPrim()):
        sh = UsdShade.Shader(p)
        if sh and sh.GetIdAttr().Get() == "UsdUVTexture":
            asset = sh.GetInput("file").Get()
            assert asset and asset.resolvedPath, f"{p.GetPath()}: texture {asset} does not resolve"
            assert not Path(asset.path).is_absolute(), f"{p.GetPath()}: absolute texture path {asset.path}"
            files.append(Path(asset.resolvedPath))
    return files


def _surface(material: UsdShade.Material) -> UsdShade.Shader:
    src = material.ComputeSurfaceSource()[0]
    assert src, f"{material.GetPath()} has no surface shader"
    return src


# ---------------------------------------------------------------------------------------------
# The town
# ---------------------------------------------------------------------------------------------


def test_town_stage_metadata_camera_and_light(town):
    assert UsdGeom.GetStageUpAxis(town) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(town) == 1.0
    root = town.GetDefaultPrim()
    assert root.GetPath() == Sdf.Path("/Town")
    assert Usd.ModelAPI(root).GetKind() == "assembly"
    cam = UsdGeom.Camera(town.GetPrimAtPath("/Town/Camera"))
    assert cam and cam.GetFocalLengthAttr().Get() > 0
    # the camera looks at the town: the town centre is in front of it (-Z in camera space)
    m = np.array(UsdGeom.Xformable(cam).ComputeLocalToWorldTransform(Usd.TimeCode.Default())).reshape(4, 4)
    to_centre = np.array([0.0, 0.0, 0.0]) - m[3, :3]
    assert np.dot(to_centre, -m[2, :3]) > 0.9 * np.linalg.norm(to_centre)
    assert town.GetPrimAtPath("/Town/Sun").IsA(UsdLux.DistantLight)


def test_nine_buildings_are_referenced_from_their_own_files(town):
    found = {}
    for name, floors in FLOORS.items():
        prim = town.GetPrimAtPath(f"/Town/Buildings/{name}")
        assert prim, name
        arcs = [a for a in Usd.PrimCompositionQuery(prim).GetCompositionArcs()
                if a.GetArcType() == Pcp.ArcTypeReference]
        assert len(arcs) == 1, f"{name}: expected one reference"
        layer = arcs[0].GetTargetLayer()
        assert Path(layer.realPath) == TOWN_DIR / "buildings" / f"{name.lower()}.usdc"
        assert not prim.HasAuthoredPayloads()
        assert Usd.ModelAPI(prim).GetKind() == "component"
        assert prim.HasAPI("RuinDestructibleAPI")
        slabs = [c for c in prim.GetChild("Floors").GetChildren() if c.IsA(UsdGeom.Mesh)]
        storeys = {c.GetName().split("_")[1] for c in prim.GetChild("Walls").GetChildren()
                   if "_F" in c.GetName()}
        assert len(slabs) == floors and len(storeys) == floors, name
        for group in ("Walls", "Floors", "Roof", "Doors", "Windows"):
            assert any(c.IsA(UsdGeom.Mesh) for c in prim.GetChild(group).GetChildren()), f"{name}/{group}"
        found[name] = floors
    assert sorted(found.values()) == [1, 1, 2, 2, 3, 3, 4, 6, 8]


def test_every_mesh_has_st_normals_and_a_textured_material(town, town_meshes):
    assert len(town_meshes) > 500
    materials = set()
    for prim in town_meshes:
        m = UsdGeom.Mesh(prim)
        corners = int(np.sum(m.GetFaceVertexCountsAttr().Get()))
        st = UsdGeom.PrimvarsAPI(prim).GetPrimvar("st")
        assert st and st.GetTypeName() == Sdf.ValueTypeNames.TexCoord2fArray, prim.GetPath()
        assert st.GetInterpolation() == UsdGeom.Tokens.faceVarying and len(st.Get()) == corners, prim.GetPath()
        assert m.GetNormalsInterpolation() == UsdGeom.Tokens.faceVarying, prim.GetPath()
        assert len(m.GetNormalsAttr().Get()) == corners, prim.GetPath()
        assert m.GetSubdivisionSchemeAttr().Get() == UsdGeom.Tokens.none
        ext = np.array(m.GetExtentAttr().Get())
        pts = np.array(m.GetPointsAttr().Get())
        assert np.allclose(ext, [pts.min(axis=0), pts.max(axis=0)], atol=1e-5), prim.GetPath()
        mat, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
        assert mat, f"{prim.GetPath()} has no material"
        materials.add(mat.GetPath())
        for sub in UsdGeom.Subset.GetAllGeomSubsets(m):
            smat, _ = UsdShade.MaterialBindingAPI(sub.GetPrim()).ComputeBoundMaterial()
            assert smat, sub.GetPath()
            materials.add(smat.GetPath())
    names = {p.name for p in materials}
    for wanted in ("Brick", "Concrete", "RoofTiles", "Wood", "Glass", "Asphalt", "Paving", "Grass", "Bark",
                   "Leaves", "Metal"):
        assert wanted in names, wanted
    for path in materials:
        mat = UsdShade.Material(town.GetPrimAtPath(path))
        assert _surface(mat).GetIdAttr().Get() == "UsdPreviewSurface"
        files = _texture_files(mat)
        assert files and all(f.is_file() for f in files), path


def test_glass_panes_are_transparent_and_named_for_discovery(town, town_meshes):
    panes = [p for p in town_meshes if p.GetName().startswith("Glass_")]
    assert len(panes) > 100
    for p in panes:
        mat, _ = UsdShade.MaterialBindingAPI(p).ComputeBoundMaterial()
        assert mat.GetPath().name == "Glass"
        assert _surface(mat).GetInput("opacity").Get() < 0.5


def _trimesh(prim):
    import trimesh

    m = UsdGeom.Mesh(prim)
    pts = np.array(m.GetPointsAttr().Get(), dtype=np.float64)
    tri, _ = triangulate(pts, np.array(m.GetFaceVertexCountsAttr().Get()),
                         np.array(m.GetFaceVertexIndicesAttr().Get()))
    return trimesh.Trimesh(pts, tri, process=False)


def _solid_check(prim) -> tuple[bool, float]:
    """(closed with consistent winding, signed volume): each directed edge once, its twin once."""
    m = UsdGeom.Mesh(prim)
    pts = np.array(m.GetPointsAttr().Get(), dtype=np.float64)
    counts = np.array(m.GetFaceVertexCountsAttr().Get())
    idx = np.array(m.GetFaceVertexIndicesAttr().Get())
    starts = np.repeat(np.cumsum(counts) - counts, counts)
    pos = np.arange(len(idx)) - starts
    nxt = idx[starts + (pos + 1) % np.repeat(counts, counts)]
    keys = np.sort(idx.astype(np.int64) * len(pts) + nxt)
    twins = np.sort(nxt.astype(np.int64) * len(pts) + idx)
    closed = bool((np.diff(keys) > 0).all() and np.array_equal(keys, twins))
    # signed volume from fans (the sample's polygons are convex; ruinkit.arrays.triangulate ear-clips
    # every polygon of more than three corners, which is slow for a thousand meshes)
    first = idx[starts]
    fan = pos > 0
    fan &= pos < np.repeat(counts, counts) - 1
    a, b, c = pts[first[fan]], pts[idx[fan]], pts[nxt[fan]]
    return closed, float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def test_solids_are_watertight_and_each_building_has_open_details(town, town_meshes):
    open_per_building = {name: 0 for name in FLOORS}
    closed = 0
    for prim in town_meshes:
        is_closed, volume = _solid_check(prim)
        if UsdGeom.Mesh(prim).GetDoubleSidedAttr().Get():
            assert not is_closed, f"{prim.GetPath()} is marked open but is closed"
            parts = str(prim.GetPath()).split("/")
            if len(parts) > 3 and parts[2] == "Buildings":
                open_per_building[parts[3]] += 1
            continue
        assert is_closed, f"{prim.GetPath()} is not a closed solid"
        assert volume > 0, f"{prim.GetPath()} is inside out"
        closed += 1
    assert closed > 900
    assert all(n >= 1 for n in open_per_building.values()), open_per_building
    # the edge check agrees with trimesh on a few
    for path in ("/Town/Buildings/Building_03/Walls/Wall_F0_Front", "/Town/Trees/Tree_01/Canopy",
                 "/Town/Buildings/Building_03/Details/Awning_00"):
        prim = town.GetPrimAtPath(path)
        assert _trimesh(prim).is_watertight == _solid_check(prim)[0]


@pytest.mark.slow
def test_no_two_solids_of_a_building_or_prop_overlap(town, town_meshes):
    """Parts touch (shared coplanar faces) but never interpenetrate; trees' trunks enter their crowns."""
    import manifold3d

    cache = UsdGeom.XformCache()
    solids = []
    for prim in town_meshes:
        path = str(prim.GetPath())
        if not path.startswith(("/Town/Buildings/", "/Town/Props/")) or UsdGeom.Mesh(prim).GetDoubleSidedAttr().Get():
            continue
        m = UsdGeom.Mesh(prim)
        pts = np.array(m.GetPointsAttr().Get(), dtype=np.float64)
        xf = np.array(cache.GetLocalToWorldTransform(prim)).reshape(4, 4)
        w = pts @ xf[:3, :3] + xf[3, :3]
        tri, _ = triangulate(w, np.array(m.GetFaceVertexCountsAttr().Get()), np.array(m.GetFaceVertexIndicesAttr().Get()))
        solid = manifold3d.Manifold(manifold3d.Mesh(w.astype(np.float32), tri.astype(np.uint32)))
        assert solid.status() == manifold3d.Error.NoError, path
        solids.append((path, w.min(axis=0), w.max(axis=0), solid))
    pairs = 0
    for i, (pa, lo_a, hi_a, sa) in enumerate(solids):
        for pb, lo_b, hi_b, sb in solids[i + 1:]:
            if (np.minimum(hi_a, hi_b) - np.maximum(lo_a, lo_b) <= 1e-4).any():
                continue
            pairs += 1
            assert (sa ^ sb).volume() < 1e-6, f"{pa} and {pb} overlap"
    assert pairs > 500  # frames sit in wall openings, panes in frames: many bounding boxes overlap


def test_walls_have_openings(town):
    prim = town.GetPrimAtPath("/Town/Buildings/Building_03/Walls/Wall_F0_Front")
    mesh = _trimesh(prim)
    # a box has Euler characteristic 2; every opening through the wall adds a handle (genus + 1)
    genus = (2 - mesh.euler_number) // 2
    assert genus >= 3


def test_triangle_budget(town_meshes):
    tris = sum(int(np.sum(np.array(UsdGeom.Mesh(p).GetFaceVertexCountsAttr().Get()) - 2)) for p in town_meshes)
    assert 20_000 <= tris <= 60_000


def test_discovery_finds_buildings_parts_ground_trees_and_props(town):
    info = scene.discover(town)
    assert [b.path for b in info.buildings] == [f"/Town/Buildings/{n}" for n in sorted(FLOORS)]
    for b in info.buildings:
        roles = {p.role for p in b.parts}
        assert {"wall", "floor", "roof", "door", "window", "glass"} <= roles, (b.path, roles)
        for p in b.parts:
            name = p.path.rsplit("/", 1)[1]
            if name.startswith("Glass_"):
                assert p.role == "glass" and p.category == "small"
            elif name.startswith("Wall_"):
                assert p.role == "wall" and p.category == "large"
    assert info.ground == ["/Town/Ground"]
    assert info.trees == [f"/Town/Trees/Tree_{i:02d}" for i in range(1, 7)]
    for t in info.trees:
        assert town.GetPrimAtPath(t).HasAPI("RuinGrowthAPI")
    props = set(info.props)
    assert {"/Town/Props/Car_01", "/Town/Props/Bench_01", "/Town/Props/LampPost_01"} <= props
    assert not any(p.startswith("/Town/Buildings") for p in props)


def test_town_passes_usd_validation(town):
    errors = [f for f in validate_stage(town) if f.severity == "error"]
    assert not errors, "\n".join(map(str, errors))


@pytest.mark.parametrize("rel", ["samples/town/materials.usda", "samples/town/buildings/building_01.usdc",
                                 "samples/town/buildings/building_08.usdc", "samples/kenney/assets/building-small-c.usda"])
def test_each_asset_file_stands_on_its_own(rel):
    stage = Usd.Stage.Open(str(REPO / rel))
    assert stage.GetDefaultPrim()
    errors = [f for f in validate_stage(stage) if f.severity == "error"]
    assert not errors, "\n".join(map(str, errors))


@pytest.mark.slow
def test_town_generator_reproduces_the_checked_in_outputs(tmp_path):
    """One fresh run gives the checked-in bytes (usda, usdc) and pixels (png): deterministic and current."""
    gen = _load_script(TOWN_DIR / "make_town.py", "make_town")
    out = tmp_path / "town"
    report = gen.build_town(out)
    files = sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file())
    checked_in = sorted(p.relative_to(TOWN_DIR) for p in TOWN_DIR.rglob("*")
                        if p.is_file() and p.suffix in (".usda", ".usdc", ".png"))
    assert files == checked_in
    assert len([f for f in files if f.parts[0] == "buildings"]) == 9
    assert 20_000 <= report["total"]["triangles"] <= 60_000
    import OpenImageIO as oiio

    for f in files:
        if f.suffix in (".usda", ".usdc"):
            assert (out / f).read_bytes() == (TOWN_DIR / f).read_bytes(), f"samples/town/{f} is stale; rerun make_town.py"
        else:
            new = oiio.ImageBuf(str(out / f)).get_pixels(oiio.UINT8)
            old = oiio.ImageBuf(str(TOWN_DIR / f)).get_pixels(oiio.UINT8)
            assert np.array_equal(new, old), f"samples/town/{f} is stale; rerun make_town.py"
    assert sum((TOWN_DIR / f).stat().st_size for f in files if f.suffix == ".png") < 3_000_000


def test_town_generator_writes_identical_bytes_twice(tmp_path):
    gen = _load_script(TOWN_DIR / "make_town.py", "make_town")
    tex = gen.make_textures(np.random.default_rng(7))
    for d in ("a", "b"):
        (tmp_path / d).mkdir()
        gen.write_png(tmp_path / d / "brick.png", tex["brick"])
        gen.write_materials(tmp_path / d / "materials.usda")
        gen.build_asset(gen.BUILDINGS[7], tmp_path / d, {})
    for f in ("brick.png", "materials.usda", "buildings/building_08.usdc"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f


# ---------------------------------------------------------------------------------------------
# The Kenney street and the glTF converter
# ---------------------------------------------------------------------------------------------


def test_kenney_sample_opens_and_is_discovered():
    stage = Usd.Stage.Open(str(KENNEY))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetDefaultPrim().GetPath() == Sdf.Path("/Kenney")
    assert stage.GetPrimAtPath("/Kenney/Camera").IsA(UsdGeom.Camera)
    info = scene.discover(stage)
    assert len(info.buildings) == 5
    assert info.ground == ["/Kenney/Ground"]
    assert len(info.trees) == 2
    for prim in stage.Traverse():
        if prim.IsA(UsdGeom.Mesh):
            mat, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
            assert mat and all(f.is_file() for f in _texture_files(mat)), prim.GetPath()
            assert UsdGeom.PrimvarsAPI(prim).GetPrimvar("st").HasValue()
    errors = [f for f in validate_stage(stage) if f.severity == "error"]
    assert not errors, "\n".join(map(str, errors))


@needs_kenney
@pytest.mark.parametrize("stem", ["building-small-a", "building-garage", "grass-trees"])
def test_converter_keeps_faces_uvs_normals_and_material(tmp_path, stem):
    import trimesh

    from ruinkit.mesh_import import write_usd_from_gltf

    src = KENNEY_SRC / f"{stem}.glb"
    dst = tmp_path / "assets" / f"{stem}.usda"
    layer = write_usd_from_gltf(src, dst, scale=2.0)
    assert layer and dst.is_file()
    assert (tmp_path / "assets" / "textures" / "colormap.png").is_file()
    stage = Usd.Stage.Open(str(dst))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    meshes = [p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)]
    ref = trimesh.load(src, process=False)
    geoms = list(ref.geometry.values())
    assert len(meshes) == len(geoms) == 1
    g, prim = geoms[0], meshes[0]
    assert prim.GetName() == stem.replace("-", "_")
    m = UsdGeom.Mesh(prim)
    counts = np.array(m.GetFaceVertexCountsAttr().Get())
    idx = np.array(m.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)
    pts = np.array(m.GetPointsAttr().Get())
    assert len(counts) == len(g.faces) and (counts == 3).all()
    # welding shares points but never moves a corner
    assert len(pts) <= len(np.unique(g.vertices, axis=0))
    assert np.allclose(pts[idx], g.vertices[g.faces] * 2.0, atol=2e-4)
    st = np.array(UsdGeom.PrimvarsAPI(prim).GetPrimvar("st").Get())
    assert np.allclose(st, g.visual.uv[g.faces].reshape(-1, 2), atol=1e-6)
    normals = np.array(m.GetNormalsAttr().Get())
    assert np.allclose(normals, g.vertex_normals[g.faces].reshape(-1, 3), atol=1e-5)
    mat, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
    assert mat.GetPath().name == g.visual.material.name
    files = _texture_files(mat)
    assert [f.name for f in files] == ["colormap.png"]
    assert files[0].read_bytes() == (KENNEY_SRC / "Textures" / "colormap.png").read_bytes()
    # welded: the closed pieces of the asset are closed meshes again
    assert trimesh.Trimesh(pts, idx, process=False).body_count < g.body_count


def _write_glb(path: Path, doc: dict, binary: bytes):
    js = json.dumps(doc).encode()
    js += b" " * (-len(js) % 4)
    binary += b"\0" * (-len(binary) % 4)
    body = struct.pack("<I4s", len(js), b"JSON") + js + struct.pack("<I4s", len(binary), b"BIN\0") + binary
    path.write_bytes(struct.pack("<4sII", b"glTF", 2, 12 + len(body)) + body)


def _tiny_gltf():
    """Two nodes (parent translated, child holding a two-primitive mesh), one quad per primitive."""
    pos = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
    uv = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], np.float32)
    ind = np.array([0, 1, 2, 0, 2, 3], np.uint16)
    blob = pos.tobytes() + uv.tobytes() + ind.tobytes()
    doc = {
        "asset": {"version": "2.0"},
        "scene": 0, "scenes": [{"nodes": [0]}],
        "nodes": [{"name": "Parent", "translation": [5, 0, 0], "children": [1]},
                  {"name": "Child-1", "mesh": 0, "scale": [2, 2, 2]}],
        "meshes": [{"name": "Quad", "primitives": [
            {"attributes": {"POSITION": 0, "TEXCOORD_0": 1}, "indices": 2, "material": 0},
            {"attributes": {"POSITION": 0}, "indices": 2, "material": 1}]}],
        "materials": [{"name": "Red", "pbrMetallicRoughness": {"baseColorFactor": [1, 0, 0, 1]}},
                      {"name": "Blue", "pbrMetallicRoughness": {"baseColorFactor": [0, 0, 1, 1]}}],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": 4, "type": "VEC3"},
            {"bufferView": 1, "componentType": 5126, "count": 4, "type": "VEC2"},
            {"bufferView": 2, "componentType": 5123, "count": 6, "type": "SCALAR"}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 48},
                        {"buffer": 0, "byteOffset": 48, "byteLength": 32},
                        {"buffer": 0, "byteOffset": 80, "byteLength": 12}],
        "buffers": [{"byteLength": len(blob)}],
    }
    return doc, blob


def test_converter_keeps_hierarchy_transforms_and_primitives(tmp_path):
    from ruinkit.mesh_import import write_usd_from_gltf

    doc, blob = _tiny_gltf()
    src = tmp_path / "tiny.glb"
    _write_glb(src, doc, blob)
    write_usd_from_gltf(src, tmp_path / "tiny.usda")
    # the same document as .gltf JSON with a data: URI buffer gives the same meshes
    doc2 = dict(doc, buffers=[{"byteLength": len(blob),
                               "uri": "data:application/octet-stream;base64," + base64.b64encode(blob).decode()}])
    (tmp_path / "tiny.gltf").write_text(json.dumps(doc2))
    write_usd_from_gltf(tmp_path / "tiny.gltf", tmp_path / "tiny2.usda", root_name="tiny")
    a = (tmp_path / "tiny.usda").read_text()
    b = (tmp_path / "tiny2.usda").read_text().replace('"tiny.gltf"', '"tiny.glb"')
    assert a == b
    stage = Usd.Stage.Open(str(tmp_path / "tiny.usda"))
    assert stage.GetDefaultPrim().GetPath() == Sdf.Path("/tiny")
    q0 = stage.GetPrimAtPath("/tiny/Parent/Child_1/Quad_0")
    q1 = stage.GetPrimAtPath("/tiny/Parent/Child_1/Quad_1")
    assert q0.IsA(UsdGeom.Mesh) and q1.IsA(UsdGeom.Mesh)
    world = np.array(UsdGeom.Xformable(q0).ComputeLocalToWorldTransform(Usd.TimeCode.Default())).reshape(4, 4)
    assert np.allclose(np.array([1, 1, 0, 1]) @ world, [7, 2, 0, 1])  # scale 2, then translate 5
    st = np.array(UsdGeom.PrimvarsAPI(q0).GetPrimvar("st").Get())
    assert np.allclose(st[:3], [[0, 0], [1, 0], [1, 1]])  # glTF's top-left origin flipped to USD's
    assert not UsdGeom.PrimvarsAPI(q1).GetPrimvar("st")
    colours = [_surface(UsdShade.MaterialBindingAPI(q).ComputeBoundMaterial()[0]).GetInput("diffuseColor").Get()
               for q in (q0, q1)]
    assert tuple(colours[0]) == (1, 0, 0) and tuple(colours[1]) == (0, 0, 1)


@pytest.mark.parametrize("content, message", [
    (None, "no such file"),
    (b"solid cube\nendsolid\n", "not a glTF file"),
    (b"glTF\x01\x00\x00\x00\x14\x00\x00\x00\x00\x00\x00\x00JSON", "version 1"),
    (b'{"asset": {"version": "2.0"}, "nodes": []}', "no triangle meshes"),
    (b'{"asset": {"version": "2.0"}, "meshes": [{"primitives": [{"attributes": {"POSITION": 7}}]}],'
     b' "nodes": [{"mesh": 0}]}', "accessor 7 does not exist"),
    (json.dumps(dict(_tiny_gltf()[0], nodes=[{"name": "A", "children": [1]}, {"name": "B", "mesh": 0, "children": [0]}],
                     buffers=[{"byteLength": 92, "uri": "data:application/octet-stream;base64,"
                               + base64.b64encode(_tiny_gltf()[1]).decode()}])).encode(), "cyclic"),
])
def test_converter_refuses_bad_input_with_one_clear_error(tmp_path, content, message):
    from ruinkit.mesh_import import write_usd_from_gltf

    src = tmp_path / "bad.glb"
    if content is not None:
        src.write_bytes(content)
    dst = tmp_path / "out" / "bad.usda"
    with pytest.raises(RuinkitError, match=message) as err:
        write_usd_from_gltf(src, dst)
    assert "bad.glb" in str(err.value) and "\n" not in str(err.value)
    assert not dst.exists()


@needs_kenney
def test_kenney_generator_is_deterministic_and_current(tmp_path):
    gen = _load_script(KENNEY_DIR / "make_kenney.py", "make_kenney")
    gen.build_kenney(tmp_path / "a", KENNEY_SRC)
    gen.build_kenney(tmp_path / "b", KENNEY_SRC)
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert len(files) == 15  # 13 assets, the street, the colour map
    for f in files:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
        assert (tmp_path / "a" / f).read_bytes() == (KENNEY_DIR / f).read_bytes(), f"samples/kenney/{f} is stale"


def _png_bytes(tmp_path: Path) -> bytes:
    import OpenImageIO as oiio

    f = tmp_path / "swatch.png"
    out = oiio.ImageOutput.create(str(f))
    out.open(str(f), oiio.ImageSpec(4, 4, 3, oiio.UINT8))
    out.write_image(np.full((4, 4, 3), 200, np.uint8))
    out.close()
    data = f.read_bytes()
    f.unlink()
    return data


@pytest.mark.parametrize("layout", ["gltf-external-files", "glb-embedded-image"])
def test_converter_copies_textures_and_writes_relative_paths(tmp_path, layout):
    from ruinkit.mesh_import import write_usd_from_gltf

    doc, blob = _tiny_gltf()
    png = _png_bytes(tmp_path)
    doc["materials"][0]["pbrMetallicRoughness"]["baseColorTexture"] = {"index": 0}
    doc["textures"] = [{"source": 0}]
    src_dir = tmp_path / "src"
    (src_dir / "maps").mkdir(parents=True)
    if layout == "gltf-external-files":
        (src_dir / "tiny.bin").write_bytes(blob)
        (src_dir / "maps" / "paint.png").write_bytes(png)
        doc["buffers"] = [{"byteLength": len(blob), "uri": "tiny.bin"}]
        doc["images"] = [{"uri": "maps/paint.png"}]
        src = src_dir / "tiny.gltf"
        src.write_text(json.dumps(doc))
        tex_name = "paint.png"
    else:
        offset = len(blob) + (-len(blob) % 4)
        blob = blob + b"\0" * (offset - len(blob)) + png
        doc["bufferViews"].append({"buffer": 0, "byteOffset": offset, "byteLength": len(png)})
        doc["buffers"] = [{"byteLength": len(blob)}]
        doc["images"] = [{"bufferView": 3, "mimeType": "image/png", "name": "paint"}]
        src = src_dir / "tiny.glb"
        _write_glb(src, doc, blob)
        tex_name = "paint.png"
    dst = tmp_path / "out" / "assets" / "tiny.usda"
    write_usd_from_gltf(src, dst, texture_dir=tmp_path / "out" / "textures")
    assert (tmp_path / "out" / "textures" / tex_name).read_bytes() == png
    text = dst.read_text()
    assert f"@../textures/{tex_name}@" in text and str(tmp_path) not in text
    stage = Usd.Stage.Open(str(dst))
    q0 = stage.GetPrimAtPath("/tiny/Parent/Child_1/Quad_0")
    files = _texture_files(UsdShade.MaterialBindingAPI(q0).ComputeBoundMaterial()[0])
    assert [f.name for f in files] == [tex_name] and files[0].is_file()


def test_converter_refuses_missing_resources(tmp_path):
    from ruinkit.mesh_import import write_usd_from_gltf

    doc, blob = _tiny_gltf()
    doc["buffers"] = [{"byteLength": len(blob), "uri": "gone.bin"}]
    (tmp_path / "tiny.gltf").write_text(json.dumps(doc))
    with pytest.raises(RuinkitError, match="missing resource 'gone.bin'"):
        write_usd_from_gltf(tmp_path / "tiny.gltf", tmp_path / "tiny.usda")
    assert not (tmp_path / "tiny.usda").exists()


@pytest.mark.parametrize("mode, indices", [(5, [0, 1, 3, 2]), (6, [0, 1, 2, 3])])
def test_converter_reads_strips_and_fans_with_front_faces_kept(tmp_path, mode, indices):
    from ruinkit.mesh_import import read_gltf

    doc, blob = _tiny_gltf()
    blob = blob[:80] + np.array(indices, np.uint16).tobytes() + blob[88:]
    doc["accessors"][2]["count"] = 4
    doc["bufferViews"][2]["byteLength"] = 8
    doc["meshes"][0]["primitives"] = [dict(doc["meshes"][0]["primitives"][0], mode=mode)]
    src = tmp_path / "strip.glb"
    _write_glb(src, doc, blob)
    prim = read_gltf(src).nodes[1].primitives[0]
    assert len(prim.triangles) == 2
    p = prim.points[prim.triangles]
    normals = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    assert (normals[:, 2] > 0).all()  # counter-clockwise seen from +Z, like the source quad


def test_town_cameras_layer_looks_where_it_says_and_leaves_physics_out(tmp_path):
    """samples/town/cameras.py over a ruin-shaped root (processor layers, a physics layer, the
    base by a relative path), written into another folder: the cameras stand where the table
    says and look at their targets, upright; the drawn layers compose, the physics one not."""
    cams = _load_script(TOWN_DIR / "cameras.py", "town_cameras")
    ruin_dir = tmp_path / "ruin"
    (ruin_dir / "layers").mkdir(parents=True)
    extra = Sdf.Layer.CreateNew(str(ruin_dir / "layers" / "extra.usda"))
    Sdf.CreatePrimInLayer(extra, "/Town/Extra").specifier = Sdf.SpecifierDef
    extra.Save()
    phys = Sdf.Layer.CreateNew(str(ruin_dir / "layers" / "collapse.physics.usda"))
    Sdf.CreatePrimInLayer(phys, "/Town/PhysicsOnly").specifier = Sdf.SpecifierDef
    phys.Save()
    root = Sdf.Layer.CreateNew(str(ruin_dir / "town.ruin.usda"))
    root.subLayerPaths = ["layers/extra.usda", "layers/collapse.physics.usda",
                          Path(os.path.relpath(TOWN, ruin_dir)).as_posix()]
    root.defaultPrim, root.endTimeCode = "Town", 240
    root.Save()

    out = cams.write_cameras(ruin_dir / "town.ruin.usda", tmp_path / "elsewhere" / "deeper" / "cams.usda")
    stage = Usd.Stage.Open(str(out))
    assert stage.GetPrimAtPath("/Town/Extra") and stage.GetPrimAtPath("/Town/Buildings/Building_03")
    assert not stage.GetPrimAtPath("/Town/PhysicsOnly")
    assert stage.GetEndTimeCode() == 240 and stage.GetDefaultPrim().GetName() == "Town"
    assert all(not Path(p).is_absolute() for p in Sdf.Layer.FindOrOpen(str(out)).subLayerPaths)
    for name, (eye, target, focal) in cams.CAMERAS.items():
        cam = UsdGeom.Camera(stage.GetPrimAtPath(f"/Cameras/{name}"))
        assert cam.GetFocalLengthAttr().Get() == pytest.approx(focal)
        m = np.array(cam.ComputeLocalToWorldTransform(Usd.TimeCode.Default()))
        assert np.allclose(m[3, :3], eye)
        view = (np.asarray(target) - eye) / np.linalg.norm(np.asarray(target) - eye)
        assert np.allclose(-m[2, :3], view, atol=1e-9)       # looks along -Z at the target
        assert m[1, 2] > 0 and abs(m[0, 2]) < 1e-9           # upright: no roll
    street = np.array(UsdGeom.Camera(stage.GetPrimAtPath("/Cameras/Street")).ComputeLocalToWorldTransform(0))
    assert street[3, 2] == pytest.approx(1.7)                  # eye height over the town's ground (z = 0)
    # a scene whose root holds prims (the town itself) is sublayered whole
    whole = Usd.Stage.Open(str(cams.write_cameras(TOWN, tmp_path / "t" / "cams.usda")))
    assert whole.GetPrimAtPath("/Town/Sun") and whole.GetPrimAtPath("/Cameras/Facade")
