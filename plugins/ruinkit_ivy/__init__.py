"""ruinkit's ivy processor: Thomas Luft's ivy growing over the ruin as it stands.

Roots at the foot of outer walls (or on prims with RuinIvyAPI) grow, epoch by epoch, over
the triangles standing at that time (Embree rays for every query, batched over all tips),
and are written as one linear BasisCurves and one leaf PointInstancer per plant, with
time samples that make the plant grow in any viewer. See docs/ivy.md.
"""

from __future__ import annotations

import numpy as np
from pxr import Sdf, Usd, UsdGeom

from ruinkit import Param, Processor, standing
from ruinkit.arrays import matrix_to_numpy
from ruinkit.errors import ParameterError, RuinkitError
from ruinkit_ivy import author, growth, leaves as leafmod, roots as rootmod, scene_io
from ruinkit_ivy.geometry import Geometry, StandingIndex

__all__ = ["IvyProcessor"]

_A = "ruin:ivy:"
#: growth steps one plant may take (size / growthSpeed years each); a guard against absurd settings
MAX_STEPS = 20000

# (param name, schema attribute suffix, Sdf type) of the per-plant parameters
_PLANT_PARAMS = (
    ("size", "size", Sdf.ValueTypeNames.Float),
    ("primaryWeight", "primaryWeight", Sdf.ValueTypeNames.Float),
    ("randomWeight", "randomWeight", Sdf.ValueTypeNames.Float),
    ("adhesionWeight", "adhesionWeight", Sdf.ValueTypeNames.Float),
    ("gravityWeight", "gravityWeight", Sdf.ValueTypeNames.Float),
    ("branchingProbability", "branchingProbability", Sdf.ValueTypeNames.Float),
    ("maxFloatLength", "maxFloatLength", Sdf.ValueTypeNames.Float),
    ("maxAdhesionDistance", "maxAdhesionDistance", Sdf.ValueTypeNames.Float),
    ("maxLength", "maxLength", Sdf.ValueTypeNames.Float),
    ("leafSize", "leafSize", Sdf.ValueTypeNames.Float),
    ("leafDensity", "leafDensity", Sdf.ValueTypeNames.Float),
    ("growthSpeed", "growthSpeed", Sdf.ValueTypeNames.Float),
    ("startYear", "startYear", Sdf.ValueTypeNames.Float),
    ("lightBias", "lightBias", Sdf.ValueTypeNames.Float),
    ("climbBias", "climbBias", Sdf.ValueTypeNames.Float),
    ("maxBranches", "maxBranches", Sdf.ValueTypeNames.Int),
    ("stemWidth", "stemWidth", Sdf.ValueTypeNames.Float),
)


