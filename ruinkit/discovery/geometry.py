"""What the geometry of a prim says: world-space summaries of its triangles, and the tests
discovery puts them to (does it stand like a building, lie like the ground, hold several
buildings in one mesh).

Everything is measured in world space with the stage's up axis; sizes in metres go through
``metersPerUnit``. A summary (``Geom``) adds up: a group's is the sum of its meshes'.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pxr import Usd, UsdGeom


# Thresholds, in metres: a building is at least this tall and this wide ...
MIN_BUILDING_HEIGHT_M = 2.2
MIN_BUILDING_WIDTH_M = 1.5
# ... no longer than this many times its height, and stands no higher above the floor than this
MAX_BUILDING_ELONGATION = 15.0
STAND_TOLERANCE_M = 1.0
# ground: at least this much upward-facing area near its bottom
MIN_GROUND_AREA_M2 = 20.0
UP_FACING = 0.7  # n . up above this is "facing up"
SLOPED = 0.2     # |n . up| under this is "vertical"
# a door or window panel: a connected piece this thin, and no larger than this
PANEL_THICKNESS_M = 0.3
PANEL_MAX_SIZE_M = 3.5


@dataclass
class Geom:
    """Area-weighted facts about a set of world-space triangles.

    lo, hi : (3,) bounds. area : total area. a_up / a_down / a_vert : area facing up, down,
    sideways. a_side : (4,) vertical area facing +h0, -h0, +h1, -h1 (the horizontal axes).
    cap_h, cap_a : heights and projected (horizontal) areas of the upward-facing triangles.
    """

    lo: np.ndarray
    hi: np.ndarray
    area: float
    a_up: float
    a_down: float
    a_vert: float
    a_side: np.ndarray
    cap_h: np.ndarray
    cap_a: np.ndarray

    cap_sum: float | None = None  # cap_a.sum(), when the caller has it

    def __post_init__(self):
        self.size = self.hi - self.lo
        if self.cap_sum is None:
            self.cap_sum = float(self.cap_a.sum()) if len(self.cap_a) else 0.0

    @staticmethod
    def merge(geoms) -> "Geom | None":
        geoms = [g for g in geoms if g is not None]
        if not geoms:
            return None
        if len(geoms) == 1:
            return geoms[0]
        return Geom(np.minimum.reduce([g.lo for g in geoms]), np.maximum.reduce([g.hi for g in geoms]),
                    sum(g.area for g in geoms), sum(g.a_up for g in geoms), sum(g.a_down for g in geoms),
                    sum(g.a_vert for g in geoms), np.add.reduce([g.a_side for g in geoms]),
                    np.concatenate([g.cap_h for g in geoms]), np.concatenate([g.cap_a for g in geoms]),
                    sum(g.cap_sum for g in geoms))


@dataclass
class MeshData:
    """One mesh in world space: points (n, 3), triangles (t, 3), its ``Geom``, and its
    connected pieces: ``tri_piece`` (t,) the piece of each triangle, ``piece_lo``/``piece_hi``
    (k, 3) their bounds and ``piece_area`` (k,) their areas; ``thin_share``: the share of its
    area in thin, panel-sized pieces (-1 when none), ``thin_bottom`` the lowest of them."""

    points: np.ndarray
    tris: np.ndarray
    geom: Geom
    tri_piece: np.ndarray
    piece_lo: np.ndarray
    piece_hi: np.ndarray
    piece_area: np.ndarray
    thin_share: float = -1.0
    thin_bottom: float = 0.0


def fan(counts: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """Fan triangles (t, 3) of polygons given as USD face counts and indices (enough for areas
    and normals; concave polygons only shift area between their own triangles)."""
    counts = np.asarray(counts, dtype=np.int64)
    ntri = np.maximum(counts - 2, 0)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    owner = np.repeat(np.arange(len(counts)), ntri)
    k = np.arange(int(ntri.sum())) - np.repeat(np.cumsum(ntri) - ntri, ntri) + 1
    s = starts[owner]
    return np.stack([indices[s], indices[s + k], indices[s + k + 1]], axis=1)


def triangle_frames(points: np.ndarray, tris: np.ndarray, up: int):
    """Per triangle: its corners (m, 3, 3), area, unit normal, the normal's up component and
    whether it counts as vertical (|up| <= SLOPED)."""
    t = points[tris]
    cr = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    two_a = np.linalg.norm(cr, axis=1)
    n = cr / np.maximum(two_a, 1e-300)[:, None]
    nu = n[:, up]
    return t, 0.5 * two_a, n, nu, np.abs(nu) <= SLOPED


def summarize(points: np.ndarray, tris: np.ndarray, up: int) -> Geom:
    h0, h1 = [i for i in range(3) if i != up]
    if len(tris) == 0:
        lo = points.min(axis=0) if len(points) else np.zeros(3)
        hi = points.max(axis=0) if len(points) else np.zeros(3)
        return Geom(lo, hi, 0.0, 0.0, 0.0, 0.0, np.zeros(4), np.zeros(0), np.zeros(0))
    t, area, n, nu, vert = triangle_frames(points, tris, up)
    side = np.array([area[vert & (n[:, h0] > 0.5)].sum(), area[vert & (n[:, h0] < -0.5)].sum(),
                     area[vert & (n[:, h1] > 0.5)].sum(), area[vert & (n[:, h1] < -0.5)].sum()])
    capm = nu > SLOPED
    cen_h = t[:, :, up].mean(axis=1)
    used = np.unique(tris)
    pts = points[used]
    return Geom(pts.min(axis=0), pts.max(axis=0), float(area.sum()), float(area[nu > UP_FACING].sum()),
                float(area[nu < -UP_FACING].sum()), float(area[vert].sum()), side,
                cen_h[capm], (area * nu)[capm])


class MeshReader:
    """Reads meshes into world space; instance proxies share their prototype's arrays.

    ``read_many`` does the arithmetic of all meshes in one numpy pass (a scene of thousands
    of small meshes would spend its time in per-mesh numpy overhead otherwise)."""

    def __init__(self, up: int, mpu: float = 1.0):
        self.up, self.mpu = up, mpu
        self.xcache = UsdGeom.XformCache(Usd.TimeCode.Default())
        self._local: dict = {}
        self.cache: dict = {}

    def read(self, prim: Usd.Prim) -> MeshData | None:
        path = prim.GetPath()
        if path not in self.cache:
            self.read_many([prim])
        return self.cache[path]

    #: Meshes per numpy pass: enough to pay the per-call overhead once per thousands of small
    #: meshes, few enough that a city's temporaries (triangle frames, the edge graph) stay small.
    BATCH = 4096

    def read_many(self, prims) -> None:
        batch: list = []
        for prim in prims:
            batch.append(prim)
            if len(batch) == self.BATCH:
                self._read_batch(batch)
                batch = []
        if batch:
            self._read_batch(batch)

    def _read_batch(self, prims) -> None:
        up = self.up
        todo, pts_l, mats, counts, idx = [], [], [], [], []
        for prim in prims:
            path = prim.GetPath()
            if path in self.cache:
                continue
            proxy = prim.IsInstanceProxy()
            key = prim.GetPrimInPrototype().GetPath() if proxy else path
            local = self._local.get(key)
            if local is None:
                local = self._read_local(prim)
                if proxy:  # the arrays as stored are kept only where other instances will share them
                    self._local[key] = local
            if local is False:
                self.cache[path] = None
                continue
            p, c, i = local
            todo.append(path)
            pts_l.append(p)
            mats.append(self.xcache.GetLocalToWorldTransform(prim))
            counts.append(c)
            idx.append(i)
        if not todo:
            return
        # validate all meshes at once: counts that add up to the indices, indices in range
        npts = np.array([len(w) for w in pts_l])
        ncnt = np.array([len(c) for c in counts])
        nidx = np.array([len(i) for i in idx])
        ok = (npts > 0) & (ncnt > 0) & (nidx > 0)
        if ok.any():
            sel = np.nonzero(ok)[0]
            Cc = np.concatenate([counts[j] for j in sel]).astype(np.int64)
            Ii = np.concatenate([idx[j] for j in sel]).astype(np.int64)
            cst = np.concatenate([[0], np.cumsum(ncnt[sel])[:-1]])
            ist = np.concatenate([[0], np.cumsum(nidx[sel])[:-1]])
            good = ((np.add.reduceat(Cc, cst) == nidx[sel]) & (np.minimum.reduceat(Cc, cst) >= 0)
                    & (np.minimum.reduceat(Ii, ist) >= 0) & (np.maximum.reduceat(Ii, ist) < npts[sel]))
            ok[sel] = good
        if not ok.all():
            for j in np.nonzero(~ok)[0]:
                self.cache[todo[j]] = None
            keep = np.nonzero(ok)[0]
            todo, pts_l, mats = [todo[j] for j in keep], [pts_l[j] for j in keep], [mats[j] for j in keep]
            counts, idx = [counts[j] for j in keep], [idx[j] for j in keep]
            npts = npts[keep]
            if not todo:
                return
        M = np.array(mats, dtype=np.float64).reshape(-1, 4, 4)
        powner = np.repeat(np.arange(len(todo)), npts)
        P = np.concatenate(pts_l).astype(np.float64)
        P = np.einsum("ni,nij->nj", P, M[powner, :3, :3]) + M[powner, 3, :3]  # all meshes to world at once
        bad = ~np.isfinite(P).all(axis=1)
        if bad.any():  # a singular or broken transform: those meshes count as no geometry
            drop = np.zeros(len(todo), bool)
            drop[powner[bad]] = True
            for j in np.nonzero(drop)[0].tolist():
                self.cache[todo[j]] = None
            keep = np.nonzero(~drop)[0].tolist()
            if not keep:
                return
            P = P[~drop[powner]]
            todo, counts, idx = [todo[j] for j in keep], [counts[j] for j in keep], [idx[j] for j in keep]
            npts = npts[keep]
        k = len(todo)
        pstart0 = np.concatenate([[0], np.cumsum(npts)])
        pts_w = [P[pstart0[j]:pstart0[j + 1]] for j in range(k)]
        C = np.concatenate(counts).astype(np.int64)
        ncnt = np.array([len(c) for c in counts])
        nidx = np.array([len(i) for i in idx])
        tris = fan(C, np.concatenate(idx).astype(np.int64) + np.repeat(pstart0[:-1], nidx))
        ntri = np.bincount(np.repeat(np.arange(k), ncnt), np.maximum(C - 2, 0), minlength=k).astype(np.int64)
        owner = np.repeat(np.arange(k), ntri)
        h0, h1 = [i for i in range(3) if i != up]
        t, area, n, nu, vert = triangle_frames(P, tris, up)

        def per_mesh(w):
            return np.bincount(owner, w, minlength=k)

        a_all = per_mesh(area)
        a_up, a_dn, a_vt = per_mesh(area * (nu > UP_FACING)), per_mesh(area * (nu < -UP_FACING)), per_mesh(area * vert)
        sides = np.stack([per_mesh(area * (vert & (n[:, h0] > 0.5))), per_mesh(area * (vert & (n[:, h0] < -0.5))),
                          per_mesh(area * (vert & (n[:, h1] > 0.5))), per_mesh(area * (vert & (n[:, h1] < -0.5)))], axis=1)
        pstart = np.concatenate([[0], np.cumsum(npts)[:-1]])
        lo = np.minimum.reduceat(P, pstart, axis=0)
        hi = np.maximum.reduceat(P, pstart, axis=0)
        capm = nu > SLOPED
        cap_owner = owner[capm]
        cap_h = t[capm][:, :, up].mean(axis=1)
        cap_a = (area * nu)[capm]
        cap_start = np.searchsorted(cap_owner, np.arange(k + 1))
        cap_sums = np.bincount(cap_owner, cap_a, minlength=k)
        tstart = np.concatenate([[0], np.cumsum(ntri)])
        # connected pieces of every mesh in one graph (meshes share no points)
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        npt = len(P)
        e = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]]])
        ncomp, lab = connected_components(coo_matrix((np.ones(len(e), np.int8), (e[:, 0], e[:, 1])),
                                                     shape=(npt, npt)), directed=False)
        pt_owner = np.repeat(np.arange(k), npts)
        comp_owner = np.zeros(ncomp, np.int64)
        comp_owner[lab] = pt_owner
        # number the pieces mesh by mesh: piece ids sorted by owner, then by first label
        order = np.lexsort((np.arange(ncomp), comp_owner))
        new_id = np.empty(ncomp, np.int64)
        new_id[order] = np.arange(ncomp)
        plab = new_id[lab]
        clo = np.full((ncomp, 3), np.inf)
        chi = np.full((ncomp, 3), -np.inf)
        np.minimum.at(clo, plab, P)
        np.maximum.at(chi, plab, P)
        tri_p = plab[tris[:, 0]]
        carea = np.bincount(tri_p, area, minlength=ncomp)
        piece_owner = comp_owner[order]
        cstart = np.searchsorted(piece_owner, np.arange(k + 1))
        # door and window panels: pieces thin across and small, per mesh their share and bottom
        ext = (chi - clo) * self.mpu
        thin = (np.minimum(ext[:, h0], ext[:, h1]) <= PANEL_THICKNESS_M) & (ext.max(axis=1) <= PANEL_MAX_SIZE_M)
        total = np.bincount(piece_owner, carea, minlength=k)
        thin_a = np.bincount(piece_owner, carea * thin, minlength=k)
        has_thin = (np.bincount(piece_owner, thin, minlength=k) > 0) & (total > 0)
        thin_share = np.where(has_thin, thin_a / np.where(total > 0, total, 1.0), -1.0).tolist()
        thin_bot = np.full(k, np.inf)
        np.minimum.at(thin_bot, piece_owner[thin], clo[thin, up])
        thin_bot = np.where(has_thin, thin_bot, 0.0).tolist()
        for j, path in enumerate(todo):
            g = Geom(lo[j], hi[j], float(a_all[j]), float(a_up[j]), float(a_dn[j]), float(a_vt[j]), sides[j],
                     cap_h[cap_start[j]:cap_start[j + 1]], cap_a[cap_start[j]:cap_start[j + 1]], float(cap_sums[j]))
            c0, c1 = cstart[j], cstart[j + 1]
            # int32 per mesh (a mesh has at most MAX_MESH_FACES faces): a city's meshes are all held at once
            self.cache[path] = MeshData(pts_w[j], (tris[tstart[j]:tstart[j + 1]] - pstart[j]).astype(np.int32), g,
                                        (tri_p[tstart[j]:tstart[j + 1]] - c0).astype(np.int32), clo[c0:c1],
                                        chi[c0:c1], carea[c0:c1],
                                        thin_share[j], thin_bot[j])

    @staticmethod
    def _read_local(prim):
        get = prim.GetAttribute
        try:  # as stored (float32 points, int32 indices): read_many converts all meshes at once
            pts = _value(get("points"))
            counts = _value(get("faceVertexCounts"))
            idx = _value(get("faceVertexIndices"))
            pts = np.asarray(pts).reshape(-1, 3) if pts is not None else _NO_POINTS
            counts = np.asarray(counts).reshape(-1) if counts is not None else _NO_INDICES
            idx = np.asarray(idx).reshape(-1) if idx is not None else _NO_INDICES
        except Exception:  # unreadable values: the mesh counts as no geometry
            return False
        if pts.dtype.kind != "f" or counts.dtype.kind not in "iu" or idx.dtype.kind not in "iu":
            return False
        return pts, counts, idx  # validated by read_many, for all meshes at once


_NO_POINTS = np.zeros((0, 3))
_NO_INDICES = np.zeros(0, np.int64)


def _value(attr):
    """An attribute's default value, else its first time sample (None when it has neither)."""
    if not attr:
        return None
    v = attr.Get()
    return attr.Get(Usd.TimeCode.EarliestTime()) if v is None else v


