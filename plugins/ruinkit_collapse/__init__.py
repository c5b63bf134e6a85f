"""ruinkit's collapse processor: buildings fail over the years and their fragments fall.

Reads the fracture layer (fragments, adjacency), runs each building's degradation schedule
(schedule.py) over its support graph (graph.py), simulates the falls with MuJoCo
(simulate.py) and bakes them as time samples (author.py), plus a UsdPhysics description in
``collapse.physics``. See docs/collapse.md.
"""

from __future__ import annotations

import numpy as np
from pxr import Usd, UsdGeom, UsdShade, Vt

from ruinkit import Param, Processor, tokens
from ruinkit.errors import RuinkitError
from ruinkit_collapse import author, decay, rubble
from ruinkit_collapse.core import BuildingTask, collapse_block
from ruinkit_collapse.read import anchor_zones, anchored_mask, authored, read_building, solid_shape, up_vector
from ruinkit_collapse.schedule import check_explosions
from ruinkit_collapse.simulate import SimSettings

__all__ = ["CollapseProcessor"]


def _positive(value):
    return None if value > 0 else "must be greater than 0"


class CollapseProcessor(Processor):
    """Buildings fail over the years; unsupported fragments fall as rigid bodies and stay as rubble."""

    name = "collapse"
    version = "1.0"
    scope = "block"  # authors only under its buildings: runs per block on workers with shards
    requires = ("fracture",)
    params = (
        Param("density", float, 2000.0, "Fragment density in kg/m^3 (masonry: about 2000).", check=_positive),
        Param("strength", float, 30000.0, "Tensile/shear strength of a bond in Pa (N per m^2 of contact "
              "area); RuinDestructibleAPI's strength multiplies it.", min=0.0, max=1e30),
        Param("compressionRatio", float, 20.0, "How much stronger a bond is in compression than in tension.",
              min=1.0, max=1e6),
        Param("structure", str, "hanging", "What must hold for a fragment to stay up besides a path to an anchor: "
              "hanging (no piece hangs from a single fragment), stress (load path vs bond strength), both, or "
              "reach (nothing else).", choices=("hanging", "stress", "both", "reach")),
        Param("intactMargin", float, 1.5, "A bond holds at least this many times the load it carries in the "
              "intact building (what stood for years can stand).", min=0.0),
        Param("mergeYears", float, 1.0, "Events of a building less than this many years apart fall together "
              "(one simulation).", min=0.0),
        Param("onset", float, -1.0, "Year the building starts to fail; -1 draws it from the seed.",
              min=-1.0, schema_attr="ruin:destructible:onset"),
        Param("onsetFrom", float, 0.05, "Earliest drawn onset, as a fraction of the timeline's years.", min=0.0, max=1.0),
        Param("onsetTo", float, 0.5, "Latest drawn onset, as a fraction of the timeline's years.", min=0.0, max=1.0),
        Param("smallYears", float, 3.0, "Small parts (doors, windows, glass) are blown out within this many "
              "years after the onset.", min=0.0),
        Param("smallSpeed", float, 1.5, "Speed (m/s) at which small parts are blown out.", min=0.0, max=100.0),
        Param("decay", float, 1.0, "Speed of structural ageing: multiplies every decay rate (docs/collapse.md "
              "\"Decay\"); 0 turns ageing off (only small parts and explosions); ruin:decay:rate multiplies it "
              "per part.", min=0.0, max=100.0),
        Param("durabilityFrom", float, 0.7, "Least drawn building durability (multiplies every life and "
              "crumbling time of a building).", min=0.01, max=100.0),
        Param("durabilityTo", float, 2.2, "Largest drawn building durability.", min=0.01, max=100.0),
        Param("sturdyShare", float, 0.25, "Share of the buildings (drawn per building from the seed) that are "
              "sturdy: their durability is multiplied by sturdyFactor, so they mostly stand at the end.",
              min=0.0, max=1.0),
        Param("sturdyFactor", float, 8.0, "Durability multiplier of the sturdy buildings.", min=0.01, max=100.0),
        Param("destruction", float, 1.0, "Largest fraction of a large part that decay takes out "
              "(ruin:destructible:destruction >= 0 overrides it).", min=0.0, max=1.0),
        Param("fallYears", float, 0.2, "Years of the timeline one simulated second of a fall plays over "
              "(falls are real physics, shown quickly); <= 0 plays falls at real speed.", max=1000.0),
        Param("blastSpeed", float, 3.0, "Peak throw speed (m/s) of an automatic failure event.", min=0.0, max=100.0),
        Param("explosions", list, [], "Explicit explosions: a list of {point: [x, y, z], radius, strength, year} "
              "(world point and radius in scene units, strength = peak throw speed in m/s).", check=check_explosions),
        Param("breakSpeed", float, 3.0, "A falling island breaks into its fragments when an impact changes its "
              "velocity by more than this (m/s) within a frame.", min=0.0),
        Param("friction", float, 0.8, "Coulomb friction of fragments and ground.", min=0.0, max=10.0),
        Param("maxSpeed", float, 40.0, "No fragment moves faster (m/s).", min=0.1, max=1000.0),
        Param("maxFallSeconds", float, 4.0, "Longest simulated fall of one event (s).", min=0.05, max=120.0),
        Param("anchorTolerance", float, 0.05, "Fragments whose bottom lies within this (m) of the footprint "
              "or the ground are anchored (without RuinAnchorAPI zones).", min=0.0),
        Param("joints", bool, True, "Write FixedJoints between adjacent fragments in the physics layer."),
        Param("shedMin", float, 0.1, "Rubble heaps: share of a fragment's volume a soft landing sheds into "
              "the heap where it rests (docs/collapse.md \"Rubble heaps\").", min=0.0, max=0.9),
        Param("shedMax", float, 0.4, "Rubble heaps: share shed by a hard landing (10 m/s); 0 with shedMin 0: "
              "no heaps.", min=0.0, max=0.9),
        Param("heapSize", float, 2.0, "Rubble heaps: rubble resting within one cell of this size (m) feeds one "
              "heap.", min=0.1),
    )

    def describe(self, ctx):
        return [f"{len(ctx.scene.buildings)} building(s); fragments from the fracture layer"]

    def run(self, ctx):
        p = ctx.params
        stage = ctx.stage
        tl = ctx.timeline
        up = up_vector(ctx.scene.up_axis)
        mpu = ctx.scene.meters_per_unit
        xcache = UsdGeom.XformCache(Usd.TimeCode.Default())
        bcache = UsdGeom.BBoxCache(Usd.TimeCode.Default(), [UsdGeom.Tokens.default_, UsdGeom.Tokens.render])
        zones = anchor_zones(stage, bcache, up)
        ground_tops = _ground_tops(stage, ctx.scene.ground, bcache, up)
        for i, e in enumerate(p["explosions"]):
            if float(e["year"]) > tl.years:
                raise RuinkitError(f"collapse.explosions: explosion {i} is at year {e['year']}, after the "
                                   f"timeline's last year {tl.years:g}")
        sim = SimSettings(fps=tl.fps, meters_per_unit=mpu, density=p["density"], friction=p["friction"],
                          break_speed=p["breakSpeed"], max_speed=p["maxSpeed"], max_seconds=p["maxFallSeconds"])
        tasks, infos = [], []
        hit = np.zeros(len(p["explosions"]), bool)
        for b in ctx.scene.buildings:
            got = read_building(stage, b, xcache, up, mpu)
            if got is None:
                continue
            info, d = got
            prims = d.pop("prims")
            lo = np.array([s.min(0) for s in d["shapes"]]) + d["centres"]
            hi = np.array([s.max(0) for s in d["shapes"]]) + d["centres"]
            base = float((lo @ up).min())
            ground_h = base
            for glo, ghi, top in ground_tops:
                overlap = all((ghi[k] >= lo[:, k].min() and glo[k] <= hi[:, k].max()) for k in range(3) if up[k] == 0)
                if overlap and base <= top <= base + 0.5 / mpu:
                    ground_h = max(ground_h, top)
            flags = np.array([bool(pr.GetAttribute(tokens.FRAGMENT_ANCHORED).Get()) for pr in prims])
            anchored = anchored_mask(b.path, lo, hi, up, zones, ground_h, p["anchorTolerance"] / mpu, flags)
            bprim = stage.GetPrimAtPath(b.path)
            part_prims = [stage.GetPrimAtPath(path) for path, _ in d["parts"]]
            part_roles = {pt.path: pt.role for pt in b.parts}
            scale = np.array([_num(authored(pp, "ruin:destructible:strength"), 1.0) if pp else 1.0
                              for pp in part_prims])
            if (scale < 0).any() or not np.isfinite(scale).all():
                raise RuinkitError(f"{b.path}: ruin:destructible:strength must be a finite number >= 0")
            fscale = scale[d["part"]]
            edges = d["edges"]
            edge_scale = np.minimum(fscale[edges[:, 0]], fscale[edges[:, 1]]) if len(edges) else np.zeros(0)
            destruction = []
            for pp in part_prims:
                v = _num(authored(pp, "ruin:destructible:destruction"), -1.0) if pp else -1.0
                destruction.append(min(v, 1.0) if v >= 0 else p["destruction"])
            onset = ctx.param_for(bprim, "onset")
            expl = []
            for k, e in enumerate(p["explosions"]):
                pt, r = np.asarray(e["point"], float), float(e["radius"])
                if ((pt >= lo.min(0) - r) & (pt <= hi.max(0) + r)).all():
                    expl.append(dict(e))
                    hit[k] = True
            for pp in [bprim] + [q for q in part_prims if q]:
                r = _num(pp.GetAttribute("ruin:destructible:impactRadius").Get()
                         if pp.GetAttribute("ruin:destructible:impactRadius").HasAuthoredValue() else 0.0, 0.0)
                if r > 0:
                    pt = pp.GetAttribute("ruin:destructible:impactPoint").Get()
                    expl.append({"point": list(map(float, pt)), "radius": r / mpu, "strength": p["blastSpeed"],
                                 "year": None})
            roles = [part_roles.get(path, "part") for path, _ in d["parts"]]
            surface = [_surface_material(pp) for pp in part_prims]
            wall_mats = [m for m, r in zip(surface, roles) if r == "wall" and m]
            walls = max(sorted(set(wall_mats)), key=wall_mats.count) if wall_mats else "masonry"
            materials = [decay.structural_class(r, m or walls, walls) for r, m in zip(roles, surface)]
            rates = np.array([_num(authored(pp, "ruin:decay:rate"), 1.0) if pp else 1.0 for pp in part_prims])
            if (rates < 0).any() or not np.isfinite(rates).all():
                raise RuinkitError(f"{b.path}: ruin:decay:rate must be a finite number >= 0")
            rates = rates * p["decay"]
            shapes = [solid_shape(s, 0.01 / mpu) for s in d["shapes"]]
            tasks.append(BuildingTask(b.path, ctx.seed_for(b.path), shapes, d["centres"], d["volume"], d["part"],
                                      d["parts"], edges, d["areas"], edge_scale, anchored, up, ground_h, tl.years,
                                      float(onset), destruction, expl, dict(p), sim, tl.years_per_second,
                                      roles, materials, rates))
            infos.append((info, d))
        blocks = _worlds(ctx, tasks)
        _add_terrain(stage, ctx.scene.ground, tasks, blocks, up, mpu)
        task = ctx.progress.task(f"simulating {len(tasks)} buildings in {len(blocks)} physics world(s)",
                                 total=len(blocks))
        by_index = {}
        worlds = ctx.map(collapse_block, [[tasks[i] for i in b] for b in blocks],
                         keys=[tasks[b[0]].path for b in blocks])
        for idx, rs in zip(blocks, worlds):
            if rs is not None:  # a world that kept failing comes back as None: it stays standing
                by_index.update(zip(idx, rs))
            task.advance()
        task.close()
        kept = sorted(by_index)
        world_of = {i: w for w, b in enumerate(blocks) for i in b}
        self._author(ctx, [tasks[i] for i in kept], [infos[i] for i in kept], [by_index[i] for i in kept],
                     hit, [world_of[i] for i in kept])

    def _author(self, ctx, tasks, infos, results, hit, worlds):
        tl = ctx.timeline
        mpu = ctx.scene.meters_per_unit
        # time codes per simulated frame: fallYears per simulated second (real speed: one)
        fy = ctx.params["fallYears"]
        step = 1.0 if fy <= 0 else fy / tl.fps * tl.end / tl.years
        sheds = rubble.plan_sheds(ctx, tasks, results, step)
        records = []
        stride = max(1, int(np.floor(1.0 / (SAMPLES_PER_FRAME * step))))
        for t, (info, d), r, landed in zip(tasks, infos, results, sheds):
            shed_of = {ld.frag: (ld.time, ld.shed) for ld in landed}
            # every fall's track in parent space, converted in one batch: (fragment, fall) -> (disp, quat)
            falls = [(i, f, m) for i in range(len(info.paths)) if r.break_year[i] >= 0
                     for f, m in enumerate(r.motions.get(i, []))]
            local = dict(zip([(i, f) for i, f, _ in falls],
                             author.to_parent_space_many([(info.parent_inv[i], m.pos, m.quat, t.centres[i])
                                                          for i, _, m in falls])))
            for i, path in enumerate(info.paths):
                if r.break_year[i] < 0:
                    continue
                times = disp = quat = None
                parts = []  # (times, disp, quat) per fall (rubble can fall again)
                for f, m in enumerate(r.motions.get(i, [])):
                    dsp, qt = local[i, f]
                    k = author.trim(dsp, qt, 1e-6 / mpu)
                    frames = np.unique(np.append(np.arange(0, k, stride), k - 1))
                    tc = tl.timecode(m.year) + frames * step
                    if parts and tc[0] <= parts[-1][0][-1]:
                        tc = tc + (parts[-1][0][-1] - tc[0]) + 1e-3  # strictly after the last fall
                    parts.append((tc, dsp[frames], qt[frames]))
                if parts:
                    times = np.concatenate([x[0] for x in parts])
                    disp = np.vstack([x[1] for x in parts])
                    quat = author.hemisphere(np.vstack([x[2] for x in parts]))
                    if times[-1] > tl.end:
                        keep = times < tl.end
                        times = np.append(times[keep], tl.end)
                        disp = np.vstack([disp[keep], disp[-1:]])
                        quat = np.vstack([quat[keep], quat[-1:]])
                    if len(times) == 1 and not np.abs(disp).max() > 0:
                        times = disp = quat = None
                records.append((path, float(r.break_year[i]), times, disp, quat,
                                None if times is None else shed_of.get(i)))
        records.sort(key=lambda x: x[0])
        author.write_bake(ctx.layer, records, tl.start)
        heaps = rubble.add_heaps(ctx, tasks, sheds)
        data = dict(ctx.layer.customLayerData)
        data["ruinkitCollapse"] = {
            "buildings": {r.path: {"onset": float(r.onset), "events": len(r.events),
                                   "durability": float(round(r.durability, 6)), "putBack": int(r.stuck),
                                   "world": int(w), "mujocoWarnings": int(r.warnings),
                                   "fell": int((r.break_year >= 0).sum()), "standing": int(r.standing.sum()),
                                   "simulatedSeconds": float(round(r.sim_seconds, 4)), **heaps[r.path]}
                          for r, w in zip(results, worlds)},
            "ignoredExplosions": Vt.IntArray([int(k) for k in np.nonzero(~hit)[0]]),
        }
        ctx.layer.customLayerData = data
        self._physics(ctx, tasks, infos, results)

    def _physics(self, ctx, tasks, infos, results):
        p = ctx.params
        mpu = ctx.scene.meters_per_unit
        stage = ctx.stage
        root = stage.GetDefaultPrim()
        base = str(root.GetPath()) if root else ""
        bodies, joints = [], []
        dens = p["density"] * mpu ** 3
        f32 = float(np.finfo(np.float32).max)
        for t, (info, d), r in zip(tasks, infos, results):
            rot_q = _rotation_quats(info.world)
            inv_q = rot_q * [1.0, -1.0, -1.0, -1.0]
            inv_world = np.linalg.inv(info.world[:, :3, :3]) if len(info.world) else np.zeros((0, 3, 3))
            for i, path in enumerate(info.paths):
                bodies.append((path, dens))
            # each joint lives under the fragments Xform of its (first) fragment, which only the
            # fracture layer defines: mute fracture and the joints go with the fragments they bind
            jroot = [f"{path.rsplit('/', 1)[0]}/RuinJoints" for path in info.paths]
            if p["joints"]:
                for e, (i, j) in enumerate(t.edges):
                    mid = (t.centres[i] + t.centres[j]) / 2
                    force = min(t.areas[e] * p["strength"] * t.edge_scale[e] / mpu, f32)
                    torque = min(force * np.sqrt(t.areas[e]) / mpu, f32)
                    joints.append((f"{jroot[i]}/bond_{e:06d}", info.paths[i], info.paths[j],
                                   _to_local(info.world[i], mid, inv_world[i]), inv_q[i],
                                   _to_local(info.world[j], mid, inv_world[j]), inv_q[j],
                                   force, torque))
            for k, i in enumerate(np.nonzero(t.anchored)[0]):
                joints.append((f"{jroot[i]}/anchor_{k:06d}", None, info.paths[i], t.centres[i],
                               np.array([1.0, 0, 0, 0]), np.zeros(3), inv_q[i], f32, f32))
        bodies.sort()
        phys = ctx.sublayer("physics")
        author.write_physics(phys, f"{base}/RuinPhysics/PhysicsScene", ctx.scene.up_axis, 9.81 / mpu, bodies,
                             joints, list(ctx.scene.ground))


