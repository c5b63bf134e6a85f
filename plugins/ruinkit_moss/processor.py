"""The moss processor: per-vertex moss coverage over the years, written as primvars,
displayColor, a moss material network and (with OpenImageIO) baked textures.

See docs/moss.md for the model, the parameters and what is written.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pxr import Sdf, Usd, UsdGeom, UsdShade, Vt

from ruinkit import Param, Processor, standing
from ruinkit import tokens
from ruinkit.errors import RuinkitError
from ruinkit.processor import Vec3
from ruinkit.scene import visible_meshes
from ruinkit_moss import textures as T
from ruinkit.preview import moss_mask
from ruinkit_moss.coverage import (CoverageModel, Ledges, contrast, coverage_over_time, exposure_weight,
                                   height_fraction, sun_facing, value_noise)
from ruinkit_moss.occlusion import Occluders, ambient_occlusion, have_embree
from ruinkit.arrays import transform_points, world_matrix
from ruinkit_moss.coverage import vertex_normals
from ruinkit_moss.scene_read import (BaseLook, MeshGeometry, corner_values, piece_geometry, read_geometry,
                                     read_look, read_primvar)

MOSS_START = moss_mask.START
MOSS_RATE = moss_mask.RATE
MOSS_AMOUNT = "inputs:mossAmount"
MOSS_YEAR = f"inputs:{moss_mask.YEAR_INPUT}"
TEXTURE_DIR = "moss_textures"
COVERAGE_GRID = 256  # largest side of the grid coverage is rasterised into before baking
BAKE_PIXELS = 1_000_000  # most texels rasterised per baked look
SETTLE_YEARS = 1.0  # a falling fragment takes its resting pose's rate this long after it breaks


@dataclass
class _Target:
    """One mesh that gathers moss, with everything computed for it."""

    path: str
    geom: MeshGeometry
    group: str
    points0: np.ndarray
    normals0: np.ndarray
    strength: float
    onset: float
    color: np.ndarray
    break_year: float = -1.0
    cut_start: np.ndarray | None = None  # (corners,) start year of the corners of cut faces (inf: never)
    end_points: np.ndarray | None = None
    end_normals: np.ndarray | None = None
    material: str | None = None
    subsets: list[tuple[str, str]] = field(default_factory=list)  # (subset path, material path)
    subset_faces: dict[str, np.ndarray] = field(default_factory=dict)  # subset path -> its valid face indices
    bare_faces: np.ndarray | None = None  # (faces,) bool: faces moss never grows on (glass)
    st: tuple | None = None  # (values, interpolation)
    # filled by the model: the static per-corner mask
    start: np.ndarray | None = None  # (corners,) year moss arrives
    rate: np.ndarray | None = None  # (corners,) coverage per year after that

    def coverage(self, years) -> np.ndarray:
        """(k, corners) float32 coverage at each of ``years``, as every reader computes it."""
        return np.stack([moss_mask.coverage(self.start, self.rate, y) for y in np.atleast_1d(years)])


class MossProcessor(Processor):
    """Moss and lichen creep over walls and rubble: coverage primvars, colours, material, textures."""

    name = "moss"
    version = "1"
    after = ("fracture", "collapse")
    scope = "block"  # weathers its block's buildings: runs per block on workers with shards

    @classmethod
    def scope_for(cls, params) -> str:
        """Moss on the ground or the props (one site-wide mesh, most often) is a whole-scene run."""
        return "scene" if params.get("ground") or params.get("props") else cls.scope
    params = (
        Param("enabled", bool, True, "Whether moss grows (per prim: ruin:moss:enabled).",
              schema_attr="ruin:moss:enabled"),
        Param("strength", float, 1.0, "s in f = s*t*(1-h): growth speed multiplier.", min=0, max=100,
              schema_attr="ruin:moss:strength"),
        Param("onset", float, 0.0, "Year moss starts to grow.", min=0, schema_attr="ruin:moss:onset"),
        Param("color", Vec3, Vec3((0.22, 0.32, 0.12)), "Moss colour (linear RGB).",
              schema_attr="ruin:moss:color"),
        Param("fullYears", float, 170.0, "Years to full coverage on the reference surface (an open "
              "vertical wall at strength 1, rate 1); favourable spots get there sooner.", min=0.01),
        Param("heightWeight", float, 0.7, "beta: weight of the reference height term (1 = pure "
              "(1 - h)).", min=0, max=1),
        Param("upWeight", float, 3.0, "Extra growth on up-facing surfaces.", min=0),
        Param("downWeight", float, 0.7, "Less growth on down-facing surfaces.", min=0, max=1),
        Param("occlusion", bool, True, "Ambient occlusion cue (Embree rays): crevices gather more."),
        Param("occlusionWeight", float, 0.8, "Extra growth in fully occluded crevices.", min=0),
        Param("occlusionRays", int, 16, "Rays per vertex for the occlusion cue.", min=1, max=256),
        Param("occlusionRadius", float, 1.0, "Metres within which a hit counts as occlusion.", min=1e-4),
        Param("rayBudget", int, 8_000_000, "Most occlusion rays per pose; above it fewer rays per "
              "vertex, then a subset of vertices.", min=1),
        Param("groundWeight", float, 6.0, "Extra growth near the ground (the splash zone).", min=0),
        Param("groundDistance", float, 0.5, "Metres over which the ground cue fades.", min=0),
        Param("groundBand", float, 1.0, "How far the patches merge into one damp band at the foot of "
              "shaded walls (0: as patchy as anywhere; 1: no patches at the very foot).", min=0, max=1),
        Param("vegetationWeight", float, 0.4, "Extra growth near trees and other vegetation.", min=0),
        Param("vegetationDistance", float, 3.0, "Metres over which the vegetation cue fades.", min=0),
        Param("sunWeight", float, 0.85, "How much faces towards the sun dry out and faces away from it "
              "gather (0: no sun cue).", min=0, max=0.9),
        Param("sun", Vec3, Vec3((0.0, 0.0, 0.0)), "Direction sunlight travels; (0,0,0) takes the scene's "
              "first DistantLight, else the preview's default sun."),
        Param("dripWeight", float, 1.2, "Extra growth in drip streaks below ledges, sills and roof "
              "edges.", min=0),
        Param("dripLength", float, 1.6, "Metres a drip streak runs down below a ledge.", min=0),
        Param("dripReach", float, 0.35, "Metres sideways from a ledge point a streak reaches.", min=0),
        Param("patchiness", float, 0.85, "0: an even cover; towards 1: moss in patches with bare "
              "surface between.", min=0, max=0.99),
        Param("patchSize", float, 1.0, "Metres across a moss patch.", min=0.01),
        Param("colonisationYears", float, 20.0, "Years over which patches arrive (a slow noise field "
              "delays where moss starts; 0: everywhere at the onset).", min=0),
        Param("sampleYears", float, 5.0, "Years between time samples (USD interpolates between).",
              min=0.01),
        Param("props", bool, False, "Also grow moss on props."),
        Param("ground", bool, False, "Also grow moss on the ground meshes."),
        Param("texture", str, "", "A tileable moss texture; empty generates one."),
        Param("tileSize", int, 256, "Size in pixels of the generated moss tile.", min=8, max=4096),
        Param("tileRepeats", float, 8.0, "Moss tile repeats per UV unit.", min=0.01),
        Param("bake", bool, True, "Bake moss-blended copies of the base textures."),
        Param("bakeEpochs", int, 3, "How many baked textures per material over the timeline.", min=1,
              max=32),
        Param("bakeResolution", int, 1024, "Largest side of a baked texture in pixels.", min=8, max=8192),
    )

    def describe(self, ctx) -> list[str]:
        targets = _target_prims(ctx)
        return [f"{len(targets)} mesh(es) gather moss"]

    def run(self, ctx) -> None:
        plan = _plan(ctx)
        _author(ctx, plan)


# ----------------------------------------------------------------------------- reading

def _model(params) -> CoverageModel:
    return CoverageModel(full_years=params["fullYears"], height_weight=params["heightWeight"],
                         up_weight=params["upWeight"], down_weight=params["downWeight"],
                         occlusion_weight=params["occlusionWeight"] if params["occlusion"] else 0.0,
                         ground_weight=params["groundWeight"], ground_distance=params["groundDistance"],
                         vegetation_weight=params["vegetationWeight"],
                         vegetation_distance=params["vegetationDistance"],
                         sun_weight=params["sunWeight"], drip_weight=params["dripWeight"],
                         patchiness=params["patchiness"], ground_band=params["groundBand"])


def _target_prims(ctx) -> list[Usd.Prim]:
    stage = ctx.stage
    roots = [b.path for b in ctx.scene.buildings]
    if ctx.params["props"]:
        roots += list(ctx.scene.props)
    if ctx.params["ground"]:
        roots += list(ctx.scene.ground)
    seen, out = set(), []
    for path in sorted(roots):
        prim = stage.GetPrimAtPath(path)
        if not prim or not prim.IsActive():
            continue
        for m in visible_meshes(prim):
            key = str(m.GetPath())
            if key not in seen:
                seen.add(key)
                out.append(m)
    return sorted(out, key=lambda p: str(p.GetPath()))


class _PrimParams:
    """``ctx.param_for`` with the answers of ancestors remembered: thousands of fragments
    under one building ask the same ancestors. Each prim is asked once for its authored
    ``ruin:moss:*`` properties; a prim with none of them shares its parent's answers."""

    def __init__(self, ctx):
        self.ctx = ctx
        self.attr = {p.name: p.schema_attr for p in ctx.processor.params if p.schema_attr}
        spaces = {a.rsplit(":", 1)[0] for a in self.attr.values()}
        self.namespace = spaces.pop() if len(spaces) == 1 else None
        self.values: dict[Sdf.Path, dict] = {}

    def _authored(self, p: Usd.Prim) -> list[str]:
        """The parameters authored (with a value) on ``p`` itself."""
        if self.namespace is not None:
            names = {prop.GetName() for prop in p.GetAuthoredPropertiesInNamespace(self.namespace)}
            cand = [n for n, a in self.attr.items() if a in names]
        else:
            cand = list(self.attr)
        out = []
        for n in cand:
            attr = p.GetAttribute(self.attr[n])
            if attr and attr.HasAuthoredValue():
                out.append(n)
        return out

    def _of(self, prim: Usd.Prim) -> dict:
        chain, p, base = [], prim, None
        while p and p.IsValid() and not p.IsPseudoRoot():
            path = p.GetPath()
            if path in self.values:
                base = self.values[path]
                break
            chain.append((p, path))
            p = p.GetParent()
        if base is None:  # nothing above is authored: the run's values
            base = {n: self.ctx.params[n] for n in self.attr}
        for q, path in reversed(chain):  # from the highest ancestor not asked yet down to the prim
            own = self._authored(q)
            if own:
                base = dict(base)
                for n in own:
                    base[n] = self.ctx.param_for(q, n)
            self.values[path] = base
        return base

    def __call__(self, prim: Usd.Prim, name: str):
        return self._of(prim)[name]