class IvyProcessor(Processor):
    """Climbing ivy (Luft's model) that grows over what stands, as BasisCurves with leaves."""

    name = "ivy"
    version = "1.0"
    after = ("fracture", "collapse")
    scope = "block"  # climbs its block's buildings and the ground: runs per block on workers with shards
    params = (
        Param("size", float, 0.04, "Ivy size (m): the step of the growth; everything scales with it.",
              min=1e-4, max=10.0, schema_attr=_A + "size"),
        Param("primaryWeight", float, 0.5, "Weight of the tip's previous direction.", min=0.0,
              schema_attr=_A + "primaryWeight"),
        Param("randomWeight", float, 0.2, "Weight of the random direction.", min=0.0,
              schema_attr=_A + "randomWeight"),
        Param("adhesionWeight", float, 0.1, "Weight of the pull towards the nearest surface.", min=0.0,
              schema_attr=_A + "adhesionWeight"),
        Param("gravityWeight", float, 1.0, "Weight of gravity on a floating tip.", min=0.0,
              schema_attr=_A + "gravityWeight"),
        Param("branchingProbability", float, 0.05, "Chance per step that a branch sprouts a new one.",
              min=0.0, max=1.0, schema_attr=_A + "branchingProbability"),
        Param("maxFloatLength", float, 0.5, "Length a tip may float away from surfaces before it dies (m).",
              min=0.0, schema_attr=_A + "maxFloatLength"),
        Param("maxAdhesionDistance", float, 1.0, "Distance within which a surface attracts a tip and it clings (m).",
              min=1e-4, schema_attr=_A + "maxAdhesionDistance"),
        Param("maxLength", float, 30.0, "Longest stem from the root (m).", min=1e-3,
              schema_attr=_A + "maxLength"),
        Param("leafSize", float, 1.75, "Leaf length relative to the ivy size (Luft: 1.5; see docs/ivy.md).", min=0.0,
              schema_attr=_A + "leafSize"),
        Param("leafDensity", float, 1.0, "Leaves per clinging node on average (half on floating nodes).",
              min=0.0, max=20.0, schema_attr=_A + "leafDensity"),
        Param("growthSpeed", float, 0.6, "Stem length a tip grows per year (m).", min=1e-4,
              schema_attr=_A + "growthSpeed"),
        Param("startYear", float, -1.0, "Year a plant starts; -1 draws it from the seed in the first tenth of the timeline (at most 5 years).",
              min=-1.0, schema_attr=_A + "startYear"),
        Param("lightBias", float, 0.2, "Bend towards the light (DistantLight, else the sky).", min=0.0,
              schema_attr=_A + "lightBias"),
        Param("climbBias", float, 0.5, "Upward bend of the random direction (Luft's upward bias, 0.2 in his "
              "generator): ivy climbs a wall rather than creep along its foot.", min=0.0,
              schema_attr=_A + "climbBias"),
        Param("maxBranches", int, 8, "Most branches of a plant growing at once (one that stops makes room).", min=1, max=100000,
              schema_attr=_A + "maxBranches"),
        Param("stemWidth", float, 0.012, "Stem diameter at maturity (m).", min=0.0,
              schema_attr=_A + "stemWidth"),
        Param("autoRoots", bool, True, "Place roots at the foot of every building's outer walls."),
        Param("rootsPerBuilding", int, 0, "Automatic roots per building, spread along its facades "
              "(0: by rootDensity).", min=0, max=1000),
        Param("rootDensity", float, 0.15, "Automatic roots per metre of outer wall foot, when "
              "rootsPerBuilding is 0 (at least one per building).", min=0.0, max=100.0),
        Param("rootHeight", float, 0.02, "Height of automatic roots above the building's lowest point (m).", min=0.0),
        Param("epochYears", float, 1.0, "Years between updates of the standing geometry.", min=0.01),
        Param("sampleYears", float, 4.0, "Years between time samples of the output (ivy grows for "
              "decades: each sample holds every node; lower it for closer playback, at the cost of file size).",
              min=0.01),
        Param("witherYears", float, 2.0, "Years over which ivy withers after its support falls.", min=0.0),
        Param("maxNodes", int, 2_000_000, "Cap on the total nodes grown (a guard against absurd settings).",
              min=1, max=100_000_000),
    )

    def describe(self, ctx):
        if not ctx.params["autoRoots"]:
            return [f"no automatic roots on {len(ctx.scene.buildings)} building(s)"]
        if ctx.params["rootsPerBuilding"] > 0:
            n = len(ctx.scene.buildings) * ctx.params["rootsPerBuilding"]
            return [f"about {n} automatic root(s) on {len(ctx.scene.buildings)} building(s)"]
        return [f"{ctx.params['rootDensity']:g} automatic root(s) per metre of outer wall on "
                f"{len(ctx.scene.buildings)} building(s)"]

    def run(self, ctx) -> None:
        result = grow_stage(ctx)
        ctx.progress.task(f"{result['nodes']} nodes, {result['leaves']} leaves in {result['plants']} plant(s)").close()


def _plant_values(ctx, prim) -> dict:
    vals = {}
    for name, _, _ in _PLANT_PARAMS:
        vals[name] = ctx.param_for(prim, name) if prim is not None else ctx.params[name]
    if vals["primaryWeight"] + vals["randomWeight"] + vals["adhesionWeight"] <= 0:
        where = str(prim.GetPath()) if prim is not None else "ivy"
        raise ParameterError(f"{where}: primaryWeight, randomWeight and adhesionWeight are all 0, "
                             "so the ivy has no direction to grow; make one of them positive")
    return vals


def _unique_name(name: str, used: set) -> str:
    base = name or "Plant"
    out, i = base, 1
    while out in used:
        out = f"{base}_{i}"
        i += 1
    used.add(out)
    return out


