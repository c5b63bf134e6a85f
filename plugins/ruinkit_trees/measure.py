"""Measuring new vegetation on a composed ruin: where each plant stands, how tall and wide
it is at a year, what lies under it, and how much of the rubble it covers. Reads only the
composed stage (the instancers the trees layer wrote, the fragments where collapse leaves
them), so tests, benchmarks and users measure the same thing on any ruin."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pxr import Usd, UsdGeom

from ruinkit import tokens
from ruinkit.arrays import matrix_to_numpy, transform_points


@dataclass
class Plants:
    """Instances at one time: world positions (n, 3), height and footprint radius (n,)
    in metres, species (n,) names (the prototype name without its variant), substrate (n,)
    and birth year (n,)."""

    points: np.ndarray
    height: np.ndarray
    radius: np.ndarray
    species: np.ndarray
    substrate: np.ndarray
    birth: np.ndarray


def holders(stage: Usd.Stage, root: str | None = None) -> list[Usd.Prim]:
    """The ``RuinVegetation`` prims of a ruin: the site's (``/<defaultPrim>/RuinVegetation``)
    first, then each building's (``<Building>/RuinVegetation``), by path."""
    root = root or str(stage.GetDefaultPrim().GetPath())
    out = []
    it = iter(Usd.PrimRange(stage.GetPrimAtPath(root)))
    for prim in it:
        if prim.IsA(UsdGeom.PointInstancer) or prim.IsA(UsdGeom.Gprim):
            it.PruneChildren()
        elif prim.GetName() == "RuinVegetation":
            out.append(prim)
            it.PruneChildren()
    site = f"{root}/RuinVegetation"
    return sorted(out, key=lambda p: (str(p.GetPath()) != site, str(p.GetPath())))


def _meshes(root: Usd.Prim):
    """Mesh prims under ``root`` (instance proxies included), not the prototypes of a
    PointInstancer (plants, leaves)."""
    it = iter(Usd.PrimRange(root, Usd.TraverseInstanceProxies()))
    for prim in it:
        if prim.IsA(UsdGeom.PointInstancer):
            it.PruneChildren()
        elif prim.IsA(UsdGeom.Mesh):
            it.PruneChildren()
            yield prim


def plants_at(stage: Usd.Stage, time, root: str | None = None) -> Plants:
    """Every instance of every instancer under the ruin's ``RuinVegetation`` prims (the site's
    and the buildings') at ``time``."""
    up_i = 2 if UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z else 1
    mpu = UsdGeom.GetStageMetersPerUnit(stage) or 1.0
    parts = []
    tc = Usd.TimeCode(time)
    for prim in (c for h in holders(stage, root) for c in h.GetChildren()):
        if not prim.IsA(UsdGeom.PointInstancer):
            continue
        pi = UsdGeom.PointInstancer(prim)
        pos = np.asarray(pi.GetPositionsAttr().Get(tc), np.float64).reshape(-1, 3)
        m = matrix_to_numpy(pi.ComputeLocalToWorldTransform(tc))
        world = transform_points(pos, m)
        scales = np.asarray(pi.GetScalesAttr().Get(tc), np.float64).reshape(-1, 3)
        protos = pi.GetPrototypesRel().GetTargets()
        idx = np.asarray(pi.GetProtoIndicesAttr().Get(tc), np.int64)
        half = []
        for p in protos:
            ext = np.asarray(UsdGeom.Mesh(stage.GetPrimAtPath(p)).GetExtentAttr().Get(), np.float64)
            across = [i for i in range(3) if i != up_i]
            half.append(float(np.max(np.abs(ext[:, across]))))
        half = np.asarray(half)
        across = [i for i in range(3) if i != up_i][0]
        names = np.array([protos[i].name.rsplit("_", 1)[0] for i in idx])
        sub = prim.GetAttribute("ruin:vegetation:substrate").Get()
        birth = prim.GetAttribute("ruin:vegetation:birthYear").Get()
        parts.append(Plants(world, scales[:, up_i] * mpu, half[idx] * scales[:, across] * mpu, names,
                            np.asarray(list(sub) if sub else [""] * len(idx)),
                            np.asarray(birth if birth is not None else np.zeros(len(idx)), np.float64)))
    if not parts:
        z = np.zeros(0)
        return Plants(np.zeros((0, 3)), z, z, np.zeros(0, str), np.zeros(0, str), z)
    return Plants(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                    ("points", "height", "radius", "species", "substrate", "birth")))


