"""ruinkit's collapse processor: buildings fail over the years and their fragments fall.

Reads the fracture layer (fragments, adjacency), runs each building's degradation schedule
(schedule.py) over its support graph (graph.py), simulates the falls with MuJoCo
(simulate.py) and bakes them as time samples (author.py), plus a UsdPhysics description in
``collapse.physics``. See docs/collapse.md.
"""

from __future__ import annotations

import numpy as np
from pxr import Usd, UsdGeom, Vt

from ruinkit import Param, Processor, tokens
from ruinkit.errors import RuinkitError
from ruinkit_collapse import author
from ruinkit_collapse.core import BuildingTask, collapse_building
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
        Param("events", int, 3, "Partial failure events per large part.", min=0, max=1000),
        Param("destruction", float, 0.3, "Fraction of a large part's fragments its events take out "
              "(ruin:destructible:destruction >= 0 overrides it).", min=0.0, max=1.0),
        Param("lastYear", float, 0.9, "Automatic events happen before this fraction of the years (and early "
              "enough for a fall of maxFallSeconds to end within the timeline).", min=0.0, max=1.0),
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
        Param("reach", float, 2.0, "Static fragments farther than this (m) from a fall are left out of its "
              "simulation.", min=0.0),
        Param("joints", bool, True, "Write FixedJoints between adjacent fragments in the physics layer."),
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
                          break_speed=p["breakSpeed"], max_speed=p["maxSpeed"], max_seconds=p["maxFallSeconds"],
                          reach=p["reach"])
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
            shapes = [solid_shape(s, 0.01 / mpu) for s in d["shapes"]]
            tasks.append(BuildingTask(b.path, ctx.seed_for(b.path), shapes, d["centres"], d["volume"], d["part"],
                                      d["parts"], edges, d["areas"], edge_scale, anchored, up, ground_h, tl.years,
                                      float(onset), destruction, expl, dict(p), sim, tl.years_per_second))
            infos.append((info, d))
        task = ctx.progress.task("simulating buildings", total=len(tasks))
        results = ctx.map(collapse_building, tasks, keys=[t.path for t in tasks])
        task.advance(len(tasks))
        task.close()
        # a block that kept failing comes back as None: its buildings stay standing
        kept = [k for k, r in enumerate(results) if r is not None]
        tasks, infos, results = [tasks[k] for k in kept], [infos[k] for k in kept], [results[k] for k in kept]
        self._author(ctx, tasks, infos, results, hit)

    def _author(self, ctx, tasks, infos, results, hit):
        tl = ctx.timeline
        mpu = ctx.scene.meters_per_unit
        records = []
        for t, (info, d), r in zip(tasks, infos, results):
            for i, path in enumerate(info.paths):
                if r.break_year[i] < 0:
                    continue
                m = r.motions.get(i)
                times = disp = quat = None
                if m is not None:
                    disp, quat = author.to_parent_space(info.parent_inv[i], m.pos, m.quat)
                    k = author.trim(disp, quat, 1e-6 / mpu)
                    disp, quat = disp[:k], quat[:k]
                    if k > 1 or np.abs(disp).max() > 0:
                        times = tl.timecode(m.year) + np.arange(k, dtype=float)
                        if times[-1] > tl.end:
                            keep = times < tl.end
                            times = np.append(times[keep], tl.end)
                            disp = np.vstack([disp[keep], disp[-1:]])
                            quat = np.vstack([quat[keep], quat[-1:]])
                    else:
                        disp = quat = None
                records.append((path, float(r.break_year[i]), times, disp, quat))
        records.sort(key=lambda x: x[0])
        author.write_bake(ctx.layer, records)
        data = dict(ctx.layer.customLayerData)
        data["ruinkitCollapse"] = {
            "buildings": {r.path: {"onset": float(r.onset), "events": len(r.events),
                                   "fell": int((r.break_year >= 0).sum()), "standing": int(r.standing.sum()),
                                   "simulatedSeconds": float(round(r.sim_seconds, 4))} for r in results},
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
            rot_q = [_rotation_quat(info.world[i]) for i in range(len(info.paths))]
            inv_q = [np.array([q[0], -q[1], -q[2], -q[3]]) for q in rot_q]
            for i, path in enumerate(info.paths):
                bodies.append((path, dens))
            jroot = f"{t.path}/RuinJoints"
            if p["joints"]:
                for e, (i, j) in enumerate(t.edges):
                    mid = (t.centres[i] + t.centres[j]) / 2
                    force = min(t.areas[e] * p["strength"] * t.edge_scale[e] / mpu, f32)
                    torque = min(force * np.sqrt(t.areas[e]) / mpu, f32)
                    joints.append((f"{jroot}/bond_{e:06d}", info.paths[i], info.paths[j],
                                   _to_local(info.world[i], mid), inv_q[i], _to_local(info.world[j], mid), inv_q[j],
                                   force, torque))
            for k, i in enumerate(np.nonzero(t.anchored)[0]):
                joints.append((f"{jroot}/anchor_{k:06d}", None, info.paths[i], t.centres[i],
                               np.array([1.0, 0, 0, 0]), np.zeros(3), inv_q[i], f32, f32))
        bodies.sort()
        phys = ctx.sublayer("physics")
        author.write_physics(phys, f"{base}/RuinPhysics/PhysicsScene", ctx.scene.up_axis, 9.81 / mpu, bodies,
                             joints, list(ctx.scene.ground))


def _num(value, default):
    try:
        return float(value) if value is not None else default
    except (TypeError, ValueError):
        return default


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


def _to_local(world: np.ndarray, point: np.ndarray) -> np.ndarray:
    """A world point in a prim's local space (``world`` row-vector local-to-world)."""
    return (point - world[3, :3]) @ np.linalg.inv(world[:3, :3])


def _rotation_quat(world: np.ndarray) -> np.ndarray:
    """The rotation part of a local-to-world matrix as (w, x, y, z), scale removed."""
    from scipy.spatial.transform import Rotation

    a = world[:3, :3].T
    u, _, vt = np.linalg.svd(a)
    r = u @ vt
    if np.linalg.det(r) < 0:
        r = -r
    q = Rotation.from_matrix(r).as_quat()
    return np.array([q[3], q[0], q[1], q[2]])
