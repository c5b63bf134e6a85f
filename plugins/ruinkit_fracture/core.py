"""Fracture of one part: plain data in, fragments out (runs in ``ctx.map`` workers).

``fracture_part(task)`` takes a :class:`PartTask` (the part's local-space mesh, corner UVs
and normals, the resolved parameters converted to local units and a seed) and returns a
:class:`PartResult`. Nothing here touches USD, so it pickles and runs in any worker.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from ruinkit.arrays import triangulate

from . import polytope as PT
from . import patterns, prep, shell, volume


MIN_NORMAL_COS = 0.05  # source normals closer than ~87 degrees to a face's plane are not kept on it


@dataclass
class PartTask:
    path: str
    points: np.ndarray            # (n, 3) float64, local space
    face_counts: np.ndarray       # (f,) int
    face_indices: np.ndarray      # (sum counts,) int
    corner_uv: np.ndarray | None  # (sum counts, 2) or None
    corner_normals: np.ndarray | None  # (sum counts, 3) or None
    left_handed: bool
    method: str                   # auto | shell | volume
    sites: int
    site_points: np.ndarray | None  # (m, 3) local, or None
    fragment_size: float          # local units
    density_volume: float         # sites per local unit^3 (0: use fragment_size)
    density_area: float           # sites per local unit^2
    thickness: float              # local units
    shrink: float
    min_fragment_size: float      # local units
    impact_point: np.ndarray | None  # (3,) local
    impact_radius: float          # local units
    max_fragments: int
    unit_m: float                 # metres per local unit (interior UV scale)
    seed: int
    pattern: str = "uniform"      # break pattern (patterns.PATTERNS)
    up: np.ndarray | None = None  # (3,) unit world up in local space (courses)
    course_height: float = 0.0    # local units along ``up``
    course_origin: float = 0.0    # local coordinate along ``up`` of world height 0
    grain_stretch: float = 4.0    # planks: cells this many times longer along the grain


@dataclass
class Fragment:
    """One fragment, in the part's local space (authoring re-centres it).

    points (n, 3); face_counts (f,); face_indices; interior (f,) bool; st (c, 2) and
    normals (c, 3) per face corner; contacts: (fragment index in the part, area) pairs found
    inside the part by construction (shared cut faces and shell edges).
    """

    points: np.ndarray
    face_counts: np.ndarray
    face_indices: np.ndarray
    interior: np.ndarray
    st: np.ndarray
    normals: np.ndarray
    volume: float
    centroid: np.ndarray
    method: str
    piece: int
    convex: bool
    face_tri: np.ndarray = None   # (f,) a source triangle under each exterior face, -1 for cut faces
    contacts: list = field(default_factory=list)


@dataclass
class PartResult:
    path: str
    fragments: list
    messages: list
    pieces: int = 0
    closed_pieces: int = 0
    tri_face: np.ndarray | None = None  # (t,) source face of each source triangle


class _Source:
    """Source triangles with their corner UVs/normals for interpolation onto fragment corners."""

    def __init__(self, points, tri_v, tri_uv, tri_n):
        self.points = points
        self.tri_v = tri_v
        self.tri_uv = tri_uv
        self.tri_n = tri_n

    def same_map(self, ids: np.ndarray) -> bool:
        """Whether the source triangles ``ids`` share the affine UV and normal map of the first."""
        if self.tri_uv is None and self.tri_n is None:
            return True
        first = np.full(len(ids) * 3, ids[0])
        X = self.points[self.tri_v[ids].ravel()]
        uv, n = self.corner_values(X, first)
        if uv is not None and np.abs(uv - self.tri_uv[ids].reshape(-1, 2)).max() > 1e-6:
            return False
        if n is not None and np.abs(n - self.tri_n[ids].reshape(-1, 3)).max() > 1e-4:
            return False
        return True

    def corner_values(self, X: np.ndarray, tri: np.ndarray):
        """UVs and normals at points X (m, 3) lying on source triangles ``tri`` (m,)."""
        A = self.points[self.tri_v[tri, 0]]
        B = self.points[self.tri_v[tri, 1]]
        C = self.points[self.tri_v[tri, 2]]
        v0, v1, v2 = B - A, C - A, X - A
        d00 = np.einsum("ij,ij->i", v0, v0)
        d01 = np.einsum("ij,ij->i", v0, v1)
        d11 = np.einsum("ij,ij->i", v1, v1)
        d20 = np.einsum("ij,ij->i", v2, v0)
        d21 = np.einsum("ij,ij->i", v2, v1)
        den = d00 * d11 - d01 * d01
        den = np.where(np.abs(den) > 0, den, 1.0)
        b1 = (d11 * d20 - d01 * d21) / den
        b2 = (d00 * d21 - d01 * d20) / den
        bary = np.stack([1 - b1 - b2, b1, b2], axis=1)
        uv = None if self.tri_uv is None else np.einsum("ij,ijk->ik", bary, self.tri_uv[tri])
        n = None
        if self.tri_n is not None:
            n = np.einsum("ij,ijk->ik", bary, self.tri_n[tri])
        return uv, n


def build_fragments(items: list, src: _Source, unit_m: float) -> list:
    """Mesh arrays of many polyhedra in one vectorised pass (see :func:`build_fragments_flat`).

    items : [(V (n, 3), loops (list of vertex loops, or (face_counts, face_indices)),
    corner_tri (c,) source triangle per face corner or -1, method, piece, convex)]
    """
    if not items:
        return []
    counts_l, idx_l = [], []
    for V, loops, _, _, _, _ in items:
        if isinstance(loops, tuple):  # (face_counts, face_indices) already
            counts_l.append(np.asarray(loops[0], dtype=np.int64))
            idx_l.append(np.asarray(loops[1], dtype=np.int64))
        else:
            counts_l.append(np.fromiter((len(f) for f in loops), dtype=np.int64, count=len(loops)))
            idx_l.append(np.fromiter((i for f in loops for i in f), dtype=np.int64, count=int(counts_l[-1].sum())))
    return build_fragments_flat(
        np.concatenate([it[0] for it in items]), np.array([len(it[0]) for it in items]),
        np.array([len(c) for c in counts_l]), np.concatenate(counts_l), np.concatenate(idx_l),
        np.concatenate([np.asarray(it[2], dtype=np.int64) for it in items]), [it[3] for it in items],
        [it[4] for it in items], [it[5] for it in items], src, unit_m)


def build_fragments_flat(V, vcount, fcount, counts, idx_local, corner_tri, method, piece, convex,
                         src: _Source, unit_m: float) -> list:
    """Mesh arrays of many polyhedra in one vectorised pass: exterior corners (corner_tri >= 0)
    take the source's UVs and normals, interior corners get flat normals and box-projected UVs
    in metres; volumes, centroids and face areas come with them.

    V : (n, 3) vertices, polyhedron after polyhedron, vcount (P,) per polyhedron; fcount (P,)
    faces per polyhedron, counts (f,) corners per face, idx_local (sum counts,) each corner's
    vertex counted from its polyhedron's first; corner_tri (sum counts,) source triangle per
    corner or -1; method, piece, convex: one per polyhedron (method may be one str for all).
    """
    V = np.asarray(V, np.float64)
    vcount = np.asarray(vcount, np.int64)
    fcount = np.asarray(fcount, np.int64)
    counts = np.asarray(counts, np.int64)
    nfr = len(vcount)
    if nfr == 0:
        return []
    voff = np.concatenate([[0], np.cumsum(vcount)[:-1]])
    face_frag = np.repeat(np.arange(nfr), fcount)
    ccount = np.bincount(face_frag, counts, minlength=nfr).astype(np.int64)
    frag_of_corner = np.repeat(np.arange(nfr), ccount)
    idx = np.asarray(idx_local, np.int64) + voff[frag_of_corner]
    corner_tri = np.asarray(corner_tri, np.int64)
    nf = len(counts)
    corner_face = np.repeat(np.arange(nf), counts)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    # positions relative to each fragment's vertex mean, for precise sums
    frag_of_vertex = np.repeat(np.arange(nfr), vcount)
    ref = _sum_rows(V, frag_of_vertex, nfr) / np.maximum(vcount, 1)[:, None]
    P = V[idx] - ref[frag_of_corner]
    nxt = np.arange(len(idx)) + 1
    nxt[starts + counts - 1] = starts
    Q = P[nxt]
    newell = np.stack([(P[:, 1] - Q[:, 1]) * (P[:, 2] + Q[:, 2]),
                       (P[:, 2] - Q[:, 2]) * (P[:, 0] + Q[:, 0]),
                       (P[:, 0] - Q[:, 0]) * (P[:, 1] + Q[:, 1])], axis=1)
    fn_raw = _sum_rows(newell, corner_face, nf)
    face_area = 0.5 * np.linalg.norm(fn_raw, axis=1)
    fn = fn_raw / np.maximum(2 * face_area, 1e-300)[:, None]
    normals = fn[corner_face].copy()
    ext = corner_tri >= 0
    interior_face = np.ones(nf, bool)
    interior_face[corner_face[ext]] = False
    st = np.zeros((len(idx), 2))
    Pw = V[idx]
    if ext.any() and (src.tri_uv is not None or src.tri_n is not None):
        uv, n = src.corner_values(Pw[ext], corner_tri[ext])
        if uv is not None:
            st[ext] = uv
        if n is not None:
            ln = np.linalg.norm(n, axis=1)
            # a source normal that points against the face or lies in its plane (flipped, or
            # smoothed across a crease by the artist) shades the fragment inside out or black:
            # the flat normal stays there
            good = (ln > 1e-12) & (np.einsum("ij,ij->i", n, normals[ext]) > MIN_NORMAL_COS * ln)
            sub = normals[ext]
            sub[good] = n[good] / ln[good, None]
            normals[ext] = sub
    inn = ~ext
    if inn.any():
        axis = np.argmax(np.abs(fn[corner_face[inn]]), axis=1)
        keep = np.array([[1, 2], [0, 2], [0, 1]])[axis]
        st[inn] = np.take_along_axis(Pw[inn], keep, axis=1) * unit_m
    face_tri = np.full(nf, -1, dtype=np.int64)
    face_tri[corner_face[ext]] = corner_tri[ext]
    # volumes and centroids: fan triangles of every face, summed per fragment
    k = np.arange(len(idx))
    first = starts[corner_face]
    last = first + counts[corner_face] - 1
    sel = (k > first) & (k < last)
    a, b, c = P[first[sel]], P[k[sel]], P[k[sel] + 1]
    cr = np.empty_like(b)
    cr[:, 0] = b[:, 1] * c[:, 2] - b[:, 2] * c[:, 1]
    cr[:, 1] = b[:, 2] * c[:, 0] - b[:, 0] * c[:, 2]
    cr[:, 2] = b[:, 0] * c[:, 1] - b[:, 1] * c[:, 0]
    vol6 = (a * cr).sum(axis=1)
    owner = frag_of_corner[sel]
    tot = np.bincount(owner, vol6, minlength=nfr)
    mom = _sum_rows(vol6[:, None] * (a + b + c), owner, nfr)
    safe = np.where(np.abs(tot) > 1e-300, tot, 1.0)
    cen = ref + np.where((np.abs(tot) > 1e-300)[:, None], mom / (4.0 * safe[:, None]), 0.0)
    vols = tot / 6.0
    st32, n32 = st.astype(np.float32), normals.astype(np.float32)
    counts32 = counts.astype(np.int32)
    idx32 = np.asarray(idx_local).astype(np.int32)
    methods = [method] * nfr if isinstance(method, str) else list(method)
    piece = np.asarray(piece).tolist()
    convex = np.asarray(convex, bool).tolist()
    vols = vols.tolist()
    ve, fe, ce = np.cumsum(vcount).tolist(), np.cumsum(fcount).tolist(), np.cumsum(ccount).tolist()
    out = []
    v0 = f0 = c0 = 0
    for i in range(nfr):
        v1, f1, c1 = ve[i], fe[i], ce[i]
        f = Fragment(V[v0:v1], counts32[f0:f1], idx32[c0:c1], interior_face[f0:f1], st32[c0:c1], n32[c0:c1],
                     vols[i], cen[i], methods[i], piece[i], convex[i], face_tri[f0:f1])
        f.face_area = face_area[f0:f1]
        out.append(f)
        v0, f0, c0 = v1, f1, c1
    return out


def _sum_rows(x, owner, n):
    """Row sums of x grouped by owner (bincount per column: much faster than ufunc.at)."""
    return np.stack([np.bincount(owner, x[:, c], minlength=n) for c in range(x.shape[1])], axis=1)


def _thin(sites: np.ndarray, min_dist: float) -> np.ndarray:
    """Drop sites closer than ``min_dist`` to an earlier one (cells below the minimum size)."""
    if len(sites) < 2 or min_dist <= 0:
        return sites
    pairs = cKDTree(sites).query_pairs(min_dist, output_type="ndarray")
    if len(pairs) == 0:
        return sites
    drop = np.zeros(len(sites), bool)
    for a, b in sorted(map(tuple, pairs.tolist())):
        if not drop[a]:
            drop[b] = True
    return sites[~drop]


def _impact_weights(X: np.ndarray, task: PartTask) -> np.ndarray | None:
    if task.impact_point is None or task.impact_radius <= 0:
        return None
    d = np.linalg.norm(X - task.impact_point, axis=1) / task.impact_radius
    return (1.0 + d * d) ** -1.5


def _count(explicit: int, density: float, measure: float, size: float, dim: int, budget: int) -> int:
    if explicit > 0:
        n = explicit
    elif density > 0:
        n = density * measure
    else:
        n = measure / size ** dim
    return int(min(max(round(n), 1), budget))


def _winding_inside(X: np.ndarray, P: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Generalised winding number > 0.5: points inside a closed mesh."""
    A, B, C = P[tris[:, 0]], P[tris[:, 1]], P[tris[:, 2]]
    out = np.zeros(len(X), bool)
    step = max(1, 2_000_000 // max(len(tris), 1))
    for s in range(0, len(X), step):
        x = X[s:s + step, None, :]
        a, b, c = A[None] - x, B[None] - x, C[None] - x
        la, lb, lc = (np.linalg.norm(v, axis=2) for v in (a, b, c))
        num = np.einsum("ijk,ijk->ij", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("ijk,ijk->ij", a, b) * lc + np.einsum("ijk,ijk->ij", b, c) * la
               + np.einsum("ijk,ijk->ij", c, a) * lb)
        w = np.arctan2(num, den).sum(axis=1) / (2 * np.pi)
        out[s:s + step] = w > 0.5
    return out


def _volume_sites(wp, closed: list, task: PartTask, rng: np.random.Generator, pattern: str) -> np.ndarray:
    total = sum(p.volume for p in closed)
    if pattern == "shards":
        V = wp[prep.unique_ints(np.concatenate([p.tris for p in closed]))]
        return patterns.shards(V, task.fragment_size, task.max_fragments, rng)
    size = task.fragment_size
    factor = patterns.count_factor(pattern, 3, size, task.course_height) if task.sites <= 0 else 1.0
    n = _count(task.sites, task.density_volume * factor, total, size / factor ** (1 / 3), 3, task.max_fragments)
    over = 4 if (task.impact_radius > 0 or pattern in ("chunky", "courses")) else 1
    weights = np.array([p.volume for p in closed])
    per = rng.multinomial(n * over, weights / weights.sum())
    chunks = []
    for piece, k in zip(closed, per):
        if k == 0:
            continue
        V = wp[prep.unique_ints(piece.tris)]
        lo, hi = V.min(axis=0), V.max(axis=0)
        got, tries = [], 0
        need = int(k)
        while need > 0 and tries < 20:
            tries += 1
            X = lo + rng.random((max(need * 3, 8), 3)) * (hi - lo)
            X = X[_winding_inside(X, wp, piece.tris)][:need]
            got.append(X)
            need -= len(X)
        if got:
            chunks.append(np.concatenate(got))
    sites = np.concatenate(chunks) if chunks else np.zeros((0, 3))
    w = _impact_weights(sites, task)
    if w is not None and len(sites) > n:
        pick = rng.choice(len(sites), size=n, replace=False, p=w / w.sum())
        sites = sites[np.sort(pick)]
    thickness = 0.0
    if pattern == "courses":  # of a slab: 2 volume / surface
        T = np.concatenate([p.tris for p in closed])
        area = 0.5 * np.linalg.norm(np.cross(wp[T[:, 1]] - wp[T[:, 0]], wp[T[:, 2]] - wp[T[:, 0]]), axis=1).sum()
        thickness = 2.0 * total / max(area, 1e-300)
    return _shape_sites(sites, n, total, 3, task, pattern, thickness)


def _shape_sites(X: np.ndarray, n: int, measure: float, dim: int, task: PartTask, pattern: str,
                 thickness: float = 0.0) -> np.ndarray:
    """Uniformly drawn sites X moved or thinned into the part's break pattern."""
    if pattern == "courses":
        X = patterns.snap_courses(X, task.up, task.course_origin, task.course_height)
        if len(X) <= n:
            return X
        # even joints along each course: blue noise in the stretched distance (courses apart)
        h = task.course_height
        per = measure / (n * h)  # volume: horizontal area per site; shell: length per site
        if dim == 3:  # in a wall thinner than a cell is deep, the sites line up along it
            per = per / thickness if 0 < thickness < per ** 0.5 else per ** 0.5
        spacing = 0.75 * per
        A = patterns.stretch("courses", task.up, None, 1.0)
        return patterns.blue_noise(X @ A, n, spacing) @ np.linalg.inv(A)
    if pattern == "chunky" and len(X) > n:
        mean = (measure / max(n, 1)) ** (1.0 / dim)
        return patterns.blue_noise(X, n, patterns.CHUNKY_SPACING * mean)
    return X


def _pattern(task: PartTask, V: np.ndarray) -> tuple[str, np.ndarray | None]:
    """The part's break pattern (courses need a part two courses tall) and its Voronoi stretch."""
    pattern = task.pattern if task.pattern in patterns.PATTERNS else "uniform"
    if pattern == "courses" and (task.up is None or not patterns.spans_courses(V, task.up, task.course_height)):
        pattern = "uniform"
    grain = patterns.axes(V)[0][0] if pattern == "planks" and len(V) >= 2 else None
    return pattern, patterns.stretch(pattern, task.up, grain, task.grain_stretch)


def fracture_part(task: PartTask) -> PartResult:
    """Fracture one mesh part (see the module docstring)."""
    msgs: list = []
    pts = np.asarray(task.points, dtype=np.float64).reshape(-1, 3)
    counts = np.asarray(task.face_counts, dtype=np.int64)
    indices = np.asarray(task.face_indices, dtype=np.int64)
    if len(indices) and not np.isfinite(pts[prep.unique_ints(indices)]).all():
        return PartResult(task.path, [], [f"{task.path}: left whole: it has NaN or infinite points"])
    tri_c, tri_face = triangulate(pts[indices] if len(indices) else pts[:0], counts, np.arange(len(indices)))
    tri_c = tri_c.astype(np.int64)
    if task.left_handed:
        tri_c = tri_c[:, ::-1]
    if len(tri_c) == 0:
        return PartResult(task.path, [], [f"{task.path}: left whole: it has no faces with area"])
    tri_v = indices[tri_c]
    tri_uv = None if task.corner_uv is None else np.asarray(task.corner_uv, np.float64)[tri_c]
    tri_n = None if task.corner_normals is None else np.asarray(task.corner_normals, np.float64)[tri_c]
    src = _Source(pts, tri_v, tri_uv, tri_n)
    used = pts[prep.unique_ints(tri_v)]
    diag = float(np.linalg.norm(used.max(axis=0) - used.min(axis=0)))
    if diag <= 0:
        return PartResult(task.path, [], [f"{task.path}: left whole: all its points coincide"])
    tol = diag * prep.REL_TOL
    wp, pieces = prep.split_pieces(pts, tri_v, np.arange(len(tri_v)), tol)
    if not pieces:
        return PartResult(task.path, [], [f"{task.path}: left whole: it has no faces with area"])
    rng = np.random.default_rng(task.seed)
    want_volume = []
    for k, p in enumerate(pieces):
        if task.method == "shell":
            want_volume.append(False)
        elif task.method == "volume" and not p.closed:
            want_volume.append(False)
        else:
            want_volume.append(p.closed)
    if task.method == "volume" and not all(want_volume):
        n_open = sum(1 for w in want_volume if not w)
        msgs.append(f"{task.path}: {n_open} of {len(pieces)} piece(s) are not closed; "
                    "they use the shell method instead of volume")
    frags: list = []
    closed = [p for p, w in zip(pieces, want_volume) if w]
    if closed:
        frags.extend(_volume(wp, pieces, want_volume, closed, task, src, rng, tol, msgs))
    open_idx = [k for k, w in enumerate(want_volume) if not w]
    if open_idx:
        frags.extend(_shell(wp, pieces, open_idx, task, src, rng, tol, tri_uv))
    result = PartResult(task.path, frags, msgs, len(pieces), sum(p.closed for p in pieces), tri_face)
    return result


def _volume(wp, pieces, want_volume, closed, task, src, rng, tol, msgs) -> list:
    pattern, stretch = _pattern(task, wp[prep.unique_ints(np.concatenate([p.tris for p in closed]))])
    if task.site_points is not None and len(task.site_points):
        sites = np.asarray(task.site_points, dtype=np.float64).reshape(-1, 3)
        sites = sites[np.isfinite(sites).all(axis=1)]
        stretch = None  # explicit sites: exactly their cells
    else:
        sites = _volume_sites(wp, closed, task, rng, pattern)
    if len(sites) == 0:
        sites = np.array([wp[prep.unique_ints(closed[0].tris)].mean(axis=0)])
    sites = np.unique(sites, axis=0) if len(sites) > 1 else sites
    sites = _thin(sites, 0.0 if pattern == "shards" else task.min_fragment_size)
    vor = volume.Voronoi(sites, stretch)
    cells = volume.fracture_convex_many(
        wp, [(k, p) for k, (p, w) in enumerate(zip(pieces, want_volume)) if w and p.convex], vor, tol,
        src.same_map)
    other = [c for k, (p, w) in enumerate(zip(pieces, want_volume)) if w and not p.convex
             for c in volume.fracture_manifold(wp, p, k, vor, tol)]
    if other:  # back in piece order (the cells of a piece keep theirs)
        cells = volume.Cells.concat([cells, volume.Cells.from_raw(other)])
        cells = cells.take(np.argsort(cells.piece, kind="stable"))
    built = _build_cells(cells, src, task.unit_m)
    min_size = task.min_fragment_size
    if pattern == "shards":  # thin: a shard's size is its area ((2 min_size)^2) times the pane's thickness
        T = np.concatenate([p.tris for p in closed])
        area = 0.5 * np.linalg.norm(np.cross(wp[T[:, 1]] - wp[T[:, 0]], wp[T[:, 2]] - wp[T[:, 0]]), axis=1).sum()
        thick = 2.0 * sum(p.volume for p in closed) / max(area, 1e-300)
        min_size = (thick * (2.0 * min_size) ** 2) ** (1.0 / 3.0)  # crumbs make the physics unstable
    cells, built = _merge_small(cells, built, min_size, tol,
                                lambda c: _build_cells(volume.Cells.from_raw([c]), src, task.unit_m)[0])
    # slivers of no measurable volume where a cell grazes a piece are dropped
    C = len(cells)
    keep = np.array([f.volume > tol ** 3 for f in built], bool).reshape(C)
    exact = cells.convex.copy()
    exact[list(cells.members)] = True
    pos = np.cumsum(keep) - 1
    # which fragment holds each (piece, cell): the exact ones, merged cells by their members
    m = np.int64(max(int(cells.cell.max()) + 1 if C else 1, 1))
    reg = np.nonzero(keep & exact)[0]
    rk = [cells.piece[reg] * m + cells.cell[reg]]
    rp = [pos[reg]]
    for k, mem in cells.members.items():
        if keep[k]:
            rk.append(cells.piece[k] * m + np.asarray(mem, np.int64))
            rp.append(np.full(len(mem), pos[k]))
    rk, rp = np.concatenate(rk), np.concatenate(rp)
    srt = np.argsort(rk, kind="stable")
    rk, rp = rk[srt], rp[srt]
    # in-piece contacts: the cut faces of an exact fragment against the fragment of that cell
    face_of = np.repeat(np.arange(C), cells.fcount)
    lab = cells.labels
    sel = np.nonzero((lab < 0) & keep[face_of] & exact[face_of])[0]
    fo = face_of[sel]
    look = cells.piece[fo] * m + (-lab[sel] - 1)
    at = np.minimum(np.searchsorted(rk, look), max(len(rk) - 1, 0))
    found = (rk[at] == look) if len(rk) else np.zeros(len(look), bool)
    other_pos = rp[at]
    ok = found & (other_pos != pos[fo])
    face_area = np.concatenate([f.face_area for f in built]) if built else np.zeros(0)
    src_pos, dst_pos, a = pos[fo][ok], other_pos[ok], face_area[sel][ok]
    n_out = int(keep.sum())
    key, inv = np.unique(src_pos * n_out + dst_pos, return_inverse=True)
    sums = np.bincount(inv.ravel(), a, minlength=len(key))
    frags = [f for f, k in zip(built, keep.tolist()) if k]
    for f, e in zip(frags, exact[keep].tolist()):
        f.exact_cuts = e
    kp, kd = (key // max(n_out, 1)).tolist(), (key % max(n_out, 1)).tolist()
    for p_, d_, a_ in zip(kp, kd, sums.tolist()):
        frags[p_].contacts.append((d_, a_))
    return frags


def _build_cells(cells, src, unit_m) -> list:
    """Fragments of :class:`volume.Cells`: exterior corners carry their source triangle."""
    ct = np.repeat(cells.labels, cells.counts)
    return build_fragments_flat(cells.V, cells.vcount, cells.fcount, cells.counts, cells.idx, np.where(ct >= 0, ct, -1),
                                "volume", cells.piece, cells.convex, src, unit_m)


def _merge_small(cells, built: list, min_size: float, tol: float, build) -> tuple:
    """Join cells of a convex piece smaller than ``min_size`` (cube root of the volume) to the
    neighbour cell of the same piece they share the largest cut face with.

    Both sides of a cut are the same polygon, so the union is the two polyhedra without that
    face pair, welded: closed, but no longer convex. A merge that would not give a closed
    mesh (a vertex on one side only) is not made. cells : :class:`volume.Cells`; returns the
    cells and fragments after the merges.
    """
    if min_size <= 0 or not len(cells):
        return cells, built
    conv = np.nonzero(cells.convex)[0].tolist()
    vols = {k: built[k].volume for k in conv}
    if not any(np.cbrt(max(v, 0.0)) < min_size for v in vols.values()):
        return cells, built
    by_key = {(p, c): k for k, p, c in zip(conv, cells.piece[conv].tolist(), cells.cell[conv].tolist())}
    _, _, fs, fe, _, _ = cells._bounds()
    owner = list(range(len(cells)))

    group_vol = dict(vols)
    small = sorted((v, k) for k, v in vols.items() if np.cbrt(max(v, 0.0)) < min_size)
    for _, k in small:
        r = prep.union_root(owner, k)
        if np.cbrt(max(group_vol[r], 0.0)) >= min_size:
            continue
        piece = int(cells.piece[k])
        areas = built[k].face_area
        best, best_area = None, 0.0
        for f, lab in enumerate(cells.labels[fs[k]:fe[k]].tolist()):
            if lab < 0:
                j = by_key.get((piece, -lab - 1))
                if j is not None and prep.union_root(owner, j) != r and areas[f] > best_area:
                    best, best_area = j, areas[f]
        if best is None:
            continue
        rb = prep.union_root(owner, best)
        owner[r] = rb
        group_vol[rb] = group_vol[rb] + group_vol[r]
    groups: dict = {}
    for k in range(len(cells)):
        groups.setdefault(prep.union_root(owner, k), []).append(k)
    if all(len(g) == 1 for g in groups.values()):
        return cells, built
    parts, run, out_built = [], [], []
    for rep in sorted(groups, key=lambda g: min(groups[g])):
        members = groups[rep]
        merged = None if len(members) == 1 else _union_cells([cells.raw(k) for k in members],
                                                             [vols[k] for k in members], tol)
        if merged is None:
            run.extend(members)
            out_built.extend(built[k] for k in members)
        else:
            if run:
                parts.append(cells.take(run))
                run = []
            parts.append(volume.Cells.from_raw([merged]))
            out_built.append(build(merged))
    if run:
        parts.append(cells.take(run))
    return volume.Cells.concat(parts), out_built


def _union_cells(cells: list, volumes: list, tol: float):
    from .volume import RawCell
    from .prep import weld

    ids = {c.cell for c in cells}
    V_all, faces, labels = [], [], []
    base = 0
    for c in cells:
        V_all.append(c.V)
        for f, lab in zip(c.loops(), c.labels):
            if lab < 0 and (-lab - 1) in ids:
                continue  # the face between two members
            faces.append([i + base for i in f])
            labels.append(lab)
        base += len(c.V)
    V = np.vstack(V_all)
    index, U = weld(V, tol * 10)
    faces = [[int(index[i]) for i in f] for f in faces]
    faces = [[f[k] for k in range(len(f)) if f[k] != f[k - 1]] for f in faces]
    keep = [len(f) >= 3 for f in faces]
    faces = [f for f, ok in zip(faces, keep) if ok]
    labels = [lab for lab, ok in zip(labels, keep) if ok]
    edges: dict = {}
    for f in faces:
        for k in range(len(f)):
            e = (f[k], f[(k + 1) % len(f)])
            edges[e] = edges.get(e, 0) + 1
    if any(n != 1 or edges.get((b, a)) != 1 for (a, b), n in edges.items()):
        return None
    big = cells[int(np.argmax(volumes))]
    V, faces = PT.compact(U, faces)
    out = RawCell(V, faces, labels, big.piece, big.cell, False)
    out.members = sorted(ids)
    return out


def _shell(wp, pieces, open_idx, task, src, rng, tol, tri_uv) -> list:
    """Shell fragments of the open pieces (see :mod:`shell`)."""
    tris = np.concatenate([pieces[k].tris for k in open_idx])
    tri_ids = np.concatenate([pieces[k].tri_ids for k in open_idx])
    piece_of = np.concatenate([np.full(len(pieces[k].tris), k) for k in open_idx])
    uv = None if tri_uv is None else tri_uv[tri_ids]
    nrm = None if src.tri_n is None else src.tri_n[tri_ids]
    patches = shell.build_patches(wp, tris, uv, tol, piece_of, nrm)
    total_area = sum(pa.area for pa in patches)
    n_total = _count(task.sites, task.density_area, total_area, task.fragment_size, 2, task.max_fragments)
    frags: list = []
    edge_recs: list = []  # (edge key, t0, t1, fragment, edge length)
    expect = np.array([pa.area for pa in patches]) / max(total_area, 1e-300) * n_total
    n_p = np.floor(expect + rng.random(len(patches))).astype(int)
    patch_piece = np.array([piece_of[pa.tris[0]] for pa in patches])
    pattern, stretch = _pattern(task, wp[prep.unique_ints(tris)])
    if task.sites <= 0 and pattern in ("courses", "chunky"):  # more (courses) or fewer (chunky) cells
        factor = patterns.count_factor(pattern, 2, task.fragment_size, task.course_height)
        n_p = np.floor(expect * factor + rng.random(len(patches))).astype(int)
    ctx = _ShellCtx(wp, tris, tri_ids, task, src, tol, frags, edge_recs)
    ctx.metric = None if stretch is None else stretch @ stretch
    for k in open_idx:
        mine = np.nonzero(patch_piece == k)[0]
        patch_sites = {}
        for pi in mine:
            n = int(n_p[pi])
            if n <= 0:
                continue
            pa = patches[pi]
            if task.impact_radius > 0 and task.impact_point is not None:
                X = shell.sample_on_triangles(wp, tris[pa.tris], 4 * n, rng)
                w = _impact_weights(X, task)
                X = X[np.sort(rng.choice(len(X), size=n, replace=False, p=w / w.sum()))]
            elif pattern == "shards":
                X = patterns.shards(wp[prep.unique_ints(tris[pa.tris])], task.fragment_size, task.max_fragments, rng)
            else:
                X = shell.sample_on_triangles(wp, tris[pa.tris], n * (4 if pattern in ("chunky", "courses") else 1),
                                              rng)
                X = _shape_sites(X, n, pa.area, 2, task, pattern)
            patch_sites[pi] = X if pattern == "shards" else _thin(X, task.min_fragment_size)
        all_sites = np.concatenate([patch_sites[pi] for pi in sorted(patch_sites)]) if patch_sites else None
        groups: dict = {}
        lonely = [pi for pi in mine if pi not in patch_sites]
        if lonely:
            if all_sites is None:
                groups[0] = lonely
            else:
                cen = np.array([patches[pi].centroid for pi in lonely])
                _, near = cKDTree(all_sites).query(cen)
                for pi, g in zip(lonely, near.tolist()):
                    groups.setdefault(g, []).append(pi)
        for pi in mine:
            if pi in patch_sites:
                _cut_patch(ctx, patches[pi], patch_sites[pi], k)
        for g in sorted(groups):
            outlines = []
            for pi in groups[g]:
                pa = patches[pi]
                for li, loop in enumerate(pa.loops):
                    outlines.append((pa, None, None, pa.loop_tris[li], loop))
            _emit(ctx, outlines, k, convex=len(outlines) == 1)
    _emit_whole(ctx)
    _edge_contacts(edge_recs, frags, task.thickness, tol, wp)
    items = _frusta_batch([p.item for p in frags], task.thickness, task.shrink)
    built = build_fragments(items, src, task.unit_m)
    for f, p in zip(built, frags):
        f.contacts = p.contacts
    return built


class _Pending:
    """A shell fragment waiting for the batched array build."""

    def __init__(self, item, bis):
        self.item = item
        self.contacts: list = []
        self._bis = bis


class _ShellCtx:
    def __init__(self, wp, tris, tri_ids, task, src, tol, frags, edge_recs):
        self.wp, self.tris, self.tri_ids, self.task = wp, tris, tri_ids, task
        self.src, self.tol, self.frags, self.edge_recs = src, tol, frags, edge_recs
        self.whole: list = []  # (pending fragment, [(normal, rows, loop)]) of uncut outlines
        self.metric = None  # (3, 3) squared stretch of the break pattern, or None


def _to2d(wp, pa, loop):
    q = wp[loop] - pa.origin
    return np.stack([q @ pa.u, q @ pa.v], axis=1)


def _cut_patch(ctx, pa, X, k):
    wp, tol, frags, task = ctx.wp, ctx.tol, ctx.frags, ctx.task
    S2 = np.stack([(X - pa.origin) @ pa.u, (X - pa.origin) @ pa.v], axis=1)
    ns = len(S2)
    for li, loop in enumerate(pa.loops):
        P2 = _to2d(wp, pa, loop)
        labels0 = [("e", int(loop[i]), int(loop[(i + 1) % len(loop)])) for i in range(len(loop))]
        made = {}
        for i in range(ns):
            poly = (P2, labels0)
            if ns > 1:
                D = S2 - S2[i]
                if ctx.metric is not None:  # the pattern's stretched distance, in the patch plane
                    B = np.stack([pa.u, pa.v], axis=1)
                    D = D @ (B.T @ ctx.metric @ B)
                L = np.linalg.norm(D, axis=1)
                D[i] = 0
                L[i] = 1
                N = D / L[:, None]
                d = np.einsum("ij,ij->i", N, (S2 + S2[i]) * 0.5)
                dist = P2 @ N.T - d
                dist[:, i] = -1.0  # a site is no bisector of itself
                if (dist.min(axis=0) > -tol).any():
                    continue
                for j in np.argsort(-dist.max(axis=0), kind="stable"):
                    if j == i or dist[:, j].max() <= tol:
                        continue
                    poly = shell.clip2(poly[0], poly[1], N[j], d[j], ("s", int(j)), tol)
                    if poly is None:
                        break
                if poly is None:
                    continue
            if shell.polygon_area2(poly[0]) <= tol * tol:
                continue
            made[i] = len(frags)
            whole = poly[0] is P2
            _emit(ctx, [(pa, None if whole else poly[0], poly[1], pa.loop_tris[li], loop)], k,
                  convex=True)
        # contacts across bisectors inside this convex polygon
        for i, fi in made.items():
            f = frags[fi]
            for j, length in f._bis:
                if j in made:
                    f.contacts.append((made[j], length * task.thickness))
            f._bis = []


def _emit(ctx, outlines, k, convex: bool):
    """Extrude outlines into frusta (vectorised over the outlines) and add them as one fragment.

    outlines : [(patch, 2D outline or None for the whole loop, edge labels or None, rows, loop)]
    """
    wp, tris = ctx.wp, ctx.tris
    fi = len(ctx.frags)
    if all(o[1] is None for o in outlines):
        # only uncut polygons: their arrays are made for all such fragments at once (_emit_whole)
        pend = _Pending(None, [])
        pend._fi = fi
        pend._whole = (k, convex, [(pa.normal, rows, loop) for pa, _, _, rows, loop in outlines])
        ctx.frags.append(pend)
        ctx.whole.append(pend)
        return
    O_list, tri_list, nrm_list, sizes, bis = [], [], [], [], []
    for pa, P2, labels, rows, loop in outlines:
        rows = np.asarray(rows)
        if P2 is None:
            # an uncut convex polygon: its corners are the source's own vertices
            O = wp[loop]
            tr = tris[rows]
            hit = (tr[None, :, :] == np.asarray(loop)[:, None, None]).any(axis=2)
            src_rows = rows[np.argmax(hit, axis=1)]
            labels = [("e", int(loop[i]), int(loop[(i + 1) % len(loop)])) for i in range(len(loop))]
        else:
            trisP = tris[rows]
            A, B, C = wp[trisP[:, 0]], wp[trisP[:, 1]], wp[trisP[:, 2]]
            a2 = np.stack([(A - pa.origin) @ pa.u, (A - pa.origin) @ pa.v], axis=1)
            b2 = np.stack([(B - pa.origin) @ pa.u, (B - pa.origin) @ pa.v], axis=1)
            c2 = np.stack([(C - pa.origin) @ pa.u, (C - pa.origin) @ pa.v], axis=1)
            bary = _bary2(P2, a2, b2, c2)  # (m, t, 3)
            best = np.argmax(bary.min(axis=2), axis=1)
            bb = bary[np.arange(len(P2)), best]
            O = bb[:, :1] * A[best] + bb[:, 1:2] * B[best] + bb[:, 2:3] * C[best]
            src_rows = rows[best]
        O_list.append(O)
        tri_list.append(ctx.tri_ids[src_rows])
        nrm_list.append(np.repeat(pa.normal[None], len(O), axis=0))
        sizes.append(len(O))
        m = len(O)
        if P2 is None:
            lp = [int(x) for x in loop]
            for i in range(m):
                a, b = lp[i], lp[i + 1 if i + 1 < m else 0]
                if a < b:
                    ctx.edge_recs.append(((k, a, b), 0.0, 1.0, fi, -1.0))
                else:
                    ctx.edge_recs.append(((k, b, a), 0.0, 1.0, fi, -1.0))
            continue
        for i in range(m):
            lab = labels[i]
            j = i + 1 if i + 1 < m else 0
            if lab[0] == "e":
                a, b = lab[1], lab[2]
                if a > b:
                    a, b = b, a
                pa_, pb_ = wp[a], wp[b]
                e = pb_ - pa_
                ee = float(e @ e)
                if ee > 0:
                    t0 = float((O[i] - pa_) @ e / ee)
                    t1 = float((O[j] - pa_) @ e / ee)
                    ctx.edge_recs.append(((k, a, b), min(t0, t1), max(t0, t1), fi, ee ** 0.5))
            else:
                bis.append((lab[1], float(np.linalg.norm(O[j] - O[i]))))
    O = np.concatenate(O_list)
    src_tri = np.concatenate(tri_list)
    nrm = np.concatenate(nrm_list)
    sizes = np.asarray(sizes)
    # the frusta themselves are built for all fragments at once (:func:`_frusta_batch`)
    ctx.frags.append(_Pending((O, src_tri, nrm, sizes, k, convex), bis))


def _emit_whole(ctx) -> None:
    """:func:`_emit` of every fragment made of uncut convex polygons, in one numpy pass: the
    corners are the source's own vertices, each takes the first of its polygon's triangles that
    has it, and every polygon edge is a whole-edge record for :func:`_edge_contacts`."""
    pend = ctx.whole
    ctx.whole = []
    if not pend:
        return
    outl = [o for p in pend for o in p._whole[2]]
    frag_of = np.repeat(np.arange(len(pend)), [len(p._whole[2]) for p in pend])
    sizes = np.array([len(o[2]) for o in outl], np.int64)
    nrows = np.array([len(o[1]) for o in outl], np.int64)
    loop = np.fromiter((v for o in outl for v in o[2]), np.int64, int(sizes.sum()))
    rows = np.fromiter((r for o in outl for r in o[1]), np.int64, int(nrows.sum()))
    normal = np.array([o[0] for o in outl], np.float64).reshape(-1, 3)
    o_of = np.repeat(np.arange(len(outl)), sizes)  # outline of each corner
    # candidate triangles of each corner: its outline's rows, in order
    rstart = np.cumsum(nrows) - nrows
    cand = nrows[o_of]
    c_of = np.repeat(np.arange(len(loop)), cand)
    pos = np.arange(int(cand.sum())) - np.repeat(np.cumsum(cand) - cand, cand)
    row = rows[rstart[o_of[c_of]] + pos]
    hit = (ctx.tris[row] == loop[c_of][:, None]).any(axis=1)
    big = np.iinfo(np.int64).max
    first = np.minimum.reduceat(np.where(hit, pos, big), np.cumsum(cand) - cand)
    first[first == big] = 0  # as argmax with no hit
    src_rows = rows[rstart[o_of] + first]
    O = ctx.wp[loop]
    src_tri = ctx.tri_ids[src_rows]
    nrm = normal[o_of]
    # whole-edge records: (piece, low, high), 0, 1, fragment, -1
    nxt = np.arange(1, len(loop) + 1)
    st = np.cumsum(sizes) - sizes
    nxt[st + sizes - 1] = st
    a, b = loop, loop[nxt]
    lo, hi = np.minimum(a, b).tolist(), np.maximum(a, b).tolist()
    fis = np.array([p._fi for p in pend], np.int64)[frag_of[o_of]].tolist()
    kp = np.array([p._whole[0] for p in pend], np.int64)[frag_of[o_of]].tolist()
    ctx.edge_recs.extend(((k, x, y), 0.0, 1.0, f, -1.0) for k, x, y, f in zip(kp, lo, hi, fis))
    # each fragment's arrays, outline after outline
    fo = np.bincount(frag_of, minlength=len(pend))
    fc = np.bincount(frag_of, sizes, minlength=len(pend)).astype(np.int64)
    ce, se = np.cumsum(fc).tolist(), np.cumsum(fo).tolist()
    c0 = s0 = 0
    for p, c1, s1 in zip(pend, ce, se):
        k, convex, _ = p._whole
        p.item = (O[c0:c1], src_tri[c0:c1], nrm[c0:c1], sizes[s0:s1], k, convex)
        del p._whole
        c0, s0 = c1, s1


def _frusta_batch(raws: list, thickness: float, shrink: float) -> list:
    """Frusta of many shell fragments in one vectorised pass.

    raws : [(O, src_tri, nrm, sizes, piece, convex)] as :func:`_emit` collects them. The back
    corners of every outline are computed at once (outlines are independent, so the values are
    those of a per-fragment pass) and the face topology, which depends on the outline sizes
    only, is shared between fragments of the same sizes. Returns :func:`build_fragments` items.
    """
    if not raws:
        return []
    O = np.concatenate([r[0] for r in raws])
    nrm = np.concatenate([r[2] for r in raws])
    sizes = np.concatenate([np.asarray(r[3], np.int64) for r in raws])
    Bk = _back_corners(O, nrm, sizes, thickness, shrink)
    topo: dict = {}
    out = []
    c = 0
    for Of, src_tri, _, sz, piece, convex in raws:
        m = len(Of)
        key = tuple(sz.tolist()) if isinstance(sz, np.ndarray) else tuple(sz)
        t = topo.get(key)
        if t is None:
            t = topo[key] = _frustum_topology(np.asarray(sz, np.int64))
        ct = np.full(6 * m, -1, np.int64)
        ct[:m] = src_tri
        out.append((np.vstack([Of, Bk[c:c + m]]), t, ct, "shell", piece, convex))
        c += m
    return out


def _back_corners(O, nrm, sizes, thickness, shrink):
    """Back-face corners of convex outlines: each corner moved inward by ``thickness`` and
    shrunk by ``shrink`` about its outline's area centroid (see :func:`_frusta_batch`)."""
    L = len(sizes)
    m = len(O)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    loop_of = np.repeat(np.arange(L), sizes)
    nxt = np.arange(m) + 1
    nxt[starts + sizes - 1] = starts
    # area-weighted centroid of each outline (fan about its first corner)
    first = O[starts[loop_of]]
    a, b = O - first, O[nxt] - first
    cr = np.empty_like(a)  # np.cross, without its per-call overhead (same arithmetic)
    cr[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    cr[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    cr[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    w = np.einsum("ij,ij->i", cr, nrm)
    wsum = np.bincount(loop_of, w, minlength=L)
    cx = np.stack([np.bincount(loop_of, w * (a + b)[:, c], minlength=L) for c in range(3)], axis=1)
    cen = first[starts] + cx / (3.0 * np.where(np.abs(wsum) > 0, wsum, 1.0))[:, None]
    flat = np.abs(wsum) <= 0
    if flat.any():
        cen[flat] = np.stack([np.bincount(loop_of, O[:, c], minlength=L) for c in range(3)], axis=1)[flat] / sizes[flat, None]
    C = cen[loop_of]
    return C + (O - C) * (1.0 - shrink) - nrm * thickness


def _frustum_topology(sizes):
    """(face_counts, face_indices) of the frusta over outlines of ``sizes`` corners: outer loops,
    back loops (reversed), then one quad per outline edge; vertices are [outer corners, back corners]."""
    L = len(sizes)
    m = int(sizes.sum())
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    loop_of = np.repeat(np.arange(L), sizes)
    k = np.arange(m)
    nxt = k + 1
    nxt[starts + sizes - 1] = starts
    rev = starts[loop_of] + (starts[loop_of] + sizes[loop_of] - 1 - k)
    quads = np.stack([nxt, k, m + k, m + nxt], axis=1).ravel()
    counts = np.concatenate([sizes, sizes, np.full(m, 4)])
    idx = np.concatenate([k, m + rev, quads])
    return counts, idx


def _bary2(P, a, b, c):
    """Barycentric coordinates of points P (m, 2) in triangles (t, 2 each): (m, t, 3)."""
    v0, v1 = b - a, c - a
    den = v0[:, 0] * v1[:, 1] - v0[:, 1] * v1[:, 0]
    den = np.where(np.abs(den) > 0, den, 1e-300)
    w = P[:, None, :] - a[None]
    l1 = (w[..., 0] * v1[None, :, 1] - w[..., 1] * v1[None, :, 0]) / den
    l2 = (v0[None, :, 0] * w[..., 1] - v0[None, :, 1] * w[..., 0]) / den
    return np.stack([1 - l1 - l2, l1, l2], axis=2)


def _edge_contacts(recs, frags, thickness, tol, wp):
    """Shell fragments sharing a stretch of a mesh edge touch along it (length x thickness).

    recs : [((piece, a, b), t0, t1, fragment, edge length or -1)]. Records are grouped by edge;
    every two of a group from different fragments touch over the overlap of their [t0, t1].
    Groups of two (an edge between two fragments) are done in numpy, larger ones pair by pair;
    the sums per fragment pair run in the order of the sorted edges either way.
    """
    if not recs:
        return
    recs.sort(key=lambda r: (r[0], r[3], r[1]))
    n = len(recs)
    piece = np.fromiter((r[0][0] for r in recs), np.int64, n)
    ea = np.fromiter((r[0][1] for r in recs), np.int64, n)
    eb = np.fromiter((r[0][2] for r in recs), np.int64, n)
    t0 = np.fromiter((r[1] for r in recs), np.float64, n)
    t1 = np.fromiter((r[2] for r in recs), np.float64, n)
    fi = np.fromiter((r[3] for r in recs), np.int64, n)
    ln = np.fromiter((r[4] for r in recs), np.float64, n)
    new = np.ones(n, bool)
    new[1:] = (piece[1:] != piece[:-1]) | (ea[1:] != ea[:-1]) | (eb[1:] != eb[:-1])
    start = np.nonzero(new)[0]
    size = np.diff(np.append(start, n))
    # record pairs (x, y), x before y in the sorted order, of each edge group
    xs, ys, gs = [start[size == 2]], [start[size == 2] + 1], [np.nonzero(size == 2)[0]]
    for g in np.nonzero(size > 2)[0].tolist():
        x, y = np.triu_indices(int(size[g]), 1)
        xs.append(start[g] + x)
        ys.append(start[g] + y)
        gs.append(np.full(len(x), g))
    x, y, g = np.concatenate(xs), np.concatenate(ys), np.concatenate(gs)
    order = np.lexsort((y, x))  # edge by edge, pairs in (x, y) order
    x, y, g = x[order], y[order], g[order]
    keep = fi[x] != fi[y]
    x, y = x[keep], y[keep]
    length = np.where(ln[x] >= 0, ln[x], np.linalg.norm(wp[eb[x]] - wp[ea[x]], axis=1))
    over = (np.minimum(t1[x], t1[y]) - np.maximum(t0[x], t0[y])) * length
    ok = over > tol
    i, j, area = np.minimum(fi[x], fi[y])[ok], np.maximum(fi[x], fi[y])[ok], over[ok] * thickness
    if not len(i):
        return
    m = np.int64(len(frags))
    key, inv = np.unique(i * m + j, return_inverse=True)
    sums = np.bincount(inv.ravel(), area, minlength=len(key))
    for a, b, s_ in zip((key // m).tolist(), (key % m).tolist(), sums.tolist()):
        frags[a].contacts.append((b, s_))
        frags[b].contacts.append((a, s_))
