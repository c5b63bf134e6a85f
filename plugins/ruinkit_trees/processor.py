"""The trees processor: trees grow about their base, and new vegetation takes the ground and
the rubble back as PointInstancers. See docs/trees.md."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, Vt

from ruinkit import Param, Processor, standing
from ruinkit.arrays import transform_points, world_matrix
from ruinkit.errors import RuinkitError
from ruinkit.scene import name_tokens, part_role
from ruinkit.params import nearest_authored
from ruinkit_trees import growth as G
from ruinkit_trees import heaps as H
from ruinkit_trees import sites as S
from ruinkit_trees.prototypes import BUILDERS, corner_normals

PIVOT_OP = "xformOp:translate:treesPivot"
SCALE_OP = "xformOp:scale:trees"
RATE_ATTR = "ruin:growth:rate"
MAX_ATTR = "ruin:growth:maxScale"
SPECIES_ATTR = "ruin:growth:species"
SETTLE_YEARS = 2.0  # a fallen fragment is taken as lying still this long after it breaks
MOVED_M = 0.2  # a broken fragment whose rest pose is this far (metres) from where it stood is rubble
FIXED_COLOR = "ruin:vegetation:fixedColor"  # prototype primvar: bark and flowers, the same on every instance
FIXED_SUFFIX = "_Fixed"  # the material for them: <vegetation material>_Fixed
CRACK_M = 0.06  # plants on a hard surface within this of a crack line
#: words of a material, GeomSubset or prim name that make ground hard: (asphalt-like, paving-like)
HARD_WORDS = (("asphalt", "road", "street", "tarmac", "parking", "highway", "lane"),
              ("paving", "pavement", "sidewalk", "concrete", "kerb", "curb", "plaza", "cobble", "tile", "stone"))


class TreesProcessor(Processor):
    """Trees grow over the years; meadow, shrubs and trees take the ground and the rubble back by succession."""

    name = "trees"
    version = "1"
    after = ("fracture", "collapse", "ivy")
    #: per block on workers with shards: each job grows the trees and sows the ground of its
    #: share of the site (ctx.owns_site) and the rubble of its buildings
    scope = "block"
    params = (
        Param("growTrees", bool, True, "Grow the scene's trees (off keeps them as they are)."),
        Param("enabled", bool, True, "Whether a tree grows (per prim: ruin:growth:enabled).",
              schema_attr="ruin:growth:enabled"),
        Param("rate", float, 0.03, "Relative scale a tree gains per year at first, when neither the "
              "prim nor its species says.", min=0, max=10),
        Param("maxScale", float, 2.0, "Largest scale a tree reaches, when neither the prim nor its "
              "species says.", min=1, max=100),
        Param("vegetation", bool, True, "Grow new vegetation: meadow, shrubs and trees by succession."),
        Param("density", float, 1.0, "Multiplier on the number of new plants per square metre of open "
              "ground (per ground prim: ruin:growth:vegetationDensity).", min=0, max=100,
              schema_attr="ruin:growth:vegetationDensity"),
        Param("rubbleDensity", float, 4.0, "Multiplier on the number of new plants per square metre of "
              "rubble and roofless floors (docs/trees.md: why 4).", min=0, max=100),
        Param("onset", float, 0.0, "Years added before anything grows on a site that has opened.", min=0),
        Param("succession", float, 1.0, "Multiplier on the years each species waits after a site opens "
              "(meadow 1-6, shrubs 3-20, pioneers 4-25, maples 15-40).", min=0.01, max=100),
        Param("clearance", float, 0.25, "No new shrub or tree closer than this (metres) to a standing wall.",
              min=0),
        Param("edgeWidth", float, 0.35, "Plants on asphalt and paving only within this (metres) of their "
              "edge, or on a crack.", min=0),
        Param("crackDensity", float, 0.03, "Cracks per square metre of asphalt and paving.", min=0, max=10),
        Param("maxInstances", int, 20000, "Most new plants per instancer (meadow, shrubs, trees).", min=1),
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
        veg, crack_lines = _plan_vegetation(ctx, years) if ctx.params["vegetation"] else ([], [])
        root = _root_path(ctx.stage) if veg or crack_lines else None
        # instancer positions are in their home prim's space (read now: no Usd calls in the block)
        to_home = _homes(ctx.stage, root, veg) if root else {}
        with Sdf.ChangeBlock():
            for plan in trees:
                _write_tree(ctx.layer, plan, codes)
            if root:
                _write_vegetation(ctx.layer, root, to_home, ctx.scene.up_index, ctx.scene.meters_per_unit or 1.0,
                                  veg, crack_lines, years, codes,
                                  site_group="" if ctx.block is None else ctx.block.name)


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
    for path in _owned(ctx, ctx.scene.trees):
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
        if _stands_on_its_own_ground(prim, up, t0):
            warnings.warn(f"trees: {path} carries its own ground (its lowest tenth spans at least half its width: a "
                          "kit tile with trees on a lawn slab); scaling it would grow the slab over the kerb, so "
                          "it does not grow", stacklevel=2)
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


#: A tree whose lowest tenth (along up) is at least this share of its widest extent stands on
#: a slab of its own (:func:`_stands_on_its_own_ground`); a trunk is a tenth of its crown or less.
OWN_GROUND_SHARE = 0.5


def _owned(ctx, paths) -> list[str]:
    """The trees this run grows: all in a whole run; in a block job those whose footprint's
    centre is in its share of the site (the client gives it those, and the trees near it)."""
    if ctx.site is None or not paths:
        return list(paths)
    from ruinkit.blocks import footprint_centres, footprints_of

    centres = footprint_centres(footprints_of(ctx.stage, list(paths), ctx.scene.up_index), ctx.scene.up_index)
    mine = ctx.owns_site(centres) & np.isfinite(centres).all(axis=1)
    return [p for p, m in zip(paths, mine) if m]


def _key(ctx, key: str) -> str:
    """A random stream's key; a block job's own (the streams of two blocks must differ)."""
    return key if ctx.block is None else f"{key}:{ctx.block.name}"


def _clip_to_share(ctx, lo, hi):
    """The box plants are looked for in, cut to the block job's share of the site (None, None
    when they do not meet)."""
    axes = [k for k in range(3) if k != ctx.scene.up_index]
    s_lo, s_hi = ctx.site.box()
    lo, hi = lo.copy(), hi.copy()
    for k, ax in enumerate(axes):
        lo[ax], hi[ax] = max(lo[ax], s_lo[k]), min(hi[ax], s_hi[k])
        if lo[ax] >= hi[ax]:
            return None, None
    return lo, hi


def _stands_on_its_own_ground(prim: Usd.Prim, up: np.ndarray, t0) -> bool:
    """True for a "tree" whose meshes include the ground it stands on: kits sell trees on a
    lawn tile (Kenney's grass-trees: a 8 m slab with trees on it), and growing that prim
    about its base grows the slab over the kerbs into the street. Told apart by the width
    of its lowest tenth against its whole width, across the up axis (the sample town's
    trees: 0.26-0.36 m of 3.7-4.8 m; Kenney's tiles: 8.0 of 8.0-8.6 m)."""
    pts = []
    for p in Usd.PrimRange(prim):
        if p.IsA(UsdGeom.Mesh):
            v = np.asarray(UsdGeom.Mesh(p).GetPointsAttr().Get(t0) or [], float).reshape(-1, 3)
            if len(v):
                pts.append(transform_points(v, world_matrix(p, t0)))
    if not pts:
        return False
    v = np.concatenate(pts)
    v = v[np.isfinite(v).all(1)]
    if len(v) < 4:
        return False
    h = v @ up
    flat = v - np.outer(h, up)
    width = float(np.ptp(flat, axis=0).max())
    base = flat[h <= h.min() + 0.1 * (h.max() - h.min())]
    return width > 0 and float(np.ptp(base, axis=0).max()) >= OWN_GROUND_SHARE * width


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

def _hard_class(names) -> int:
    """0 asphalt-like, 1 paving-like, -1 soft, from the words of the names given."""
    words = set()
    for n in names:
        if n:
            words.update(name_tokens(str(n)))
    for cls, group in enumerate(HARD_WORDS):
        if any(w in words or w + "s" in words for w in group):
            return cls
    return -1


def _ground_face_classes(prim: Usd.Prim, n_faces: int) -> np.ndarray:
    """Per face: 0 asphalt-like, 1 paving-like, -1 soft (soil), from the names of the prim,
    its ancestors, its material and the GeomSubsets that bind materials to its faces."""
    binding = UsdShade.MaterialBindingAPI(prim)
    names = [p.name for p in prim.GetPath().GetPrefixes()[1:]]
    mat = binding.ComputeBoundMaterial()[0]
    base = _hard_class(names + ([mat.GetPrim().GetName()] if mat else []))
    out = np.full(n_faces, base, dtype=np.int64)
    for subset in UsdGeom.Subset.GetAllGeomSubsets(UsdGeom.Imageable(prim)):
        idx = np.asarray(subset.GetIndicesAttr().Get() or [], dtype=np.int64)
        idx = idx[(idx >= 0) & (idx < n_faces)]
        smat = UsdShade.MaterialBindingAPI(subset.GetPrim()).ComputeBoundMaterial()[0]
        out[idx] = _hard_class([subset.GetPrim().GetName()] + ([smat.GetPrim().GetName()] if smat else []))
    return out


def _scene_surfaces(ctx):
    """Every triangle that plants may stand on or must keep clear of, with the years it is
    there and what it is; the hard ground's edges and cracks. The geometry comes from the
    core's reader of what stands (:mod:`ruinkit.standing`, read once per run); names, roles
    and materials of the ground with Usd, outside any change block."""
    stage, tl = ctx.stage, ctx.timeline
    up = np.eye(3)[ctx.scene.up_index]
    mpu = ctx.scene.meters_per_unit or 1.0
    st = standing.of(ctx)
    a, b = S.horizontal_frame(up)
    edge_pts, crack_lines = [], []
    # pieces in the order ground, buildings, the rest; per piece what it is
    n = len(st)
    taken = np.zeros(n, bool)
    order: list[np.ndarray] = []
    kind_p = np.full(n, S.OTHER, np.int64)
    mult_p = np.ones(n)
    tri_kind: dict[int, np.ndarray] = {}  # ground piece -> per-triangle kind
    for path in ctx.scene.ground:
        prim = stage.GetPrimAtPath(path)
        if not prim or not prim.IsActive():
            continue
        sel = st.under(path)
        sel = sel[~taken[sel]]
        taken[sel] = True
        order.append(sel)
        for i in sel:
            mesh = stage.GetPrimAtPath(st.paths[i])
            counts, indices = st.piece_faces(i)
            cls = _ground_face_classes(mesh, len(counts))
            rows = st.tri_rows([i])
            tri_cls = cls[st.tri_face[rows]]
            tri_kind[int(i)] = np.where(tri_cls >= 0, S.HARD, S.SOIL)
            mult_p[i] = float(ctx.param_for(mesh, "density"))
            if (cls >= 0).any():
                world = st.world_points("rest", [i])
                segs = S.hard_edges(cls, counts, indices, world)
                edge_pts.append(S.sample_segments(segs, 0.1 / mpu, a, b))
                hard = st.triangles("rest", [i])[tri_cls >= 0]
                lines = S.cracks(hard, up, ctx.params["crackDensity"], mpu, ctx.rng("cracks:" + st.paths[i]))
                if ctx.block is not None and lines:  # each crack once, in the block whose share it starts in
                    lines = [ln for ln, mine in zip(lines, ctx.owns_site(np.array([ln[0] for ln in lines])))
                             if mine]
                crack_lines += lines
    site_p = np.zeros(n, bool)
    site_p[taken] = True
    bldg_p = np.zeros(n, bool)
    roles = {p.path: p.role for bd in ctx.scene.buildings for p in bd.parts}
    for bd in ctx.scene.buildings:
        broot = stage.GetPrimAtPath(bd.path)
        if not broot or not broot.IsActive():
            continue
        sel = st.of_building(bd.path)
        sel = sel[~taken[sel]]
        taken[sel] = True
        order.append(sel)
        site_p[sel] = True
        bldg_p[sel] = True
        for i in sel:
            src = st.sources[i]
            role = roles.get(src)
            if role is None:  # a fragment: its source part's role (the source is inactive now)
                source = stage.GetPrimAtPath(src)
                role = roles[src] = part_role(source if source else stage.GetPrimAtPath(st.paths[i]), bd.path)
            kind_p[i] = S.ROOF if role == "roof" else S.FLOOR if role in ("floor", "stairs") else S.OTHER
    order.append(np.nonzero(~taken)[0])  # everything else that stands: props, the scene's trees
    pieces = np.concatenate(order)
    if not len(pieces) or not len(st.tri_rows(pieces)):
        return None
    # rubble: a fragment of a building that collapse leaves elsewhere than where it stood
    rubble = np.zeros(n, bool)
    cand = np.nonzero(bldg_p & np.isfinite(st.break_year))[0]
    if len(cand):
        rubble[cand] = st.moved(MOVED_M / mpu)[cand]
    until_p = np.where(bldg_p, st.break_year, np.inf)
    rest_tris = st.triangles("rest", pieces)
    n_tri = np.diff(st.tri_start)[pieces]
    rest_start = np.concatenate([[0], np.cumsum(n_tri)])
    rub = pieces[rubble[pieces]]
    end_tris = st.triangles("end", rub)
    # the old interleaved order: each piece's triangles, followed by its rubble pose (built
    # for all pieces at once: row r of the table is local triangle ``local`` of piece ``j``)
    owner_p = np.where(bldg_p, st.building, -1)  # the building a piece belongs to (its rubble too)
    end_off = len(rest_tris)
    rub_j = rubble[pieces]
    end_first = np.zeros(len(pieces), np.int64)  # where each rubble piece's end pose starts in end_tris
    end_first[rub_j] = np.concatenate([[0], np.cumsum(n_tri[rub_j])])[:-1]
    block = n_tri * (1 + rub_j)
    j_of = np.repeat(np.arange(len(pieces)), block)
    pos = np.arange(int(block.sum())) - np.repeat(np.cumsum(block) - block, block)
    in_end = pos >= n_tri[j_of]
    local = np.where(in_end, pos - n_tri[j_of], pos)
    take = np.where(in_end, end_off + end_first[j_of] + local, rest_start[j_of] + local)
    pc = pieces[j_of]
    kind_rest = kind_p[pc]
    for i, per_tri in tri_kind.items():  # ground pieces: a kind per triangle
        rows = np.nonzero((pc == i) & ~in_end)[0]
        kind_rest[rows] = per_tri[local[rows]]
    settled = np.minimum(st.break_year[pc] + SETTLE_YEARS, tl.years)
    since = np.where(in_end, settled, 0.0)
    until = np.where(in_end, np.inf, until_p[pc])
    kind = np.where(in_end, S.RUBBLE, kind_rest)
    mult = np.where(in_end, float(ctx.params["rubbleDensity"]), mult_p[pc])
    site = ~in_end & site_p[pc]
    owner = owner_p[pc].astype(np.int64)
    cat = np.concatenate
    tris = cat([rest_tris, end_tris])[take]
    edges = cat(edge_pts) if edge_pts else np.zeros((0, 2))
    crack2 = cat([S.sample_segments(np.stack([l[:-1], l[1:]], axis=1), 0.03 / mpu, a, b) for l in crack_lines]) \
        if crack_lines else np.zeros((0, 2))
    return dict(tris=tris, since=since, until=until, kind=kind.astype(np.int64), solid=pc * 2 + in_end,
                mult=mult, site=site, owner=owner, buildings=st.buildings,
                edges=edges, crack_points=crack2, cracks=crack_lines)


def _plan_vegetation(ctx, years: np.ndarray):
    """The new plants of each layer (meadow, shrubs, trees) and the crack lines."""
    from scipy.spatial import cKDTree

    params, tl = ctx.params, ctx.timeline
    up = np.eye(3)[ctx.scene.up_index]
    mpu = ctx.scene.meters_per_unit or 1.0
    surf = _scene_surfaces(ctx)
    if surf is None:
        return [], []
    ground_sel = np.isin(surf["kind"], (S.SOIL, S.HARD))
    layer = np.where(ground_sel, 1, np.where(surf["kind"] == S.RUBBLE, 2, 0))  # ground, rubble, the rest
    obs = S.Obstacles(surf["tris"], surf["since"], surf["until"], layer, surf["solid"])
    solid = obs.without(1)  # what plants keep clear of: all but the ground
    no_rubble = obs.without(2)
    kind = surf["kind"]
    # the box plants may grow in: the ground and the buildings as they stand at first (rubble
    # that a simulation threw off the map is not a place to look for plants)
    box_pts = surf["tris"][surf["site"]].reshape(-1, 3)
    if not len(box_pts):
        return [], surf["cracks"]
    lo, hi = box_pts.min(axis=0), box_pts.max(axis=0)
    if ctx.site is not None:  # a block job sows its share of the site only
        lo, hi = _clip_to_share(ctx, lo, hi)
        if lo is None:
            return [], surf["cracks"]
    ground = np.isin(kind, (S.SOIL, S.HARD))
    ground_level = float((surf["tris"][ground].reshape(-1, 3) @ up).min()) if ground.any() else float((lo @ up))
    a, b = S.horizontal_frame(up)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    area_m2 = float(np.ptp(corners @ a) * np.ptp(corners @ b)) * mpu * mpu
    edge_tree = cKDTree(surf["edges"]) if len(surf["edges"]) else None
    crack_tree = cKDTree(surf["crack_points"]) if len(surf["crack_points"]) else None
    end = float(tl.years)
    # collapse's rubble heaps (instancers, not meshes: the drops do not see them)
    heaps = H.read(ctx.stage, [b.path for b in ctx.scene.buildings], tl, up)
    # candidates are dropped at ``top`` per m² and kept at want / top: rubbleDensity raises
    # ``top`` only where there is rubble (a scene without rubble keeps its draws)
    rubble_here = heaps is not None or bool((kind == S.RUBBLE).any())
    out = []
    for layer in ("meadow", "shrub", "tree"):
        dens = G.LAYER_DENSITY[layer]
        top = max(dens.values()) * max(1.0, float(params["density"]),
                                       float(params["rubbleDensity"]) if rubble_here else 1.0)
        rng = ctx.rng(_key(ctx, "vegetation:" + layer))
        # at most a few candidates per instance kept (a guard for vast scenes)
        n = int(min(rng.poisson(top * area_m2), 8 * params["maxInstances"]))
        sites = S.drop_sites(obs, kind, lo, hi, up, n, end, rng, mpu, edge_tree, crack_tree,
                             params["edgeWidth"], CRACK_M, ground_level)
        if ctx.site is not None:
            sites = sites.take(ctx.owns_site(sites.points))
        if heaps is not None:
            # on a heap, plants grow on the mound (where it has grown over the spot), not under it
            # (a drop that lands on a fallen fragment lying in the heap is a rubble site on its top)
            sites = sites.take(~H.inside(heaps, sites.points, up) | (sites.substrate == S.SUBSTRATES.index("rubble")))
            pts, opens, home = H.sites(heaps, top, ctx.rng(_key(ctx, "vegetation:heaps:" + layer)), up, mpu, H.SETTLE_YEARS)
            # a mound sunk into a floor slab or around its fragments: its plants stand on their top
            pts = S.out_of_solids(obs, kind, pts, up, opens, mpu)
            opens = S.open_sky_year(obs, pts, up, opens, mpu)  # a heap under a standing roof waits for it
            keep = opens < end
            sites = sites.plus(S.Sites(pts[keep], np.full(int(keep.sum()), S.SUBSTRATES.index("rubble")),
                                       opens[keep], ((pts[keep] @ up) - ground_level) * mpu, home[keep]))
        if not len(sites.points):
            continue
        sites = sites.take(~_rubble_on_a_roof(no_rubble, kind, sites, up, mpu))
        if not len(sites.points):
            continue
        # keep each at its substrate's density (times the multipliers), patchy for shrubs
        _, _, tri = obs.first_hit(sites.points + up * (0.01 / mpu), -up, 0.05 / mpu, sites.opens)
        m = np.where(tri >= 0, surf["mult"][np.maximum(tri, 0)], 1.0)
        if sites.home is not None:  # a heap's sites: rubble
            m = np.where(sites.home != "", float(params["rubbleDensity"]), m)
        want = np.array([dens[S.SUBSTRATES[i]] for i in sites.substrate]) * m
        if layer == "shrub":
            want *= 2.0 * S.noise(np.stack([sites.points @ a, sites.points @ b], axis=1), 12.0, mpu, rng) ** 2
        elif layer == "meadow":
            want *= 0.6 + 0.8 * S.noise(np.stack([sites.points @ a, sites.points @ b], axis=1), 6.0, mpu, rng)
        keep = rng.random(len(sites.points)) < want / top
        if layer == "tree":
            keep &= ~((sites.substrate == S.SUBSTRATES.index("floor")) & (sites.height > G.TREE_FLOOR_HEIGHT))
        sites = sites.take(keep)
        if not len(sites.points):
            continue
        plants = _species_for(layer, sites, rng, params)
        if sites.home is not None:  # a heap is fine gravel and dust: ruderals need no soil to gather first
            plants["birth"] = np.where(sites.home != "", plants["birth"] - params["succession"] * H.RUBBLE_EXTRA_YEARS,
                                       plants["birth"])
        plants["birth"] = np.maximum(plants["birth"], 0.0)
        alive = plants["birth"] < end
        sites, plants = sites.take(alive), {k: v[alive] for k, v in plants.items()}
        if not len(sites.points):
            continue
        ok = _clear(solid, sites.points, plants, layer, up, mpu, params["clearance"])
        sites, plants = sites.take(ok), {k: v[ok] for k, v in plants.items()}
        if layer == "tree" and len(sites.points):
            ok = _spaced(sites.points, plants["birth"], 2.5 / mpu)
            sites, plants = sites.take(ok), {k: v[ok] for k, v in plants.items()}
        if len(sites.points) > params["maxInstances"]:
            sel = np.sort(ctx.rng(_key(ctx, layer + ":cap")).choice(len(sites.points), params["maxInstances"], replace=False))
            sites, plants = sites.take(sel), {k: v[sel] for k, v in plants.items()}
        if not len(sites.points):
            continue
        order = np.lexsort((sites.points[:, 2], sites.points[:, 1], sites.points[:, 0]))
        sites, plants = sites.take(order), {k: v[order] for k, v in plants.items()}
        sp = plants["species"]
        age = years[:, None] - plants["birth"][None, :]
        h = G.plant_height(age, plants["hmax"][None, :], plants["k"][None, :], plants["c"][None, :])
        h = np.where(age > 0, h, 0.0)
        w = h * plants["width"][None, :]
        w = np.minimum(w, plants["wcap"][None, :])
        names = [G.SPECIES_TABLE[i].name for i in sorted(set(sp.tolist()))]
        proto_names = [f"{nm}_{v}" for nm in names for v in range(G.VARIANTS)]
        local = {G.SPECIES_INDEX[nm]: j for j, nm in enumerate(names)}
        proto = np.array([local[s_] * G.VARIANTS for s_ in sp], dtype=np.int32) + plants["variant"].astype(np.int32)
        color = _instance_colors(proto, proto_names, layer, ctx.rng(_key(ctx, "vegetation:colour:" + layer)))
        # a plant in a building's rubble, heaps or rooms belongs to that building (written under it)
        _, _, under = obs.first_hit(sites.points + up * (0.01 / mpu), -up, 0.05 / mpu, sites.opens)
        inside = np.isin(sites.substrate, (S.SUBSTRATES.index("rubble"), S.SUBSTRATES.index("floor")))
        owner = np.where((under >= 0) & inside, surf["owner"][np.maximum(under, 0)], -1)
        home = np.array([surf["buildings"][o] if o >= 0 else "" for o in owner], dtype=object)
        if sites.home is not None:
            home = np.where(sites.home != "", sites.home, home)
        out.append({"name": {"meadow": "Meadow", "shrub": "Shrubs", "tree": "Trees"}[layer],
                    "points": sites.points, "proto": proto, "protos": proto_names,
                    "quat": plants["quat"], "height": h / mpu, "width": w / mpu,
                    "birth": plants["birth"], "substrate": sites.substrate, "color": color, "home": home})
    return out, surf["cracks"]


#: (colour its foliage drifts towards, most of the way) for a positive / negative draw, per layer:
#: straw-yellow or blue-green; meadow dries out more than a tree's crown
_DRIFT = {"meadow": (((0.30, 0.27, 0.08), 0.30), ((0.04, 0.15, 0.06), 0.25)),  # linear, like the foliage
          "shrub": (((0.16, 0.15, 0.04), 0.30), ((0.025, 0.09, 0.05), 0.25)),
          "tree": (((0.20, 0.19, 0.05), 0.30), ((0.03, 0.11, 0.07), 0.25))}


def _instance_colors(proto: np.ndarray, proto_names: list, layer: str, rng) -> np.ndarray:
    """(n, 3) foliage colour of each instance: its prototype's foliage colour, drifted towards
    straw-yellow or blue-green and made lighter or darker at random (no two crowns alike)."""
    base = np.array([_foliage_color(name) for name in proto_names])[proto]
    n = len(proto)
    s = rng.uniform(-1.0, 1.0, n)
    bright = rng.uniform(0.8, 1.15, n)
    (warm, w_amt), (cool, c_amt) = _DRIFT[layer]
    t = np.where(s > 0, s * w_amt, -s * c_amt)[:, None]
    target = np.where((s > 0)[:, None], np.asarray(warm), np.asarray(cool))
    return np.clip(((1.0 - t) * base + t * target) * bright[:, None], 0.0, 1.0).astype(np.float32)


_FOLIAGE: dict = {}


def _foliage_color(name: str) -> np.ndarray:
    """Mean vertex colour of a prototype's foliage faces (its bark and flowers left out)."""
    if name not in _FOLIAGE:
        _, counts, idx, cols, fixed, _ = _built(BUILDERS[name], 2)  # the prototype's own arrays, built once
        corner_fixed = np.repeat(fixed, counts)
        verts = np.unique(idx[~corner_fixed]) if (~corner_fixed).any() else np.unique(idx)
        _FOLIAGE[name] = cols[verts].mean(axis=0)
    return _FOLIAGE[name]


def _rubble_on_a_roof(no_rubble: S.Obstacles, kind: np.ndarray, sites: S.Sites, up, mpu) -> np.ndarray:
    """(n,) bool: rubble sites lying on (or sunk into) a roof that still stands when they
    open: what is below the rubble, within 1.5 m, is a roof. Nothing grows on a standing roof,
    not even on the rubble that came to rest on it."""
    out = np.zeros(len(sites.points), dtype=bool)
    on_rubble = np.nonzero(sites.substrate == S.SUBSTRATES.index("rubble"))[0]
    if not len(on_rubble):
        return out
    hit, _, tri = no_rubble.first_hit(sites.points[on_rubble] + up * (0.02 / mpu), -up, 1.5 / mpu,
                                      sites.opens[on_rubble])
    out[on_rubble[hit]] = kind[tri[hit]] == S.ROOF
    return out


def _species_for(layer: str, sites: S.Sites, rng, params) -> dict:
    """Species, size, shape and birth year of the plant on each site."""
    n = len(sites.points)
    if layer == "meadow":
        sp = np.full(n, G.SPECIES_INDEX["Meadow"])
    elif layer == "shrub":
        sp = np.full(n, G.SPECIES_INDEX["Shrub"])
    else:
        names = ("Birch", "Willow", "Maple")
        sp = np.empty(n, dtype=np.int64)
        u = rng.random(n)
        for i in range(n):
            shares = np.cumsum(G.TREE_SHARES[S.SUBSTRATES[sites.substrate[i]]])
            sp[i] = G.SPECIES_INDEX[names[int(np.searchsorted(shares / shares[-1], u[i], side="right"))]]
    table = G.SPECIES_TABLE
    lo = np.array([table[s].height[0] for s in sp])
    hi = np.array([table[s].height[1] for s in sp])
    hmax = lo + (hi - lo) * rng.random(n)
    wlo = np.array([table[s].width[0] for s in sp])
    whi = np.array([table[s].width[1] for s in sp])
    width = wlo + (whi - wlo) * rng.random(n)
    dlo = np.array([table[s].delay[0] for s in sp])
    dhi = np.array([table[s].delay[1] for s in sp])
    # a fallen heap or a floor needs a little soil first; an asphalt edge a little longer
    extra = np.array([0.0, 2.0, 3.0, 1.0])[sites.substrate]
    birth = sites.opens + params["onset"] + params["succession"] * (dlo + (dhi - dlo) * rng.random(n) + extra)
    edge = sites.substrate == S.SUBSTRATES.index("edge")
    wcap = np.where(edge & (layer != "tree"), 2.0 * params["edgeWidth"], np.inf)
    hmax = np.where(edge & (layer == "tree"), hmax * 0.8, hmax)  # stunted in a crack
    yaw = rng.uniform(0, 2 * np.pi, n)
    tilt = np.array([table[s].tilt for s in sp]) * rng.random(n)
    tilt_dir = rng.uniform(0, 2 * np.pi, n)
    return {"species": sp, "hmax": hmax, "k": np.array([table[s].k for s in sp]),
            "c": np.array([table[s].c for s in sp]), "width": width, "wcap": wcap, "birth": birth,
            "variant": rng.integers(0, G.VARIANTS, n), "quat": _quats(yaw, tilt, tilt_dir)}


def _quats(yaw, tilt, tilt_dir) -> np.ndarray:
    """(n, 4) w, x, y, z in the prototypes' Z-up frame: a turn about Z, then a lean by
    ``tilt`` about a horizontal axis at ``tilt_dir``."""
    qz = np.stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2)], axis=1)
    ax = np.stack([np.cos(tilt_dir), np.sin(tilt_dir), np.zeros_like(yaw)], axis=1)
    qt = np.concatenate([np.cos(tilt / 2)[:, None], ax * np.sin(tilt / 2)[:, None]], axis=1)
    w1, v1 = qt[:, 0], qt[:, 1:]
    w2, v2 = qz[:, 0], qz[:, 1:]
    w = w1 * w2 - np.einsum("ij,ij->i", v1, v2)
    v = w1[:, None] * v2 + w2[:, None] * v1 + np.cross(v1, v2)
    return np.concatenate([w[:, None], v], axis=1)


