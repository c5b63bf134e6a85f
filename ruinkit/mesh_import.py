"""glTF 2.0 (.glb / .gltf) to USD, so that real third-party assets can be ruined.

One USD ``Mesh`` per glTF primitive, under one ``Xform`` per glTF node (names kept, made
valid USD identifiers), local transforms kept, up axis and units as in the source (glTF is
Y up, metres). Positions are welded (within 1e-5 of the size), so the hard edges a game
asset splits for flat shading stay topologically closed (fracture can tell closed pieces);
the per-corner ``normals`` and ``primvars:st`` are written faceVarying, which keeps the
source's shading and UVs exactly. Each glTF material becomes a ``UsdPreviewSurface`` under
``/<root>/Looks`` with its base-colour texture (copied beside the output, relative path).

    >>> from ruinkit.mesh_import import write_usd_from_gltf   # doctest: +SKIP
    >>> write_usd_from_gltf("building.glb", "assets/building.usda")  # doctest: +SKIP

Not handled (documented limits): skins, morph targets, animations, cameras, lights, sparse
accessors (refused), point and line primitives (skipped), textures other than base colour,
``KHR_texture_transform`` offsets (refused when they are not identity).
"""

from __future__ import annotations

import base64
import json
import os
import re
import struct
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, Vt

from ruinkit.errors import RuinkitError

_COMPONENT = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32,
              5126: np.float32}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_GLB_MAGIC = b"glTF"


# ---------------------------------------------------------------------------------------------
# Reading glTF into plain arrays
# ---------------------------------------------------------------------------------------------


@dataclass
class GltfPrimitive:
    """One triangle primitive.

    points : (n, 3) float32, welded positions
    triangles : (t, 3) int32, indices into points, counter-clockwise front faces
    normals : (t * 3, 3) float32 or None, per face corner
    st : (t * 3, 2) float32 or None, per face corner, origin bottom-left (USD convention)
    """

    name: str
    points: np.ndarray
    triangles: np.ndarray
    normals: np.ndarray | None
    st: np.ndarray | None
    material: int | None


@dataclass
class GltfNode:
    name: str
    matrix: np.ndarray  # (4, 4) float64, column-vector convention as in glTF
    primitives: list[GltfPrimitive] = field(default_factory=list)
    children: list[int] = field(default_factory=list)


@dataclass
class GltfMaterial:
    name: str
    base_color: tuple  # RGBA factor
    texture: str | None  # key into GltfDocument.images
    metallic: float
    roughness: float
    double_sided: bool
    alpha_mode: str
    alpha_cutoff: float


@dataclass
class GltfDocument:
    """A glTF scene as arrays: nodes (with their primitives), root node ids, materials, images."""

    path: Path
    nodes: list[GltfNode]
    roots: list[int]
    materials: list[GltfMaterial]
    images: dict  # image index -> (file name, bytes)


def _fail(path, why) -> RuinkitError:
    return RuinkitError(f"{path}: {why}")


def _load_json_and_bin(path: Path):
    if not path.is_file():
        raise _fail(path, "no such file")
    data = path.read_bytes()
    if data[:4] == _GLB_MAGIC:
        if len(data) < 20:
            raise _fail(path, "truncated glTF binary")
        _, version, length = struct.unpack_from("<4sII", data, 0)
        if version != 2:
            raise _fail(path, f"glTF version {version} is not supported (need 2)")
        chunks, off = [], 12
        while off + 8 <= min(length, len(data)):
            clen, ctype = struct.unpack_from("<I4s", data, off)
            chunks.append((ctype, data[off + 8: off + 8 + clen]))
            off += 8 + clen
        js = next((c for t, c in chunks if t == b"JSON"), None)
        binary = next((c for t, c in chunks if t == b"BIN\x00"), None)
        if js is None:
            raise _fail(path, "glTF binary without a JSON chunk")
        text = js
    else:
        text, binary = data, None
    try:
        doc = json.loads(text)
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise _fail(path, "not a glTF file (neither a .glb binary nor glTF JSON)") from None
    if not isinstance(doc, dict) or "asset" not in doc:
        raise _fail(path, "not a glTF file (no 'asset' entry)")
    version = str(doc["asset"].get("version", ""))
    if not version.startswith("2"):
        raise _fail(path, f"glTF version {version or '?'} is not supported (need 2.x)")
    return doc, binary