def grow_stage(ctx) -> dict:
    """The whole processor on a context: returns counts and timings (for the benchmark)."""
    import time as _time

    t0 = _time.perf_counter()
    c0 = _time.process_time()
    stage = ctx.stage
    root = scene_io.default_prim(stage)
    if root is None:
        raise RuinkitError("the scene has no root prim to put the ivy under")
    root_path = str(root.GetPath())
    ivy_path = f"{root_path}/Ivy"
    up_index = 2 if UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z else 1
    up = np.zeros(3)
    up[up_index] = 1.0
    mpu = float(UsdGeom.GetStageMetersPerUnit(stage)) or 1.0
    u = 1.0 / mpu  # stage units per metre
    notes: list[str] = []

    geometry = Geometry.from_standing(standing.of(ctx))
    to_light, light_from = scene_io.light_direction(stage, up)
    if np.dot(to_light, up) < 0:
        notes.append(f"the light {light_from} shines from below the horizon; ivy bends towards it anyway")
    t_read = _time.perf_counter()
    index0 = StandingIndex(geometry).at(0.0)

    # roots: (name, prim for parameters, position)
    plants_in: list[tuple[str, Usd.Prim | None, np.ndarray]] = []
    used: set = set()
    building_of: dict[str, str] = {}  # automatic plant -> the building it is rooted at
    ours = (ivy_path,) + tuple(f"{b.path}/RuinIvy" for b in ctx.scene.buildings)  # plants of an earlier run
    user = scene_io.user_roots(stage, skip_prefixes=ours)
    if ctx.world is not None:  # a block job: its buildings' roots, and the site's it owns
        user = _block_share(ctx, user)
    else:
        user = [(prim, pos, prim.GetName()) for prim, pos in user]
    for prim, pos, name in user:
        plants_in.append((_unique_name(name, used), prim, pos))
    if ctx.params["autoRoots"] and (ctx.params["rootsPerBuilding"] > 0 or ctx.params["rootDensity"] > 0):
        standing0 = geometry.standing_mask(0.0)
        for b in ctx.scene.buildings:
            bprim = stage.GetPrimAtPath(b.path)
            prefix = b.path + "/"
            own = np.fromiter((s.startswith(prefix) for s in geometry.supports), bool, len(geometry.supports))
            if not own.any():
                notes.append(f"{b.path}: no standing meshes, no roots")
                continue
            tris = geometry.triangles[own[geometry.tri_support] & standing0]
            vals = _plant_values(ctx, bprim)
            size = vals["size"] * u
            pts = rootmod.place_roots(tris, index0, up, ctx.params["rootsPerBuilding"],
                                      height=max(ctx.params["rootHeight"] * u, 0.5 * size), offset=size,
                                      spacing=0.25 * u, reach=_horizontal_size(tris, up) + 3.0 * u,
                                      rng=ctx.rng(b.path), per_length=ctx.params["rootDensity"] / u)
            if not len(pts):
                notes.append(f"{b.path}: no outer wall foot found, no roots")
            bname = b.path.rsplit("/", 1)[-1]
            for i, p in enumerate(pts):
                pname = _unique_name(f"{bname}_{i:02d}", used)
                building_of[pname] = b.path
                plants_in.append((pname, bprim, p))
    if not plants_in:
        notes.append("no roots: no buildings with outer walls and no prims with RuinIvyAPI; no ivy written")

    values = [_plant_values(ctx, prim) for _, prim, _ in plants_in]
    P = len(plants_in)
    years = float(ctx.timeline.years)

    def arr(key, scale=1.0):
        return np.array([v[key] * scale for v in values], float) if P else np.zeros(0)

    starts = []
    for (name, _, _), v in zip(plants_in, values):
        key = f"{ivy_path}/{name}:start"
        if v["startYear"] >= 0:
            starts.append(float(v["startYear"]))
        else:
            starts.append(float(ctx.rng(key + ":start").uniform(0.0, min(5.0, 0.1 * years))))
    seeds = np.array([ctx.seed_for(f"{ivy_path}/{name}") for name, _, _ in plants_in], np.uint64)
    spec = growth.PlantSpec(
        root=np.array([p for _, _, p in plants_in], float).reshape(-1, 3),
        start=np.array(starts, float), seed=seeds,
        size=arr("size", u), primary=arr("primaryWeight"), random=arr("randomWeight"),
        adhesion=arr("adhesionWeight"), gravity=arr("gravityWeight"), branching=arr("branchingProbability"),
        max_float=arr("maxFloatLength", u), max_adhesion=arr("maxAdhesionDistance", u),
        max_length=arr("maxLength", u), speed=arr("growthSpeed", u), light_bias=arr("lightBias"),
        max_branches=np.array([v["maxBranches"] for v in values], np.int64), climb=arr("climbBias"))

    # bad roots: inside a solid or out of reach of every surface (documented results)
    if P:
        d, _, _ = index0.nearest(spec.root, _fan_dirs(), spec.max_adhesion)
        for i in np.nonzero(~np.isfinite(d))[0]:
            notes.append(f"root {plants_in[i][0]} at {tuple(np.round(spec.root[i], 3))} is farther than "
                         "maxAdhesionDistance from every surface: it floats, droops and dies within maxFloatLength")
        inside = _inside(index0, spec.root)
        if inside.any():
            bad = [plants_in[i][0] for i in np.nonzero(inside)[0]]
            notes.append("root(s) inside a closed solid, not grown: " + ", ".join(bad))
            spec = _drop(spec, ~inside)
            plants_in = [p for p, ok in zip(plants_in, ~inside) if ok]
            values = [v for v, ok in zip(values, ~inside) if ok]
            P = len(plants_in)

    if P and len(spec.root):
        steps = (years - spec.start) / (spec.size / spec.speed)
        worst = int(np.argmax(steps))
        if steps[worst] > MAX_STEPS:
            name = plants_in[worst][0]
            raise ParameterError(
                f"ivy plant {name}: growthSpeed {values[worst]['growthSpeed']} m/yr with size {values[worst]['size']} m "
                f"needs {int(steps[worst])} growth steps over {years:g} years (at most {MAX_STEPS}); "
                "raise size or lower growthSpeed")
    task = ctx.progress.task("growing", total=max(1, int(np.ceil(years / ctx.params["epochYears"]))))
    g = growth.grow(geometry, spec, up=up, to_light=to_light, end_year=years,
                    epoch_years=ctx.params["epochYears"], max_nodes=ctx.params["maxNodes"],
                    progress=lambda e, n: task.advance(), index=index0)
    task.close()
    if g.truncated:
        notes.append(f"growth stopped at maxNodes = {ctx.params['maxNodes']} nodes")
    t_grow = _time.perf_counter()

    lv = leafmod.place_leaves(g, spec.seed, _arr_from(values, "leafDensity"),
                              _arr_from(values, "leafSize") * _arr_from(values, "size") * u,
                              _arr_from(values, "lightBias"), up, to_light)
    sample_years = list(np.arange(0.0, years, ctx.params["sampleYears"])) + [years]
    timecodes = [float(ctx.timeline.timecode(y)) for y in sample_years]
    outs = []
    for i, ((name, prim, _), v) in enumerate(zip(plants_in, values)):
        attrs = {}
        for pname, suffix, tname in _PLANT_PARAMS:
            value = v[pname]
            if pname == "startYear":
                value = float(spec.start[i])
            attrs[_A + suffix] = (tname, int(value) if tname == Sdf.ValueTypeNames.Int else float(value))
        if name in building_of:
            attrs[_A + "building"] = (Sdf.ValueTypeNames.String, building_of[name])
        home = building_of.get(name)
        if home is None and prim is not None:  # a user root below a building belongs to it
            b = ctx.scene.building_of(str(prim.GetPath()))
            home = b.path if b is not None else None
        outs.append(author.PlantOut(name, i, attrs, v["stemWidth"] * u, ctx.params["witherYears"], home))
    to_home = _homes(stage, root, outs)
    if g.count:
        stats = author.write(ctx.layer, root_path, to_home, outs, g, lv, sample_years, timecodes)
    else:
        stats = {"plants": 0, "curves": 0, "points": 0, "leaves": 0, "samples": 0}
    t_write = _time.perf_counter()
    for line in notes:
        ctx.progress.task("note: " + line).close()
    return {"plants": stats["plants"], "nodes": int(g.count), "leaves": stats["leaves"], "curves": stats["curves"],
            "notes": notes, "growth": g, "light": light_from, "supports": list(geometry.supports),
            "seconds": {"read": t_read - t0, "grow": t_grow - t_read, "write": t_write - t_grow,
                        "total": t_write - t0, "cpu": _time.process_time() - c0,
                        **{f"grow.{k}": v for k, v in g.timings.items()}}}


