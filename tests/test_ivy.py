"""Ivy processor: growth invariants, standing geometry over time, output contract, bad input.

Scenes are small in-memory stages; invariants are checked against brute-force geometry
(numpy over every triangle), not against the Embree index the growth uses.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import ruinkit
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux
from ruinkit import params as P, standing
from ruinkit.errors import ParameterError, RuinkitError
from ruinkit.processor import Context
from ruinkit.progress import Progress
from ruinkit.scene import discover
from ruinkit.timeline import Timeline
from ruinkit_ivy import IvyProcessor, grow_stage
from ruinkit_ivy.geometry import Geometry
from ruinkit_ivy.growth import CLING_SIZES

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


# ----------------------------------------------------------------------------- scenes

def _box_points(lo, hi):
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    return [(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0),
            (x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)]


_BOX_FACES = [0, 3, 2, 1, 4, 5, 6, 7, 0, 1, 5, 4, 1, 2, 6, 5, 2, 3, 7, 6, 3, 0, 4, 7]


def _box(stage, path, lo, hi, up="Z"):
    pts = _box_points(lo, hi)
    if up == "Y":
        pts = [(x, z, -y) for x, y, z in pts]
    m = UsdGeom.Mesh.Define(stage, path)
    m.CreatePointsAttr(pts)
    m.CreateFaceVertexCountsAttr([4] * 6)
    m.CreateFaceVertexIndicesAttr(_BOX_FACES)
    return m


def _stage(up="Z", mpu=1.0):
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, up)
    UsdGeom.SetStageMetersPerUnit(stage, mpu)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/World").GetPrim())
    return stage


def wall_scene(up="Z", mpu=1.0, ground=True):
    """A 6 m x 3 m wall (0.3 m thick) on a ground slab, a building 'House'. In units of 1/mpu m."""
    s = 1.0 / mpu
    stage = _stage(up, mpu)
    if ground:
        _box(stage, "/World/Ground", (-10 * s, -10 * s, -0.1 * s), (10 * s, 10 * s, 0), up)
    UsdGeom.Xform.Define(stage, "/World/House")
    _box(stage, "/World/House/Wall", (0, 0, 0), (6 * s, 0.3 * s, 3 * s), up)
    return stage


def fragment_scene(break_years=(3.0, -1.0, 6.0, None)):
    """A wall fractured per the fracture contract: the source deactivated, four fragments
    side by side (1.5 m wide) under Wall_fragments, with breakYear values."""
    stage = _stage()
    _box(stage, "/World/Ground", (-10, -10, -0.1), (10, 10, 0))
    UsdGeom.Xform.Define(stage, "/World/House")
    src = _box(stage, "/World/House/Wall", (0, 0, 0), (6, 0.3, 3))
    src.GetPrim().SetActive(False)
    UsdGeom.Xform.Define(stage, "/World/House/Wall_fragments")
    for i, year in enumerate(break_years):
        path = f"/World/House/Wall_fragments/frag_{i:04d}"
        c = np.array([1.5 * i + 0.75, 0.15, 1.5])
        lo, hi = -np.array([0.75, 0.15, 1.5]), np.array([0.75, 0.15, 1.5])
        m = _box(stage, path, tuple(lo), tuple(hi))
        prim = m.GetPrim()
        prim.AddAppliedSchema("RuinFragmentAPI")
        op = m.AddTranslateOp(opSuffix="fracture")
        op.Set(Gf.Vec3d(*c))
        if year is not None:
            prim.CreateAttribute("ruin:fragment:breakYear", Sdf.ValueTypeNames.Float).Set(float(year))
    return stage


def run_ivy(stage, years=20.0, seed=0, **settings):
    """Run the processor on ``stage`` into a fresh layer (its own edit target, as the
    pipeline does). Returns (result dict, composed stage with the ivy layer)."""
    layer = Sdf.Layer.CreateAnonymous(".usda")
    root = Sdf.Layer.CreateAnonymous(".usda")
    root.subLayerPaths = [layer.identifier, stage.GetRootLayer().identifier]
    root.pseudoRoot.SetInfo("upAxis", UsdGeom.GetStageUpAxis(stage))
    root.pseudoRoot.SetInfo("metersPerUnit", UsdGeom.GetStageMetersPerUnit(stage))
    root.defaultPrim = stage.GetRootLayer().defaultPrim
    composed = Usd.Stage.Open(root)
    composed.SetEditTarget(Usd.EditTarget(layer))
    resolved = P.resolve({"ivy": IvyProcessor}, {"ivy": settings})["ivy"]
    timeline = Timeline(years=years, seconds=years / 5.0, fps=24.0)
    ctx = Context(IvyProcessor(), composed, layer, resolved, seed, timeline, discover(composed), Progress(None))
    result = grow_stage(ctx)
    result["layer"] = layer
    result["timeline"] = timeline
    return result, composed


def world_triangles(stage, year=None):
    """(t, 3, 3) triangles of the composed stage's meshes, fragments at rest, those standing
    at ``year`` (None: all), computed independently of the plugin (no Embree)."""
    out = []
    cache = UsdGeom.XformCache(Usd.TimeCode(0))  # year 0: every fragment at rest
    it = iter(stage.Traverse())
    for prim in it:
        if prim.IsA(UsdGeom.PointInstancer):  # its prototypes stand where it places them, not here
            it.PruneChildren()
            continue
        if not prim.IsA(UsdGeom.Mesh) or "/Ivy/" in str(prim.GetPath()):
            continue
        by = prim.GetAttribute("ruin:fragment:breakYear")
        if year is not None and by and by.HasAuthoredValue() and 0 <= by.Get() <= year:
            continue
        mesh = UsdGeom.Mesh(prim)
        m = np.array(cache.GetLocalToWorldTransform(prim)).reshape(4, 4)
        pts = np.array(mesh.GetPointsAttr().Get(), float) @ m[:3, :3] + m[3, :3]
        counts = np.array(mesh.GetFaceVertexCountsAttr().Get())
        idx = np.array(mesh.GetFaceVertexIndicesAttr().Get())
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        for k in range(1, counts.max() - 1):
            f = counts > k + 1
            out.append(pts[np.stack([idx[starts[f]], idx[starts[f] + k], idx[starts[f] + k + 1]], axis=1)])
    return np.concatenate(out)


def segments_crossing(a, b, tris):
    """(s,) bool: segment a->b crosses a triangle (brute force Moller-Trumbore over every
    segment-triangle pair, strictly inside the segment)."""
    hit = np.zeros(len(a), bool)
    if not len(a):
        return hit
    seg_lo, seg_hi = np.minimum(a, b), np.maximum(a, b)
    for lo in range(0, len(tris), 32):
        tri = tris[lo: lo + 32]
        near = np.nonzero(((seg_hi >= tri.min(axis=(0, 1))) & (seg_lo <= tri.max(axis=(0, 1)))).all(axis=1))[0]
        if not len(near):
            continue
        hit[near] |= _crossing_pairs(a[near], b[near], tri)
    return hit


def _crossing_pairs(a, b, tri):
    d = (b - a)[:, None, :]
    v0, e1, e2 = tri[None, :, 0], (tri[:, 1] - tri[:, 0])[None], (tri[:, 2] - tri[:, 0])[None]
    p = np.cross(d, e2)
    det = np.einsum("ijk,ijk->ij", p, np.broadcast_to(e1, p.shape))
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    t_vec = a[:, None, :] - v0
    u = np.einsum("ijk,ijk->ij", t_vec, p) * inv
    q = np.cross(t_vec, np.broadcast_to(e1, t_vec.shape))
    v = np.einsum("ijk,ijk->ij", q, np.broadcast_to(d, q.shape)) * inv
    t = np.einsum("ijk,ijk->ij", q, np.broadcast_to(e2, q.shape)) * inv
    return (ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-6) & (t < 1 - 1e-6)).any(axis=1)


def point_triangle_distance(points, tris):
    """(n,) exact distance from each point to the nearest triangle (brute force)."""
    import trimesh

    best = np.full(len(points), np.inf)
    for tri in tris:
        cp = trimesh.triangles.closest_point(np.repeat(tri[None], len(points), axis=0), points)
        best = np.minimum(best, np.linalg.norm(cp - points, axis=1))
    return best


def segments(g):
    """Consecutive nodes of each branch: (start index, end index) arrays."""
    same = g.branch[1:] == g.branch[:-1]
    i = np.nonzero(same)[0]
    return i, i + 1


# ----------------------------------------------------------------------------- invariants

@pytest.fixture(scope="module")
def wall_run():
    return run_ivy(wall_scene(), years=20.0, rootsPerBuilding=2)


def test_grows_on_a_plain_wall(wall_run):
    res, stage = wall_run
    g = res["growth"]
    assert res["plants"] == 2 and g.count > 2000
    assert g.pos[:, 2].max() > 1.5  # it climbs
    assert g.cling.mean() > 0.6


def test_no_segment_crosses_standing_geometry(wall_run):
    res, stage = wall_run
    g = res["growth"]
    a, b = segments(g)
    tris = world_triangles(stage)
    assert not segments_crossing(g.pos[a], g.pos[b], tris).any()


def test_clinging_nodes_lie_near_a_surface(wall_run):
    res, stage = wall_run
    g = res["growth"]
    tris = world_triangles(stage)
    sel = np.nonzero(g.cling)[0][::7]
    d = point_triangle_distance(g.pos[sel], tris)
    params = IvyProcessor.param
    assert d.max() <= params("maxAdhesionDistance").default + 1e-6
    assert d.max() <= CLING_SIZES * params("size").default + 1e-6


def test_no_node_floats_beyond_the_limits(wall_run):
    res, stage = wall_run
    g = res["growth"]
    size, max_float = IvyProcessor.param("size").default, IvyProcessor.param("maxFloatLength").default
    step = size * (1.0 + IvyProcessor.param("gravityWeight").default) + 1e-9
    assert g.floating.max() <= max_float + step
    tris = world_triangles(stage)
    sel = np.nonzero(~g.cling)[0]
    if len(sel):
        d = point_triangle_distance(g.pos[sel], tris)
        assert d.max() <= CLING_SIZES * size + max_float + step


def test_length_never_decreases_while_support_stands(wall_run):
    res, stage = wall_run
    curves = [UsdGeom.BasisCurves(p) for p in stage.Traverse() if p.IsA(UsdGeom.BasisCurves)]
    assert curves
    times = res["layer"].ListTimeSamplesForPath(curves[0].GetPointsAttr().GetPath())
    assert len(times) >= 3
    tl = res["timeline"]
    for c in curves:
        counts = np.array(c.GetCurveVertexCountsAttr().Get())
        last, last_w = -1.0, None
        for t in np.linspace(0, tl.end, 41):
            pts = np.array(c.GetPointsAttr().Get(t))
            w = np.array(c.GetWidthsAttr().Get(t))
            assert len(pts) == counts.sum() == len(w)
            seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
            starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
            seg[starts[1:] - 1] = 0.0  # between curves
            length = seg.sum()
            assert length >= last - 1e-4
            if last_w is not None:
                assert (w >= last_w - 1e-6).all()  # nothing withers on a wall that stands
            last, last_w = length, w
        assert last > 1.0


def test_leaves_grow_with_leaf_density():
    counts = {}
    for density in (0.5, 2.0):
        res, _ = run_ivy(wall_scene(), years=10.0, rootsPerBuilding=1, leafDensity=density)
        counts[density] = (res["leaves"], res["nodes"])
    ratio = (counts[2.0][0] / counts[2.0][1]) / (counts[0.5][0] / counts[0.5][1])
    assert 3.0 < ratio < 5.0
    res, stage = run_ivy(wall_scene(), years=10.0, rootsPerBuilding=1, leafDensity=0.0)
    assert res["leaves"] == 0
    assert not [p for p in stage.Traverse() if p.IsA(UsdGeom.PointInstancer)]  # never an empty instancer


def test_same_seed_same_bytes(tmp_path):
    import sys

    sys.path.insert(0, str(REPO / "tests"))
    from conftest import write_small_town

    scene = write_small_town(tmp_path / "scene.usda", buildings=1)
    outs = []
    for i, seed in enumerate((3, 3, 4)):
        out = tmp_path / f"run{i}" / "out.usda"
        ruinkit.apply(scene, out, processors={"ivy": IvyProcessor}, seed=seed,
                      settings={"ivy": {"rootsPerBuilding": 2}}, timeline=Timeline(years=10.0, seconds=2.0))
        outs.append((out.parent / "out_layers" / "ivy.usdc").read_bytes())
    assert outs[0] == outs[1]
    assert outs[0] != outs[2]


# ----------------------------------------------------------------------------- standing geometry over time

@pytest.fixture(scope="module")
def fragment_run():
    stage = fragment_scene()
    res, composed = run_ivy(stage, years=12.0, rootsPerBuilding=6, epochYears=0.5, witherYears=1.0)
    return res, composed


def test_fragment_scene_segments_avoid_what_stands_at_their_birth(fragment_run):
    res, stage = fragment_run
    g = res["growth"]
    a, b = segments(g)
    born = g.birth[b]
    for year in (0.0, 3.0, 6.0):
        upto = np.inf if year == 6.0 else (3.0 if year == 0.0 else 6.0)
        sel = (born >= year) & (born < upto)
        tris = world_triangles(stage, year=year if year > 0 else None)
        assert not segments_crossing(g.pos[a[sel]], g.pos[b[sel]], tris).any()


def test_ivy_on_a_falling_fragment_withers(fragment_run):
    res, stage = fragment_run
    g = res["growth"]
    supports = res["supports"]
    frag0 = supports.index("/World/House/Wall_fragments/frag_0000")
    on0 = g.support == frag0
    assert on0.any()
    # nothing clings to it after it fell (3.0, an epoch boundary), but for the step under way
    dt = IvyProcessor.param("size").default / IvyProcessor.param("growthSpeed").default
    assert (g.birth[on0] <= 3.0 + dt + 1e-9).all()
    assert (g.doom[on0] <= 3.0).all()
    # nodes on fragments that never fall are not doomed by them
    frag1 = supports.index("/World/House/Wall_fragments/frag_0001")
    assert np.isinf(g.doom[(g.support == frag1) & (g.birth < 3.0) & np.isinf(g.doom)]).all()
    # the authored stems: withered nodes have width 0 a witherYears after the fall
    tl = res["timeline"]
    doomed_width, living_width = 0.0, 0.0
    for c in (UsdGeom.BasisCurves(p) for p in stage.Traverse() if p.IsA(UsdGeom.BasisCurves)):
        w = np.array(c.GetWidthsAttr().Get(tl.timecode(tl.years)))
        doomed_width += w[w == 0].size
        living_width += (w > 0).sum()
    assert doomed_width > 0 and living_width > 0


def test_ivy_reaches_where_a_fragment_stood(fragment_run):
    res, _ = fragment_run
    g = res["growth"]
    inside = (g.pos[:, 0] > 0.0) & (g.pos[:, 0] < 1.5) & (g.pos[:, 1] > 0.0) & (g.pos[:, 1] < 0.3) \
        & (g.pos[:, 2] > 0.0) & (g.pos[:, 2] < 3.0)
    assert not (inside & (g.birth < 3.0)).any()  # solid before it fell
    assert (inside & (g.birth > 3.0)).any()  # grown into the hole afterwards


def tall_wall_scene():
    """A 12 m tall, 8 m wide, 0.3 m thick wall in four fragments (two columns of two); the
    lower left one breaks in year 15, the rest stand."""
    stage = _stage()
    _box(stage, "/World/Ground", (-10, -10, -0.1), (18, 10, 0))
    UsdGeom.Xform.Define(stage, "/World/House")
    UsdGeom.Xform.Define(stage, "/World/House/Wall_fragments")
    for i, (col, row, year) in enumerate(((0, 0, 15.0), (1, 0, -1.0), (0, 1, -1.0), (1, 1, -1.0))):
        m = _box(stage, f"/World/House/Wall_fragments/frag_{i:04d}", (-2.0, -0.15, -3.0), (2.0, 0.15, 3.0))
        m.GetPrim().AddAppliedSchema("RuinFragmentAPI")
        m.AddTranslateOp(opSuffix="fracture").Set(Gf.Vec3d(2.0 + 4.0 * col, 0.15, 3.0 + 6.0 * row))
        m.GetPrim().CreateAttribute("ruin:fragment:breakYear", Sdf.ValueTypeNames.Float).Set(year)
    return stage


@pytest.fixture(scope="module")
def tall_run():
    return run_ivy(tall_wall_scene(), years=50.0, rootsPerBuilding=4)


def test_ivy_climbs_most_of_a_tall_wall_in_fifty_years(tall_run):
    from ruinkit_ivy.measure import reach_by_building

    res, stage = tall_run
    reach = reach_by_building(stage, res["timeline"].end, np.array([0.0, 0.0, 1.0]))
    house = reach["/World/House"]
    assert house["plants"] == 4 and house["wall"] == pytest.approx(12.0)
    assert house["ratio"] >= 0.6, house
    early = reach_by_building(stage, res["timeline"].timecode(10.0), np.array([0.0, 0.0, 1.0]))
    assert early["/World/House"]["reach"] < house["reach"]  # over decades, not at once


def test_living_ivy_keeps_growing_after_part_of_its_wall_falls(tall_run):
    from ruinkit_ivy.leaves import DEAD_WIDTH, PROTOTYPES
    from ruinkit_ivy.measure import living_length

    res, stage = tall_run
    tl = res["timeline"]
    lengths = np.array([living_length(stage, tl.timecode(y)) for y in range(0, 51, 5)])
    assert lengths[-1] >= 0.9 * lengths.max(), lengths
    g = res["growth"]
    frag0 = res["supports"].index("/World/House/Wall_fragments/frag_0000")
    assert ((g.support == frag0) & (g.birth < 15.0)).any()  # ivy grew on the part that fell
    # stems cut off by the fall die back where they are: thin, dry-brown, still there at year 50
    end = tl.timecode(tl.years)
    dead_kept, dry_leaves = 0, 0
    for plant in stage.GetPrimAtPath("/World/House/RuinIvy").GetChildren():
        stems = UsdGeom.BasisCurves(plant.GetChild("Stems"))
        die = np.asarray(UsdGeom.PrimvarsAPI(stems).GetPrimvar("ruin:ivy:diebackYear").Get())
        w = np.asarray(stems.GetWidthsAttr().Get(end))
        colour = np.asarray(UsdGeom.PrimvarsAPI(stems).GetPrimvar("displayColor").Get(end))
        cut = (die >= 15.0) & (w > 0)
        dead_kept += cut.sum()
        if cut.any():
            assert (w[cut] <= DEAD_WIDTH * 0.012 + 1e-6).all()  # thinned to DEAD_WIDTH of a full stem
            assert np.abs(colour[cut] - np.array([0.46, 0.39, 0.31])).max() < 1e-3  # dry grey-brown
            assert (np.abs(colour[die < 0] - np.array([0.46, 0.39, 0.31])).max(axis=1) > 0.05).all()
        leaves = UsdGeom.PointInstancer(plant.GetChild("Leaves"))
        if leaves:
            ids = np.asarray(leaves.GetProtoIndicesAttr().Get(end))
            sc = np.asarray(leaves.GetScalesAttr().Get(end))[:, 0]
            dry_leaves += ((ids >= PROTOTYPES) & (sc > 0)).sum()
    assert dead_kept > 20 and dry_leaves > 5


# ----------------------------------------------------------------------------- output contract

def test_output_contract(wall_run, assert_valid_usd):
    res, stage = wall_run
    # the ivy of a building lives under it, with its materials (encapsulation): nothing of
    # it at the site level, and no relationship of it leaves the building
    assert not stage.GetPrimAtPath("/World/Ivy")
    ivy = stage.GetPrimAtPath("/World/House/RuinIvy")
    assert ivy and ivy.IsA(UsdGeom.Xform)
    for prim in Usd.PrimRange(ivy):
        for rel in prim.GetRelationships():
            for target in rel.GetTargets():
                assert str(target).startswith("/World/House/"), (prim.GetPath(), target)
    plants = ivy.GetChildren()
    assert len(plants) == 2
    for plant in plants:
        assert "RuinIvyAPI" in plant.GetAppliedSchemas()
        assert plant.GetAttribute("ruin:ivy:size").Get() == pytest.approx(0.04)
        stems = UsdGeom.BasisCurves(plant.GetChild("Stems"))
        assert stems.GetTypeAttr().Get() == "linear"
        assert stems.GetWidthsInterpolation() == UsdGeom.Tokens.vertex
        assert not stems.GetCurveVertexCountsAttr().ValueMightBeTimeVarying()
        n = sum(stems.GetCurveVertexCountsAttr().Get())
        assert np.all(np.array(stems.GetWidthsAttr().Get(0)) == 0)
        growth = UsdGeom.PrimvarsAPI(stems).GetPrimvar("growth")
        gv = np.array(growth.Get())
        assert growth.GetInterpolation() == UsdGeom.Tokens.vertex and len(gv) == n
        assert gv.min() == 0 and gv.max() == pytest.approx(1.0)
        times = stems.GetPointsAttr().GetTimeSamples()
        assert 3 <= len(times) <= 20  # a modest number of samples, not one per node
        for t in times:
            assert len(stems.GetPointsAttr().Get(t)) == n
        assert stems.GetPrim().GetRelationship("material:binding").GetTargets() == \
            [Sdf.Path("/World/House/RuinMaterials/IvyStem")]
        leaves = UsdGeom.PointInstancer(plant.GetChild("Leaves"))
        ids = leaves.GetProtoIndicesAttr().Get()
        assert len(ids) > 0
        scales = leaves.GetScalesAttr()
        assert np.all(np.array(scales.Get(0)) == 0)
        for t in scales.GetTimeSamples():
            assert len(scales.Get(t)) == len(ids)
        assert np.array(scales.Get(res["timeline"].end)).max() > 0
        assert len(leaves.GetOrientationsAttr().Get()) == len(ids)
        # three green leaf shapes, then the same three dry (a dying stem's leaves switch to them)
        assert [t.name for t in leaves.GetPrototypesRel().GetTargets()] == [f"Leaf_{i}" for i in range(6)]
        # the extent rule (NVIDIA ExtentsChecker): right at every sample of points and widths
        ext = stems.GetExtentAttr()
        sample_times = sorted(set(times) | set(stems.GetWidthsAttr().GetTimeSamples()))
        for t in sample_times or [Usd.TimeCode.Default()]:
            want = UsdGeom.Curves.ComputeExtent(stems.GetPointsAttr().Get(t), stems.GetWidthsAttr().Get(t))
            np.testing.assert_allclose(np.array(ext.Get(t)), np.array(want), atol=1e-6)
        die = UsdGeom.PrimvarsAPI(stems).GetPrimvar("ruin:ivy:diebackYear")
        assert die.GetInterpolation() == UsdGeom.Tokens.vertex and len(die.Get()) == n
    for name in ("IvyStem", "IvyLeaf"):
        assert stage.GetPrimAtPath(f"/World/House/RuinMaterials/{name}").IsA(UsdShade_Material())
    # in-memory layers are "unresolvable" to this validator; everything else must pass
    assert_valid_usd(stage, allow=("usdUtilsValidators:MissingReferenceValidator",))


def UsdShade_Material():
    from pxr import UsdShade

    return UsdShade.Material


def test_y_up_centimetres():
    stage = wall_scene(up="Y", mpu=0.01)
    res, _ = run_ivy(stage, years=6.0, rootsPerBuilding=1)
    g = res["growth"]
    assert g.count > 100
    # a step is 4 cm = 4 units; the ivy climbs +Y
    a, b = segments(g)
    step = np.linalg.norm(g.pos[b] - g.pos[a], axis=1)
    assert 2.0 < np.median(step) < 5.0
    assert g.pos[:, 1].max() > 50.0


def test_bends_towards_a_distant_light():
    means = []
    for angle in (-60.0, 60.0):
        stage = wall_scene()
        light = UsdLux.DistantLight.Define(stage, "/World/Sun")
        # the light shines along its -Z; rotating about Y tilts where it comes from along X
        light.AddRotateYOp().Set(angle)
        _user_root(stage, "Middle", (3.0, -0.02, 0.02))
        res, _ = run_ivy(stage, years=8.0, autoRoots=False, lightBias=1.5)
        g = res["growth"]
        means.append(np.mean(g.pos[:, 0] - g.pos[0, 0]))
        assert res["light"] == "/World/Sun"
    assert means[0] < -0.4 and means[1] > 0.4


def test_automatic_roots_sit_at_the_foot_of_outer_walls():
    stage = _stage()
    _box(stage, "/World/Ground", (-10, -10, -0.1), (10, 10, 0))
    UsdGeom.Xform.Define(stage, "/World/House")
    _box(stage, "/World/House/Wall_S", (0, 0, 0), (5, 0.3, 3))
    _box(stage, "/World/House/Wall_N", (0, 4.7, 0), (5, 5, 3))
    _box(stage, "/World/House/Wall_W", (0, 0.3, 0), (0.3, 4.7, 3))
    _box(stage, "/World/House/Wall_E", (4.7, 0.3, 0), (5, 4.7, 3))
    _box(stage, "/World/House/Roof", (0, 0, 3), (5, 5, 3.3))
    res, _ = run_ivy(stage, years=1.0, rootsPerBuilding=6)
    g = res["growth"]
    roots = g.pos[g.k == 0][g.branch_local[g.branch[g.k == 0]] == 0]
    assert len(roots) == 6
    assert np.all(np.abs(roots[:, 2] - 0.02) < 0.02)
    outside = (roots[:, 0] < 0) | (roots[:, 0] > 5) | (roots[:, 1] < 0) | (roots[:, 1] > 5)
    assert outside.all()  # never in the room
    # spread: not all on one facade
    sides = {(int(r[0] < 0), int(r[0] > 5), int(r[1] < 0), int(r[1] > 5)) for r in roots}
    assert len(sides) >= 3


def test_user_root_with_its_own_parameters():
    stage = wall_scene()
    root = UsdGeom.Xform.Define(stage, "/World/MyIvy")
    root.AddTranslateOp().Set(Gf.Vec3d(3.0, -0.03, 0.05))
    prim = root.GetPrim()
    prim.AddAppliedSchema("RuinIvyAPI")
    prim.CreateAttribute("ruin:ivy:maxLength", Sdf.ValueTypeNames.Float).Set(1.0)
    res, stage2 = run_ivy(stage, years=10.0, autoRoots=False)
    g = res["growth"]
    assert res["plants"] == 1
    assert g.path.max() <= 1.0 + 0.05
    plant = stage2.GetPrimAtPath("/World/Ivy/MyIvy")
    assert plant and plant.GetAttribute("ruin:ivy:maxLength").Get() == pytest.approx(1.0)


# ----------------------------------------------------------------------------- bad input

def _user_root(stage, name, pos):
    x = UsdGeom.Xform.Define(stage, f"/World/{name}")
    x.AddTranslateOp().Set(Gf.Vec3d(*pos))
    x.GetPrim().AddAppliedSchema("RuinIvyAPI")


def test_root_inside_a_wall_is_reported_and_skipped():
    stage = wall_scene()
    _user_root(stage, "Buried", (3.0, 0.15, 1.0))
    res, st = run_ivy(stage, years=5.0, autoRoots=False)
    assert res["plants"] == 0
    assert any("inside a closed solid" in n and "Buried" in n for n in res["notes"])
    assert not st.GetPrimAtPath("/World/Ivy")


def test_floating_root_droops_and_dies():
    stage = wall_scene()
    _user_root(stage, "Balloon", (3.0, -5.0, 6.0))
    res, _ = run_ivy(stage, years=10.0, autoRoots=False)
    g = res["growth"]
    assert any("Balloon" in n and "floats" in n for n in res["notes"])
    max_float = IvyProcessor.param("maxFloatLength").default
    assert g.path.max() <= max_float + 0.1
    tip = g.pos[g.k == g.k.max()][0]
    assert tip[2] < g.pos[:, 2].max()  # gravity took it


def test_scene_without_walls_writes_no_ivy():
    stage = _stage()
    _box(stage, "/World/Ground", (-10, -10, -0.1), (10, 10, 0))
    res, st = run_ivy(stage, years=5.0)
    assert res["plants"] == 0 and res["nodes"] == 0
    assert any("no roots" in n for n in res["notes"])
    assert not st.GetPrimAtPath("/World/Ivy")


def test_zero_and_negative_weights():
    with pytest.raises(ParameterError, match="no direction"):
        run_ivy(wall_scene(), years=2.0, primaryWeight=0, randomWeight=0, adhesionWeight=0)
    with pytest.raises(ParameterError, match="randomWeight"):
        run_ivy(wall_scene(), years=2.0, randomWeight=-1)
    stage = wall_scene()
    stage.GetPrimAtPath("/World/House").CreateAttribute("ruin:ivy:gravityWeight", Sdf.ValueTypeNames.Float).Set(-2.0)
    with pytest.raises(ParameterError, match="/World/House.ruin:ivy:gravityWeight"):
        run_ivy(stage, years=2.0)
    # zero gravity and zero random are fine
    res, _ = run_ivy(wall_scene(), years=3.0, rootsPerBuilding=1, gravityWeight=0, randomWeight=0)
    assert res["nodes"] > 10


def test_absurd_lengths_are_capped_not_hung():
    res, _ = run_ivy(wall_scene(), years=10.0, rootsPerBuilding=1, maxLength=1e9, maxNodes=500)
    assert res["nodes"] <= 500
    assert any("maxNodes" in n for n in res["notes"])
    with pytest.raises(ParameterError, match="growth steps"):
        run_ivy(wall_scene(), years=50.0, rootsPerBuilding=1, size=1e-4, growthSpeed=100.0)


def test_no_default_prim_roots():
    stage = Usd.Stage.CreateInMemory()
    with pytest.raises(RuinkitError, match="no root prim"):
        run_ivy(stage, years=1.0)


# ----------------------------------------------------------------------------- bench data and the town

@pytest.mark.skipif(not (SHARED / "bench" / "buildings" / "a_house_1floor.obj").exists(),
                    reason="shared bench data not found")
def test_bench_house_from_obj():
    import sys

    sys.path.insert(0, str(REPO / "benchmarks"))
    from bench_ivy import house_stage

    stage = house_stage(SHARED / "bench" / "buildings" / "a_house_1floor.obj", root=(2.8, -0.02, 0.02))
    res, composed = run_ivy(stage, years=10.0, autoRoots=False)
    g = res["growth"]
    assert res["plants"] == 1 and g.count > 300
    a, b = segments(g)
    assert not segments_crossing(g.pos[a], g.pos[b], world_triangles(composed)).any()


@pytest.mark.slow
@pytest.mark.skipif(not (REPO / "samples" / "town" / "town.usda").exists(), reason="no sample town")
def test_town_end_to_end(tmp_path):
    out = tmp_path / "town.ruin.usda"
    ruinkit.apply(REPO / "samples" / "town" / "town.usda", out, processors={"ivy": IvyProcessor},
                  settings={"ivy": {"rootsPerBuilding": 2}})
    stage = Usd.Stage.Open(str(out))
    plants = [p for prim in stage.Traverse() if prim.GetName() == "RuinIvy" for p in prim.GetChildren()]
    assert len(plants) >= 10
    heights, lengths = [], []
    for t in (0.0, 48.0, 120.0, 240.0):
        top, total = 0.0, 0.0
        for p in plants:
            c = UsdGeom.BasisCurves(p.GetChild("Stems"))
            pts = np.array(c.GetPointsAttr().Get(t))
            w = np.array(c.GetWidthsAttr().Get(t))
            top = max(top, float(pts[w > 0, 2].max()) if (w > 0).any() else 0.0)
            total += float((w > 0).sum())
        heights.append(top)
        lengths.append(total)
    assert lengths == sorted(lengths) and lengths[-1] > lengths[1] > 0
    assert heights == sorted(heights) and heights[-1] > max(2.0, heights[1])  # it climbs over the years


def test_leaf_orientation_quaternions_match_scipy():
    from scipy.spatial.transform import Rotation

    from ruinkit_ivy.leaves import matrix_to_quat

    r = Rotation.random(500, random_state=3)
    q = matrix_to_quat(r.as_matrix())
    assert np.allclose(np.abs(np.einsum("ij,ij->i", q, r.as_quat())), 1.0)


def test_point_instancer_prototypes_are_not_obstacles():
    stage = wall_scene()
    inst = UsdGeom.PointInstancer.Define(stage, "/World/Grass")
    _box(stage, "/World/Grass/Prototypes/Blade", (0, -1, 0), (6, -0.5, 3))
    inst.CreatePrototypesRel().SetTargets([Sdf.Path("/World/Grass/Prototypes/Blade")])
    geo = Geometry.from_standing(standing.read(stage))
    assert "/World/Grass/Prototypes/Blade" not in geo.supports
    assert "/World/House/Wall" in geo.supports


def test_standing_index_matches_a_bvh_of_what_stands():
    from ruinkit_ivy.geometry import EmbreeIndex, StandingIndex

    geo = Geometry.from_standing(standing.read(fragment_scene()))
    index = StandingIndex(geo)
    rng = np.random.default_rng(0)
    origins = rng.uniform([-1, -2, 0], [7, 2, 3.5], (4000, 3))
    dirs = rng.normal(size=(4000, 3))
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    for year in (0.0, 4.0, 7.0):
        t, _, tri = index.at(year).cast(origins, dirs, np.full(4000, 20.0))
        t_ref, _, tri_ref = EmbreeIndex(geo, geo.standing_mask(year)).cast(origins, dirs, np.full(4000, 20.0))
        assert np.allclose(t, t_ref)  # (the triangle may differ where two touch: ties)
        assert (tri == tri_ref).mean() > 0.98
        assert np.all(geo.break_year[geo.tri_support[tri[tri >= 0]]] > year)


@pytest.mark.slow
def test_with_real_fracture_and_collapse(tmp_path):
    """The installed fracture and collapse processors, then ivy: at every time sample no
    stem segment crosses what stands then (fragments at rest), and ivy on falling
    fragments withers."""
    import sys

    from ruinkit import registry

    sys.path.insert(0, str(REPO / "tests"))
    from conftest import write_small_town

    procs = registry.available()
    if not {"fracture", "collapse"} <= set(procs):
        pytest.skip("fracture or collapse not installed")
    scene = write_small_town(tmp_path / "scene.usda", buildings=1)
    out = tmp_path / "out.usda"
    ruinkit.apply(scene, out, processors={k: procs[k] for k in ("fracture", "collapse", "ivy")},
                  timeline=Timeline(years=30.0, seconds=6.0), settings={"ivy": {"maxBranches": 12}})
    stage = Usd.Stage.Open(str(out))
    tl = Timeline.from_stage(stage)
    curves = [UsdGeom.BasisCurves(p) for p in stage.Traverse() if p.IsA(UsdGeom.BasisCurves)]
    assert curves
    breaks = [p.GetAttribute("ruin:fragment:breakYear").Get() for p in stage.Traverse()
              if p.GetAttribute("ruin:fragment:breakYear").HasAuthoredValue()]
    assert breaks
    # at the authored samples (between them USD interpolates the growing tips linearly)
    fallen_before = None
    for t in curves[0].GetPointsAttr().GetTimeSamples():
        year = tl.year(t)
        fallen = sum(1 for b in breaks if 0 <= b <= year)
        if fallen != fallen_before:
            tris = world_triangles(stage, year=year)
            fallen_before = fallen
        seg_a, seg_b = [], []
        for c in curves:
            pts = np.array(c.GetPointsAttr().Get(t), float)
            counts = np.array(c.GetCurveVertexCountsAttr().Get())
            keep = np.ones(len(pts) - 1, bool)
            keep[np.cumsum(counts)[:-1] - 1] = False  # no segment between two curves
            a, b = pts[:-1][keep], pts[1:][keep]
            moving = np.linalg.norm(b - a, axis=1) > 1e-9
            seg_a.append(a[moving])
            seg_b.append(b[moving])
        assert not segments_crossing(np.concatenate(seg_a), np.concatenate(seg_b), tris).any(), f"year {year}"


def test_the_brute_force_checks_themselves():
    tris = world_triangles(wall_scene(ground=False))
    a = np.array([[3.0, -0.5, 1.0], [3.0, -0.5, 1.0], [-1.0, -0.5, 1.0]])
    b = np.array([[3.0, 0.1, 1.0], [3.0, -0.1, 1.0], [-1.0, 1.0, 1.0]])
    assert segments_crossing(a, b, tris).tolist() == [True, False, False]
    d = point_triangle_distance(np.array([[3.0, -0.5, 1.0], [7.0, 0.15, 1.0]]), tris)
    assert np.allclose(d, [0.5, 1.0])
