"""Reference check of fracture output against its source: every fragment face's authored normal
agrees with its winding, closed fragments are wound outward, and the UVs and normals of each
exterior face are those of the source triangle it lies on (found here by geometry alone, not by
the fracture's own bookkeeping). Used by tests/test_fracture_faces.py and by hand on a ruin."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pxr import Usd, UsdGeom

from ruinkit.arrays import triangulate
from ruinkit.validation import mesh_faces

NUDGE = 0.01
# UVs of merged coplanar patches may bend slightly across a triangle edge (continuous, but not
# one affine map); mirrored or foreign UVs are off by a tenth of the map or more
UV_TOL = 1e-3


@dataclass
class FaceReport:
    fragments: int = 0
    faces: int = 0
    area: float = 0.0
    bad_normal_faces: int = 0
    bad_normal_area: float = 0.0
    bad_uv_faces: int = 0
    inside_out: int = 0
    bad_fragments: set = field(default_factory=set)
    examples: list = field(default_factory=list)

    def add(self, other: "FaceReport") -> None:
        for name in ("fragments", "faces", "area", "bad_normal_faces", "bad_normal_area", "bad_uv_faces",
                     "inside_out"):
            setattr(self, name, getattr(self, name) + getattr(other, name))
        self.bad_fragments |= other.bad_fragments
        self.examples.extend(other.examples[: max(0, 5 - len(self.examples))])

    def __str__(self) -> str:
        return (f"{self.fragments} fragments, {self.faces} faces: {self.bad_normal_faces} faces with normals "
                f"against their winding ({100 * self.bad_normal_area / max(self.area, 1e-300):.2f} % of the "
                f"area), {self.bad_uv_faces} exterior faces whose UVs/normals are not their source's, "
                f"{self.inside_out} closed fragments wound inside out, {len(self.bad_fragments)} bad fragments")


class Source:
    """A source mesh part in its local space, with corner UVs and normals per triangle."""

    def __init__(self, points, counts, indices, corner_uv=None, corner_normals=None, left_handed=False):
        self.points = np.asarray(points, np.float64).reshape(-1, 3)
        idx = np.asarray(indices, np.int64)
        tri_c, _ = triangulate(self.points[idx], np.asarray(counts, np.int64), np.arange(len(idx)))
        tri_c = tri_c.astype(np.int64)
        if left_handed:
            tri_c = tri_c[:, ::-1]
        self.tri_uv = None if corner_uv is None else np.asarray(corner_uv, np.float64)[tri_c]
        self.tri_n = None if corner_normals is None else np.asarray(corner_normals, np.float64)[tri_c]
        T = self.points[idx[tri_c]]
        self.A = T[:, 0]
        self.e1, self.e2 = T[:, 1] - T[:, 0], T[:, 2] - T[:, 0]
        nrm = np.cross(self.e1, self.e2)
        ln = np.linalg.norm(nrm, axis=1)
        self.keep = ln > 0
        self.n = nrm / np.maximum(ln, 1e-300)[:, None]
        self.lo, self.hi = T.min(axis=1), T.max(axis=1)
        lo, hi = self.points.min(axis=0), self.points.max(axis=0)
        self.tol = 1e-5 * float(np.linalg.norm(hi - lo))

    @classmethod
    def from_prim(cls, prim: Usd.Prim) -> "Source":
        from ruinkit_fracture.processor import _corner_normals, _corner_uv

        mesh = UsdGeom.Mesh(prim)
        t = Usd.TimeCode.EarliestTime()
        points = np.asarray(mesh.GetPointsAttr().Get(t), np.float64).reshape(-1, 3)
        counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(t), np.int64)
        idx = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(t), np.int64)
        _, uv = _corner_uv(prim, counts, idx)
        return cls(points, counts, idx, uv, _corner_normals(mesh, counts, idx),
                   mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded)

    def compare(self, X, corner_face, fn, fc, uv, n):
        """Corners X (m, 3) of faces ``corner_face`` (m,) with unit normals fn and centres fc
        (per face), carrying UVs uv (m, 2) and unit normals n (m, 3): (found (m,), the least UV
        error and the best normal cosine over the co-oriented source triangles under each corner)."""
        m = len(X)
        # candidate (face, triangle) pairs: the triangle faces the same way in the face's plane
        nf = len(fn)
        fi_l, ti_l = [], []
        An = np.einsum("ij,ij->i", self.A, self.n)
        faces = np.unique(corner_face)
        for s in range(0, len(faces), 256):
            rows = faces[s:s + 256]
            f, c = fn[rows], fc[rows]
            # only triangles whose boxes meet the box of these faces' corners
            x = X[np.isin(corner_face, rows)]
            lo, hi = x.min(axis=0) - self.tol, x.max(axis=0) + self.tol
            near = np.nonzero(self.keep & (self.lo <= hi).all(axis=1) & (self.hi >= lo).all(axis=1))[0]
            ok = (f @ self.n[near].T > 0.5) & (np.abs(c @ self.n[near].T - An[near][None]) < self.tol)
            fi, ti = np.nonzero(ok)
            fi_l.append(rows[fi])
            ti_l.append(near[ti])
        pf, pt = np.concatenate(fi_l), np.concatenate(ti_l)
        order = np.argsort(pf, kind="stable")
        pf, pt = pf[order], pt[order]
        start = np.searchsorted(pf, np.arange(nf))
        cnt = np.searchsorted(pf, np.arange(nf), side="right") - start
        # expand to (corner, triangle) pairs
        per = cnt[corner_face]
        ci = np.repeat(np.arange(m), per)
        off = np.arange(int(per.sum())) - np.repeat(np.cumsum(per) - per, per)
        ti = pt[start[corner_face][ci] + off]
        d = X[ci] - self.A[ti]
        e1, e2 = self.e1[ti], self.e2[ti]
        d00, d01, d11 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
        d20, d21 = (d * e1).sum(1), (d * e2).sum(1)
        den = d00 * d11 - d01 * d01
        den = np.where(np.abs(den) > 0, den, 1.0)
        b1 = (d11 * d20 - d01 * d21) / den
        b2 = (d00 * d21 - d01 * d20) / den
        eps = 1e-5
        inside = (b1 > -eps) & (b2 > -eps) & (1 - b1 - b2 > -eps)
        ci, ti, bary = ci[inside], ti[inside], np.stack([1 - b1 - b2, b1, b2], axis=1)[inside]
        found = np.zeros(m, bool)
        found[ci] = True
        err = np.full(m, np.inf)
        if self.tri_uv is not None and uv is not None:
            u = np.einsum("pc,pcd->pd", bary, self.tri_uv[ti])
            np.minimum.at(err, ci, np.abs(u - uv[ci]).max(axis=1))
        cos = np.full(m, -np.inf)
        if self.tri_n is not None and n is not None:
            v = np.einsum("pc,pcd->pd", bary, self.tri_n[ti])
            v /= np.maximum(np.linalg.norm(v, axis=1), 1e-300)[:, None]
            np.maximum.at(cos, ci, (v * n[ci]).sum(1))
        return found, err, cos


def check_fragment(P, counts, idx, N, st, interior, src: Source, name: str = "",
                   interpolation: str = "faceVarying") -> FaceReport:
    """One fragment: P (n, 3) in the source's local space, faceVarying normals N and UVs st,
    interior (f,) bool marking the cut faces (which have no source)."""
    rep = FaceReport(fragments=1)
    P = np.asarray(P, np.float64)
    counts, idx = np.asarray(counts, np.int64), np.asarray(idx, np.int64)
    N, st = np.asarray(N, np.float64).reshape(-1, 3), np.asarray(st, np.float64).reshape(-1, 2)
    faces = mesh_faces(P, counts, idx, N, interpolation)
    area = np.linalg.norm(faces.area_vec, axis=1)
    rep.faces, rep.area = len(counts), float(area.sum())
    bad_n = ~(faces.normal_dot > 0)
    rep.bad_normal_faces = int(bad_n.sum())
    rep.bad_normal_area = float(area[bad_n].sum())
    if faces.volume is not None and faces.volume <= 0:
        rep.inside_out = 1
    face = np.repeat(np.arange(len(counts)), counts)
    # slivers thinner than the lookup's tolerance are left out (nothing of them is visible)
    ext = ~np.asarray(interior, bool)[face] & (area[face] > 100 * src.tol ** 2)
    if ext.any():
        fn = faces.area_vec / np.maximum(area, 1e-300)[:, None]
        # each corner moved 1 % towards its face's centre: a corner on a UV seam has two right
        # answers, a point just inside the face has one; the face's values there are the same
        # blend of the corner's and the face's mean values (faces carry one affine map)
        a = NUDGE
        mean = lambda v: (np.stack([np.bincount(face, v[:, c], minlength=len(counts))  # noqa: E731
                                    for c in range(v.shape[1])], axis=1) / counts[:, None])[face]
        X = (1 - a) * P[idx] + a * mean(P[idx])
        Nn = N / np.maximum(np.linalg.norm(N, axis=1), 1e-300)[:, None]
        Nu = (1 - a) * Nn + a * mean(Nn)
        Nu /= np.maximum(np.linalg.norm(Nu, axis=1), 1e-300)[:, None]
        at = (1 - a) * st + a * mean(st)
        fc = np.stack([np.bincount(face, P[idx][:, c], minlength=len(counts)) for c in range(3)], axis=1) \
            / counts[:, None]
        found, err, cos = src.compare(X[ext], face[ext], fn, fc, at[ext], Nu[ext])
        good = found.copy()
        if src.tri_uv is not None:
            scale = max(float(np.abs(src.tri_uv).max()), 1.0)
            good &= err < UV_TOL * scale
        if src.tri_n is not None:
            # the source's normal there, or the flat face normal where the source's points against the face
            flat = np.einsum("md,md->m", fn[face[ext]], Nu[ext]) > 1 - 1e-4
            good &= (cos > 1 - 1e-3) | flat
        rep.bad_uv_faces = len(np.unique(face[ext][~good]))
    if rep.bad_normal_faces or rep.bad_uv_faces or rep.inside_out:
        rep.bad_fragments.add(name)
        rep.examples.append(name)
    return rep


def check_prim(frag: Usd.Prim, src: Source) -> FaceReport:
    """:func:`check_fragment` of an authored fragment Mesh prim."""
    mesh = UsdGeom.Mesh(frag)
    P = np.asarray(mesh.GetPointsAttr().Get(), np.float64)
    P = P + np.asarray(frag.GetAttribute("xformOp:translate:fracture").Get(), np.float64)
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(), np.int64)
    idx = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), np.int64)
    interior = np.zeros(len(counts), bool)
    sub = frag.GetChild("interior")
    if sub:
        interior[np.asarray(sub.GetAttribute("indices").Get(), np.int64)] = True
    return check_fragment(P, counts, idx, mesh.GetNormalsAttr().Get(),
                          UsdGeom.PrimvarsAPI(frag).GetPrimvar("st").Get(), interior, src, str(frag.GetPath()),
                          mesh.GetNormalsInterpolation())


def check_ruin(ruin: Usd.Stage, base: Usd.Stage) -> FaceReport:
    """Every fragment of ``ruin`` against its source part read from ``base``."""
    total = FaceReport()
    sources: dict = {}
    for prim in ruin.Traverse():
        if not prim.HasAPI("RuinFragmentAPI"):
            continue
        targets = prim.GetRelationship("ruin:fragment:source").GetTargets()
        key = str(targets[0])
        if key not in sources:
            sources[key] = Source.from_prim(base.GetPrimAtPath(key))
        total.add(check_prim(prim, sources[key]))
    return total