def _clear(obs: S.Obstacles, pts, plants, layer, up, mpu, clearance_m) -> np.ndarray:
    """Which plants stand clear of every wall and fragment there at their birth: not inside
    one (the first surface straight up is not a back face), and no wall within the clearance
    around the stem (8 directions at 0.1 m and 0.5 m); a tree also keeps its crown clear."""
    n = len(pts)
    ok = np.ones(n, dtype=bool)
    if not n or not obs.count:
        return ok
    birth = plants["birth"]
    base = pts + up * (0.02 / mpu)
    hit, dist, tri = obs.first_hit(base, up, 1e5 / mpu, birth)
    back = np.zeros(n, dtype=bool)
    back[hit] = obs.normals[tri[hit]] @ up > 0  # leaving a solid: we were inside it
    ok &= ~back
    h_final = plants["hmax"] * 0.9
    ok &= ~(hit & (dist * mpu < np.minimum(h_final, 3.0)))  # something just above
    reach = {"meadow": 0.05, "shrub": clearance_m, "tree": clearance_m}[layer]
    a, b = S.horizontal_frame(up)
    dirs = [np.cos(2 * np.pi * k / 8) * a + np.sin(2 * np.pi * k / 8) * b for k in range(8)]
    # the 16 rays of each plant (8 directions at 2 heights) in one batch
    ways = np.repeat(np.array(dirs), n, axis=0)
    if reach > 0:
        side = np.concatenate([np.tile(pts + up * (h / mpu), (8, 1)) for h in (0.1, 0.5)])
        got, _, _ = obs.first_hit(side, np.tile(ways, (2, 1)), reach / mpu, np.tile(birth, 16))
        ok &= ~got.reshape(16, n).any(axis=0)
    if layer == "tree":
        crown = 0.3 * plants["width"] * h_final
        side = np.concatenate([np.tile(pts + up * (f * h_final / mpu)[:, None], (8, 1)) for f in (0.5, 0.85)])
        got = _hit_within(obs, side, np.tile(ways, (2, 1)), np.tile(crown / mpu, 16), np.tile(birth, 16))
        ok &= ~got.reshape(16, n).any(axis=0)
    return ok