def box_clusters(lo: np.ndarray, hi: np.ndarray, up: int, tol: float) -> np.ndarray:
    """Labels (k,) grouping boxes whose horizontal footprints touch (within ``tol``)."""
    k = len(lo)
    h0, h1 = [i for i in range(3) if i != up]
    if k == 0:
        return np.zeros(0, np.int64)
    # most often one box (a roof, a slab) touches all the others: then they are one cluster
    hub = int(np.argmax((hi[:, h0] - lo[:, h0]) * (hi[:, h1] - lo[:, h1])))
    if ((lo[:, h0] <= hi[hub, h0] + tol) & (lo[hub, h0] <= hi[:, h0] + tol) & (lo[:, h1] <= hi[hub, h1] + tol)
            & (lo[hub, h1] <= hi[:, h1] + tol)).all():
        return np.zeros(k, np.int64)
    if k <= 64:  # small: a dense overlap matrix and label propagation
        a0 = (lo[:, None, h0] <= hi[None, :, h0] + tol) & (lo[None, :, h0] <= hi[:, None, h0] + tol)
        adj = a0 & (lo[:, None, h1] <= hi[None, :, h1] + tol) & (lo[None, :, h1] <= hi[:, None, h1] + tol)
        lab = np.arange(k)
        while True:
            new = np.where(adj, lab[None, :], k).min(axis=1)
            if (new == lab).all():
                return lab
            lab = new
    parent = np.arange(k)

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    order = np.argsort(lo[:, h0], kind="stable")
    slo, shi = lo[order], hi[order]
    for a in range(k):  # sweep along h0
        b = a + 1
        while b < k and slo[b, h0] <= shi[a, h0] + tol:
            if slo[b, h1] <= shi[a, h1] + tol and slo[a, h1] <= shi[b, h1] + tol:
                ra, rb = root(order[a]), root(order[b])
                if ra != rb:
                    parent[max(ra, rb)] = min(ra, rb)
            b += 1
    return np.array([root(i) for i in range(k)])


