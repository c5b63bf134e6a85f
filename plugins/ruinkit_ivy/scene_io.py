"""Reading what ivy needs from the composed stage besides the standing geometry (which the
core's :mod:`ruinkit.standing` reads once for every processor): the light and the user's
roots. The only module of the plugin that reads USD."""

from __future__ import annotations

import numpy as np
from pxr import Usd, UsdGeom, UsdLux

from ruinkit import tokens
from ruinkit.arrays import matrix_to_numpy

def default_prim(stage: Usd.Stage) -> Usd.Prim:
    """The default prim, else the first root prim (sorted by name)."""
    prim = stage.GetDefaultPrim()
    if prim and prim.IsValid():
        return prim
    roots = sorted(stage.GetPseudoRoot().GetChildren(), key=lambda p: p.GetName())
    return roots[0] if roots else None


def light_direction(stage: Usd.Stage, up: np.ndarray) -> tuple[np.ndarray, str]:
    """Unit vector towards the light: the strongest DistantLight (it shines along its -Z),
    else the sky (``up``). Returns (direction, where it came from)."""
    best, best_key = None, None
    cache = UsdGeom.XformCache(Usd.TimeCode.Default())
    lights: dict = {}  # type name -> is a DistantLight (asked once per name, not per prim)
    for prim in stage.Traverse():
        name = prim.GetTypeName()
        if name not in lights:
            lights[name] = prim.IsA(UsdLux.DistantLight)
        if not lights[name]:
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
        if tokens.IVY_API not in prim.GetAppliedSchemas():  # first: the cheap test, on every prim
            continue
        path = str(prim.GetPath())
        if any(path == s or path.startswith(s + "/") for s in skip_prefixes):
            continue
        if prim.IsA(UsdGeom.Xformable):
            m = matrix_to_numpy(cache.GetLocalToWorldTransform(prim))
        else:
            parent = prim.GetParent()
            m = matrix_to_numpy(cache.GetLocalToWorldTransform(parent)) if parent else np.eye(4)
        out.append((prim, m[3, :3].copy()))
    out.sort(key=lambda item: str(item[0].GetPath()))
    return out
