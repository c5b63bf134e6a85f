"""The trees processor: trees grow about their base, and new vegetation takes the ground and
the rubble back as PointInstancers. See docs/trees.md."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, Vt

from ruinkit import Param, Processor, tokens
from ruinkit.arrays import transform_points, world_matrix
from ruinkit.errors import RuinkitError
from ruinkit.scene import visible_meshes
from ruinkit.params import nearest_authored
from ruinkit_trees import growth as G
from ruinkit_trees.prototypes import BUILDERS

PIVOT_OP = "xformOp:translate:treesPivot"
SCALE_OP = "xformOp:scale:trees"
RATE_ATTR = "ruin:growth:rate"
MAX_ATTR = "ruin:growth:maxScale"
SPECIES_ATTR = "ruin:growth:species"
SETTLE_YEARS = 2.0  # a fallen fragment is taken as lying still this long after it breaks
RUBBLE_FACING = 0.6  # rubble faces at least this up-facing (cos) carry plants
GROUND_FACING = 0.8


class TreesProcessor(Processor):
    """Trees grow over the years; grass, bushes and saplings take the ground and the rubble back."""

    name = "trees"
    version = "1"
    after = ("fracture", "collapse", "ivy")
    params = (
        Param("growTrees", bool, True, "Grow the scene's trees (off keeps them as they are)."),
        Param("enabled", bool, True, "Whether a tree grows (per prim: ruin:growth:enabled).",
              schema_attr="ruin:growth:enabled"),
        Param("rate", float, 0.03, "Relative scale a tree gains per year at first, when neither the "
              "prim nor its species says.", min=0, max=10),
        Param("maxScale", float, 2.0, "Largest scale a tree reaches, when neither the prim nor its "
              "species says.", min=1, max=100),
        Param("vegetation", bool, True, "Grow new vegetation on open ground and rubble."),
        Param("density", float, 0.3, "New plants per square metre of open ground at full takeover "
              "(per ground prim: ruin:growth:vegetationDensity).", min=0, max=100,
              schema_attr="ruin:growth:vegetationDensity"),
        Param("rubbleDensity", float, 2.0, "New plants per square metre of rubble top.", min=0, max=100),
        Param("onset", float, 2.0, "Year the first new plants appear.", min=0),
        Param("takeoverYears", float, 30.0, "Years over which new plants keep appearing.", min=0.01),
        Param("clearance", float, 0.25, "No new plant closer than this (metres) to a standing wall.",
              min=0),
        Param("maxInstances", int, 20000, "Most new plants per instancer (ground, rubble).", min=1),
        Param("sampleYears", float, 2.0, "Years between time samples.", min=0.01),
    )

    def describe(self, ctx) -> list[str]:
        return [f"{len(ctx.scene.trees)} tree(s) grow" if ctx.params["growTrees"] else "tree growth off",
                f"vegetation on {len(ctx.scene.ground)} ground prim(s) and rubble"
                if ctx.params["vegetation"] else "no new vegetation"]

    def run(self, ctx) -> None:
        tl = ctx.timeline
        years = np.arange(0.0, tl.years + 1e-9, ctx.params["sampleYears"])
        if years[-1] < tl.years - 1e-9:
            years = np.append(years, tl.years)
        codes = [round(float(tl.timecode(y)), 6) for y in years]
        trees = _plan_trees(ctx, years) if ctx.params["growTrees"] else []
        veg = _plan_vegetation(ctx, years) if ctx.params["vegetation"] else []
        root = _root_path(ctx.stage) if veg else None
        # instancer positions are in the root prim's space (read now: no Usd calls in the block)
        to_root = np.linalg.inv(world_matrix(ctx.stage.GetPrimAtPath(root), Usd.TimeCode(0.0))) if veg else None
        with Sdf.ChangeBlock():
            for plan in trees:
                _write_tree(ctx.layer, plan, codes)
            if veg:
                _write_vegetation(ctx.layer, root, to_root, ctx.scene.up_index, ctx.scene.meters_per_unit or 1.0,
                                  veg, codes)


# ----------------------------------------------------------------------------- trees

@dataclass
class _TreePlan:
    path: str
    pivot: tuple[float, float, float]
    order: list[str]
    scales: np.ndarray  # (k,)


def _authored(prim: Usd.Prim, name: str):
    return nearest_authored(prim, name)[0]


def _plan_trees(ctx, years: np.ndarray) -> list[_TreePlan]:
    stage = ctx.stage
    up = np.eye(3)[ctx.scene.up_index]
    t0 = Usd.TimeCode(0.0)
    cache = UsdGeom.BBoxCache(t0, [UsdGeom.Tokens.default_, UsdGeom.Tokens.render])
    plans = []
    for path in ctx.scene.trees:
        prim = stage.GetPrimAtPath(path)
        if not prim or not prim.IsActive() or not ctx.param_for(prim, "enabled"):
            continue
        if prim.IsInstanceProxy() or not prim.IsA(UsdGeom.Xformable):
            warnings.warn(f"trees: {path} cannot carry a transform of its own (instance proxy or not "
                          "Xformable); it does not grow", stacklevel=2)
            continue
        species = G.species_of(prim.GetName(), _authored(prim, SPECIES_ATTR))
        rate, max_scale = _authored(prim, RATE_ATTR), _authored(prim, MAX_ATTR)
        if species in G.SPECIES and species != "generic":
            d_rate, d_max = G.SPECIES[species]
        else:
            d_rate, d_max = ctx.params["rate"], ctx.params["maxScale"]
        rate = float(d_rate if rate is None else rate)
        max_scale = float(d_max if max_scale is None else max_scale)
        if not (np.isfinite(rate) and np.isfinite(max_scale)) or rate < 0 or max_scale <= 0:
            raise RuinkitError(f"{path}: ruin:growth:rate must be >= 0 and maxScale > 0, not {rate}, {max_scale}")
        box = cache.ComputeUntransformedBound(prim).ComputeAlignedRange()
        if box.IsEmpty():
            continue
        lo, hi = np.array(box.GetMin()), np.array(box.GetMax())
        m = world_matrix(prim, t0)
        try:
            d = up @ np.linalg.inv(m[:3, :3])  # the world up axis in the prim's own space
        except np.linalg.LinAlgError:
            raise RuinkitError(f"{path}: its transform is singular") from None
        d /= max(np.linalg.norm(d), 1e-12)
        centre, half = (lo + hi) / 2, (hi - lo) / 2
        pivot = centre - d * float(np.abs(d) @ half)  # the lowest point of the box along up
        order = [str(t) for t in (UsdGeom.Xformable(prim).GetXformOpOrderAttr().Get() or [])]
        order = [t for t in order if t not in (PIVOT_OP, SCALE_OP, "!invert!" + PIVOT_OP)]
        plans.append(_TreePlan(path, tuple(float(v) for v in pivot), order,
                               G.tree_scale(years, rate, max_scale)))
    return plans


def _write_tree(layer, plan: _TreePlan, codes) -> None:
    spec = Sdf.CreatePrimInLayer(layer, plan.path)
    pivot = Sdf.AttributeSpec(spec, PIVOT_OP, Sdf.ValueTypeNames.Double3)
    pivot.default = Gf.Vec3d(*plan.pivot)
    scale = Sdf.AttributeSpec(spec, SCALE_OP, Sdf.ValueTypeNames.Float3)
    for tc, s in zip(codes, plan.scales):
        layer.SetTimeSample(scale.path, tc, Gf.Vec3f(float(s), float(s), float(s)))
    order = Sdf.AttributeSpec(spec, "xformOpOrder", Sdf.ValueTypeNames.TokenArray, Sdf.VariabilityUniform)
    order.default = Vt.TokenArray(plan.order + [PIVOT_OP, SCALE_OP, "!invert!" + PIVOT_OP])


# ----------------------------------------------------------------------------- vegetation

def _fan(counts: np.ndarray, indices: np.ndarray) -> np.ndarray:
    counts = np.asarray(counts, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]) if len(counts) else np.zeros(0, np.int64)
    ntri = np.maximum(counts - 2, 0)
    if not ntri.sum():
        return np.zeros((0, 3), np.int64)
    face = np.repeat(np.arange(len(counts)), ntri)
    k = np.arange(int(ntri.sum())) - np.repeat(np.cumsum(ntri) - ntri, ntri)
    s = starts[face]
    return np.asarray(indices, dtype=np.int64)[np.stack([s, s + k + 1, s + k + 2], axis=1)]


def _world_triangles(prim: Usd.Prim, time: Usd.TimeCode) -> np.ndarray:
    """World-space triangles (t, 3, 3) of a mesh, oriented outwards for right-handed meshes."""
    mesh = UsdGeom.Mesh(prim)
    pts = np.asarray(mesh.GetPointsAttr().Get(time) or [], dtype=np.float64).reshape(-1, 3)
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(time) or [], dtype=np.int64)
    idx = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(time) or [], dtype=np.int64)
    if counts.sum() != len(idx) or (len(idx) and (idx.min() < 0 or idx.max() >= len(pts))) or (counts < 0).any():
        raise RuinkitError(f"{prim.GetPath()}: faceVertexCounts/faceVertexIndices do not match its points")
    tris = _fan(counts, idx)
    if not len(tris):
        return np.zeros((0, 3, 3))
    m = world_matrix(prim, time)
    out = transform_points(pts, m)[tris]
    flip = (mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded) != (np.linalg.det(m[:3, :3]) < 0)
    return out[:, ::-1] if flip else out


def _break_year(prim: Usd.Prim) -> float:
    attr = prim.GetAttribute(tokens.FRAGMENT_BREAK_YEAR)
    if attr and attr.HasAuthoredValue():
        v = attr.Get()
        if v is not None and np.isfinite(v) and v >= 0:
            return float(v)
    return np.inf


class _Obstacles:
    """Triangles with the year each stops (standing walls) or starts (fallen rubble) being
    there, in one Embree scene; rays skip triangles absent at the year asked."""

    def __init__(self, tris: np.ndarray, since: np.ndarray, until: np.ndarray):
        from embreex import rtcore_scene as rtcs
        from embreex.mesh_construction import TriangleMesh

        self.count = len(tris)
        self.since, self.until = since, until
        self.normals = G.triangle_normals(tris) if len(tris) else np.zeros((0, 3))
        self.scene = rtcs.EmbreeScene()
        if self.count:
            self._mesh = TriangleMesh(self.scene, np.ascontiguousarray(tris, dtype=np.float32))

    def first_hit(self, origins, dirs, max_dist: float, years) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(hit (r,) bool, distance (r,), triangle (r,)) of the first triangle present at each
        ray's year within ``max_dist``."""
        r = len(origins)
        hit = np.zeros(r, dtype=bool)
        dist = np.full(r, np.inf)
        tri = np.full(r, -1, dtype=np.int64)
        if not self.count or not r:
            return hit, dist, tri
        o = np.array(origins, dtype=np.float64)
        travelled = np.zeros(r)
        todo = np.arange(r)
        for _ in range(16):
            if not len(todo):
                break
            res = self.scene.run(np.ascontiguousarray(o[todo], dtype=np.float32),
                                 np.ascontiguousarray(dirs[todo], dtype=np.float32),
                                 dists=np.ascontiguousarray(np.maximum(max_dist - travelled[todo], 0), dtype=np.float32),
                                 output=1)
            prim = np.asarray(res["primID"], dtype=np.int64)
            tfar = np.asarray(res["tfar"], dtype=np.float64)
            got = prim >= 0
            idx, p = todo[got], prim[got]
            yr = years[idx]
            present = (self.since[p] <= yr) & (yr < self.until[p])
            done = idx[present]
            hit[done] = True
            dist[done] = travelled[done] + tfar[got][present]
            tri[done] = p[present]
            again = idx[~present]  # an absent triangle: go on past it
            step = tfar[got][~present] + 1e-4
            o[again] += dirs[again] * step[:, None]
            travelled[again] += step
            todo = again
        return hit, dist, tri