def _hit_within(obs: S.Obstacles, origins, d, reach, years) -> np.ndarray:
    """Per-ray reach: (r,) whether a surface there at each ray's year is within ``reach`` (r,)."""
    got, dist, _ = obs.first_hit(origins, d, float(np.max(reach)) if len(reach) else 0.0, years)
    return got & (dist <= reach)


def _spaced(pts, birth, spacing) -> np.ndarray:
    """Trees at least ``spacing`` apart: the first born keeps its place."""
    from scipy.spatial import cKDTree

    order = np.argsort(birth, kind="stable")
    tree = cKDTree(pts)
    keep = np.zeros(len(pts), dtype=bool)
    taken = np.zeros(len(pts), dtype=bool)
    for i in order:
        if taken[i]:
            continue
        keep[i] = True
        taken[tree.query_ball_point(pts[i], spacing)] = True
    return keep


def _root_path(stage: Usd.Stage) -> str:
    prim = stage.GetDefaultPrim()
    if prim and prim.IsValid():
        return str(prim.GetPath())
    for child in stage.GetPseudoRoot().GetChildren():
        return str(child.GetPath())
    raise RuinkitError("the stage has no root prim to hold the vegetation")


def _quath(q_wxyz: np.ndarray, up_i: int) -> Vt.QuathArray:
    """Quaternions from the prototypes' Z-up frame to the stage's (Y up: (x, y, z) -> (x, z, -y))."""
    q = np.array(q_wxyz, dtype=np.float64)
    if up_i == 1:
        q = np.stack([q[:, 0], q[:, 1], q[:, 3], -q[:, 2]], axis=1)
    return Vt.QuathArray([Gf.Quath(float(w), Gf.Vec3h(float(x), float(y), float(z))) for w, x, y, z in q])


