"""Blocks: the work units of a big scene, groups of buildings whose ruin can touch.

A building's rubble lands beside it, ivy climbs across to its neighbour, a taller neighbour
shades it: processors need a building's neighbours together, but never buildings across a
street. A **block** is a connected group under "footprints closer than ``distance``" (the
horizontal gap between the world bounding boxes, union-find over the close pairs, so a row of
terraced houses is one block however long it is). Blocks are computed once, after discovery,
and handed to processors as ``ctx.blocks``; ``ctx.map(func, tasks, keys=...)`` runs the tasks
of one block as one unit of work, on one worker, which fails or succeeds as a whole.

Blocks are named ``block_0000``, ``block_0001``, ... in the order of their first building's
path, so the same scene gives the same names.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pxr import Usd, UsdGeom

from ruinkit.scene import SceneInfo

#: Default block distance in metres: a lane, a backyard or a narrow street joins (a falling
#: facade throws rubble this far, so collapse simulates such buildings in one world); a wide
#: street does not.
DEFAULT_DISTANCE_M = 8.0


@dataclass(frozen=True)
class Block:
    name: str
    buildings: tuple[str, ...]  # building prim paths, sorted
    lo: tuple[float, float]  # horizontal footprint of the whole block, scene units
    hi: tuple[float, float]


class Blocks:
    """The blocks of a scene, with a lookup from any prim path to its block."""

    def __init__(self, blocks: list[Block], distance: float):
        self.blocks = blocks
        self.distance = distance
        self._by_building = {b: blk for blk in blocks for b in blk.buildings}

    def __iter__(self):
        return iter(self.blocks)

    def __len__(self) -> int:
        return len(self.blocks)

    def footprints(self) -> np.ndarray:
        """``(n, 4)`` ``[a0, b0, a1, b1]`` of every block, in block order (what
        :func:`nearest` takes)."""
        return np.array([[*b.lo, *b.hi] for b in self.blocks], np.float64).reshape(-1, 4)

    def overlapping(self) -> list[list[int]]:
        """For each block, the other blocks whose footprint rectangles overlap its own (an
        L-shaped row round another's corner): a point inside two rectangles is not told apart
        by :func:`nearest`, so block jobs are told these neighbours' buildings by path."""
        fp = self.footprints()
        out = []
        for i in range(len(fp)):
            hit = ((fp[:, 0] <= fp[i, 2]) & (fp[i, 0] <= fp[:, 2]) & (fp[:, 1] <= fp[i, 3]) & (fp[i, 1] <= fp[:, 3]))
            hit[i] = False
            out.append([int(j) for j in np.nonzero(hit)[0]])
        return out

    def of(self, path: str) -> Block | None:
        """The block of the building that holds ``path`` (the building itself or a prim under
        it); None for prims outside every building."""
        p = str(path)
        while p:
            blk = self._by_building.get(p)
            if blk is not None:
                return blk
            cut = p.rfind("/")
            if cut <= 0:
                return None
            p = p[:cut]
        return None


def footprints(stage: Usd.Stage, info: SceneInfo) -> np.ndarray:
    """``(n, 4)`` horizontal world bounds ``[a0, b0, a1, b1]`` of each building (scene units),
    the two axes other than up; NaN rows for buildings with empty bounds."""
    return footprints_of(stage, [b.path for b in info.buildings], info.up_index)


def footprints_of(stage: Usd.Stage, paths, up_index: int) -> np.ndarray:
    """``(n, 4)`` horizontal world bounds of the prims at ``paths`` (NaN rows: empty, missing)."""
    cache = UsdGeom.BBoxCache(Usd.TimeCode.Default(), [UsdGeom.Tokens.default_, UsdGeom.Tokens.render])
    axes = [k for k in range(3) if k != up_index]
    out = np.full((len(paths), 4), np.nan)
    for i, path in enumerate(paths):
        prim = stage.GetPrimAtPath(path)
        if not prim:
            continue
        r = cache.ComputeWorldBound(prim).ComputeAlignedRange()
        if r.IsEmpty():
            continue
        lo, hi = np.array(r.GetMin()), np.array(r.GetMax())
        out[i] = [lo[axes[0]], lo[axes[1]], hi[axes[0]], hi[axes[1]]]
    return out


def footprint_centres(bounds: np.ndarray, up_index: int) -> np.ndarray:
    """``(n, 3)`` world points at the centres of horizontal footprints (0 along up; NaN rows
    stay NaN): where a tree or a prop stands, for :meth:`SiteShare.contains`."""
    out = np.zeros((len(bounds), 3))
    axes = [k for k in range(3) if k != up_index]
    out[:, axes[0]] = (bounds[:, 0] + bounds[:, 2]) / 2
    out[:, axes[1]] = (bounds[:, 1] + bounds[:, 3]) / 2
    return out


def near_blocks(blocks: Blocks, bounds: np.ndarray) -> list[list[int]]:
    """For each block, the rows of ``bounds`` (footprints of trees, say) closer to its footprint
    than the block distance: what a block job sees of the site around it."""
    bounds = np.asarray(bounds, np.float64).reshape(-1, 4)
    ok = np.isfinite(bounds).all(axis=1)
    return [[int(i) for i in np.nonzero(ok & (_gap(bounds[:, :2], bounds[:, 2:], row[:2], row[2:])
                                              < blocks.distance))[0]]
            for row in blocks.footprints()]


def nearest(footprints: np.ndarray, points: np.ndarray, up_index: int) -> np.ndarray:
    """``(m,)`` row of the block footprint nearest to each world point (horizontal distance to
    the rectangle; ties: the first row): how :func:`site_shares` gives each tile its block."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    if not len(footprints) or not len(pts):
        return np.zeros(len(pts), np.int64)
    return _nearest_2d(footprints, pts[:, [k for k in range(3) if k != up_index]])


def _gap(lo_a, hi_a, lo_b, hi_b) -> np.ndarray:
    """Horizontal distance between rectangles (a point is one with ``lo == hi``), broadcast."""
    g = np.maximum(0.0, np.maximum(lo_a - hi_b, lo_b - hi_a))
    return np.hypot(g[..., 0], g[..., 1])


@dataclass(frozen=True, eq=False)
class SiteShare:
    """The part of the site one block job owns: the tiles of a grid over the whole site whose
    centre is nearest to its block (:func:`nearest`). Every point of the plane lies in exactly
    one tile (points off the grid count in its border tiles), so the tiles of all blocks
    partition the site: the ground between blocks (streets, squares, parks) is sown once.

    Only the job's own crop of the grid is kept (``mask``, its tiles' bounding box)."""

    origin: tuple[float, float]  # the whole grid's low corner (horizontal axes, scene units)
    tile: float
    shape: tuple[int, int]  # the whole grid, in tiles
    offset: tuple[int, int]  # the crop's first tile
    mask: np.ndarray  # (n0, n1) bool: the crop's tiles this block owns
    up_index: int

    def _cells(self, points) -> tuple[np.ndarray, np.ndarray]:
        axes = [k for k in range(3) if k != self.up_index]
        pts = np.asarray(points, np.float64).reshape(-1, 3)
        i = np.clip(np.floor((pts[:, axes[0]] - self.origin[0]) / self.tile), 0, self.shape[0] - 1).astype(np.int64)
        j = np.clip(np.floor((pts[:, axes[1]] - self.origin[1]) / self.tile), 0, self.shape[1] - 1).astype(np.int64)
        return i - self.offset[0], j - self.offset[1]

    def contains(self, points) -> np.ndarray:
        """``(m,)`` bool: the point lies in a tile of this block."""
        i, j = self._cells(points)
        inside = (i >= 0) & (j >= 0) & (i < self.mask.shape[0]) & (j < self.mask.shape[1])
        out = np.zeros(len(i), bool)
        out[inside] = self.mask[i[inside], j[inside]]
        return out

    def box(self) -> tuple[np.ndarray, np.ndarray]:
        """The horizontal ``(lo, hi)`` of the crop: where to look for the block's share."""
        lo = np.array(self.origin) + np.array(self.offset) * self.tile
        return lo, lo + np.array(self.mask.shape) * self.tile


