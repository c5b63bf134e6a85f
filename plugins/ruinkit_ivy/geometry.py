"""The scene as ivy sees it: triangles that stand over time, and Embree queries on them.

Every mesh on the composed stage (fragments at their rest transform, unfractured meshes as
they are) becomes a block of world-space triangles with a *support* id and the year its
support breaks (``ruin:fragment:breakYear``; ``inf`` for meshes that never fall). An
:class:`EmbreeIndex` over the triangles standing at a year answers the two queries of the
growth: does a step cross a surface (one ray per tip) and where is the nearest surface (a
fan of rays per tip). Both are batched over all tips in one call.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ruinkit.rays import Triangles, first_hits


@dataclass(frozen=True)
class Geometry:
    """World-space triangles with their supports.

    triangles : (t, 3, 3) float64, world space
    tri_support : (t,) int32, index into ``supports``
    supports : (s,) str, prim paths
    break_year : (s,) float64, year the support falls (inf: never)
    """

    triangles: np.ndarray
    tri_support: np.ndarray
    supports: tuple
    break_year: np.ndarray

    @classmethod
    def from_blocks(cls, blocks) -> "Geometry":
        """``blocks``: iterable of (path, triangles (t, 3, 3), break_year or None)."""
        tris, owner, paths, years = [], [], [], []
        for path, t, year in blocks:
            t = np.asarray(t, dtype=np.float64).reshape(-1, 3, 3)
            if not len(t):
                continue
            t = t[np.isfinite(t).all(axis=(1, 2))]
            owner.append(np.full(len(t), len(paths), np.int32))
            tris.append(t)
            paths.append(path)
            years.append(np.inf if year is None or year < 0 else float(year))
        if not tris:
            return cls(np.zeros((0, 3, 3)), np.zeros(0, np.int32), (), np.zeros(0))
        return cls(np.concatenate(tris), np.concatenate(owner), tuple(paths), np.asarray(years, float))

    @classmethod
    def from_standing(cls, standing) -> "Geometry":
        """From the core's reader (:class:`ruinkit.standing.Standing`): every piece at its rest
        pose, wound outwards, a support per piece."""
        return cls(standing.triangles("rest"), standing.tri_piece.astype(np.int32), tuple(standing.paths),
                   np.asarray(standing.break_year, float))

    def standing_mask(self, year: float) -> np.ndarray:
        """(t,) bool: triangles whose support still stands at ``year`` (breakYear > year)."""
        return self.break_year[self.tri_support] > year

    def standing_key(self, year: float) -> bytes:
        return np.packbits(self.break_year > year).tobytes()

    @cached_property
    def triangles32(self) -> np.ndarray:
        """``triangles`` as Embree takes them (float32), converted once for every BVH built."""
        return np.ascontiguousarray(self.triangles, dtype=np.float32)


class EmbreeIndex:
    """Embree BVH over a subset of a :class:`Geometry`'s triangles."""

    def __init__(self, geometry: Geometry, mask: np.ndarray | None = None):
        idx = np.arange(len(geometry.triangles)) if mask is None else np.nonzero(mask)[0]
        self.tri_index = idx.astype(np.int64)
        self.geometry = geometry
        self.bvh = Triangles(geometry.triangles32[idx])
        self.empty = len(idx) == 0

    def cast(self, origins: np.ndarray, dirs: np.ndarray, tmax: np.ndarray, facing: bool = True):
        """First hit of each ray within ``tmax``.

        origins, dirs : (n, 3); dirs unit length. tmax : (n,)
        Returns (t (n,) with inf for a miss, normals (n, 3) unit, facing the ray origin
        (``facing``) or as wound, triangle (n,) global triangle index or -1).
        """
        return _finish(*self.raw(origins, dirs, tmax), dirs, facing)

    def raw(self, origins, dirs, tmax):
        """(t, Embree's normal (n, 3) float32, global triangle or -1) of the first hits."""
        n = len(origins)
        if self.empty or n == 0:
            return np.full(n, np.inf), np.zeros((n, 3), np.float32), np.full(n, -1, np.int64)
        prim, t, ng = self.bvh.intersect(origins, dirs, tmax)
        return t, ng, np.where(prim >= 0, self.tri_index[np.maximum(prim, 0)], -1)

    def nearest(self, points: np.ndarray, dirs: np.ndarray, reach: np.ndarray):
        return _nearest(self, points, dirs, reach)