def _plan_vegetation(ctx, years: np.ndarray) -> list[dict]:
    stage, params, tl = ctx.stage, ctx.params, ctx.timeline
    up_i = ctx.scene.up_index
    up = np.eye(3)[up_i]
    mpu = ctx.scene.meters_per_unit or 1.0
    t0, t_end = Usd.TimeCode(0.0), Usd.TimeCode(tl.end)
    # obstacles: standing building geometry (until it breaks) and fallen fragments at rest
    standing, rubble = [], []
    for b in ctx.scene.buildings:
        root = stage.GetPrimAtPath(b.path)
        if not root or not root.IsActive():
            continue
        for prim in visible_meshes(root):
            by = _break_year(prim)
            tris0 = _world_triangles(prim, t0)
            if not len(tris0):
                continue
            standing.append((tris0, 0.0, by))
            if np.isfinite(by):
                tris1 = _world_triangles(prim, t_end)
                if not np.allclose(tris0, tris1, atol=1e-6):
                    settle = min(by + SETTLE_YEARS, tl.years)
                    rubble.append((str(prim.GetPath()), tris1, by, settle))
    walls = _obstacles(standing)
    # where rubble will lie, no plant at any time (it would be crushed, or poke through)
    heaps = _obstacles([(t, 0.0, np.inf) for _, t, _, _ in rubble])
    groups = []
    if ctx.scene.ground:
        cand = []
        for path in ctx.scene.ground:
            prim = stage.GetPrimAtPath(path)
            if not prim:
                continue
            for mesh in visible_meshes(prim) if not prim.IsA(UsdGeom.Mesh) else [prim]:
                tris = _world_triangles(mesh, t0)
                if not len(tris):
                    continue
                tris = tris[G.triangle_normals(tris) @ up >= GROUND_FACING]
                area_m2 = G.triangle_areas(tris).sum() * mpu * mpu
                density = float(ctx.param_for(mesh, "density"))
                n = int(min(params["maxInstances"], round(density * area_m2)))
                rng = ctx.rng("ground:" + str(mesh.GetPath()))
                pts, _ = G.sample_on_triangles(tris, n, rng)
                birth = params["onset"] + params["takeoverYears"] * rng.random(len(pts))
                cand.append((pts, birth, rng))
        if cand:
            groups.append(("Ground", cand, 0))
    if rubble:
        cand = []
        for path, tris, by, settle in rubble:
            top = tris[G.triangle_normals(tris) @ up >= RUBBLE_FACING]
            area_m2 = G.triangle_areas(top).sum() * mpu * mpu
            rng = ctx.rng("rubble:" + path)
            n = int(rng.poisson(params["rubbleDensity"] * area_m2))
            pts, _ = G.sample_on_triangles(top, n, rng)
            start = max(settle, params["onset"])
            birth = start + 0.5 * params["takeoverYears"] * rng.random(len(pts))
            cand.append((pts, birth, rng))
        groups.append(("Rubble", cand, 1))
    out = []
    for name, cand, share_col in groups:
        pts = np.concatenate([c[0] for c in cand]) if cand else np.zeros((0, 3))
        birth = np.concatenate([c[1] for c in cand]) if cand else np.zeros(0)
        rngs = [c[2] for c in cand]
        sizes = [len(c[0]) for c in cand]
        if len(pts) > params["maxInstances"]:
            keep = np.sort(ctx.rng(name + ":cap").choice(len(pts), params["maxInstances"], replace=False))
        else:
            keep = np.arange(len(pts))
        # species, size, growth time and yaw, drawn from each source's own generator
        proto, size, grow, yaw = [], [], [], []
        shares = np.array([p[3 + share_col] for p in G.PLANTS])
        for rng, k in zip(rngs, sizes):
            kind = rng.choice(len(G.PLANTS), size=k, p=shares / shares.sum())
            lo = np.array([G.PLANTS[j][1][0] for j in kind])
            hi = np.array([G.PLANTS[j][1][1] for j in kind])
            proto.append(kind)
            size.append(lo + (hi - lo) * rng.random(k))
            grow.append(np.array([G.PLANTS[j][2] for j in kind]) * (0.7 + 0.6 * rng.random(k)))
            yaw.append(rng.uniform(0, 2 * np.pi, k))
        proto, size, grow, yaw = (np.concatenate(a)[keep] if a else np.zeros(0) for a in (proto, size, grow, yaw))
        pts, birth = pts[keep], birth[keep]
        ok = _clear_of_walls(walls, pts, birth, up, mpu, params["clearance"], size)
        ok &= _clear_of_walls(heaps, pts, birth, up, mpu, 0.0, size)
        pts, birth, proto, size, grow, yaw = (a[ok] for a in (pts, birth, proto, size, grow, yaw))
        if not len(pts):
            continue  # never an empty instancer
        order = np.lexsort((pts[:, 2], pts[:, 1], pts[:, 0]))
        pts, birth, proto, size, grow, yaw = (a[order] for a in (pts, birth, proto, size, grow, yaw))
        scales = G.plant_scale(years, birth, size / mpu, grow)  # (k, n) in scene units
        out.append({"name": name, "points": pts, "proto": proto.astype(np.int32), "yaw": yaw,
                    "scales": scales, "birth": birth})
    return out


