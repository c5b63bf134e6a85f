"""The composed ruin at one time code as plain arrays: what the preview renderer and the
exporters draw from.

:class:`SceneReader` walks the stage once per time code and returns a :class:`SceneData`:

- ``meshes``: one :class:`MeshPiece` per (Mesh prim, bound material) in world space,
  triangulated, with per-corner colours (material diffuse colour, ``displayColor``, moss tint)
  and per-corner UVs where a texture is bound;
- ``curves``: one :class:`CurveSet` per BasisCurves prim (world points, per-vertex widths);
- PointInstancer prototypes expanded into mesh pieces with the instance matrices of that time;
- the scene's first ``UsdLux.DistantLight`` and the up axis.

Geometry that does not vary over time (fracture fragments only move) is read and triangulated
once and cached in local space; per time code only the transforms and time-varying primvars
are read again, so a contact sheet or a video costs one full read plus cheap updates.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade

from ruinkit.errors import RuinkitError
from ruinkit.preview import moss_mask

DEFAULT_COLOR = np.array([0.62, 0.60, 0.56], np.float32)
DEFAULT_CURVE_COLOR = np.array([0.20, 0.27, 0.10], np.float32)
DEFAULT_MOSS_COLOR = np.array([0.22, 0.32, 0.12], np.float32)
MOSS_COLOR_ATTR = "ruin:moss:color"


@dataclass
class MeshPiece:
    """Triangles of one mesh prim (or one material subset of it), world space.

    points : (v, 3) float64 world positions of the prim's points
    triangles : (t, 3) int32 indices into ``points``
    corner_colors : (t, 3, 3) float32 linear RGB per triangle corner
    corner_uvs : (t, 3, 2) float32 or None (only with a texture)
    corner_moss : (t, 3) float32 or None, moss coverage mixed over the colour (and texture)
    texture : resolved path of the diffuse texture, or None
    """

    path: str
    points: np.ndarray
    triangles: np.ndarray
    corner_colors: np.ndarray
    corner_uvs: np.ndarray | None = None
    texture: str | None = None
    material: str | None = None
    diffuse: tuple = tuple(DEFAULT_COLOR)
    opacity: float = 1.0
    instanced: bool = False  # expanded from a PointInstancer
    reads_display: bool = False  # its colour is displayColor read by its material (an instancer's per-instance displayColor replaces it)
    corner_moss: np.ndarray | None = None  # (t, 3) float32 moss coverage per corner, to mix in
    moss_color: np.ndarray = field(default_factory=lambda: DEFAULT_MOSS_COLOR.copy())

    def shaded_colors(self) -> np.ndarray:
        """(t, 3, 3) corner colours with the moss mixed in (what an untextured viewer shows)."""
        if self.corner_moss is None:
            return self.corner_colors
        c = self.corner_moss[..., None]
        return self.corner_colors * (1.0 - c) + self.moss_color * c

    @property
    def corners(self) -> np.ndarray:
        """(t * 3, 3) float32 triangle soup."""
        return self.points[self.triangles].reshape(-1, 3).astype(np.float32)


@dataclass
class CurveSet:
    """A BasisCurves prim as polylines through its control points, world space.

    points : (n, 3) float64; counts : (c,) int; widths : (n,) float64; colors : (n, 3) float32
    """

    path: str
    points: np.ndarray
    counts: np.ndarray
    widths: np.ndarray
    colors: np.ndarray


@dataclass
class Light:
    direction: np.ndarray  # (3,) unit vector the light travels along, world space
    color: np.ndarray
    path: str | None = None


@dataclass
class InstanceSet:
    """One prototype mesh piece drawn at many places (a PointInstancer).

    piece : the prototype's triangles in the prototype root's space
    matrices : (k, 4, 4) float64 row-vector world matrices (instance xform @ instancer world);
        instances with a zero scale (not grown yet) and masked ones are left out
    colors : (k, 3) float32 or None: each instance's colour, where the instancer has a
        per-instance ``primvars:displayColor`` (vertex or varying interpolation, one value per
        instance) and the piece's material reads displayColor: it replaces the prototype's
    """

    path: str
    piece: MeshPiece
    matrices: np.ndarray
    colors: np.ndarray | None = None

    def expand(self) -> MeshPiece:
        """All instances as one world-space MeshPiece (for exporters and tests)."""
        piece, m = self.piece, self.matrices
        k = len(m)
        pts = np.einsum("vi,kij->kvj", piece.points, m[:, :3, :3]) + m[:, None, 3, :3]
        offs = (np.arange(k) * len(piece.points))[:, None, None]
        tris = (piece.triangles[None] + offs).reshape(-1, 3).astype(np.int32)

        def rep(a):
            return None if a is None else np.broadcast_to(a, (k,) + a.shape).reshape((-1,) + a.shape[1:])

        colors, uvs, moss = rep(piece.corner_colors), rep(piece.corner_uvs), rep(piece.corner_moss)
        if self.colors is not None:
            colors = np.repeat(np.asarray(self.colors, np.float32), len(piece.triangles), axis=0)
            colors = np.broadcast_to(colors[:, None, :], (len(colors), 3, 3))
        return MeshPiece(self.path, pts.reshape(-1, 3), tris, colors, uvs, piece.texture, piece.material,
                         piece.diffuse, piece.opacity, instanced=True, corner_moss=moss, moss_color=piece.moss_color)


@dataclass
class SceneData:
    time: float
    meshes: list[MeshPiece] = field(default_factory=list)
    instances: list[InstanceSet] = field(default_factory=list)
    curves: list[CurveSet] = field(default_factory=list)
    light: Light | None = None
    up_axis: str = "Z"

    @property
    def triangle_count(self) -> int:
        return int(sum(len(m.triangles) for m in self.meshes)
                   + sum(len(i.piece.triangles) * len(i.matrices) for i in self.instances))

    def all_meshes(self) -> list[MeshPiece]:
        """Meshes with the instances expanded into world-space pieces."""
        return self.meshes + [i.expand() for i in self.instances if len(i.matrices)]

    def is_empty(self) -> bool:
        return (not any(len(m.triangles) for m in self.meshes) and not any(len(c.points) for c in self.curves)
                and not any(len(i.matrices) for i in self.instances))

    def _points(self) -> list[np.ndarray]:
        parts = [m.points[_used(m.triangles, len(m.points))] for m in self.meshes if len(m.triangles)]
        parts += [c.points for c in self.curves if len(c.points)]
        parts += [i.matrices[:, 3, :3] for i in self.instances if len(i.matrices)]
        return parts

    def sample_points(self, limit: int = 50000) -> np.ndarray:
        """(k, 3) up to ``limit`` of the drawn points (evenly strided), for framing."""
        parts = self._points()
        if not parts:
            return np.zeros((0, 3))
        pts = np.concatenate(parts)
        pts = pts[np.isfinite(pts).all(axis=1)]
        step = max(1, len(pts) // limit)
        return pts[::step]

    def bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(lo, hi) world-space bounds of everything drawn (instances by their origins), or None."""
        parts = self._points()
        if not parts:
            return None
        pts = np.concatenate(parts)
        pts = pts[np.isfinite(pts).all(axis=1)]
        if not len(pts):
            return None
        return pts.min(axis=0), pts.max(axis=0)