def _uri_bytes(path: Path, uri: str) -> bytes:
    if uri.startswith("data:"):
        try:
            return base64.b64decode(uri.split(",", 1)[1])
        except (IndexError, ValueError):
            raise _fail(path, "bad data: URI") from None
    from urllib.parse import unquote

    f = path.parent / unquote(uri)
    if not f.is_file():
        raise _fail(path, f"missing resource {uri!r} (looked for {f.name} beside the file)")
    return f.read_bytes()


def _accessor(path, doc, buffers, index) -> np.ndarray:
    try:
        acc = doc["accessors"][index]
    except (KeyError, IndexError, TypeError):
        raise _fail(path, f"accessor {index} does not exist") from None
    if "sparse" in acc:
        raise _fail(path, f"accessor {index} is sparse, which is not supported")
    dtype = np.dtype(_COMPONENT[acc["componentType"]]).newbyteorder("<")
    ncomp, count = _NCOMP[acc["type"]], int(acc["count"])
    if "bufferView" not in acc:
        return np.zeros((count, ncomp), dtype)
    view = doc["bufferViews"][acc["bufferView"]]
    buf = buffers[view["buffer"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    stride = view.get("byteStride", 0)
    item = dtype.itemsize * ncomp
    if stride and stride != item:
        raw = np.frombuffer(buf, np.uint8, count=stride * (count - 1) + item, offset=start)
        rows = np.lib.stride_tricks.as_strided(raw, shape=(count, item), strides=(stride, 1))
        arr = np.ascontiguousarray(rows).view(dtype).reshape(count, ncomp)
    else:
        end = start + item * count
        if end > len(buf):
            raise _fail(path, f"accessor {index} runs past the end of its buffer")
        arr = np.frombuffer(buf, dtype, count=count * ncomp, offset=start).reshape(count, ncomp)
    if acc.get("normalized") and dtype.kind in "iu":
        arr = np.maximum(arr.astype(np.float32) / np.iinfo(dtype).max, -1.0)
    return arr


def _triangles(mode: int, idx: np.ndarray) -> np.ndarray | None:
    if mode == 4:
        return idx[: len(idx) // 3 * 3].reshape(-1, 3)
    if mode == 5:  # strip: alternate winding
        t = [(idx[i], idx[i + 1], idx[i + 2]) if i % 2 == 0 else (idx[i + 1], idx[i], idx[i + 2])
             for i in range(len(idx) - 2)]
        return np.array(t, dtype=idx.dtype).reshape(-1, 3)
    if mode == 6:  # fan
        return np.stack([np.full(len(idx) - 2, idx[0]), idx[1:-1], idx[2:]], axis=1)
    return None  # points and lines


def weld(points: np.ndarray, triangles: np.ndarray, rel_tol: float = 1e-5):
    """Merge points closer than ``rel_tol`` times the bounding-box diagonal.

    points : (n, 3) float32
    triangles : (t, 3) int
    Returns (welded points (m, 3) float32 in first-use order, triangles (k, 3) int32 into
    them, keep (t,) bool: the source triangles that did not collapse). Game assets split
    vertices along every hard edge and UV seam, and carry near-duplicates from export
    rounding; welding makes each closed piece topologically closed again.
    """
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float32)
    n = len(pts)
    diag = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0))) if n else 0.0
    parent = np.arange(n)
    if n and diag > 0:
        pairs = cKDTree(pts.astype(np.float64)).query_pairs(rel_tol * diag, output_type="ndarray")
        for a, b in pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))] if len(pairs) else ():
            ra, rb = a, b
            while parent[ra] != ra:
                ra = parent[ra]
            while parent[rb] != rb:
                rb = parent[rb]
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
        for i in range(n):  # flatten
            r = i
            while parent[r] != r:
                r = parent[r]
            parent[i] = r
    rep = parent[np.asarray(triangles, dtype=np.int64)]
    keep = (rep[:, 0] != rep[:, 1]) & (rep[:, 1] != rep[:, 2]) & (rep[:, 0] != rep[:, 2])
    rep = rep[keep]
    used, first_pos = np.unique(rep.reshape(-1), return_index=True)
    order = used[np.argsort(first_pos, kind="stable")]  # points in order of first use
    remap = np.full(n, -1, dtype=np.int64)
    remap[order] = np.arange(len(order))
    return pts[order], remap[rep].astype(np.int32), keep


