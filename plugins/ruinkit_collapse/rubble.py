"""Rubble heaps: the gravel and dust that gather where fallen fragments come to rest.

A fragment that lands breaks: corners, mortar and plaster come off it. Each fall that ends
at rest sheds a share of the fragment's volume, more the harder it landed:

    shed = shedMin + (shedMax - shedMin) * clip((v - SOFT) / (HARD - SOFT), 0, 1)

with v the largest change of velocity (m/s) between two frames of that fall (the impact) and
SOFT, HARD = 2, 10 m/s (a drop from about 0.2 m and 5 m). The fragment keeps the rest: from
the end of its last fall (where it finally lies) it is scaled about its centroid by (1 - shed)^(1/3) (a uniform
scale folded into its ``xformOp:transform:collapse`` samples from then on; the volume is conserved, the
fragment's bottom rises by the same fraction of its half height, inside the heap). Only the
hardest landing of a fragment sheds (a piece that falls again does not shed twice).

The shed volume goes to the heap of the ground cell where its last fall ended (cells of
``heapSize`` metres in the horizontal plane, per building): a heap's volume at year t is the
sum of the shed volumes of the falls that ended in its cell by then, so heaps only grow, and
grow where rubble falls. Each heap is a paraboloid mound of radius r and height
``ASPECT`` r (volume pi/2 ASPECT r^3) at the volume-weighted centre of its falls, on the
lowest bottom among them (the ground, a floor), with ``STONES`` stones on its flanks that
grow with it; its colour is the dust of the material that shed most into it.

Written into the collapse layer, under the building (docs/collapse.md "Rubble heaps"):
``B/RuinRubble/Heaps`` (PointInstancer; prototypes ``Prototypes/Mound_<class>`` and
``Stone_<class>``, materials ``B/RuinMaterials/Rubble_<class>``). Same inputs and seed, same
bytes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, Vt
from scipy.spatial.transform import Rotation

from ruinkit import materials
from ruinkit.arrays import vec3f_array

SOFT, HARD = 2.0, 10.0  # m/s of impact: shedMin below SOFT, shedMax above HARD
ASPECT = 0.45  # mound height / radius
STONES = 5  # stones per heap
#: dust colour of each surface class (ruinkit.materials); None: unknown material
#: (dirty: a heap is darker than the walls it came from, rendered in full sun it read as snow)
DUST = {"brick": (0.47, 0.31, 0.24), "stone": (0.49, 0.47, 0.44), "plaster": (0.56, 0.53, 0.47),
        "concrete": (0.46, 0.46, 0.44), "wood": (0.34, 0.26, 0.19), "glass": (0.44, 0.47, 0.45),
        "metal": (0.34, 0.31, 0.27), None: (0.44, 0.42, 0.40)}


@dataclass
class Landing:
    """One fall that sheds: where and when it ended, what it shed."""

    frag: int
    time: float      # time code at which the fall ends
    pos: np.ndarray  # (3,) world centroid at rest
    bottom: float    # world height of its lowest point at rest
    shed: float      # share of the fragment's volume shed
    volume_m3: float  # volume shed, m^3
    surface: str | None


def shed_share(impact: float, lo: float, hi: float) -> float:
    """Share of a fragment's volume shed by a landing at ``impact`` m/s (module docstring)."""
    return float(lo + (hi - lo) * np.clip((impact - SOFT) / (HARD - SOFT), 0.0, 1.0))