def _block_share(ctx, user: list) -> list[tuple[Usd.Prim, np.ndarray, str]]:
    """A block job's share of the user's roots, each with its plant name: those under its own
    buildings, and the site-level ones (outside every building) nearest to its block. A site
    plant shares the site's ``Ivy`` prim with those of other blocks, so where two site roots
    have the same prim name each takes a digest of its path (every block job sees every site
    root, so they all name them alike)."""
    import hashlib

    def under(path: str, buildings) -> bool:
        return any(path == b or path.startswith(b + "/") for b in buildings)

    own, site = [], []
    for prim, pos in user:
        path = str(prim.GetPath())
        if ctx.scene.building_of(path) is not None:
            own.append((prim, pos, prim.GetName()))
        elif not under(path, ctx.foreign):
            site.append((prim, pos))
    names = [prim.GetName() for prim, _ in site]
    mine = ctx.owns_site(np.array([pos for _, pos in site]).reshape(-1, 3))
    for (prim, pos), name, keep in zip(site, names, mine):
        if not keep:
            continue
        if names.count(name) > 1:
            name = f"{name}_{hashlib.sha1(str(prim.GetPath()).encode()).hexdigest()[:8]}"
        own.append((prim, pos, name))
    return own


def _homes(stage: Usd.Stage, root: Usd.Prim, outs: list) -> dict:
    """Where each plant is written and the matrix that cancels that prim's world transform (the
    plants are grown in world space): its building (``B/RuinIvy``), else the default prim
    (``/<defaultPrim>/Ivy``). A building that is an instance cannot hold prims of ours: its
    plants go to the site."""
    cache = UsdGeom.XformCache(Usd.TimeCode.Default())
    out = {}
    for plant in outs:
        if plant.home is not None:
            prim = stage.GetPrimAtPath(plant.home)
            if not prim or prim.IsInstance() or prim.IsInstanceProxy():
                plant.home = None
        home = plant.home or str(root.GetPath())
        if home not in out:
            prim = stage.GetPrimAtPath(home)
            m = matrix_to_numpy(cache.GetLocalToWorldTransform(prim))
            out[home] = None if np.allclose(m, np.eye(4)) else np.linalg.inv(m)
    return out