def _node_matrix(node) -> np.ndarray:
    if "matrix" in node:
        return np.array(node["matrix"], dtype=np.float64).reshape(4, 4).T
    t = np.array(node.get("translation", (0, 0, 0)), dtype=np.float64)
    x, y, z, w = node.get("rotation", (0, 0, 0, 1))
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    s = np.array(node.get("scale", (1, 1, 1)), dtype=np.float64)
    m = np.eye(4)
    m[:3, :3] = r * s[None, :]
    m[:3, 3] = t
    return m


def read_gltf(path) -> GltfDocument:
    """Read a .glb or .gltf file into arrays; raises RuinkitError on anything it cannot read."""
    path = Path(path)
    doc, binary = _load_json_and_bin(path)
    try:
        return _read_document(path, doc, binary)
    except RuinkitError:
        raise
    except (KeyError, IndexError, TypeError, ValueError) as exc:
        raise _fail(path, f"malformed glTF ({type(exc).__name__}: {exc})") from None


def _read_document(path: Path, doc: dict, binary: bytes | None) -> GltfDocument:
    buffers = []
    for i, b in enumerate(doc.get("buffers", [])):
        if "uri" in b:
            buffers.append(_uri_bytes(path, b["uri"]))
        elif binary is not None:
            buffers.append(binary)
        else:
            raise _fail(path, f"buffer {i} has no data")
    images = {}
    for i, im in enumerate(doc.get("images", [])):
        if "uri" in im and not im["uri"].startswith("data:"):
            name = Path(im["uri"]).name
            images[i] = (name, _uri_bytes(path, im["uri"]))
        else:
            mime = im.get("mimeType", "image/png")
            ext = ".jpg" if "jpeg" in mime else ".png"
            name = _identifier(im.get("name") or f"{path.stem}_image{i}") + ext
            if "uri" in im:
                images[i] = (name, _uri_bytes(path, im["uri"]))
            else:
                view = doc["bufferViews"][im["bufferView"]]
                start = view.get("byteOffset", 0)
                images[i] = (name, bytes(buffers[view["buffer"]][start:start + view["byteLength"]]))
    materials = []
    for i, m in enumerate(doc.get("materials", [])):
        pbr = m.get("pbrMetallicRoughness", {})
        tex = None
        if "baseColorTexture" in pbr:
            tinfo = pbr["baseColorTexture"]
            xf = tinfo.get("extensions", {}).get("KHR_texture_transform", {})
            if any(k in xf for k in ("offset", "rotation", "scale")) and (
                    xf.get("offset", [0, 0]) != [0, 0] or xf.get("rotation", 0) != 0
                    or xf.get("scale", [1, 1]) != [1, 1]):
                raise _fail(path, f"material {m.get('name', i)!r} uses a KHR_texture_transform, which is not supported")
            if tinfo.get("texCoord", xf.get("texCoord", 0)) != 0:
                raise _fail(path, f"material {m.get('name', i)!r} uses TEXCOORD_1, which is not supported")
            src = doc["textures"][tinfo["index"]].get("source")
            tex = src if src in images else None
        materials.append(GltfMaterial(
            name=m.get("name") or f"material{i}",
            base_color=tuple(float(c) for c in pbr.get("baseColorFactor", (1, 1, 1, 1))),
            texture=tex,
            metallic=float(pbr.get("metallicFactor", 1.0)),
            roughness=float(pbr.get("roughnessFactor", 1.0)),
            double_sided=bool(m.get("doubleSided", False)),
            alpha_mode=m.get("alphaMode", "OPAQUE"),
            alpha_cutoff=float(m.get("alphaCutoff", 0.5)),
        ))
    meshes = []
    for mi, mesh in enumerate(doc.get("meshes", [])):
        prims = []
        base = mesh.get("name") or f"mesh{mi}"
        for pi, prim in enumerate(mesh.get("primitives", [])):
            attrs = prim["attributes"]
            if "POSITION" not in attrs:
                continue
            pos = _accessor(path, doc, buffers, attrs["POSITION"]).astype(np.float32) + np.float32(0)  # no -0
            if "indices" in prim:
                idx = _accessor(path, doc, buffers, prim["indices"]).reshape(-1).astype(np.int64)
            else:
                idx = np.arange(len(pos), dtype=np.int64)
            tris = _triangles(prim.get("mode", 4), idx)
            if tris is None or not len(tris):
                continue
            if tris.min() < 0 or tris.max() >= len(pos):
                raise _fail(path, f"mesh {base!r} primitive {pi} has indices out of range")
            corners = tris.reshape(-1)
            normals = st = None
            if "NORMAL" in attrs:
                normals = _accessor(path, doc, buffers, attrs["NORMAL"]).astype(np.float32)[corners]
            if "TEXCOORD_0" in attrs:
                uv = _accessor(path, doc, buffers, attrs["TEXCOORD_0"]).astype(np.float32)[corners]
                st = np.stack([uv[:, 0], 1.0 - uv[:, 1]], axis=1).astype(np.float32)
            points, tri, keep = weld(pos, tris)
            if not keep.all():
                corner_keep = np.repeat(keep, 3)
                normals = None if normals is None else normals[corner_keep]
                st = None if st is None else st[corner_keep]
            if not len(tri):
                continue
            name = base if len(mesh["primitives"]) == 1 else f"{base}_{pi}"
            prims.append(GltfPrimitive(name, points, tri, normals, st, prim.get("material")))
        meshes.append(prims)
    nodes = []
    for ni, n in enumerate(doc.get("nodes", [])):
        node = GltfNode(n.get("name") or f"node{ni}", _node_matrix(n), children=list(n.get("children", [])))
        if "mesh" in n:
            node.primitives = meshes[n["mesh"]]
        nodes.append(node)
    scenes = doc.get("scenes", [])
    if scenes:
        roots = list(scenes[doc.get("scene", 0)].get("nodes", []))
    else:
        children = {c for n in nodes for c in n.children}
        roots = [i for i in range(len(nodes)) if i not in children]
    if not any(nodes[i].primitives for i in _walk(nodes, roots)):
        raise _fail(path, "the glTF scene has no triangle meshes")
    return GltfDocument(path, nodes, roots, materials, images)


