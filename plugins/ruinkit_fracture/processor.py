"""The ``fracture`` processor: every destructible part becomes sibling fragment prims."""

from __future__ import annotations

import logging
import time

import numpy as np
from pxr import Sdf, Usd, UsdGeom, UsdShade, Vt

from ruinkit import Param, Processor
from ruinkit.arrays import matrix_to_numpy
from ruinkit import materials
from ruinkit.errors import RuinkitError
from ruinkit.processor import Vec3

from . import adjacency, author, patterns
from .core import PartTask, fracture_part
from .prep import unique_ints

log = logging.getLogger("ruinkit.fracture")

#: Seconds spent in each stage of the last run (read by benchmarks/bench_fracture.py).
last_timings: dict = {}

_D = "ruin:destructible:"


def _check_points(value):
    for p in value:
        if not (isinstance(p, (list, tuple)) and len(p) == 3):
            return "site points must be a list of [x, y, z] triples"
    return None


class FractureProcessor(Processor):
    """Shell and volume Voronoi fracture of building parts into fragment prims."""

    name = "fracture"
    version = "1.0"
    scope = "block"  # authors only under its buildings: runs per block on workers with shards
    params = (
        Param("method", str, "auto", "auto (volume for closed pieces, shell otherwise), shell, volume or none.",
              choices=("auto", "shell", "volume", "none"), schema_attr=_D + "method"),
        Param("sites", int, 0, "Voronoi sites per part; 0 derives the count from fragmentSize or density.",
              min=0, schema_attr=_D + "sites"),
        Param("sitePoints", list, [], "Explicit sites [[x, y, z], ...] in the part's local space (volume).",
              schema_attr=_D + "sitePoints", check=_check_points),
        Param("fragmentSize", float, 0.6, "Typical fragment size in metres.", min=1e-9,
              schema_attr=_D + "fragmentSize"),
        Param("density", float, 0.0, "Sites per m^2 (shell) or m^3 (volume); 0 uses fragmentSize.", min=0,
              schema_attr=_D + "density"),
        Param("thickness", float, 0.1, "Shell fragments' thickness in metres.", min=1e-12,
              schema_attr=_D + "thickness"),
        Param("shrink", float, 0.02, "Shell: fraction by which a fragment's back face is shrunk.", min=0, max=0.9,
              schema_attr=_D + "shrink"),
        Param("minFragmentSize", float, 0.05, "Volume cells smaller than this (metres, cube root of volume) merge into a neighbour; closer sites are dropped.", min=0,
              schema_attr=_D + "minFragmentSize"),
        Param("impactPoint", Vec3, Vec3((0.0, 0.0, 0.0)), "World point around which sites cluster.",
              schema_attr=_D + "impactPoint"),
        Param("impactRadius", float, 0.0, "Radius (metres) of the impact cluster; 0 disables.", min=0,
              schema_attr=_D + "impactRadius"),
        Param("pattern", str, "auto", "Break pattern: auto (from the part's material class: courses for brick, "
              "stone and plaster, chunky for concrete, planks for wood, shards for glass), uniform, courses, "
              "chunky, planks or shards.", choices=("auto",) + patterns.PATTERNS, schema_attr=_D + "pattern"),
        Param("material", str, "", "Material class of parts that nothing classifies (no ruin:destructible:material "
              "or ruin:decay:material, no class word in the bound material's or the part's name): "
              "brick, stone, plaster, concrete, wood, glass, metal, or empty (uniform cells).",
              choices=("",) + materials.SURFACES),
        Param("courseHeight", float, 0.4, "courses: height of one course of cells in metres.", min=1e-6,
              schema_attr=_D + "courseHeight"),
        Param("grainStretch", float, 4.0, "planks: cells are this many times longer along the grain.", min=1.0,
              schema_attr=_D + "grainStretch"),
        Param("maxFragments", int, 400, "Budget: most sites per part (and so about the most fragments).", min=1,
              max=100000),
        Param("interiorColor", Vec3, Vec3((0.56, 0.54, 0.51)),
              "Colour of the cut faces of parts of no known material class (Interior_Default)."),
        Param("interiorTexture", str, "", "Optional texture file for every cut face material (UVs in metres)."),
        Param("contactGap", float, 0.01, "Faces this close (metres) and facing count as touching.", min=0),
        Param("anchorTolerance", float, 0.05, "Fragments this close (metres) to a building's base are anchored.",
              min=0),
    )

    def describe(self, ctx) -> list[str]:
        return [f"{b.path}: {len(b.parts)} part(s)" for b in ctx.scene.buildings]

    def run(self, ctx) -> None:
        clock = time.perf_counter
        t0 = clock()
        stage = ctx.stage
        mpu = float(UsdGeom.GetStageMetersPerUnit(stage)) or 1.0
        up = ctx.scene.up_index
        xcache = UsdGeom.XformCache(Usd.TimeCode.Default())
        tasks, infos, messages = [], [], []
        for b in ctx.scene.buildings:
            for part in b.parts:
                prim = stage.GetPrimAtPath(part.path)
                if not prim or not prim.IsA(UsdGeom.Mesh):
                    continue
                info = self._plan(ctx, prim, b.path, mpu, up, xcache, messages)
                if info is None:
                    continue
                tasks.append(info.pop("task"))
                infos.append(info)
        t1 = clock()
        task = ctx.progress.task("fracturing parts", total=len(tasks))
        results = ctx.map(fracture_part, tasks, keys=[info["path"] for info in infos])
        task.advance(len(tasks))
        task.close()
        # a block that kept failing comes back as None: its parts are left whole
        kept = [k for k, r in enumerate(results) if r is not None]
        infos, results = [infos[k] for k in kept], [results[k] for k in kept]
        for r in results:
            messages.extend(r.messages)
        t2 = clock()
        plans, first = self._adjacency(ctx, infos, results, mpu, up)
        t3 = clock()
        layer = ctx.layer
        # the Sdf.Path of every fragment, by global id: the neighbour targets
        self._frag_paths = [Sdf.Path(f"{fragments_path(info['path'])}/{_frag_name(i)}")
                            for info, r in zip(infos, results) for i in range(len(r.fragments))]
        with Sdf.ChangeBlock():
            interiors = {}  # (building, surface class): the building's own cut-face material
            for info, r in zip(infos, results):
                key = (info["building"], info["surface"])
                if r.fragments and key not in interiors:
                    interiors[key] = author.interior_material(layer, info["building"], info["surface"],
                                                              ctx.params["interiorColor"],
                                                              ctx.params["interiorTexture"])
            for inst in sorted({i["instance_root"] for i in infos if i["instance_root"]}):
                author.deinstance(layer, inst)
            for info, r, plan in zip(infos, results, plans):
                if not r.fragments:
                    continue
                self._author_part(layer, info, r, plan, interiors[(info["building"], info["surface"])])
        t4 = clock()
        last_timings.clear()
        last_timings.update(read=t1 - t0, fracture=t2 - t1, adjacency=t3 - t2, author=t4 - t3,
                            fragments=sum(len(r.fragments) for r in results))
        if messages:
            for m in messages:
                log.warning(m)
            data = dict(layer.customLayerData)
            data["ruinkitFractureMessages"] = Vt.StringArray(list(messages))
            layer.customLayerData = data

    # -- planning -------------------------------------------------------------------------------

    def _plan(self, ctx, prim: Usd.Prim, building: str, mpu: float, up: int, xcache, messages):
        path = str(prim.GetPath())
        method = ctx.param_for(prim, "method")
        if method == "none":
            return None
        instance_root = None
        if prim.IsInstanceProxy():
            p = prim.GetParent()
            while p and not p.IsInstance():
                p = p.GetParent()
            instance_root = str(p.GetPath()) if p else None
        if UsdGeom.Imageable(prim).ComputeVisibility() == UsdGeom.Tokens.invisible:
            messages.append(f"{path}: left alone: it is invisible")
            return None
        if prim.GetStage().GetPrimAtPath(fragments_path(path)):
            messages.append(f"{path}: left whole: {fragments_path(path)} already exists")
            return None
        if any(c.IsA(UsdGeom.Mesh) for c in Usd.PrimRange(prim) if c != prim):
            messages.append(f"{path}: left whole: a Mesh with Mesh descendants cannot be switched off alone")
            return None
        mesh = UsdGeom.Mesh(prim)
        try:
            first = Usd.TimeCode.EarliestTime()  # the default value, else the first time sample
            pts = np.asarray(mesh.GetPointsAttr().Get(first) or [], dtype=np.float64).reshape(-1, 3)
            counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(first) or [], dtype=np.int64)
            idx = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(first) or [], dtype=np.int64)
        except Exception as exc:  # unreadable attribute values
            messages.append(f"{path}: left whole: its mesh cannot be read ({exc})")
            return None
        if len(pts) == 0 or len(counts) == 0:
            messages.append(f"{path}: left whole: it has no points or faces")
            return None
        if counts.sum() != len(idx) or (len(idx) and (idx.min() < 0 or idx.max() >= len(pts))) or (counts < 0).any():
            raise RuinkitError(f"{path}: faceVertexCounts/faceVertexIndices do not match its points")
        world = matrix_to_numpy(xcache.GetLocalToWorldTransform(prim))
        local, _ = xcache.GetLocalTransformation(prim)
        local = matrix_to_numpy(local)
        det = abs(float(np.linalg.det(world[:3, :3])))
        if not np.isfinite(det) or det <= 1e-300:
            messages.append(f"{path}: left whole: its transform is singular")
            return None
        scale = det ** (1.0 / 3.0)
        unit_m = mpu * scale  # metres per local unit
        uv_name, corner_uv = _corner_uv(prim, counts, idx)
        corner_n = _corner_normals(mesh, counts, idx)
        left = mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded
        p = lambda name: ctx.param_for(prim, name)  # noqa: E731
        sites_pts = p("sitePoints")
        site_points = np.asarray(sites_pts, dtype=np.float64).reshape(-1, 3) if sites_pts else None
        radius = float(p("impactRadius"))
        impact = None
        if radius > 0:
            ip = np.append(np.asarray(p("impactPoint"), dtype=np.float64), 1.0)
            impact = (ip @ np.linalg.inv(world))[:3]
        try:
            surface = materials.prim_surface_class(prim)
        except ValueError as exc:
            raise RuinkitError(str(exc)) from None
        surface = surface or (ctx.params["material"] or None)
        pattern = p("pattern")
        if pattern == "auto":
            pattern = patterns.for_material(surface)
        g = world[:3, up]  # height = local point . g + world[3, up]
        g_len = float(np.linalg.norm(g))
        course_up = g / g_len if g_len > 0 else None
        requested_sites = int(p("sites"))
        budget = int(ctx.params["maxFragments"])
        if requested_sites > budget:
            messages.append(f"{path}: sites = {requested_sites} is over the budget fracture.maxFragments = {budget}; "
                            f"using {budget}")
        task = PartTask(
            path=path, points=pts, face_counts=counts, face_indices=idx, corner_uv=corner_uv,
            corner_normals=corner_n, left_handed=left, method=method,
            sites=min(requested_sites, budget), site_points=site_points,
            fragment_size=float(p("fragmentSize")) / unit_m,
            density_volume=float(p("density")) * unit_m ** 3,
            density_area=float(p("density")) * unit_m ** 2,
            thickness=float(p("thickness")) / unit_m, shrink=float(p("shrink")),
            min_fragment_size=float(p("minFragmentSize")) / unit_m,
            impact_point=impact, impact_radius=radius / unit_m, max_fragments=budget,
            unit_m=unit_m, seed=ctx.seed_for(path), pattern=pattern, up=course_up,
            course_height=float(p("courseHeight")) / (mpu * g_len) if g_len > 0 else 0.0,
            course_origin=-float(world[3, up]) / g_len if g_len > 0 else 0.0,
            grain_stretch=float(p("grainStretch")),
        )
        material = None
        binding = UsdShade.MaterialBindingAPI(prim)
        mat, _ = binding.ComputeBoundMaterial()
        if mat:
            material = str(mat.GetPath())
        face_mat = None
        subsets = UsdShade.MaterialBindingAPI(prim).GetMaterialBindSubsets()
        if subsets:
            face_mat = np.full(len(counts), -1, dtype=np.int64)
            mats = []
            for s in subsets:
                m, _ = UsdShade.MaterialBindingAPI(s.GetPrim()).ComputeBoundMaterial()
                if not m:
                    continue
                ids = np.asarray(s.GetIndicesAttr().Get() or [], dtype=np.int64)
                ids = ids[(ids >= 0) & (ids < len(counts))]
                mats.append(str(m.GetPath()))
                face_mat[ids] = len(mats) - 1
            face_mat = (face_mat, mats)
        return {"task": task, "path": path, "building": building, "world": world, "local": local,
                "material": material, "face_mat": face_mat, "uv_name": uv_name,
                "instance_root": instance_root, "scale": scale, "mpu": mpu, "surface": surface,
                "pattern": pattern}

    # -- adjacency and anchoring ------------------------------------------------------------------

    def _adjacency(self, ctx, infos, results, mpu, up):
        """Per building: contacts (neighbour fragments and areas) and anchored flags.

        Returns per part: {"nb_ptr": (n + 1,) offsets, "nb": global fragment ids (part offset
        + index, see ``first``), "nb_area": contact areas in the part's own units, "anchored":
        (n,) bool}, and ``first`` (parts + 1,) the global id of each part's first fragment.
        """
        sizes = [len(r.fragments) for r in results]
        first = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        plans = [{"nb_ptr": np.zeros(n + 1, np.int64), "nb": np.zeros(0, np.int64), "nb_area": np.zeros(0),
                  "anchored": np.zeros(n, bool)} for n in sizes]
        by_building: dict = {}
        for k, info in enumerate(infos):
            if sizes[k]:
                by_building.setdefault(info["building"], []).append(k)
        gap = ctx.params["contactGap"] / mpu
        tol_anchor = ctx.params["anchorTolerance"] / mpu
        for bpath in sorted(by_building):
            ks = by_building[bpath]
            # the building's fragments, part after part: entry e = bfirst[part] + index
            bsizes = np.array([sizes[k] for k in ks], np.int64)
            bfirst = np.concatenate([[0], np.cumsum(bsizes)])
            P_l, fc_l, fi_l, mask_l, low_l, nf_l = [], [], [], [], [], []
            ci, cj, ca = [], [], []
            vbase = 0
            for b, k in enumerate(ks):
                frags, info = results[k].fragments, infos[k]
                M = info["world"]
                area_scale = info["scale"] ** 2
                npts = np.array([len(f.points) for f in frags], np.int64)
                P = np.concatenate([f.points for f in frags]) @ M[:3, :3] + M[3, :3]
                pst = np.cumsum(npts) - npts
                low_l.append(np.minimum.reduceat(P[:, up], pst))
                fc = [f.face_counts for f in frags]
                nf = np.array([len(c) for c in fc], np.int64)
                nf_l.append(nf)
                # exterior faces meet other pieces and parts; cut faces of non-convex pieces
                # (several fragments per cell) are matched here too
                exact = np.array([f.convex or f.method == "shell" or getattr(f, "exact_cuts", False) for f in frags])
                interior = np.concatenate([f.interior for f in frags])
                mask_l.append(~interior | ~np.repeat(exact, nf))
                fc_l.append(np.concatenate(fc))
                ncorner = np.array([len(f.face_indices) for f in frags], np.int64)
                fi_l.append(np.concatenate([f.face_indices for f in frags]).astype(np.int64)
                            + np.repeat(pst + vbase, ncorner))
                P_l.append(P)
                vbase += len(P)
                base = bfirst[b]
                for i, f in enumerate(frags):
                    for j, a in f.contacts:
                        ci.append(base + i)
                        cj.append(base + j)
                        ca.append(a * area_scale)
            nfr = int(bfirst[-1])
            owner = np.repeat(np.arange(nfr), np.concatenate(nf_l))
            table = adjacency.face_table(np.concatenate(P_l), np.concatenate(fc_l), np.concatenate(fi_l), owner,
                                         np.concatenate(mask_l))
            pi, pj, pa = adjacency.plane_contacts(table, max(gap, 1e-12))
            # contacts found by construction are reported from both sides: the larger counts;
            # then the plane contacts are added
            m = np.int64(nfr)
            ci, cj, ca = np.array(ci, np.int64), np.array(cj, np.int64), np.array(ca, np.float64)
            ckey = np.minimum(ci, cj) * m + np.maximum(ci, cj)
            keys = unique_ints(np.concatenate([ckey, pi * m + pj]))
            total = np.zeros(len(keys))
            if len(ckey):
                np.maximum.at(total, np.searchsorted(keys, ckey), ca)
            total[np.searchsorted(keys, pi * m + pj)] += pa
            ki, kj = keys // m, keys % m
            ok = (total > 0) & (ki != kj)  # a non-convex fragment's faces may face each other
            ki, kj, total = ki[ok], kj[ok], total[ok]
            src = np.concatenate([ki, kj])
            dst = np.concatenate([kj, ki])
            area = np.concatenate([total, total])
            order = np.lexsort((dst, src))
            src, dst, area = src[order], dst[order], area[order]
            lows = np.concatenate(low_l)
            anchored = lows <= lows.min() + tol_anchor
            part_of = np.repeat(np.arange(len(ks)), bsizes)
            gid = (first[np.asarray(ks)] - bfirst[:-1])[part_of]  # entry -> global fragment id offset
            for b, k in enumerate(ks):
                lo_e, hi_e = bfirst[b], bfirst[b + 1]
                s0, s1 = np.searchsorted(src, [lo_e, hi_e])
                # contact areas are written in the fragment's own (part-local) units, like its
                # points and volume: world area / (world scale of the part)^2
                local = 1.0 / infos[k]["scale"] ** 2
                counts = np.bincount(src[s0:s1] - lo_e, minlength=int(hi_e - lo_e))
                plans[k] = {"nb_ptr": np.concatenate([[0], np.cumsum(counts)]),
                            "nb": dst[s0:s1] + gid[dst[s0:s1]], "nb_area": area[s0:s1] * local,
                            "anchored": anchored[lo_e:hi_e]}
        return plans, first

    # -- authoring ---------------------------------------------------------------------------------

    def _author_part(self, layer, info, r, plan, interior):
        path = info["path"]
        xf_path = fragments_path(path)
        author.deactivate(layer, path)
        xform = author.fragments_xform(layer, xf_path, info["local"])
        face_mat = info["face_mat"]
        writer = author.FragmentWriter(xform, source=path, material=info["material"], interior_mat=interior,
                                       extra_uv_name=info["uv_name"])
        writer.prepare(r.fragments)
        paths = self._frag_paths
        ptr = plan["nb_ptr"].tolist()
        nb = plan["nb"].tolist()
        areas = np.ascontiguousarray(plan["nb_area"], np.float32)
        anchored = plan["anchored"].tolist()
        FA = Vt.FloatArray.FromNumpy
        for i, f in enumerate(r.fragments):
            subsets = []
            if face_mat is not None and r.tri_face is not None:
                fm, mats = face_mat
                src_face = np.where(f.face_tri >= 0, r.tri_face[np.maximum(f.face_tri, 0)], -1)
                m_of = np.where(src_face >= 0, fm[np.maximum(src_face, 0)], -1)
                for mi in range(len(mats)):
                    faces = np.nonzero((m_of == mi) & ~f.interior)[0]
                    if len(faces):
                        subsets.append((f"material_{mi}", mats[mi], faces))
            s, e = ptr[i], ptr[i + 1]
            writer.write(_frag_name(i), f, frag_id=i, volume=abs(f.volume),
                         anchored=anchored[i], subsets=subsets,
                         neighbors=[paths[g] for g in nb[s:e]], areas=FA(areas[s:e]))


