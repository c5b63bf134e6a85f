"""Measuring grown ivy on a composed ruin: how high it climbs on each building, how much of
it is alive. Reads only what the ivy layer wrote (and the buildings), so tests, benchmarks
and users measure the same thing on any ruin."""

from __future__ import annotations

import numpy as np
from pxr import Usd, UsdGeom

from ruinkit.arrays import matrix_to_numpy


def _plants(stage: Usd.Stage):
    for prim in stage.Traverse():
        if prim.GetName() == "Stems" and prim.IsA(UsdGeom.BasisCurves):
            yield prim.GetParent(), UsdGeom.BasisCurves(prim)


def _world(prim: Usd.Prim, time) -> np.ndarray:
    return matrix_to_numpy(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(time))


def stems_at(curves: UsdGeom.BasisCurves, time) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """World points (n, 3), widths (n,), dieback years (n,; -1 never) and curve counts."""
    tc = Usd.TimeCode(time)
    pts = np.asarray(curves.GetPointsAttr().Get(tc) or [], np.float64).reshape(-1, 3)
    m = _world(curves.GetPrim(), tc)
    pts = pts @ m[:3, :3] + m[3, :3]
    w = np.asarray(curves.GetWidthsAttr().Get(tc) or [], np.float64)
    die = curves.GetPrim().GetAttribute("primvars:ruin:ivy:diebackYear")
    d = np.asarray(die.Get() if die and die.HasAuthoredValue() else np.full(len(pts), -1.0), np.float64)
    counts = np.asarray(curves.GetCurveVertexCountsAttr().Get(tc) or [], np.int64)
    return pts, w, d, counts


def living_length(stage: Usd.Stage, time) -> float:
    """Stem length (stage units) that is grown and not dying back at ``time`` (a time code):
    segments whose two ends have a width and no dieback year at or before ``time``'s year."""
    year_of = _year_of(stage)
    total = 0.0
    for _, curves in _plants(stage):
        pts, w, die, counts = stems_at(curves, time)
        if not len(pts):
            continue
        alive = (w > 0) & ((die < 0) | (die > year_of(time)))
        seg_ok = alive[:-1] & alive[1:]
        ends = np.cumsum(counts)[:-1] - 1  # no segment from one curve's end to the next start
        seg_ok[ends] = False
        total += float(np.linalg.norm(np.diff(pts, axis=0), axis=1)[seg_ok].sum())
    return total


def _year_of(stage: Usd.Stage):
    from ruinkit.timeline import Timeline

    return Timeline.from_stage(stage).year


def wall_heights(stage: Usd.Stage, building: str, up: np.ndarray) -> tuple[float, float]:
    """(base, top) of a building along ``up`` at time 0: its lowest point and the highest
    point of its vertical faces (the top of its walls and gables)."""
    root = stage.GetPrimAtPath(building)
    lo, top = np.inf, -np.inf
    t0 = Usd.TimeCode(stage.GetStartTimeCode())
    for prim in Usd.PrimRange(root, Usd.TraverseInstanceProxies()):
        if not prim.IsA(UsdGeom.Mesh):
            continue
        mesh = UsdGeom.Mesh(prim)
        pts = np.asarray(mesh.GetPointsAttr().Get(t0) or [], np.float64).reshape(-1, 3)
        if not len(pts):
            continue
        m = _world(prim, t0)
        pts = pts @ m[:3, :3] + m[3, :3]
        counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(t0) or [], np.int64)
        idx = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(t0) or [], np.int64)
        h = pts @ up
        lo = min(lo, float(h.min()))
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        ok = counts >= 3
        a, b, c = pts[idx[starts[ok]]], pts[idx[starts[ok] + 1]], pts[idx[starts[ok] + 2]]
        n = np.cross(b - a, c - a)
        ln = np.linalg.norm(n, axis=1)
        vertical = (ln > 0) & (np.abs(n @ up) < 0.3 * np.maximum(ln, 1e-30))
        if vertical.any():
            faces = np.nonzero(ok)[0][vertical]
            for f in faces:
                top = max(top, float(h[idx[starts[f]: starts[f] + counts[f]]].max()))
    return lo, top


def reach_by_building(stage: Usd.Stage, time, up: np.ndarray) -> dict[str, dict]:
    """For every building with automatic ivy (``ruin:ivy:building``): its wall height, the
    highest living stem point at ``time`` above its base, their ratio and the plant count."""
    year_of = _year_of(stage)
    out: dict[str, dict] = {}
    by_name = None
    for plant, curves in _plants(stage):
        attr = plant.GetAttribute("ruin:ivy:building")
        if attr and attr.HasAuthoredValue():
            b = str(attr.Get())
        else:  # ivy written before ruin:ivy:building: automatic plants are named <Building>_NN
            if by_name is None:
                from ruinkit.scene import discover
                by_name = {p.rsplit("/", 1)[-1]: p for p in (bd.path for bd in discover(stage).buildings)}
            b = by_name.get(plant.GetName().rsplit("_", 1)[0])
            if b is None:
                continue
        if b not in out:
            base, top = wall_heights(stage, b, up)
            out[b] = {"base": base, "wall": top - base, "reach": 0.0, "plants": 0}
        pts, w, die, _ = stems_at(curves, time)
        out[b]["plants"] += 1
        alive = (w > 0) & ((die < 0) | (die > year_of(time)))
        if alive.any():
            out[b]["reach"] = max(out[b]["reach"], float((pts[alive] @ up).max()) - out[b]["base"])
    for v in out.values():
        v["ratio"] = v["reach"] / v["wall"] if v["wall"] > 0 else 0.0
    return out