SAMPLES_PER_FRAME = 4  # a fall compressed into a few time codes keeps about this many samples per one


def _surface_material(prim):
    """Material class of a part: ruin:decay:material, else its bound material's name, else None."""
    if not prim:
        return None
    value = authored(prim, "ruin:decay:material")
    if value:
        if str(value) not in decay.MATERIALS:
            raise RuinkitError(f"{prim.GetPath()}: ruin:decay:material must be one of "
                               f"{', '.join(decay.MATERIALS)}, not {value!r}")
        return str(value)
    mat = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()[0]
    return decay.material_class(mat.GetPrim().GetName() if mat else None) or decay.material_class(prim.GetName())


def _num(value, default):
    try:
        return float(value) if value is not None else default
    except (TypeError, ValueError):
        return default


def _worlds(ctx, tasks):
    """Groups of task indices, one physics world each: the buildings of one of the scene's
    blocks (``ctx.blocks``, computed once by the core: buildings whose rubble can reach each
    other, see ``--block-distance``), so a world is also one unit of work of ``ctx.map``."""
    groups = {}
    for i, t in enumerate(tasks):
        blk = ctx.blocks.of(t.path) if ctx.blocks is not None else None
        groups.setdefault(blk.name if blk is not None else t.path, []).append(i)
    return sorted(groups.values())


