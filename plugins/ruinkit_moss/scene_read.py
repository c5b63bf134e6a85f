"""Reading what moss needs from the composed stage: meshes, colours, UVs and materials.

Everything here reads with Usd and returns plain data; nothing is authored.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pxr import Sdf, Usd, UsdGeom, UsdShade

from ruinkit.arrays import transform_points, world_matrix
from ruinkit_moss.coverage import fan_triangulate, vertex_normals


@dataclass
class MeshGeometry:
    """A mesh read once: its topology and its world-space pose at one time."""

    points_local: np.ndarray  # (n, 3) float64
    face_counts: np.ndarray  # (f,) int64
    face_indices: np.ndarray  # (sum counts,) int64
    triangles: np.ndarray  # (t, 3) int64, into points
    corners: np.ndarray  # (t, 3) int64, into face_indices (face-vertex positions)
    tri_face: np.ndarray  # (t,) int64
    left_handed: bool


def piece_geometry(st, i: int) -> MeshGeometry:
    """Piece ``i`` of the core's reader (:class:`ruinkit.standing.Standing`) as a MeshGeometry
    (the same fan triangulation; nothing read again)."""
    counts, indices = st.piece_faces(i)
    rows = slice(int(st.tri_start[i]), int(st.tri_start[i + 1]))  # a piece's triangles are one run of rows
    return MeshGeometry(st.piece_points(i), counts, indices, st.tri[rows] - st.point_start[i],
                        st.tri_corner[rows] - st.index_start[i], st.tri_face[rows], bool(st.left_handed[i]))


def read_geometry(prim: Usd.Prim, time: Usd.TimeCode) -> MeshGeometry:
    """Points, faces and a fan triangulation of a mesh, validated (ValueError when broken)."""
    mesh = UsdGeom.Mesh(prim)
    points = np.asarray(mesh.GetPointsAttr().Get(time) or [], dtype=np.float64).reshape(-1, 3)
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(time) or [], dtype=np.int64)
    indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(time) or [], dtype=np.int64)
    if counts.sum() != len(indices) or (len(indices) and (indices.min() < 0 or indices.max() >= len(points))):
        raise ValueError("faceVertexCounts/faceVertexIndices do not match its points")
    if (counts < 0).any():
        raise ValueError("negative faceVertexCounts")
    tris, corners = fan_triangulate(counts, indices)
    ntri = np.maximum(np.where(counts >= 3, counts, 0) - 2, 0)
    tri_face = np.repeat(np.arange(len(counts)), ntri)
    left = mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded
    return MeshGeometry(points, counts, indices, tris, corners, tri_face, bool(left))


def world_pose(prim: Usd.Prim, geom: MeshGeometry, time: Usd.TimeCode,
               matrix: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(world points (n, 3), unit vertex normals (n, 3), world matrix (4, 4)) at ``time``
    (or placed by ``matrix`` when it is given)."""
    m = world_matrix(prim, time) if matrix is None else matrix
    pts = transform_points(geom.points_local, m)
    nrm = vertex_normals(pts, geom.triangles)
    if geom.left_handed:
        nrm = -nrm
    if np.linalg.det(m[:3, :3]) < 0:  # a mirroring transform flips the winding
        nrm = -nrm
    return pts, nrm, m


def to_vertex(values: np.ndarray, interpolation: str, geom: MeshGeometry) -> np.ndarray | None:
    """A primvar's flattened values as one value per point (averaged where needed).

    values : (m, c) float. Returns (n, c) or None when the sizes do not fit.
    """
    n = len(geom.points_local)
    values = np.asarray(values, dtype=np.float64)
    if values.ndim == 1:
        values = values[:, None]
    if interpolation == UsdGeom.Tokens.constant and len(values) >= 1:
        return np.repeat(values[:1], n, axis=0)
    if interpolation in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying) and len(values) == n:
        return values
    if interpolation == UsdGeom.Tokens.uniform and len(values) == len(geom.face_counts):
        per_corner = np.repeat(values, geom.face_counts, axis=0)
    elif interpolation == UsdGeom.Tokens.faceVarying and len(values) == len(geom.face_indices):
        per_corner = values
    else:
        return None
    acc = np.zeros((n, values.shape[1]))
    for c in range(values.shape[1]):
        acc[:, c] = np.bincount(geom.face_indices, weights=per_corner[:, c], minlength=n)
    num = np.bincount(geom.face_indices, minlength=n).astype(np.float64)
    fallback = values.mean(axis=0, keepdims=True)
    return np.where(num[:, None] > 0, acc / np.maximum(num[:, None], 1), fallback)