def _horizontal_size(triangles: np.ndarray, up: np.ndarray) -> float:
    """Diagonal of the triangles' bounds across the up axis (a ray from an inner wall
    meets the opposite wall within it)."""
    pts = triangles.reshape(-1, 3)
    if not len(pts):
        return 0.0
    axis = np.flatnonzero(np.abs(up) == 1.0)
    if len(axis):  # up is an axis: the bounds of the other two columns, no projected copy
        span = pts.max(axis=0) - pts.min(axis=0)
        span[axis[0]] = 0.0
        return float(np.linalg.norm(span))
    flat = pts - np.outer(pts @ up, up)
    return float(np.linalg.norm(flat.max(axis=0) - flat.min(axis=0)))


def _arr_from(values, key):
    return np.array([v[key] for v in values], float) if values else np.zeros(0)


def _fan_dirs():
    from ruinkit_ivy.geometry import fan_directions

    return fan_directions()


def _inside(index: StandingIndex, points: np.ndarray) -> np.ndarray:
    """(n,) bool: the point is enclosed: rays in (nearly) all 14 fan directions hit a face
    from behind (the back of a closed solid whose faces look outwards)."""
    if index.empty or not len(points):
        return np.zeros(len(points), bool)
    fan = _fan_dirs()
    n = len(points)
    origins = np.repeat(points, len(fan), axis=0)
    dirs = np.tile(fan, (n, 1))
    t, ng, _ = index.cast(origins, dirs, np.full(len(origins), np.inf), facing=False)
    back = (np.isfinite(t) & (np.einsum("ij,ij->i", ng, dirs) > 0)).reshape(n, len(fan))
    # most, not all: a face of a neighbour coplanar with the solid's own may answer first
    return back.sum(axis=1) >= 0.75 * len(fan)


def _drop(spec: growth.PlantSpec, keep: np.ndarray) -> growth.PlantSpec:
    return growth.PlantSpec(**{f: getattr(spec, f)[keep] for f in spec.__dataclass_fields__})
