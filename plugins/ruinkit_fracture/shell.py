"""Shell fracture: 2D Voronoi cells on the surface, extruded inward into thin frusta.

The triangles of a piece are grouped into *patches* (edge-connected, coplanar within a
tight angle, UV-continuous), and each patch is split into convex polygons by greedily
merging its triangles (Hertel-Mehlhorn). Sites are sampled by area; a patch's sites cut
each of its convex polygons along 2D bisectors. Every (cell, convex polygon) piece becomes
one fragment: the outer face lies exactly on the source surface, the back face is a copy
moved inward by the thickness and shrunk about its centroid, so the fragment is a closed
convex frustum and neighbours never z-fight. Patches that got no site of their own (small
faces, slivers) are joined whole to the fragment group of the nearest site of their piece,
which keeps the fragment count at about the number of sites.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .prep import triangle_planes, union_root

ANGLE_TOL = 1e-4  # radians between normals of triangles fractured as one flat patch


@dataclass
class Patch:
    """Coplanar triangles of one piece, with a 2D frame and a convex decomposition.

    tris : (t,) int, rows into the piece's triangles; loops : convex polygons as lists of
    welded vertex ids, counter-clockwise about ``normal``; loop_tris : the triangles (rows)
    inside each loop.
    """

    tris: np.ndarray
    normal: np.ndarray
    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    area: float
    centroid: np.ndarray = None
    loops: list = field(default_factory=list)
    loop_tris: list = field(default_factory=list)


def frame(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(a, normal)
    u /= np.linalg.norm(u)
    return u, np.cross(normal, u)


def build_patches(points: np.ndarray, tris: np.ndarray, tri_uv: np.ndarray | None, tol: float,
                  piece_of: np.ndarray | None = None, tri_n: np.ndarray | None = None) -> list:
    """Group triangles into flat patches and split each into convex polygons.

    points : (n, 3) welded; tris : (t, 3) into points; tri_uv : (t, 3, 2) corner UVs or None;
    piece_of : (t,) piece of each triangle (patches never cross pieces); tri_n : (t, 3, 3)
    corner normals or None. Two triangles join only where one affine map carries the UVs and
    normals of both: a fragment face spanning them is drawn with one linear interpolation.
    """
    t = len(tris)
    nrm, area2, offs = triangle_planes(points, tris)
    a = tris.ravel()
    b = tris[:, [1, 2, 0]].ravel()
    m = len(points) + 1
    key = np.minimum(a, b).astype(np.int64) * m + np.maximum(a, b)
    fid = np.repeat(np.arange(t), 3)
    corner = np.tile(np.arange(3), t)
    order = np.argsort(key, kind="stable")
    ks = key[order]
    same = ks[1:] == ks[:-1]
    f1, f2 = fid[order[:-1]][same], fid[order[1:]][same]
    c1 = corner[order[:-1]][same]
    ok = np.einsum("ij,ij->i", nrm[f1], nrm[f2]) > np.cos(ANGLE_TOL)
    if piece_of is not None:
        ok &= piece_of[f1] == piece_of[f2]
    # the far vertex of each triangle lies on the other's plane
    ok &= np.abs(np.einsum("ij,ij->i", nrm[f1], points[tris[f2]].mean(axis=1)) - offs[f1]) < tol
    if tri_uv is not None:
        # UV continuity: the shared edge's endpoints carry the same UVs on both sides
        va1, vb1 = tris[f1, c1], tris[f1, (c1 + 1) % 3]
        ua1, ub1 = tri_uv[f1, c1], tri_uv[f1, (c1 + 1) % 3]
        # in f2 find the corners of va1 and vb1
        r2 = tris[f2]
        ia = np.argmax(r2 == va1[:, None], axis=1)
        ib = np.argmax(r2 == vb1[:, None], axis=1)
        ua2, ub2 = tri_uv[f2, ia], tri_uv[f2, ib]
        ok &= (np.abs(ua1 - ua2).max(axis=1) < 1e-5) & (np.abs(ub1 - ub2).max(axis=1) < 1e-5)
    if tri_uv is not None or tri_n is not None:
        # one affine map: f1's map, extended to f2's far corner, gives f2's value there (a
        # continuous edge alone allows a bend, e.g. UVs unwrapped per triangle or smooth normals)
        r2 = tris[f2]
        far = np.argmax((r2 != tris[f1, c1][:, None]) & (r2 != tris[f1, (c1 + 1) % 3][:, None]), axis=1)
        X = points[r2[np.arange(len(f2)), far]]
        T1 = points[tris[f1]]
        e1, e2, d = T1[:, 1] - T1[:, 0], T1[:, 2] - T1[:, 0], X - T1[:, 0]
        d00, d01, d11 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
        d20, d21 = (d * e1).sum(1), (d * e2).sum(1)
        den = d00 * d11 - d01 * d01
        den = np.where(np.abs(den) > 0, den, 1.0)
        b1 = (d11 * d20 - d01 * d21) / den
        b2 = (d00 * d21 - d01 * d20) / den
        bary = np.stack([1 - b1 - b2, b1, b2], axis=1)
        for vals, eps in ((tri_uv, 1e-5), (tri_n, 1e-4)):
            if vals is None:
                continue
            pred = np.einsum("pc,pcd->pd", bary, vals[f1])
            ok &= np.abs(pred - vals[f2, far]).max(axis=1) < eps * max(1.0, float(np.abs(vals).max()))
    graph = coo_matrix((np.ones(int(ok.sum())), (f1[ok], f2[ok])), shape=(t, t))
    ncomp, labels = connected_components(graph, directed=False)
    order = np.argsort(labels, kind="stable")
    bounds = np.concatenate([[0], np.nonzero(np.diff(labels[order]))[0] + 1, [t]])
    # per-patch normal (area-weighted), area and centroid, vectorised
    wn = nrm * area2[:, None]
    pn = np.zeros((ncomp, 3))
    np.add.at(pn, labels, wn)
    parea = np.bincount(labels, area2, minlength=ncomp) / 2
    tc = (points[tris[:, 0]] + points[tris[:, 1]] + points[tris[:, 2]]) / 3.0
    pc = np.zeros((ncomp, 3))
    np.add.at(pc, labels, tc * area2[:, None])
    pc /= np.maximum(parea * 2, 1e-300)[:, None]
    ln = np.linalg.norm(pn, axis=1)
    first_row = order[bounds[:-1]]
    bad = ln <= 0
    pn[~bad] /= ln[~bad, None]
    pn[bad] = nrm[first_row[bad]]
    ref = np.where(np.abs(pn[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    U = np.cross(ref, pn)
    U /= np.linalg.norm(U, axis=1)[:, None]
    Vv = np.cross(pn, U)
    # every triangle corner in its patch's 2D frame, for all patches at once (the origin is the
    # first corner of the patch's lowest row; ``order`` is stable, so that row comes first)
    origin = points[tris[first_row, 0]]
    d = points[tris] - origin[labels][:, None, :]
    Ul, Vl = U[labels][:, None, :], Vv[labels][:, None, :]
    corner2 = np.stack([(d * Ul).sum(axis=2), (d * Vl).sum(axis=2)], axis=2)  # (t, 3, 2)
    pairs = _split_pairs(tris, corner2, order, bounds)
    corner2 = corner2.tolist()
    tl_all = tris.tolist()
    patches = []
    for k in range(ncomp):
        rows = order[bounds[k]:bounds[k + 1]]
        p = Patch(rows, pn[k], origin[k].copy(), U[k], Vv[k], float(parea[k]), pc[k])
        got = pairs.get(k)
        if got is None:
            _convex_split(tl_all, corner2, p)
        else:
            p.loops, p.loop_tris = got
        patches.append(p)
    return patches


def _split_pairs(tris: np.ndarray, corner2: np.ndarray, order: np.ndarray, bounds: np.ndarray) -> dict:
    """:func:`_convex_split` of every two-triangle patch (a quad split in two, most faces of
    box-built meshes) in one numpy pass: {patch: (loops, loop_tris)}, the same loops as the
    per-patch code (the quad from the shared edge's far end, when it is convex)."""
    two = np.nonzero(np.diff(bounds) == 2)[0]
    if not len(two):
        return {}
    r0, r1 = order[bounds[two]], order[bounds[two] + 1]
    T0, T1 = tris[r0], tris[r1]
    ok = ((T0[:, 0] != T0[:, 1]) & (T0[:, 1] != T0[:, 2]) & (T0[:, 2] != T0[:, 0])
          & (T1[:, 0] != T1[:, 1]) & (T1[:, 1] != T1[:, 2]) & (T1[:, 2] != T1[:, 0]))
    two, r0, r1, T0, T1 = two[ok], r0[ok], r1[ok], T0[ok], T1[ok]
    g = np.arange(len(two))
    common = (T0[:, :, None] == T1[:, None, :]).any(axis=2)  # (g, 3): T0's corner is in T1
    nxt = [1, 2, 0]
    # the edge of T0 whose both ends T1 shares runs x -> y; r1 = [y, c1, x]
    edge = common & common[:, nxt]
    j = np.argmax(edge, axis=1)
    x, y, c1 = T0[g, j], T0[g, (j + 1) % 3], T0[g, (j + 2) % 3]
    # T1 must run y -> x; then r2 = [x, c2, y]
    hit = (T1 == y[:, None]) & (T1[:, nxt] == x[:, None])
    kk = np.argmax(hit, axis=1)
    c2 = T1[g, (kk + 2) % 3]
    merge = (common.sum(axis=1) == 2) & hit.any(axis=1)
    loop = np.stack([y, c1, x, c2], axis=1)
    # convexity in the patch frame, as _is_convex: the corner of each vertex from either triangle
    cx = np.concatenate([corner2[r0], corner2[r1]], axis=1)  # (g, 6, 2)
    tv = np.concatenate([T0, T1], axis=1)
    pos = np.argmax(tv[:, None, :] == loop[:, :, None], axis=2)  # (g, 4) into the 6 corners
    P = cx[g[:, None], pos]  # (g, 4, 2)
    scale = np.maximum(np.maximum(np.abs(cx[:, :, 0]).max(axis=1), np.abs(cx[:, :, 1]).max(axis=1)), 1e-300)
    lim = -1e-12 * scale * scale
    P0, P2 = P[:, [3, 0, 1, 2]], P[:, [1, 2, 3, 0]]
    cross = (P[..., 0] - P0[..., 0]) * (P2[..., 1] - P[..., 1]) - (P[..., 1] - P0[..., 1]) * (P2[..., 0] - P[..., 0])
    merge &= (cross >= lim[:, None]).all(axis=1)
    out = {}
    for k, m, lp, a, b, t0, t1 in zip(two.tolist(), merge.tolist(), loop.tolist(), r0.tolist(), r1.tolist(),
                                      T0.tolist(), T1.tolist()):
        out[k] = ([lp], [[a, b] if a < b else [b, a]]) if m else ([t0, t1], [[a], [b]])
    return out


def _convex_split(tl_all: list, corner2: list, patch: Patch) -> None:
    """Greedy merge of the patch's triangles into convex polygons, across the longest edges first.

    tl_all : all triangles as lists of vertex ids; corner2 : their corners in the patch frames.
    """
    rows_l = patch.tris.tolist()
    tl = [tl_all[r] for r in rows_l]
    if len(rows_l) == 1:
        patch.loops = [list(tl[0])]
        patch.loop_tris = [[rows_l[0]]]
        return
    uv = {}
    for r, tri in zip(rows_l, tl):
        c2 = corner2[r]
        uv[tri[0]], uv[tri[1]], uv[tri[2]] = tuple(c2[0]), tuple(c2[1]), tuple(c2[2])
    scale = max(max(abs(x) for x, _ in uv.values()), max(abs(y) for _, y in uv.values()), 1e-300)
    if len(rows_l) == 2 and len(set(tl[0])) == 3 and len(set(tl[1])) == 3:
        # the common case (a quad split in two): one shared edge at most
        common = set(tl[0]) & set(tl[1])
        if len(common) < 2:
            patch.loops = [list(tl[0]), list(tl[1])]
            patch.loop_tris = [[rows_l[0]], [rows_l[1]]]
            return
        if len(common) == 2:
            a, b = sorted(common)
            merged = _merge(list(tl[0]), list(tl[1]), a, b)
            if merged is not None and _is_convex(merged, uv, scale):
                patch.loops = [merged]
                patch.loop_tris = [sorted(rows_l)]
            else:
                patch.loops = [list(tl[0]), list(tl[1])]
                patch.loop_tris = [[rows_l[0]], [rows_l[1]]]
            return
    loops = {k: list(tl[k]) for k in range(len(rows_l))}
    members = {k: [r] for k, r in enumerate(rows_l)}
    owner = list(range(len(rows_l)))

    edges = {}
    for k, tri in enumerate(tl):
        for j in range(3):
            a, b = tri[j], tri[(j + 1) % 3]
            edges.setdefault((a, b) if a < b else (b, a), []).append(k)
    shared = [(e, ks) for e, ks in edges.items() if len(ks) == 2]
    shared.sort(key=lambda item: -((uv[item[0][0]][0] - uv[item[0][1]][0]) ** 2
                                   + (uv[item[0][0]][1] - uv[item[0][1]][1]) ** 2))
    for (a, b), (k1, k2) in shared:
        p1, p2 = union_root(owner, k1), union_root(owner, k2)
        if p1 == p2:
            continue
        merged = _merge(loops[p1], loops[p2], a, b)
        if merged is None or not _is_convex(merged, uv, scale):
            continue
        owner[p2] = p1
        loops[p1] = merged
        members[p1].extend(members.pop(p2))
        del loops[p2]
    keys = sorted(loops)
    patch.loops = [loops[k] for k in keys]
    patch.loop_tris = [sorted(members[k]) for k in keys]


def _merge(L1: list, L2: list, a: int, b: int):
    """Join two loops across their shared edge, or None when it is not a simple shared edge."""
    def rotate_to(L, x, y):
        n = len(L)
        for i in range(n):
            if L[i] == x and L[(i + 1) % n] == y:
                return L[i + 1:] + L[:i + 1]  # starts at y, ends at x
        return None
    r1 = rotate_to(L1, a, b) or rotate_to(L1, b, a)
    if r1 is None:
        return None
    y, x = r1[0], r1[-1]  # L1 traverses x -> y
    r2 = rotate_to(L2, y, x)  # L2 traverses y -> x: starts at x, ends at y
    if r2 is None:
        return None
    merged = r1 + r2[1:-1]
    if len(set(merged)) != len(merged):
        return None
    return merged


def _is_convex(loop: list, uv: dict, scale: float) -> bool:
    P = [uv[i] for i in loop]
    n = len(P)
    lim = -1e-12 * scale * scale
    for k in range(n):
        x0, y0 = P[k - 1]
        x1, y1 = P[k]
        x2, y2 = P[k + 1 if k + 1 < n else 0]
        if (x1 - x0) * (y2 - y1) - (y1 - y0) * (x2 - x1) < lim:
            return False
    return True


def clip2(P: np.ndarray, labels: list, n: np.ndarray, d: float, label, eps: float):
    """Keep the part of the convex 2D polygon where ``n . x <= d``; ``labels[k]`` names edge k -> k+1.

    Returns (P, labels) or None when nothing of positive area is left.
    """
    dist = P @ n - d
    if (dist <= eps).all():
        return P, labels
    if (dist >= -eps).all():
        return None
    out_p, out_l = [], []
    m = len(P)
    for k in range(m):
        j = k + 1 if k + 1 < m else 0
        da, db = dist[k], dist[j]
        a_kept = da <= eps
        if a_kept:
            out_p.append(P[k])
            if db <= eps:
                out_l.append(labels[k])
            elif da < -eps:
                out_l.append(labels[k])
                out_p.append(P[k] + (da / (da - db)) * (P[j] - P[k]))
                out_l.append(label)
            else:
                out_l.append(label)
        elif db < -eps:
            out_p.append(P[k] + (da / (da - db)) * (P[j] - P[k]))
            out_l.append(labels[k])
    if len(out_p) < 3:
        return None
    return np.asarray(out_p), out_l


def polygon_area2(P: np.ndarray) -> float:
    x, y = P[:, 0], P[:, 1]
    return float(0.5 * (x @ np.roll(y, -1) - y @ np.roll(x, -1)))


def sample_on_triangles(points: np.ndarray, tris: np.ndarray, count: int, rng: np.random.Generator,
                        weights: np.ndarray | None = None) -> np.ndarray:
    """``count`` points uniform by area on the triangles (optionally reweighted)."""
    if count <= 0 or len(tris) == 0:
        return np.zeros((0, 3))
    A, B, C = points[tris[:, 0]], points[tris[:, 1]], points[tris[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(B - A, C - A), axis=1)
    p = area if weights is None else area * weights
    if p.sum() <= 0:
        return np.zeros((0, 3))
    pick = rng.choice(len(tris), size=count, p=p / p.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    return (1 - s)[:, None] * A[pick] + (s * (1 - r2))[:, None] * B[pick] + (s * r2)[:, None] * C[pick]