def _nearest_2d(fp: np.ndarray, xy: np.ndarray, k: int = 16) -> np.ndarray:
    """:func:`nearest` for horizontal points, through a k-d tree of the footprints' centres:
    the exact distances to the ``k`` nearest centres first, the whole list only where those
    cannot decide (a footprint farther than the k-th centre may still be nearer by at most the
    largest half-diagonal). The same rows as :func:`nearest`, ties to the first."""
    from scipy.spatial import cKDTree

    n = len(fp)
    if n <= k:
        return _rect_argmin(fp, xy, np.broadcast_to(np.arange(n), (len(xy), n)))
    centres = (fp[:, :2] + fp[:, 2:]) / 2
    half = float(np.hypot(*((fp[:, 2:] - fp[:, :2]) / 2).T).max())
    cd, ci = cKDTree(centres).query(xy, k=k)
    out, best = _rect_argmin(fp, xy, np.sort(ci, axis=1), with_distance=True)
    unsure = np.nonzero(best >= cd[:, -1] - half)[0]
    if len(unsure):
        out[unsure] = _rect_argmin(fp, xy[unsure], np.broadcast_to(np.arange(n), (len(unsure), n)))
    return out


def _rect_argmin(fp: np.ndarray, xy: np.ndarray, rows: np.ndarray, with_distance: bool = False):
    """Per point, the row among its candidate ``rows`` (ascending) of the nearest footprint."""
    out = np.empty(len(xy), np.int64)
    dist = np.empty(len(xy))
    step = max(1, 4_000_000 // max(1, rows.shape[1]))
    for s in range(0, len(xy), step):
        r, p = rows[s:s + step], xy[s:s + step]
        d = _gap(fp[r, :2], fp[r, 2:], p[:, None, :], p[:, None, :])
        j = np.argmin(d, axis=1)
        out[s:s + step] = r[np.arange(len(r)), j]
        dist[s:s + step] = d[np.arange(len(r)), j]
    return (out, dist) if with_distance else out


def site_shares(blocks: Blocks, bounds: np.ndarray, up_index: int, tile: float) -> list[SiteShare]:
    """Each block's :class:`SiteShare` of a grid of ``tile``-sized tiles over ``bounds`` (the
    horizontal footprints of the site: ground, buildings) and the blocks' own footprints."""
    fp = blocks.footprints()
    rows = [b for b in (bounds, fp) if len(b)]
    allb = np.concatenate(rows) if rows else np.zeros((0, 4))
    allb = allb[np.isfinite(allb).all(axis=1)]
    if not len(allb) or not len(fp):
        return [SiteShare((0.0, 0.0), float(tile), (1, 1), (0, 0), np.ones((1, 1), bool), up_index)
                for _ in blocks]
    lo, hi = allb[:, :2].min(axis=0), allb[:, 2:].max(axis=0)
    shape = tuple(int(v) for v in np.maximum(1, np.ceil((hi - lo) / tile)))
    owner = np.empty(shape, np.int64)
    ca = lo[0] + (np.arange(shape[0]) + 0.5) * tile
    cb = lo[1] + (np.arange(shape[1]) + 0.5) * tile
    rows = max(1, 200_000 // shape[1])  # tiles per pass: bounded memory
    for start in range(0, shape[0], rows):
        a, b = np.meshgrid(ca[start:start + rows], cb, indexing="ij")
        owner[start:start + rows] = _nearest_2d(fp, np.column_stack([a.ravel(), b.ravel()])).reshape(a.shape)
    out = []
    for row in range(len(fp)):
        ii, jj = np.nonzero(owner == row)
        if not len(ii):  # a block no tile centre is nearest to (inside another's footprint)
            out.append(SiteShare(tuple(map(float, lo)), float(tile), shape, (0, 0), np.zeros((1, 1), bool), up_index))
            continue
        i0, j0 = int(ii.min()), int(jj.min())
        crop = owner[i0:int(ii.max()) + 1, j0:int(jj.max()) + 1] == row
        out.append(SiteShare(tuple(map(float, lo)), float(tile), shape, (i0, j0), crop, up_index))
    return out


def group(bounds: np.ndarray, distance: float) -> np.ndarray:
    """Block label of each footprint: connected components of "gap < distance".

    Candidate pairs come from a k-d tree on the centres (radius: the distance plus the largest
    footprint diagonal), so this stays near-linear for tens of thousands of buildings; the exact
    test is the gap between the two rectangles. Empty footprints are blocks of their own.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    n = len(bounds)
    if n == 0:
        return np.zeros(0, np.int64)
    ok = np.isfinite(bounds).all(axis=1)
    idx = np.nonzero(ok)[0]
    pairs = np.zeros((0, 2), np.int64)
    if len(idx) > 1:
        b = bounds[idx]
        centres = (b[:, :2] + b[:, 2:]) / 2
        reach = float(distance) + float(np.hypot(*(b[:, 2:] - b[:, :2]).T).max())
        cand = cKDTree(centres).query_pairs(reach, output_type="ndarray")
        if len(cand):
            p, q = b[cand[:, 0]], b[cand[:, 1]]
            close = _gap(p[:, :2], p[:, 2:], q[:, :2], q[:, 2:]) < distance
            pairs = idx[cand[close]]
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    return labels


def compute(stage: Usd.Stage, info: SceneInfo, distance_m: float = DEFAULT_DISTANCE_M) -> Blocks:
    """The blocks of the discovered buildings, ``distance_m`` metres apart at least."""
    distance = float(distance_m) / (info.meters_per_unit or 1.0)
    bounds = footprints(stage, info)
    labels = group(bounds, distance)
    members: dict[int, list[int]] = {}
    for i, lab in enumerate(labels):
        members.setdefault(int(lab), []).append(i)
    ordered = sorted(members.values(), key=lambda m: min(info.buildings[i].path for i in m))
    blocks = []
    for k, m in enumerate(ordered):
        paths = tuple(sorted(info.buildings[i].path for i in m))
        bb = bounds[m]
        fin = bb[np.isfinite(bb).all(axis=1)]
        lo = tuple(map(float, fin[:, :2].min(0))) if len(fin) else (0.0, 0.0)
        hi = tuple(map(float, fin[:, 2:].max(0))) if len(fin) else (0.0, 0.0)
        blocks.append(Block(f"block_{k:04d}", paths, lo, hi))
    return Blocks(blocks, distance)
