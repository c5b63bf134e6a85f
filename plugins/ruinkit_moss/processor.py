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

from ruinkit import Param, Processor
from ruinkit import tokens
from ruinkit.errors import RuinkitError
from ruinkit.processor import Vec3
from ruinkit.scene import visible_meshes
from ruinkit_moss import textures as T
from ruinkit_moss.coverage import CoverageModel, coverage_over_time, exposure_weight, height_fraction
from ruinkit_moss.occlusion import Occluders, ambient_occlusion, have_embree
from ruinkit_moss.scene_read import (BaseLook, MeshGeometry, corner_values, read_geometry, read_look,
                                     read_primvar, to_vertex, world_pose)

MOSS_PRIMVAR = "primvars:ruin:moss"
DISPLAY_COLOR = "primvars:displayColor"
MOSS_AMOUNT = "inputs:mossAmount"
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
    base_colors: np.ndarray | None = None
    break_year: float = -1.0
    cut_start: np.ndarray | None = None  # (n,) start year of vertices on cut faces (inf: never)
    end_points: np.ndarray | None = None
    end_normals: np.ndarray | None = None
    material: str | None = None
    subsets: list[tuple[str, str]] = field(default_factory=list)  # (subset path, material path)
    block_color_indices: bool = False
    st: tuple | None = None  # (values, interpolation)
    # filled by the model
    phase_years: np.ndarray | None = None
    weights: np.ndarray | None = None
    start: np.ndarray | None = None

    def coverage(self, years, model: CoverageModel) -> np.ndarray:
        return coverage_over_time(years, self.start, self.phase_years, self.weights, self.strength,
                                  model.full_years)