def _walk(nodes, roots):
    stack, seen = list(reversed(roots)), set()
    while stack:
        i = stack.pop()
        if i in seen:
            continue
        seen.add(i)
        yield i
        stack.extend(reversed(nodes[i].children))


# ---------------------------------------------------------------------------------------------
# Writing USD
# ---------------------------------------------------------------------------------------------


def _write_asset(dst: Path, src: Path, root_name: str | None, kind: str | None, scale: float,
                 fill) -> Sdf.Layer:
    """Write an imported asset atomically: a new stage (Y up, metres, one root prim, the
    default prim with ``kind``, where it came from in customLayerData) filled by
    ``fill(stage, root_path)``, saved under a temporary name and renamed to ``dst``."""
    fd, tmp = tempfile.mkstemp(suffix=dst.suffix or ".usda", dir=dst.parent)
    os.close(fd)
    try:
        os.unlink(tmp)
        stage = Usd.Stage.CreateNew(tmp)
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
        root = "/" + _identifier(root_name or src.stem)
        rp = UsdGeom.Xform.Define(stage, root).GetPrim()
        if kind:
            Usd.ModelAPI(rp).SetKind(kind)
        stage.SetDefaultPrim(rp)
        # not under "ruinkit": that key marks processor layers (ruinkit.layers)
        stage.GetRootLayer().customLayerData = {
            "importedFrom": {"file": src.name, "converter": "ruinkit.mesh_import", "scale": float(scale)}}
        fill(stage, root)
        stage.GetRootLayer().Save()
        del stage
        os.replace(tmp, dst)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    layer = Sdf.Layer.Find(str(dst))
    if layer:
        layer.Reload()
    return layer or Sdf.Layer.FindOrOpen(str(dst))


