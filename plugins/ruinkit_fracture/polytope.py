"""Convex polyhedra as vertex arrays and face loops, clipped by half-spaces.

A polytope is ``(V, faces, labels)``: V (n, 3) float, faces a list of vertex-index loops
wound counter-clockwise seen from outside, labels one int per face. Labels >= 0 name the
source triangle a face lies on (exterior faces); labels < 0 are cut faces, ``-(j + 1)``
for the Voronoi neighbour ``j`` whose bisector made them. Clipping keeps the labels, so
exterior faces can take their UVs and normals from the source and cut faces know their
neighbour.
"""

from __future__ import annotations

import math

import numpy as np


def clip(V: np.ndarray, faces: list, labels: list, normal: np.ndarray, offset: float,
         label: int, eps: float):
    """Keep the part of the polytope where ``normal . x <= offset``.

    Returns the clipped ``(V, faces, labels)`` (the cap face gets ``label``), the input
    unchanged when the plane misses it, or None when nothing of positive volume is left.
    """
    dist = V @ normal - offset
    outside = dist > eps
    if not outside.any():
        return V, faces, labels
    inside = dist < -eps
    if not inside.any():
        return None
    dl = dist.tolist()
    out_l = outside.tolist()
    in_l = inside.tolist()
    out_set = {i for i, o in enumerate(out_l) if o}
    in_set = {i for i, o in enumerate(in_l) if o}
    extra: list = []
    cache: dict = {}
    nv = len(V)
    Vl = None
    new_faces, new_labels = [], []
    on_plane: set = set()
    for f, lab in zip(faces, labels):
        if out_set.isdisjoint(f):
            new_faces.append(f)
            new_labels.append(lab)
            on_plane.update(i for i in f if i not in in_set)
            continue
        if in_set.isdisjoint(f):
            continue
        res = []
        m = len(f)
        for k in range(m):
            a = f[k]
            b = f[k + 1] if k + 1 < m else f[0]
            if not out_l[a]:
                res.append(a)
                if not in_l[a]:
                    on_plane.add(a)
            if (in_l[a] and out_l[b]) or (out_l[a] and in_l[b]):
                key = (a, b) if a < b else (b, a)
                idx = cache.get(key)
                if idx is None:
                    da, db = dl[a], dl[b]
                    t = da / (da - db)
                    if Vl is None:
                        Vl = V.tolist()
                    pa, pb = Vl[a], Vl[b]
                    extra.append((pa[0] + t * (pb[0] - pa[0]), pa[1] + t * (pb[1] - pa[1]),
                                  pa[2] + t * (pb[2] - pa[2])))
                    idx = nv + len(extra) - 1
                    cache[key] = idx
                    on_plane.add(idx)
                res.append(idx)
        if len(res) >= 3:
            new_faces.append(res)
            new_labels.append(lab)
    if extra:
        V = np.vstack([V, np.asarray(extra)])
    if len(on_plane) >= 3:
        cap = sorted(on_plane)
        P = V[cap]
        c = P.sum(axis=0) / len(P)  # P.mean(axis=0), without its per-call overhead
        u = _perpendicular(normal)
        w = np.array([normal[1] * u[2] - normal[2] * u[1], normal[2] * u[0] - normal[0] * u[2],
                      normal[0] * u[1] - normal[1] * u[0]])
        ang = np.arctan2((P - c) @ w, (P - c) @ u)
        loop = [cap[i] for i in np.argsort(ang, kind="stable")]
        # a face already lying in the plane (all of its vertices on it) is the cap itself
        exists = any(on_plane.issuperset(f) for f in new_faces)
        if not exists:
            new_faces.append(loop)
            new_labels.append(label)
    if len(new_faces) < 4:
        return None
    return V, new_faces, new_labels


def _perpendicular(n: np.ndarray) -> np.ndarray:
    x, y, z = float(n[0]), float(n[1]), float(n[2])
    u = (0.0, z, -y) if abs(x) < 0.9 else (-z, 0.0, x)  # n x (1,0,0) or n x (0,1,0)
    length = math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
    return np.array(u) / length


def compact(V: np.ndarray, faces: list) -> tuple[np.ndarray, list]:
    """Drop unreferenced vertices and renumber the loops."""
    used = sorted({i for f in faces for i in f})
    remap = {old: new for new, old in enumerate(used)}
    return V[used], [[remap[i] for i in f] for f in faces]


def fan(faces: list) -> tuple[np.ndarray, np.ndarray]:
    """Fan-triangulate convex loops: (t, 3) vertex indices and (t,) owning face."""
    tris, owner = [], []
    for k, f in enumerate(faces):
        for j in range(1, len(f) - 1):
            tris.append((f[0], f[j], f[j + 1]))
            owner.append(k)
    return np.asarray(tris, dtype=np.int64).reshape(-1, 3), np.asarray(owner, dtype=np.int64)


def mass_properties(V: np.ndarray, faces: list) -> tuple[float, np.ndarray]:
    """Volume and centroid of a closed polyhedron with outward-wound faces."""
    tris, _ = fan(faces)
    return mass_properties_tris(V, tris)


def mass_properties_tris(V: np.ndarray, tris: np.ndarray) -> tuple[float, np.ndarray]:
    if len(tris) == 0:
        return 0.0, np.zeros(3)
    ref = V.mean(axis=0)
    a, b, c = V[tris[:, 0]] - ref, V[tris[:, 1]] - ref, V[tris[:, 2]] - ref
    vol6 = np.einsum("ij,ij->i", a, np.cross(b, c))
    volume = float(vol6.sum() / 6.0)
    if abs(volume) < 1e-300:
        return 0.0, ref
    centroid = ref + (vol6[:, None] * (a + b + c)).sum(axis=0) / (4.0 * vol6.sum())
    return volume, centroid


def face_areas(V: np.ndarray, faces: list) -> np.ndarray:
    out = np.zeros(len(faces))
    for k, f in enumerate(faces):
        P = V[f]
        out[k] = 0.5 * np.linalg.norm(np.cross(P[1:-1] - P[0], P[2:] - P[0]).sum(axis=0))
    return out


def box(lo: np.ndarray, hi: np.ndarray, label: int = -10**9):
    """An axis-aligned box polytope (all faces labelled ``label``)."""
    V = np.array([[lo[0], lo[1], lo[2]], [hi[0], lo[1], lo[2]], [hi[0], hi[1], lo[2]], [lo[0], hi[1], lo[2]],
                  [lo[0], lo[1], hi[2]], [hi[0], lo[1], hi[2]], [hi[0], hi[1], hi[2]], [lo[0], hi[1], hi[2]]],
                 dtype=np.float64)
    faces = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [2, 3, 7, 6], [1, 2, 6, 5], [0, 4, 7, 3]]
    return V, faces, [label] * 6


__all__ = ["clip", "compact", "fan", "mass_properties", "mass_properties_tris", "face_areas", "box"]