def _homes(stage: Usd.Stage, root: str, groups: list[dict]) -> dict:
    """home prim path -> (4, 4) world -> home space, for the site (``root``) and every building
    that holds plants; plants of a building that is an instance (it cannot hold prims of ours)
    move to the site (their ``home`` set to "")."""
    cache = UsdGeom.XformCache(Usd.TimeCode(0.0))
    out = {root: np.linalg.inv(np.array(cache.GetLocalToWorldTransform(stage.GetPrimAtPath(root))).reshape(4, 4))}
    for g in groups:
        for home in sorted(set(g["home"].tolist()) - {""}):
            prim = stage.GetPrimAtPath(home)
            if not prim or prim.IsInstance() or prim.IsInstanceProxy():
                g["home"] = np.where(g["home"] == home, "", g["home"])
            elif home not in out:
                out[home] = np.linalg.inv(np.array(cache.GetLocalToWorldTransform(prim)).reshape(4, 4))
    return out


#: per-instance entries of a vegetation group (axis 0), and the (years, n) ones (axis 1)
_PER_INSTANCE = ("points", "proto", "quat", "birth", "substrate", "color", "home")
_PER_YEAR = ("height", "width")


def _write_vegetation(layer, root: str, to_home: dict, up_i: int, mpu: float, groups: list[dict],
                      cracks: list, years, codes, site_group: str = "") -> None:
    """Sdf only (called inside the change block). Plants of a building's rubble and rooms
    under ``<Building>/RuinVegetation`` (with their own prototypes and a copy of the
    materials under ``<Building>/RuinMaterials``), the others under
    ``/<defaultPrim>/RuinVegetation`` (a block job's under ``.../RuinVegetation/<block>``:
    every block sows its own share of the site). to_home : home -> (4, 4) world -> home space."""
    homes = [root] + sorted(h for h in to_home if h != root)
    for home in homes:
        subs = []
        for g in groups:
            sel = g["home"] == ("" if home == root else home)
            if sel.any():
                sub = dict(g)
                sub.update({k: g[k][sel] for k in _PER_INSTANCE})
                sub.update({k: g[k][:, sel] for k in _PER_YEAR})
                subs.append(sub)
        if subs or (home == root and cracks):
            _write_home(layer, home, to_home[home], up_i, subs, codes, site_group if home == root else "")
    if cracks:
        where = f"{root}/RuinVegetation/{site_group}" if site_group else f"{root}/RuinVegetation"
        _write_cracks(layer, f"{where}/Cracks", cracks, to_home[root], mpu, years, codes)