def _cut_faces(subsets: list, own_material: str | None) -> np.ndarray | None:
    """Face indices of the cut (interior) faces of a fragment: the materialBind GeomSubsets
    bound to another material than the mesh, or named interior/cut.

    subsets : [(UsdGeom.Subset, its bound UsdShade.Material or None)] of the fragment
    """
    faces = []
    for subset, mat in subsets:
        name = subset.GetPrim().GetName().lower()
        other = mat is not None and str(mat.GetPath()) != own_material
        if other or "interior" in name or "cut" in name:
            idx = subset.GetIndicesAttr().Get()
            if idx:
                faces.append(np.asarray(idx, dtype=np.int64))
    return np.concatenate(faces) if faces else None


def _break_year(prim: Usd.Prim, cache: dict | None = None) -> float:
    """A fragment's ``ruin:fragment:breakYear`` (-1: it stands); ``cache`` (path -> year)
    saves asking again for the neighbours every fragment lists."""
    if cache is not None:
        key = prim.GetPath()
        if key not in cache:
            cache[key] = _break_year(prim)
        return cache[key]
    attr = prim.GetAttribute(tokens.FRAGMENT_BREAK_YEAR)
    if attr and attr.HasAuthoredValue():
        value = attr.Get()
        if value is not None and np.isfinite(value):
            return float(value)
    return -1.0


def _bound_materials(prims: list) -> list[UsdShade.Material | None]:
    """The bound material (or None) of each prim, in one batched call."""
    if not prims:
        return []
    mats = UsdShade.MaterialBindingAPI.ComputeBoundMaterials(prims)[0]
    return [m if m and m.GetPrim().IsValid() else None for m in mats]


