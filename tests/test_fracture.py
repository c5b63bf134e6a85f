"""Fracture processor: geometry invariants, output contract and hostile input, on small real stages."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

import ruinkit  # noqa: F401  (registers the schema)
import ruinkit.arrays
from pxr import Sdf, Usd, UsdGeom, UsdShade, Vt

from ruinkit import apply
from ruinkit.errors import ParameterError, RuinkitError
from ruinkit_fracture import FractureProcessor
from ruinkit_fracture.core import PartTask, fracture_part

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_buildings import load_obj  # noqa: E402

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
PROCS = {"fracture": FractureProcessor}

BOX_FACES = [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [2, 3, 7, 6], [1, 2, 6, 5], [0, 4, 7, 3]]


def box_points(lo, hi):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return np.array([[lo[0], lo[1], lo[2]], [hi[0], lo[1], lo[2]], [hi[0], hi[1], lo[2]], [lo[0], hi[1], lo[2]],
                     [lo[0], lo[1], hi[2]], [hi[0], lo[1], hi[2]], [hi[0], hi[1], hi[2]], [lo[0], hi[1], hi[2]]])


def add_mesh(stage, path, points, faces, **attrs):
    m = UsdGeom.Mesh.Define(stage, path)
    m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(points, np.float32)))
    m.CreateFaceVertexCountsAttr(Vt.IntArray([len(f) for f in faces]))
    m.CreateFaceVertexIndicesAttr(Vt.IntArray([int(i) for f in faces for i in f]))
    for k, v in attrs.items():
        m.GetPrim().CreateAttribute(k, v[0]).Set(v[1])
    return m


def new_stage(tmp_path, up="Z", mpu=1.0):
    stage = Usd.Stage.CreateNew(str(tmp_path / "scene.usda"))
    UsdGeom.SetStageUpAxis(stage, up)
    UsdGeom.SetStageMetersPerUnit(stage, mpu)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    UsdGeom.Xform.Define(stage, "/World/House")
    return stage


def run(tmp_path, stage, settings=None, seed=0, name="out"):
    stage.Save()
    out = tmp_path / f"{name}.usda"
    apply(tmp_path / "scene.usda", out, only=["fracture"], settings={"fracture": settings or {}},
          seed=seed, processors=PROCS, layer_format="usda")
    return Usd.Stage.Open(str(out)), out


def fragments(stage, part):
    xf = stage.GetPrimAtPath(part + "_fragments")
    assert xf, f"no fragments for {part}"
    return [c for c in xf.GetChildren() if c.IsA(UsdGeom.Mesh)]


def mesh_arrays(prim):
    m = UsdGeom.Mesh(prim)
    P = np.asarray(m.GetPointsAttr().Get(), float)
    t = np.asarray(prim.GetAttribute("xformOp:translate:fracture").Get(), float)
    counts = np.asarray(m.GetFaceVertexCountsAttr().Get())
    idx = np.asarray(m.GetFaceVertexIndicesAttr().Get())
    return P + t, counts, idx


def loops(counts, idx):
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    return [idx[s:s + c] for s, c in zip(starts, counts)]


def polygon_area(P):
    return 0.5 * np.linalg.norm(np.cross(P[1:-1] - P[0], P[2:] - P[0]).sum(axis=0))


def signed_volume(P, counts, idx):
    v = 0.0
    for f in loops(counts, idx):
        for k in range(1, len(f) - 1):
            v += np.dot(P[f[0]], np.cross(P[f[k]], P[f[k + 1]])) / 6.0
    return v


def assert_closed(P, counts, idx, tol=1e-5):
    """Every edge (after welding float32 duplicates) used once in each direction."""
    key = np.round(P / tol).astype(np.int64)
    _, weld = np.unique(key, axis=0, return_inverse=True)
    weld = weld.ravel()
    edges = {}
    for f in loops(counts, idx):
        w = weld[f]
        for k in range(len(w)):
            a, b = int(w[k]), int(w[(k + 1) % len(w)])
            if a != b:
                edges[(a, b)] = edges.get((a, b), 0) + 1
    for (a, b), n in edges.items():
        assert n == 1 and edges.get((b, a)) == 1, f"edge {(a, b)} is not closed"


def assert_convex(P, counts, idx, tol=1e-5):
    for f in loops(counts, idx):
        Q = P[f]
        n = np.cross(Q[1:-1] - Q[0], Q[2:] - Q[0]).sum(axis=0)
        n /= np.linalg.norm(n)
        assert ((P - Q[0]) @ n <= tol).all()


def interior_faces(prim):
    sub = prim.GetChild("interior")
    if not sub:
        return np.zeros(0, int)
    return np.asarray(UsdGeom.Subset(sub).GetIndicesAttr().Get())


# ----------------------------------------------------------------------------------- volume


def test_volume_box_fills_exactly_with_outward_closed_fragments(tmp_path):
    stage = new_stage(tmp_path)
    add_mesh(stage, "/World/House/wall", box_points((0, 0, 0), (4, 0.3, 3)), BOX_FACES)
    out, _ = run(tmp_path, stage, {"method": "volume", "sites": 20})
    frags = fragments(out, "/World/House/wall")
    assert len(frags) >= 10
    total = 0.0
    mat_path = "/World/RuinMaterials/Interior_Default"  # the building here is /World
    assert out.GetPrimAtPath(mat_path).IsA(UsdShade.Material)
    for f in frags:
        P, counts, idx = mesh_arrays(f)
        assert_closed(P, counts, idx)
        vol = signed_volume(P, counts, idx)
        assert vol > 0  # outward normals
        assert f.GetAttribute("ruin:fragment:method").Get() == "volume"
        assert f.GetAttribute("ruin:fragment:volume").Get() == pytest.approx(vol, rel=1e-4)
        total += f.GetAttribute("ruin:fragment:volume").Get()
        inner = interior_faces(f)
        assert len(inner) > 0
        sub = UsdShade.MaterialBindingAPI(f.GetChild("interior")).GetDirectBinding().GetMaterialPath()
        assert str(sub) == mat_path
        # cut faces lie strictly inside the box, exterior faces on its boundary
        for k, loop in enumerate(loops(counts, idx)):
            c = P[loop].mean(axis=0)
            on_boundary = np.isclose(c, [0, 0, 0], atol=1e-5) | np.isclose(c, [4, 0.3, 3], atol=1e-5)
            if k in set(inner.tolist()):
                assert not on_boundary.any() or polygon_area(P[loop]) < 1e-9
            else:
                assert on_boundary.any()
        assert len(f.GetAttribute("primvars:st").Get()) == len(idx)
        assert len(f.GetAttribute("normals").Get()) == len(idx)
        assert f.GetRelationship("ruin:fragment:source").GetTargets() == [Sdf.Path("/World/House/wall")]
    # exact to float64 in the processor; float32 storage in the volume attribute
    assert total == pytest.approx(3.6, rel=1e-6)
    assert not out.GetPrimAtPath("/World/House/wall").IsActive()


def test_volume_sum_is_exact_in_float64():
    P = box_points((0, 0, 0), (2, 1, 1))
    task = _task(P, BOX_FACES, method="volume", sites=30)
    r = fracture_part(task)
    assert sum(f.volume for f in r.fragments) == pytest.approx(2.0, rel=1e-9)


def test_neighbors_are_symmetric_with_contact_areas(tmp_path):
    stage = new_stage(tmp_path)
    add_mesh(stage, "/World/House/wall", box_points((0, 0, 0), (4, 0.3, 3)), BOX_FACES)
    add_mesh(stage, "/World/House/floor", box_points((-1, -1, -0.2), (5, 5, 0)), BOX_FACES)
    out, _ = run(tmp_path, stage, {"method": "volume", "sites": 12})
    edges = {}
    for part in ("/World/House/wall", "/World/House/floor"):
        for f in fragments(out, part):
            targets = f.GetRelationship("ruin:fragment:neighbors").GetTargets()
            areas = f.GetAttribute("ruin:fragment:contactAreas").Get()
            assert len(targets) == len(areas)
            for t, a in zip(targets, areas):
                assert a > 0
                assert out.GetPrimAtPath(t).IsValid()
                edges[(str(f.GetPath()), str(t))] = a
    for (a, b), area in edges.items():
        assert edges[(b, a)] == pytest.approx(area, rel=1e-5)
    # the wall stands on the floor: some wall fragment touches a floor fragment
    cross = [k for k in edges if "wall" in k[0] and "floor" in k[1]]
    assert cross
    wall_floor_area = sum(edges[k] for k in cross)
    assert wall_floor_area == pytest.approx(4 * 0.3, rel=1e-4)
    # anchored: the floor's bottom fragments
    anchored = [f for f in fragments(out, "/World/House/floor") if f.GetAttribute("ruin:fragment:anchored").Get()]
    assert anchored


def test_touching_solids_with_shared_corners_keep_exact_volumes():
    # two stacked boxes with identical footprints: coincident corner points, separate indices
    P = np.vstack([box_points((0, 0, 0), (1, 1, 1)), box_points((0, 0, 1), (1, 1, 2))])
    faces = BOX_FACES + [[i + 8 for i in f] for f in BOX_FACES]
    r = fracture_part(_task(P, faces, method="auto", sites=25))
    assert r.pieces == 2 and r.closed_pieces == 2
    assert sum(f.volume for f in r.fragments) == pytest.approx(2.0, rel=1e-9)
    assert all(f.method == "volume" for f in r.fragments)


def test_non_convex_closed_piece_goes_through_manifold():
    # an L-shaped prism (non-convex, closed)
    L = np.array([[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]], float)
    P = np.vstack([np.c_[L, np.zeros(6)], np.c_[L, np.ones(6)]])
    faces = [list(range(5, -1, -1)), list(range(6, 12))] + [[k, (k + 1) % 6, (k + 1) % 6 + 6, k + 6] for k in range(6)]
    r = fracture_part(_task(P, faces, method="volume", sites=15))
    assert r.closed_pieces == 1
    assert sum(f.volume for f in r.fragments) == pytest.approx(3.0, rel=1e-6)
    assert all(f.volume > 0 for f in r.fragments)


def test_impact_point_makes_small_fragments_near_it():
    P = box_points((0, 0, 0), (10, 0.5, 4))
    t = _task(P, BOX_FACES, method="volume", sites=120)
    t.impact_point = np.array([0.0, 0.25, 0.0])
    t.impact_radius = 1.5
    r = fracture_part(t)
    near = [f.volume for f in r.fragments if np.linalg.norm(f.centroid - t.impact_point) < 3]
    far = [f.volume for f in r.fragments if np.linalg.norm(f.centroid - t.impact_point) > 6]
    assert near and far and np.median(near) < np.median(far) / 3
    assert sum(f.volume for f in r.fragments) == pytest.approx(20.0, rel=1e-9)


# ----------------------------------------------------------------------------------- shell


def _shell_invariants(frags, source_area, lo, hi, thickness):
    outer = 0.0
    for f in frags:
        assert f.method == "shell"
        assert f.volume > 0
        P = f.points
        assert_closed(P, f.face_counts, f.face_indices, tol=1e-9)
        assert_convex(P, f.face_counts, f.face_indices, tol=1e-9 * max(1.0, np.abs(P).max()))
        for k, loop in enumerate(loops(f.face_counts, f.face_indices)):
            if not f.interior[k]:
                outer += polygon_area(P[loop])
        assert (P >= lo - thickness * 1.0001).all() and (P <= hi + thickness * 1.0001).all()
    assert outer == pytest.approx(source_area, rel=1e-6)


@pytest.mark.parametrize("scale", [1e-3, 1.0, 1e3])
def test_shell_covers_an_open_surface_exactly_at_any_scale(scale):
    # an open box (no lid) with a concave L-shaped floor
    P = np.array([[0, 0, 0], [3, 0, 0], [3, 1, 0], [1, 1, 0], [1, 2, 0], [0, 2, 0]], float) * scale
    faces = [[5, 4, 3, 2, 1, 0]]
    t = _task(P, faces, method="shell", fragment_size=0.3 * scale, thickness=0.05 * scale)
    r = fracture_part(t)
    assert len(r.fragments) > 10
    _shell_invariants(r.fragments, 4.0 * scale * scale, P.min(axis=0), P.max(axis=0), t.thickness)


def test_shell_handles_slivers_and_single_triangles():
    # a triangle with one very short side, a single tiny triangle, and a degenerate one
    P = np.array([[0, 0, 0], [5, 0, 0], [5, 1e-4, 0], [10, 0, 0], [10.001, 0, 0], [10, 0.001, 0],
                  [20, 0, 0], [21, 0, 0], [22, 0, 0]], float)
    faces = [[0, 1, 2], [3, 4, 5], [6, 7, 8]]
    t = _task(P, faces, method="shell", fragment_size=0.5, thickness=0.01)
    r = fracture_part(t)
    area = 0.5 * 5 * 1e-4 + 0.5 * 0.001 * 0.001
    _shell_invariants(r.fragments, area, P.min(axis=0), P.max(axis=0), t.thickness)


def test_shell_budget_bounds_fragment_count():
    P = np.array([[0, 0, 0], [100, 0, 0], [100, 100, 0], [0, 100, 0]], float)
    t = _task(P, [[0, 1, 2, 3]], method="shell", fragment_size=0.1, thickness=0.05)
    t.max_fragments = 50
    r = fracture_part(t)
    assert 0 < len(r.fragments) <= 60
    _shell_invariants(r.fragments, 1e4, P.min(axis=0), P.max(axis=0), t.thickness)


def test_auto_picks_per_piece_and_volume_falls_back_on_open_pieces(tmp_path):
    stage = new_stage(tmp_path)
    quad = np.array([[0, 0, 5], [4, 0, 5], [4, 4, 5], [0, 4, 5]], float)
    P = np.vstack([box_points((0, 0, 0), (4, 0.3, 3)), quad])
    add_mesh(stage, "/World/House/wall", P, BOX_FACES + [[8, 9, 10, 11]])
    out, path = run(tmp_path, stage, {"method": "auto"})
    methods = {f.GetAttribute("ruin:fragment:method").Get() for f in fragments(out, "/World/House/wall")}
    assert methods == {"shell", "volume"}
    out2, path2 = run(tmp_path, stage, {"method": "volume"}, name="vol")
    layer = Sdf.Layer.FindOrOpen(str(tmp_path / "vol_layers" / "fracture.usda"))
    msgs = layer.customLayerData["ruinkitFractureMessages"]
    assert any("/World/House/wall" in m and "not closed" in m for m in msgs)


# ----------------------------------------------------------------------------------- contract


def test_same_seed_same_bytes_and_other_seed_differs(tmp_path):
    stage = new_stage(tmp_path)
    add_mesh(stage, "/World/House/wall", box_points((0, 0, 0), (4, 0.3, 3)), BOX_FACES)
    add_mesh(stage, "/World/House/roof", [[0, 0, 3], [4, 0, 3], [4, 4, 3], [0, 4, 3]], [[0, 1, 2, 3]])
    run(tmp_path, stage, seed=3, name="a")
    run(tmp_path, stage, seed=3, name="b")
    run(tmp_path, stage, seed=4, name="c")
    a = (tmp_path / "a_layers" / "fracture.usda").read_bytes()
    assert a == (tmp_path / "b_layers" / "fracture.usda").read_bytes()
    assert a != (tmp_path / "c_layers" / "fracture.usda").read_bytes()


def test_output_contract_and_validation(tmp_path, assert_valid_usd):
    stage = new_stage(tmp_path)
    mat = UsdShade.Material.Define(stage, "/World/Looks/Brick")
    wall = add_mesh(stage, "/World/House/wall", box_points((0, 0, 0), (2, 0.3, 2)), BOX_FACES)
    UsdGeom.Xformable(wall).AddTranslateOp().Set((5.0, 0.0, 0.0))
    UsdShade.MaterialBindingAPI.Apply(wall.GetPrim()).Bind(mat)
    st = UsdGeom.PrimvarsAPI(wall).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.faceVarying)
    st.Set(Vt.Vec2fArray.FromNumpy(np.tile(np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32), (6, 1))))
    out, path = run(tmp_path, stage, {"sites": 6})
    assert_valid_usd(path)
    xf = out.GetPrimAtPath("/World/House/wall_fragments")
    assert xf.IsA(UsdGeom.Xform)
    assert np.allclose(np.asarray(UsdGeom.Xformable(xf).ComputeLocalToWorldTransform(0))[3, :3], [5, 0, 0])
    for k, f in enumerate(fragments(out, "/World/House/wall")):
        assert f.GetName() == f"frag_{k:04d}"
        assert f.HasAPI("RuinFragmentAPI")
        assert UsdGeom.Xformable(f).GetXformOpOrderAttr().Get() == Vt.TokenArray(["xformOp:translate:fracture"])
        P = np.asarray(UsdGeom.Mesh(f).GetPointsAttr().Get())
        # pivot at the centroid: points are centred about the origin of the fragment
        vol_c = np.asarray(UsdGeom.Mesh(f).GetPointsAttr().Get()).mean(axis=0)
        assert np.abs(vol_c).max() < 1.0
        assert UsdGeom.Mesh(f).GetSubdivisionSchemeAttr().Get() == "none"
        assert str(UsdShade.MaterialBindingAPI(f).GetDirectBinding().GetMaterialPath()) == "/World/Looks/Brick"
        assert f.GetAttribute("ruin:fragment:id").Get() == k
        ext = f.GetAttribute("extent").Get()
        assert np.allclose(np.asarray(ext), [P.min(axis=0), P.max(axis=0)], atol=1e-6)
        uv = np.asarray(f.GetAttribute("primvars:st").Get())
        counts = np.asarray(UsdGeom.Mesh(f).GetFaceVertexCountsAttr().Get())
        corner_face = np.repeat(np.arange(len(counts)), counts)
        outer = ~np.isin(corner_face, interior_faces(f))
        assert outer.any()
        # exterior UVs interpolate the source's (all in the unit square here)
        assert uv[outer].min() >= -1e-6 and uv[outer].max() <= 1 + 1e-6


# ----------------------------------------------------------------------------------- hostile input


def test_hostile_parts_get_fragments_or_a_message(tmp_path):
    stage = new_stage(tmp_path)
    nan = box_points((0, 0, 0), (1, 1, 1))
    nan[3] = np.nan
    nan_wall = add_mesh(stage, "/World/House/nan_wall", nan, BOX_FACES)
    # a NaN point is refused by the pipeline before any processor runs (issue 16: the other
    # processors cannot use such a mesh either), naming the part and the point
    stage.Save()
    with pytest.raises(RuinkitError, match=r"/World/House/nan_wall: point 3 is not finite"):
        apply(tmp_path / "scene.usda", tmp_path / "out.usda", only=["fracture"], processors=PROCS)
    stage.RemovePrim(nan_wall.GetPath())
    # duplicate vertices, a zero-area triangle and a concave n-gon
    P = np.array([[0, 0, 0], [2, 0, 0], [2, 2, 0], [1, 1, 0], [0, 2, 0], [2, 0, 0], [2, 0, 0]], float) + [3, 0, 0]
    add_mesh(stage, "/World/House/messy_floor", P, [[0, 1, 2, 3, 4], [1, 5, 6]])
    add_mesh(stage, "/World/House/one_tri_roof", [[0, 0, 4], [1, 0, 4], [0, 1, 4]], [[0, 1, 2]])
    sub = add_mesh(stage, "/World/House/smooth_wall", box_points((5, 0, 0), (6, 1, 1)), BOX_FACES)
    sub.CreateSubdivisionSchemeAttr("catmullClark")
    # non-manifold: three quads on one edge, asked for volume
    fin = np.array([[0, 0, 0], [0, 0, 1], [1, 0, 0], [1, 0, 1], [0, 1, 0], [0, 1, 1], [-1, 0, 0], [-1, 0, 1]], float)
    add_mesh(stage, "/World/House/fin_wall", fin + [8, 0, 0], [[0, 2, 3, 1], [0, 1, 5, 4], [0, 6, 7, 1]])
    out, path = run(tmp_path, stage, {"method": "volume", "sites": 10**9})
    layer = Sdf.Layer.FindOrOpen(str(tmp_path / "out_layers" / "fracture.usda"))
    msgs = list(layer.customLayerData["ruinkitFractureMessages"])
    assert any("maxFragments" in m for m in msgs)
    assert any("/World/House/fin_wall" in m for m in msgs)
    for part, area in (("/World/House/messy_floor", 3.0), ("/World/House/one_tri_roof", 0.5),
                       ("/World/House/fin_wall", 3.0)):
        fr = fragments(out, part)
        outer = 0.0
        for f in fr:
            P_, counts, idx = mesh_arrays(f)
            inner = set(interior_faces(f).tolist())
            outer += sum(polygon_area(P_[lp]) for k, lp in enumerate(loops(counts, idx)) if k not in inner)
        assert outer == pytest.approx(area, rel=1e-5), part
    smooth = fragments(out, "/World/House/smooth_wall")
    assert sum(f.GetAttribute("ruin:fragment:volume").Get() for f in smooth) == pytest.approx(1.0, rel=1e-5)


def test_bad_parameters_are_refused():
    from ruinkit.params import resolve

    with pytest.raises(ParameterError):
        resolve(PROCS, {"fracture": {"method": "explode"}})
    with pytest.raises(ParameterError):
        resolve(PROCS, {"fracture": {"sitePoints": [[1, 2]]}})


def test_schema_attributes_win_per_prim(tmp_path):
    stage = new_stage(tmp_path)
    a = add_mesh(stage, "/World/House/wall_a", box_points((0, 0, 0), (4, 0.3, 3)), BOX_FACES)
    b = add_mesh(stage, "/World/House/wall_b", box_points((5, 0, 0), (9, 0.3, 3)), BOX_FACES)
    a.GetPrim().ApplyAPI("RuinDestructibleAPI")
    a.GetPrim().GetAttribute("ruin:destructible:sites").Set(3)
    b.GetPrim().ApplyAPI("RuinDestructibleAPI")
    b.GetPrim().GetAttribute("ruin:destructible:method").Set("none")
    out, _ = run(tmp_path, stage, {"sites": 20})
    assert len(fragments(out, "/World/House/wall_a")) == 3
    assert not out.GetPrimAtPath("/World/House/wall_b_fragments")
    assert out.GetPrimAtPath("/World/House/wall_b").IsActive()


@pytest.mark.parametrize("up,mpu", [("Y", 0.01), ("Z", 1000.0)])
def test_units_and_up_axis(tmp_path, up, mpu):
    stage = new_stage(tmp_path, up=up, mpu=mpu)
    size = 3.0 / mpu  # a 3 m box in scene units
    # a wall standing along the up axis (discovery judges buildings by height, so in Y-up the
    # 3 m side must be Y)
    far = (size, size, size / 10) if up == "Y" else (size, size / 10, size)
    add_mesh(stage, "/World/House/wall", box_points((0, 0, 0), far), BOX_FACES)
    out, _ = run(tmp_path, stage, {"fragmentSize": 1.0})
    frags = fragments(out, "/World/House/wall")
    # about (3 * 0.3 * 3) m^3 / 1 m^3 sites, independent of the units
    assert 1 <= len(frags) <= 10
    vol = sum(f.GetAttribute("ruin:fragment:volume").Get() for f in frags)
    assert vol == pytest.approx(size ** 3 / 10, rel=1e-5)


def test_instanced_parts_are_deinstanced_and_fractured(tmp_path):
    stage = new_stage(tmp_path)
    proto = stage.DefinePrim("/Protos/Shed", "Xform")
    add_mesh(stage, "/Protos/Shed/wall", box_points((0, 0, 0), (2, 0.3, 2)), BOX_FACES)
    for k in range(2):
        inst = stage.DefinePrim(f"/World/House/shed_{k}", "Xform")
        inst.GetReferences().AddInternalReference(proto.GetPath())
        inst.SetInstanceable(True)
        UsdGeom.Xformable(inst).AddTranslateOp().Set((3.0 * k, 0.0, 0.0))
    out, _ = run(tmp_path, stage, {"sites": 4})
    for k in range(2):
        assert not out.GetPrimAtPath(f"/World/House/shed_{k}").IsInstance()
        assert len(fragments(out, f"/World/House/shed_{k}/wall")) == 4


# ----------------------------------------------------------------------------------- bench data


@pytest.mark.slow
@pytest.mark.parametrize("name", ["a_house_1floor", "a_house_1floor_gap6mm"])
def test_bench_house_volume_with_blender_sites(name):
    obj = SHARED / "bench" / "buildings" / f"{name}.obj"
    if not obj.exists():
        pytest.skip("shared bench data not available")
    meta = json.loads((SHARED / "bench" / "buildings" / "meshes.json").read_text())[name]
    sites = json.loads((SHARED / "bench" / "sites" / "a_house_1floor_gap6mm_bbox_100_seed1.json").read_text())
    verts, faces = load_obj(obj)
    t = _task(np.array(verts), faces, method="volume")
    t.site_points = np.array(sites["points"])
    t.min_fragment_size = 0.0
    r = fracture_part(t)
    assert r.pieces == meta["solids"] and r.closed_pieces == meta["solids"]
    assert sum(f.volume for f in r.fragments) == pytest.approx(meta["trimesh_volume_m3"], rel=1e-4)
    assert all(f.volume > 0 for f in r.fragments)


def _task(points, faces, method="auto", sites=0, fragment_size=0.6, thickness=0.1):
    points = np.asarray(points, float)
    return PartTask(
        path="/test/part", points=points, face_counts=np.array([len(f) for f in faces]),
        face_indices=np.array([i for f in faces for i in f]), corner_uv=None, corner_normals=None,
        left_handed=False, method=method, sites=sites, site_points=None, fragment_size=fragment_size,
        density_volume=0.0, density_area=0.0, thickness=thickness, shrink=0.02, min_fragment_size=0.0,
        impact_point=None, impact_radius=0.0, max_fragments=400, unit_m=1.0, seed=7)


@pytest.mark.slow
def test_kenney_building_fractures_with_both_methods_covering_the_surface(tmp_path):
    """A real game asset (11-30 pieces, a few closed): auto picks per piece, and the exterior
    faces of the fragments cover each source part's surface exactly."""
    scene = Path(__file__).resolve().parents[1] / "samples" / "kenney" / "kenney.usda"
    if not scene.exists():
        pytest.skip("Kenney sample not built")
    out = tmp_path / "k.usda"
    apply(scene, out, only=["fracture"], include=["/Kenney/Buildings/Building_A"], processors=PROCS)
    stage = Usd.Stage.Open(str(out))
    base = Usd.Stage.Open(str(scene))
    methods = set()
    parts = 0
    for prim in base.Traverse():
        if not prim.IsA(UsdGeom.Mesh) or not str(prim.GetPath()).startswith("/Kenney/Buildings/Building_A/"):
            continue
        xf = stage.GetPrimAtPath(str(prim.GetPath()) + "_fragments")
        if not xf:
            continue
        parts += 1
        assert not stage.GetPrimAtPath(prim.GetPath()).IsActive()
        src = ruinkit.arrays.read_mesh(prim, space="local")
        A = src.points[src.triangles]
        area = 0.5 * np.linalg.norm(np.cross(A[:, 1] - A[:, 0], A[:, 2] - A[:, 0]), axis=1).sum()
        outer = 0.0
        for f in xf.GetChildren():
            methods.add(f.GetAttribute("ruin:fragment:method").Get())
            P, counts, idx = mesh_arrays(f)
            assert len(f.GetAttribute("primvars:st").Get()) == len(idx)
            inner = set(interior_faces(f).tolist())
            outer += sum(polygon_area(P[lp]) for k, lp in enumerate(loops(counts, idx)) if k not in inner)
        assert outer == pytest.approx(area, rel=1e-4), prim.GetPath()
    assert parts >= 1
    assert methods == {"shell", "volume"}