def _write_home(layer, home: str, inv: np.ndarray, up_i: int, groups: list[dict], codes, group: str = "") -> None:
    """One RuinVegetation holder (cancelling ``inv``'s home transform), its materials and
    instancers (in the Scope ``group`` under the holder, when given)."""
    V = Sdf.ValueTypeNames
    holder = Sdf.CreatePrimInLayer(layer, f"{home}/RuinVegetation")
    holder.specifier = Sdf.SpecifierDef
    holder.typeName = "Xform"
    if not np.allclose(inv, np.eye(4)):  # cancel the home's transform: plants stand in world space
        op = Sdf.AttributeSpec(holder, "xformOp:transform", V.Matrix4d)
        op.default = Gf.Matrix4d(inv.tolist())
        Sdf.AttributeSpec(holder, "xformOpOrder", V.TokenArray, Sdf.VariabilityUniform).default = \
            Vt.TokenArray(["xformOp:transform"])
    mat_path = f"{home}/RuinMaterials/Trees_Vegetation"
    _vegetation_material(layer, f"{home}/RuinMaterials", mat_path)
    where = f"{home}/RuinVegetation"
    if group:
        where += "/" + group
        scope = Sdf.CreatePrimInLayer(layer, where)
        scope.specifier = Sdf.SpecifierDef
        scope.typeName = "Scope"
    for g in groups:
        path = f"{where}/{g['name']}"
        spec = Sdf.CreatePrimInLayer(layer, path)
        spec.specifier = Sdf.SpecifierDef
        spec.typeName = "PointInstancer"
        protos = [_prototype(layer, f"{path}/Prototypes/{name}", BUILDERS[name], up_i, mat_path)
                  for name in g["protos"]]
        scope = layer.GetPrimAtPath(f"{path}/Prototypes")
        scope.specifier = Sdf.SpecifierDef
        scope.typeName = "Scope"
        rel = Sdf.RelationshipSpec(spec, "prototypes", False)
        rel.targetPathList.explicitItems = [Sdf.Path(p) for p in protos]
        local = g["points"]  # world space (the holder cancels the home's transform)
        Sdf.AttributeSpec(spec, "positions", V.Point3fArray).default = Vt.Vec3fArray.FromNumpy(
            np.ascontiguousarray(local, dtype=np.float32))
        Sdf.AttributeSpec(spec, "protoIndices", V.IntArray).default = Vt.IntArray.FromNumpy(g["proto"])
        Sdf.AttributeSpec(spec, "orientations", V.QuathArray).default = _quath(g["quat"], up_i)
        sc = Sdf.AttributeSpec(spec, "scales", V.Float3Array)
        h, w = g["height"], g["width"]
        rows = [_row(h, w, i, up_i) for i in range(len(codes))]
        for i, tc in enumerate(codes):
            held = 0 < i < len(codes) - 1 and np.array_equal(rows[i], rows[i - 1]) \
                and np.array_equal(rows[i], rows[i + 1])
            if not held:  # a run of equal samples keeps its ends: USD holds the same values
                layer.SetTimeSample(sc.path, tc, Vt.Vec3fArray.FromNumpy(rows[i]))
        big = float(max(h.max(), w.max()))
        lo, hi = local.min(axis=0) - big, local.max(axis=0) + big
        Sdf.AttributeSpec(spec, "extent", V.Float3Array).default = Vt.Vec3fArray.FromNumpy(
            np.array([lo, hi], dtype=np.float32))
        # one colour per instance (vertex interpolation on a PointInstancer): the foliage of
        # each plant; the prototypes' foliage material reads displayColor, their bark and
        # flowers another primvar, so they keep their colour
        dc = Sdf.AttributeSpec(spec, "primvars:displayColor", V.Color3fArray)
        dc.default = Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(g["color"], dtype=np.float32))
        dc.SetInfo("interpolation", UsdGeom.Tokens.vertex)
        Sdf.AttributeSpec(spec, "ruin:vegetation:birthYear", V.FloatArray).default = Vt.FloatArray.FromNumpy(
            np.ascontiguousarray(g["birth"], dtype=np.float32))
        Sdf.AttributeSpec(spec, "ruin:vegetation:substrate", V.TokenArray).default = Vt.TokenArray(
            [S.SUBSTRATES[i] for i in g["substrate"]])


