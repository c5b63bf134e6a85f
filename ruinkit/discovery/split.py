"""The discovery layer: what discovery must change in the scene's structure before a processor
can ruin a building on its own, authored in one small layer of ours over the untouched base.

- **A merged block** (one mesh holding several building-like clusters of connected pieces) is
  deactivated and re-expressed as one Xform per cluster (the building) holding one Mesh per
  material subset of the merged mesh (named after it, bound to its material; faces in none
  form ``Geom``), with points, faces, normals, primvars (UVs and the rest, any interpolation,
  indexed or not) and the other GeomSubsets carried over; what belongs to no building (a
  kerb, a lamp) goes to ``Rest``. ``<mesh>`` becomes ``<mesh>_split/Building_<k>/<subset>``.
- **A PointInstancer of buildings**: a ruin of one instance must not change all its copies.
  Each instance to be ruined (``--include``/``--exclude`` honoured) is masked with
  ``inactiveIds`` and defined as a real prim, ``<instancer>_instances/<prototype>_<id>``, that
  references its prototype with the instance's transform; the others stay instanced.

The layer sits just above the base, below every processor's layer; muting it gives the scene
back as it was (the processors' opinions on the new prims then compose onto nothing). The core
authors it; processors only see ordinary buildings.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, UsdUtils, Vt

LAYER_NAME = "discovery"


@dataclass
class Split:
    """One change of structure discovery asks for (``SceneInfo.splits``).

    kind "merged": ``path`` is a Mesh; ``tri_cluster`` the building cluster (0..count-1) of each
    of its fan triangles, -1 where it belongs to none. kind "instancer": ``path`` is a
    PointInstancer, ``prototypes`` the indices of its prototypes that are buildings.
    """

    kind: str
    path: str
    count: int = 0
    tri_cluster: np.ndarray | None = None
    prototypes: list = field(default_factory=list)
    note: str = ""  # what discovery tells the user about it


@dataclass
class SplitResult:
    layer: Sdf.Layer
    notes: list[str]  # one line per change, for the user and the run record
    buildings: int  # prims defined that discovery will find as buildings


def discover_split(stage: Usd.Stage, include=(), exclude=(), layer: Sdf.Layer | None = None):
    """``discover``, and where it asks for changes of structure, the discovery layer authored,
    inserted as the strongest sublayer of the stage's (anonymous, ours) root layer, and the
    stage discovered again: (SceneInfo, SplitResult or None). Call it before any processor
    layer is added, so that the discovery layer lies just above the base. ``layer``: an empty
    layer to author into (ruinkit apply gives one with its timing and record)."""
    from ruinkit.scene import discover

    info = discover(stage, include=include, exclude=exclude)
    if not info.splits:
        return info, None
    root = stage.GetRootLayer()
    if not root.anonymous:
        raise ValueError("discover_split needs a stage whose root layer is an anonymous layer of ours")
    result = author(stage, info.splits, include, exclude, layer)
    if result is None:
        return info, None
    root.subLayerPaths.insert(0, result.layer.identifier)
    again = discover(stage, include=include, exclude=exclude)
    # what the first pass announced is now done (an instancer keeps its prototypes and asks again)
    done = {s.path for s in info.splits}
    announced = {s.note for s in again.splits if s.path in done}
    again.notes = result.notes + [n for n in again.notes if n not in announced]
    again.splits = [s for s in again.splits if s.path not in done]
    return again, result


def stage_over(scene) -> Usd.Stage:
    """A stage on an anonymous root layer of ours over ``scene`` (a file), with its up axis, units
    and default prim: what ``discover_split`` takes (``ruinkit apply`` builds its own)."""
    base = Sdf.Layer.FindOrOpen(str(scene))
    root = Sdf.Layer.CreateAnonymous("root.usda")
    root.subLayerPaths = [base.identifier]
    stage = Usd.Stage.Open(base)
    root.pseudoRoot.SetInfo(UsdGeom.Tokens.upAxis, UsdGeom.GetStageUpAxis(stage))
    root.pseudoRoot.SetInfo(UsdGeom.Tokens.metersPerUnit, UsdGeom.GetStageMetersPerUnit(stage))
    if base.defaultPrim:
        root.defaultPrim = base.defaultPrim
    return Usd.Stage.Open(root)


def author(stage: Usd.Stage, splits: list[Split], include=(), exclude=(),
           layer: Sdf.Layer | None = None) -> SplitResult | None:
    """The discovery layer for ``splits`` on ``stage`` (``layer``, else a new anonymous one), or
    None when there is nothing to change. ``include``/``exclude`` select the PointInstancer
    instances to ruin."""
    from ruinkit.scene import _matches

    if layer is None:
        layer = Sdf.Layer.CreateAnonymous(f"{LAYER_NAME}.usda")
    notes: list[str] = []
    count = 0
    with Sdf.ChangeBlock():
        for s in sorted(splits, key=lambda s: s.path):
            prim = stage.GetPrimAtPath(s.path)
            if not prim or prim.IsInstanceProxy():
                continue  # inside a scene-graph instance: discovery keeps it whole, with its warning
            if s.kind == "merged":
                own = Sdf.Layer.CreateAnonymous()  # all of one split or nothing of it
                try:
                    n, root = _split_mesh(own, stage, prim, s)
                except Exception as exc:  # values USD reads but we cannot use: leave it whole, say so
                    notes.append(f"{s.path}: a merged block that could not be split ({type(exc).__name__}: {exc}); "
                                 f"ruined as one building")
                    continue
                UsdUtils.StitchLayers(layer, own)
                if n:
                    count += n
                    notes.append(f"{s.path}: one mesh holding {n} buildings (a merged block), split into "
                                 f"{root}/Building_* in the {LAYER_NAME} layer (the mesh itself deactivated "
                                 f"there; mute that layer to undo)")
            elif s.kind == "instancer":
                made, kept, where = _expand_instancer(layer, stage, prim, s, include, exclude, _matches)
                if made:
                    count += made
                    notes.append(f"{s.path}: {made} instance(s) of building prototypes de-instanced to be ruined, "
                                 f"as prims under {where} referencing their prototype (masked in the instancer by "
                                 f"inactiveIds, in the {LAYER_NAME} layer; mute it to undo); {kept} left instanced")
    if not notes:
        return None
    return SplitResult(layer, notes, count)


# ---------------------------------------------------------------------------------------------
# Merged meshes
# ---------------------------------------------------------------------------------------------


def _free_name(stage: Usd.Stage, prim: Usd.Prim, suffix: str) -> str:
    parent = prim.GetPath().GetParentPath()
    base = f"{prim.GetName()}{suffix}"
    name, i = base, 2
    while stage.GetPrimAtPath(parent.AppendChild(name)):
        name, i = f"{base}{i}", i + 1
    return str(parent.AppendChild(name))


def _first(attr):
    if not attr:
        return None
    v = attr.Get()
    return attr.Get(Usd.TimeCode.EarliestTime()) if v is None else v


def _xform(layer: Sdf.Layer, path: str, matrix: Gf.Matrix4d | None, type_name: str = "Xform") -> Sdf.PrimSpec:
    spec = Sdf.CreatePrimInLayer(layer, path)
    spec.specifier = Sdf.SpecifierDef
    spec.typeName = type_name
    if matrix is not None:
        a = Sdf.AttributeSpec(spec, "xformOp:transform", Sdf.ValueTypeNames.Matrix4d)
        a.default = Gf.Matrix4d(matrix)
        o = Sdf.AttributeSpec(spec, "xformOpOrder", Sdf.ValueTypeNames.TokenArray, variability=Sdf.VariabilityUniform)
        o.default = Vt.TokenArray(["xformOp:transform"])
    return spec


def _select(value, elems: np.ndarray, element_size: int = 1):
    """``value`` (a Vt array) at the elements ``elems``, as the same Vt type."""
    if element_size > 1:
        elems = (elems[:, None] * element_size + np.arange(element_size)).reshape(-1)
    try:
        return type(value).FromNumpy(np.asarray(value)[elems])
    except Exception:  # arrays numpy does not hold (strings, tokens)
        return type(value)([value[int(i)] for i in elems])


class _MeshSource:
    """The merged mesh as read once: topology, normals, primvars, binding and GeomSubsets."""

    def __init__(self, prim: Usd.Prim):
        mesh = UsdGeom.Mesh(prim)
        self.prim = prim
        self.points = _first(mesh.GetPointsAttr())
        self.counts = np.asarray(_first(mesh.GetFaceVertexCountsAttr()), dtype=np.int64)
        self.indices = np.asarray(_first(mesh.GetFaceVertexIndicesAttr()), dtype=np.int64)
        self.face_of_corner = np.repeat(np.arange(len(self.counts)), self.counts)
        self.normals = _first(mesh.GetNormalsAttr())
        self.normals_interp = mesh.GetNormalsInterpolation()
        self.primvars = list(UsdGeom.PrimvarsAPI(prim).GetPrimvarsWithAuthoredValues())
        rel = UsdShade.MaterialBindingAPI(prim).GetDirectBindingRel()
        self.binding = rel.GetTargets() if rel else []
        self.subsets = []  # (name, family, face ids, binding targets)
        for sub in UsdGeom.Subset.GetAllGeomSubsets(mesh):
            if sub.GetElementTypeAttr().Get() != UsdGeom.Tokens.face:
                continue
            ids = np.asarray(sub.GetIndicesAttr().Get() or [], dtype=np.int64)
            ids = ids[(ids >= 0) & (ids < len(self.counts))]
            srel = UsdShade.MaterialBindingAPI(sub.GetPrim()).GetDirectBindingRel()
            self.subsets.append((sub.GetPrim().GetName(), sub.GetFamilyNameAttr().Get() or "", ids,
                                 srel.GetTargets() if srel else []))
        self.copied = [a for a in ("orientation", "doubleSided", "subdivisionScheme", "interpolateBoundary",
                                   "faceVaryingLinearInterpolation", "purpose", "visibility")
                       if prim.GetAttribute(a) and prim.GetAttribute(a).HasAuthoredValue()]

    def material_groups(self, faces: np.ndarray) -> list[tuple[str, np.ndarray, list]]:
        """``faces`` grouped by material subset: (name, faces, binding); faces in no material
        subset form ``Geom`` with the mesh's own binding."""
        mat = [(n, ids, b) for n, fam, ids, b in self.subsets if fam == UsdShade.Tokens.materialBind]
        out, taken = [], np.zeros(len(self.counts), bool)
        for name, ids, binding in mat:
            mine = np.intersect1d(faces, ids[~taken[ids]])
            taken[mine] = True
            if len(mine):
                out.append((name, mine, binding or self.binding))
        rest = faces[~taken[faces]]
        if len(rest):
            out.append(("Geom", rest, self.binding))
        return out

    def write(self, layer: Sdf.Layer, path: str, faces: np.ndarray, binding: list, carry_subsets: bool) -> None:
        """A Mesh at ``path`` of the faces ``faces`` (sorted) of this mesh."""
        counts, indices, points = self.counts, self.indices, self.points
        chosen = np.zeros(len(counts), bool)
        chosen[faces] = True
        corners = np.nonzero(chosen[self.face_of_corner])[0]
        used = np.unique(indices[corners])
        remap = np.full(len(points), -1, np.int64)
        remap[used] = np.arange(len(used))
        spec = _xform(layer, path, None, "Mesh")
        prim = self.prim

        def attr(name, type_name, value, interpolation=None, element_size=1, spec=spec, uniform=False):
            a = Sdf.AttributeSpec(spec, name, type_name, variability=Sdf.VariabilityUniform if uniform
                                  else Sdf.VariabilityVarying)
            a.default = value
            if interpolation:
                a.SetInfo("interpolation", interpolation)
            if element_size > 1:
                a.SetInfo("elementSize", element_size)

        pts = _select(points, used)
        attr("points", prim.GetAttribute("points").GetTypeName(), pts)
        attr("faceVertexCounts", Sdf.ValueTypeNames.IntArray, Vt.IntArray.FromNumpy(counts[faces].astype(np.int32)))
        attr("faceVertexIndices", Sdf.ValueTypeNames.IntArray,
             Vt.IntArray.FromNumpy(remap[indices[corners]].astype(np.int32)))
        p = np.asarray(pts, dtype=np.float64)
        attr("extent", Sdf.ValueTypeNames.Float3Array, Vt.Vec3fArray([Gf.Vec3f(*p.min(axis=0)), Gf.Vec3f(*p.max(axis=0))]))
        for name in self.copied:
            a = prim.GetAttribute(name)
            attr(name, a.GetTypeName(), a.Get(), uniform=a.GetVariability() == Sdf.VariabilityUniform)
        per = {UsdGeom.Tokens.uniform: faces, UsdGeom.Tokens.vertex: used, UsdGeom.Tokens.varying: used,
               UsdGeom.Tokens.faceVarying: corners}
        sizes = {UsdGeom.Tokens.uniform: len(counts), UsdGeom.Tokens.vertex: len(points),
                 UsdGeom.Tokens.varying: len(points), UsdGeom.Tokens.faceVarying: len(indices)}
        n, interp = self.normals, self.normals_interp
        if n is not None and len(n) and interp in sizes and len(n) == sizes[interp]:
            attr("normals", prim.GetAttribute("normals").GetTypeName(), _select(n, per[interp]), interp)
        for pv in self.primvars:
            interp, es = pv.GetInterpolation(), max(pv.GetElementSize(), 1)
            value = _first(pv.GetAttr())
            if value is None:
                continue
            name, tname = pv.GetAttr().GetName(), pv.GetTypeName()
            if interp not in per:  # constant: the same for every piece
                attr(name, tname, value, interp, es)
            elif pv.IsIndexed():
                ind = _first(pv.GetIndicesAttr())
                if ind is not None and len(ind) == sizes[interp] * es:
                    attr(name, tname, value, interp, es)
                    attr(name + ":indices", Sdf.ValueTypeNames.IntArray, _select(ind, per[interp], es))
            elif len(value) == sizes[interp] * es:
                attr(name, tname, _select(value, per[interp], es), interp, es)
        subsets = [sub for sub in self.subsets if carry_subsets or sub[1] != UsdShade.Tokens.materialBind]
        if binding or any(b for *_, b in subsets):
            spec.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=["MaterialBindingAPI"]))
        if binding:
            Sdf.RelationshipSpec(spec, "material:binding").targetPathList.explicitItems = binding
        face_new = np.full(len(counts), -1, np.int64)
        face_new[faces] = np.arange(len(faces))
        families = set()
        for name, family, ids, sub_binding in subsets:
            new = np.sort(face_new[ids][face_new[ids] >= 0])
            if not len(new):
                continue
            sspec = _xform(layer, f"{path}/{name}", None, "GeomSubset")
            attr("indices", Sdf.ValueTypeNames.IntArray, Vt.IntArray.FromNumpy(new.astype(np.int32)), spec=sspec)
            attr("elementType", Sdf.ValueTypeNames.Token, UsdGeom.Tokens.face, spec=sspec, uniform=True)
            if family:
                attr("familyName", Sdf.ValueTypeNames.Token, family, spec=sspec, uniform=True)
                families.add(family)
            if sub_binding:
                sspec.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=["MaterialBindingAPI"]))
                Sdf.RelationshipSpec(sspec, "material:binding").targetPathList.explicitItems = sub_binding
        for family in sorted(families):
            fam = prim.GetAttribute(f"subsetFamily:{family}:familyType")
            if fam and fam.HasAuthoredValue():
                attr(fam.GetName(), fam.GetTypeName(), fam.Get(), uniform=True)