def test_parallel_jobs_give_the_same_layer(tmp_path):
    stage = new_stage(tmp_path)
    add_mesh(stage, "/World/House/wall", box_points((0, 0, 0), (4, 0.3, 3)), BOX_FACES)
    add_mesh(stage, "/World/House/roof", [[0, 0, 3], [4, 0, 3], [4, 4, 3], [0, 4, 3]], [[0, 1, 2, 3]])
    stage.Save()
    for jobs, name in ((1, "one"), (2, "two")):
        apply(tmp_path / "scene.usda", tmp_path / f"{name}.usda", only=["fracture"], processors=PROCS,
              layer_format="usda", jobs=jobs)
    assert (tmp_path / "one_layers" / "fracture.usda").read_bytes() == \
        (tmp_path / "two_layers" / "fracture.usda").read_bytes()


def test_small_cells_merge_into_a_neighbour_keeping_volume_and_closure():
    P = box_points((0, 0, 0), (3, 0.3, 2))
    rng = np.random.default_rng(5)
    t = _task(P, BOX_FACES, method="volume")
    # sites outside and inside the thin wall: many cells only graze it
    t.site_points = rng.random((120, 3)) * [3.0, 2.0, 2.0] - [0.0, 0.85, 0.0]
    t.min_fragment_size = 0.0
    plain = fracture_part(t)
    t.min_fragment_size = 0.12
    merged = fracture_part(t)
    assert any(np.cbrt(f.volume) < 0.12 for f in plain.fragments)
    assert len(merged.fragments) < len(plain.fragments)
    assert all(np.cbrt(f.volume) >= 0.12 for f in merged.fragments)
    assert sum(f.volume for f in merged.fragments) == pytest.approx(1.8, rel=1e-9)
    n_nonconvex = 0
    for i, f in enumerate(merged.fragments):
        assert_closed(f.points, f.face_counts, f.face_indices, tol=1e-9)
        assert signed_volume(f.points, f.face_counts, f.face_indices) > 0
        n_nonconvex += not f.convex
        for j, a in f.contacts:
            assert a > 0 and any(k == i for k, _ in merged.fragments[j].contacts)
    assert n_nonconvex > 0


def test_volumes_and_contact_areas_are_in_the_fragments_own_units(tmp_path):
    # a scaled part: attributes follow its local space (like points and extent)
    stage = new_stage(tmp_path)
    wall = add_mesh(stage, "/World/House/wall", box_points((0, 0, 0), (2, 0.5, 1)), BOX_FACES)
    UsdGeom.Xformable(wall).AddScaleOp().Set((2.0, 2.0, 2.0))
    out, _ = run(tmp_path, stage, {"method": "volume", "sites": 8, "fragmentSize": 0.5})
    frags = fragments(out, "/World/House/wall")
    local = sum(f.GetAttribute("ruin:fragment:volume").Get() for f in frags)
    assert local == pytest.approx(1.0, rel=1e-5)
    det = abs(np.linalg.det(np.asarray(UsdGeom.Xformable(frags[0]).ComputeLocalToWorldTransform(0))[:3, :3]))
    assert local * det == pytest.approx(8.0, rel=1e-5)
    for f in frags:
        P, counts, idx = mesh_arrays(f)
        assert f.GetAttribute("ruin:fragment:volume").Get() == pytest.approx(signed_volume(P, counts, idx), rel=1e-4)