def _plan(ctx) -> list[_Target]:
    stage, params, tl = ctx.stage, ctx.params, ctx.timeline
    up_i = ctx.scene.up_index
    up = np.eye(3)[up_i]
    mpu = ctx.scene.meters_per_unit or 1.0
    t0, t_end = Usd.TimeCode(tl.timecode(0.0)), Usd.TimeCode(tl.end)
    model = _model(params)
    prims = _target_prims(ctx)
    task = ctx.progress.task("reading meshes", total=len(prims))
    param_for = _PrimParams(ctx)
    glass_cache: dict[str, bool] = {}
    break_years: dict[str, float] = {}
    # the bindings of every mesh and of every GeomSubset, each in one batched call
    all_subsets = [UsdGeom.Subset.GetAllGeomSubsets(UsdGeom.Imageable(p)) for p in prims]
    bound = _bound_materials(prims)
    flat = [sub for subs in all_subsets for sub in subs]
    flat_bound = iter(_bound_materials([sub.GetPrim() for sub in flat]))
    subset_bound = [[(sub, next(flat_bound)) for sub in subs] for subs in all_subsets]
    targets: list[_Target] = []
    rest_poses: list[np.ndarray] = []  # world matrix of each target at year 0
    end_poses: dict[int, np.ndarray] = {}  # target index -> its world matrix at the end, when it moved
    st = standing.of(ctx)  # the core's one read of the geometry, shared with ivy and trees
    piece_of = st.index()
    for k, prim in enumerate(prims):
        task.advance()
        if not param_for(prim, "enabled"):
            continue
        path = str(prim.GetPath())
        piece = piece_of.get(path)
        if piece is not None:
            geom = piece_geometry(st, piece)
        else:  # not read as standing (invisible, or broken: read_geometry says why)
            try:
                geom = read_geometry(prim, t0)
            except ValueError as exc:
                raise RuinkitError(f"{path}: {exc}") from None
        if not len(geom.points_local):
            continue
        if not np.isfinite(geom.points_local).all():
            raise RuinkitError(f"{path}: its points are not finite")
        m_rest = world_matrix(prim, t0) if piece is None else st.rest[piece]
        # height is normalised over the object: the whole building (parts are often one
        # floor each, and fragments must keep their wall's gradient), else the mesh itself
        building = ctx.scene.building_of(path)
        group = building.path if building is not None else path
        color = np.asarray(param_for(prim, "color"), dtype=np.float64)
        t = _Target(path, geom, group, None, None, float(param_for(prim, "strength")),
                    float(param_for(prim, "onset")), color)
        mat = bound[k]
        t.material = str(mat.GetPath()) if mat else None
        bare = []
        subsets = subset_bound[k]
        for subset, smat in subsets:
            if smat is not None and subset.GetFamilyNameAttr().Get() == UsdShade.Tokens.materialBind:
                t.subsets.append((str(subset.GetPath()), str(smat.GetPath())))
                idx = np.asarray(subset.GetIndicesAttr().Get() or [], np.int64)
                t.subset_faces[str(subset.GetPath())] = idx[(idx >= 0) & (idx < len(geom.face_counts))]
                if is_glass(smat, glass_cache):
                    bare.append(np.asarray(subset.GetIndicesAttr().Get() or [], np.int64))
        t.subsets.sort()
        if mat is not None and is_glass(mat, glass_cache):
            if not any(not is_glass(UsdShade.Material(stage.GetPrimAtPath(mp)), glass_cache) for _, mp in t.subsets):
                continue  # a pane of glass (its cut faces glass too): no moss, nothing written
            covered = np.zeros(len(geom.face_counts), bool)
            for sp, mp in t.subsets:
                if not is_glass(UsdShade.Material(stage.GetPrimAtPath(mp)), glass_cache):
                    covered[t.subset_faces[sp]] = True
            t.bare_faces = ~covered
        if bare:
            faces = np.concatenate(bare)
            mask = np.zeros(len(geom.face_counts), bool) if t.bare_faces is None else t.bare_faces
            mask[faces[(faces >= 0) & (faces < len(mask))]] = True
            t.bare_faces = mask
        t.break_year = _break_year(prim, break_years)
        if prim.HasAPI(tokens.FRAGMENT_API):
            cut = _cut_faces(subsets, t.material)
            if cut is not None:
                t.cut_start = _cut_start(prim, geom, cut, t.break_year, break_years)
            if t.break_year >= 0:
                if piece is not None and np.isfinite(st.break_year[piece]):
                    m0, m1 = st.rest[piece], st.end[piece]
                else:
                    m0 = UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(t0)
                    m1 = UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(t_end)
                if not _same_matrix(m0, m1):
                    end_poses[len(targets)] = np.asarray(m1, np.float64).reshape(4, 4)
        targets.append(t)
        rest_poses.append(m_rest)
    task.close()
    if not targets:
        return targets
    # world points and vertex normals of every target in one pass (rest pose; end pose of the fallen)
    for (pts, nrm), t in zip(_world_poses([t.geom for t in targets], rest_poses), targets):
        t.points0, t.normals0 = pts, nrm
    fallen = sorted(end_poses)
    for (pts, nrm), i in zip(_world_poses([targets[i].geom for i in fallen], [end_poses[i] for i in fallen]), fallen):
        targets[i].end_points, targets[i].end_normals = pts, nrm
    _exposure(ctx, targets, model, up, up_i, mpu, t0, t_end)
    return targets


