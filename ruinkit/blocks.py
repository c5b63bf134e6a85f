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
    cache = UsdGeom.BBoxCache(Usd.TimeCode.Default(), [UsdGeom.Tokens.default_, UsdGeom.Tokens.render])
    axes = [k for k in range(3) if k != info.up_index]
    out = np.full((len(info.buildings), 4), np.nan)
    for i, b in enumerate(info.buildings):
        r = cache.ComputeWorldBound(stage.GetPrimAtPath(b.path)).ComputeAlignedRange()
        if r.IsEmpty():
            continue
        lo, hi = np.array(r.GetMin()), np.array(r.GetMax())
        out[i] = [lo[axes[0]], lo[axes[1]], hi[axes[0]], hi[axes[1]]]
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
            gap = np.maximum(0.0, np.maximum(p[:, :2] - q[:, 2:], q[:, :2] - p[:, 2:]))
            close = np.hypot(gap[:, 0], gap[:, 1]) < distance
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
