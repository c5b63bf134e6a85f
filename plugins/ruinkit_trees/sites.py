"""Where new plants can grow: the ruin seen from the sky, surface by surface, year by year.

Pure numpy and Embree, no USD. The processor hands over every triangle of the scene with
the years it is there (``since`` <= year < ``until``: standing walls until they break,
fallen fragments from when they lie still) and what it is (:data:`KINDS`). Sites are drawn
uniformly over the site's horizontal extent and dropped straight down onto what lies there
at the last year; the surface a drop lands on decides what may grow:

* ``soil`` (ground that is not paved), ``rubble`` (fallen fragments at rest) and ``floor``
  (a building's floor) take plants;
* ``hard`` ground (asphalt, paving) takes plants only within ``edge`` of its border with
  other ground and along its cracks (:func:`cracks`);
* roofs, walls, props and anything else take none.

A site opens when the sky above it is clear: rays cast straight up at a year pass through
what is not there that year, and a site blocked by a wall or roof opens in the year that
falls (never, if it stands to the end).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ruinkit import rays
from ruinkit_trees import growth as G

KINDS = ("soil", "hard", "rubble", "floor", "roof", "other")
SOIL, HARD, RUBBLE, FLOOR, ROOF, OTHER = range(len(KINDS))
#: the substrates plants grow on (see growth.LAYER_DENSITY)
SUBSTRATES = ("soil", "rubble", "floor", "edge")


#: corners of a regular tetrahedron: each triangle goes with the corner its normal is nearest.
#: A normal is at most 70.5° from its corner and the opposite normal at least 109.5° from it,
#: so two faces lying on each other facing opposite ways (two solids touching) never go with
#: the same corner, whatever rounding does to their normals.
_CORNERS = np.array([[0.0, 0.0, 1.0], [np.sqrt(8 / 9), 0.0, -1 / 3],
                     [-np.sqrt(2 / 9), np.sqrt(2 / 3), -1 / 3], [-np.sqrt(2 / 9), -np.sqrt(2 / 3), -1 / 3]])
#: how far past an absent triangle a ray goes on, per unit of the coordinates' size: about
#: three float32 roundings (the origin moves in float32 and the ray does not meet the same
#: triangle again), far below any feature
_STEP = 4e-7


class Obstacles:
    """Triangles with the years they are there (``since`` <= year < ``until``); a ray passes
    through what is absent at its year and stops at the first triangle there.

    Embree cannot leave a triangle out of a cast: a ray that meets an absent triangle goes on
    from just past it. In one BVH that is wrong where an absent face lies exactly on one that
    is there (fracture's fragments share their cut faces, a slab lay on a wall top, rubble lies
    on a floor): Embree reports either of the tie, and the step past the absent one skips both.
    So the triangles are kept in several BVHs: per ``layer`` (the caller's; :meth:`without`
    leaves whole layers out), per kind of years (there always, until a year, from a year, or
    both) and, but for those always there, per corner of :data:`_CORNERS`. Faces lying back
    to back (two solids touching) and a triangle always there, one that breaks and one that
    lands are never in one BVH, so no step skips a triangle that is there. Each ray takes the
    nearest hit over the BVHs that hold anything there at its year. Still possible, and not
    seen on the sample town: two faces facing the same way in one plane (a decal-like face on
    a wall), of the same kind of years but breaking (or landing) in different years, may hide
    one another. Exact for years from 0 on (those always there are there from year 0).
    """

    def __init__(self, tris: np.ndarray, since: np.ndarray, until: np.ndarray, layer: np.ndarray | None = None,
                 solid: np.ndarray | None = None):
        """``layer`` (t,) int: what :meth:`without` leaves out (default all 0). ``solid`` (t,)
        int: the piece each triangle is a face of; a piece wound inwards (its signed volume
        below 0: a left-handed mesh) is sorted by its outward normals."""
        self.count = len(tris)
        self.since, self.until = np.asarray(since, dtype=np.float64), np.asarray(until, dtype=np.float64)
        tris = np.asarray(tris, dtype=np.float64).reshape(-1, 3, 3)
        cross = _cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
        length = np.linalg.norm(cross, axis=1, keepdims=True)
        self.normals = np.divide(cross, length, out=np.zeros_like(cross), where=length > 0)
        self.layer = np.zeros(self.count, np.int64) if layer is None else np.asarray(layer, np.int64)
        kind = np.where(self.since <= 0, 0, 2) + np.isfinite(self.until)  # 0 always, 1 until, 2 since, 3 both
        outward = self.normals if solid is None else self.normals * _winding(tris, cross, solid)[:, None]
        x, y, z = (np.ascontiguousarray(outward[:, k]) for k in range(3))
        corner = np.argmax(np.stack([x * cx + y * cy + z * cz for cx, cy, cz in _CORNERS]), axis=0)
        corner[kind == 0] = 0
        kind[np.isinf(self.since)] = -1  # never there: in no BVH
        layers, lay = _dense(self.layer)
        key = np.where(kind >= 0, (kind * len(layers) + lay) * 4 + corner, -1)
        tris32 = tris.astype(np.float32)
        self._groups = []  # (layer, triangle rows, BVH, earliest since, latest until)
        present = np.nonzero(np.bincount(key + 1))[0] - 1
        for k in present[present >= 0]:  # always there first: their hits bound the other casts
            rows = np.nonzero(key == k)[0]
            self._groups.append((int(self.layer[rows[0]]), rows, rays.Triangles(tris32[rows]),
                                 float(self.since[rows].min()), float(self.until[rows].max())))
        self._left_out: frozenset = frozenset()

    def without(self, *layers: int) -> "Obstacles":
        """The same triangles (and BVHs) with those of ``layers`` never there."""
        other = object.__new__(Obstacles)
        other.__dict__.update(self.__dict__)
        other._left_out = self._left_out | frozenset(int(x) for x in layers)
        other.since = np.where(np.isin(self.layer, list(other._left_out)), np.inf, self.since)
        return other

    def first_hit(self, origins, dirs, max_dist: float, years) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(hit (r,) bool, distance (r,), triangle (r,)) of the first triangle present at
        each ray's year within ``max_dist``."""
        r = len(origins)
        dist = np.full(r, np.inf)
        tri = np.full(r, -1, dtype=np.int64)
        if not self.count or not r:
            return np.zeros(r, dtype=bool), dist, tri
        years = np.broadcast_to(np.asarray(years, dtype=np.float64), (r,))
        dirs = np.asarray(dirs, dtype=np.float64)
        one_way = dirs.ndim == 1  # one direction for every ray: never copied per ray
        if not one_way:
            dirs = np.broadcast_to(dirs, (r, 3))
        origins = np.asarray(origins, dtype=np.float64)
        for lay, rows, bvh, first, last in self._groups:
            if lay in self._left_out:
                continue
            todo = np.nonzero((years >= first) & (years < last))[0]  # rays with something of it there
            o = origins if len(todo) == r else origins[todo]
            travelled = np.zeros(len(todo))
            left = np.minimum(dist[todo], max_dist)
            while len(todo):
                go = left > 0
                if not go.all():
                    todo, o, travelled, left = todo[go], o[go], travelled[go], left[go]
                    if not len(todo):
                        break
                prim, t, _ = bvh.intersect(o, dirs if one_way else dirs[todo], left)
                got = np.nonzero(prim >= 0)[0]
                todo, o, travelled, t, p = todo[got], o[got], travelled[got], t[got], rows[prim[got]]
                yr = years[todo]
                there = (self.since[p] <= yr) & (yr < self.until[p])
                near = todo[there]  # nearer than any hit so far (the cast went no further)
                dist[near] = travelled[there] + t[there]
                tri[near] = p[there]
                # an absent triangle: on from just past it, in this BVH
                absent = ~there
                todo, o, travelled, t = todo[absent], o[absent], travelled[absent], t[absent]
                step = t + _STEP * (np.abs(o).max(axis=1) + t + 1.0)
                o = o + (dirs if one_way else dirs[todo]) * step[:, None]
                travelled = travelled + step
                left = np.minimum(dist[todo], max_dist) - travelled
        return tri >= 0, dist, tri


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a x b of (n, 3) arrays (np.cross's bits, without its reshuffling)."""
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                     a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)