def _obstacles(items) -> _Obstacles:
    if not items:
        return _Obstacles(np.zeros((0, 3, 3)), np.zeros(0), np.zeros(0))
    tris = np.concatenate([t for t, _, _ in items])
    since = np.concatenate([np.full(len(t), s, dtype=np.float64) for t, s, _ in items])
    until = np.concatenate([np.full(len(t), u, dtype=np.float64) for t, _, u in items])
    return _Obstacles(tris, since, until)


def _clear_of_walls(obs: _Obstacles, pts, birth, up, mpu, clearance_m, size_m) -> np.ndarray:
    """Which plants stand clear of every wall and fragment present at their birth year:
    not inside one (the first surface straight up is not a back face), nothing just above
    them, and no wall within ``clearance`` around them (8 directions at 0.1 m and 0.5 m)."""
    n = len(pts)
    ok = np.ones(n, dtype=bool)
    if not n or not obs.count:
        return ok
    eps = 0.02 / mpu
    base = pts + up * eps
    far = 1e4 / mpu
    hit, dist, tri = obs.first_hit(base, np.repeat(up[None], n, axis=0), far, birth)
    back = np.zeros(n, dtype=bool)
    back[hit] = obs.normals[tri[hit]] @ up > 0  # leaving a solid: we were inside it
    ok &= ~back
    ok &= ~(hit & (dist < np.maximum(size_m, 0.3) / mpu))  # something just above
    clearance = clearance_m / mpu
    if clearance > 0:
        helper = np.array([1.0, 0, 0]) if abs(up[0]) < 0.9 else np.array([0, 1.0, 0])
        a = np.cross(up, helper)
        a /= np.linalg.norm(a)
        b = np.cross(up, a)
        for h in (0.1, 0.5):
            for k in range(8):
                ang = 2 * np.pi * k / 8
                d = np.cos(ang) * a + np.sin(ang) * b
                o = pts + up * (h / mpu)
                h_hit, _, _ = obs.first_hit(o, np.repeat(d[None], n, axis=0), clearance, birth)
                ok &= ~h_hit
    return ok