def _world_poses(geoms: list[MeshGeometry], mats: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
    """``world_pose`` of many meshes at once: (world points, unit vertex normals) of each
    mesh placed by its matrix (the normals of all meshes in one pass; the same numbers)."""
    if not geoms:
        return []
    pts = [transform_points(g.points_local, m) for g, m in zip(geoms, mats)]
    sizes = np.array([len(p) for p in pts], np.int64)
    off = np.concatenate([[0], np.cumsum(sizes)])
    tris = np.concatenate([g.triangles + off[i] for i, g in enumerate(geoms)])
    nrm = vertex_normals(np.concatenate(pts), tris)
    det = np.linalg.det(np.stack([np.asarray(m)[:3, :3] for m in mats]))
    flip = np.array([g.left_handed for g in geoms]) != (det < 0)  # a mirroring transform flips the winding
    return [(p, -nrm[off[i]:off[i + 1]] if flip[i] else nrm[off[i]:off[i + 1]]) for i, p in enumerate(pts)]


def _same_matrix(a, b, tol: float = 1e-6) -> bool:
    return bool(np.allclose(np.array(a), np.array(b), atol=tol))


def _cut_start(prim: Usd.Prim, geom: MeshGeometry, cut_faces: np.ndarray, break_year: float,
               break_years: dict | None = None) -> np.ndarray:
    """Start year per face corner: the corners of cut faces start when the cut is exposed
    (the fragment's break year, else its first neighbour's; inf when it never is), the others
    at 0."""
    exposed = break_year if break_year >= 0 else np.inf
    if not np.isfinite(exposed):
        rel = prim.GetRelationship(tokens.FRAGMENT_NEIGHBORS)
        years = []
        for target in (rel.GetTargets() if rel else []):
            other = prim.GetStage().GetPrimAtPath(target)
            if other:
                y = _break_year(other, break_years)
                if y >= 0:
                    years.append(y)
        if years:
            exposed = min(years)
    valid = cut_faces[(cut_faces >= 0) & (cut_faces < len(geom.face_counts))]
    is_cut = np.zeros(len(geom.face_counts), dtype=bool)
    is_cut[valid] = True
    return np.where(np.repeat(is_cut, geom.face_counts), exposed, 0.0)


def _all_triangles(ctx, pose: str, known: dict[str, np.ndarray]) -> np.ndarray:
    """World-space triangles (t, 3, 3) of every visible mesh in ``pose`` ("rest": year 0,
    "end": the last time code), from the core's reader.

    known : prim path -> (t, 3, 3) triangles already computed (the moss targets)
    """
    st = standing.of(ctx)
    rest = np.array([i for i, p in enumerate(st.paths) if p not in known], np.int64)
    chunks = list(known.values())
    if len(rest):
        chunks.append(st.triangles(pose, rest, outward=False))
    return np.concatenate(chunks) if chunks else np.zeros((0, 3, 3))


def _ground_level(ctx, up_i: int, t0, fallback: float) -> float:
    cache = UsdGeom.BBoxCache(t0, [UsdGeom.Tokens.default_, UsdGeom.Tokens.render])
    tops = []
    for path in ctx.scene.ground:
        prim = ctx.stage.GetPrimAtPath(path)
        if prim:
            r = cache.ComputeWorldBound(prim).ComputeAlignedRange()
            if not r.IsEmpty():
                tops.append(float(r.GetMax()[up_i]))
    return min(tops) if tops else fallback


def _vegetation_boxes(ctx, t0) -> np.ndarray:
    cache = UsdGeom.BBoxCache(t0, [UsdGeom.Tokens.default_, UsdGeom.Tokens.render])
    boxes = []
    for path in list(ctx.scene.trees) + list(ctx.scene.vegetation):
        prim = ctx.stage.GetPrimAtPath(path)
        if prim:
            r = cache.ComputeWorldBound(prim).ComputeAlignedRange()
            if not r.IsEmpty():
                boxes.append([list(r.GetMin()), list(r.GetMax())])
    return np.asarray(boxes, dtype=np.float64).reshape(-1, 2, 3)


def _box_distance(points: np.ndarray, boxes: np.ndarray) -> np.ndarray | None:
    if not len(boxes):
        return None
    best = np.full(len(points), np.inf)
    for lo, hi in boxes:
        d = np.maximum(np.maximum(lo - points, points - hi), 0.0)
        best = np.minimum(best, np.linalg.norm(d, axis=1))
    return best


def _exposure(ctx, targets: list[_Target], model: CoverageModel, up, up_i, mpu, t0, t_end) -> None:
    """Fill each target's static mask: per face corner, the year moss arrives and its rate.

    The cues that depend on where a point is (height, occlusion, ground, vegetation) are
    computed per vertex; those that depend on which way a face looks (facing, sun, drip
    streaks) per corner, with the face's own normal, so a sill's top and the wall below it
    get their own values though they share vertices.
    """
    params = ctx.params
    groups: dict[str, list[float]] = {}
    for t in targets:
        h = t.points0[:, up_i]
        lo, hi = groups.get(t.group, (np.inf, -np.inf))
        groups[t.group] = (min(lo, float(h.min())), max(hi, float(h.max())))
    scene_min = min(float(t.points0[:, up_i].min()) for t in targets)
    ground = _ground_level(ctx, up_i, t0, scene_min)
    boxes = _vegetation_boxes(ctx, t0)
    sun = sun_travel(ctx.stage, up_i, ctx.params["sun"])
    use_occ = params["occlusion"] and params["occlusionWeight"] > 0
    if use_occ and not have_embree():
        raise RuinkitError("moss occlusion needs embreex: pip install embreex, or --set moss.occlusion=false")
    radius = params["occlusionRadius"] / mpu
    offset = 1e-3 / mpu
    seed = int(ctx.rng("moss:patches").integers(1 << 62))
    patch_cell = params["patchSize"] / mpu

    def occlusion_for(occluders, pts_list, nrm_list, key) -> list[np.ndarray]:
        if not use_occ:
            return [None] * len(pts_list)
        sizes = [len(p) for p in pts_list]
        pts, nrm = np.concatenate(pts_list), np.concatenate(nrm_list)
        occ, _ = ambient_occlusion(occluders, pts, nrm, rays=params["occlusionRays"], radius=radius,
                                   offset=offset, budget=params["rayBudget"], rng=ctx.rng(key))
        return np.split(occ, np.cumsum(sizes)[:-1])

    corner_normals0 = _corner_normals_of(targets, [t.points0 for t in targets], [t.normals0 for t in targets])
    # drip streaks run down from what catches rain: points on up-facing faces (sill tops,
    # cornices, ledges, roof edges), each face's corners and centre
    ledges = []
    if model.drip_weight > 0:
        for t, cn in zip(targets, corner_normals0):
            flat = cn @ up > 0.7
            ledges.append(t.points0[t.geom.face_indices[flat]])
            tri_up = flat[t.geom.corners[:, 0]]
            if tri_up.any():
                ledges.append(t.points0[t.geom.triangles[tri_up]].mean(axis=1))
    ledges = Ledges(np.concatenate(ledges) if ledges else np.zeros((0, 3)), up, params["dripLength"] / mpu,
                    params["dripReach"] / mpu)

    # the noise fields stay with the surface (sampled where it was built), per vertex, for
    # all targets in one pass: patches (where moss thrives) and arrival (where it starts first)
    sizes = np.cumsum([len(t.points0) for t in targets])[:-1]
    all_points = np.concatenate([t.points0 for t in targets])
    patches = (np.split(contrast(value_noise(all_points, patch_cell, seed, octaves=2)), sizes)
               if model.patchiness > 0 else [None] * len(targets))
    arrival = np.split(value_noise(all_points, 2.0 * patch_cell, seed ^ 0x5EED, octaves=1), sizes)
    # height over the object as built, per corner of each target
    h01 = [height_fraction(t.points0[:, up_i], *groups[t.group])[t.geom.face_indices] for t in targets]

    def weights(sel, pts_list, cnrm, occ_list, standing: bool):
        """The exposure weight of every corner of the targets ``sel`` (indices), posed at
        ``pts_list``, in one pass (each cue is per corner: the same numbers as target by target)."""
        off = np.concatenate([[0], np.cumsum([len(p) for p in pts_list])]).astype(np.int64)
        cv = np.concatenate([targets[i].geom.face_indices + off[k] for k, i in enumerate(sel)])
        pts = np.concatenate(pts_list)
        gd = ((pts[:, up_i] - ground) * mpu)[cv]
        vd = _box_distance(pts, boxes)
        drip = ledges.streaks(pts[cv], cnrm) if standing else None
        occ = None if occ_list is None or occ_list[0] is None else np.concatenate(occ_list)[cv]
        patch = None if patches[0] is None else np.concatenate([patches[i] for i in sel])[cv]
        return exposure_weight(np.concatenate([h01[i] for i in sel]), cnrm, up, occ, gd,
                               None if vd is None else (vd * mpu)[cv], model,
                               sun=sun_facing(cnrm, up, sun), drip=drip, patch=patch)

    occ0 = [None] * len(targets)
    if use_occ:
        task = ctx.progress.task("occlusion rays", total=1)
        known = {t.path: t.points0[t.geom.triangles] for t in targets}
        occ0 = occlusion_for(Occluders(_all_triangles(ctx, "rest", known)), [t.points0 for t in targets],
                             [t.normals0 for t in targets], "occlusion:start")
        task.close()
    fallen = [i for i, t in enumerate(targets) if t.end_points is not None]
    occ1 = [None] * len(fallen)
    if fallen and use_occ:
        # targets that did not fall are where they were (only collapse moves building meshes)
        known = {t.path: (t.points0 if t.end_points is None else t.end_points)[t.geom.triangles]
                 for t in targets}
        occ1 = occlusion_for(Occluders(_all_triangles(ctx, "end", known)),
                             [targets[i].end_points for i in fallen],
                             [targets[i].end_normals for i in fallen], "occlusion:end")
    colonise = params["colonisationYears"]
    rate_scale_ = 1.0 / max(model.full_years, 1e-9)
    end_year = float(ctx.timeline.years)
    task = ctx.progress.task("moss masks", total=1)
    every = list(range(len(targets)))
    corners = np.array([len(t.geom.face_indices) for t in targets], np.int64)
    c_off = np.concatenate([[0], np.cumsum(corners)])
    w0 = weights(every, [t.points0 for t in targets], np.concatenate(corner_normals0), occ0, True)
    # patches arrive at their own time: a slow noise field delays colonisation
    delay = colonise * np.concatenate([arrival[i][t.geom.face_indices] for i, t in enumerate(targets)])
    start = np.repeat([t.onset for t in targets], corners) + delay
    for i, t in enumerate(targets):
        if t.cut_start is not None:
            a, b = c_off[i], c_off[i + 1]
            start[a:b] = np.maximum(start[a:b], t.cut_start + np.where(np.isfinite(t.cut_start), delay[a:b], 0.0))
    rate = np.repeat([t.strength * rate_scale_ for t in targets], corners) * w0
    if fallen:
        # a fallen fragment: the integral over its two poses, as one ramp that is exact
        # where moss starts and where it is full (or at the end of the timeline)
        ends = [targets[i].end_points for i in fallen]
        w1 = weights(fallen, ends, np.concatenate(
            _corner_normals_of([targets[i] for i in fallen], ends, [targets[i].end_normals for i in fallen])),
            occ1, False)
        f_off = np.concatenate([[0], np.cumsum(corners[fallen])])
        chunk: list[int] = []
        for k, i in enumerate(fallen + [None]):  # in chunks of about 250k corners (the yearly table: 51 rows)
            if i is not None:
                chunk.append(k)
                if f_off[k + 1] - f_off[chunk[0]] < 250_000 and k + 1 < len(fallen):
                    continue
            if not chunk:
                break
            rows = np.concatenate([np.arange(c_off[fallen[j]], c_off[fallen[j] + 1]) for j in chunk])
            fr = slice(f_off[chunk[0]], f_off[chunk[-1] + 1])
            settle = np.repeat([targets[fallen[j]].break_year + SETTLE_YEARS for j in chunk], corners[[fallen[j] for j in chunk]])
            strength = np.repeat([targets[fallen[j]].strength for j in chunk], corners[[fallen[j] for j in chunk]])
            rate[rows] = _two_phase_rate(start[rows], np.stack([np.zeros_like(settle), settle]),
                                         np.stack([w0[rows], w1[fr]]), strength, model.full_years, end_year)
            chunk = []
    bare = [np.repeat(t.bare_faces, t.geom.face_counts) if t.bare_faces is not None
            else np.zeros(corners[i], bool) for i, t in enumerate(targets)]
    rate = np.where(np.concatenate(bare), 0.0, rate)
    never = ~np.isfinite(start)
    start = np.where(never, 0.0, start).astype(np.float32)
    rate = np.where(never, 0.0, rate).astype(np.float32)
    for i, t in enumerate(targets):
        t.start, t.rate = start[c_off[i]:c_off[i + 1]], rate[c_off[i]:c_off[i + 1]]
    task.close()


def _corner_normals_of(targets, points_list, normals_list) -> list[np.ndarray]:
    """:func:`_corner_normals` of many targets in one pass (the same numbers)."""
    if not targets:
        return []
    geoms = [t.geom for t in targets]
    p_off = np.concatenate([[0], np.cumsum([len(p) for p in points_list])]).astype(np.int64)
    f_off = np.concatenate([[0], np.cumsum([len(g.face_counts) for g in geoms])]).astype(np.int64)
    c_off = np.concatenate([[0], np.cumsum([len(g.face_indices) for g in geoms])]).astype(np.int64)
    pts = np.concatenate(points_list)
    tris = np.concatenate([g.triangles + p_off[i] for i, g in enumerate(geoms)])
    tri_face = np.concatenate([g.tri_face + f_off[i] for i, g in enumerate(geoms)])
    counts = np.concatenate([g.face_counts for g in geoms])
    n_faces = len(counts)
    face_n = np.zeros((n_faces, 3))
    if len(tris):
        p = pts[tris]
        tri_n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        for c in range(3):
            face_n[:, c] = np.bincount(tri_face, weights=tri_n[:, c], minlength=n_faces)
    length = np.linalg.norm(face_n, axis=1, keepdims=True)
    face_n = np.divide(face_n, length, out=np.zeros_like(face_n), where=length > 0)
    vn = np.concatenate([nrm[g.face_indices] for nrm, g in zip(normals_list, geoms)])
    corner_n = face_n[np.repeat(np.arange(n_faces), counts)]
    out = []
    for i in range(len(geoms)):
        cn, v = corner_n[c_off[i]:c_off[i + 1]], vn[c_off[i]:c_off[i + 1]]
        # the vertex normals carry the orientation fixes (leftHanded, mirroring): follow them
        if (cn * v).sum() < 0:
            cn = -cn
        bad = np.linalg.norm(cn, axis=1) < 0.5
        if bad.any():
            cn = cn.copy()
            cn[bad] = v[bad]
        out.append(cn)
    return out


def _two_phase_rate(start, phase_years, weights, strength, full_years, end_year) -> np.ndarray:
    """The rate of one ramp from ``start`` that meets the two-phase integral where it reaches
    full coverage, or at ``end_year`` where it does not (monotone, exact at both ends).
    ``phase_years``: (p,) or per corner (p, n), as :func:`coverage_over_time`."""
    years = np.arange(0.0, np.ceil(end_year) + 1.0)
    cov = coverage_over_time(years, np.where(np.isfinite(start), start, np.inf), phase_years, weights,
                             strength, full_years).astype(np.float64)  # (k, n)
    return _ramp(cov, years, start)


def _ramp(cov: np.ndarray, years: np.ndarray, start: np.ndarray) -> np.ndarray:
    """The ramp's rate from the yearly coverage table ``cov`` (k, n) of :func:`_two_phase_rate`."""
    full = cov >= 1.0
    reached = full.any(axis=0)
    first = np.argmax(full, axis=0)
    # the year it reaches 1, interpolated between the yearly samples
    cols = np.arange(cov.shape[1])
    prev = np.maximum(first - 1, 0)
    c0, c1 = cov[prev, cols], cov[first, cols]
    t_full = np.where(first > 0, years[prev] + (1.0 - c0) / np.maximum(c1 - c0, 1e-12), years[first])
    f_end = cov[-1]
    span_full = np.maximum(t_full - start, 1e-6)
    span_end = np.maximum(years[-1] - start, 1e-6)
    return np.where(reached, 1.0 / span_full, f_end / span_end)


def _corner_normals(geom: MeshGeometry, points: np.ndarray, vertex_normals: np.ndarray) -> np.ndarray:
    """(corners, 3) unit normal of each corner's face (area-weighted over its triangles; the
    vertex normal where the face is degenerate), oriented as the vertex normals are."""
    n_faces = len(geom.face_counts)
    face_n = np.zeros((n_faces, 3))
    if len(geom.triangles):
        p = points[geom.triangles]
        tri_n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        for c in range(3):
            face_n[:, c] = np.bincount(geom.tri_face, weights=tri_n[:, c], minlength=n_faces)
    length = np.linalg.norm(face_n, axis=1, keepdims=True)
    face_n = np.divide(face_n, length, out=np.zeros_like(face_n), where=length > 0)
    vn = vertex_normals[geom.face_indices]
    corner_n = face_n[np.repeat(np.arange(n_faces), geom.face_counts)]
    # the vertex normals carry the orientation fixes (leftHanded, mirroring): follow them
    if (corner_n * vn).sum() < 0:
        corner_n = -corner_n
    bad = np.linalg.norm(corner_n, axis=1) < 0.5
    corner_n[bad] = vn[bad]
    return corner_n


def sun_travel(stage: Usd.Stage, up_i: int, given=(0.0, 0.0, 0.0)) -> np.ndarray:
    """The direction sunlight travels: ``given`` (``moss.sun``) when not zero, else the
    scene's first DistantLight, else the preview's default sun."""
    given = np.asarray(given, np.float64)
    if np.linalg.norm(given) > 1e-9:
        return given / np.linalg.norm(given)
    from pxr import UsdLux

    for prim in stage.Traverse():
        if prim.IsA(UsdLux.DistantLight):
            m = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode(0.0)))
            d = -m[2, :3]
            if np.linalg.norm(d) > 1e-9:
                return d / np.linalg.norm(d)
    from ruinkit.preview.render import default_sun

    return default_sun("Y" if up_i == 1 else "Z")


