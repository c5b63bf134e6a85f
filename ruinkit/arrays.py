"""USD <-> numpy conversion of meshes, in one place.

Every function returns plain arrays; shapes are documented the trimesh way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pxr import Gf, Usd, UsdGeom, Vt


@dataclass(frozen=True)
class MeshArrays:
    """A mesh read from USD.

    points : (n, 3) float64, in the requested space
    face_counts : (f,) int32
    face_indices : (sum(face_counts),) int32
    triangles : (t, 3) int32, fan-free triangulation (concave n-gons handled)
    tri_face : (t,) int32, the face each triangle came from
    """

    path: str
    points: np.ndarray
    face_counts: np.ndarray
    face_indices: np.ndarray
    triangles: np.ndarray
    tri_face: np.ndarray


def matrix_to_numpy(m: Gf.Matrix4d) -> np.ndarray:
    """(4, 4) float64 in USD's row-vector convention: ``p_world = p @ M[:3, :3] + M[3, :3]``."""
    return np.array(m, dtype=np.float64).reshape(4, 4)


def transform_points(points: np.ndarray, m: np.ndarray) -> np.ndarray:
    return points @ m[:3, :3] + m[3, :3]


def world_matrix(prim: Usd.Prim, time=Usd.TimeCode.Default()) -> np.ndarray:
    return matrix_to_numpy(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(time))


def triangulate(points: np.ndarray, face_counts: np.ndarray, face_indices: np.ndarray):
    """Triangulate polygons; concave n-gons by ear clipping in their best-fit plane.

    Returns (triangles (t, 3) int32, tri_face (t,) int32), ordered by face. Faces with fewer
    than three vertices are dropped; triangles and convex quads take a vectorised path.
    """
    counts = np.asarray(face_counts, dtype=np.int64)
    indices = np.asarray(face_indices, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]) if len(counts) else np.zeros(0, np.int64)
    tris, owner = [], []
    tri_mask = counts == 3
    if tri_mask.any():
        s = starts[tri_mask]
        tris.append(np.stack([indices[s], indices[s + 1], indices[s + 2]], axis=1))
        owner.append(np.nonzero(tri_mask)[0])
    quad = counts == 4
    if quad.any():
        q_faces = np.nonzero(quad)[0]
        q = indices[starts[q_faces][:, None] + np.arange(4)]
        convex = _convex_quads(points, q)
        if convex.any():
            qc = q[convex]
            tris.append(np.concatenate([qc[:, [0, 1, 2]], qc[:, [0, 2, 3]]]))
            owner.append(np.concatenate([q_faces[convex], q_faces[convex]]))
        ngons = np.concatenate([q_faces[~convex], np.nonzero(counts > 4)[0]])
    else:
        ngons = np.nonzero(counts > 4)[0]
    for face in np.sort(ngons):
        loop = indices[starts[face]: starts[face] + counts[face]]
        local = _ear_clip(points[loop])
        if len(local):
            tris.append(loop[local])
            owner.append(np.full(len(local), face))
    if not tris:
        return np.zeros((0, 3), np.int32), np.zeros(0, np.int32)
    tri = np.concatenate(tris).astype(np.int32)
    own = np.concatenate(owner).astype(np.int32)
    order = np.argsort(own, kind="stable")
    return tri[order], own[order]