def building_like(g: Geom | None, up: int, mpu: float, floor: float) -> tuple[bool, str]:
    """Whether ``g`` stands like a building: tall and wide enough, on the floor, walled on at
    least three sides and covered from above. Returns (verdict, the reason in words)."""
    if g is None or g.area <= 0:
        return False, "no geometry"
    h0, h1 = [i for i in range(3) if i != up]
    ext = g.size
    H = ext[up] * mpu
    w, L = min(ext[h0], ext[h1]) * mpu, max(ext[h0], ext[h1]) * mpu
    if H < MIN_BUILDING_HEIGHT_M:
        return False, f"{H:.1f} m tall (a building is at least {MIN_BUILDING_HEIGHT_M:g} m)"
    if w < MIN_BUILDING_WIDTH_M:
        return False, f"{w:.1f} m wide (a building is at least {MIN_BUILDING_WIDTH_M:g} m)"
    if L > MAX_BUILDING_ELONGATION * H:
        return False, f"{L:.0f} m long but {H:.1f} m tall"
    above = (g.lo[up] - floor) * mpu
    if above > max(STAND_TOLERANCE_M, 0.15 * H):
        return False, f"floats {above:.1f} m above the ground"
    side = g.a_side.tolist()
    n0, n1 = float(0.15 * ext[h1] * ext[up]), float(0.15 * ext[h0] * ext[up])  # Python bools add up
    walled = (side[0] >= n0) + (side[1] >= n0) + (side[2] >= n1) + (side[3] >= n1)
    if walled < 3:
        return False, f"walled on {walled} side(s) only"
    top = g.lo[up] + 0.5 * ext[up]
    covered = float(g.cap_a[g.cap_h >= top].sum()) / max(ext[h0] * ext[h1], 1e-300)
    if covered < 0.3:
        return False, f"open above ({covered:.0%} of its footprint covered)"
    return True, f"stands {H:.1f} m tall on {ext[h0] * mpu:.1f} x {ext[h1] * mpu:.1f} m, walled, covered"