def _identifier(name: str) -> str:
    s = re.sub(r"[^A-Za-z0-9_]", "_", name) or "_"
    return "_" + s if s[0].isdigit() else s


def _unique(name: str, taken: set) -> str:
    out, k = name, 1
    while out in taken:
        out = f"{name}_{k}"
        k += 1
    taken.add(out)
    return out


def write_usd_from_gltf(src, dst, *, texture_dir=None, root_name=None, kind="component",
                        scale: float = 1.0):
    """Convert ``src`` (.glb/.gltf) into a USD file ``dst``; returns the written ``Sdf.Layer``.

    texture_dir : folder the textures are copied into (default ``<dst folder>/textures``);
        the layer refers to them by a path relative to ``dst``.
    root_name : name of the default prim (default: the file name, as a USD identifier).
    kind : model kind of the default prim.
    scale : factor applied to the points (and node translations), e.g. to bring tile-sized
        game assets to metres; the stage keeps ``metersPerUnit = 1``.
    """
    src, dst = Path(src), Path(dst)
    gl = read_gltf(src)
    if not np.isfinite(scale) or scale <= 0:
        raise RuinkitError(f"scale must be a positive number, got {scale!r}")
    tex_dir = Path(texture_dir) if texture_dir is not None else dst.parent / "textures"
    dst.parent.mkdir(parents=True, exist_ok=True)
    tex_paths = {}
    for i, (name, data) in sorted(gl.images.items()):
        tex_dir.mkdir(parents=True, exist_ok=True)
        f = tex_dir / name
        if not f.exists() or f.read_bytes() != data:
            f.write_bytes(data)
        rel = os.path.relpath(f, dst.parent).replace(os.sep, "/")
        tex_paths[i] = rel if rel.startswith(".") else "./" + rel

    def fill(stage, root):
        mat_paths = _write_materials(stage, root, gl, tex_paths)
        taken = {"Looks"}
        for r in gl.roots:
            _write_node(stage, root, gl, r, taken, mat_paths, scale)

    return _write_asset(dst, src, root_name, kind, scale, fill)


