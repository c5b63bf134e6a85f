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
    # the distances summed as clip_batch sums them (not a BLAS dot), so both give the same bits
    dist = V[:, 0] * normal[0] + V[:, 1] * normal[1] + V[:, 2] * normal[2] - offset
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


def box(lo: np.ndarray, hi: np.ndarray, label: int = -10**9):
    """An axis-aligned box polytope (all faces labelled ``label``)."""
    V = np.array([[lo[0], lo[1], lo[2]], [hi[0], lo[1], lo[2]], [hi[0], hi[1], lo[2]], [lo[0], hi[1], lo[2]],
                  [lo[0], lo[1], hi[2]], [hi[0], lo[1], hi[2]], [hi[0], hi[1], hi[2]], [lo[0], hi[1], hi[2]]],
                 dtype=np.float64)
    faces = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [2, 3, 7, 6], [1, 2, 6, 5], [0, 4, 7, 3]]
    return V, faces, [label] * 6


class Batch:
    """Many convex polytopes in flat arrays, for clipping them all with one numpy pass per plane.

    V : (n, 3) float, vertices grouped by polytope (``vpoly`` ascending); vid : (n,) int, the
    index the vertex would have in :func:`clip`'s growing vertex array (so the final vertex
    order is that of a polytope clipped alone); nextid : (P,) int, the next such index per
    polytope. Faces are grouped by polytope in order: fpoly, flabel, fcount (f,) int; cv the
    vertex (row of V) of every face corner, face after face.
    """

    __slots__ = ("V", "vid", "vpoly", "nextid", "cv", "fpoly", "flabel", "fcount")

    def __init__(self, V, vid, vpoly, nextid, cv, fpoly, flabel, fcount):
        self.V, self.vid, self.vpoly, self.nextid = V, vid, vpoly, nextid
        self.cv, self.fpoly, self.flabel, self.fcount = cv, fpoly, flabel, fcount

    @property
    def n(self) -> int:
        return len(self.nextid)

    def take(self, keep: np.ndarray) -> "Batch":
        """The polytopes where ``keep`` (P,) bool is set, renumbered in order."""
        new = np.cumsum(keep) - 1
        vk = keep[self.vpoly]
        fk = keep[self.fpoly]
        ck = np.repeat(fk, self.fcount)
        remap = np.cumsum(vk) - 1
        return Batch(self.V[vk], self.vid[vk], new[self.vpoly[vk]], self.nextid[keep], remap[self.cv[ck]],
                     new[self.fpoly[fk]], self.flabel[fk], self.fcount[fk])

    @staticmethod
    def concat(batches: list) -> "Batch":
        vo = np.cumsum([0] + [len(b.V) for b in batches])
        po = np.cumsum([0] + [b.n for b in batches])
        return Batch(np.concatenate([b.V for b in batches]), np.concatenate([b.vid for b in batches]),
                     np.concatenate([b.vpoly + o for b, o in zip(batches, po)]),
                     np.concatenate([b.nextid for b in batches]),
                     np.concatenate([b.cv + o for b, o in zip(batches, vo)]),
                     np.concatenate([b.fpoly + o for b, o in zip(batches, po)]),
                     np.concatenate([b.flabel for b in batches]), np.concatenate([b.fcount for b in batches]))


