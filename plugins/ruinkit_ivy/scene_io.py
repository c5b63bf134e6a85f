"""Reading what ivy needs from the composed stage: triangles with break years, the light,
the user's roots. The only module of the plugin that reads USD."""

from __future__ import annotations

import numpy as np
from pxr import Usd, UsdGeom, UsdLux, UsdShade

from ruinkit import tokens
from ruinkit.arrays import matrix_to_numpy
from ruinkit_ivy.geometry import Geometry

FRACTURE_TRANSLATE = "xformOp:translate:fracture"


def default_prim(stage: Usd.Stage) -> Usd.Prim:
    """The default prim, else the first root prim (sorted by name)."""
    prim = stage.GetDefaultPrim()
    if prim and prim.IsValid():
        return prim
    roots = sorted(stage.GetPseudoRoot().GetChildren(), key=lambda p: p.GetName())
    return roots[0] if roots else None


def _first_value(attr):
    if not attr or not attr.HasAuthoredValue():
        return None
    return attr.Get(Usd.TimeCode.EarliestTime())


def _fan(counts: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """Triangles of every face as a fan from its first corner, vectorised. Returns (t, 3).

    Exact for convex faces (triangles, quads, the Voronoi cells of fracture); a concave
    face gets a triangle or two outside it, which ivy then treats as wall.
    """
    counts = counts.astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]) if len(counts) else np.zeros(0, np.int64)
    n_tri = np.maximum(counts - 2, 0)
    face = np.repeat(np.arange(len(counts)), n_tri)
    first = np.concatenate([[0], np.cumsum(n_tri)[:-1]]) if len(n_tri) else np.zeros(0, np.int64)
    k = np.arange(len(face)) - first[face] + 1
    s0 = starts[face]
    return np.stack([indices[s0], indices[s0 + k], indices[s0 + k + 1]], axis=1)


def _skip(prim: Usd.Prim) -> bool:
    """Guides, proxies and prims made invisible (the attributes read only where authored)."""
    purpose = prim.GetAttribute("purpose")
    if purpose.HasAuthoredValue() and purpose.Get() in (UsdGeom.Tokens.guide, UsdGeom.Tokens.proxy):
        return True
    vis = prim.GetAttribute("visibility")
    return vis.HasAuthoredValue() and vis.Get() == UsdGeom.Tokens.invisible


def collect_geometry(stage: Usd.Stage, skip_prefixes=()) -> Geometry:
    """Every visible mesh as world triangles; fragments at their rest transform (their
    parent's transform and ``xformOp:translate:fracture``, no collapse motion) with
    ``ruin:fragment:breakYear``. Deactivated prims are not on the stage and not read."""
    cache = UsdGeom.XformCache(Usd.TimeCode.Default())
    blocks = []
    it = iter(Usd.PrimRange(stage.GetPseudoRoot(), Usd.TraverseInstanceProxies()))
    next(it)
    for prim in it:
        path = str(prim.GetPath())
        if any(path == s or path.startswith(s + "/") for s in skip_prefixes) or _skip(prim) \
                or prim.IsA(UsdGeom.PointInstancer):  # its prototypes are not where it draws them
            it.PruneChildren()
            continue
        if not prim.IsA(UsdGeom.Mesh):
            if prim.IsA(UsdShade.Material):  # shaders below: nothing to stand on
                it.PruneChildren()
            continue
        it.PruneChildren()  # a mesh's children are GeomSubsets (gprims do not nest)
        mesh = UsdGeom.Mesh(prim)
        points = np.asarray(mesh.GetPointsAttr().Get() or [], np.float64).reshape(-1, 3)
        counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get() or [], np.int64)
        indices = np.asarray(mesh.GetFaceVertexIndicesAttr().Get() or [], np.int64)
        if not len(points) or not len(counts) or counts.sum() != len(indices) or (
                len(indices) and (indices.min() < 0 or indices.max() >= len(points))):
            continue
        break_year = None
        translate = prim.GetAttribute(FRACTURE_TRANSLATE)
        if translate and translate.HasAuthoredValue():
            parent = matrix_to_numpy(cache.GetLocalToWorldTransform(prim.GetParent()))
            offset = np.asarray(_first_value(translate), np.float64)
            world = points + offset
            world = world @ parent[:3, :3] + parent[3, :3]
            year = _first_value(prim.GetAttribute(tokens.FRAGMENT_BREAK_YEAR))
            break_year = None if year is None else float(year)
        else:
            m = matrix_to_numpy(cache.GetLocalToWorldTransform(prim))
            world = points @ m[:3, :3] + m[3, :3]
            year = _first_value(prim.GetAttribute(tokens.FRAGMENT_BREAK_YEAR))
            break_year = None if year is None else float(year)
        tris = _fan(counts, indices)
        blocks.append((path, world[tris], break_year))
    return Geometry.from_blocks(blocks)


def light_direction(stage: Usd.Stage, up: np.ndarray) -> tuple[np.ndarray, str]:
    """Unit vector towards the light: the strongest DistantLight (it shines along its -Z),
    else the sky (``up``). Returns (direction, where it came from)."""
    best, best_key = None, None
    cache = UsdGeom.XformCache(Usd.TimeCode.Default())
    for prim in stage.Traverse():
        if not prim.IsA(UsdLux.DistantLight):
            continue
        intensity = UsdLux.DistantLight(prim).GetIntensityAttr().Get()
        key = (-(float(intensity) if intensity is not None else 1.0), str(prim.GetPath()))
        if best_key is None or key < best_key:
            best, best_key = prim, key
    if best is None:
        return np.asarray(up, float), "sky"
    m = matrix_to_numpy(cache.GetLocalToWorldTransform(best))
    d = m[2, :3]
    n = np.linalg.norm(d)
    if n == 0:
        return np.asarray(up, float), "sky"
    return d / n, str(best.GetPath())


def user_roots(stage: Usd.Stage, skip_prefixes=()) -> list[tuple[Usd.Prim, np.ndarray]]:
    """Prims with RuinIvyAPI that the user authored (not our own plants), with their world
    origin, sorted by path."""
    cache = UsdGeom.XformCache(Usd.TimeCode.Default())
    out = []
    for prim in stage.Traverse():
        path = str(prim.GetPath())
        if any(path == s or path.startswith(s + "/") for s in skip_prefixes):
            continue
        if tokens.IVY_API not in prim.GetAppliedSchemas():
            continue
        if prim.IsA(UsdGeom.Xformable):
            m = matrix_to_numpy(cache.GetLocalToWorldTransform(prim))
        else:
            parent = prim.GetParent()
            m = matrix_to_numpy(cache.GetLocalToWorldTransform(parent)) if parent else np.eye(4)
        out.append((prim, m[3, :3].copy()))
    out.sort(key=lambda item: str(item[0].GetPath()))
    return out