def _world_tris(prim: Usd.Prim, time) -> np.ndarray:
    mesh = UsdGeom.Mesh(prim)
    tc = Usd.TimeCode(time)
    pts = np.asarray(mesh.GetPointsAttr().Get(tc) or [], np.float64).reshape(-1, 3)
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(tc) or [], np.int64)
    idx = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(tc) or [], np.int64)
    if not len(pts) or counts.sum() != len(idx):
        return np.zeros((0, 3, 3))
    m = matrix_to_numpy(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(tc))
    world = transform_points(pts, m)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    tris = [world[idx[[s, s + k, s + k + 1]]] for s, c in zip(starts, counts) for k in range(1, c - 1)]
    return np.asarray(tris).reshape(-1, 3, 3)


def heap_fragments(stage: Usd.Stage, end, moved_m: float = 0.2) -> list[Usd.Prim]:
    """Fragments that broke and lie at least ``moved_m`` from where they stood: the rubble."""
    mpu = UsdGeom.GetStageMetersPerUnit(stage) or 1.0
    out = []
    for prim in stage.Traverse():
        if not prim.IsA(UsdGeom.Mesh):
            continue
        by = prim.GetAttribute(tokens.FRAGMENT_BREAK_YEAR)
        if not by or not by.HasAuthoredValue() or by.Get() is None or by.Get() < 0:
            continue
        a = matrix_to_numpy(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode(0.0)))
        b = matrix_to_numpy(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode(end)))
        pts = np.asarray(UsdGeom.Mesh(prim).GetPointsAttr().Get() or [], np.float64).reshape(-1, 3)
        if not len(pts):
            continue
        if np.abs(transform_points(pts, a) - transform_points(pts, b)).max() * mpu > moved_m:
            out.append(prim)
    return out


def rubble_cover(stage: Usd.Stage, year_time, end, step_m: float = 0.25, heaps=None) -> tuple[float, float]:
    """(heap area m², covered fraction): the rubble as seen from the sky at ``end`` (a grid
    of drops every ``step_m`` whose first surface is a heap fragment), and the share of it
    within the footprint of a plant that has grown at ``year_time``."""
    from scipy.spatial import cKDTree
    from ruinkit_trees.sites import Obstacles, horizontal_frame

    up = np.eye(3)[2 if UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z else 1]
    mpu = UsdGeom.GetStageMetersPerUnit(stage) or 1.0
    heaps = heap_fragments(stage, end) if heaps is None else heaps
    if not heaps:
        return 0.0, 0.0
    heap_paths = {str(p.GetPath()) for p in heaps}
    tris, is_heap = [], []
    root = stage.GetDefaultPrim()
    for prim in _meshes(root):
        if UsdGeom.Imageable(prim).ComputeVisibility(Usd.TimeCode(end)) == UsdGeom.Tokens.invisible:
            continue
        t = _world_tris(prim, end)
        tris.append(t)
        is_heap.append(np.full(len(t), str(prim.GetPath()) in heap_paths))
    tris, is_heap = np.concatenate(tris), np.concatenate(is_heap)
    obs = Obstacles(tris, np.zeros(len(tris)), np.full(len(tris), np.inf))
    a, b = horizontal_frame(up)
    hp = tris[is_heap].reshape(-1, 3)
    # the site: rubble a simulation threw far off the rest of the scene is not counted
    site = tris[~is_heap].reshape(-1, 3)
    box_a = (site @ a).min(), (site @ a).max()
    box_b = (site @ b).min(), (site @ b).max()
    ua = np.clip(hp @ a, *box_a)
    ub = np.clip(hp @ b, *box_b)
    step = max(step_m / mpu, np.sqrt(max(np.ptp(ua) * np.ptp(ub), 0.0) / 4e6))  # at most ~4M drops
    ga, gb = np.meshgrid(np.arange(ua.min(), ua.max(), step), np.arange(ub.min(), ub.max(), step), indexing="ij")
    top = float((tris.reshape(-1, 3) @ up).max()) + 1.0
    origins = ga.reshape(-1, 1) * a + gb.reshape(-1, 1) * b + top * up
    hit, dist, tri = obs.first_hit(origins, -up, 1e6, 0.0)
    on_heap = hit & is_heap[np.maximum(tri, 0)]
    area = float(on_heap.sum()) * (step * mpu) ** 2
    if not on_heap.any():
        return 0.0, 0.0
    plants = plants_at(stage, year_time)
    grown = plants.height > 0
    if not grown.any():
        return area, 0.0
    p2 = np.stack([plants.points[grown] @ a, plants.points[grown] @ b], axis=1)
    q2 = np.stack([origins[on_heap] @ a, origins[on_heap] @ b], axis=1)
    tree = cKDTree(p2)
    r = plants.radius[grown] / mpu
    covered = np.zeros(len(q2), bool)
    for i, near in enumerate(tree.query_ball_point(q2, float(r.max()))):
        if near:
            d = np.linalg.norm(p2[near] - q2[i], axis=1)
            covered[i] = bool((d <= r[near]).any())
    return area, float(covered.mean())


