"""Mesh preparation: weld, drop degenerate triangles, split into pieces, tell closed from open.

Everything here is plain numpy on triangle soups; tolerances are relative to the mesh's size
so the same code works from millimetres to kilometres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

#: Relative tolerance (times the bounding-box diagonal) for welding and plane tests.
REL_TOL = 1e-7


@dataclass
class Piece:
    """One connected piece of a mesh.

    tris : (t, 3) int, indices into the welded points
    tri_ids : (t,) int, the source triangle each came from
    closed : bool, every edge has exactly two faces with opposite winding
    convex : bool, closed and convex (exact half-space clipping applies)
    volume : float, signed volume (>0 once oriented outward) for closed pieces
    """

    tris: np.ndarray
    tri_ids: np.ndarray
    closed: bool
    convex: bool = False
    volume: float = 0.0


def unique_ints(a: np.ndarray) -> np.ndarray:
    """``np.unique`` of a 1-D integer array by sorting (numpy 2's hashing unique is several
    times slower on the arrays of a large part)."""
    s = np.sort(np.asarray(a).ravel())
    if len(s) < 2:
        return s
    keep = np.empty(len(s), bool)
    keep[0] = True
    np.not_equal(s[1:], s[:-1], out=keep[1:])
    return s[keep]


def union_root(owner: list, x: int) -> int:
    """The representative of ``x`` in a union-find forest ``owner`` (paths halved on the way)."""
    while owner[x] != x:
        owner[x] = owner[owner[x]]
        x = owner[x]
    return x


def triangle_planes(points: np.ndarray, tris: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit normals, doubled areas and plane offsets (n·a) of triangles ``tris`` into ``points``."""
    A, B, C = points[tris[:, 0]], points[tris[:, 1]], points[tris[:, 2]]
    nrm = np.cross(B - A, C - A)
    area2 = np.linalg.norm(nrm, axis=1)
    nrm = nrm / np.maximum(area2, 1e-300)[:, None]
    return nrm, area2, np.einsum("ij,ij->i", nrm, A)