class MossProcessor(Processor):
    """Moss and lichen creep over walls and rubble: coverage primvars, colours, material, textures."""

    name = "moss"
    version = "1"
    after = ("fracture", "collapse")
    params = (
        Param("enabled", bool, True, "Whether moss grows (per prim: ruin:moss:enabled).",
              schema_attr="ruin:moss:enabled"),
        Param("strength", float, 1.0, "s in f = s*t*(1-h): growth speed multiplier.", min=0, max=100,
              schema_attr="ruin:moss:strength"),
        Param("onset", float, 0.0, "Year moss starts to grow.", min=0, schema_attr="ruin:moss:onset"),
        Param("color", Vec3, Vec3((0.22, 0.32, 0.12)), "Moss colour (linear RGB).",
              schema_attr="ruin:moss:color"),
        Param("fullYears", float, 40.0, "Years to full coverage at the bottom of an open vertical "
              "wall at strength 1; favourable spots get there sooner.", min=0.01),
        Param("heightWeight", float, 0.7, "beta: weight of the reference height term (1 = pure "
              "(1 - h)).", min=0, max=1),
        Param("upWeight", float, 0.8, "Extra growth on up-facing surfaces.", min=0),
        Param("downWeight", float, 0.7, "Less growth on down-facing surfaces.", min=0, max=1),
        Param("occlusion", bool, True, "Ambient occlusion cue (Embree rays): crevices gather more."),
        Param("occlusionWeight", float, 0.8, "Extra growth in fully occluded crevices.", min=0),
        Param("occlusionRays", int, 16, "Rays per vertex for the occlusion cue.", min=1, max=256),
        Param("occlusionRadius", float, 1.0, "Metres within which a hit counts as occlusion.", min=1e-4),
        Param("rayBudget", int, 8_000_000, "Most occlusion rays per pose; above it fewer rays per "
              "vertex, then a subset of vertices.", min=1),
        Param("groundWeight", float, 0.6, "Extra growth near the ground.", min=0),
        Param("groundDistance", float, 1.5, "Metres over which the ground cue fades.", min=0),
        Param("vegetationWeight", float, 0.4, "Extra growth near trees and other vegetation.", min=0),
        Param("vegetationDistance", float, 3.0, "Metres over which the vegetation cue fades.", min=0),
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
                         vegetation_distance=params["vegetationDistance"])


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
    under one building ask the same ancestors."""

    def __init__(self, ctx):
        self.ctx = ctx
        self.cache: dict[tuple[str, str], object] = {}

    def __call__(self, prim: Usd.Prim, name: str):
        attr_name = self.ctx.processor.param(name).schema_attr
        chain, p = [], prim
        while p and p.IsValid() and not p.IsPseudoRoot():
            key = (str(p.GetPath()), name)
            if key in self.cache:
                value = self.cache[key]
                break
            attr = p.GetAttribute(attr_name)
            if attr and attr.HasAuthoredValue():
                value = self.cache[key] = self.ctx.param_for(p, name)
                break
            chain.append(key)
            p = p.GetParent()
        else:
            value = self.ctx.params[name]
        for key in chain:
            self.cache[key] = value
        return value


def _bound_material(prim: Usd.Prim) -> UsdShade.Material | None:
    mat = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()[0]
    return mat if mat and mat.GetPrim().IsValid() else None


def _cut_faces(prim: Usd.Prim, own_material: str | None) -> np.ndarray | None:
    """Face indices of the cut (interior) faces of a fragment: the materialBind GeomSubsets
    bound to another material than the mesh, or named interior/cut."""
    faces = []
    for subset in UsdGeom.Subset.GetAllGeomSubsets(UsdGeom.Imageable(prim)):
        name = subset.GetPrim().GetName().lower()
        mat = _bound_material(subset.GetPrim())
        other = mat is not None and str(mat.GetPath()) != own_material
        if other or "interior" in name or "cut" in name:
            idx = subset.GetIndicesAttr().Get()
            if idx:
                faces.append(np.asarray(idx, dtype=np.int64))
    return np.concatenate(faces) if faces else None


def _break_year(prim: Usd.Prim) -> float:
    attr = prim.GetAttribute(tokens.FRAGMENT_BREAK_YEAR)
    if attr and attr.HasAuthoredValue():
        value = attr.Get()
        if value is not None and np.isfinite(value):
            return float(value)
    return -1.0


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
    targets: list[_Target] = []
    for prim in prims:
        task.advance()
        if not param_for(prim, "enabled"):
            continue
        path = str(prim.GetPath())
        try:
            geom = read_geometry(prim, t0)
        except ValueError as exc:
            raise RuinkitError(f"{path}: {exc}") from None
        if not len(geom.points_local):
            continue
        if not np.isfinite(geom.points_local).all():
            raise RuinkitError(f"{path}: its points are not finite")
        pts, nrm, _ = world_pose(prim, geom, t0)
        # height is normalised over the object: the whole building (parts are often one
        # floor each, and fragments must keep their wall's gradient), else the mesh itself
        building = ctx.scene.building_of(path)
        group = building.path if building is not None else path
        color = np.asarray(param_for(prim, "color"), dtype=np.float64)
        t = _Target(path, geom, group, pts, nrm, float(param_for(prim, "strength")),
                    float(param_for(prim, "onset")), color)
        mat = _bound_material(prim)
        t.material = str(mat.GetPath()) if mat else None
        for subset in UsdGeom.Subset.GetAllGeomSubsets(UsdGeom.Imageable(prim)):
            smat = _bound_material(subset.GetPrim())
            if smat is not None and subset.GetFamilyNameAttr().Get() == UsdShade.Tokens.materialBind:
                t.subsets.append((str(subset.GetPath()), str(smat.GetPath())))
        t.subsets.sort()
        dc, interp = read_primvar(prim, "displayColor", t0)
        if dc is not None:
            t.base_colors = to_vertex(dc.reshape(-1, 3), interp, geom)
        pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar("displayColor")
        t.block_color_indices = bool(pv and pv.GetIndicesAttr() and pv.GetIndicesAttr().HasAuthoredValue())
        t.break_year = _break_year(prim)
        if prim.HasAPI(tokens.FRAGMENT_API):
            cut = _cut_faces(prim, t.material)
            if cut is not None:
                t.cut_start = _cut_start(prim, geom, cut, t.break_year)
            if t.break_year >= 0:
                m0 = UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(t0)
                m1 = UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(t_end)
                if not _same_matrix(m0, m1):
                    t.end_points, t.end_normals, _ = world_pose(prim, geom, t_end)
        targets.append(t)
    task.close()
    if not targets:
        return targets
    _exposure(ctx, targets, model, up, up_i, mpu, t0, t_end)
    return targets


def _same_matrix(a, b, tol: float = 1e-6) -> bool:
    return bool(np.allclose(np.array(a), np.array(b), atol=tol))


def _cut_start(prim: Usd.Prim, geom: MeshGeometry, cut_faces: np.ndarray, break_year: float) -> np.ndarray:
    """Start year per vertex: vertices only on cut faces start when the cut is exposed (the
    fragment's break year, else its first neighbour's); a vertex shared with an outer face
    lies on the old surface and starts with it (coverage is per vertex)."""
    n = len(geom.points_local)
    exposed = break_year if break_year >= 0 else np.inf
    if not np.isfinite(exposed):
        rel = prim.GetRelationship(tokens.FRAGMENT_NEIGHBORS)
        years = []
        for target in (rel.GetTargets() if rel else []):
            other = prim.GetStage().GetPrimAtPath(target)
            if other:
                y = _break_year(other)
                if y >= 0:
                    years.append(y)
        if years:
            exposed = min(years)
    valid = cut_faces[(cut_faces >= 0) & (cut_faces < len(geom.face_counts))]
    is_cut = np.zeros(len(geom.face_counts), dtype=bool)
    is_cut[valid] = True
    corner_cut = np.repeat(is_cut, geom.face_counts)
    total = np.bincount(geom.face_indices, minlength=n)
    cut = np.bincount(geom.face_indices, weights=corner_cut.astype(float), minlength=n)
    only_cut = (total > 0) & (cut >= total)
    return np.where(only_cut, exposed, 0.0)


def _all_triangles(stage: Usd.Stage, time: Usd.TimeCode, known: dict[str, np.ndarray]) -> np.ndarray:
    """World-space triangles (t, 3, 3) of every visible, active mesh at ``time``.

    known : prim path -> (t, 3, 3) triangles already computed (the moss targets)
    """
    from ruinkit.arrays import transform_points, world_matrix

    chunks = []
    for prim in visible_meshes(stage.GetPseudoRoot()):
        path = str(prim.GetPath())
        if path in known:
            chunks.append(known[path])
            continue
        try:
            geom = read_geometry(prim, time)
        except ValueError:
            continue
        if not len(geom.triangles):
            continue
        pts = transform_points(geom.points_local, world_matrix(prim, time))
        if np.isfinite(pts).all():
            chunks.append(pts[geom.triangles])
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
    """Fill each target's growth phases, weights and start years."""
    params = ctx.params
    groups: dict[str, list[float]] = {}
    for t in targets:
        h = t.points0[:, up_i]
        lo, hi = groups.get(t.group, (np.inf, -np.inf))
        groups[t.group] = (min(lo, float(h.min())), max(hi, float(h.max())))
    scene_min = min(float(t.points0[:, up_i].min()) for t in targets)
    ground = _ground_level(ctx, up_i, t0, scene_min)
    boxes = _vegetation_boxes(ctx, t0)
    use_occ = params["occlusion"] and params["occlusionWeight"] > 0
    if use_occ and not have_embree():
        raise RuinkitError("moss occlusion needs embreex: pip install embreex, or --set moss.occlusion=false")
    radius = params["occlusionRadius"] / mpu
    offset = 1e-3 / mpu

    def occlusion_for(occluders, pts_list, nrm_list, key) -> list[np.ndarray]:
        if not use_occ:
            return [None] * len(pts_list)
        sizes = [len(p) for p in pts_list]
        pts, nrm = np.concatenate(pts_list), np.concatenate(nrm_list)
        occ, _ = ambient_occlusion(occluders, pts, nrm, rays=params["occlusionRays"], radius=radius,
                                   offset=offset, budget=params["rayBudget"], rng=ctx.rng(key))
        return np.split(occ, np.cumsum(sizes)[:-1])

    def weights(t, pts, nrm, occ):
        lo, hi = groups[t.group]
        h01 = height_fraction(t.points0[:, up_i], lo, hi)  # height over the object as built
        gd = (pts[:, up_i] - ground) * mpu
        vd = _box_distance(pts, boxes)
        return exposure_weight(h01, nrm, up, occ, gd, None if vd is None else vd * mpu, model)

    occ0 = [None] * len(targets)
    if use_occ:
        task = ctx.progress.task("occlusion rays", total=1)
        known = {t.path: t.points0[t.geom.triangles] for t in targets}
        occ0 = occlusion_for(Occluders(_all_triangles(ctx.stage, t0, known)), [t.points0 for t in targets],
                             [t.normals0 for t in targets], "occlusion:start")
        task.close()
    fallen = [i for i, t in enumerate(targets) if t.end_points is not None]
    occ1 = {}
    if fallen and use_occ:
        # targets that did not fall are where they were (only collapse moves building meshes)
        known = {t.path: (t.points0 if t.end_points is None else t.end_points)[t.geom.triangles]
                 for t in targets}
        res = occlusion_for(Occluders(_all_triangles(ctx.stage, t_end, known)),
                            [targets[i].end_points for i in fallen],
                            [targets[i].end_normals for i in fallen], "occlusion:end")
        occ1 = dict(zip(fallen, res))
    for i, t in enumerate(targets):
        w0 = weights(t, t.points0, t.normals0, occ0[i])
        start = np.full(len(t.points0), t.onset)
        if t.cut_start is not None:
            start = np.maximum(start, t.cut_start)
        if t.end_points is not None:
            w1 = weights(t, t.end_points, t.end_normals, occ1.get(i))
            t.phase_years = np.array([0.0, t.break_year + SETTLE_YEARS])
            t.weights = np.stack([w0, w1])
        else:
            t.phase_years = np.array([0.0])
            t.weights = w0[None, :]
        t.start = start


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
    model = _model(params)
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
    for mp in paths:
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
        mats[mat_key[t.material]].members.append((i, None))
        for sp, mp in t.subsets:
            mats[mat_key[mp]].members.append((i, sp))

    # per-vertex base colours: displayColor, else the texture at the vertex's UV, else the colour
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

    for i, t in enumerate(targets):
        lk = looks[t.material]
        st, interp = read_primvar(stage.GetPrimAtPath(t.path), lk.st_name, t0)
        if st is not None and st.size % 2 == 0:
            t.st = (st.reshape(-1, 2), interp)
        if t.base_colors is None:
            img = look_image(lk)
            uv = to_vertex(t.st[0], t.st[1], t.geom) if (img is not None and t.st) else None
            if uv is not None:
                t.base_colors = T.sample_nearest(img, uv)
            else:
                t.base_colors = np.repeat(np.asarray(lk.color, dtype=np.float64)[None, :3], len(t.points0), axis=0)

    cov = []
    task = ctx.progress.task("coverage", total=len(targets))
    for t in targets:
        cov.append(t.coverage(years, model))
        task.advance()
    task.close()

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
        tex_dir = Path(out_dir) / TEXTURE_DIR
        if tile is None:
            colors = sorted({tuple(np.round(t.color, 6)) for t in targets})
            tile = T.moss_tile(params["tileSize"], colors[0], ctx.rng("moss_tile"))
        tile_path = tex_dir / "moss_tile.png"
        T.write_image(tile_path, tile)
        tile_rel = f"./{TEXTURE_DIR}/moss_tile.png"
        if params["bake"]:
            _bake(ctx, targets, mats, look_image, tile, tex_dir, model)
    for mm in mats.values():
        if mm.look.texture:
            mm.base_rel = (_rel_to(mm.look.texture, ctx.layer_dir) if out_dir is not None
                           else mm.look.texture_asset)

    amounts = {}
    for key, mm in mats.items():
        num = np.zeros(len(years))
        den = 0
        for i, _ in mm.members:
            num += cov[i].sum(axis=1)
            den += cov[i].shape[1]
        amounts[key] = num / max(den, 1)

    vt_cov = [[Vt.FloatArray.FromNumpy(np.ascontiguousarray(c[k])) for k in range(len(years))] for c in cov]
    vt_col = []
    for t, c in zip(targets, cov):
        base = t.base_colors.astype(np.float64)
        rows = []
        for k in range(len(years)):
            mix = base + (t.color[None, :] - base) * c[k][:, None]
            rows.append(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(mix, dtype=np.float32)))
        vt_col.append(rows)

    with Sdf.ChangeBlock():
        scope = Sdf.CreatePrimInLayer(layer, f"{root}/RuinMaterials")
        scope.specifier = Sdf.SpecifierDef
        scope.typeName = "Scope"
        for key in sorted(mats, key=lambda k: mats[k].path):
            _write_material(layer, mats[key], amounts[key], codes, tl, tile_rel, params)
        for i, t in enumerate(targets):
            spec = Sdf.CreatePrimInLayer(layer, t.path)
            _prepend_api(spec, [tokens.MOSS_API, "MaterialBindingAPI"])
            a = _attr(spec, MOSS_PRIMVAR, Sdf.ValueTypeNames.FloatArray)
            a.SetInfo("interpolation", UsdGeom.Tokens.vertex)
            b = _attr(spec, DISPLAY_COLOR, Sdf.ValueTypeNames.Color3fArray)
            b.SetInfo("interpolation", UsdGeom.Tokens.vertex)
            if t.block_color_indices:
                _attr(spec, DISPLAY_COLOR + ":indices", Sdf.ValueTypeNames.IntArray).default = Sdf.ValueBlock()
            for k, tc in enumerate(codes):
                layer.SetTimeSample(a.path, tc, vt_cov[i][k])
                layer.SetTimeSample(b.path, tc, vt_col[i][k])
            _bind(spec, mats[mat_key[t.material]].path)
            for sp, mp in t.subsets:
                sub = Sdf.CreatePrimInLayer(layer, sp)
                _prepend_api(sub, ["MaterialBindingAPI"])
                _bind(sub, mats[mat_key[mp]].path)


