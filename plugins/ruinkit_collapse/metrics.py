"""How a ruin reads, in numbers: the must-shows of docs/collapse.md "Measuring a ruin".

:func:`measure` opens nothing and writes nothing: it reads a composed ruin stage (the base
scene with the fracture and collapse layers) and returns plain dicts, which
``benchmarks/bench_collapse.py`` prints and the tests assert on. Per building:

- ``roofMoved``: share of the roof fragments' volume (fragments of a part are slabs of one
  thickness, so volume share is area share) whose centroid moved more than ``moved`` (0.3 m)
  by ``year``;
- ``topFloorMoved``: the same for the highest floor part(s) (within 0.3 m of the highest);
  None for a building without a floor or whose highest floor lies within 1 m of its base (a
  one-storey house: its slab lies on the ground, a foundation that cannot fall);
- ``outlineStd``: per facade (wall parts that share a horizontal normal and lie within 0.5 m
  of one plane), the standard deviation of the highest standing point per 0.5 m bin along the
  facade (a bin where nothing stands counts at the facade's base); the largest over the
  facades is reported. A fragment stands when it moved less than 5 cm;
- ``stuck``: fragments with a ``breakYear`` at or before ``year`` whose every vertex ends
  within 5 cm of its intact place;
- ``inOther``: fragments whose final centroid lies more than 5 cm inside the convex hull of
  another building's intact fragments;
- ``underGround``: fragments that moved (more than 5 cm) and whose lowest final vertex lies
  more than 2 cm under the ground surface right below it; ``embedded``: fragments that never
  moved and lie so, as the scene was built (the Kenney kit sinks its buildings' feet 0.4 m
  into its ground tiles): the asset's, not the ruin's doing;
- ``far``: fragments that end more than ``far`` (10 m) outside their building's intact
  footprint (horizontal bounding box).

Per sampled year (every whole year): ``airborne``, the share of all fragments that are in the
middle of a fall (a run of moving samples; rubble can fall again later) that began at least
``window`` years before, more than 2 cm from where that fall ends: in the air, neither
resting nor settled within the fall window.
The window defaults to the collapse layer's ``fallYears x maxFallSeconds`` (the longest
fall), 0 for ruins that played falls at real speed before ``fallYears`` existed.
"""

from __future__ import annotations

import numpy as np
from pxr import Usd, UsdGeom

from ruinkit import tokens
from ruinkit.arrays import matrix_to_numpy
from ruinkit.scene import part_role
from ruinkit.timeline import Timeline

TRANSFORM = "xformOp:transform:collapse"  # its row 3 is the centroid's move, in parent space


def _up(stage):
    return np.array([0.0, 0.0, 1.0]) if UsdGeom.GetStageUpAxis(stage) == "Z" else np.array([0.0, 1.0, 0.0])


def _fragments(stage, building_path):
    prim = stage.GetPrimAtPath(building_path)
    out = []
    if not prim:
        return out
    it = iter(Usd.PrimRange(prim))
    for p in it:
        if p.HasAPI(tokens.FRAGMENT_API) and p.IsA(UsdGeom.Mesh):
            out.append(p)
            it.PruneChildren()
    return out


def _ground_heights(stage, ground_paths, xy_points, up):
    """Height of the highest ground surface above/below each point (nan where no ground)."""
    import trimesh

    tris = []
    for path in ground_paths:
        root = stage.GetPrimAtPath(path)
        if not root:
            continue
        for p in Usd.PrimRange(root):
            if not p.IsA(UsdGeom.Mesh):
                continue
            m = UsdGeom.Mesh(p)
            pts = np.asarray(m.GetPointsAttr().Get() or [], float).reshape(-1, 3)
            counts = np.asarray(m.GetFaceVertexCountsAttr().Get() or [], int)
            idx = np.asarray(m.GetFaceVertexIndicesAttr().Get() or [], int)
            if not len(pts) or not len(counts):
                continue
            w = matrix_to_numpy(UsdGeom.Xformable(p).ComputeLocalToWorldTransform(Usd.TimeCode.Default()))
            wp = pts @ w[:3, :3] + w[3, :3]
            start = 0
            for c in counts:
                f = idx[start:start + c]
                start += c
                for k in range(1, c - 1):
                    tris.append(wp[[f[0], f[k], f[k + 1]]])
    h = np.full(len(xy_points), np.nan)
    if not tris or not len(xy_points):
        return h
    tm = trimesh.Trimesh(vertices=np.concatenate(tris), faces=np.arange(3 * len(tris)).reshape(-1, 3), process=False)
    top = float(np.max(tm.vertices @ up)) + 100.0
    origins = xy_points - np.outer(xy_points @ up, up) + top * up
    locs, ray, _ = tm.ray.intersects_location(origins, np.repeat(-up[None], len(origins), 0), multiple_hits=True)
    if len(ray):
        hh = locs @ up
        np.fmax.at(h, ray, hh)
    return h


