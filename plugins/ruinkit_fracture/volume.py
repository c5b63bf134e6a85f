"""Volume fracture: 3D Voronoi cells of the sites, intersected with each closed piece.

Convex pieces (most walls, slabs and frames are boxes) are clipped exactly by the cell's
bisector half-spaces with :mod:`polytope`; a breadth-first walk over the Voronoi neighbours
visits only the cells that really cut the piece, starting from the cells of its vertices.
A piece that lies inside one cell is taken whole without any clipping. The convex pieces of
a part are fractured all at once (:func:`fracture_convex_many`, numpy passes over every
(piece, cell) pair instead of Python loops per clip); :func:`fracture_convex` is the same
thing one piece at a time, kept as its reference. Non-convex closed pieces go through
manifold3d's exact trim by plane.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import Delaunay, cKDTree

from . import polytope as PT
from .prep import Piece, unique_ints


@dataclass
class RawCell:
    """A fragment before authoring: a closed polyhedron in the part's local space.

    V : (n, 3) float; faces: vertex loops, outward CCW, as a list of loops or as flat
    (face_counts, face_indices) arrays; labels: per face, >= 0 source triangle index
    (exterior), < 0 cut face ``-(j + 1)`` against site ``j``.
    """

    V: np.ndarray
    faces: list | tuple
    labels: list
    piece: int
    cell: int
    convex: bool

    def loops(self) -> list:
        """The faces as a list of vertex loops."""
        if isinstance(self.faces, tuple):
            counts, idx = self.faces
            ends = np.cumsum(counts).tolist()
            flat = idx.tolist()
            return [flat[e - c:e] for e, c in zip(ends, counts.tolist())]
        return self.faces

    def flat(self) -> tuple[np.ndarray, np.ndarray]:
        """The faces as (face_counts, face_indices) int64 arrays."""
        if isinstance(self.faces, tuple):
            return self.faces
        counts = np.fromiter((len(f) for f in self.faces), np.int64, len(self.faces))
        return counts, np.fromiter((i for f in self.faces for i in f), np.int64, int(counts.sum()))


class Cells:
    """Many cells of a part in flat arrays, cell after cell (the batched form of RawCell).

    V : (n, 3) vertices; vcount (C,) per cell; fcount (C,) faces per cell; counts (f,) corners
    per face; idx (sum counts,) vertex of each corner, counted from the cell's first vertex;
    labels (f,) as RawCell's; piece, cell (C,) int; convex (C,) bool; members: {position:
    sorted cells} for cells merged from several (see core._merge_small).
    """

    def __init__(self, V, vcount, fcount, counts, idx, labels, piece, cell, convex, members=None):
        self.V = np.asarray(V, np.float64).reshape(-1, 3)
        self.vcount = np.asarray(vcount, np.int64)
        self.fcount = np.asarray(fcount, np.int64)
        self.counts = np.asarray(counts, np.int64)
        self.idx = np.asarray(idx, np.int64)
        self.labels = np.asarray(labels, np.int64)
        self.piece = np.asarray(piece, np.int64)
        self.cell = np.asarray(cell, np.int64)
        self.convex = np.asarray(convex, bool)
        self.members = dict(members or {})

    def __len__(self) -> int:
        return len(self.vcount)

    def _bounds(self):
        """(vertex start, end, face start, end, corner start, end) of every cell."""
        b = getattr(self, "_b", None)
        if b is None:
            ve = np.cumsum(self.vcount)
            fe = np.cumsum(self.fcount)
            fs = fe - self.fcount
            cc = np.add.reduceat(self.counts, fs) if len(self.counts) else fe * 0
            ce = np.cumsum(cc)
            b = self._b = (ve - self.vcount, ve, fs, fe, ce - cc, ce)
        return b

    def raw(self, k: int) -> RawCell:
        """Cell ``k`` as a RawCell (faces as flat arrays)."""
        vs, ve, fs, fe, cs, ce = self._bounds()
        c = RawCell(self.V[vs[k]:ve[k]], (self.counts[fs[k]:fe[k]], self.idx[cs[k]:ce[k]]),
                    self.labels[fs[k]:fe[k]].tolist(), int(self.piece[k]), int(self.cell[k]), bool(self.convex[k]))
        if k in self.members:
            c.members = self.members[k]
        return c

    @staticmethod
    def from_raw(cells: list) -> "Cells":
        flat = [c.flat() for c in cells]
        members = {k: c.members for k, c in enumerate(cells) if getattr(c, "members", None) is not None}
        if not cells:
            return Cells(np.zeros((0, 3)), [], [], [], [], [], [], [], [])
        return Cells(np.concatenate([c.V for c in cells]), [len(c.V) for c in cells], [len(f[0]) for f in flat],
                     np.concatenate([f[0] for f in flat]), np.concatenate([f[1] for f in flat]),
                     np.concatenate([np.asarray(c.labels, np.int64) for c in cells]), [c.piece for c in cells],
                     [c.cell for c in cells], [c.convex for c in cells], members)

    def take(self, order) -> "Cells":
        """The cells ``order`` (int array), in that order."""
        order = np.asarray(order, np.int64)
        vs, ve, fs, fe, cs, ce = self._bounds()
        ccount = ce - cs

        def rows(start, count):
            c = count[order]
            return np.repeat(start[order] - (np.cumsum(c) - c), c) + np.arange(int(c.sum()))

        members = {}
        pos = {int(k): q for q, k in enumerate(order.tolist())}
        for k, m in self.members.items():
            if k in pos:
                members[pos[k]] = m
        return Cells(self.V[rows(vs, self.vcount)], self.vcount[order], self.fcount[order],
                     self.counts[rows(fs, self.fcount)], self.idx[rows(cs, ccount)],
                     self.labels[rows(fs, self.fcount)], self.piece[order], self.cell[order], self.convex[order],
                     members)

    @staticmethod
    def concat(parts: list) -> "Cells":
        parts = [p for p in parts if len(p)]
        if not parts:
            return Cells.from_raw([])
        members, base = {}, 0
        for p in parts:
            members.update({base + k: m for k, m in p.members.items()})
            base += len(p)
        cat = np.concatenate
        return Cells(cat([p.V for p in parts]), cat([p.vcount for p in parts]), cat([p.fcount for p in parts]),
                     cat([p.counts for p in parts]), cat([p.idx for p in parts]), cat([p.labels for p in parts]),
                     cat([p.piece for p in parts]), cat([p.cell for p in parts]), cat([p.convex for p in parts]),
                     members)


class Voronoi:
    """Sites with their Voronoi (Delaunay) neighbours and unit bisector planes.

    ``stretch`` (a symmetric 3x3 matrix A, or None for the identity) measures distances as
    ``|A (x - s)|``: the cells are the ordinary Voronoi cells of the sites mapped by A, mapped
    back, so they stay convex and fill space, but are squeezed where A stretches (courses of
    masonry: A stretches the up axis; timber grain: A shrinks the grain axis). The bisector of
    sites p and q is then the plane through (p + q) / 2 with normal A^2 (q - p).
    """

    def __init__(self, sites: np.ndarray, stretch: np.ndarray | None = None):
        self.sites = np.asarray(sites, dtype=np.float64).reshape(-1, 3)
        n = len(self.sites)
        self.stretch = None if stretch is None else np.asarray(stretch, np.float64).reshape(3, 3)
        mapped = self.sites if self.stretch is None else self.sites @ self.stretch
        self.tree = cKDTree(mapped)
        self.n = n
        # neighbours as CSR rows (ascending), and every bisector plane in one pass
        self.indptr, self.flat = _neighbors(mapped)
        deg = np.diff(self.indptr)
        owner = np.repeat(np.arange(n), deg)
        s = self.sites
        N = s[self.flat] - s[owner]
        if self.stretch is not None:
            N = N @ (self.stretch @ self.stretch)
        length = np.linalg.norm(N, axis=1)
        N = N / length[:, None]
        self._N = N
        self._d = np.einsum("ij,ij->i", N, (s[self.flat] + s[owner]) * 0.5)
        ends = self.indptr.tolist()
        self.neighbors = [self.flat[a:b] for a, b in zip(ends[:-1], ends[1:])]

    def nearest(self, X: np.ndarray) -> np.ndarray:
        """The cell (site index) holding each point of X (m, 3)."""
        X = np.asarray(X, np.float64)
        return self.tree.query(X if self.stretch is None else X @ self.stretch)[1]

    def planes(self, i: int):
        """(J, normals (k, 3) unit, offsets (k,)) of the bisectors around site ``i``."""
        a, b = self.indptr[i], self.indptr[i + 1]
        return self.flat[a:b], self._N[a:b], self._d[a:b]

    def padded(self):
        """The bisectors of every site as (n, D) arrays, D the largest neighbour count: the
        neighbour (-1 pads), unit normals (n, D, 3) (0 pads) and offsets (+inf pads: a pad never
        cuts anything)."""
        n = self.n
        deg = np.diff(self.indptr)
        D = max(int(deg.max()) if n else 0, 1)
        owner = np.repeat(np.arange(n), deg)
        col = np.arange(len(self.flat)) - self.indptr[owner]
        NB = np.full((n, D), -1, np.int64)
        NN = np.zeros((n, D, 3))
        DD = np.full((n, D), np.inf)
        NB[owner, col] = self.flat
        NN[owner, col] = self._N
        DD[owner, col] = self._d
        return NB, NN, DD


def _neighbors(sites: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Delaunay neighbours of every site as CSR (indptr (n + 1,), ascending neighbour ids)."""
    n = len(sites)

    def everyone(rows):
        nb = [np.array([j for j in range(n) if j != i], dtype=np.int64) for i in rows]
        return nb

    def csr(nb):
        deg = np.array([len(x) for x in nb], np.int64)
        flat = np.concatenate(nb) if nb else np.zeros(0, np.int64)
        return np.concatenate([[0], np.cumsum(deg)]).astype(np.int64), flat.astype(np.int64)

    if n <= 1:
        return np.zeros(n + 1, np.int64), np.zeros(0, np.int64)
    if n <= 24:
        return csr(everyone(range(n)))
    try:
        tri = Delaunay(sites)
    except Exception:  # degenerate (coplanar) site sets: every pair is a candidate
        return csr(everyone(range(n)))
    indptr, indices = tri.vertex_neighbor_vertices
    indptr = np.asarray(indptr, np.int64)
    owner = np.repeat(np.arange(n), np.diff(indptr))
    flat = np.asarray(indices, np.int64)[np.lexsort((indices, owner))]
    # sites qhull left out of the triangulation (coincident) see everybody
    missing = set(range(n)) - set(unique_ints(tri.simplices).tolist())
    if not missing:
        return indptr, flat
    nb = [flat[indptr[i]:indptr[i + 1]] for i in range(n)]
    for i in sorted(missing):
        nb[i] = everyone([i])[0]
    return csr(nb)