def _split_mesh(layer: Sdf.Layer, stage: Usd.Stage, prim: Usd.Prim, s: Split) -> tuple[int, str]:
    """One Xform per building cluster of the merged mesh, holding one Mesh per material subset
    (named after it, bound to its material, as the parts of a kit are split); the rest under
    ``Rest``. Returns (buildings made, the new group's path)."""
    src = _MeshSource(prim)
    counts = src.counts
    ntri = np.maximum(counts - 2, 0)
    if src.points is None or int(ntri.sum()) != len(s.tri_cluster):
        return 0, ""  # the mesh changed since discovery read it
    # each face's cluster: that of its first triangle (a face is connected); faces of < 3 corners go with the rest
    first_tri = np.minimum(np.cumsum(ntri) - ntri, max(len(s.tri_cluster) - 1, 0))
    face_cluster = np.where(ntri > 0, s.tri_cluster[first_tri], -1)
    root = _free_name(stage, prim, "_split")
    _xform(layer, root, UsdGeom.Xformable(prim).GetLocalTransformation())
    Sdf.CreatePrimInLayer(layer, prim.GetPath()).active = False  # the merged mesh, off here, never in the base
    made = 0
    for k in list(range(s.count)) + [-1]:
        faces = np.nonzero(face_cluster == k)[0]
        if not len(faces):
            continue
        holder = f"{root}/Building_{k:02d}" if k >= 0 else f"{root}/Rest"
        _xform(layer, holder, None)
        groups = src.material_groups(faces)
        for name, group, binding in groups:
            src.write(layer, f"{holder}/{name}", group, binding, carry_subsets=False)
        made += k >= 0
    return made, root