def _facades(parts, frag_part, verts_intact, up):
    """Group wall parts into facades: (list of arrays of part indices, axis per facade)."""
    info = []
    for k in parts:
        pts = np.concatenate([verts_intact[i] for i in np.nonzero(frag_part == k)[0]])
        flat = pts - np.outer(pts @ up, up)
        c = flat - flat.mean(0)
        w, v = np.linalg.eigh(c.T @ c)
        axis = v[:, 2]
        normal = np.cross(up, axis)
        info.append((k, normal, float(flat.mean(0) @ normal), axis))
    groups = []
    for k, n, off, axis in info:
        for g in groups:
            if abs(n @ g["n"]) > 0.95 and abs(off * np.sign(n @ g["n"]) - g["off"]) < 0.5:
                g["parts"].append(k)
                break
        else:
            groups.append({"n": n, "off": off, "axis": axis, "parts": [k]})
    return groups


def measure(stage: Usd.Stage, year: float | None = None, *, moved: float = 0.3, window: float | None = None,
            far: float = 10.0, onset_before: float = 25.0) -> dict:
    """Metrics of a composed ruin stage at ``year`` (default: the last). See the module docstring.

    ``window``: the fall window in years (default: the collapse layer's ``fallYears``
    parameter, 0 when it has none). Lengths are in metres.
    """
    tl = Timeline.from_stage(stage)
    year = tl.years if year is None else float(year)
    mpu = UsdGeom.GetStageMetersPerUnit(stage) or 1.0
    up = _up(stage)
    layer = None
    for lay in stage.GetLayerStack():
        if "ruinkitCollapse" in lay.customLayerData:
            layer = lay
            break
    if layer is None:
        raise ValueError("not a collapsed ruin: no layer with ruinkitCollapse data")
    info = dict(layer.customLayerData["ruinkitCollapse"])
    if window is None:
        params = dict(dict(layer.customLayerData.get("ruinkit", {})).get("parameters", {}) or {})
        if "fallYears" in params:  # the longest fall spans fallYears x maxFallSeconds
            fy = float(params["fallYears"])
            window = (fy if fy > 0 else tl.years_per_second) * float(params.get("maxFallSeconds", 4.0))
        else:  # falls at real speed, before fallYears existed
            window = 0.0
    buildings = {k: dict(v) for k, v in dict(info["buildings"]).items()}
    tc = tl.timecode(year)
    cache_t = UsdGeom.XformCache(tc)
    cache_0 = UsdGeom.XformCache(Usd.TimeCode.EarliestTime())
    data = {}
    for bpath in sorted(buildings):
        frags = _fragments(stage, bpath)
        n = len(frags)
        verts0, verts1, cent0, cent1, vol = [], [], np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n)
        roles, parts, by = [], [], np.full(n, -1.0)
        tr_attrs, parent = [], []
        for i, p in enumerate(frags):
            pts = np.asarray(UsdGeom.Mesh(p).GetPointsAttr().Get(), float)
            m0 = matrix_to_numpy(cache_0.GetLocalToWorldTransform(p))
            m1 = matrix_to_numpy(cache_t.GetLocalToWorldTransform(p))
            verts0.append(pts @ m0[:3, :3] + m0[3, :3])
            verts1.append(pts @ m1[:3, :3] + m1[3, :3])
            cent0[i], cent1[i] = m0[3, :3], m1[3, :3]
            v = p.GetAttribute(tokens.FRAGMENT_VOLUME).Get()
            vol[i] = float(v) if v else 1.0
            src = p.GetRelationship(tokens.FRAGMENT_SOURCE).GetTargets()
            sp = stage.GetPrimAtPath(src[0]) if src else p
            parts.append(str(sp.GetPath()))
            roles.append(part_role(sp, bpath) if sp else "part")
            b = p.GetAttribute(tokens.FRAGMENT_BREAK_YEAR)
            by[i] = float(b.Get()) if b and b.HasAuthoredValue() else -1.0
            tr_attrs.append(p.GetAttribute(TRANSFORM))
            parent.append(matrix_to_numpy(cache_0.GetParentToWorldTransform(p))[:3, :3])
        data[bpath] = dict(frags=frags, verts0=verts0, verts1=verts1, cent0=cent0, cent1=cent1, vol=vol,
                           roles=np.array(roles), parts=parts, by=by, tr=tr_attrs, parent=parent)
    # intact hulls of every building (for "inside another building")
    from scipy.spatial import ConvexHull

    hulls = {}
    for bpath, d in data.items():
        if not d["verts0"]:
            continue
        allv = np.concatenate(d["verts0"])
        try:
            h = ConvexHull(allv)
            hulls[bpath] = h.equations  # (f, 4): n.x + c <= 0 inside
        except Exception:
            pass
    scene_ground = _ground_paths(stage)
    out = {"year": year, "window": window, "buildings": {}, "airborne": {}}
    eps_in = 0.05 / mpu
    total = sum(len(d["frags"]) for d in data.values())
    # per building
    for bpath, d in data.items():
        n = len(d["frags"])
        if not n:
            continue
        disp = np.linalg.norm(d["cent1"] - d["cent0"], axis=1) * mpu
        vmax = np.array([np.linalg.norm(a - b, axis=1).max() for a, b in zip(d["verts1"], d["verts0"])]) * mpu
        moved_m = disp > moved
        roles = d["roles"]
        rec = {"onset": float(buildings[bpath]["onset"]), "fragments": n}
        roof = roles == "roof"
        rec["roofMoved"] = float(d["vol"][roof & moved_m].sum() / d["vol"][roof].sum()) if roof.any() else None
        base = min(float((v @ up).min()) for v in d["verts0"])  # the building's lowest point
        floor = roles == "floor"
        if floor.any():
            part_h = {}
            for i in np.nonzero(floor)[0]:
                part_h.setdefault(d["parts"][i], []).append(d["cent0"][i] @ up)
            hmax = max(np.mean(v) for v in part_h.values())
            if hmax - base < 1.0 / mpu:  # one storey: its only floor lies on the ground and cannot fall
                rec["topFloorMoved"] = None
            else:
                top = np.array([floor[i] and np.mean(part_h[d["parts"][i]]) >= hmax - 0.3 / mpu for i in range(n)])
                rec["topFloorMoved"] = float(d["vol"][top & moved_m].sum() / d["vol"][top].sum())
        else:
            rec["topFloorMoved"] = None
        wall = roles == "wall"
        stds = []
        if wall.any():
            pidx = {p: k for k, p in enumerate(sorted(set(d["parts"])))}
            fpart = np.array([pidx[p] for p in d["parts"]])
            wall_parts = sorted({fpart[i] for i in np.nonzero(wall)[0]})
            standing = vmax < 0.05
            for g in _facades(wall_parts, fpart, d["verts0"], up):
                sel = np.nonzero(np.isin(fpart, g["parts"]))[0]
                ax = g["axis"]
                lo = min(float((d["verts0"][i] @ ax).min()) for i in sel)
                hi = max(float((d["verts0"][i] @ ax).max()) for i in sel)
                nb = max(1, int(np.ceil((hi - lo) * mpu / 0.5)))
                heights = np.full(nb, base)
                for i in sel:
                    if not standing[i]:
                        continue
                    a = d["verts0"][i] @ ax
                    b0 = int(np.clip((a.min() - lo) * mpu / 0.5, 0, nb - 1))
                    b1 = int(np.clip((a.max() - lo) * mpu / 0.5, 0, nb - 1))
                    heights[b0:b1 + 1] = np.maximum(heights[b0:b1 + 1], float((d["verts0"][i] @ up).max()))
                stds.append(float(np.std(heights) * mpu))
        rec["outlineStd"] = max(stds) if stds else None
        rec["facades"] = len(stds)
        broke = (d["by"] >= 0) & (d["by"] <= year)
        rec["broke"] = int(broke.sum())
        rec["stuck"] = int((broke & (vmax < 0.05)).sum())
        rec["stuckShare"] = float(rec["stuck"] / max(rec["broke"], 1))
        rec["movedShare"] = float(d["vol"][moved_m].sum() / d["vol"].sum())
        # inside another building's intact hull
        inside = 0
        for other, eq in hulls.items():
            if other == bpath:
                continue
            s = d["cent1"] @ eq[:, :3].T + eq[:, 3]
            inside += int(((s.max(axis=1) < -eps_in) & broke).sum())
        rec["inOther"] = inside
        low_pts = np.array([v[np.argmin(v @ up)] for v in d["verts1"]])
        gh = _ground_heights(stage, scene_ground, low_pts, up)
        depth = (gh - low_pts @ up) * mpu
        under = np.nan_to_num(depth, nan=-np.inf) > 0.02
        rec["underGround"] = int((under & (vmax >= 0.05)).sum())
        rec["embedded"] = int((under & (vmax < 0.05)).sum())
        moved_depth = depth[vmax >= 0.05]
        rec["deepest"] = float(np.nanmax(moved_depth)) if np.isfinite(moved_depth).any() else None
        allv = np.concatenate(d["verts0"])
        flatv = allv - np.outer(allv @ up, up)
        lo, hi = flatv.min(0), flatv.max(0)
        c1 = d["cent1"] - np.outer(d["cent1"] @ up, up)
        outside = np.linalg.norm(c1 - np.clip(c1, lo, hi), axis=1) * mpu
        rec["far"] = int((outside > far).sum())
        rec["farthest"] = float(outside.max())
        out["buildings"][bpath] = rec
    # airborne share per whole year
    counts = {y: 0 for y in range(0, int(np.floor(tl.years)) + 1)}
    win_tc = tl.timecode(window) if window > 0 else 0.0
    for bpath, d in data.items():
        for i in np.nonzero(d["by"] >= 0)[0]:
            a = d["tr"][i]
            if not a or not a.HasAuthoredValue():
                continue
            times = np.asarray(a.GetTimeSamples(), float)
            if len(times) < 2:
                continue
            vals = np.array([a.Get(t)[3] for t in times], float)[:, :3] @ d["parent"][i] * mpu
            # falls: runs of samples that move; between them the fragment lies still
            still = np.linalg.norm(np.diff(vals, axis=0), axis=1) < 1e-6
            start = 0
            for k in range(len(still) + 1):
                if k == len(still) or still[k]:
                    if k > start:  # a fall from times[start] to times[k]
                        t0, t1, end = times[start], times[k], vals[k]
                        for y in counts:
                            t = tl.timecode(float(y))
                            if t0 + win_tc <= t < t1:  # still falling after the fall window
                                if np.linalg.norm(np.asarray(a.Get(t)[3], float)[:3] @ d["parent"][i] * mpu
                                                  - end) > 0.02:
                                    counts[y] += 1
                    start = k + 1
    out["airborne"] = {y: float(c / max(total, 1)) for y, c in counts.items()}
    out["airborneMax"] = max(out["airborne"].values()) if out["airborne"] else 0.0
    return out