def _write_materials(stage, root, gl, tex_paths):
    out = {}
    if not gl.materials:
        return out
    taken = set()
    stage.DefinePrim(f"{root}/Looks", "Scope")
    for i, m in enumerate(gl.materials):
        path = f"{root}/Looks/{_unique(_identifier(m.name), taken)}"
        mat = UsdShade.Material.Define(stage, path)
        surf = UsdShade.Shader.Define(stage, f"{path}/Surface")
        surf.CreateIdAttr("UsdPreviewSurface")
        surf.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(m.metallic)
        surf.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(m.roughness)
        rgba = m.base_color
        if m.texture is not None and m.texture in tex_paths:
            reader = UsdShade.Shader.Define(stage, f"{path}/StReader")
            reader.CreateIdAttr("UsdPrimvarReader_float2")
            reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
            tex = UsdShade.Shader.Define(stage, f"{path}/BaseColor")
            tex.CreateIdAttr("UsdUVTexture")
            tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(tex_paths[m.texture]))
            tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(
                reader.CreateOutput("result", Sdf.ValueTypeNames.Float2))
            tex.CreateInput("wrapS", Sdf.ValueTypeNames.Token).Set("repeat")
            tex.CreateInput("wrapT", Sdf.ValueTypeNames.Token).Set("repeat")
            tex.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("sRGB")
            if tuple(rgba) != (1.0, 1.0, 1.0, 1.0):
                tex.CreateInput("scale", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(*rgba))
            surf.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(
                tex.CreateOutput("rgb", Sdf.ValueTypeNames.Float3))
            if m.alpha_mode in ("BLEND", "MASK"):
                surf.CreateInput("opacity", Sdf.ValueTypeNames.Float).ConnectToSource(
                    tex.CreateOutput("a", Sdf.ValueTypeNames.Float))
        else:
            surf.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*rgba[:3]))
            if m.alpha_mode in ("BLEND", "MASK"):
                surf.CreateInput("opacity", Sdf.ValueTypeNames.Float).Set(rgba[3])
        if m.alpha_mode == "MASK":
            surf.CreateInput("opacityThreshold", Sdf.ValueTypeNames.Float).Set(m.alpha_cutoff)
        mat.CreateSurfaceOutput().ConnectToSource(surf.ConnectableAPI(), "surface")
        out[i] = mat
    return out


def _write_node(stage, parent, gl, index, taken, mat_paths, scale, depth=0):
    if depth > 256 or not 0 <= index < len(gl.nodes):
        raise RuinkitError(f"{gl.path}: node hierarchy is cyclic or refers to a missing node ({index})")
    node = gl.nodes[index]
    m = node.matrix.copy()
    m[:3, 3] *= scale
    leaf = len(node.primitives) == 1 and not node.children
    name = _unique(_identifier(node.name), taken)
    path = f"{parent}/{name}"
    if leaf:
        prim = _write_mesh(stage, path, node.primitives[0], gl, mat_paths, scale)
    else:
        prim = UsdGeom.Xform.Define(stage, path)
    if not np.allclose(m, np.eye(4)):
        prim.AddTransformOp().Set(Gf.Matrix4d(*m.T.reshape(-1).tolist()))
    if not leaf:
        child_names: set = set()
        for p in node.primitives:
            _write_mesh(stage, f"{path}/{_unique(_identifier(p.name), child_names)}", p, gl, mat_paths, scale)
        for c in node.children:
            _write_node(stage, path, gl, c, child_names, mat_paths, scale, depth + 1)


def _write_mesh(stage, path, p: GltfPrimitive, gl, mat_paths, scale):
    mesh = UsdGeom.Mesh.Define(stage, path)
    pts = (p.points.astype(np.float64) * scale).astype(np.float32)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(pts))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(p.triangles), 3, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(p.triangles.reshape(-1).astype(np.int32)))
    mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([pts.min(axis=0), pts.max(axis=0)])))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    if p.normals is not None:
        n = p.normals / np.maximum(np.linalg.norm(p.normals, axis=1, keepdims=True), 1e-12)
        mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(n.astype(np.float32)))
        mesh.SetNormalsInterpolation(UsdGeom.Tokens.faceVarying)
    if p.st is not None:
        pv = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                                     UsdGeom.Tokens.faceVarying)
        pv.Set(Vt.Vec2fArray.FromNumpy(p.st))
    mat = mat_paths.get(p.material)
    if mat is not None:
        if gl.materials[p.material].double_sided:
            mesh.CreateDoubleSidedAttr(True)
        UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim())
        UsdShade.MaterialBindingAPI(mesh.GetPrim()).Bind(mat)
    return mesh