# ---------------------------------------------------------------------------------------------
# PointInstancers
# ---------------------------------------------------------------------------------------------


def _expand_instancer(layer, stage, prim, s: Split, include, exclude, matches):
    pi = UsdGeom.PointInstancer(prim)
    protos = pi.GetPrototypesRel().GetTargets()
    t = Usd.TimeCode.EarliestTime()
    proto_idx = np.asarray(_first(pi.GetProtoIndicesAttr()) or [], dtype=np.int64)
    ids_v = _first(pi.GetIdsAttr())
    ids = np.asarray(ids_v, dtype=np.int64) if ids_v is not None and len(ids_v) == len(proto_idx) \
        else np.arange(len(proto_idx))
    mask = pi.ComputeMaskAtTime(t)
    xforms = pi.ComputeInstanceTransformsAtTime(t, t, UsdGeom.PointInstancer.IncludeProtoXform,
                                                UsdGeom.PointInstancer.IgnoreMask)
    if len(xforms) != len(proto_idx):
        return 0, len(proto_idx), ""
    where = _free_name(stage, prim, "_instances")
    path_str = str(prim.GetPath())
    chosen = []
    for i, (pidx, iid) in enumerate(zip(proto_idx.tolist(), ids.tolist())):
        if pidx not in s.prototypes or not (0 <= pidx < len(protos)) or (len(mask) and not mask[i]):
            continue
        name = f"{protos[pidx].name}_{iid}"
        target = f"{where}/{name}"
        if include and not (matches(target, include) or matches(path_str, include)):
            continue
        if matches(target, exclude) or matches(path_str, exclude):
            continue
        chosen.append((i, iid, pidx, target))
    if not chosen:
        return 0, len(proto_idx), where
    local = UsdGeom.Xformable(prim).GetLocalTransformation()
    _xform(layer, where, local)
    for i, iid, pidx, target in chosen:
        spec = Sdf.CreatePrimInLayer(layer, target)
        spec.specifier = Sdf.SpecifierDef  # no type: the prototype's comes through the reference
        spec.referenceList.Prepend(Sdf.Reference(primPath=protos[pidx]))
        a = Sdf.AttributeSpec(spec, "xformOp:transform", Sdf.ValueTypeNames.Matrix4d)
        a.default = Gf.Matrix4d(xforms[i])
        o = Sdf.AttributeSpec(spec, "xformOpOrder", Sdf.ValueTypeNames.TokenArray, variability=Sdf.VariabilityUniform)
        o.default = Vt.TokenArray(["xformOp:transform"])
        proto = stage.GetPrimAtPath(protos[pidx])
        if proto and not proto.IsActive():
            spec.active = True
    over = Sdf.CreatePrimInLayer(layer, prim.GetPath())
    over.SetInfo("inactiveIds", Sdf.Int64ListOp.Create(appendedItems=[iid for _, iid, _, _ in chosen]))
    return len(chosen), len(proto_idx) - len(chosen), where
