"""Sdf-level authoring of the fracture layer (call inside one ``Sdf.ChangeBlock``, no Usd calls).

What it writes is the fracture output contract of ruinkit (docs/fracture.md).
"""

from __future__ import annotations

import numpy as np
from pxr import Gf, Sdf, Vt

from ruinkit import tokens

INTERIOR_MATERIAL = "FractureInterior"

_T = Sdf.ValueTypeNames


def attr(spec: Sdf.PrimSpec, name: str, type_name, value, uniform: bool = False, interpolation: str | None = None):
    a = Sdf.AttributeSpec(spec, name, type_name,
                          Sdf.VariabilityUniform if uniform else Sdf.VariabilityVarying)
    a.default = value
    if interpolation:
        a.SetInfo("interpolation", interpolation)
    return a


def rel(spec: Sdf.PrimSpec, name: str, targets) -> Sdf.RelationshipSpec:
    r = Sdf.RelationshipSpec(spec, name, custom=False)
    r.targetPathList.explicitItems = [Sdf.Path(t) for t in targets]
    return r


def api_schemas(spec: Sdf.PrimSpec, names) -> None:
    op = Sdf.TokenListOp()
    op.prependedItems = list(names)
    spec.SetInfo("apiSchemas", op)


def define(layer: Sdf.Layer, path: str, type_name: str) -> Sdf.PrimSpec:
    spec = Sdf.CreatePrimInLayer(layer, path)
    spec.specifier = Sdf.SpecifierDef
    spec.typeName = type_name
    return spec


def interior_material(layer: Sdf.Layer, root: str, color, texture: str) -> str:
    """A concrete-like UsdPreviewSurface at ``<root>/RuinMaterials/FractureInterior``."""
    scope = f"{root}/RuinMaterials" if root else "/RuinMaterials"
    define(layer, scope, "Scope")
    mat_path = f"{scope}/{INTERIOR_MATERIAL}"
    mat = define(layer, mat_path, "Material")
    shader = define(layer, f"{mat_path}/PreviewSurface", "Shader")
    attr(shader, "info:id", _T.Token, "UsdPreviewSurface", uniform=True)
    attr(shader, "inputs:roughness", _T.Float, 0.92)
    attr(shader, "inputs:metallic", _T.Float, 0.0)
    diffuse = attr(shader, "inputs:diffuseColor", _T.Color3f, Gf.Vec3f(*[float(c) for c in color]))
    attr(shader, "outputs:surface", _T.Token, None)
    out = Sdf.AttributeSpec(mat, "outputs:surface", _T.Token)
    out.connectionPathList.explicitItems = [Sdf.Path(f"{mat_path}/PreviewSurface.outputs:surface")]
    if texture:
        reader = define(layer, f"{mat_path}/StReader", "Shader")
        attr(reader, "info:id", _T.Token, "UsdPrimvarReader_float2", uniform=True)
        attr(reader, "inputs:varname", _T.String, "st")
        attr(reader, "outputs:result", _T.Float2, None)
        tex = define(layer, f"{mat_path}/Texture", "Shader")
        attr(tex, "info:id", _T.Token, "UsdUVTexture", uniform=True)
        attr(tex, "inputs:file", _T.Asset, Sdf.AssetPath(texture))
        attr(tex, "inputs:wrapS", _T.Token, "repeat")
        attr(tex, "inputs:wrapT", _T.Token, "repeat")
        st = Sdf.AttributeSpec(tex, "inputs:st", _T.Float2)
        st.connectionPathList.explicitItems = [Sdf.Path(f"{mat_path}/StReader.outputs:result")]
        attr(tex, "outputs:rgb", _T.Float3, None)
        diffuse.connectionPathList.explicitItems = [Sdf.Path(f"{mat_path}/Texture.outputs:rgb")]
    return mat_path


def deactivate(layer: Sdf.Layer, path: str) -> None:
    spec = Sdf.CreatePrimInLayer(layer, path)
    spec.active = False


def deinstance(layer: Sdf.Layer, path: str) -> None:
    spec = Sdf.CreatePrimInLayer(layer, path)
    spec.instanceable = False


def fragments_xform(layer: Sdf.Layer, path: str, local_matrix: np.ndarray | None) -> Sdf.PrimSpec:
    spec = define(layer, path, "Xform")
    if local_matrix is not None:
        attr(spec, "xformOp:transform", _T.Matrix4d, Gf.Matrix4d(local_matrix.tolist()))
        attr(spec, "xformOpOrder", _T.TokenArray, Vt.TokenArray(["xformOp:transform"]), uniform=True)
    return spec