def corner_values(values: np.ndarray, interpolation: str, geom: MeshGeometry) -> np.ndarray | None:
    """A primvar's values at the triangle corners: (t, 3, c), or None when it cannot be."""
    values = np.asarray(values, dtype=np.float64)
    if values.ndim == 1:
        values = values[:, None]
    if interpolation in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying) and len(values) == len(geom.points_local):
        return values[geom.triangles]
    if interpolation == UsdGeom.Tokens.faceVarying and len(values) == len(geom.face_indices):
        return values[geom.corners]
    if interpolation == UsdGeom.Tokens.uniform and len(values) == len(geom.face_counts):
        return np.repeat(values[geom.tri_face][:, None, :], 3, axis=1)
    return None


def read_primvar(prim: Usd.Prim, name: str, time: Usd.TimeCode):
    """(flattened values as numpy, interpolation) of primvar ``name``, or (None, None)."""
    pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar(name)
    if not pv or not pv.HasValue():
        return None, None
    value = pv.ComputeFlattened(time)
    if value is None or len(value) == 0:
        return None, None
    return np.asarray(value, dtype=np.float64), str(pv.GetInterpolation())


@dataclass
class BaseLook:
    """What a base material looks like, as far as a UsdPreviewSurface tells."""

    path: str | None
    color: tuple[float, float, float] = (0.5, 0.5, 0.5)
    roughness: float = 0.7
    texture: str | None = None  # absolute path of the diffuse texture, resolved or computed
    texture_asset: str | None = None  # the asset path as authored
    texture_found: bool = False
    st_name: str = "st"
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)  # UsdUVTexture scale and bias on rgb
    bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    color_space: str = "auto"
    notes: list[str] = field(default_factory=list)


def _source(inp: UsdShade.Input):
    if not inp or not inp.HasConnectedSource():
        return None
    sources = inp.GetConnectedSources()[0]
    return sources[0].source if sources else None


def _asset_abs(attr: Usd.Attribute, asset: Sdf.AssetPath) -> str | None:
    if asset.resolvedPath:
        return asset.resolvedPath
    if not asset.path:
        return None
    for spec in attr.GetPropertyStack(Usd.TimeCode.Default()):
        layer = spec.layer
        if layer and not layer.anonymous:
            return os.path.normpath(layer.ComputeAbsolutePath(asset.path))
    return asset.path if os.path.isabs(asset.path) else None


def read_look(material: UsdShade.Material | None) -> BaseLook:
    """The colour, roughness and diffuse texture of a material's UsdPreviewSurface."""
    if material is None or not material.GetPrim().IsValid():
        return BaseLook(None)
    look = BaseLook(str(material.GetPath()))
    shader = material.ComputeSurfaceSource()[0]
    if not shader or not shader.GetPrim().IsValid():
        return look
    diffuse = shader.GetInput("diffuseColor") or shader.GetInput("base_color")
    rough = shader.GetInput("roughness") or shader.GetInput("specular_roughness")
    if rough and not rough.HasConnectedSource() and rough.Get() is not None:
        look.roughness = float(rough.Get())
    if not diffuse:
        return look
    src = _source(diffuse)
    if src is None:
        value = diffuse.Get()
        if value is not None:
            look.color = tuple(float(v) for v in value)[:3]
        return look
    tex = UsdShade.Shader(src.GetPrim())
    file_in = tex.GetInput("file")
    if not file_in:
        return look
    fallback = tex.GetInput("fallback")
    if fallback and fallback.Get() is not None:
        look.color = tuple(float(v) for v in fallback.Get())[:3]
    for name in ("scale", "bias"):
        inp = tex.GetInput(name)
        if inp and inp.Get() is not None:
            setattr(look, name, tuple(float(v) for v in inp.Get())[:3])
    space = tex.GetInput("sourceColorSpace")
    if space and space.Get():
        look.color_space = str(space.Get())
    asset = file_in.Get()
    if isinstance(asset, Sdf.AssetPath) and asset.path:
        look.texture_asset = asset.path
        look.texture = _asset_abs(file_in.GetAttr(), asset)
        look.texture_found = bool(look.texture and Path(look.texture).is_file())
    st_src = _source(tex.GetInput("st")) if tex.GetInput("st") else None
    if st_src is not None:
        reader = UsdShade.Shader(st_src.GetPrim())
        var = reader.GetInput("varname")
        if var and var.Get():
            look.st_name = str(var.Get())
    return look
