"""Contacts between fragments of different pieces or parts of one building.

Fragments cut from one convex piece know their neighbours by construction (shared cut
faces, see :mod:`core`). Touching solids and parts (a wall standing on a floor, the bench
buildings' coplanar boxes) are found here: faces whose planes coincide with opposite
normals, within a gap tolerance, are paired through a KD-tree on (normal, offset), and the
contact area is the area of the overlap of the two convex faces in that plane.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def face_table(frags_world: list, select) -> dict:
    """Faces of many fragments as flat arrays.

    frags_world : list of (points (n, 3) world, face_counts, face_indices, mask (f,) bool)
    Returns dict with normal (F, 3), offset (F,), owner (F,), lo/hi (F, 3), and the loops.
    """
    normals, offsets, owners, los, his, loops = [], [], [], [], [], []
    for k, (P, counts, idx, mask) in enumerate(frags_world):
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        for f in np.nonzero(mask)[0]:
            loop = P[idx[starts[f]: starts[f] + counts[f]]]
            n = np.cross(loop[1:-1] - loop[0], loop[2:] - loop[0]).sum(axis=0)
            ln = np.linalg.norm(n)
            if ln <= 0:
                continue
            n = n / ln
            normals.append(n)
            offsets.append(float(n @ loop.mean(axis=0)))
            owners.append(k)
            los.append(loop.min(axis=0))
            his.append(loop.max(axis=0))
            loops.append(loop)
    if not normals:
        return {}
    return {"normal": np.array(normals), "offset": np.array(offsets), "owner": np.array(owners),
            "lo": np.array(los), "hi": np.array(his), "loops": loops}


def plane_contacts(table: dict, gap: float, angle: float = 2e-3) -> dict:
    """Pairs of fragments with facing coplanar faces: {(i, j): area}, i < j."""
    if not table:
        return {}
    n, d = table["normal"], table["offset"]
    w = gap / angle
    X = np.hstack([n * w, d[:, None]])
    Y = np.hstack([-n * w, -d[:, None]])
    tree = cKDTree(X)
    hits = tree.query_ball_point(Y, r=gap * 1.5)
    owner = table["owner"]
    lo, hi = table["lo"], table["hi"]
    out: dict = {}
    for i, js in enumerate(hits):
        for j in js:
            if j <= i or owner[i] == owner[j]:
                continue
            if (lo[i] > hi[j] + gap).any() or (lo[j] > hi[i] + gap).any():
                continue
            a = overlap_area(table["loops"][i], table["loops"][j], n[i])
            if a > 0:
                key = (int(min(owner[i], owner[j])), int(max(owner[i], owner[j])))
                out[key] = out.get(key, 0.0) + a
    return out


def overlap_area(A: np.ndarray, B: np.ndarray, normal: np.ndarray) -> float:
    """Area of the overlap of two convex planar loops (B faces the other way) projected on A's plane."""
    a = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(a, normal)
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    o = A[0]
    A2 = np.stack([(A - o) @ u, (A - o) @ v], axis=1)
    B2 = np.stack([(B - o) @ u, (B - o) @ v], axis=1)[::-1]  # counter-clockwise in A's frame
    poly = B2
    m = len(A2)
    for k in range(m):
        p, q = A2[k], A2[(k + 1) % m]
        e = q - p
        side = e[0] * (poly[:, 1] - p[1]) - e[1] * (poly[:, 0] - p[0])  # >= 0 inside (left)
        if (side >= 0).all():
            continue
        if (side <= 0).all():
            return 0.0
        out = []
        nn = len(poly)
        for i in range(nn):
            j = (i + 1) % nn
            si, sj = side[i], side[j]
            if si >= 0:
                out.append(poly[i])
            if (si >= 0) != (sj >= 0):
                t = si / (si - sj)
                out.append(poly[i] + t * (poly[j] - poly[i]))
        if len(out) < 3:
            return 0.0
        poly = np.asarray(out)
    x, y = poly[:, 0], poly[:, 1]
    return max(0.0, float(0.5 * (x @ np.roll(y, -1) - y @ np.roll(x, -1))))