def fragment_mesh(layer: Sdf.Layer, path: str, frag, *, source: str, frag_id: int, volume: float,
                  anchored: bool, material: str | None, subsets: list, interior_mat: str,
                  extra_uv_name: str | None, neighbors: list, areas: list) -> None:
    """One fragment Mesh prim. ``subsets``: [(name, material path, face indices)] for exterior
    faces of per-face materials; cut faces always get the ``interior`` subset."""
    spec = define(layer, path, "Mesh")
    api_schemas(spec, ["MaterialBindingAPI", tokens.FRAGMENT_API])
    c = frag.centroid
    pts = frag.points - c
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    attr(spec, "points", _T.Point3fArray, Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(pts, np.float32)))
    attr(spec, "faceVertexCounts", _T.IntArray, Vt.IntArray.FromNumpy(np.ascontiguousarray(frag.face_counts, np.int32)))
    attr(spec, "faceVertexIndices", _T.IntArray, Vt.IntArray.FromNumpy(np.ascontiguousarray(frag.face_indices, np.int32)))
    attr(spec, "normals", _T.Normal3fArray, Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(frag.normals, np.float32)),
         interpolation="faceVarying")
    st = Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(frag.st, np.float32))
    attr(spec, "primvars:st", _T.TexCoord2fArray, st, interpolation="faceVarying")
    if extra_uv_name and extra_uv_name != "st":
        attr(spec, f"primvars:{extra_uv_name}", _T.TexCoord2fArray, st, interpolation="faceVarying")
    attr(spec, "extent", _T.Float3Array, Vt.Vec3fArray.FromNumpy(np.array([lo, hi], np.float32)))
    attr(spec, "subdivisionScheme", _T.Token, "none", uniform=True)
    attr(spec, "xformOp:translate:fracture", _T.Double3, Gf.Vec3d(*[float(x) for x in c]))
    attr(spec, "xformOpOrder", _T.TokenArray, Vt.TokenArray(["xformOp:translate:fracture"]), uniform=True)
    if material:
        rel(spec, "material:binding", [material])
    rel(spec, tokens.FRAGMENT_SOURCE, [source])
    attr(spec, tokens.FRAGMENT_ID, _T.Int, int(frag_id), uniform=True)
    attr(spec, tokens.FRAGMENT_METHOD, _T.Token, frag.method, uniform=True)
    attr(spec, tokens.FRAGMENT_VOLUME, _T.Float, float(volume), uniform=True)
    attr(spec, tokens.FRAGMENT_ANCHORED, _T.Bool, bool(anchored), uniform=True)
    rel(spec, tokens.FRAGMENT_NEIGHBORS, neighbors)
    attr(spec, tokens.FRAGMENT_CONTACT_AREAS, _T.FloatArray,
         Vt.FloatArray.FromNumpy(np.asarray(areas, np.float32)), uniform=True)
    interior = np.nonzero(frag.interior)[0]
    all_subsets = list(subsets)
    if len(interior):
        all_subsets.append(("interior", interior_mat, interior))
    if all_subsets:
        attr(spec, "subsetFamily:materialBind:familyType", _T.Token, "nonOverlapping", uniform=True)
    for name, mat, faces in all_subsets:
        sub = define(layer, f"{path}/{name}", "GeomSubset")
        api_schemas(sub, ["MaterialBindingAPI"])
        attr(sub, "elementType", _T.Token, "face", uniform=True)
        attr(sub, "familyName", _T.Token, "materialBind", uniform=True)
        attr(sub, "indices", _T.IntArray, Vt.IntArray.FromNumpy(np.ascontiguousarray(faces, np.int32)))
        if mat:
            rel(sub, "material:binding", [mat])