def _bake(ctx, targets, mats, look_image, tile, tex_dir: Path, model) -> None:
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
            sel = _triangles_of(ctx.stage, t, subset) if t.subsets else slice(None)
            if i not in cache:
                cache[i] = t.coverage(bake_years, model).T  # (vertices, n)
            uvs.append(uv[sel])
            vals.append(cache[i][t.geom.triangles[sel]])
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
            mm.baked.append((shown_from[k], f"./{TEXTURE_DIR}/{name}_e{k}.png"))
    task.close()


def _triangles_of(stage, t: _Target, subset: str | None) -> np.ndarray:
    """Triangle mask of a target's faces in ``subset`` (None: the faces in no bound subset)."""
    faces = np.zeros(len(t.geom.face_counts), dtype=bool)
    for sp, _ in t.subsets:
        idx = UsdGeom.Subset(stage.GetPrimAtPath(sp)).GetIndicesAttr().Get() or []
        idx = np.asarray(idx, dtype=np.int64)
        idx = idx[(idx >= 0) & (idx < len(faces))]
        if subset is None:
            faces[idx] = True
        elif sp == subset:
            faces[idx] = True
    mask = faces[t.geom.tri_face]
    return ~mask if subset is None else mask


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


def _write_material(layer, mm: _MossMaterial, amount: np.ndarray, codes, tl, tile_rel, params) -> None:
    """A Material whose MaterialX network mixes the base look with moss by the per-vertex
    coverage (``ruin:moss``, defaulting to ``inputs:mossAmount``), and whose
    UsdPreviewSurface reads the baked texture, or displayColor when there is none."""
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
    mask = _shader(layer, f"{p}/MtlxMossMask", "ND_geompropvalue_float")
    _input(mask, "geomprop", V.String, value="ruin:moss")
    _input(mask, "default", V.Float, connect=f"{p}.inputs:mossAmount")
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