def house_shaped(g: Geom | None, up: int, mpu: float) -> bool:
    """Walled and covered like a building and at least a metre wide, whatever its height
    (a model house, a car): such a thing on a ground group is not part of the ground."""
    if g is None or g.area <= 0:
        return False
    h0, h1 = [i for i in range(3) if i != up]
    ext = g.size
    if min(ext[h0], ext[h1]) * mpu < 1.0:
        return False
    need = 0.15 * np.array([ext[h1], ext[h1], ext[h0], ext[h0]]) * ext[up]
    top = g.lo[up] + 0.5 * ext[up]
    covered = float(g.cap_a[g.cap_h >= top].sum()) / max(ext[h0] * ext[h1], 1e-300)
    return int((g.a_side >= need).sum()) >= 3 and covered >= 0.3


def ground_like(g: Geom | None, up: int, mpu: float, floor: float, named: bool) -> tuple[bool, str]:
    """Whether ``g`` lies like the ground: mostly upward-facing area near its bottom, large,
    low in the scene. A ground word in the name lowers the bar, never removes it."""
    if g is None or g.area <= 0:
        return False, "no geometry"
    need_share, need_area = (0.2, 1.0) if named else (0.4, MIN_GROUND_AREA_M2)
    if g.cap_sum < need_share * g.area:  # not enough faces up at all (walls, most props)
        return False, f"{g.cap_sum / g.area:.0%} of its area faces up"
    h0, h1 = [i for i in range(3) if i != up]
    ext = g.size
    tol = max(0.6 / mpu, 0.05 * max(ext[h0], ext[h1]))  # a kerbed pavement tile is 0.5 m high
    low = float(g.cap_a[g.cap_h <= g.lo[up] + tol].sum())
    share = low / g.area
    area_m2 = low * mpu * mpu
    if share < need_share:
        return False, f"{share:.0%} of its area lies flat at its bottom"
    if area_m2 < need_area:
        return False, f"{area_m2:.1f} m2 flat, small for ground"
    above = (g.lo[up] - floor) * mpu
    if above > STAND_TOLERANCE_M:
        return False, f"{above:.1f} m above the lowest geometry"
    return True, f"{area_m2:.0f} m2 flat, low" + (" (and named so)" if named else "")


def building_clusters(md: MeshData, up: int, mpu: float, floor: float) -> list[np.ndarray]:
    """The building-like clusters of connected pieces of one mesh (a merged block): each a
    boolean mask over its triangles. Pieces whose footprints touch form one cluster."""
    k = len(md.piece_area)
    if k < 2:
        return []
    cl = box_clusters(md.piece_lo, md.piece_hi, up, 0.05 / mpu)
    if len(np.unique(cl)) < 2:
        return []
    out = []
    for c in np.unique(cl):
        mask = cl[md.tri_piece] == c
        g = summarize(md.points, md.tris[mask], up)
        if building_like(g, up, mpu, floor)[0]:
            out.append(mask)
    return out