def _row(h, w, i, up_i):
    row = np.zeros((h.shape[1], 3), dtype=np.float32)
    row[:, 0] = w[i]
    row[:, 1 if up_i == 2 else 2] = w[i]
    row[:, up_i] = h[i]
    return row


CRACK_WIDTH_M = 0.025
CRACK_OPEN_YEARS = 20.0


def _write_cracks(layer, path, lines, inv, mpu, years, codes) -> None:
    """The cracks plants grow in, as dark linear curves lying on the asphalt; they open
    (widen from 0) over the first ``CRACK_OPEN_YEARS``."""
    V = Sdf.ValueTypeNames
    spec = Sdf.CreatePrimInLayer(layer, path)
    spec.specifier = Sdf.SpecifierDef
    spec.typeName = "BasisCurves"
    pts = np.concatenate(lines)
    Sdf.AttributeSpec(spec, "type", V.Token, Sdf.VariabilityUniform).default = "linear"
    Sdf.AttributeSpec(spec, "curveVertexCounts", V.IntArray).default = Vt.IntArray([len(l) for l in lines])
    Sdf.AttributeSpec(spec, "points", V.Point3fArray).default = Vt.Vec3fArray.FromNumpy(
        np.ascontiguousarray(pts, dtype=np.float32))
    wattr = Sdf.AttributeSpec(spec, "widths", V.FloatArray)
    wattr.SetInfo("interpolation", UsdGeom.Tokens.constant)
    full = CRACK_WIDTH_M / mpu
    open_year = min(CRACK_OPEN_YEARS, float(years[-1]))
    ext = Sdf.AttributeSpec(spec, "extent", V.Float3Array)
    lo, hi = pts.min(axis=0).astype(np.float32), pts.max(axis=0).astype(np.float32)
    for y, tc in ((0.0, codes[0]), (open_year, float(np.interp(open_year, years, codes)))):
        w = np.float32(full * min(1.0, y / max(open_year, 1e-9)))
        layer.SetTimeSample(wattr.path, tc, Vt.FloatArray([float(w)]))
        # the extent rule: right at every sample of the widths (points ± half the width)
        box = Vt.Vec3fArray.FromNumpy(np.array([lo - w / 2, hi + w / 2], dtype=np.float32))
        layer.SetTimeSample(ext.path, tc, box)
        if y == 0.0:  # read at the default time (static points): widths then have no value, i.e. 0
            ext.default = box
    dc = Sdf.AttributeSpec(spec, "primvars:displayColor", V.Color3fArray)
    dc.default = Vt.Vec3fArray([Gf.Vec3f(0.07, 0.07, 0.06)])
    dc.SetInfo("interpolation", UsdGeom.Tokens.constant)