def is_glass(material: UsdShade.Material | None, cache: dict | None = None) -> bool:
    """Glass takes no moss: a material named glass, or whose surface is mostly transparent.
    ``cache`` (path -> answer) saves asking again for the thousands of fragments of a wall."""
    if material is None or not material.GetPrim().IsValid():
        return False
    if cache is not None:
        key = str(material.GetPath())
        if key not in cache:
            cache[key] = is_glass(material)
        return cache[key]
    if "glass" in material.GetPrim().GetName().lower():
        return True
    shader = material.ComputeSurfaceSource()[0]
    if shader and shader.GetPrim().IsValid():
        op = shader.GetInput("opacity")
        if op and not op.HasConnectedSource() and op.Get() is not None and float(op.Get()) < 0.5:
            return True
    return False


# ----------------------------------------------------------------------------- writing

def _sample_years(tl, step: float) -> np.ndarray:
    years = np.arange(0.0, tl.years + 1e-9, step)
    if years[-1] < tl.years - 1e-9:
        years = np.append(years, tl.years)
    return years


def _code(tl, year: float) -> float:
    """The time code of ``year``, rounded so layers do not carry float noise (80.00000000000001)."""
    return round(float(tl.timecode(year)), 6)


def _default_root(stage: Usd.Stage) -> str:
    prim = stage.GetDefaultPrim()
    if prim and prim.IsValid():
        return str(prim.GetPath())
    for child in stage.GetPseudoRoot().GetChildren():
        return str(child.GetPath())
    raise RuinkitError("the stage has no root prim to hold the moss materials")


