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


def face_table(frags_world: list, select=None) -> dict:
    """Faces of many fragments as flat arrays.

    frags_world : list of (points (n, 3) world, face_counts, face_indices, mask (f,) bool)
    Returns dict with normal (F, 3) unit, offset (F,), owner (F,), lo/hi (F, 3) and loops.
    """
    P_all, idx_all, counts_all, owner_all, mask_all = [], [], [], [], []
    base = 0
    for k, (P, counts, idx, mask) in enumerate(frags_world):
        P_all.append(P)
        idx_all.append(np.asarray(idx, np.int64) + base)
        counts_all.append(np.asarray(counts, np.int64))
        owner_all.append(np.full(len(counts), k))
        mask_all.append(np.asarray(mask, bool))
        base += len(P)
    if not P_all:
        return {}
    P = np.concatenate(P_all)
    idx = np.concatenate(idx_all)
    counts = np.concatenate(counts_all)
    owner = np.concatenate(owner_all)
    mask = np.concatenate(mask_all)
    nf = len(counts)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    corner_face = np.repeat(np.arange(nf), counts)
    nxt = np.arange(len(idx)) + 1
    nxt[starts + counts - 1] = starts
    A, B = P[idx], P[idx[nxt]]
    newell = np.stack([(A[:, 1] - B[:, 1]) * (A[:, 2] + B[:, 2]),
                       (A[:, 2] - B[:, 2]) * (A[:, 0] + B[:, 0]),
                       (A[:, 0] - B[:, 0]) * (A[:, 1] + B[:, 1])], axis=1)
    normal = np.zeros((nf, 3))
    np.add.at(normal, corner_face, newell)
    ln = np.linalg.norm(normal, axis=1)
    cen = np.zeros((nf, 3))
    np.add.at(cen, corner_face, A)
    cen /= counts[:, None]
    lo = np.full((nf, 3), np.inf)
    hi = np.full((nf, 3), -np.inf)
    np.minimum.at(lo, corner_face, A)
    np.maximum.at(hi, corner_face, A)
    sel = mask & (ln > 0)
    faces = np.nonzero(sel)[0]
    normal = normal[faces] / ln[faces, None]
    offset = np.einsum("ij,ij->i", normal, cen[faces])
    return {"normal": normal, "offset": offset, "owner": owner[faces], "lo": lo[faces], "hi": hi[faces],
            "P": P, "idx": idx, "starts": starts[faces], "counts": counts[faces]}


def _loop(table: dict, f: int) -> np.ndarray:
    s = table["starts"][f]
    return table["P"][table["idx"][s:s + table["counts"][f]]]


def plane_contacts(table: dict, gap: float, angle: float = 2e-3) -> dict:
    """Pairs of fragments with facing coplanar faces: {(i, j): area}, i < j."""
    if not table or len(table["normal"]) == 0:
        return {}
    n, d = table["normal"], table["offset"]
    w = gap / angle
    X = np.hstack([n * w, d[:, None]])
    Y = np.hstack([-n * w, -d[:, None]])
    pairs = cKDTree(X).sparse_distance_matrix(cKDTree(Y), gap * 1.5, output_type="ndarray")
    if len(pairs) == 0:
        return {}
    i, j = pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)
    owner = table["owner"]
    lo, hi = table["lo"], table["hi"]
    keep = (i < j) & (owner[i] != owner[j])
    ov = np.minimum(hi[i], hi[j]) - np.maximum(lo[i], lo[j])
    keep &= (ov > -gap).all(axis=1)
    # faces that only meet along an edge overlap in at most one direction of their plane
    span = np.maximum(hi[i] - lo[i], hi[j] - lo[j]).max(axis=1)
    keep &= (ov > 1e-9 * span[:, None]).sum(axis=1) >= 2
    i, j = i[keep], j[keep]
    order = np.lexsort((j, i))
    out: dict = {}
    for a_, b_ in zip(i[order].tolist(), j[order].tolist()):
        a = overlap_area(_loop(table, a_), _loop(table, b_), n[a_])
        if a > 0:
            oa, ob = int(owner[a_]), int(owner[b_])
            key = (min(oa, ob), max(oa, ob))
            out[key] = out.get(key, 0.0) + a
    return out


def overlap_area(A: np.ndarray, B: np.ndarray, normal: np.ndarray) -> float:
    """Area of the overlap of two convex planar loops (B faces the other way) projected on A's plane."""
    nx, ny, nz = float(normal[0]), float(normal[1]), float(normal[2])
    if abs(nx) < 0.9:
        ux, uy, uz = 0.0, nz, -ny
    else:
        ux, uy, uz = -nz, 0.0, nx
    lu = (ux * ux + uy * uy + uz * uz) ** 0.5
    ux, uy, uz = ux / lu, uy / lu, uz / lu
    vx, vy, vz = ny * uz - nz * uy, nz * ux - nx * uz, nx * uy - ny * ux
    # n x (1,0,0)-style u gives (u, v, n) left-handed; orientation is fixed up by the sign below
    o = A[0]
    A2 = [((p[0] - o[0]) * ux + (p[1] - o[1]) * uy + (p[2] - o[2]) * uz,
           (p[0] - o[0]) * vx + (p[1] - o[1]) * vy + (p[2] - o[2]) * vz) for p in A.tolist()]
    B2 = [((p[0] - o[0]) * ux + (p[1] - o[1]) * uy + (p[2] - o[2]) * uz,
           (p[0] - o[0]) * vx + (p[1] - o[1]) * vy + (p[2] - o[2]) * vz) for p in B.tolist()]
    if _area(A2) < 0:
        A2 = A2[::-1]
    if _area(B2) < 0:
        B2 = B2[::-1]
    poly = B2
    m = len(A2)
    for k in range(m):
        px, py = A2[k]
        qx, qy = A2[(k + 1) % m]
        ex, ey = qx - px, qy - py
        side = [ex * (y - py) - ey * (x - px) for x, y in poly]
        if min(side) >= 0:
            continue
        if max(side) <= 0:
            return 0.0
        out = []
        nn = len(poly)
        for i in range(nn):
            j = i + 1 if i + 1 < nn else 0
            si, sj = side[i], side[j]
            if si >= 0:
                out.append(poly[i])
            if (si >= 0) != (sj >= 0):
                t = si / (si - sj)
                out.append((poly[i][0] + t * (poly[j][0] - poly[i][0]), poly[i][1] + t * (poly[j][1] - poly[i][1])))
        if len(out) < 3:
            return 0.0
        poly = out
    return max(0.0, _area(poly))


def _area(poly) -> float:
    s = 0.0
    n = len(poly)
    for i in range(n):
        x0, y0 = poly[i]
        x1, y1 = poly[i + 1 if i + 1 < n else 0]
        s += x0 * y1 - x1 * y0
    return 0.5 * s