def _root_path(stage: Usd.Stage) -> str:
    prim = stage.GetDefaultPrim()
    if prim and prim.IsValid():
        return str(prim.GetPath())
    for child in stage.GetPseudoRoot().GetChildren():
        return str(child.GetPath())
    raise RuinkitError("the stage has no root prim to hold the vegetation")


def _yaw_quats(yaw: np.ndarray, up_i: int) -> Vt.QuathArray:
    half = yaw / 2
    q = np.zeros((len(yaw), 4))
    q[:, 0] = np.cos(half)
    q[:, 1 + up_i] = np.sin(half)
    return Vt.QuathArray([Gf.Quath(float(w), Gf.Vec3h(float(x), float(y), float(z))) for w, x, y, z in q])


def _write_vegetation(layer, root: str, inv: np.ndarray, up_i: int, mpu: float, groups: list[dict],
                      codes) -> None:
    """Sdf only (called inside the change block). inv : (4, 4) world -> root prim space."""
    V = Sdf.ValueTypeNames
    holder = Sdf.CreatePrimInLayer(layer, f"{root}/RuinVegetation")
    holder.specifier = Sdf.SpecifierDef
    holder.typeName = "Xform"
    mat_path = f"{root}/RuinMaterials/Trees_Vegetation"
    _vegetation_material(layer, f"{root}/RuinMaterials", mat_path)
    for g in groups:
        path = f"{root}/RuinVegetation/{g['name']}"
        spec = Sdf.CreatePrimInLayer(layer, path)
        spec.specifier = Sdf.SpecifierDef
        spec.typeName = "PointInstancer"
        protos = []
        for name, builder in BUILDERS.items():
            protos.append(_prototype(layer, f"{path}/Prototypes/{name}", builder, up_i, mpu, mat_path))
        scope = layer.GetPrimAtPath(f"{path}/Prototypes")
        scope.specifier = Sdf.SpecifierDef
        scope.typeName = "Scope"
        rel = Sdf.RelationshipSpec(spec, "prototypes", False)
        rel.targetPathList.explicitItems = [Sdf.Path(p) for p in protos]
        local = transform_points(g["points"], inv)
        Sdf.AttributeSpec(spec, "positions", V.Point3fArray).default = Vt.Vec3fArray.FromNumpy(
            np.ascontiguousarray(local, dtype=np.float32))
        Sdf.AttributeSpec(spec, "protoIndices", V.IntArray).default = Vt.IntArray.FromNumpy(g["proto"])
        Sdf.AttributeSpec(spec, "orientations", V.QuathArray).default = _yaw_quats(g["yaw"], up_i)
        sc = Sdf.AttributeSpec(spec, "scales", V.Float3Array)
        for tc, row in zip(codes, g["scales"]):
            layer.SetTimeSample(sc.path, tc, Vt.Vec3fArray.FromNumpy(
                np.ascontiguousarray(np.repeat(row[:, None], 3, axis=1), dtype=np.float32)))
        big = float(g["scales"].max())
        lo, hi = local.min(axis=0) - big, local.max(axis=0) + big
        Sdf.AttributeSpec(spec, "extent", V.Float3Array).default = Vt.Vec3fArray.FromNumpy(
            np.array([lo, hi], dtype=np.float32))
        Sdf.AttributeSpec(spec, "ruin:vegetation:birthYear", V.FloatArray).default = Vt.FloatArray.FromNumpy(
            np.ascontiguousarray(g["birth"], dtype=np.float32))