class StandingIndex:
    """The triangles standing at a year, as two Embree BVHs: one over what never falls
    (built once) and one over the fragments that break (rebuilt when that set changes).
    A ray takes the nearer hit of the two."""

    def __init__(self, geometry: Geometry):
        self.geometry = geometry
        falls = np.isfinite(geometry.break_year)[geometry.tri_support]
        self.static = EmbreeIndex(geometry, ~falls)
        self._falls = falls
        self._key = None
        self.dynamic = None
        self.builds = 1

    def at(self, year: float) -> "StandingIndex":
        """Point the dynamic part at ``year`` (rebuilt only when the standing set changed)."""
        key = self.geometry.standing_key(year)
        if key != self._key:
            self._key = key
            mask = self._falls & self.geometry.standing_mask(year)
            self.dynamic = EmbreeIndex(self.geometry, mask) if mask.any() else None
            self.builds += 1
        return self

    @property
    def empty(self) -> bool:
        return self.static.empty and (self.dynamic is None or self.dynamic.empty)

    def cast(self, origins, dirs, tmax, facing: bool = True):
        """As :meth:`EmbreeIndex.cast`: the nearer hit of the two BVHs (the static one on a
        tie), cast together (:func:`ruinkit.rays.first_hits`)."""
        parts = [self.static] + ([self.dynamic] if self.dynamic is not None else [])
        which, prim, t, ng = first_hits([p.bvh for p in parts], origins, dirs, tmax)
        tri = np.full(len(origins), -1, np.int64)
        for k, part in enumerate(parts):
            sel = which == k
            tri[sel] = part.tri_index[prim[sel]]
        return _finish(t, ng, tri, dirs, facing)

    def nearest(self, points: np.ndarray, dirs: np.ndarray, reach: np.ndarray):
        return _nearest(self, points, dirs, reach)


def _finish(t, ng, tri, dirs, facing: bool):
    """Embree's normals of the hits made unit (and facing the ray origin); 0 for a miss."""
    ng = ng.astype(np.float64)
    length = np.linalg.norm(ng, axis=1)
    ng = ng / np.where(length > 0, length, 1.0)[:, None]
    if facing:
        flip = np.einsum("ij,ij->i", ng, dirs) > 0
        ng[flip] *= -1.0
    ng[tri < 0] = 0.0
    return t, ng, tri


def _nearest(index, points: np.ndarray, dirs: np.ndarray, reach: np.ndarray):
    """Nearest surface seen from each point by a fan of rays, within ``reach``.

    points : (n, 3); dirs : (k, 3) shared by all points or (n, k, 3) per point (unit rows;
    zero rows are skipped); reach : (n,).
    Returns (distance (n,) inf when nothing is in reach, normal (n, 3) facing the point,
    triangle (n,) or -1). The distance is that of a real surface point, so the true
    nearest surface is never farther.
    """
    n = len(points)
    if dirs.ndim == 2:
        dirs = np.broadcast_to(dirs[None], (n,) + dirs.shape)
    k = dirs.shape[1]
    flat = dirs.reshape(-1, 3)
    valid = np.einsum("ij,ij->i", flat, flat) > 0.25
    origins = np.repeat(points, k, axis=0)[valid]
    t_v, ng_v, tri_v = index.cast(origins, flat[valid], np.repeat(reach, k)[valid])
    t = np.full(n * k, np.inf)
    t[valid] = t_v
    t = t.reshape(n, k)
    best = np.argmin(t, axis=1)
    rows = np.arange(n)
    pick = rows * k + best
    # position of each picked ray among the valid ones
    slot = np.cumsum(valid) - 1
    dist = t[rows, best]
    found = np.isfinite(dist)
    normal = np.zeros((n, 3))
    tri = np.full(n, -1, np.int64)
    normal[found] = ng_v[slot[pick[found]]]
    tri[found] = tri_v[slot[pick[found]]]
    return dist, normal, tri


def fan_directions() -> np.ndarray:
    """(14, 3): the 6 axis directions and the 8 cube diagonals (every direction within
    about 55 degrees of one of them)."""
    axes = np.vstack([np.eye(3), -np.eye(3)])
    diag = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) / np.sqrt(3)
    return np.vstack([axes, diag])


def fan_groups() -> np.ndarray:
    """(3, 6, 3): the fan in three groups (the 6 axes; one tetrahedron of diagonals; the
    other), zero-padded. A growing tip looks along one group per step, in turn, plus
    towards the last surface it saw: a third of the rays of the full fan."""
    fan = fan_directions()
    diag = fan[6:]
    tet_a = diag[np.prod(np.sign(diag), axis=1) > 0]
    tet_b = diag[np.prod(np.sign(diag), axis=1) < 0]
    out = np.zeros((3, 6, 3))
    out[0] = fan[:6]
    out[1, :4] = tet_a
    out[2, :4] = tet_b
    return out