def landings(task, result, surfaces: list, fps: float, mpu: float, tc_of, lo: float, hi: float) -> list:
    """The shedding landings of one building: per fallen fragment, the share its hardest
    landing sheds, where and when its last fall ends.

    task/result: collapse's BuildingTask and BuildingResult; surfaces: per part surface class;
    ``tc_of(motion)``: the time code at which that fall ends."""
    up = np.asarray(task.up, float)
    out = []
    for i in sorted(result.motions):
        best = None
        for m in result.motions[i]:
            pos = np.asarray(m.pos, float)
            if len(pos) < 2:
                continue
            v = np.diff(pos, axis=0) * fps * mpu
            impact = float(np.linalg.norm(np.diff(v, axis=0), axis=1).max()) if len(v) > 1 else 0.0
            if best is None or impact > best[0]:
                best = (impact, m)
        if best is None:
            continue
        impact, _ = best
        share = shed_share(impact, lo, hi)
        if share <= 0:
            continue
        # it sheds where it finally lies: a piece that came to rest on something that fell
        # later falls again, and its dust with it (a heap left at the first rest pose stood
        # 29 m up in the air over the town's street)
        m = result.motions[i][-1]
        q = np.asarray(m.quat[-1], float)
        R = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
        shape = np.asarray(task.shapes[i], float)
        rest = np.asarray(m.pos[-1], float)
        bottom = float((shape @ R.T @ up).min() + rest @ up)
        out.append(Landing(i, float(tc_of(m)), rest, bottom, share,
                           float(task.volume[i]) * share * mpu ** 3, surfaces[int(task.part[i])]))
    return out


@dataclass
class Heap:
    centre: np.ndarray  # (3,) world, on its base
    surface: str | None
    times: np.ndarray   # (k,) sorted time codes of its landings
    volumes: np.ndarray  # (k,) cumulative m^3 after each


def gather(items: list, up: np.ndarray, ground_h: float, cell: float, snap: float) -> list:
    """Landings -> heaps, one per occupied horizontal cell of ``cell`` scene units (sorted by cell)."""
    up = np.asarray(up, float)
    axes = [k for k in range(3) if up[k] == 0]
    cells: dict = {}
    for ld in items:
        key = tuple(int(np.floor(ld.pos[k] / cell)) for k in axes)
        cells.setdefault(key, []).append(ld)
    heaps = []
    for key in sorted(cells):
        group = sorted(cells[key], key=lambda x: (x.time, x.frag))
        w = np.array([g.volume_m3 for g in group])
        P = np.array([g.pos for g in group])
        centre = (P * w[:, None]).sum(0) / w.sum()
        base = min(g.bottom for g in group)
        if base <= ground_h + snap:
            base = ground_h
        centre = centre - (centre @ up) * up + base * up
        by_class: dict = {}
        for g in group:
            by_class[g.surface or ""] = by_class.get(g.surface or "", 0.0) + g.volume_m3
        surface = max(sorted(by_class), key=lambda c: by_class[c]) or None
        times = np.array([g.time for g in group])
        cum = np.cumsum(w)
        ut, last = np.unique(times, return_index=False), []
        for t in ut:
            last.append(cum[np.nonzero(times <= t)[0][-1]])
        heaps.append(Heap(centre, surface, ut, np.array(last)))
    return heaps


def radius_m(volume_m3):
    """Footprint radius (m) of a mound of this volume (paraboloid, height ASPECT x radius)."""
    return (np.asarray(volume_m3, float) / (np.pi / 2 * ASPECT)) ** (1.0 / 3.0)


def mound_mesh(up_index: int, rng: np.random.Generator, rings: int = 5, sides: int = 14):
    """A unit-radius mound (height ASPECT) with a ragged outline, in prototype space."""
    pts = [np.array([0.0, 0.0, ASPECT])]
    wobble = 1.0 + 0.12 * (rng.random(sides) - 0.5)
    for r in range(1, rings + 1):
        rho = r / rings
        a = np.arange(sides) * 2 * np.pi / sides
        rr = rho * wobble * (1.0 + 0.05 * (rng.random(sides) - 0.5))
        h = ASPECT * (1.0 - rho ** 2) * (1.0 + 0.15 * (rng.random(sides) - 0.5)) if r < rings else np.zeros(sides)
        pts.extend(np.stack([rr * np.cos(a), rr * np.sin(a), h], axis=1))
    P = np.array(pts)
    counts, idx = [], []
    for k in range(sides):
        counts.append(3)
        idx.extend([0, 1 + k, 1 + (k + 1) % sides])
    for r in range(rings - 1):
        a0, a1 = 1 + r * sides, 1 + (r + 1) * sides
        for k in range(sides):
            counts.append(4)
            idx.extend([a0 + k, a1 + k, a1 + (k + 1) % sides, a0 + (k + 1) % sides])
    return _to_up(P, up_index), np.array(counts), np.array(idx)