def _prototype(layer, path: str, builder, up_i: int, mpu: float, mat_path: str) -> str:
    pts, counts, idx, cols = builder()
    if up_i == 1:  # built Z up: turn to Y up (x, y, z) -> (x, z, -y)
        pts = np.stack([pts[:, 0], pts[:, 2], -pts[:, 1]], axis=1)
    # one unit tall: the instancer's scales carry the size in metres / metersPerUnit
    V = Sdf.ValueTypeNames
    spec = Sdf.CreatePrimInLayer(layer, path)
    spec.specifier = Sdf.SpecifierDef
    spec.typeName = "Mesh"
    spec.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=["MaterialBindingAPI"]))
    Sdf.AttributeSpec(spec, "points", V.Point3fArray).default = Vt.Vec3fArray.FromNumpy(
        np.ascontiguousarray(pts, dtype=np.float32))
    Sdf.AttributeSpec(spec, "faceVertexCounts", V.IntArray).default = Vt.IntArray.FromNumpy(
        np.ascontiguousarray(counts, dtype=np.int32))
    Sdf.AttributeSpec(spec, "faceVertexIndices", V.IntArray).default = Vt.IntArray.FromNumpy(
        np.ascontiguousarray(idx, dtype=np.int32))
    Sdf.AttributeSpec(spec, "extent", V.Float3Array).default = Vt.Vec3fArray.FromNumpy(
        np.array([pts.min(axis=0), pts.max(axis=0)], dtype=np.float32))
    # flat normals along each face's winding (a polygon mesh with subdivisionScheme none and no
    # normals is shaded by each renderer's own guess; validators reject it)
    nrm = Sdf.AttributeSpec(spec, "normals", V.Normal3fArray)
    nrm.default = Vt.Vec3fArray.FromNumpy(_face_normals(pts, counts, idx))
    nrm.SetInfo("interpolation", UsdGeom.Tokens.uniform)
    Sdf.AttributeSpec(spec, "subdivisionScheme", V.Token, Sdf.VariabilityUniform).default = "none"
    Sdf.AttributeSpec(spec, "doubleSided", V.Bool, Sdf.VariabilityUniform).default = True
    dc = Sdf.AttributeSpec(spec, "primvars:displayColor", V.Color3fArray)
    dc.default = Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(cols, dtype=np.float32))
    dc.SetInfo("interpolation", UsdGeom.Tokens.vertex)
    rel = Sdf.RelationshipSpec(spec, "material:binding", False)
    rel.targetPathList.explicitItems = [Sdf.Path(mat_path)]
    return path