def _look_key(look: BaseLook) -> tuple:
    """Materials that look the same share one moss variant."""
    if look.path is None:
        return ("<none>",)
    r = lambda v: tuple(round(float(x), 6) for x in v)  # noqa: E731
    return (look.texture or "", r(look.scale), r(look.bias), r(look.color), round(look.roughness, 6),
            look.st_name, look.color_space)


def _safe_name(text: str) -> str:
    name = "".join(c if c.isalnum() or c == "_" else "_" for c in text)
    if len(name.encode()) > 96:  # it names baked texture files too: stay far below the OS's 255 bytes
        import hashlib

        short = name[:87]
        while len(short.encode()) > 87:
            short = short[:-1]
        name = short + "_" + hashlib.blake2b(text.encode(), digest_size=4).hexdigest()
    return name if name and not name[0].isdigit() else "M_" + name


@dataclass
class _MossMaterial:
    path: str
    look: BaseLook
    members: list[tuple[int, str | None]] = field(default_factory=list)  # (target index, subset path)
    baked: list[tuple[float, str]] = field(default_factory=list)  # (year shown from, relative path)
    base_rel: str | None = None  # base texture relative to the layer


def _rel_to(path: str, folder: Path | None) -> str:
    if folder is None:
        return path
    return Path(os.path.relpath(Path(path).resolve(), folder.resolve())).as_posix()


def _author(ctx, targets: list[_Target]) -> None:
    params, tl, stage, layer = ctx.params, ctx.timeline, ctx.stage, ctx.layer
    if not targets:
        return
    years = _sample_years(tl, params["sampleYears"])
    codes = [_code(tl, y) for y in years]
    root = _default_root(stage)
    t0 = Usd.TimeCode(0.0)

    # materials: one moss variant per distinct base look (the town's buildings reference the
    # same library, so equal looks at different paths share one moss material)
    looks: dict[str | None, BaseLook] = {}
    mat_key: dict[str | None, tuple] = {}
    mats: dict[tuple, _MossMaterial] = {}
    used_names: set[str] = set()
    paths = sorted({t.material for t in targets} | {m for t in targets for _, m in t.subsets},
                   key=lambda v: (v is not None, v or ""))
    glass = {mp for mp in paths if mp and is_glass(UsdShade.Material(stage.GetPrimAtPath(mp)))}
    for mp in paths:
        if mp in glass:  # glass keeps its own material
            continue
        look = read_look(UsdShade.Material(stage.GetPrimAtPath(mp)) if mp else None)
        looks[mp] = look
        key = _look_key(look)
        mat_key[mp] = key
        if key not in mats:
            base = Sdf.Path(mp).name if mp else "Default"
            name = "Moss_" + _safe_name(base)
            k, unique = 2, name
            while unique in used_names:
                unique, k = f"{name}_{k}", k + 1
            used_names.add(unique)
            mats[key] = _MossMaterial(f"{root}/RuinMaterials/{unique}", look)
    for i, t in enumerate(targets):
        if t.material not in glass:
            mats[mat_key[t.material]].members.append((i, None))
        for sp, mp in t.subsets:
            if mp not in glass:
                mats[mat_key[mp]].members.append((i, sp))

    # base textures as the materials show them (for baking)
    images: dict[str, np.ndarray | None] = {}
    for mm in mats.values():
        lk = mm.look
        if lk.texture and lk.texture not in images:
            images[lk.texture] = T.read_image(lk.texture) if lk.texture_found else None
            if images[lk.texture] is None:
                warnings.warn(f"moss: texture {lk.texture_asset!r} of {lk.path} is missing or unreadable; "
                              "no baked moss texture for it", stacklevel=2)
    shown: dict[tuple, np.ndarray | None] = {}

    def look_image(lk: BaseLook):
        """The base texture as the material shows it (UsdUVTexture scale and bias applied)."""
        key = _look_key(lk)
        if key not in shown:
            img = images.get(lk.texture) if lk.texture else None
            if img is not None:
                img = np.array(img, dtype=np.float32, copy=True)
                ch = min(3, img.shape[2])
                img[..., :ch] = (img[..., :ch] * np.asarray(lk.scale[:ch], np.float32)
                                 + np.asarray(lk.bias[:ch], np.float32))
            shown[key] = img
        return shown[key]

    for t in targets:
        lk = looks[t.material]
        st, interp = read_primvar(stage.GetPrimAtPath(t.path), lk.st_name, t0)
        if st is not None and st.size % 2 == 0:
            t.st = (st.reshape(-1, 2), interp)

    # textures
    out_dir = ctx.output_dir
    tile_rel = None
    tile = None
    if params["texture"]:
        tile = T.read_image(params["texture"])
        if tile is None:
            raise RuinkitError(f"moss.texture {params['texture']!r} is missing or not an image OpenImageIO reads")
        tile = tile[..., :3] if tile.shape[2] >= 3 else np.repeat(tile[..., :1], 3, axis=2)
    if out_dir is not None and T.have_oiio():
        # a block job's textures in a folder of its own: every job writes into the same one
        tex_sub = TEXTURE_DIR if ctx.block is None else f"{TEXTURE_DIR}/{ctx.block.name}"
        tex_dir = Path(out_dir) / tex_sub
        if tile is None:
            colors = sorted({tuple(np.round(t.color, 6)) for t in targets})
            tile = T.moss_tile(params["tileSize"], colors[0], ctx.rng("moss_tile"))
        tile_path = tex_dir / "moss_tile.png"
        T.write_image(tile_path, tile)
        tile_rel = f"./{tex_sub}/moss_tile.png"
        if params["bake"]:
            _bake(ctx, targets, mats, look_image, tile, tex_dir, tex_sub)
    for mm in mats.values():
        if mm.look.texture:
            mm.base_rel = (_rel_to(mm.look.texture, ctx.layer_dir) if out_dir is not None
                           else mm.look.texture_asset)

    # one copy of each moss material per building that uses it, under the building (what belongs to
    # a building lives under it, so the building referenced alone keeps its look); the baked
    # textures are shared. Targets outside buildings keep the site-level material.
    buildings = {b.path for b in ctx.scene.buildings}
    mats = _per_building(mats, targets, buildings, root)

    # the material-wide amount: mean coverage of the corners bound to each moss material
    amounts = {}
    for key, mm in mats.items():
        num = np.zeros(len(years))
        den = 0
        for i, subset in mm.members:
            t = targets[i]
            sel = _corner_mask(stage, t, subset)
            start, rate = t.start[sel], t.rate[sel]
            num += moss_mask.coverage(start[None, :], rate[None, :], years[:, None]).sum(axis=1, dtype=np.float64)
            den += len(start)
        amounts[key] = num / max(den, 1)

    year_codes = (_code(tl, 0.0), _code(tl, tl.years))
    with Sdf.ChangeBlock():
        for scope_path in sorted({str(Sdf.Path(mm.path).GetParentPath()) for mm in mats.values()}):
            scope = Sdf.CreatePrimInLayer(layer, scope_path)
            scope.specifier = Sdf.SpecifierDef
            scope.typeName = "Scope"
        for key in sorted(mats, key=lambda k: mats[k].path):
            _write_material(layer, mats[key], amounts[key], codes, year_codes, tl, tile_rel, params)
        for t in targets:
            spec = Sdf.CreatePrimInLayer(layer, t.path)
            _prepend_api(spec, [tokens.MOSS_API, "MaterialBindingAPI"])
            for name, values in ((MOSS_START, t.start), (MOSS_RATE, t.rate)):
                a = _attr(spec, name, Sdf.ValueTypeNames.FloatArray)
                a.SetInfo("interpolation", UsdGeom.Tokens.faceVarying)
                a.default = Vt.FloatArray.FromNumpy(np.ascontiguousarray(values, dtype=np.float32))
            if t.material not in glass:
                _bind(spec, mats[(t.group if t.group in buildings else None, mat_key[t.material])].path)
            for sp, mp in t.subsets:
                if mp in glass:
                    continue
                sub = Sdf.CreatePrimInLayer(layer, sp)
                _prepend_api(sub, ["MaterialBindingAPI"])
                _bind(sub, mats[(t.group if t.group in buildings else None, mat_key[mp])].path)