# --------------------------------------------------------------------------------------------
# helpers


def _used(triangles: np.ndarray, n_points: int) -> np.ndarray:
    """(n,) bool: the points the triangles use (what ``np.unique`` gives, without sorting)."""
    used = np.zeros(n_points, bool)
    used[triangles.reshape(-1)] = True
    return used


def fan_triangulate(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fan triangulation of polygons given their vertex counts (convex faces assumed).

    Returns (corner (t, 3) int64 positions into faceVertexIndices, tri_face (t,) int64).
    Faces with fewer than three vertices are dropped.
    """
    counts = np.asarray(counts, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]) if len(counts) else np.zeros(0, np.int64)
    ntri = np.maximum(counts - 2, 0)
    total = int(ntri.sum())
    if total == 0:
        return np.zeros((0, 3), np.int64), np.zeros(0, np.int64)
    tri_face = np.repeat(np.arange(len(counts)), ntri)
    first = np.cumsum(ntri) - ntri
    k = np.arange(total) - np.repeat(first, ntri) + 1
    s = starts[tri_face]
    corner = np.stack([s, s + k, s + k + 1], axis=1)
    return corner, tri_face


def _np(value, dtype=np.float64, width: int | None = None) -> np.ndarray:
    if value is None:
        return np.zeros((0, width) if width else 0, dtype)
    a = np.asarray(value, dtype=dtype)
    return a.reshape(-1, width) if width else a.reshape(-1)


def _corner_values(values: np.ndarray, interp: str, face_indices: np.ndarray, corner: np.ndarray,
                   tri_face: np.ndarray, n_points: int, n_faces: int) -> np.ndarray | None:
    """Primvar values (k, d) -> per-corner (t, 3, d), or None when the size does not fit."""
    n = len(values)
    if n == 0:
        return None
    if interp == UsdGeom.Tokens.constant:
        return np.broadcast_to(values[0], corner.shape + values.shape[1:])
    if interp == UsdGeom.Tokens.uniform:
        return np.repeat(values[tri_face][:, None], 3, axis=1) if n == n_faces else None
    if interp in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying):
        return values[face_indices[corner]] if n == n_points else None
    if interp == UsdGeom.Tokens.faceVarying:
        return values[corner] if n == len(face_indices) else None
    return None


def _flattened(primvar: UsdGeom.Primvar, time) -> np.ndarray | None:
    value = primvar.ComputeFlattened(time)
    return None if value is None else np.asarray(value)


def _time_varying(attr: Usd.Attribute) -> bool:
    return bool(attr) and attr.ValueMightBeTimeVarying()


# --------------------------------------------------------------------------------------------
# materials


@dataclass(frozen=True)
class _Material:
    path: str | None
    diffuse: tuple = tuple(DEFAULT_COLOR)
    texture: str | None = None
    st_name: str = "st"
    opacity: float = 1.0
    uses_display: bool = False  # diffuseColor reads the displayColor primvar
    tex_scale: tuple = (1.0, 1.0, 1.0)
    texture_baked: bool = False  # the texture file is time-sampled (moss baked in)
    moss_color: tuple | None = None  # the material's inputs:mossColor (moss materials)
    varying: bool = False
    moss_year: float | None = None  # the material's inputs:mossYear at the time read (moss materials)
    primvar: str | None = None  # the primvar a UsdPrimvarReader feeds diffuseColor from (other than displayColor)


def _input_value(shader: UsdShade.Shader, name: str, time=Usd.TimeCode.Default()):
    inp = shader.GetInput(name)
    if not inp:
        return None
    source = inp.GetConnectedSources()[0] if inp.HasConnectedSource() else []
    if source:  # a material interface input, maybe
        src = source[0]
        prim_inp = UsdShade.ConnectableAPI(src.source.GetPrim()).GetInput(src.sourceName)
        if prim_inp and not UsdShade.Shader(src.source.GetPrim()).GetShaderId():
            return prim_inp.Get(time)
        return None
    return inp.Get(time)


def _read_material(material: UsdShade.Material | None, time=Usd.TimeCode.Default()) -> _Material:
    """The preview look of a material at ``time``: its UsdPreviewSurface diffuse colour or
    texture (``UsdUVTexture`` file resolved, ``scale`` as a tint), or a displayColor reader."""
    if not material:
        return _Material(None)
    path = str(material.GetPath())
    moss_in = material.GetInput("mossColor")
    moss_color = tuple(float(c) for c in moss_in.Get()) if moss_in and moss_in.Get() is not None else None
    year_in = material.GetInput(moss_mask.YEAR_INPUT)
    moss_year = moss_mask.material_year(material, time)
    year_varies = bool(year_in) and year_in.GetAttr().ValueMightBeTimeVarying()
    base_path = material.GetPrim().GetCustomDataByKey("ruinkitBaseMaterial") if moss_year is not None else None
    base_prim = material.GetPrim().GetStage().GetPrimAtPath(base_path) if isinstance(base_path, str) and \
        base_path.startswith("/") else None
    if base_prim and base_prim.IsA(UsdShade.Material) and base_prim.GetPath() != material.GetPrim().GetPath():
        # a moss material with a static mask: show the base look and mix the mask's moss over
        # it per corner (its baked textures are for viewers that cannot read the mask)
        base = _read_material(UsdShade.Material(base_prim), time)
        return _Material(path, base.diffuse, base.texture, base.st_name, base.opacity, base.uses_display,
                         base.tex_scale, False, moss_color, True, moss_year, base.primvar)
    shader, _, _ = material.ComputeSurfaceSource()
    if not shader or shader.GetShaderId() != "UsdPreviewSurface":
        return _Material(path, moss_color=moss_color, varying=year_varies, moss_year=moss_year)
    diffuse = tuple(DEFAULT_COLOR)
    texture = None
    st_name = "st"
    uses_display = False
    primvar = None
    scale = (1.0, 1.0, 1.0)
    baked = varying = False
    opacity = _input_value(shader, "opacity", time)
    inp = shader.GetInput("diffuseColor")
    if inp:
        sources = inp.GetConnectedSources()[0] if inp.HasConnectedSource() else []
        if sources:
            src = UsdShade.Shader(sources[0].source.GetPrim())
            shader_id = src.GetShaderId() if src else None
            if shader_id == "UsdUVTexture":
                file_in = src.GetInput("file")
                asset = file_in.Get(time) if file_in else None
                resolved = asset.resolvedPath if asset is not None else ""
                if resolved and Path(resolved).exists():
                    texture = resolved
                baked = varying = bool(file_in) and file_in.GetAttr().ValueMightBeTimeVarying()
                st_name = _st_name(src) or st_name
                fallback = _input_value(src, "fallback", time)
                if fallback is not None and texture is None:
                    diffuse = tuple(float(x) for x in list(fallback)[:3])
                sc = _input_value(src, "scale", time)
                if sc is not None:
                    scale = tuple(float(x) for x in list(sc)[:3])
            elif shader_id and shader_id.startswith("UsdPrimvarReader"):
                varname = str(_input_value(src, "varname") or "")
                uses_display = varname == "displayColor"
                primvar = varname if varname and not uses_display else None
                fallback = _input_value(src, "fallback", time)
                if fallback is not None:
                    diffuse = tuple(float(x) for x in list(fallback)[:3])
        else:
            value = inp.Get(time)
            if value is not None:
                diffuse = tuple(float(x) for x in value)
            varying = inp.GetAttr().ValueMightBeTimeVarying()
    return _Material(path, diffuse, texture, st_name, float(opacity) if opacity is not None else 1.0,
                     uses_display, scale, baked, moss_color, varying or year_varies, moss_year, primvar)


def _st_name(tex: UsdShade.Shader) -> str | None:
    st = tex.GetInput("st")
    if not st or not st.HasConnectedSource():
        return None
    reader = UsdShade.Shader(st.GetConnectedSources()[0][0].source.GetPrim())
    if not reader:
        return None
    value = _input_value(reader, "varname")
    return str(value) if value else None


# --------------------------------------------------------------------------------------------
# the reader


@dataclass
class _StaticMesh:
    """What does not change over time for one mesh prim (local space)."""

    points: np.ndarray | None  # None when points are time-varying
    face_indices: np.ndarray
    corner: np.ndarray
    tri_face: np.ndarray
    n_faces: int
    groups: list  # [(triangle mask or None, UsdShade.Material)]
    color_static: tuple | None  # (display, moss) per corner once known not to vary, else None
    uv_static: dict  # st name -> per-corner uv (or None)
    varying: bool  # points/topology time-varying
    tris: np.ndarray | None = None  # (t, 3) int32 point indices
    display_pv: object = None  # UsdGeom.Primvar or None
    display_varies: bool = False
    moss_pv: object = None
    moss_varies: bool = False
    prim_moss: object = None  # authored ruin:moss:color or None
    mask_pvs: tuple | None = None  # (start, rate) UsdGeom.Primvar of the static moss mask


class SceneReader:
    """Reads a composed stage at any time code; caches what does not vary over time."""

    def __init__(self, stage: Usd.Stage):
        self.stage = stage
        self.up_axis = str(UsdGeom.GetStageUpAxis(stage))
        self._static: dict[str, _StaticMesh] = {}
        self._materials: dict = {}
        self._bindings: dict[str, list] = {}
        self._protos: dict[tuple, list[MeshPiece]] = {}
        self._plan: list | None = None
        self._varying_vis: dict = {}
        self._batch = None  # MeshBatch of the plan's static meshes, made by the first read

    # materials -------------------------------------------------------------------------------
    def _material(self, mat: UsdShade.Material | None, time) -> _Material:
        key = str(mat.GetPath()) if mat else ""
        found = self._materials.get(key)
        if found is None or (found.varying and self._materials.get((key, "time")) != time):
            found = _read_material(mat, time)
            self._materials[key] = found
            self._materials[(key, "time")] = time
        return found

    def _groups(self, prim: Usd.Prim, n_faces: int, tri_face: np.ndarray) -> list:
        mat = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()[0]
        subsets = UsdShade.MaterialBindingAPI(prim).GetMaterialBindSubsets()
        if not subsets:
            return [(None, mat)]
        owner = np.full(n_faces, -1, np.int64)
        mats = []
        for i, subset in enumerate(subsets):
            idx = _np(subset.GetIndicesAttr().Get(), np.int64)
            idx = idx[(idx >= 0) & (idx < n_faces)]
            owner[idx] = i
            mats.append(UsdShade.MaterialBindingAPI(subset.GetPrim()).ComputeBoundMaterial()[0])
        tri_owner = owner[tri_face]
        groups = []
        rest = tri_owner < 0
        if rest.any():
            groups.append((rest, mat))
        for i, m in enumerate(mats):
            mask = tri_owner == i
            if mask.any():
                groups.append((mask, m))
        return groups

    # meshes ----------------------------------------------------------------------------------
    def _mesh_static(self, prim: Usd.Prim, time) -> _StaticMesh | None:
        path = str(prim.GetPath())
        cached = self._static.get(path)
        if cached is not None and not cached.varying:
            return cached
        mesh = UsdGeom.Mesh(prim)
        pts_attr, cnt_attr, idx_attr = mesh.GetPointsAttr(), mesh.GetFaceVertexCountsAttr(), mesh.GetFaceVertexIndicesAttr()
        varying = _time_varying(pts_attr) or _time_varying(cnt_attr) or _time_varying(idx_attr)
        points = _np(pts_attr.Get(time), np.float64, 3)
        counts = _np(cnt_attr.Get(time), np.int64)
        indices = _np(idx_attr.Get(time), np.int64)
        if counts.sum() != len(indices) or (len(indices) and (indices.min() < 0 or indices.max() >= len(points))):
            raise RuinkitError(f"{path}: faceVertexCounts/faceVertexIndices do not match its points")
        corner, tri_face = fan_triangulate(counts)
        groups = self._groups(prim, len(counts), tri_face)
        static = _StaticMesh(None if varying else points, indices, corner, tri_face, len(counts),
                             groups, None, {}, varying, tris=indices[corner].astype(np.int32))
        api = UsdGeom.PrimvarsAPI(prim)
        display = api.GetPrimvar("displayColor")
        if display and display.HasAuthoredValue():
            static.display_pv, static.display_varies = display, _time_varying(display.GetAttr())
        start, rate = (api.GetPrimvar(n.removeprefix("primvars:")) for n in moss_mask.MASK_NAMES)
        if start and rate and start.HasAuthoredValue() and rate.HasAuthoredValue():
            static.mask_pvs = (start, rate)
        for pv in api.GetPrimvars():
            if static.mask_pvs is not None or moss_mask.is_mask(pv.GetName()):
                continue
            if "moss" in pv.GetPrimvarName().lower() and pv.GetTypeName().scalarType in (
                    Sdf.ValueTypeNames.Float, Sdf.ValueTypeNames.Double):
                static.moss_pv, static.moss_varies = pv, _time_varying(pv.GetAttr())
                break
        moss_attr = prim.GetAttribute(MOSS_COLOR_ATTR)
        static.prim_moss = moss_attr.Get() if moss_attr and moss_attr.HasAuthoredValue() else None
        if not varying:
            self._static[path] = static
        static._points_now = points  # type: ignore[attr-defined]
        return static

    def _mesh_colors(self, prim: Usd.Prim, st: _StaticMesh, n_points: int, time, need_display: bool = True,
                     need_moss: bool = True) -> tuple[np.ndarray | None, np.ndarray | None, bool]:
        """(display colour per corner or None, moss coverage per corner or None, varies)."""
        colors = moss = None
        if st.display_pv is not None and need_display:
            values = _flattened(st.display_pv, time)
            if values is not None and len(values):
                colors = _corner_values(np.asarray(values, np.float32).reshape(-1, 3), st.display_pv.GetInterpolation(),
                                        st.face_indices, st.corner, st.tri_face, n_points, st.n_faces)
        if st.moss_pv is not None and need_moss:
            values = _flattened(st.moss_pv, time)
            if values is not None and len(values):
                moss = _corner_values(np.asarray(values, np.float32).reshape(-1, 1), st.moss_pv.GetInterpolation(),
                                      st.face_indices, st.corner, st.tri_face, n_points, st.n_faces)
        if st.mask_pvs is not None and need_moss:
            # the static mask per corner: (t, 3, 2) start and rate; coverage needs the year
            parts = []
            for pv in st.mask_pvs:
                values = _flattened(pv, time)
                parts.append(None if values is None or not len(values) else _corner_values(
                    np.asarray(values, np.float32).reshape(-1, 1), pv.GetInterpolation(), st.face_indices,
                    st.corner, st.tri_face, n_points, st.n_faces))
            if parts[0] is not None and parts[1] is not None:
                moss = np.concatenate(parts, axis=-1)
        return colors, moss, st.display_varies or st.moss_varies

    def _uvs(self, prim: Usd.Prim, st: _StaticMesh, name: str, n_points: int, time) -> np.ndarray | None:
        return self._corner_primvar(prim, st, name, 2, n_points, time)

    def _corner_primvar(self, prim: Usd.Prim, st: _StaticMesh, name: str, width: int, n_points: int,
                        time) -> np.ndarray | None:
        """A primvar's values per triangle corner, (t, 3, width), kept while the mesh is static."""
        key = (name, width)
        if key in st.uv_static:
            return st.uv_static[key]
        pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar(name)
        out = None
        if pv and pv.HasAuthoredValue():
            values = _flattened(pv, time)
            if values is not None and len(values) and np.size(values) % width == 0:
                out = _corner_values(np.asarray(values, np.float32).reshape(-1, width), pv.GetInterpolation(),
                                     st.face_indices, st.corner, st.tri_face, n_points, st.n_faces)
        if not st.varying:
            st.uv_static[key] = out
        return out

    def _mesh_pieces(self, prim: Usd.Prim, world: np.ndarray, time) -> list[MeshPiece]:
        """World-space pieces of one mesh: one per bound material (GeomSubsets split it).

        Colour: a texture (tinted by its ``scale``), else ``displayColor`` where it is
        time-sampled, read by the material or there is no material, else the diffuse colour.
        The moss coverage primvar tints what does not already show moss (time-sampled
        displayColor and baked, time-sampled textures do)."""
        st = self._mesh_static(prim, time)
        points_local = st.points if st.points is not None else st._points_now  # type: ignore[attr-defined]
        if not len(st.corner):
            return []
        n_points = len(points_local)
        mats = [self._material(m, time) for _, m in st.groups]
        if st.color_static is not None:
            (display, moss), varies = st.color_static, False
        else:
            # read only what the colours below use: baked textures show their moss already,
            # a time-sampled displayColor on untextured faces too
            untextured = [m for m in mats if not m.texture]
            need_display = bool(untextured)
            need_moss = not (all(m.texture and m.texture_baked for m in mats)
                             or (st.display_varies and st.display_pv is not None and len(untextured) == len(mats)))
            display, moss, varies = self._mesh_colors(prim, st, n_points, time, need_display, need_moss)
        tris = st.tris
        points = points_local @ world[:3, :3] + world[3, :3]
        pieces = []
        path = str(prim.GetPath())
        display_varies = display is not None and st.display_varies
        prim_moss = st.prim_moss
        for (mask, _), mat in zip(st.groups, mats):
            t = tris if mask is None else tris[mask]
            uv = None
            if mat.texture:
                uv = self._uvs(prim, st, mat.st_name, n_points, time)
                if uv is not None and mask is not None:
                    uv = uv[mask]
            texture = mat.texture if uv is not None else None
            if texture:
                base = np.broadcast_to(np.asarray(mat.tex_scale, np.float32), (len(t), 3, 3))
                blend = not mat.texture_baked
            elif display is not None and (display_varies or mat.uses_display or mat.path is None):
                base = display if mask is None else display[mask]
                blend = not display_varies
            elif mat.primvar and (pv := self._corner_primvar(prim, st, mat.primvar, 3, n_points, time)) is not None:
                base = pv if mask is None else pv[mask]  # another colour primvar the material reads
                blend = True
            else:
                base = np.broadcast_to(np.asarray(mat.diffuse, np.float32), (len(t), 3, 3))
                blend = True
            corner_moss = None
            if blend and moss is not None:
                m = moss if mask is None else moss[mask]
                if m.shape[-1] == 2:  # a static mask: coverage at the material's year
                    corner_moss = (moss_mask.coverage(m[..., 0], m[..., 1], mat.moss_year)
                                   if mat.moss_year is not None else None)
                else:
                    corner_moss = np.clip(m, 0.0, 1.0)[..., 0].astype(np.float32)
            moss_color = np.asarray(mat.moss_color if mat.moss_color is not None else
                                    (prim_moss if prim_moss is not None else DEFAULT_MOSS_COLOR), np.float32)
            name = path if len(st.groups) == 1 else f"{path}:{(mat.path or 'default').rsplit('/', 1)[-1]}"
            pieces.append(MeshPiece(name, points, t, np.asarray(base, np.float32), uv, texture, mat.path,
                                    mat.diffuse, mat.opacity, corner_moss=corner_moss, moss_color=moss_color,
                                    reads_display=bool(mat.uses_display and not texture)))
        if not varies and not st.varying and st.color_static is None:
            st.color_static = (display, moss)
        return pieces

    # curves ----------------------------------------------------------------------------------
    @staticmethod
    def _curves(prim: Usd.Prim, world: np.ndarray, time) -> CurveSet | None:
        curves = UsdGeom.BasisCurves(prim)
        points = _np(curves.GetPointsAttr().Get(time), np.float64, 3)
        counts = _np(curves.GetCurveVertexCountsAttr().Get(time), np.int64)
        if not len(points) or counts.sum() != len(points):
            return None
        widths = _np(curves.GetWidthsAttr().Get(time), np.float64)
        interp = curves.GetWidthsInterpolation()
        if len(widths) == len(points):
            w = widths
        elif len(widths) == len(counts) and interp == UsdGeom.Tokens.uniform:
            w = np.repeat(widths, counts)
        elif len(widths):
            w = np.full(len(points), widths[0])
        else:
            w = np.full(len(points), 0.01)
        scale = float(np.cbrt(abs(np.linalg.det(world[:3, :3])))) or 1.0
        mat = _read_material(UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()[0], time)
        base = np.asarray(mat.diffuse if mat.path else DEFAULT_CURVE_COLOR, np.float32)
        colors = np.broadcast_to(base, (len(points), 3))
        display = UsdGeom.PrimvarsAPI(prim).GetPrimvar("displayColor")
        if display and display.HasAuthoredValue():
            flat = _flattened(display, time)
            values = np.zeros((0, 3), np.float32) if flat is None else np.asarray(flat, np.float32).reshape(-1, 3)
            if len(values) == len(points):
                colors = values
            elif len(values) == len(counts):
                colors = np.repeat(values, counts, axis=0)
            elif len(values):
                colors = np.broadcast_to(values[0], (len(points), 3))
        return CurveSet(str(prim.GetPath()), points @ world[:3, :3] + world[3, :3], counts, w * scale,
                        np.asarray(colors, np.float32))

    # point instancers ------------------------------------------------------------------------
    def _prototype_pieces(self, proto: Usd.Prim, time) -> list[MeshPiece]:
        """Mesh pieces of one prototype in the prototype root's space (before its own xform)."""
        key = (str(proto.GetPath()),)
        if key in self._protos:
            return self._protos[key]
        cache = UsdGeom.XformCache(time)
        pieces = []
        for prim in Usd.PrimRange(proto, Usd.TraverseInstanceProxies()):
            if prim.IsA(UsdGeom.Mesh):
                rel = np.array(cache.ComputeRelativeTransform(prim, proto)[0], np.float64).reshape(4, 4) \
                    if prim != proto else np.eye(4)
                pieces.extend(self._mesh_pieces(prim, rel, time))
        self._protos[key] = pieces
        return pieces

    def _instances(self, prim: Usd.Prim, world: np.ndarray, time) -> list[InstanceSet]:
        inst = UsdGeom.PointInstancer(prim)
        proto_paths = inst.GetPrototypesRel().GetForwardedTargets()
        indices = _np(inst.GetProtoIndicesAttr().Get(time), np.int64)
        if not len(indices) or not proto_paths:
            return []
        xforms = inst.ComputeInstanceTransformsAtTime(time, time, UsdGeom.PointInstancer.IncludeProtoXform,
                                                      UsdGeom.PointInstancer.IgnoreMask)
        mats = np.array(xforms, np.float64).reshape(-1, 4, 4)
        if len(mats) != len(indices):
            raise RuinkitError(f"{prim.GetPath()}: PointInstancer arrays do not match its protoIndices")
        mask = inst.ComputeMaskAtTime(time)
        keep = np.asarray(mask, bool) if mask else np.ones(len(indices), bool)
        keep &= np.abs(np.linalg.det(mats[:, :3, :3])) > 1e-15  # leaves not grown yet
        colors = _instance_colors(inst, len(indices), time)
        sets = []
        for p, proto_path in enumerate(proto_paths):
            sel = keep & (indices == p)
            proto = self.stage.GetPrimAtPath(proto_path)
            if not sel.any() or not proto:
                continue
            m = mats[sel] @ world  # (k, 4, 4) row-vector convention
            for piece in self._prototype_pieces(proto, time):
                sets.append(InstanceSet(f"{prim.GetPath()}[{proto_path.name}/{Path(piece.path).name}]", piece, m,
                                        colors[sel] if colors is not None and piece.reads_display else None))
        return sets

    # lights ----------------------------------------------------------------------------------
    def _light(self, prim: Usd.Prim, world: np.ndarray) -> Light:
        direction = -world[2, :3]
        n = np.linalg.norm(direction)
        light = UsdLux.DistantLight(prim)
        color = light.GetColorAttr().Get() if light.GetColorAttr() else None
        return Light(direction / n if n else np.array([0.0, 0.0, -1.0]),
                     np.asarray(color if color is not None else (1, 1, 1), np.float32), str(prim.GetPath()))

    # the walk --------------------------------------------------------------------------------
    def _make_plan(self, tc) -> None:
        """One traversal: what to draw, and which ancestors' visibility varies over time.

        Prims that are invisible at all times, guides and proxies are left out for good;
        a prim whose visibility is time-sampled is checked again at every time code."""
        plan = []
        varying_vis: dict[str, Usd.Attribute] = {}
        stack: list[tuple[int, tuple]] = []  # (depth, varying-visibility ancestor paths)
        kinds: dict[str, tuple[bool, str | None]] = {}  # type name -> (imageable, what to draw)
        it = iter(Usd.PrimRange(self.stage.GetPseudoRoot(), Usd.TraverseInstanceProxies(Usd.PrimDefaultPredicate)))
        for prim in it:
            if prim.IsPseudoRoot():
                continue
            depth = prim.GetPath().pathElementCount
            while stack and stack[-1][0] >= depth:
                stack.pop()
            deps = stack[-1][1] if stack else ()
            type_name = prim.GetTypeName()
            if type_name not in kinds:
                kinds[type_name] = _kind_of(prim)
            imageable, kind = kinds[type_name]
            if imageable:
                if prim.GetAttribute("purpose").Get() in (UsdGeom.Tokens.guide, UsdGeom.Tokens.proxy):
                    it.PruneChildren()
                    continue
                vis_attr = prim.GetAttribute("visibility")
                if vis_attr.GetResolveInfo().GetSource() in (Usd.ResolveInfoSourceFallback,
                                                               Usd.ResolveInfoSourceNone):
                    pass  # not authored: inherited
                elif _time_varying(vis_attr):
                    varying_vis[str(prim.GetPath())] = vis_attr
                    deps = deps + (str(prim.GetPath()),)
                elif vis_attr.Get(tc) == UsdGeom.Tokens.invisible:
                    it.PruneChildren()
                    continue
            stack.append((depth, deps))
            if kind is not None:
                plan.append((kind, prim, deps))
                if kind == "instancer":
                    it.PruneChildren()
        self._plan, self._varying_vis = plan, varying_vis
        from ruinkit.preview.mesh_batch import MeshBatch

        self._batch = MeshBatch([prim for kind, prim, _ in plan if kind == "mesh"], tc)

    def read(self, time: float) -> SceneData:
        """Everything visible at ``time`` (a USD time code)."""
        tc = Usd.TimeCode(time)
        if self._plan is None:
            self._make_plan(tc)
        hidden = {p for p, attr in self._varying_vis.items() if attr.Get(tc) == UsdGeom.Tokens.invisible}
        cache = UsdGeom.XformCache(tc)
        data = SceneData(float(time), up_axis=self.up_axis)
        batch = self._batch
        meshes: list = []  # per mesh prim in plan order: its pieces, or its index in the batch
        batch_worlds = np.tile(np.eye(4), (len(batch.prims), 1, 1))
        for kind, prim, deps in self._plan:
            if deps and hidden.intersection(deps):
                continue
            if kind == "light" and data.light is not None:
                continue
            world = np.array(cache.GetLocalToWorldTransform(prim), np.float64).reshape(4, 4)
            if kind == "mesh":
                i = batch.index.get(str(prim.GetPath()))
                if i is None:
                    meshes.append(self._mesh_pieces(prim, world, tc))
                else:
                    batch_worlds[i] = world
                    meshes.append(i)
            elif kind == "instancer":
                data.instances.extend(self._instances(prim, world, tc))
            elif kind == "curves":
                c = self._curves(prim, world, tc)
                if c is not None:
                    data.curves.append(c)
            else:
                data.light = self._light(prim, world)
        wanted = [m for m in meshes if isinstance(m, int)]
        batched = batch.pieces(self, batch_worlds, wanted, tc) if wanted else []
        for m in meshes:
            data.meshes.extend(batched[m] if isinstance(m, int) else m)
        return data


def _instance_colors(inst: UsdGeom.PointInstancer, n: int, time) -> np.ndarray | None:
    """(n, 3) float32 per-instance displayColor of a PointInstancer (vertex or varying
    interpolation, one value per instance), or None."""
    pv = UsdGeom.PrimvarsAPI(inst.GetPrim()).GetPrimvar("displayColor")
    if not pv or not pv.HasAuthoredValue() or pv.GetInterpolation() not in (UsdGeom.Tokens.vertex,
                                                                           UsdGeom.Tokens.varying):
        return None
    values = _flattened(pv, time)
    if values is None or len(values) != n:
        return None
    return np.asarray(values, np.float32).reshape(n, 3)


def _kind_of(prim: Usd.Prim) -> tuple[bool, str | None]:
    """(is it imageable, what the reader draws of it: mesh, instancer, curves, light or None)."""
    for schema, kind in ((UsdGeom.PointInstancer, "instancer"), (UsdGeom.Mesh, "mesh"),
                         (UsdGeom.BasisCurves, "curves"), (UsdLux.DistantLight, "light")):
        if prim.IsA(schema):
            return bool(UsdGeom.Imageable(prim)), kind
    return bool(UsdGeom.Imageable(prim)), None


def find_camera(stage: Usd.Stage, path: str) -> UsdGeom.Camera:
    """The UsdGeom.Camera at ``path``, or a clear error naming what is there instead."""
    try:
        sdf_path = Sdf.Path(path)
    except Exception:
        sdf_path = None
    prim = stage.GetPrimAtPath(sdf_path) if sdf_path is not None and sdf_path.IsAbsolutePath() else None
    if not prim:
        cams = [str(p.GetPath()) for p in stage.Traverse() if p.IsA(UsdGeom.Camera)]
        hint = f"; cameras in the scene: {', '.join(cams[:5])}" if cams else "; the scene has no cameras"
        raise RuinkitError(f"camera {path!r} not found{hint}")
    if not prim.IsA(UsdGeom.Camera):
        raise RuinkitError(f"{path} is a {prim.GetTypeName() or 'typeless prim'}, not a UsdGeom.Camera")
    return UsdGeom.Camera(prim)


def camera_at(camera: UsdGeom.Camera, time: float) -> tuple[np.ndarray, float, float, float, tuple[float, float]]:
    """(world (4, 4) row-vector matrix, horizontal aperture, vertical aperture, focal length, clipping)."""
    gf: Gf.Camera = camera.GetCamera(Usd.TimeCode(time))
    world = np.array(gf.transform, np.float64).reshape(4, 4)
    clip = gf.clippingRange
    return world, gf.horizontalAperture, gf.verticalAperture, gf.focalLength, (clip.min, clip.max)