_BUILT: dict = {}


def _built(builder, up_i: int):
    """A prototype's arrays (points, counts, indices, colours, fixed, corner normals) on the
    stage's up axis, built once per run of the interpreter (every building's holder writes the
    same prototypes)."""
    key = (builder, up_i)
    if key not in _BUILT:
        pts, counts, idx, cols, fixed, smooth = builder()
        normals = corner_normals(pts, counts, idx, smooth)
        if up_i == 1:  # built Z up: turn to Y up (x, y, z) -> (x, z, -y)
            pts = np.stack([pts[:, 0], pts[:, 2], -pts[:, 1]], axis=1)
            normals = np.stack([normals[:, 0], normals[:, 2], -normals[:, 1]], axis=1)
        _BUILT[key] = (pts, counts, idx, cols, fixed, normals)
    return _BUILT[key]


def _prototype(layer, path: str, builder, up_i: int, mat_path: str) -> str:
    """A prototype mesh bound to the foliage material (``displayColor``: the instancer's
    per-instance colour where a host applies it, else the prototype's own); its bark and
    flowers in a ``Fixed`` GeomSubset bound to the material that reads ``FIXED_COLOR``."""
    pts, counts, idx, cols, fixed, normals = _built(builder, up_i)
    # one unit tall and across: the instancer's scales carry the size in scene units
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
    nattr = Sdf.AttributeSpec(spec, "normals", V.Normal3fArray)
    nattr.default = Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(normals, dtype=np.float32))
    nattr.SetInfo("interpolation", UsdGeom.Tokens.faceVarying)
    Sdf.AttributeSpec(spec, "extent", V.Float3Array).default = Vt.Vec3fArray.FromNumpy(
        np.array([pts.min(axis=0), pts.max(axis=0)], dtype=np.float32))
    Sdf.AttributeSpec(spec, "subdivisionScheme", V.Token, Sdf.VariabilityUniform).default = "none"
    Sdf.AttributeSpec(spec, "doubleSided", V.Bool, Sdf.VariabilityUniform).default = True
    dc = Sdf.AttributeSpec(spec, "primvars:displayColor", V.Color3fArray)
    dc.default = Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(cols, dtype=np.float32))
    dc.SetInfo("interpolation", UsdGeom.Tokens.vertex)
    fc = Sdf.AttributeSpec(spec, "primvars:" + FIXED_COLOR, V.Color3fArray)
    fc.default = Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(cols, dtype=np.float32))
    fc.SetInfo("interpolation", UsdGeom.Tokens.vertex)
    rel = Sdf.RelationshipSpec(spec, "material:binding", False)
    rel.targetPathList.explicitItems = [Sdf.Path(mat_path)]
    if fixed.any():
        sub = Sdf.CreatePrimInLayer(layer, f"{path}/Fixed")
        sub.specifier = Sdf.SpecifierDef
        sub.typeName = "GeomSubset"
        sub.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=["MaterialBindingAPI"]))
        Sdf.AttributeSpec(sub, "elementType", V.Token, Sdf.VariabilityUniform).default = UsdGeom.Tokens.face
        Sdf.AttributeSpec(sub, "familyName", V.Token, Sdf.VariabilityUniform).default = UsdShade.Tokens.materialBind
        Sdf.AttributeSpec(sub, "indices", V.IntArray).default = Vt.IntArray.FromNumpy(
            np.nonzero(fixed)[0].astype(np.int32))
        srel = Sdf.RelationshipSpec(sub, "material:binding", False)
        srel.targetPathList.explicitItems = [Sdf.Path(mat_path + FIXED_SUFFIX)]
        Sdf.AttributeSpec(spec, "subsetFamily:materialBind:familyType", V.Token,
                          Sdf.VariabilityUniform).default = UsdGeom.Tokens.nonOverlapping
    return path
def _vegetation_material(layer, scope_path: str, path: str) -> None:
    """The foliage material (reads ``displayColor``) and its ``Fixed`` twin (reads
    ``FIXED_COLOR``) for bark and flowers."""
    scope = Sdf.CreatePrimInLayer(layer, scope_path)
    scope.specifier = Sdf.SpecifierDef
    scope.typeName = "Scope"
    _color_material(layer, path, "displayColor")
    _color_material(layer, path + FIXED_SUFFIX, FIXED_COLOR)


def _color_material(layer, path: str, primvar: str) -> None:
    """A UsdPreviewSurface material whose diffuse colour is the primvar ``primvar``."""
    V = Sdf.ValueTypeNames
    mat = Sdf.CreatePrimInLayer(layer, path)
    mat.specifier = Sdf.SpecifierDef
    mat.typeName = "Material"
    reader = Sdf.CreatePrimInLayer(layer, f"{path}/DisplayColor")
    reader.specifier = Sdf.SpecifierDef
    reader.typeName = "Shader"
    Sdf.AttributeSpec(reader, "info:id", V.Token, Sdf.VariabilityUniform).default = "UsdPrimvarReader_float3"
    Sdf.AttributeSpec(reader, "inputs:varname", V.String).default = primvar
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