def clip_batch(B: Batch, normal: np.ndarray, offset: np.ndarray, label: np.ndarray, eps: float
               ) -> tuple[Batch, np.ndarray]:
    """:func:`clip` of every polytope of ``B`` by its own plane, in one pass.

    normal : (P, 3), offset : (P,), label : (P,) per polytope. Returns the clipped batch (the
    polytopes of which something is left, in order) and which of the P polytopes are in it.
    The arithmetic, the order of faces, corners and new vertices and the cap loop are those of
    :func:`clip` on each polytope alone.
    """
    P = B.n
    V, vp, cv, fcount = B.V, B.vpoly, B.cv, B.fcount
    nv, nf, nc = len(V), len(fcount), len(cv)
    nrm = normal[vp]
    dist = V[:, 0] * nrm[:, 0] + V[:, 1] * nrm[:, 1] + V[:, 2] * nrm[:, 2] - offset[vp]
    out = dist > eps
    inn = dist < -eps
    any_out = np.bincount(vp[out], minlength=P) > 0
    any_in = np.bincount(vp[inn], minlength=P) > 0
    work = any_out & any_in  # really cut; no vertex outside: unchanged; none inside: gone
    fstart = np.cumsum(fcount) - fcount
    cf = np.repeat(np.arange(nf), fcount)
    nxt = np.arange(1, nc + 1)
    nxt[fstart + fcount - 1] = fstart
    a, b = cv, cv[nxt]
    oa, ia = out[a], inn[a]
    ob, ib = out[b], inn[b]
    f_keep = ~np.logical_or.reduceat(oa, fstart) | np.logical_or.reduceat(ia, fstart) if nf else np.zeros(0, bool)
    c_keep = f_keep[cf]
    emit_a = c_keep & ~oa
    emit_x = c_keep & ((ia & ob) | (oa & ib))
    # new vertices, one per cut edge, numbered in the order clip() meets them
    xc = np.nonzero(emit_x)[0]
    ka, kb = a[xc], b[xc]
    ekey = np.minimum(ka, kb) * nv + np.maximum(ka, kb)
    _, first, inv = np.unique(ekey, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty(len(first), np.int64)
    rank[order] = np.arange(len(first))
    c0 = xc[first[order]]
    A, Bv = a[c0], b[c0]
    da, db = dist[A], dist[Bv]
    t = (da / (da - db))[:, None]
    X = V[A] + t * (V[Bv] - V[A])
    npoly = vp[A]
    nn = len(X)
    per = np.bincount(npoly, minlength=P)
    within = np.arange(nn) - (np.cumsum(per) - per)[npoly]
    nvid = B.nextid[npoly] + within
    nextid = B.nextid + per
    # corners of the kept faces: each corner's vertex unless outside, then the cut point
    cnt = emit_a.astype(np.int64) + emit_x
    pos = np.cumsum(cnt) - cnt
    new_cv = np.empty(int(cnt.sum()), np.int64)
    new_cv[pos[emit_a]] = a[emit_a]
    new_cv[pos[xc] + emit_a[xc]] = nv + rank[inv.ravel()]
    nfc = np.bincount(cf, cnt, minlength=nf).astype(np.int64)
    ok = nfc >= 3
    if not ok.all():
        new_cv = new_cv[np.repeat(ok, nfc)]
    kf = np.nonzero(ok)[0]
    fpoly, flabel, fcnt = B.fpoly[kf], B.flabel[kf], nfc[kf]
    # the cap: vertices on the plane (of kept faces, and the new ones), sorted by angle
    V2 = np.vstack([V, X]) if nn else V
    vp2 = np.concatenate([vp, npoly])
    vid2 = np.concatenate([B.vid, nvid])
    on = np.zeros(nv + nn, bool)
    on[a[emit_a & ~ia]] = True
    on[nv:] = True
    fst = np.cumsum(fcnt) - fcnt
    all_on = np.logical_and.reduceat(on[new_cv], fst) if len(fcnt) else np.zeros(0, bool)
    exists = np.bincount(fpoly[all_on], minlength=P) > 0
    onv = np.nonzero(on)[0]
    onv = onv[work[vp2[onv]]]
    non = np.bincount(vp2[onv], minlength=P)
    capped = work & (non >= 3) & ~exists
    onv = onv[capped[vp2[onv]]]
    onv = onv[np.lexsort((vid2[onv], vp2[onv]))]
    cp = vp2[onv]
    Q = V2[onv]
    k = np.bincount(cp, minlength=P)
    cen = np.stack([np.bincount(cp, Q[:, j], minlength=P) for j in range(3)], axis=1) / np.maximum(k, 1)[:, None]
    n_ = normal[cp]
    u, w = _frames(n_)
    D = Q - cen[cp]
    ang = np.arctan2(D[:, 0] * w[:, 0] + D[:, 1] * w[:, 1] + D[:, 2] * w[:, 2],
                     D[:, 0] * u[:, 0] + D[:, 1] * u[:, 1] + D[:, 2] * u[:, 2])
    cap_cv = onv[np.lexsort((ang, cp))]
    cap_poly = np.nonzero(capped)[0]
    # faces: the kept ones, then the cap, per polytope; polytopes of under four faces are gone
    fpoly = np.concatenate([fpoly, cap_poly])
    flabel = np.concatenate([flabel, label[cap_poly]])
    fcnt = np.concatenate([fcnt, k[cap_poly]])
    corners = np.concatenate([new_cv, cap_cv])
    alive = (np.bincount(fpoly, minlength=P) >= 4) & any_in
    forder = np.argsort(fpoly, kind="stable")
    forder = forder[alive[fpoly[forder]]]
    cst = np.cumsum(fcnt) - fcnt
    c = fcnt[forder]
    corners = corners[np.repeat(cst[forder] - (np.cumsum(c) - c), c) + np.arange(int(c.sum()))]
    fpoly, flabel, fcnt = fpoly[forder], flabel[forder], c
    used = np.zeros(nv + nn, bool)
    used[corners] = True
    keep_v = np.nonzero(used)[0]
    keep_v = keep_v[np.argsort(vp2[keep_v], kind="stable")]
    remap = np.empty(nv + nn, np.int64)
    remap[keep_v] = np.arange(len(keep_v))
    newp = np.cumsum(alive) - 1
    return Batch(V2[keep_v], vid2[keep_v], newp[vp2[keep_v]], nextid[alive], remap[corners],
                 newp[fpoly], flabel, fcnt), alive


def _frames(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_perpendicular` u and n x u for many unit normals (m, 3), the same arithmetic."""
    x, y, z = n[:, 0], n[:, 1], n[:, 2]
    small = np.abs(x) < 0.9
    zero = np.zeros_like(x)
    u = np.stack([np.where(small, zero, -z), np.where(small, z, zero), np.where(small, -y, x)], axis=1)
    length = np.sqrt(u[:, 0] * u[:, 0] + u[:, 1] * u[:, 1] + u[:, 2] * u[:, 2])
    u = u / length[:, None]
    w = np.stack([y * u[:, 2] - z * u[:, 1], z * u[:, 0] - x * u[:, 2], x * u[:, 1] - y * u[:, 0]], axis=1)
    return u, w


__all__ = ["clip", "compact", "box", "Batch", "clip_batch"]