def _convex_quads(points: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(k,) bool: quads whose four corners all turn the same way about their normal (and
    are finite and not degenerate), which a diagonal splits into two proper triangles."""
    p = points[q]  # (k, 4, 3)
    normal = np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 1])
    edges = np.roll(p, -1, axis=1) - p
    turns = np.einsum("kij,kj->ki", np.cross(edges, np.roll(edges, -1, axis=1)), normal)
    with np.errstate(invalid="ignore"):
        return np.isfinite(turns).all(axis=1) & (turns > 0).all(axis=1)


def _ear_clip(loop_points: np.ndarray) -> np.ndarray:
    """Ear clipping of one polygon; returns (k, 3) indices into the loop."""
    n = len(loop_points)
    if n < 3 or not np.isfinite(loop_points).all():
        return np.zeros((0, 3), np.int64)
    # Newell normal, then project to 2D
    p = loop_points
    q = np.roll(p, -1, axis=0)
    normal = np.array([np.sum((p[:, 1] - q[:, 1]) * (p[:, 2] + q[:, 2])),
                       np.sum((p[:, 2] - q[:, 2]) * (p[:, 0] + q[:, 0])),
                       np.sum((p[:, 0] - q[:, 0]) * (p[:, 1] + q[:, 1]))])
    length = np.linalg.norm(normal)
    if length == 0:
        return np.array([[0, i, i + 1] for i in range(1, n - 1)], dtype=np.int64)
    normal /= length
    axis = np.argmax(np.abs(normal))
    keep = [i for i in range(3) if i != axis]
    uv = p[:, keep]
    if normal[axis] < 0:
        uv = uv[:, ::-1]
    remaining = list(range(n))
    out = []
    guard = 0
    while len(remaining) > 3 and guard < n * n:
        guard += 1
        m = len(remaining)
        for k in range(m):
            a, b, c = remaining[k - 1], remaining[k], remaining[(k + 1) % m]
            if _cross2(uv[a], uv[b], uv[c]) <= 0:
                continue
            others = [r for r in remaining if r not in (a, b, c)]
            if others and _any_inside(uv[others], uv[a], uv[b], uv[c]):
                continue
            out.append((a, b, c))
            remaining.pop(k)
            break
        else:  # no ear found (degenerate polygon): fan the rest
            break
    for k in range(1, len(remaining) - 1):
        out.append((remaining[0], remaining[k], remaining[k + 1]))
    return np.array(out, dtype=np.int64)


def _cross2(a, b, c) -> float:
    return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])


def _any_inside(pts, a, b, c) -> bool:
    """Whether any point lies in the CCW triangle abc or on its edges (vertices equal to a
    corner do not count: they are the same vertex repeated)."""
    def side(p, q):
        return (q[0] - p[0]) * (pts[:, 1] - p[1]) - (q[1] - p[1]) * (pts[:, 0] - p[0])

    inside = (side(a, b) >= 0) & (side(b, c) >= 0) & (side(c, a) >= 0)
    for corner in (a, b, c):
        inside &= ~((pts[:, 0] == corner[0]) & (pts[:, 1] == corner[1]))
    return bool(inside.any())


def read_mesh(prim: Usd.Prim, time=Usd.TimeCode.Default(), space: str = "world") -> MeshArrays:
    """Points, faces and triangles of a UsdGeom.Mesh, in ``world`` or ``local`` space."""
    mesh = UsdGeom.Mesh(prim)
    points = np.asarray(mesh.GetPointsAttr().Get(time) or [], dtype=np.float64).reshape(-1, 3)
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(time) or [], dtype=np.int32)
    indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(time) or [], dtype=np.int32)
    if space == "world" and len(points):
        points = transform_points(points, world_matrix(prim, time))
    if counts.sum() != len(indices) or (len(indices) and (indices.min() < 0 or indices.max() >= len(points))):
        raise ValueError(f"{prim.GetPath()}: faceVertexCounts/faceVertexIndices do not match its points")
    tris, owner = triangulate(points, counts, indices)
    return MeshArrays(str(prim.GetPath()), points, counts, indices, tris, owner)


def vec3f_array(a: np.ndarray) -> Vt.Vec3fArray:
    return Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(a, dtype=np.float32).reshape(-1, 3))


def vec2f_array(a: np.ndarray) -> Vt.Vec2fArray:
    return Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(a, dtype=np.float32).reshape(-1, 2))


def int_array(a: np.ndarray) -> Vt.IntArray:
    return Vt.IntArray.FromNumpy(np.ascontiguousarray(a, dtype=np.int32).ravel())


def float_array(a: np.ndarray) -> Vt.FloatArray:
    return Vt.FloatArray.FromNumpy(np.ascontiguousarray(a, dtype=np.float32).ravel())


def quatf_array(a: np.ndarray) -> Vt.QuatfArray:
    """(n, 4) float as (w, x, y, z) rows -> VtQuatfArray."""
    a = np.asarray(a, dtype=np.float32).reshape(-1, 4)
    return Vt.QuatfArray([Gf.Quatf(float(q[0]), float(q[1]), float(q[2]), float(q[3])) for q in a])