# ---------------------------------------------------------------------------------------------
# Wavefront OBJ + MTL
# ---------------------------------------------------------------------------------------------


@dataclass
class ObjMaterial:
    name: str
    diffuse: tuple  # Kd
    opacity: float  # d, or 1 - Tr


def _read_mtl(path: Path) -> dict:
    out, cur = {}, None
    if not path.is_file():
        return out
    for line in path.read_text(errors="replace").splitlines():
        parts = line.split()
        if not parts:
            continue
        key, args = parts[0], parts[1:]
        if key == "newmtl" and args:
            cur = ObjMaterial(" ".join(args), (0.8, 0.8, 0.8), 1.0)
            out[cur.name] = cur
        elif cur is None:
            continue
        elif key == "Kd" and len(args) >= 3:
            cur.diffuse = tuple(float(a) for a in args[:3])
        elif key == "d" and args:
            cur.opacity = float(args[0])
        elif key == "Tr" and args:
            cur.opacity = 1.0 - float(args[0])
    return out


def read_obj(path):
    """Read an OBJ file: returns (materials {name: ObjMaterial}, objects [(name, [(material,
    points (n, 3) float32, counts (f,) int32, indices (k,) int32, normals (k, 3) or None,
    st (k, 2) or None)])]) with one mesh per material run of each ``o``/``g`` object, its
    points re-indexed to the ones it uses. Polygons are kept as they are (no triangulation)."""
    path = Path(path)
    if not path.is_file():
        raise _fail(path, "no such file")
    v, vt, vn = [], [], []
    objects: list = []  # [name, {material: [faces]}]
    mtllib: dict = {}
    cur_obj, cur_mat = None, None
    for ln, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        if not line or line[0] == "#":
            continue
        parts = line.split()
        if not parts:
            continue
        key = parts[0]
        try:
            if key == "v":
                v.append((float(parts[1]), float(parts[2]), float(parts[3])))
            elif key == "vt":
                vt.append((float(parts[1]), float(parts[2]) if len(parts) > 2 else 0.0))
            elif key == "vn":
                vn.append((float(parts[1]), float(parts[2]), float(parts[3])))
            elif key == "f":
                if cur_obj is None:
                    cur_obj = [path.stem, {}]
                    objects.append(cur_obj)
                face = []
                for c in parts[1:]:
                    ids = c.split("/")
                    face.append(tuple(int(i) if i else 0 for i in (ids + ["", ""])[:3]))
                if len(face) >= 3:
                    cur_obj[1].setdefault(cur_mat, []).append(face)
            elif key in ("o", "g") and len(parts) > 1:
                if key == "g" and cur_obj is not None and not any(cur_obj[1].values()):
                    cur_obj[0] = " ".join(parts[1:])
                else:
                    cur_obj = [" ".join(parts[1:]), {}]
                    objects.append(cur_obj)
            elif key == "usemtl":
                cur_mat = " ".join(parts[1:]) or None
            elif key == "mtllib":
                mtllib.update(_read_mtl(path.parent / " ".join(parts[1:])))
        except (ValueError, IndexError):
            raise _fail(path, f"line {ln}: cannot read {line.strip()[:60]!r}") from None
    V, VT, VN = (np.asarray(a, dtype=np.float64).reshape(-1, k) for a, k in ((v, 3), (vt, 2), (vn, 3)))

    def fix(i, n):  # 1-based, negative from the end
        return np.where(i > 0, i - 1, n + i)

    out = []
    for name, by_mat in objects:
        meshes = []
        for mat, faces in by_mat.items():
            if not faces:
                continue
            counts = np.array([len(f) for f in faces], dtype=np.int32)
            corners = np.array([c for f in faces for c in f], dtype=np.int64)
            vi = fix(corners[:, 0], len(V))
            if vi.min() < 0 or vi.max() >= len(V):
                raise _fail(path, f"object {name!r}: a face refers to a missing vertex")
            used, idx = np.unique(vi, return_inverse=True)
            normals = st = None
            if len(VN) and (corners[:, 2] != 0).all():
                ni = fix(corners[:, 2], len(VN))
                if ni.min() >= 0 and ni.max() < len(VN):
                    normals = VN[ni].astype(np.float32)
            if len(VT) and (corners[:, 1] != 0).all():
                ti = fix(corners[:, 1], len(VT))
                if ti.min() >= 0 and ti.max() < len(VT):
                    st = VT[ti].astype(np.float32)
            meshes.append((mat, V[used].astype(np.float32), counts, idx.astype(np.int32), normals, st))
        if meshes:
            out.append((name, meshes))
    if not out:
        raise _fail(path, "the OBJ file has no faces")
    return mtllib, out


