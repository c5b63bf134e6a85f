"""Volume fracture: 3D Voronoi cells of the sites, intersected with each closed piece.

Convex pieces (most walls, slabs and frames are boxes) are clipped exactly by the cell's
bisector half-spaces with :mod:`polytope`; a breadth-first walk over the Voronoi neighbours
visits only the cells that really cut the piece, starting from the cells of its vertices.
A piece that lies inside one cell is taken whole without any clipping. Non-convex closed
pieces go through manifold3d's exact trim by plane.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import Delaunay, cKDTree

from . import polytope as PT
from .prep import Piece


@dataclass
class RawCell:
    """A fragment before authoring: a closed polyhedron in the part's local space.

    V : (n, 3) float; faces: vertex loops, outward CCW; labels: per face, >= 0 source
    triangle index (exterior), < 0 cut face ``-(j + 1)`` against site ``j``.
    """

    V: np.ndarray
    faces: list
    labels: list
    piece: int
    cell: int
    convex: bool


class Voronoi:
    """Sites with their Voronoi (Delaunay) neighbours and unit bisector planes."""

    def __init__(self, sites: np.ndarray):
        self.sites = np.asarray(sites, dtype=np.float64).reshape(-1, 3)
        n = len(self.sites)
        self.tree = cKDTree(self.sites)
        self.neighbors = _neighbors(self.sites)
        self._planes: dict = {}
        self.n = n

    def planes(self, i: int):
        """(J, normals (k, 3) unit, offsets (k,)) of the bisectors around site ``i``."""
        got = self._planes.get(i)
        if got is None:
            J = self.neighbors[i]
            if len(J) == 0:
                got = (J, np.zeros((0, 3)), np.zeros(0))
            else:
                s = self.sites
                N = s[J] - s[i]
                length = np.linalg.norm(N, axis=1)
                N = N / length[:, None]
                d = np.einsum("ij,ij->i", N, (s[J] + s[i]) * 0.5)
                got = (J, N, d)
            self._planes[i] = got
        return got


def _neighbors(sites: np.ndarray) -> list:
    n = len(sites)
    if n <= 1:
        return [np.zeros(0, np.int64) for _ in range(n)]
    if n <= 24:
        return [np.array([j for j in range(n) if j != i], dtype=np.int64) for i in range(n)]
    try:
        tri = Delaunay(sites)
    except Exception:  # degenerate (coplanar) site sets: every pair is a candidate
        return [np.array([j for j in range(n) if j != i], dtype=np.int64) for i in range(n)]
    indptr, indices = tri.vertex_neighbor_vertices
    nb = [np.sort(indices[indptr[i]:indptr[i + 1]]).astype(np.int64) for i in range(n)]
    # sites qhull left out of the triangulation (coincident) see everybody
    missing = set(range(n)) - set(np.unique(tri.simplices).tolist())
    for i in sorted(missing):
        nb[i] = np.array([j for j in range(n) if j != i], dtype=np.int64)
    return nb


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
        count: dict = {}
        for r in rows:
            a, b, c = tl[r]
            for e in ((a, b), (b, c), (c, a)):
                k = (e[0], e[1]) if e[0] < e[1] else (e[1], e[0])
                count[k] = count.get(k, 0) + 1
        boundary = {}
        for r in rows:
            a, b, c = tl[r]
            for e in ((a, b), (b, c), (c, a)):
                k = (e[0], e[1]) if e[0] < e[1] else (e[1], e[0])
                if count[k] == 1:
                    boundary[e[0]] = e[1]
        loop = []
        cur = None
        if boundary:
            start = min(boundary)
            cur = start
            while len(loop) <= len(boundary):
                loop.append(cur)
                cur = boundary.get(cur)
                if cur is None or cur == start:
                    break
        if not boundary or len(loop) != len(boundary) or cur != start:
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
    _, near = vor.tree.query(V0)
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


def fracture_manifold(points: np.ndarray, piece: Piece, piece_index: int, vor: Voronoi, eps: float) -> list:
    """Cells intersected with a non-convex closed piece through manifold3d's exact trims."""
    import manifold3d as m3d

    used = np.unique(piece.tris)
    remap = np.full(len(points), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    V0 = points[used]
    T0 = remap[piece.tris]
    mesh = m3d.Mesh(vert_properties=np.ascontiguousarray(V0, dtype=np.float32),
                    tri_verts=np.ascontiguousarray(T0, dtype=np.uint32))
    solid = m3d.Manifold(mesh)
    if solid.status() != m3d.Error.NoError or solid.is_empty():
        return []
    solid = solid.as_original()
    base_id = solid.original_id()
    # breadth-first over the Voronoi neighbours, from the cells of the piece's vertices: the
    # cells that meet a connected solid are connected through the cut faces they share in it
    _, near = vor.tree.query(V0)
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
            faces = T.tolist()
            labels = _manifold_labels(mg, T, V, base_id, piece, J, N, d, len(faces))
            out.append(RawCell(V, faces, labels, piece_index, i, False))
            for lab in set(labels):
                if lab < 0 and (-lab - 1) not in seen:
                    seen.add(-lab - 1)
                    queue.append(-lab - 1)
        queue.sort(reverse=True)
    out.sort(key=lambda c: c.cell)
    return out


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
