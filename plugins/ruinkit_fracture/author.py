"""Sdf-level authoring of the fracture layer (call inside one ``Sdf.ChangeBlock``, no Usd calls).

What it writes is the fracture output contract of ruinkit (docs/fracture.md).
"""

from __future__ import annotations

import numpy as np
from pxr import Gf, Sdf, Vt

from ruinkit import tokens

_T = Sdf.ValueTypeNames


def attr(spec: Sdf.PrimSpec, name: str, type_name, value, uniform: bool = False, interpolation: str | None = None):
    a = Sdf.AttributeSpec(spec, name, type_name,
                          Sdf.VariabilityUniform if uniform else Sdf.VariabilityVarying)
    a.default = value
    if interpolation:
        a.SetInfo("interpolation", interpolation)
    return a


def define(layer: Sdf.Layer, path: str, type_name: str) -> Sdf.PrimSpec:
    spec = Sdf.CreatePrimInLayer(layer, path)
    spec.specifier = Sdf.SpecifierDef
    spec.typeName = type_name
    return spec


#: diffuse colour of the cut faces per surface class (ruinkit.materials): the inside of what breaks
INTERIOR_COLORS = {
    "brick": (0.60, 0.32, 0.22),     # fired clay, redder than weathered brick faces
    "stone": (0.62, 0.60, 0.56),
    "plaster": (0.78, 0.75, 0.68),   # lime plaster and mortar
    "concrete": (0.58, 0.57, 0.54),
    "wood": (0.74, 0.58, 0.38),      # fresh wood at a break
    "glass": (0.50, 0.62, 0.58),     # the green of a pane's edge
    "metal": (0.46, 0.45, 0.43),
}


def interior_name(surface: str | None) -> str:
    return f"Interior_{(surface or 'default').capitalize()}"


def interior_material(layer: Sdf.Layer, building: str, surface: str | None, color, texture: str) -> str:
    """The cut-face material of one surface class, under the building it belongs to:
    ``<building>/RuinMaterials/Interior_<Class>`` (UsdPreviewSurface; ``color`` for parts of no
    known class)."""
    scope = f"{building}/RuinMaterials"
    color = INTERIOR_COLORS.get(surface or "", color)
    rough, metal = (0.15, 0.0) if surface == "glass" else ((0.6, 0.8) if surface == "metal" else (0.92, 0.0))
    define(layer, scope, "Scope")
    mat_path = f"{scope}/{interior_name(surface)}"
    mat = define(layer, mat_path, "Material")
    shader = define(layer, f"{mat_path}/PreviewSurface", "Shader")
    attr(shader, "info:id", _T.Token, "UsdPreviewSurface", uniform=True)
    attr(shader, "inputs:roughness", _T.Float, rough)
    attr(shader, "inputs:metallic", _T.Float, metal)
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