def stone_mesh(up_index: int, rng: np.random.Generator):
    """A unit chunk of rubble: an octahedron with jittered corners (closed, outward)."""
    P = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    P = P * (0.7 + 0.6 * rng.random((6, 1)))
    F = [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]]
    return _to_up(P, up_index), np.full(8, 3), np.array(F).ravel()


def _to_up(P: np.ndarray, up_index: int) -> np.ndarray:
    """Prototype points built Z up, turned to the stage's up axis (Y up: z -> y, y -> -z)."""
    if up_index == 2:
        return P
    return np.stack([P[:, 0], P[:, 2], -P[:, 1]], axis=1)


def _normals(P, counts, idx):
    out, s = [], 0
    for c in counts:
        f = P[idx[s:s + c]]
        n = np.cross(f[1] - f[0], f[2] - f[0])
        n = n / max(np.linalg.norm(n), 1e-12)
        out.extend([n] * c)
        s += c
    return np.array(out)


def heap_arrays(heaps: list, up: np.ndarray, mpu: float, rng: np.random.Generator):
    """Per heap the instances (mound first, then its stones): prototype key, angle and offsets
    that scale with the heap radius, stone sizes (fractions of the radius), orientations."""
    inst = []
    for h, heap in enumerate(heaps):
        spin = rng.random() * 2 * np.pi
        inst.append((h, ("Mound", heap.surface), spin, 0.0, 1.0))
        for _ in range(STONES):
            inst.append((h, ("Stone", heap.surface), rng.random() * 2 * np.pi, 0.35 + 0.55 * rng.random(),
                         0.08 + 0.08 * rng.random()))
    return inst


def _axes(up: np.ndarray):
    up = np.asarray(up, float)
    a = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = a - (a @ up) * up
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(up, e1)