def _dense(ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(the distinct values, sorted; each entry's index among them) of an int array."""
    ids = np.asarray(ids, dtype=np.int64)
    if len(ids) and ids.min() >= 0 and ids.max() < 4 * len(ids) + 1024:  # small ids: no sort
        seen = np.bincount(ids) > 0
        return np.nonzero(seen)[0], (np.cumsum(seen) - 1)[ids]
    values, index = np.unique(ids, return_inverse=True)
    return values, index.ravel()


def _winding(tris: np.ndarray, cross: np.ndarray, solid: np.ndarray) -> np.ndarray:
    """(t,) +1 where the piece a triangle is a face of is wound outwards (its signed volume,
    taken about the piece's mean first corner, is not below 0), -1 where inwards. ``cross``:
    each triangle's (v1 - v0) x (v2 - v0)."""
    ids, solid = _dense(solid)
    n = len(ids)
    count = np.maximum(np.bincount(solid, minlength=n), 1)
    ref = np.stack([np.bincount(solid, tris[:, 0, k], n) / count for k in range(3)], axis=1)
    vol = np.bincount(solid, np.einsum("ij,ij->i", tris[:, 0] - ref[solid], cross), n)
    return np.where(vol[solid] < 0, -1.0, 1.0)


@dataclass
class Sites:
    """Candidate places for plants. points (n, 3) world; substrate (n,) index into
    :data:`SUBSTRATES`; opens (n,) the year the site is open to the sky and there; height
    (n,) above the lowest ground (metres)."""

    points: np.ndarray
    substrate: np.ndarray
    opens: np.ndarray
    height: np.ndarray
    home: np.ndarray | None = None  # (n,) the building a site belongs to ("" unknown); None: all unknown

    def take(self, keep) -> "Sites":
        return Sites(self.points[keep], self.substrate[keep], self.opens[keep], self.height[keep],
                     None if self.home is None else self.home[keep])

    def plus(self, other: "Sites") -> "Sites":
        def homes(s):
            return np.full(len(s.points), "", dtype=object) if s.home is None else s.home
        return Sites(np.concatenate([self.points, other.points]), np.concatenate([self.substrate, other.substrate]),
                     np.concatenate([self.opens, other.opens]), np.concatenate([self.height, other.height]),
                     np.concatenate([homes(self), homes(other)]))


def horizontal_frame(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([1.0, 0, 0]) if abs(up[0]) < 0.9 else np.array([0, 1.0, 0])
    a = np.cross(up, helper)
    a /= np.linalg.norm(a)
    return a, np.cross(up, a)


def drop_sites(obs: Obstacles, kind: np.ndarray, lo: np.ndarray, hi: np.ndarray, up: np.ndarray,
               count: int, end_year: float, rng: np.random.Generator, mpu: float,
               edge_tree: cKDTree | None, crack_tree: cKDTree | None, edge_m: float, crack_m: float,
               ground_level: float) -> Sites:
    """``count`` sites drawn over the box ``lo``-``hi`` (world) and dropped onto what lies
    there at ``end_year``; only those on a substrate are returned, with the year each opens."""
    a, b = horizontal_frame(up)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    ca, cb, cu = corners @ a, corners @ b, corners @ up
    u = rng.uniform(ca.min(), ca.max(), count)
    v = rng.uniform(cb.min(), cb.max(), count)
    top = cu.max() + 1.0 / mpu
    origins = u[:, None] * a + v[:, None] * b + top * up
    down = -up
    hit, dist, tri = obs.first_hit(origins, down, (cu.max() - cu.min() + 2.0 / mpu), end_year)
    pts = origins + down * np.where(hit, dist, 0.0)[:, None]  # misses are dropped below
    k = np.where(hit, kind[np.maximum(tri, 0)], OTHER)
    sub = np.full(count, -1, dtype=np.int64)
    sub[k == SOIL] = SUBSTRATES.index("soil")
    sub[k == RUBBLE] = SUBSTRATES.index("rubble")
    sub[k == FLOOR] = SUBSTRATES.index("floor")
    hard = np.nonzero(k == HARD)[0]
    if len(hard):
        plane = np.stack([pts[hard] @ a, pts[hard] @ b], axis=1)
        near = np.zeros(len(hard), dtype=bool)
        if edge_tree is not None:
            near |= edge_tree.query(plane, distance_upper_bound=edge_m / mpu)[0] < np.inf
        if crack_tree is not None:
            near |= crack_tree.query(plane, distance_upper_bound=crack_m / mpu)[0] < np.inf
        sub[hard[near]] = SUBSTRATES.index("edge")
    # up-facing only (a drop that grazes a slope or lands on a sill edge is no site)
    facing = np.zeros(count, dtype=bool)
    facing[hit] = obs.normals[tri[hit]] @ up >= 0.6
    keep = (sub >= 0) & facing
    pts, sub, tri = pts[keep], sub[keep], tri[keep]
    opens = open_sky_year(obs, pts, up, obs.since[tri], mpu)
    ok = np.isfinite(opens) & (opens <= end_year)
    height = (pts @ up - ground_level) * mpu
    return Sites(pts[ok], sub[ok], opens[ok], height[ok])


def open_sky_year(obs: Obstacles, pts: np.ndarray, up: np.ndarray, since: np.ndarray, mpu: float) -> np.ndarray:
    """The first year from ``since`` on when nothing is straight above each point (inf:
    never): each blocker found moves the year on to when it goes away."""
    year = np.array(since, dtype=np.float64)
    todo = np.arange(len(pts))
    origins = pts + up * (0.02 / mpu)
    for _ in range(16):
        if not len(todo):
            break
        hit, _, tri = obs.first_hit(origins[todo], up, 1e5 / mpu, year[todo])
        blocked = todo[hit]
        year[blocked] = obs.until[tri[hit]]
        todo = blocked[np.isfinite(year[blocked])]
    year[todo] = np.inf  # still blocked after many fallen layers: take it as closed
    return year


def out_of_solids(obs: Obstacles, kind: np.ndarray, pts: np.ndarray, up: np.ndarray, years: np.ndarray,
                  mpu: float, reach_m: float = 0.5, kinds=(SOIL, HARD, RUBBLE, FLOOR)) -> np.ndarray:
    """Points that lie inside a solid of one of ``kinds`` at their year (the first surface
    straight up, within ``reach_m``, is the top face of it, seen from inside) moved up onto
    that face; the others as they are. A heap's mound snapped to the ground under a floor
    slab, or sunk around the fragments that shed it, shows its dust on the slab's or the
    fragment's top: that is where a plant of the heap stands (at most three solids deep)."""
    out = np.array(pts, dtype=np.float64, copy=True)
    if not len(out) or not obs.count:
        return out
    years = np.broadcast_to(np.asarray(years, dtype=np.float64), (len(out),))
    todo = np.arange(len(out))
    lift = np.zeros(len(out))
    for _ in range(3):
        if not len(todo):
            break
        left = reach_m / mpu - lift[todo]
        go = left > 0
        todo, left = todo[go], left[go]
        if not len(todo):
            break
        hit, dist, tri = obs.first_hit(out[todo] + up * (1e-4 / mpu), up, float(left.max()), years[todo])
        hit &= dist <= left
        inside = np.zeros(len(todo), dtype=bool)
        inside[hit] = (obs.normals[tri[hit]] @ up > 0) & np.isin(kind[tri[hit]], kinds)
        moved = todo[inside]
        step = dist[inside] + 1e-4 / mpu
        out[moved] += up * step[:, None]
        lift[moved] += step
        todo = moved
    return out


def hard_edges(face_class: np.ndarray, counts: np.ndarray, indices: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Segments (s, 2, 3) on the border of each class of a mesh's hard faces (asphalt,
    paving: ``face_class`` >= 0; soft faces -1): edges used by exactly one face of the
    class (the mesh's boundary, a kerb where asphalt meets paving, where paving meets soil).
    points : world (v, 3)."""
    counts = np.asarray(counts, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]) if len(counts) else np.zeros(0, np.int64)
    out = []
    for cls in np.unique(face_class[face_class >= 0]):
        faces = np.nonzero(face_class == cls)[0]
        c = counts[faces]
        s = starts[faces]
        owner = np.repeat(np.arange(len(faces)), c)
        k = np.arange(int(c.sum())) - np.repeat(np.cumsum(c) - c, c)
        a = indices[s[owner] + k]
        b = indices[s[owner] + (k + 1) % c[owner]]
        pair = np.sort(np.stack([a, b], axis=1), axis=1)
        uniq, n = np.unique(pair, axis=0, return_counts=True)
        out.append(points[uniq[n == 1]])
    return np.concatenate(out) if out else np.zeros((0, 2, 3))


def sample_segments(segs: np.ndarray, step: float, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Points every ``step`` along segments (s, 2, 3), in the horizontal frame (a, b)."""
    if not len(segs):
        return np.zeros((0, 2))
    length = np.linalg.norm(segs[:, 1] - segs[:, 0], axis=1)
    n = np.maximum(2, np.ceil(length / step).astype(np.int64) + 1)
    owner = np.repeat(np.arange(len(segs)), n)
    t = (np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)) / (n[owner] - 1)
    p = segs[owner, 0] + (segs[owner, 1] - segs[owner, 0]) * t[:, None]
    return np.stack([p @ a, p @ b], axis=1)


def cracks(tris: np.ndarray, up: np.ndarray, per_m2: float, mpu: float, rng: np.random.Generator) -> list[np.ndarray]:
    """Crack lines over hard triangles: ``per_m2`` cracks per square metre, each a wandering
    polyline of 4-9 steps of 0.3-0.9 m from a random start, ending where it would leave the
    hard surface (a step whose end or middle has no hard triangle below or above it within
    1 m: the kerb, the lawn, the ground's edge). Returns a list of (k, 3) polylines, k >= 2
    (world, lifted 1 mm)."""
    area = G.triangle_areas(tris).sum() * mpu * mpu if len(tris) else 0.0
    n = int(rng.poisson(per_m2 * area)) if area > 0 else 0
    if not n:
        return []
    starts, _ = G.sample_on_triangles(tris, n, rng)
    a, b = horizontal_frame(up)
    lines = []
    for p0 in starts:
        ang = rng.uniform(0, 2 * np.pi)
        pts = [p0]
        for _ in range(int(rng.integers(4, 10))):
            ang += rng.normal(0.0, 0.5)
            step = rng.uniform(0.3, 0.9) / mpu
            pts.append(pts[-1] + step * (np.cos(ang) * a + np.sin(ang) * b))
        lines.append(np.array(pts))
    # every corner and step middle at once: over the hard surface (a vertical ray meets it)?
    probes = np.concatenate([np.concatenate([ln, 0.5 * (ln[1:] + ln[:-1])]) for ln in lines])
    lift = 1.0 / mpu
    over = rays.Triangles(tris).occluded(probes + up * lift, np.broadcast_to(-up, probes.shape), 2.0 * lift)
    out, at = [], 0
    for ln in lines:
        corner = over[at:at + len(ln)]
        middle = over[at + len(ln):at + 2 * len(ln) - 1]
        at += 2 * len(ln) - 1
        ok_to = corner[1:] & middle  # the step into corner i + 1 stays over the surface
        k = 1 + (len(ok_to) if ok_to.all() else int(np.argmin(ok_to)))
        if corner[0] and k >= 2:
            out.append(ln[:k] + up * (0.001 / mpu))
    return out


def noise(points2: np.ndarray, scale_m: float, mpu: float, rng: np.random.Generator) -> np.ndarray:
    """A smooth random field in [0, 1] over the plane, features about ``scale_m`` across
    (a sum of six random plane waves)."""
    f = np.zeros(len(points2))
    for _ in range(6):
        ang = rng.uniform(0, 2 * np.pi)
        k = 2 * np.pi / (scale_m / mpu) * rng.uniform(0.6, 1.4)
        f += np.cos(k * (points2[:, 0] * np.cos(ang) + points2[:, 1] * np.sin(ang)) + rng.uniform(0, 2 * np.pi))
    return 0.5 + f / 12.0 * 1.7