def merge_coplanar(tris: np.ndarray, tri_ids: np.ndarray, V: np.ndarray, eps: float, same_map=None):
    """Faces of a convex closed piece: its coplanar triangles joined into one polygon per plane.

    tris : (t, 3) into V. ``same_map(ids)`` says whether the source triangles ``ids`` share one
    affine UV/normal map (so one triangle's map serves the whole polygon); when it says no,
    that plane keeps its triangles. Returns (loops, labels).
    """
    A, B, C = V[tris[:, 0]], V[tris[:, 1]], V[tris[:, 2]]
    e1, e2 = B - A, C - A
    n = np.empty_like(e1)  # np.cross without its per-call overhead (same arithmetic)
    n[:, 0] = e1[:, 1] * e2[:, 2] - e1[:, 2] * e2[:, 1]
    n[:, 1] = e1[:, 2] * e2[:, 0] - e1[:, 0] * e2[:, 2]
    n[:, 2] = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    n /= np.linalg.norm(n, axis=1)[:, None]
    d = np.einsum("ij,ij->i", n, A)
    keys = np.round(np.hstack([n * 1e6, (d / max(eps, 1e-300))[:, None] / 1e3])).astype(np.int64).tolist()
    groups: dict = {}
    for r, k in enumerate(keys):
        groups.setdefault(tuple(k), []).append(r)
    loops, labels = [], []
    tl = tris.tolist()
    ids = tri_ids.tolist()
    for rows in groups.values():
        if len(rows) == 1 or (same_map is not None and not same_map(tri_ids[rows])):
            loops.extend(tl[r] for r in rows)
            labels.extend(ids[r] for r in rows)
            continue
        loop = _walk([tl[r] for r in rows])
        if loop is None:
            loops.extend(tl[r] for r in rows)  # not one simple loop: keep the triangles
            labels.extend(ids[r] for r in rows)
            continue
        loops.append(loop)
        labels.append(ids[rows[0]])
    return loops, labels