def weld(points: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge points closer than ``tol``.

    Returns (index (n,) int into unique, unique (m, 3) float). The first point of each
    cluster (in input order) represents it, so the result is deterministic.
    """
    n = len(points)
    if n == 0:
        return np.zeros(0, np.int64), points.reshape(0, 3)
    tree = cKDTree(points)
    pairs = tree.query_pairs(tol, output_type="ndarray")
    if len(pairs) == 0:
        return np.arange(n), points.copy()
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    # representative: smallest original index of each label, relabelled in input order
    first = np.full(labels.max() + 1, n, dtype=np.int64)
    np.minimum.at(first, labels, np.arange(n))
    order = np.argsort(first, kind="stable")
    remap = np.empty_like(order)
    remap[order] = np.arange(len(order))
    index = remap[labels]
    return index, points[first[order]]


def triangle_areas(points: np.ndarray, tris: np.ndarray) -> np.ndarray:
    a, b, c = points[tris[:, 0]], points[tris[:, 1]], points[tris[:, 2]]
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def signed_volume(points: np.ndarray, tris: np.ndarray) -> float:
    a, b, c = points[tris[:, 0]], points[tris[:, 1]], points[tris[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def split_pieces(points: np.ndarray, tris: np.ndarray, tri_ids: np.ndarray, weld_tol: float
                 ) -> tuple[np.ndarray, list[Piece]]:
    """Weld the points and split the triangles into connected pieces.

    Two triangles belong together when they share an edge in the authored indexing, or a
    welded edge that has exactly two faces. Touching solids (coplanar faces, separate
    vertices, as in the bench buildings) therefore stay separate pieces even where their
    corners coincide.

    points : (n, 3) float; tris : (t, 3) int into points; tri_ids : (t,) int
    Returns (welded points (m, 3), pieces sorted by their first triangle).
    """
    index, wp = weld(points, weld_tol)
    wt = index[tris]
    keep = (wt[:, 0] != wt[:, 1]) & (wt[:, 1] != wt[:, 2]) & (wt[:, 2] != wt[:, 0])
    keep &= triangle_areas(wp, wt) > (weld_tol * weld_tol)
    tris, wt, tri_ids = tris[keep], wt[keep], tri_ids[keep]
    t = len(wt)
    if t == 0:
        return wp, []
    fid = np.repeat(np.arange(t), 3)
    links = []
    for edges in (wt, tris):
        a = edges[:, [0, 1, 2]].ravel()
        b = edges[:, [1, 2, 0]].ravel()
        key = np.minimum(a, b).astype(np.int64) * (int(max(a.max(), b.max())) + 1) + np.maximum(a, b)
        order = np.argsort(key, kind="stable")
        ks = key[order]
        starts = np.concatenate([[0], np.nonzero(np.diff(ks))[0] + 1])
        counts = np.diff(np.concatenate([starts, [len(ks)]]))
        if edges is wt:
            sel = counts == 2
        else:
            sel = counts >= 2
        s = starts[sel]
        # link consecutive faces of each selected edge group
        for k in range(1, int(counts[sel].max()) if sel.any() else 1):
            ok = counts[sel] > k
            links.append(np.stack([fid[order[s[ok]]], fid[order[s[ok] + k]]], axis=1))
    links = np.concatenate(links) if links else np.zeros((0, 2), np.int64)
    graph = coo_matrix((np.ones(len(links)), (links[:, 0], links[:, 1])), shape=(t, t))
    ncomp, labels = connected_components(graph, directed=False)
    # number pieces by their first triangle, so the order is the authored one
    first = np.full(ncomp, t, dtype=np.int64)
    np.minimum.at(first, labels, np.arange(t))
    rank = np.empty(ncomp, dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(ncomp)
    labels = rank[labels]
    closed, volume, convex, wt = _classify_all(wp, wt, labels, ncomp, weld_tol)
    order = np.argsort(labels, kind="stable")
    bounds = np.concatenate([[0], np.nonzero(np.diff(labels[order]))[0] + 1, [t]])
    pieces = []
    for k in range(ncomp):
        sel = order[bounds[k]:bounds[k + 1]]
        pieces.append(Piece(wt[sel], tri_ids[sel], bool(closed[k]), bool(convex[k]), float(volume[k])))
    return wp, pieces


def _classify_all(points, tris, labels, n, tol):
    """Per piece: closed (manifold, consistently wound), volume (after orienting closed pieces
    outward; the triangles are flipped in place where needed) and convex."""
    m = np.int64(len(points) + 1)
    a = tris.ravel().astype(np.int64)
    b = tris[:, [1, 2, 0]].ravel().astype(np.int64)
    lab3 = np.repeat(labels, 3)
    # every undirected edge of a closed piece appears exactly twice, once in each direction
    directed = (lab3 * m + a) * m + b
    undirected = (lab3 * m + np.minimum(a, b)) * m + np.maximum(a, b)
    bad = np.zeros(n, bool)
    u, first_idx, counts = np.unique(directed, return_index=True, return_counts=True)
    bad[lab3[first_idx[counts != 1]]] = True
    u, first_idx, counts = np.unique(undirected, return_index=True, return_counts=True)
    bad[lab3[first_idx[counts != 2]]] = True
    closed = ~bad
    A, B, C = points[tris[:, 0]], points[tris[:, 1]], points[tris[:, 2]]
    cr = np.cross(B, C)
    vol = np.bincount(labels, np.einsum("ij,ij->i", A, cr), minlength=n) / 6.0
    flip = closed & (vol < 0)
    tris = tris.copy()
    rows = flip[labels]
    tris[rows] = tris[rows][:, ::-1]
    vol = np.abs(vol)
    closed &= vol > tol ** 3
    vol[~closed] = 0.0
    # convex: every vertex of a piece lies behind every face plane of it
    nrm, _, off = triangle_planes(points, tris)
    convex = closed.copy()
    pv = unique_ints(lab3 * m + a)  # (piece, vertex) pairs, sorted
    pv = np.stack([pv // m, pv % m], axis=1)
    vstart = np.searchsorted(pv[:, 0], np.arange(n))
    vcount = np.bincount(pv[:, 0], minlength=n)
    tri_rows = np.nonzero(closed[labels])[0]
    reps = vcount[labels[tri_rows]]
    tr = np.repeat(tri_rows, reps)
    local = np.arange(len(tr)) - np.repeat(np.cumsum(reps) - reps, reps)
    vv = pv[vstart[labels[tr]] + local, 1]
    dist = np.einsum("ij,ij->i", points[vv], nrm[tr]) - off[tr]
    outside = np.zeros(n, bool)
    np.logical_or.at(outside, labels[tr], dist > tol * 10)
    convex &= ~outside
    return closed, vol, convex, tris