def surface_under(stage: Usd.Stage, points: np.ndarray, time, reach_m: float = 0.3) -> tuple[list, np.ndarray]:
    """What each point stands on at ``time``: (prim path or None, face index or -1) of the
    first mesh face straight below it, within ``reach_m`` (the point lifted 5 cm first)."""
    from ruinkit_trees.sites import Obstacles

    up = np.eye(3)[2 if UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z else 1]
    mpu = UsdGeom.GetStageMetersPerUnit(stage) or 1.0
    root = stage.GetDefaultPrim()
    tris, owner, face, paths = [], [], [], []
    for prim in _meshes(root):
        if UsdGeom.Imageable(prim).ComputeVisibility(Usd.TimeCode(time)) == UsdGeom.Tokens.invisible:
            continue
        mesh = UsdGeom.Mesh(prim)
        counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(Usd.TimeCode(time)) or [], np.int64)
        t = _world_tris(prim, time)
        if not len(t):
            continue
        tris.append(t)
        owner.append(np.full(len(t), len(paths)))
        face.append(np.repeat(np.arange(len(counts)), np.maximum(counts - 2, 0)))
        paths.append(str(prim.GetPath()))
    if not tris:
        return [None] * len(points), np.full(len(points), -1)
    tris, owner, face = np.concatenate(tris), np.concatenate(owner), np.concatenate(face)
    obs = Obstacles(tris, np.zeros(len(tris)), np.full(len(tris), np.inf))
    hit, _, tri = obs.first_hit(np.asarray(points) + up * (0.05 / mpu), -up, (reach_m + 0.05) / mpu, 0.0)
    return ([paths[owner[t]] if h else None for h, t in zip(hit, tri)],
            np.where(hit, face[np.maximum(tri, 0)], -1))


def heap_cover(stage: Usd.Stage, time, step_m: float = 0.1) -> tuple[float, float]:
    """(area m², covered fraction) of collapse's rubble heaps (``<Building>/RuinRubble/Heaps``,
    their final footprints, union seen from the sky) under the footprint of a plant grown at
    ``time``; (0, 0) when the ruin has no heaps."""
    from ruinkit.scene import discover
    from ruinkit.timeline import Timeline
    from ruinkit_trees import heaps as H

    up = np.eye(3)[2 if UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z else 1]
    mpu = UsdGeom.GetStageMetersPerUnit(stage) or 1.0
    heaps = H.read(stage, [b.path for b in discover(stage).buildings], Timeline.from_stage(stage), up)
    if heaps is None:
        return 0.0, 0.0
    plants = plants_at(stage, time)
    grown = plants.height > 0
    return H.cover(heaps, plants.points[grown], plants.radius[grown] / mpu, up, mpu, step_m)