def _per_building(mats: dict, targets: list[_Target], buildings: set[str], root: str) -> dict:
    """The look-keyed moss materials split into one copy per (building, look) under
    ``<building>/RuinMaterials`` (None: the site-level copy for meshes outside buildings), each
    with its own members; the baked textures and base texture are shared."""
    out: dict[tuple, _MossMaterial] = {}
    for key in sorted(mats, key=lambda k: mats[k].path):
        mm = mats[key]
        name = Sdf.Path(mm.path).name
        for i, subset in mm.members:
            group = targets[i].group if targets[i].group in buildings else None
            copy = out.get((group, key))
            if copy is None:
                where = f"{group}/RuinMaterials" if group else f"{root}/RuinMaterials"
                copy = out[(group, key)] = _MossMaterial(f"{where}/{name}", mm.look, baked=mm.baked,
                                                         base_rel=mm.base_rel)
            copy.members.append((i, subset))
    return out


def _corner_mask(stage, t: _Target, subset: str | None):
    """Corners of a target's faces in ``subset`` (None: the faces in no bound subset); a
    slice of all corners when the target has no subsets."""
    if not t.subsets:
        return slice(None)
    return np.repeat(_faces_of(stage, t, subset), t.geom.face_counts)


def _faces_of(stage, t: _Target, subset: str | None) -> np.ndarray:
    """Face mask of a target's faces in ``subset`` (None: the faces in no bound subset)."""
    faces = np.zeros(len(t.geom.face_counts), dtype=bool)
    for sp, _ in t.subsets:
        if subset is None or sp == subset:
            faces[t.subset_faces[sp]] = True
    return ~faces if subset is None else faces


def _bake(ctx, targets, mats, look_image, tile, tex_dir: Path, tex_sub: str = TEXTURE_DIR) -> None:
    """Moss-blended copies of each textured look's texture at a few epochs.

    Coverage is rasterised over the UV triangles of every mesh of the look into a grid of at
    most COVERAGE_GRID texels a side (coverage is smooth), then resized to the texture.
    """
    params, tl = ctx.params, ctx.timeline
    n = params["bakeEpochs"]
    bake_years = [(k + 0.5) * tl.years / n for k in range(n)]
    shown_from = [k * tl.years / n for k in range(n)]
    task = ctx.progress.task("baking textures", total=len(mats))
    for mm in sorted(mats.values(), key=lambda m: m.path):
        task.advance()
        img = look_image(mm.look)
        if img is None:
            continue
        h, w = img.shape[:2]
        scale = min(1.0, params["bakeResolution"] / max(h, w))
        if scale < 1.0:
            hh, ww = max(1, int(h * scale)), max(1, int(w * scale))
            ys = np.minimum((np.arange(hh) + 0.5) / hh * h, h - 1).astype(int)
            xs = np.minimum((np.arange(ww) + 0.5) / ww * w, w - 1).astype(int)
            img = img[ys[:, None], xs[None, :]]
            h, w = hh, ww
        uvs, vals = [], []
        cache: dict[int, np.ndarray] = {}
        for i, subset in mm.members:
            t = targets[i]
            if not t.st:
                continue
            uv = corner_values(t.st[0], t.st[1], t.geom)
            if uv is None:
                continue
            sel = _faces_of(ctx.stage, t, subset)[t.geom.tri_face] if t.subsets else slice(None)
            if i not in cache:
                cache[i] = t.coverage(bake_years).T  # (corners, n)
            uvs.append(uv[sel])
            vals.append(cache[i][t.geom.corners[sel]])
        if not uvs:  # no mesh of this look has UVs: nothing to place in the texture
            continue
        uv_all, val_all = np.concatenate(uvs), np.concatenate(vals)
        # grid side: at most COVERAGE_GRID, and small enough that rasterising every triangle
        # (tiled UVs cover the texture many times over) stays within BAKE_PIXELS
        e1, e2 = uv_all[:, 1] - uv_all[:, 0], uv_all[:, 2] - uv_all[:, 0]
        uv_area = float(np.minimum(0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]), 1.0).sum())
        side = int(np.clip(np.sqrt(BAKE_PIXELS / max(uv_area, 1e-12)), 16, COVERAGE_GRID))
        gh, gw = min(h, side), min(w, side)
        total, count = T.rasterise(uv_all, val_all, gw, gh)
        cov = T.coverage_map(total, count)
        moss = T.tile_to(tile, h, w, params["tileRepeats"])
        name = Sdf.Path(mm.path).name
        for k in range(n):
            out = T.blend(img, moss, T.upsample(cov[..., k], h, w))
            T.write_image(tex_dir / f"{name}_e{k}.png", out)
            mm.baked.append((shown_from[k], f"./{tex_sub}/{name}_e{k}.png"))
    task.close()


def _attr(spec: Sdf.PrimSpec, name: str, type_name, variability=Sdf.VariabilityVarying) -> Sdf.AttributeSpec:
    existing = spec.attributes.get(name) if hasattr(spec.attributes, "get") else None
    if existing:
        return existing
    return Sdf.AttributeSpec(spec, name, type_name, variability)


def _prepend_api(spec: Sdf.PrimSpec, names: list[str]) -> None:
    current = spec.GetInfo("apiSchemas") if spec.HasInfo("apiSchemas") else Sdf.TokenListOp()
    items = list(current.prependedItems)
    for n in names:
        if n not in items:
            items.append(n)
    spec.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=items))


def _bind(spec: Sdf.PrimSpec, material: str) -> None:
    rel = spec.relationships.get("material:binding") if hasattr(spec.relationships, "get") else None
    if rel is None:
        rel = Sdf.RelationshipSpec(spec, "material:binding", False)
    rel.targetPathList.explicitItems = [Sdf.Path(material)]


def _shader(layer, path: str, shader_id: str) -> Sdf.PrimSpec:
    spec = Sdf.CreatePrimInLayer(layer, path)
    spec.specifier = Sdf.SpecifierDef
    spec.typeName = "Shader"
    _attr(spec, "info:id", Sdf.ValueTypeNames.Token, Sdf.VariabilityUniform).default = shader_id
    return spec


def _input(spec, name: str, type_name, value=None, connect: str | None = None) -> Sdf.AttributeSpec:
    a = _attr(spec, f"inputs:{name}", type_name)
    if value is not None:
        a.default = value
    if connect:
        a.connectionPathList.explicitItems = [Sdf.Path(connect)]
    return a


def _output(spec, name: str, type_name) -> Sdf.AttributeSpec:
    return _attr(spec, f"outputs:{name}", type_name)