def fracture_convex(points: np.ndarray, piece: Piece, piece_index: int, vor: Voronoi, eps: float,
                    same_map=None) -> list:
    """Cells of ``vor`` intersected with one convex closed piece, exactly."""
    # np.unique, without its fixed cost per call (pieces are small: boxes of 12 triangles)
    used = np.array(sorted(set(piece.tris.ravel().tolist())), dtype=np.int64)
    remap = np.full(len(points), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    V0 = points[used]
    faces0, labels0 = merge_coplanar(remap[piece.tris], piece.tri_ids, V0, eps, same_map)
    near = vor.nearest(V0)
    seeds = sorted(set(near.tolist()))
    if len(seeds) == 1:
        only = seeds[0]
        # the piece is convex and all its vertices are in one convex cell: it is inside it
        return [RawCell(V0, faces0, labels0, piece_index, only, True)]
    out = []
    queue = list(reversed(seeds))
    seen = set(seeds)
    while queue:
        i = queue.pop()
        J, N, d = vor.planes(i)
        if len(J):
            dist = V0 @ N.T - d
            if (dist.min(axis=0) > -eps).any():
                continue  # some bisector has the whole piece outside: empty
            cut = np.nonzero(dist.max(axis=0) > eps)[0]
            # clip by the deepest-cutting planes first: the polytope shrinks fastest
            cut = cut[np.argsort(-dist.max(axis=0)[cut], kind="stable")]
        else:
            cut = []
        poly = (V0, faces0, labels0)
        for k in cut:
            poly = PT.clip(poly[0], poly[1], poly[2], N[k], d[k], -(int(J[k]) + 1), eps)
            if poly is None:
                break
        if poly is None:
            continue
        V, faces = PT.compact(poly[0], poly[1])
        labels = poly[2]
        out.append(RawCell(V, faces, list(labels), piece_index, i, True))
        for lab in labels:
            if lab < 0:
                j = -lab - 1
                if j not in seen:
                    seen.add(j)
                    queue.append(j)
        queue.sort(reverse=True)
    out.sort(key=lambda c: c.cell)
    return out


def merge_coplanar_many(points: np.ndarray, tris: np.ndarray, tri_ids: np.ndarray, tpiece: np.ndarray,
                        local: np.ndarray, eps: float, same_map=None):
    """:func:`merge_coplanar` of many pieces at once (the same faces, in the same order).

    tris : (t, 3) into ``points``, grouped by piece (``tpiece`` ascending); local : (t, 3) the
    same corners as indices into each piece's own sorted vertex set. Coplanar pairs of
    triangles sharing an edge (box sides) become quads in one numpy pass; larger coplanar
    groups go through :func:`merge_coplanar`'s loop walk. Returns (face_counts, face_indices
    into the local vertex sets, labels, piece of each face).
    """
    A, B, C = points[tris[:, 0]], points[tris[:, 1]], points[tris[:, 2]]
    e1, e2 = B - A, C - A
    n = np.empty_like(e1)
    n[:, 0] = e1[:, 1] * e2[:, 2] - e1[:, 2] * e2[:, 1]
    n[:, 1] = e1[:, 2] * e2[:, 0] - e1[:, 0] * e2[:, 2]
    n[:, 2] = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    n /= np.linalg.norm(n, axis=1)[:, None]
    d = np.einsum("ij,ij->i", n, A)
    keys = np.round(np.hstack([n * 1e6, (d / max(eps, 1e-300))[:, None] / 1e3])).astype(np.int64)
    t = len(tris)
    # group the rows by (piece, plane key); group numbers follow the sorted keys
    srt = np.lexsort((keys[:, 3], keys[:, 2], keys[:, 1], keys[:, 0], tpiece))
    kk = np.hstack([tpiece[:, None], keys])[srt]
    new_group = np.ones(t, bool)
    new_group[1:] = (kk[1:] != kk[:-1]).any(axis=1)
    inv = np.empty(t, np.int64)
    inv[srt] = np.cumsum(new_group) - 1
    ng = int(inv.max()) + 1 if t else 0
    first = np.full(ng, t, np.int64)
    np.minimum.at(first, inv, np.arange(t))
    size = np.bincount(inv, minlength=ng)
    # groups in the order of their first triangle, rows of a group in order
    g_rank = np.empty(ng, np.int64)
    g_rank[np.argsort(first, kind="stable")] = np.arange(ng)
    rows = np.lexsort((np.arange(t), g_rank[inv]))
    gsize = size[np.argsort(first, kind="stable")]
    gstart = np.cumsum(gsize) - gsize
    ids = np.asarray(tri_ids, np.int64)
    gfirst_id = ids[rows[gstart]]
    same = np.ones(ng, bool)
    multi = np.nonzero(gsize > 1)[0]
    if same_map is not None and len(multi):
        same[multi] = [bool(same_map(ids[rows[gstart[g]:gstart[g] + gsize[g]]])) for g in multi.tolist()]
    # pairs sharing exactly one edge, consistently wound: the quad of the four other edges
    quad = np.zeros(ng, bool)
    loops4 = None
    pg = np.nonzero((gsize == 2) & same)[0]
    if len(pg):
        r0, r1 = rows[gstart[pg]], rows[gstart[pg] + 1]
        T = np.concatenate([local[r0], local[r1]], axis=1)  # (g, 6) corners
        src = T[:, [0, 1, 2, 3, 4, 5]]
        dst = T[:, [1, 2, 0, 4, 5, 3]]
        lo_, hi_ = np.minimum(src, dst), np.maximum(src, dst)
        same_edge = (lo_[:, :, None] == lo_[:, None, :]) & (hi_[:, :, None] == hi_[:, None, :])
        shared = same_edge.sum(axis=2) > 1  # (g, 6)
        good = shared.sum(axis=1) == 2
        bsrc = np.where(shared, np.iinfo(np.int64).max, src)
        srt = np.argsort(bsrc, axis=1, kind="stable")[:, :4]
        s4 = np.take_along_axis(src, srt, axis=1)
        d4 = np.take_along_axis(dst, srt, axis=1)
        good &= (s4[:, 1:] != s4[:, :-1]).all(axis=1)  # four distinct starts (sorted)
        loop = np.empty((len(pg), 4), np.int64)
        cur = s4[:, 0]  # the smallest vertex, where merge_coplanar starts its walk
        g_idx = np.arange(len(pg))
        for k in range(4):
            loop[:, k] = cur
            hit = s4 == cur[:, None]
            good &= hit.any(axis=1)
            cur = d4[g_idx, np.argmax(hit, axis=1)]
        good &= cur == s4[:, 0]
        good &= (np.sort(loop, axis=1) == s4).all(axis=1)
        quad[pg[good]] = True
        loops4 = loop[good]
    # faces: triangles of single groups and of groups that stay triangles, quads, walked loops
    q_of = np.full(ng, -1, np.int64)
    q_of[np.nonzero(quad)[0]] = np.arange(int(quad.sum()))
    walk = np.nonzero((gsize > 2) & same)[0]
    walked: dict = {}
    tl = local.tolist()
    for g in walk.tolist():
        rr = rows[gstart[g]:gstart[g] + gsize[g]].tolist()
        loop = _walk([tl[r] for r in rr])
        if loop is not None:
            walked[g] = loop
    # assemble in group order
    tri_rows = np.ones(ng, bool)
    tri_rows[quad] = False
    for g in walked:
        tri_rows[g] = False
    gpiece = tpiece[rows[gstart]]
    fc = np.where(tri_rows, gsize, 1)  # faces per group
    nfaces = int(fc.sum())
    counts = np.empty(nfaces, np.int64)
    labels = np.empty(nfaces, np.int64)
    fpiece = np.repeat(gpiece, fc)
    fst = np.cumsum(fc) - fc
    # triangles kept as triangles: one face per row
    tg = np.nonzero(tri_rows)[0]
    rep = gsize[tg]
    within = np.arange(int(rep.sum())) - np.repeat(np.cumsum(rep) - rep, rep)
    trows_pos = np.repeat(fst[tg], rep) + within
    trows = rows[np.repeat(gstart[tg], rep) + within]
    counts[trows_pos] = 3
    labels[trows_pos] = ids[trows]
    qg = np.nonzero(quad)[0]
    counts[fst[qg]] = 4
    labels[fst[qg]] = gfirst_id[qg]
    for g, loop in walked.items():
        counts[fst[g]] = len(loop)
        labels[fst[g]] = gfirst_id[g]
    cst = np.cumsum(counts) - counts
    indices = np.empty(int(counts.sum()), np.int64)
    indices[cst[trows_pos][:, None] + np.arange(3)] = local[trows]
    if len(qg):
        indices[cst[fst[qg]][:, None] + np.arange(4)] = loops4[q_of[qg]]
    for g, loop in walked.items():
        s = cst[fst[g]]
        indices[s:s + len(loop)] = loop
    return counts, indices, labels, fpiece


def _walk(tl: list):
    """The boundary loop of coplanar triangles (:func:`merge_coplanar`), or None."""
    count: dict = {}
    for a, b, c in tl:
        for e in ((a, b), (b, c), (c, a)):
            k = (e[0], e[1]) if e[0] < e[1] else (e[1], e[0])
            count[k] = count.get(k, 0) + 1
    boundary = {}
    for a, b, c in tl:
        for e in ((a, b), (b, c), (c, a)):
            k = (e[0], e[1]) if e[0] < e[1] else (e[1], e[0])
            if count[k] == 1:
                boundary[e[0]] = e[1]
    if not boundary:
        return None
    loop = []
    start = min(boundary)
    cur = start
    while len(loop) <= len(boundary):
        loop.append(cur)
        cur = boundary.get(cur)
        if cur is None or cur == start:
            break
    if len(loop) != len(boundary) or cur != start:
        return None
    return loop


def fracture_convex_many(points: np.ndarray, pieces: list, vor: Voronoi, eps: float, same_map=None) -> Cells:
    """:func:`fracture_convex` of many convex pieces at once, as :class:`Cells` sorted by
    (piece, cell).

    pieces : [(piece index, Piece)]. The cells that may meet a piece are found first, for all
    pieces together: a breadth-first walk from the cells of its vertices to the Voronoi
    neighbours across bisectors that cut the piece, keeping the cells that no single bisector
    separates from it (a superset of the cells :func:`fracture_convex` reaches through the cut
    faces it makes). Then every (piece, cell) pair is clipped by its cutting bisectors,
    deepest first, all pairs together one plane at a time (:func:`polytope.clip_batch`), and
    the empty results are dropped: the same cells, faces, labels and vertex bits as
    :func:`fracture_convex` (both sum the plane distances the same way).
    """
    K = len(pieces)
    if K == 0:
        return Cells.from_raw([])
    index = np.array([k for k, _ in pieces], np.int64)
    tcount = np.array([len(p.tris) for _, p in pieces], np.int64)
    T = np.concatenate([p.tris for _, p in pieces]).astype(np.int64)
    tri_ids = np.concatenate([p.tri_ids for _, p in pieces])
    tpiece = np.repeat(np.arange(K), tcount)
    m = np.int64(len(points))
    vkey = unique_ints(np.repeat(tpiece, 3) * m + T.ravel())
    vpiece = vkey // m
    vglob = vkey % m
    vcount = np.bincount(vpiece, minlength=K)
    vstart = np.cumsum(vcount) - vcount
    local = (np.searchsorted(vkey, np.repeat(tpiece, 3) * m + T.ravel()) - np.repeat(vstart[tpiece], 3)).reshape(-1, 3)
    fc, fi, flab, fpc = merge_coplanar_many(points, T, tri_ids, tpiece, local, eps, same_map)
    nf_p = np.bincount(fpc, minlength=K)
    fs_p = np.cumsum(nf_p) - nf_p
    cfp = np.repeat(fpc, fc)
    cnt_p = np.bincount(cfp, minlength=K)
    cs_p = np.cumsum(cnt_p) - cnt_p
    Vall = points[vglob]
    ns = vor.n
    near = vor.nearest(Vall)
    skey = unique_ints(vpiece * ns + near)
    spiece = skey // ns
    nseed = np.bincount(spiece, minlength=K)
    one = np.nonzero(nseed == 1)[0]
    # a piece whose vertices all lie in one (convex) cell is inside it: taken whole
    whole = _gather(Vall, vstart, vcount, fs_p, nf_p, cs_p, cnt_p, fc, fi, flab, one)
    whole.piece, whole.cell = index[one], skey[np.searchsorted(spiece, one)] % ns
    whole.convex = np.ones(len(one), bool)
    multi = nseed > 1
    if not multi.any():
        return whole
    NB, NN, DD = vor.padded()  # bisector planes of every cell (pads never cut)
    D = NB.shape[1]

    def test(pp, cc):
        """Per pair: min and max over the piece's vertices of each bisector's distance."""
        mn = np.empty((len(pp), D))
        mx = np.empty((len(pp), D))
        rep = vcount[pp]
        for r in unique_ints(rep).tolist():  # pairs grouped by the piece's vertex count
            sel = np.nonzero(rep == r)[0]
            X = Vall[vstart[pp[sel]][:, None] + np.arange(r)]  # (g, r, 3)
            dist = np.matmul(X, NN[cc[sel]].transpose(0, 2, 1)) - DD[cc[sel]][:, None, :]
            mn[sel] = dist.min(axis=1)
            mx[sel] = dist.max(axis=1)
        return mn, mx

    sel = multi[spiece]
    fp, fcell = spiece[sel], skey[sel] % ns
    seen = fp * ns + fcell
    cand_p, cand_c, cand_mx = [], [], []
    while len(fp):
        mn, mx = test(fp, fcell)
        ok = ~(mn > -eps).any(axis=1)
        fp, fcell, mx = fp[ok], fcell[ok], mx[ok]
        cand_p.append(fp)
        cand_c.append(fcell)
        cand_mx.append(mx)
        # on to the neighbours across the bisectors that cut the piece (a shared cut face of two
        # cells lies on their bisector inside the piece)
        nb = NB[fcell]
        key = unique_ints((fp[:, None] * ns + nb)[(nb >= 0) & (mx > eps)])
        key = key[~np.isin(key, seen, assume_unique=True)]
        seen = unique_ints(np.concatenate([seen, key]))
        fp, fcell = key // ns, key % ns
    pp = np.concatenate(cand_p)
    cc = np.concatenate(cand_c)
    mx = np.concatenate(cand_mx)
    srt = np.lexsort((cc, pp))
    pp, cc, mx = pp[srt], cc[srt], mx[srt]
    # cutting planes of each pair, deepest first (ties in neighbour order)
    porder = np.argsort(-mx, axis=1, kind="stable")
    ncut = (mx > eps).sum(axis=1)
    # the pieces' polytopes, one copy per pair
    Q = len(pp)
    rep = vcount[pp]
    vpos = np.cumsum(rep) - rep
    vrows = np.repeat(vstart[pp] - vpos, rep) + np.arange(int(rep.sum()))
    frep = nf_p[pp]
    fpos = np.cumsum(frep) - frep
    frows = np.repeat(fs_p[pp] - fpos, frep) + np.arange(int(frep.sum()))
    crep = cnt_p[pp]
    cpos = np.cumsum(crep) - crep
    crows = np.repeat(cs_p[pp] - cpos, crep) + np.arange(int(crep.sum()))
    batch = PT.Batch(Vall[vrows], vrows - np.repeat(vstart[pp], rep), np.repeat(np.arange(Q), rep),
                     vcount[pp].copy(), fi[crows] + np.repeat(vpos, crep), np.repeat(np.arange(Q), frep),
                     flab[frows], fc[frows])
    ids = np.arange(Q)
    done, done_ids = [], []
    step = 0
    while batch.n:
        fin = ncut[ids] <= step
        if fin.any():
            done.append(batch.take(fin))
            done_ids.append(ids[fin])
            batch, ids = batch.take(~fin), ids[~fin]
            if not batch.n:
                break
        j = porder[ids, step]
        nb = NB[cc[ids], j]
        batch, alive = PT.clip_batch(batch, NN[cc[ids], j], DD[cc[ids], j], -(nb + 1), eps)
        ids = ids[alive]
        step += 1
    if not done:
        return whole
    res = PT.Batch.concat(done)
    rid = np.concatenate(done_ids)
    # back to pair order, each polytope's vertices in clip()'s order
    porder2 = np.argsort(rid, kind="stable")
    inv = np.empty_like(porder2)
    inv[porder2] = np.arange(len(porder2))
    res = _reorder(res, inv)
    rid = rid[porder2]
    vperm = np.lexsort((res.vid, res.vpoly))
    vmap = np.empty_like(vperm)
    vmap[vperm] = np.arange(len(vperm))
    nv_q = np.bincount(res.vpoly, minlength=res.n)
    vst = np.cumsum(nv_q) - nv_q
    cpoly = np.repeat(res.fpoly, res.fcount)
    cut = Cells(res.V[vperm], nv_q, np.bincount(res.fpoly, minlength=res.n), res.fcount,
                vmap[res.cv] - vst[cpoly], res.flabel, index[pp[rid]], cc[rid], np.ones(res.n, bool))
    both = Cells.concat([whole, cut])
    return both.take(np.lexsort((both.cell, both.piece)))


def _gather(V, vstart, vcount, fstart, nface, cstart, ncorner, fc, fi, flab, sel) -> Cells:
    """The pieces ``sel`` of flat per-piece arrays as Cells (piece and cell left to the caller)."""
    def rows(start, count):
        c = count[sel]
        return np.repeat(start[sel] - (np.cumsum(c) - c), c) + np.arange(int(c.sum()))

    fr = rows(fstart, nface)
    return Cells(V[rows(vstart, vcount)], vcount[sel], nface[sel], fc[fr], fi[rows(cstart, ncorner)], flab[fr],
                 sel, sel, np.ones(len(sel), bool))


def _reorder(B, inv):
    """Batch ``B`` with its polytopes renumbered by ``inv`` (old -> new) and regrouped."""
    vp = inv[B.vpoly]
    vperm = np.argsort(vp, kind="stable")
    vmap = np.empty_like(vperm)
    vmap[vperm] = np.arange(len(vperm))
    fp = inv[B.fpoly]
    fperm = np.argsort(fp, kind="stable")
    cst = np.cumsum(B.fcount) - B.fcount
    c = B.fcount[fperm]
    crows = np.repeat(cst[fperm] - (np.cumsum(c) - c), c) + np.arange(int(c.sum()))
    nextid = np.empty_like(B.nextid)
    nextid[inv] = B.nextid
    return PT.Batch(B.V[vperm], B.vid[vperm], vp[vperm], nextid, vmap[B.cv[crows]], fp[fperm],
                    B.flabel[fperm], c)


def fracture_manifold(points: np.ndarray, piece: Piece, piece_index: int, vor: Voronoi, eps: float) -> list:
    """Cells intersected with a non-convex closed piece through manifold3d's exact trims."""
    import manifold3d as m3d

    used = unique_ints(piece.tris)
    remap = np.full(len(points), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    V0 = points[used]
    T0 = remap[piece.tris]
    # One face id per input triangle: manifold3d then reports, for every output triangle, the
    # input triangle it lies inside (and merges no coplanar triangles across UV seams). Without
    # it, or after ``as_original()``, the ids count triangles in manifold3d's own sorted order,
    # and exterior faces took normals and UVs from some other triangle, often the opposite side
    # of a wall (issue 14: 18,237 inward-facing, UV-mirrored faces in the town).
    mesh = m3d.Mesh(vert_properties=np.ascontiguousarray(V0, dtype=np.float32),
                    tri_verts=np.ascontiguousarray(T0, dtype=np.uint32),
                    face_id=np.arange(len(T0), dtype=np.uint32))
    solid = m3d.Manifold(mesh)
    if solid.status() != m3d.Error.NoError or solid.is_empty():
        return []
    base_id = int(solid.to_mesh().run_original_id[0])
    # breadth-first over the Voronoi neighbours, from the cells of the piece's vertices: the
    # cells that meet a connected solid are connected through the cut faces they share in it
    near = vor.nearest(V0)
    queue = sorted(set(near.tolist()), reverse=True)
    seen = set(queue)
    out = []
    while queue:
        i = queue.pop()
        J, N, d = vor.planes(i)
        if len(J):
            dist = V0 @ N.T - d
            if (dist.min(axis=0) > -eps).any():
                continue
            cut = np.nonzero(dist.max(axis=0) > eps)[0]
        else:
            cut = []
        part = solid
        for k in cut:
            # trim_by_plane keeps normal . x >= offset
            part = part.trim_by_plane((-N[k]).tolist(), float(-d[k]))
            if part.is_empty():
                break
        if part.is_empty():
            continue
        for comp in part.decompose():
            if comp.volume() <= eps ** 3:
                continue
            mg = comp.to_mesh()
            V = np.asarray(mg.vert_properties, dtype=np.float64)[:, :3]
            T = np.asarray(mg.tri_verts, dtype=np.int64)
            labels = _manifold_labels(mg, T, V, base_id, piece, J, N, d, len(T))
            faces, labels = _merge_same_label(T, labels, V, eps)
            out.append(RawCell(V, faces, labels, piece_index, i, False))
            for lab in set(labels):
                if lab < 0 and (-lab - 1) not in seen:
                    seen.add(-lab - 1)
                    queue.append(-lab - 1)
        queue.sort(reverse=True)
    out.sort(key=lambda c: c.cell)
    return out


def _merge_same_label(T: np.ndarray, labels: list, V: np.ndarray, eps: float):
    """Triangles of one label (inside one source triangle, or on one bisector) joined into one
    polygon where they form a single convex loop: manifold3d triangulates every face, and with
    one face id per source triangle its triangles would otherwise all stay separate faces."""
    lab = np.asarray(labels, np.int64)
    order = np.argsort(lab, kind="stable")
    bounds = np.concatenate([[0], np.nonzero(np.diff(lab[order]))[0] + 1, [len(lab)]])
    tl = T.tolist()
    faces, out_labels = [], []
    for a, b in zip(bounds[:-1].tolist(), bounds[1:].tolist()):
        rows = sorted(order[a:b].tolist())
        loop = _walk([tl[r] for r in rows]) if len(rows) > 1 else None
        if loop is not None and _convex_loop(V[loop].tolist(), eps):
            faces.append(loop)
            out_labels.append(int(lab[rows[0]]))
        else:
            faces.extend(tl[r] for r in rows)
            out_labels.extend(int(lab[r]) for r in rows)
    return faces, out_labels


def _convex_loop(P: list, eps: float) -> bool:
    """Whether the planar loop P (m points as lists) is convex (straight corners allowed).
    Plain Python: loops are a handful of points, where numpy's per-call cost dominates."""
    m = len(P)
    E = [(P[(k + 1) % m][0] - P[k][0], P[(k + 1) % m][1] - P[k][1], P[(k + 1) % m][2] - P[k][2]) for k in range(m)]
    C = []
    for k in range(m):
        a, b = E[k], E[(k + 1) % m]
        C.append((a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]))
    n = [sum(c[i] for c in C) for i in range(3)]
    ln = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]) ** 0.5
    if ln <= 0:
        return False
    lim = -eps * max((e[0] * e[0] + e[1] * e[1] + e[2] * e[2]) ** 0.5 for e in E) * ln
    return all(c[0] * n[0] + c[1] * n[1] + c[2] * n[2] >= lim for c in C)


def _manifold_labels(mg, T, V, base_id, piece, J, N, d, nt) -> list:
    """Per output triangle: source triangle id (exterior) or cut label from the nearest bisector."""
    labels = np.full(nt, -1, dtype=np.int64)
    run_index = np.asarray(mg.run_index, dtype=np.int64)
    run_ids = np.asarray(mg.run_original_id, dtype=np.int64)
    face_id = np.asarray(mg.face_id, dtype=np.int64) if len(mg.face_id) else np.full(nt, -1)
    from_source = np.zeros(nt, bool)
    for r in range(len(run_ids)):
        if run_ids[r] == base_id:
            from_source[run_index[r] // 3: run_index[r + 1] // 3] = True
    ext = from_source & (face_id >= 0) & (face_id < len(piece.tri_ids))
    labels[ext] = piece.tri_ids[face_id[ext]]
    cut = ~ext
    if cut.any() and len(J):
        c = V[T[cut]].mean(axis=1)
        k = np.argmin(np.abs(c @ N.T - d), axis=1)
        labels[cut] = -(J[k] + 1)
    return labels.tolist()