def _face_normals(pts, counts, idx) -> np.ndarray:
    """Unit Newell normals of the polygons, (f, 3) float32."""
    P = np.asarray(pts, np.float64)[np.asarray(idx, np.int64)]
    counts = np.asarray(counts, np.int64)
    face = np.repeat(np.arange(len(counts)), counts)
    nxt = np.arange(len(P)) + 1
    starts = np.cumsum(counts) - counts
    nxt[starts + counts - 1] = starts
    cr = np.cross(P, P[nxt])
    n = np.stack([np.bincount(face, cr[:, c], minlength=len(counts)) for c in range(3)], axis=1)
    n /= np.maximum(np.linalg.norm(n, axis=1), 1e-30)[:, None]
    return np.ascontiguousarray(n, np.float32)


def _vegetation_material(layer, scope_path: str, path: str) -> None:
    V = Sdf.ValueTypeNames
    scope = Sdf.CreatePrimInLayer(layer, scope_path)
    scope.specifier = Sdf.SpecifierDef
    scope.typeName = "Scope"
    mat = Sdf.CreatePrimInLayer(layer, path)
    mat.specifier = Sdf.SpecifierDef
    mat.typeName = "Material"
    reader = Sdf.CreatePrimInLayer(layer, f"{path}/DisplayColor")
    reader.specifier = Sdf.SpecifierDef
    reader.typeName = "Shader"
    Sdf.AttributeSpec(reader, "info:id", V.Token, Sdf.VariabilityUniform).default = "UsdPrimvarReader_float3"
    Sdf.AttributeSpec(reader, "inputs:varname", V.String).default = "displayColor"
    Sdf.AttributeSpec(reader, "outputs:result", V.Float3)
    surf = Sdf.CreatePrimInLayer(layer, f"{path}/PreviewSurface")
    surf.specifier = Sdf.SpecifierDef
    surf.typeName = "Shader"
    Sdf.AttributeSpec(surf, "info:id", V.Token, Sdf.VariabilityUniform).default = "UsdPreviewSurface"
    dc = Sdf.AttributeSpec(surf, "inputs:diffuseColor", V.Color3f)
    dc.connectionPathList.explicitItems = [Sdf.Path(f"{path}/DisplayColor.outputs:result")]
    Sdf.AttributeSpec(surf, "inputs:roughness", V.Float).default = 0.9
    Sdf.AttributeSpec(surf, "outputs:surface", V.Token)
    out = Sdf.AttributeSpec(mat, "outputs:surface", V.Token)
    out.connectionPathList.explicitItems = [Sdf.Path(f"{path}/PreviewSurface.outputs:surface")]