def _write_material(layer, mm: _MossMaterial, amount: np.ndarray, codes, year_codes, tl, tile_rel,
                    params) -> None:
    """A Material whose MaterialX network mixes the base look with moss by the per-corner
    coverage ``clamp((mossYear - ruin:moss:start) * ruin:moss:rate, 0, 1)``, and whose
    UsdPreviewSurface reads the baked texture, or displayColor when there is none.

    ``inputs:mossYear`` is the one input that must be time-sampled for the coverage: two
    samples, the first and last year, interpolated linearly."""
    V = Sdf.ValueTypeNames
    p = mm.path
    look = mm.look
    mat = Sdf.CreatePrimInLayer(layer, p)
    mat.specifier = Sdf.SpecifierDef
    mat.typeName = "Material"
    amt = _input(mat, "mossAmount", V.Float)
    amt.default = 0.0
    for tc, a in zip(codes, amount):
        layer.SetTimeSample(amt.path, tc, float(a))
    yr = _input(mat, moss_mask.YEAR_INPUT, V.Float)
    yr.default = 0.0
    layer.SetTimeSample(yr.path, year_codes[0], 0.0)
    layer.SetTimeSample(yr.path, year_codes[1], float(tl.years))
    color = tuple(float(c) for c in params["color"])
    _input(mat, "mossColor", V.Color3f, value=color)
    _input(mat, "baseColor", V.Color3f, value=tuple(float(c) for c in look.color[:3]))
    if look.path:
        mat.customData = {"ruinkitBaseMaterial": look.path}

    # UsdPreviewSurface fallback
    ps = _shader(layer, f"{p}/PreviewSurface", "UsdPreviewSurface")
    _input(ps, "roughness", V.Float, value=float(look.roughness))
    _output(ps, "surface", V.Token)
    if mm.baked or mm.base_rel:
        stp = _shader(layer, f"{p}/PreviewST", "UsdPrimvarReader_float2")
        _input(stp, "varname", V.String, value=look.st_name)
        _output(stp, "result", V.Float2)
        tex = _shader(layer, f"{p}/PreviewTexture", "UsdUVTexture")
        f = _input(tex, "file", V.Asset)
        if mm.base_rel:
            f.default = Sdf.AssetPath(mm.base_rel)
        if mm.baked:
            for year, rel in mm.baked:
                layer.SetTimeSample(f.path, _code(tl, year), Sdf.AssetPath(rel))
        _input(tex, "st", V.Float2, connect=f"{p}/PreviewST.outputs:result")
        _input(tex, "wrapS", V.Token, value="repeat")
        _input(tex, "wrapT", V.Token, value="repeat")
        _input(tex, "sourceColorSpace", V.Token, value=look.color_space)
        if not mm.baked:  # the base texture as it is: keep its tint (baked ones have it applied)
            _input(tex, "scale", V.Float4, value=(*look.scale, 1.0))
            _input(tex, "bias", V.Float4, value=(*look.bias, 0.0))
        _output(tex, "rgb", V.Float3)
        _input(ps, "diffuseColor", V.Color3f, connect=f"{p}/PreviewTexture.outputs:rgb")
    else:
        rd = _shader(layer, f"{p}/PreviewDisplayColor", "UsdPrimvarReader_float3")
        _input(rd, "varname", V.String, value="displayColor")
        _input(rd, "fallback", V.Float3, value=tuple(float(c) for c in look.color[:3]))
        _output(rd, "result", V.Float3)
        _input(ps, "diffuseColor", V.Color3f, connect=f"{p}/PreviewDisplayColor.outputs:result")
    _output(mat, "surface", V.Token).connectionPathList.explicitItems = [Sdf.Path(f"{p}/PreviewSurface.outputs:surface")]

    # MaterialX network (UsdShade shaders with ND_ ids, read by hosts with a MaterialX backend)
    start = _shader(layer, f"{p}/MtlxMossStart", "ND_geompropvalue_float")
    _input(start, "geomprop", V.String, value=MOSS_START.removeprefix("primvars:"))
    _output(start, "out", V.Float)
    rate = _shader(layer, f"{p}/MtlxMossRate", "ND_geompropvalue_float")
    _input(rate, "geomprop", V.String, value=MOSS_RATE.removeprefix("primvars:"))
    _output(rate, "out", V.Float)
    age = _shader(layer, f"{p}/MtlxMossAge", "ND_subtract_float")
    _input(age, "in1", V.Float, connect=f"{p}.{MOSS_YEAR}")
    _input(age, "in2", V.Float, connect=f"{p}/MtlxMossStart.outputs:out")
    _output(age, "out", V.Float)
    grown = _shader(layer, f"{p}/MtlxMossGrown", "ND_multiply_float")
    _input(grown, "in1", V.Float, connect=f"{p}/MtlxMossAge.outputs:out")
    _input(grown, "in2", V.Float, connect=f"{p}/MtlxMossRate.outputs:out")
    _output(grown, "out", V.Float)
    mask = _shader(layer, f"{p}/MtlxMossMask", "ND_clamp_float")
    _input(mask, "in", V.Float, connect=f"{p}/MtlxMossGrown.outputs:out")
    _input(mask, "low", V.Float, value=0.0)
    _input(mask, "high", V.Float, value=1.0)
    _output(mask, "out", V.Float)
    uv = _shader(layer, f"{p}/MtlxTexcoord", "ND_geompropvalue_vector2")
    _input(uv, "geomprop", V.String, value=look.st_name)
    _output(uv, "out", V.Float2)
    if mm.base_rel:
        base = _shader(layer, f"{p}/MtlxBase", "ND_image_color3")
        _input(base, "file", V.Asset, value=Sdf.AssetPath(mm.base_rel))
        _input(base, "texcoord", V.Float2, connect=f"{p}/MtlxTexcoord.outputs:out")
        _input(base, "default", V.Color3f, connect=f"{p}.inputs:baseColor")
    else:
        base = _shader(layer, f"{p}/MtlxBase", "ND_constant_color3")
        _input(base, "value", V.Color3f, connect=f"{p}.inputs:baseColor")
    _output(base, "out", V.Color3f)
    if tile_rel:
        muv = _shader(layer, f"{p}/MtlxMossUV", "ND_multiply_vector2FA")
        _input(muv, "in1", V.Float2, connect=f"{p}/MtlxTexcoord.outputs:out")
        _input(muv, "in2", V.Float, value=float(params["tileRepeats"]))
        _output(muv, "out", V.Float2)
        moss = _shader(layer, f"{p}/MtlxMoss", "ND_image_color3")
        _input(moss, "file", V.Asset, value=Sdf.AssetPath(tile_rel))
        _input(moss, "texcoord", V.Float2, connect=f"{p}/MtlxMossUV.outputs:out")
        _input(moss, "uaddressmode", V.String, value="periodic")
        _input(moss, "vaddressmode", V.String, value="periodic")
        _input(moss, "default", V.Color3f, connect=f"{p}.inputs:mossColor")
    else:
        moss = _shader(layer, f"{p}/MtlxMoss", "ND_constant_color3")
        _input(moss, "value", V.Color3f, connect=f"{p}.inputs:mossColor")
    _output(moss, "out", V.Color3f)
    mix = _shader(layer, f"{p}/MtlxMix", "ND_mix_color3")
    _input(mix, "fg", V.Color3f, connect=f"{p}/MtlxMoss.outputs:out")
    _input(mix, "bg", V.Color3f, connect=f"{p}/MtlxBase.outputs:out")
    _input(mix, "mix", V.Float, connect=f"{p}/MtlxMossMask.outputs:out")
    _output(mix, "out", V.Color3f)
    surf = _shader(layer, f"{p}/MtlxSurface", "ND_standard_surface_surfaceshader")
    _input(surf, "base_color", V.Color3f, connect=f"{p}/MtlxMix.outputs:out")
    _input(surf, "specular_roughness", V.Float, value=float(look.roughness))
    _output(surf, "out", V.Token)
    _output(mat, "mtlx:surface", V.Token).connectionPathList.explicitItems = [
        Sdf.Path(f"{p}/MtlxSurface.outputs:out")]