def write_usd_from_obj(src, dst, *, root_name=None, kind="component", scale: float = 1.0):
    """Convert ``src`` (.obj, with its .mtl) into a USD file ``dst``; returns the ``Sdf.Layer``.

    Like a DCC import: one ``Xform`` per OBJ object, one ``Mesh`` per material in it (named after
    the material), the material's ``Kd`` as a ``UsdPreviewSurface`` diffuse colour under
    ``/<root>/Looks``. Y up, metres (OBJ has no units), points times ``scale``. Opacity is
    written only where ``d`` is strictly between 0 and 1: exporters (Blender among them) write
    ``d 0`` for opaque materials that carry an unused transparency setting.
    """
    src, dst = Path(src), Path(dst)
    if not np.isfinite(scale) or scale <= 0:
        raise RuinkitError(f"scale must be a positive number, got {scale!r}")
    materials, objects = read_obj(src)
    dst.parent.mkdir(parents=True, exist_ok=True)
    def fill(stage, root):
        used = sorted({m for _, meshes in objects for m, *_ in meshes if m is not None})
        mat_paths, taken = {}, set()
        if used:
            stage.DefinePrim(f"{root}/Looks", "Scope")
        for name in used:
            m = materials.get(name) or ObjMaterial(name, (0.8, 0.8, 0.8), 1.0)
            path = f"{root}/Looks/{_unique(_identifier(name), taken)}"
            mat = UsdShade.Material.Define(stage, path)
            surf = UsdShade.Shader.Define(stage, f"{path}/Surface")
            surf.CreateIdAttr("UsdPreviewSurface")
            surf.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*m.diffuse))
            if 0.0 < m.opacity < 1.0:
                surf.CreateInput("opacity", Sdf.ValueTypeNames.Float).Set(float(m.opacity))
            mat.CreateSurfaceOutput().ConnectToSource(surf.ConnectableAPI(), "surface")
            mat_paths[name] = mat
        obj_names = {"Looks"}
        for name, meshes in objects:
            xf = f"{root}/{_unique(_identifier(name), obj_names)}"
            UsdGeom.Xform.Define(stage, xf)
            mesh_names: set = set()
            for mat, pts, counts, idx, normals, st in meshes:
                mesh = UsdGeom.Mesh.Define(stage, f"{xf}/{_unique(_identifier(mat or 'mesh'), mesh_names)}")
                p = (pts.astype(np.float64) * scale).astype(np.float32)
                mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(p))
                mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(counts))
                mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(idx))
                mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([p.min(axis=0), p.max(axis=0)])))
                mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
                if normals is not None:
                    n = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
                    mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(n.astype(np.float32)))
                    mesh.SetNormalsInterpolation(UsdGeom.Tokens.faceVarying)
                if st is not None:
                    UsdGeom.PrimvarsAPI(mesh).CreatePrimvar(
                        "st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying).Set(
                        Vt.Vec2fArray.FromNumpy(st))
                if mat in mat_paths:
                    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim())
                    UsdShade.MaterialBindingAPI(mesh.GetPrim()).Bind(mat_paths[mat])

    return _write_asset(dst, src, root_name, kind, scale, fill)