def _ground_paths(stage):
    from ruinkit.scene import discover

    return discover(stage).ground


def summary(m: dict) -> dict:
    """The issue's must-shows from :func:`measure` (buildings with onset before ``onset_before``)."""
    early = {k: v for k, v in m["buildings"].items() if v["onset"] < 25.0}
    roofs = [v["roofMoved"] for v in early.values() if v["roofMoved"] is not None]
    floors = [v["topFloorMoved"] for v in early.values() if v["topFloorMoved"] is not None]
    outlines = [v["outlineStd"] for v in early.values() if v["outlineStd"] is not None]
    broke = sum(v["broke"] for v in m["buildings"].values())
    stuck = sum(v["stuck"] for v in m["buildings"].values())
    return {
        "early": len(early),
        "roofHalfGone": f"{sum(r >= 0.5 for r in roofs)}/{len(roofs)}",
        "topFloor30": f"{sum(r >= 0.3 for r in floors)}/{len(floors)}",
        "outline05": f"{sum(r >= 0.5 for r in outlines)}/{len(outlines)}",
        "stuckShare": stuck / max(broke, 1),
        "airborneMax": m["airborneMax"],
        "inOther": sum(v["inOther"] for v in m["buildings"].values()),
        "underGround": sum(v["underGround"] for v in m["buildings"].values()),
        "embedded": sum(v["embedded"] for v in m["buildings"].values()),
        "far": sum(v["far"] for v in m["buildings"].values()),
    }


__all__ = ["measure", "summary"]