def write_heaps(layer: Sdf.Layer, building: str, heaps: list, up: np.ndarray, up_index: int, mpu: float,
                to_local: np.ndarray, start: float, rng: np.random.Generator) -> int:
    """Author ``building/RuinRubble/Heaps`` (see the module docstring); returns its instances.

    to_local : (4, 4) world -> building-local (row vectors)."""
    if not heaps:
        return 0
    up = np.asarray(up, float)
    e1, e2 = _axes(up)
    inst = heap_arrays(heaps, up, mpu, rng)
    keys = sorted({k for _, k, _, _, _ in inst}, key=lambda k: (k[0], k[1] or ""))
    key_index = {k: n for n, k in enumerate(keys)}
    L3 = to_local[:3, :3]
    lscale = abs(float(np.linalg.det(L3))) ** (1.0 / 3.0)  # local units per world unit
    U, _, Vt_ = np.linalg.svd(L3 / lscale)
    rot_local = Rotation.from_matrix((U @ Vt_).T)  # the building's rotation, world -> local (column vectors)
    times = np.unique(np.concatenate([hp.times for hp in heaps]))
    n = len(inst)
    heap_of = np.array([i[0] for i in inst])
    ang = np.array([i[2] for i in inst])
    rho = np.array([i[3] for i in inst])
    size = np.array([i[4] for i in inst])
    is_mound = rho == 0.0
    centres = np.array([hp.centre for hp in heaps])
    dirs = np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2
    # orientations: mounds turn about up; stones tumble (fixed per instance)
    spin_up = Rotation.from_rotvec(ang[:, None] * up[None])
    tumble = Rotation.from_quat(rng.normal(size=(n, 4)))
    world_rot = Rotation.from_quat(np.where(is_mound[:, None], spin_up.as_quat(), tumble.as_quat()))
    q = (rot_local * world_rot).as_quat()  # xyzw
    orient = np.ascontiguousarray(q[:, [3, 0, 1, 2]], np.float16)

    def state(tc):
        vol = np.array([hp.volumes[np.searchsorted(hp.times, tc, side="right") - 1]
                        if tc >= hp.times[0] else 0.0 for hp in heaps])
        r = radius_m(vol) / mpu  # scene units
        rh = r[heap_of]
        flank = np.where(is_mound, 0.0, ASPECT * rh * (1.0 - rho ** 2) * 0.85)  # stones on the flanks
        pos = centres[heap_of] + dirs * (rho * rh)[:, None] + up * flank[:, None]
        scale = np.where(is_mound, rh, size * rh)
        return np.append(pos, np.ones((n, 1)), axis=1) @ to_local[:, :3], scale * lscale

    with Sdf.ChangeBlock():
        root = f"{building}/RuinRubble"
        _define(layer, root, "Xform")
        mats = f"{building}/RuinMaterials"
        _define(layer, mats, "Scope")
        path = f"{root}/Heaps"
        spec = _define(layer, path, "PointInstancer")
        _define(layer, f"{path}/Prototypes", "Scope")
        protos = []
        for kind, surface in keys:
            name = f"{kind}_{(surface or 'default').capitalize()}"
            mat = f"{mats}/Rubble_{(surface or 'default').capitalize()}"
            _dust_material(layer, mat, DUST.get(surface, DUST[None]))
            P, c, i = mound_mesh(up_index, rng) if kind == "Mound" else stone_mesh(up_index, rng)
            ppath = f"{path}/Prototypes/{name}"
            _mesh(layer, ppath, P, c, i, mat)
            protos.append(ppath)
        rel = Sdf.RelationshipSpec(spec, "prototypes", custom=False)
        rel.targetPathList.explicitItems = [Sdf.Path(p) for p in protos]
        _attr(spec, "protoIndices", Sdf.ValueTypeNames.IntArray,
              Vt.IntArray([key_index[k] for _, k, _, _, _ in inst]))
        _attr(spec, "orientations", Sdf.ValueTypeNames.QuathArray, Vt.QuathArray.FromNumpy(orient))
        pos_a = _attr(spec, "positions", Sdf.ValueTypeNames.Point3fArray)
        sc_a = _attr(spec, "scales", Sdf.ValueTypeNames.Float3Array)
        rad_a = _attr(spec, "ruin:rubble:radius", Sdf.ValueTypeNames.FloatArray)
        vol_a = _attr(spec, "ruin:rubble:volume", Sdf.ValueTypeNames.FloatArray)
        _attr(spec, "ruin:rubble:heapCount", Sdf.ValueTypeNames.Int, len(heaps))
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        # a held sample just before each landing time: a heap grows at the landing, not before
        stamps = [start] if times[0] > start else []
        for t in times.tolist():
            if t - 1e-3 > start and (not stamps or t - 1e-3 > stamps[-1]):
                stamps.append(t - 1e-3)
            stamps.append(t)
        for tc in stamps:
            pos, scale = state(tc)
            vol = np.array([hp.volumes[np.searchsorted(hp.times, tc, side="right") - 1]
                            if tc >= hp.times[0] else 0.0 for hp in heaps])
            layer.SetTimeSample(pos_a.path, tc, vec3f_array(pos))
            layer.SetTimeSample(sc_a.path, tc, vec3f_array(np.repeat(scale[:, None], 3, axis=1)))
            layer.SetTimeSample(rad_a.path, tc, Vt.FloatArray.FromNumpy(
                np.ascontiguousarray(radius_m(vol) / mpu * lscale, np.float32)))
            layer.SetTimeSample(vol_a.path, tc, Vt.FloatArray.FromNumpy(np.ascontiguousarray(vol, np.float32)))
            pad = scale.max() * 1.3
            lo, hi = np.minimum(lo, pos.min(0) - pad), np.maximum(hi, pos.max(0) + pad)
        _attr(spec, "extent", Sdf.ValueTypeNames.Float3Array, vec3f_array(np.stack([lo, hi])))
    return n


def plan_sheds(ctx, tasks, results, step: float) -> list:
    """Per building, its shedding landings (:func:`landings`), for the bake (which shrinks the
    fragments) and for :func:`add_heaps` (which gathers what they shed).

    ``step``: time codes per simulated frame (the bake's)."""
    p = ctx.params
    tl = ctx.timeline
    stage = ctx.stage
    out = []
    for t, r in zip(tasks, results):
        surfaces = []
        for path, _ in t.parts:
            try:
                surfaces.append(materials.prim_surface_class(stage.GetPrimAtPath(path)))
            except ValueError:
                surfaces.append(None)

        def tc_of(m):
            return min(tl.timecode(m.year) + (len(m.pos) - 1) * step, tl.end)

        items = landings(t, r, surfaces, tl.fps, ctx.scene.meters_per_unit, tc_of, p["shedMin"], p["shedMax"])
        out.append([ld for ld in items if ld.volume_m3 > 0])
    return out