class FragmentWriter:
    """Writes the fragment Mesh prims of one part, field by field in a fixed order.

    Why not a template prim and ``Sdf.CopySpec``, which is a third faster: CopySpec orders a spec's
    fields by the memory addresses of their name tokens, so the .usdc written from its output has
    other bytes whenever the heap is laid out differently (another process, another allocator
    setting). Explicit specs keep the order of the calls below, and the bytes with it."""

    def __init__(self, parent: Sdf.PrimSpec, *, source: str, material: str | None, interior_mat: str,
                 extra_uv_name: str | None):
        self.parent = parent  # the part's fragments Xform
        self.source = [Sdf.Path(source)]
        self.material = [Sdf.Path(material)] if material else None
        self.interior_mat = [Sdf.Path(interior_mat)]
        self.extra_uv = extra_uv_name if extra_uv_name and extra_uv_name != "st" else None
        self.mesh_apis = _list_op(["MaterialBindingAPI", tokens.FRAGMENT_API])
        self.subset_apis = _list_op(["MaterialBindingAPI"])
        self.xform_order = Vt.TokenArray(["xformOp:translate:fracture"])
        self._pre: dict = {}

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
        # the cut faces of each fragment (the interior subset's indices)
        inner = np.concatenate([f.interior for f in frags])
        local = np.arange(len(inner), dtype=np.int32) - np.repeat(np.asarray(fs, np.int32), np.diff([0] + fe))
        cut_faces = np.ascontiguousarray(local[inner])
        ce = np.cumsum([int(np.count_nonzero(f.interior)) for f in frags]).tolist()
        cs = [0] + ce[:-1]
        V3, V2, VI, G3 = Vt.Vec3fArray.FromNumpy, Vt.Vec2fArray.FromNumpy, Vt.IntArray.FromNumpy, Gf.Vec3d
        for k, (f, c) in enumerate(zip(frags, C.tolist())):
            self._pre[id(f)] = (V3(rel32[ps[k]:pe[k]]), V3(ext[k]), VI(fc[fs[k]:fe[k]]), VI(fi[is_[k]:ie[k]]),
                                V3(nr[ns[k]:ne[k]]), V2(st[ss[k]:se[k]]), G3(*c),
                                VI(cut_faces[cs[k]:ce[k]]) if ce[k] > cs[k] else None)

    def _arrays(self, frag):
        pre = self._pre.get(id(frag))
        if pre is not None:
            return pre
        pts = frag.points - frag.centroid
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        c = frag.centroid
        interior = np.nonzero(frag.interior)[0]
        return (Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(pts, np.float32)),
                Vt.Vec3fArray.FromNumpy(np.array([lo, hi], np.float32)),
                Vt.IntArray.FromNumpy(np.ascontiguousarray(frag.face_counts, np.int32)),
                Vt.IntArray.FromNumpy(np.ascontiguousarray(frag.face_indices, np.int32)),
                Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(frag.normals, np.float32)),
                Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(frag.st, np.float32)),
                Gf.Vec3d(float(c[0]), float(c[1]), float(c[2])),
                Vt.IntArray.FromNumpy(np.ascontiguousarray(interior, np.int32)) if len(interior) else None)

    def write(self, name: str, frag, *, frag_id: int, volume: float, anchored: bool, subsets: list,
              neighbors: list, areas) -> None:
        """One fragment Mesh prim ``name`` under the parent. ``subsets``: [(name, material path, face indices)] for exterior
        faces of per-face materials; cut faces always get the ``interior`` subset. ``neighbors``:
        Sdf.Paths; ``areas``: a Vt.FloatArray of the same length."""
        pts, ext, counts, idx, nrm, st, centroid, interior = self._arrays(frag)
        A, R, U = Sdf.AttributeSpec, Sdf.RelationshipSpec, _UNIFORM
        spec = Sdf.PrimSpec(self.parent, name, _DEF, "Mesh")
        spec.SetInfo("apiSchemas", self.mesh_apis)
        A(spec, "points", _POINTS).default = pts
        A(spec, "faceVertexCounts", _INTS).default = counts
        A(spec, "faceVertexIndices", _INTS).default = idx
        a = A(spec, "normals", _NORMALS)
        a.default = nrm
        a.SetInfo("interpolation", "faceVarying")
        a = A(spec, "primvars:st", _TEXCOORDS)
        a.default = st
        a.SetInfo("interpolation", "faceVarying")
        if self.extra_uv:
            _face_varying(A(spec, f"primvars:{self.extra_uv}", _TEXCOORDS), st)
        A(spec, "extent", _FLOAT3S).default = ext
        A(spec, "subdivisionScheme", _TOKEN, U).default = "none"
        A(spec, "xformOp:translate:fracture", _DOUBLE3).default = centroid
        A(spec, "xformOpOrder", _TOKENS, U).default = self.xform_order
        if self.material:
            R(spec, "material:binding", False).targetPathList.explicitItems = self.material
        R(spec, tokens.FRAGMENT_SOURCE, False).targetPathList.explicitItems = self.source
        A(spec, tokens.FRAGMENT_ID, _INT, U).default = int(frag_id)
        A(spec, tokens.FRAGMENT_METHOD, _TOKEN, U).default = frag.method
        A(spec, tokens.FRAGMENT_VOLUME, _FLOAT, U).default = float(volume)
        A(spec, tokens.FRAGMENT_ANCHORED, _BOOL, U).default = bool(anchored)
        R(spec, tokens.FRAGMENT_NEIGHBORS, False).targetPathList.explicitItems = neighbors
        A(spec, tokens.FRAGMENT_CONTACT_AREAS, _FLOATS, U).default = areas
        if not subsets and interior is None:
            return
        all_subsets = [(n, [Sdf.Path(m)] if m else None,
                        Vt.IntArray.FromNumpy(np.ascontiguousarray(faces, np.int32))) for n, m, faces in subsets]
        if interior is not None:
            all_subsets.append(("interior", self.interior_mat, interior))
        A(spec, "subsetFamily:materialBind:familyType", _TOKEN, U).default = "nonOverlapping"
        for sub_name, mat, faces in all_subsets:
            sub = Sdf.PrimSpec(spec, sub_name, _DEF, "GeomSubset")
            sub.SetInfo("apiSchemas", self.subset_apis)
            A(sub, "elementType", _TOKEN, U).default = "face"
            A(sub, "familyName", _TOKEN, U).default = "materialBind"
            A(sub, "indices", _INTS).default = faces
            if mat:
                R(sub, "material:binding", False).targetPathList.explicitItems = mat


_DEF, _UNIFORM = Sdf.SpecifierDef, Sdf.VariabilityUniform
_POINTS, _NORMALS, _TEXCOORDS, _FLOAT3S = _T.Point3fArray, _T.Normal3fArray, _T.TexCoord2fArray, _T.Float3Array
_INTS, _INT, _FLOAT, _FLOATS, _BOOL = _T.IntArray, _T.Int, _T.Float, _T.FloatArray, _T.Bool
_TOKEN, _TOKENS, _DOUBLE3 = _T.Token, _T.TokenArray, _T.Double3


def _list_op(names) -> Sdf.TokenListOp:
    op = Sdf.TokenListOp()
    op.prependedItems = list(names)
    return op


def _face_varying(spec: Sdf.AttributeSpec, value) -> None:
    spec.default = value
    spec.SetInfo("interpolation", "faceVarying")