class FragmentWriter:
    """Writes many fragment prims fast: a template prim per (method, has cut faces) is built once
    in a scratch layer with :func:`fragment_mesh`, copied with ``Sdf.CopySpec`` and then only the
    per-fragment values are set. Fragments with per-face source materials take the plain path."""

    _VALUES = ("points", "faceVertexCounts", "faceVertexIndices", "normals", "primvars:st", "extent",
               "xformOp:translate:fracture", tokens.FRAGMENT_ID, tokens.FRAGMENT_VOLUME,
               tokens.FRAGMENT_ANCHORED, tokens.FRAGMENT_CONTACT_AREAS)

    def __init__(self, layer: Sdf.Layer, *, source: str, material: str | None, interior_mat: str,
                 extra_uv_name: str | None, path_cache: dict | None = None):
        self.layer = layer
        # neighbour targets repeat across fragments (and parts): parse each path string once
        self.paths = {} if path_cache is None else path_cache
        self.common = dict(source=source, material=material, interior_mat=interior_mat,
                           extra_uv_name=extra_uv_name)
        self.scratch = Sdf.Layer.CreateAnonymous("fracture-templates.usda")
        self.templates: dict = {}

    def _template(self, frag, has_interior: bool) -> Sdf.Path:
        key = (frag.method, has_interior)
        path = self.templates.get(key)
        if path is None:
            path = Sdf.Path(f"/T_{frag.method}_{int(has_interior)}")
            fragment_mesh(self.scratch, str(path), frag, frag_id=0, volume=0.0, anchored=False,
                          subsets=[], neighbors=[], areas=[], **self.common)
            if not has_interior and self.scratch.GetPrimAtPath(path.AppendChild("interior")):
                raise AssertionError("template without cut faces has an interior subset")
            self.templates[key] = path
        return path

    def _path(self, text: str) -> Sdf.Path:
        p = self.paths.get(text)
        if p is None:
            p = self.paths[text] = Sdf.Path(text)
        return p

    def prepare(self, frags: list) -> None:
        """Convert the arrays of all ``frags`` (one part) for :meth:`write` in a few large numpy
        passes instead of a handful of small conversions per fragment (same values)."""
        self._pre = {}
        if not frags or any(len(f.points) == 0 or len(f.face_counts) == 0 for f in frags):
            return
        def cut(arrays, dtype):
            sizes = np.array([len(a) for a in arrays])
            flat = np.ascontiguousarray(np.concatenate(arrays), dtype)
            ends = np.cumsum(sizes).tolist()
            return flat, [0] + ends[:-1], ends, sizes
        P, ps, pe, pn = cut([f.points for f in frags], np.float64)
        C = np.array([f.centroid for f in frags], np.float64)
        rel = P - np.repeat(C, pn, axis=0)
        lo = np.minimum.reduceat(rel, ps, axis=0)
        hi = np.maximum.reduceat(rel, ps, axis=0)
        ext = np.ascontiguousarray(np.stack([lo, hi], axis=1), np.float32)
        rel32 = rel.astype(np.float32)
        fc, fs, fe, _ = cut([f.face_counts for f in frags], np.int32)
        fi, is_, ie, _ = cut([f.face_indices for f in frags], np.int32)
        nr, ns, ne, _ = cut([f.normals for f in frags], np.float32)
        st, ss, se, _ = cut([f.st for f in frags], np.float32)
        V3, V2, VI = Vt.Vec3fArray.FromNumpy, Vt.Vec2fArray.FromNumpy, Vt.IntArray.FromNumpy
        for k, f in enumerate(frags):
            self._pre[id(f)] = (V3(rel32[ps[k]:pe[k]]), V3(ext[k]), VI(fc[fs[k]:fe[k]]), VI(fi[is_[k]:ie[k]]),
                                V3(nr[ns[k]:ne[k]]), V2(st[ss[k]:se[k]]))

    def write(self, path: str, frag, *, frag_id: int, volume: float, anchored: bool, subsets: list,
              neighbors: list, areas: list) -> None:
        if subsets:
            fragment_mesh(self.layer, path, frag, frag_id=frag_id, volume=volume, anchored=anchored,
                          subsets=subsets, neighbors=neighbors, areas=areas, **self.common)
            return
        interior = np.nonzero(frag.interior)[0]
        tmpl = self._template(frag, len(interior) > 0)
        P = Sdf.Path(path)
        # the spec made first, then filled: CopySpec into a missing spec gives usdc files whose
        # bytes differ from run to run
        Sdf.CreatePrimInLayer(self.layer, P)
        Sdf.CopySpec(self.scratch, tmpl, self.layer, P)
        c = frag.centroid
        pre = getattr(self, "_pre", {}).get(id(frag))
        if pre is None:
            pts = frag.points - c
            lo, hi = pts.min(axis=0), pts.max(axis=0)
            pre = (Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(pts, np.float32)),
                   Vt.Vec3fArray.FromNumpy(np.array([lo, hi], np.float32)),
                   Vt.IntArray.FromNumpy(np.ascontiguousarray(frag.face_counts, np.int32)),
                   Vt.IntArray.FromNumpy(np.ascontiguousarray(frag.face_indices, np.int32)),
                   Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(frag.normals, np.float32)),
                   Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(frag.st, np.float32)))
        pts, ext, counts, idx, nrm, st = pre
        values = (
            pts, counts, idx, nrm, st, ext,
            Gf.Vec3d(float(c[0]), float(c[1]), float(c[2])),
            int(frag_id), float(volume), bool(anchored),
            Vt.FloatArray.FromNumpy(np.asarray(areas, np.float32)),
        )
        get = self.layer.GetAttributeAtPath
        for name, value in zip(self._VALUES, values):
            get(P.AppendProperty(name)).default = value
        uv = self.common["extra_uv_name"]
        if uv and uv != "st":
            get(P.AppendProperty(f"primvars:{uv}")).default = st
        self.layer.GetRelationshipAtPath(P.AppendProperty(tokens.FRAGMENT_NEIGHBORS)).targetPathList.explicitItems = \
            [self._path(t) for t in neighbors]
        if len(interior):
            get(P.AppendChild("interior").AppendProperty("indices")).default = \
                Vt.IntArray.FromNumpy(np.ascontiguousarray(interior, np.int32))