def _frag_name(i: int) -> str:
    return f"frag_{i:04d}"


def fragments_path(part_path: str) -> str:
    """Path of the Xform holding the fragments of ``part_path``."""
    parent, name = part_path.rsplit("/", 1)
    return f"{parent}/{name}_fragments"


def _corner_uv(prim, counts, idx):
    api = UsdGeom.PrimvarsAPI(prim)
    pv = api.GetPrimvar("st")
    if not pv or not pv.HasValue():
        pv = None
        for cand in api.GetPrimvarsWithValues():
            if cand.GetTypeName() in (Sdf.ValueTypeNames.TexCoord2fArray, Sdf.ValueTypeNames.Float2Array,
                                      Sdf.ValueTypeNames.TexCoord2dArray, Sdf.ValueTypeNames.Double2Array):
                pv = cand
                break
    if pv is None:
        return None, None
    vals = pv.ComputeFlattened()
    if vals is None:
        return None, None
    vals = np.asarray(vals, dtype=np.float64).reshape(-1, 2)
    out = _expand(vals, pv.GetInterpolation(), counts, idx)
    return pv.GetPrimvarName(), out


def _corner_normals(mesh, counts, idx):
    api = UsdGeom.PrimvarsAPI(mesh.GetPrim())
    pv = api.GetPrimvar("normals")
    if pv and pv.HasValue():
        vals, interp = pv.ComputeFlattened(), pv.GetInterpolation()
    else:
        attr = mesh.GetNormalsAttr()
        vals = attr.Get() if attr.HasValue() else None
        interp = mesh.GetNormalsInterpolation()
    if vals is None or len(vals) == 0:
        return None
    vals = np.asarray(vals, dtype=np.float64).reshape(-1, 3)
    out = _expand(vals, interp, counts, idx)
    if out is not None and not np.isfinite(out).all():
        return None
    return out


def _expand(vals, interp, counts, idx):
    """A primvar's values, one per face corner (None when its size does not fit)."""
    nc = len(idx)
    if interp == UsdGeom.Tokens.faceVarying:
        return vals if len(vals) == nc else None
    if interp in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying):
        return vals[idx] if len(idx) and idx.max() < len(vals) else None
    if interp == UsdGeom.Tokens.uniform:
        return np.repeat(vals, counts, axis=0) if len(vals) == len(counts) else None
    if interp == UsdGeom.Tokens.constant and len(vals) >= 1:
        return np.repeat(vals[:1], nc, axis=0)
    return None