#: m: spacing of the ground height field, and how far around a block's fragments it reaches
TERRAIN_CELL, TERRAIN_MARGIN = 0.2, 15.0


def _add_terrain(stage, ground_paths, tasks, blocks, up, mpu):
    """Give each block's tasks the height field of the ground meshes around it (terrain.py),
    where that ground is not flat at the block's plane (a flat ground stays the plane)."""
    from ruinkit_collapse import terrain
    from ruinkit_collapse.simulate import frame_zup

    tris = terrain.ground_triangles(stage, ground_paths)
    if not len(tris):
        return
    frame = frame_zup(up)
    for idx in blocks:
        pts = np.concatenate([np.concatenate(tasks[i].shapes) + np.repeat(tasks[i].centres, [len(q) for q in
                                                                                          tasks[i].shapes], 0)
                              for i in idx]) @ frame.T
        floor = min(tasks[i].ground_h for i in idx)
        margin = TERRAIN_MARGIN / mpu
        field = terrain.sample(tris, frame, pts.min(0) - margin, pts.max(0) + margin, TERRAIN_CELL / mpu, floor)
        if field is None or np.abs(field.heights - floor).max() <= 1e-3 / mpu:
            continue
        for i in idx:
            tasks[i].terrain = field


def _ground_tops(stage, ground_paths, bcache, up):
    out = []
    for path in ground_paths:
        prim = stage.GetPrimAtPath(path)
        r = bcache.ComputeWorldBound(prim).ComputeAlignedRange()
        if r.IsEmpty():
            continue
        lo, hi = np.array(r.GetMin()), np.array(r.GetMax())
        out.append((lo, hi, float(hi @ up)))
    return out


def _to_local(world: np.ndarray, point: np.ndarray, inv: np.ndarray) -> np.ndarray:
    """A world point in a prim's local space (``world`` row-vector local-to-world; ``inv``
    the inverse of its linear part, computed once per fragment by the caller)."""
    return (point - world[3, :3]) @ inv


def _rotation_quats(world: np.ndarray) -> np.ndarray:
    """(n, 4) the rotation parts of local-to-world matrices (n, 4, 4) as (w, x, y, z), scale
    removed (one batch: each matrix goes through the same kernels as alone)."""
    from scipy.spatial.transform import Rotation

    if not len(world):
        return np.zeros((0, 4))
    a = np.transpose(world[:, :3, :3], (0, 2, 1))
    u, _, vt = np.linalg.svd(a)
    r = u @ vt
    r[np.linalg.det(r) < 0] *= -1.0
    q = Rotation.from_matrix(r).as_quat()
    return q[:, [3, 0, 1, 2]]