def add_heaps(ctx, tasks, sheds: list) -> dict:
    """The collapse processor's one call after its bake: the heaps of every building, from
    :func:`plan_sheds`. Returns per building its heap count and shed volume (m^3), for the run
    record."""
    tl = ctx.timeline
    mpu = ctx.scene.meters_per_unit
    stage = ctx.stage
    xcache = UsdGeom.XformCache(Usd.TimeCode.Default())
    cell = ctx.params["heapSize"] / mpu
    stats = {}
    for t, items in zip(tasks, sheds):
        heaps = gather(items, t.up, t.ground_h, cell, 0.3 / mpu)
        bprim = stage.GetPrimAtPath(t.path)
        to_local = np.linalg.inv(np.array(xcache.GetLocalToWorldTransform(bprim)))
        up_index = int(np.argmax(np.abs(t.up)))
        write_heaps(ctx.layer, t.path, heaps, t.up, up_index, mpu, to_local, tl.start,
                    np.random.default_rng(ctx.seed_for(t.path + "/RuinRubble")))
        stats[t.path] = {"heaps": len(heaps), "shedM3": float(round(sum(ld.volume_m3 for ld in items), 6))}
    return stats


def _define(layer, path, type_name):
    spec = Sdf.CreatePrimInLayer(layer, path)
    spec.specifier = Sdf.SpecifierDef
    spec.typeName = type_name
    return spec


def _attr(spec, name, type_name, value=None, uniform=False):
    a = Sdf.AttributeSpec(spec, name, type_name, Sdf.VariabilityUniform if uniform else Sdf.VariabilityVarying)
    if value is not None:
        a.default = value
    return a


def _mesh(layer, path, P, counts, idx, material):
    m = _define(layer, path, "Mesh")
    m.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=["MaterialBindingAPI"]))
    _attr(m, "points", Sdf.ValueTypeNames.Point3fArray, vec3f_array(P))
    _attr(m, "faceVertexCounts", Sdf.ValueTypeNames.IntArray, Vt.IntArray([int(c) for c in counts]))
    _attr(m, "faceVertexIndices", Sdf.ValueTypeNames.IntArray, Vt.IntArray([int(i) for i in idx]))
    nrm = _attr(m, "normals", Sdf.ValueTypeNames.Normal3fArray, vec3f_array(_normals(P, counts, idx)))
    nrm.SetInfo("interpolation", "faceVarying")
    _attr(m, "subdivisionScheme", Sdf.ValueTypeNames.Token, "none", uniform=True)
    _attr(m, "extent", Sdf.ValueTypeNames.Float3Array, vec3f_array(np.stack([P.min(0), P.max(0)])))
    rel = Sdf.RelationshipSpec(m, "material:binding", custom=False)
    rel.targetPathList.explicitItems = [Sdf.Path(material)]


def _dust_material(layer, path, color):
    if layer.GetPrimAtPath(path):
        return
    mat = _define(layer, path, "Material")
    sh = _define(layer, f"{path}/PreviewSurface", "Shader")
    _attr(sh, "info:id", Sdf.ValueTypeNames.Token, "UsdPreviewSurface", uniform=True)
    _attr(sh, "inputs:diffuseColor", Sdf.ValueTypeNames.Color3f, Gf.Vec3f(*color))
    _attr(sh, "inputs:roughness", Sdf.ValueTypeNames.Float, 0.95)
    _attr(sh, "outputs:surface", Sdf.ValueTypeNames.Token)
    out = Sdf.AttributeSpec(mat, "outputs:surface", Sdf.ValueTypeNames.Token)
    out.connectionPathList.explicitItems = [Sdf.Path(f"{path}/PreviewSurface.outputs:surface")]
