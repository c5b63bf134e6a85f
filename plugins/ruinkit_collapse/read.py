"""Read the fractured stage into plain arrays, one :class:`BuildingTask` per building.

Everything here reads with Usd (no writes). Fragments are the prims with RuinFragmentAPI
under a building; their world pose comes from the composed transforms, their adjacency
from ``ruin:fragment:neighbors`` / ``contactAreas`` (a pair listed from either side counts
once; the larger area wins when the two sides disagree).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pxr import Usd, UsdGeom

from ruinkit import tokens
from ruinkit.arrays import matrix_to_numpy
from ruinkit.errors import RuinkitError
from ruinkit.params import nearest_authored


@dataclass
class FragmentInfo:
    """Per building, in the order of the task's arrays: what the authoring step needs.

    paths : list of fragment prim paths
    parent_inv : (n, 3, 3) float, world -> parent-space linear map (column vectors)
    centre_local : (n, 3) float, ``xformOp:translate:fracture``
    world : (n, 4, 4) float, fragment-to-world (row vectors, USD's convention)
    """

    paths: list
    parent_inv: np.ndarray
    centre_local: np.ndarray
    world: np.ndarray


def authored(prim: Usd.Prim, name: str):
    """The nearest authored value of ``name`` on the prim or its ancestors, else None."""
    return nearest_authored(prim, name)[0]


def up_vector(up_axis: str) -> np.ndarray:
    return np.array([0.0, 0.0, 1.0]) if up_axis == "Z" else np.array([0.0, 1.0, 0.0])


def fragments_of(stage: Usd.Stage, building_path: str) -> list[Usd.Prim]:
    prim = stage.GetPrimAtPath(building_path)
    if not prim:
        return []
    out = []
    it = iter(Usd.PrimRange(prim))
    for p in it:
        if p.HasAPI(tokens.FRAGMENT_API) and p.IsA(UsdGeom.Mesh):
            out.append(p)
            it.PruneChildren()  # fragments are never nested
    return out


def read_building(stage, building, xcache: UsdGeom.XformCache, up: np.ndarray, mpu: float):
    """Arrays of one building's fragments; None when it has none (not fractured)."""
    prims = fragments_of(stage, building.path)
    if not prims:
        return None
    parts = {p.path: (k, p.category) for k, p in enumerate(building.parts)}
    part_list = [(p.path, p.category) for p in building.parts]
    index = {str(p.GetPath()): i for i, p in enumerate(prims)}
    n = len(prims)
    shapes, centres, volume = [], np.zeros((n, 3)), np.zeros(n)
    part_of = np.zeros(n, np.int64)
    world = np.zeros((n, 4, 4))
    parent_inv = np.zeros((n, 3, 3))
    centre_local = np.zeros((n, 3))
    pairs: dict[tuple[int, int], float] = {}
    for i, prim in enumerate(prims):
        path = str(prim.GetPath())
        pts = np.asarray(UsdGeom.Mesh(prim).GetPointsAttr().Get() or [], float).reshape(-1, 3)
        if len(pts) < 4 or not np.isfinite(pts).all():
            raise RuinkitError(f"{path}: a fragment needs at least 4 finite points (has {len(pts)})")
        m = matrix_to_numpy(xcache.GetLocalToWorldTransform(prim))
        pm = matrix_to_numpy(xcache.GetParentToWorldTransform(prim))
        world[i] = m
        A = pm[:3, :3].T
        if abs(np.linalg.det(A)) < 1e-18:
            raise RuinkitError(f"{path}: its parent transform is singular")
        parent_inv[i] = np.linalg.inv(A)
        t = prim.GetAttribute("xformOp:translate:fracture")
        centre_local[i] = np.asarray(t.Get(), float) if t and t.HasAuthoredValue() else 0.0
        centres[i] = m[3, :3]
        shapes.append(pts @ m[:3, :3])
        vol = prim.GetAttribute(tokens.FRAGMENT_VOLUME).Get()
        scale3 = abs(np.linalg.det(m[:3, :3]))
        volume[i] = float(vol) * scale3 if vol and vol > 0 else _hull_volume(shapes[-1])
        src = prim.GetRelationship(tokens.FRAGMENT_SOURCE)
        targets = src.GetTargets() if src else []
        key = str(targets[0]) if targets else None
        if key not in parts:
            parts[key] = (len(part_list), "large")
            part_list.append((key or path, "large"))
        part_of[i] = parts[key][0]
        rel = prim.GetRelationship(tokens.FRAGMENT_NEIGHBORS)
        nbs = [str(t) for t in rel.GetTargets()] if rel else []
        ar = prim.GetAttribute(tokens.FRAGMENT_CONTACT_AREAS)
        areas = list(ar.Get() or []) if ar else []
        if len(areas) != len(nbs):
            raise RuinkitError(f"{path}: {len(nbs)} neighbours but {len(areas)} contact areas")
        area_scale = scale3 ** (2.0 / 3.0) * mpu * mpu
        for nb, a in zip(nbs, areas):
            j = index.get(nb)
            if j is None or j == i or not np.isfinite(a) or a <= 0:
                continue  # a neighbour outside this building, or a degenerate contact
            key2 = (min(i, j), max(i, j))
            pairs[key2] = max(pairs.get(key2, 0.0), float(a) * area_scale)
    keys = sorted(pairs)
    edges = np.array(keys, np.int64).reshape(-1, 2)
    areas = np.array([pairs[k] for k in keys], float)
    info = FragmentInfo([str(p.GetPath()) for p in prims], parent_inv, centre_local, world)
    return info, dict(shapes=shapes, centres=centres, volume=volume, part=part_of, parts=part_list,
                      edges=edges, areas=areas, prims=prims)


def _hull_volume(verts: np.ndarray) -> float:
    from scipy.spatial import ConvexHull, QhullError

    try:
        return float(ConvexHull(verts).volume)
    except (QhullError, ValueError):
        return 0.0


def solid_shape(verts: np.ndarray, min_thickness: float) -> np.ndarray:
    """Vertices whose convex hull has volume: flat fragments, needles and specks are padded to
    ``min_thickness`` along each thin principal axis (MuJoCo cannot take a hull of coplanar
    points, and a hull of no volume has no mass)."""
    v = np.asarray(verts, float)
    centred = v - v.mean(0)
    _, s, vt = np.linalg.svd(centred, full_matrices=False)
    axes = vt if len(vt) == 3 else np.eye(3)
    for axis in axes:  # needles and specks need padding along more than one axis
        thick = float(np.ptp(centred @ axis))
        if thick < min_thickness:
            pad = (min_thickness - thick) / 2
            v = np.concatenate([v + axis * pad, v - axis * pad])
            centred = v - v.mean(0)
    return v


def anchor_zones(stage: Usd.Stage, bcache: UsdGeom.BBoxCache, up: np.ndarray):
    """Every RuinAnchorAPI prim: (path, shape, lo, hi, tolerance (scene units), targets)."""
    zones = []
    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    for prim in stage.Traverse():
        if not prim.HasAPI(tokens.ANCHOR_API):
            continue
        shape = str(prim.GetAttribute("ruin:anchor:shape").Get() or "box")
        tol = float(prim.GetAttribute("ruin:anchor:tolerance").Get() or 0.0) / mpu
        rel = prim.GetRelationship("ruin:anchor:targets")
        targets = [str(t) for t in rel.GetTargets()] if rel else []
        if shape == "plane":
            m = matrix_to_numpy(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default())) \
                if prim.IsA(UsdGeom.Xformable) else np.eye(4)
            h = float(m[3, :3] @ up)
            zones.append((str(prim.GetPath()), "plane", h, None, tol, targets))
        else:
            r = bcache.ComputeWorldBound(prim).ComputeAlignedRange()
            if r.IsEmpty():
                raise RuinkitError(f"{prim.GetPath()}: RuinAnchorAPI box has no extent (give it geometry or use shape plane)")
            zones.append((str(prim.GetPath()), "box", np.array(r.GetMin()), np.array(r.GetMax()), tol, targets))
    return zones


def anchored_mask(building_path, lo, hi, up, zones, ground_h, tol_default, authored_flags):
    """(n,) bool anchored fragments of one building; see docs/collapse.md "Anchors".

    lo, hi : (n, 3) float world bounds of the fragments.
    """
    mine = [z for z in zones if building_path in z[5]]
    untargeted = [z for z in zones if not z[5]]
    hits = []
    for z in mine + untargeted:
        _, shape, a, b, tol, _ = z
        if shape == "plane":
            inside = (lo @ up) <= a + tol
        else:
            inside = ((hi >= a - tol) & (lo <= b + tol)).all(axis=1)
        if z in untargeted and not inside.any():
            continue  # an untargeted zone applies to the buildings it touches
        hits.append(inside)
    if mine and not any(h.any() for h in hits):
        raise RuinkitError(f"{building_path}: no fragment lies in the RuinAnchorAPI zone(s) that target it "
                           f"({', '.join(z[0] for z in mine)})")
    if hits:
        return np.any(hits, axis=0)
    return ((lo @ up) <= ground_h + tol_default) | authored_flags
